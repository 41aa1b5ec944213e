"""predkin simulate: one toss rollout from given excitations, written and plotted.

Writes config.json, result.json (the run record every method writes), the trajectory (CSV, .mot,
.sto) and plots of joint angles, excitations and muscle lengths into --out.
"""
from __future__ import annotations

from agents.cli.options import add_out_argument, add_task_arguments, task_from_args


def register(subparsers) -> None:
    p = subparsers.add_parser("simulate", help="simulate one toss from given excitations; write CSV, .mot, .sto, plots",
                              description=__doc__)
    source = p.add_mutually_exclusive_group()
    source.add_argument("--constant", type=float, default=None, metavar="A",
                        help="the same excitation A in [0, 1] for every muscle throughout")
    source.add_argument("--excitations", default=None, metavar="FILE",
                        help="CSV (time + one column per muscle, OpenSim names) or OpenSim controls .sto")
    add_task_arguments(p)
    add_out_argument(p, "runs/simulate")
    p.set_defaults(func=run)


def run(args) -> int:
    from envs.records import check_output_folder
    from optim.simulate import simulate_run, simulation_excitations

    check_output_folder(args.out)
    task = task_from_args(args).compile()
    excitations, source = simulation_excitations(task, args.constant, args.excitations)
    result, paths = simulate_run(task, excitations, source, args.out, args.overwrite)
    failure = result.extra["failure"]
    print(f"{task.task.model}: {source}")
    print(f"  hand vertical velocity at T: {result.objective_mps} m/s, feasible: {result.feasible}"
          + (f", failure: {failure}" if failure else ""))
    print(f"  wrote {args.out}/result.json, {paths['csv'].name}, {paths['mot'].name}, {paths['states'].name}, plots")
    return 0
