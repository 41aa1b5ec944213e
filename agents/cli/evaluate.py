"""predkin evaluate: a controller rolled out through the rollout engine, in the one result record.

  predkin evaluate runs/ppo --episodes 3 --out runs/ppo/evaluate
  predkin evaluate runs/cmaes --simulator opensim       # OpenSim as a second judge
  predkin evaluate ppo-arm28                            # the PPO policy that ships with predkin
  predkin evaluate runs/a runs/b runs/c --simulator opensim --ray   # three replays side by side

A controller is anything that yields 10-ms excitation series for a task: a run folder, a
result.json, an SB3 model, an excitation CSV/.sto, or the name of a shipped policy (ppo-arm28,
sac-arm28: agents/trained/). Its excitations are replayed through the
rollout engine, so every controller is measured by the same engine as every optimizer. With
--episodes > 1 the record holds the worst episode.

Several controllers are evaluated each into its own default folder, each one unit: in the
engine one after another in this process, in OpenSim (single-threaded) in a pool of processes,
one per core; with --ray or --ray-address as Ray tasks (an OpenSim replay takes one CPU). A
controller that fails is reported, the others go on, and the command exits with 1.
"""
from __future__ import annotations

import argparse

from agents.cli.options import add_fanout_arguments, fanout_executor


def register(subparsers) -> None:
    from agents.evaluate import LOADERS, SIMULATORS

    p = subparsers.add_parser("evaluate",
                              help="roll a controller out through the engine; result record, trajectory, plots",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("controllers", nargs="+", metavar="RUN_OR_MODEL",
                   help="run folder, controller file or shipped policy name; several are evaluated each as a unit")
    p.add_argument("--episodes", type=int, default=1, help="deterministic episodes (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the evaluation (default 0)")
    p.add_argument("--kind", default=None, help=f"controller kind (default: detected; known: {', '.join(LOADERS)})")
    p.add_argument("--simulator", choices=SIMULATORS, default="mujoco",
                   help="replay in predkin's engine (default) or open loop in OpenSim 4.6 (needs opensim)")
    p.add_argument("--model-error", type=float, default=None, metavar="E",
                   help="judge the excitations on the model-error set of the fraction E (nominal, OpenSim's abrupt "
                        "activation switch, every muscle weaker and stronger by E), worst case, instead of the "
                        "run's own task; 0: the nominal model alone")
    p.add_argument("--out", default=None,
                   help="output folder of a single controller (default RUN/evaluate[_opensim] or "
                        "<model>_evaluate[_opensim])")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run that --out holds (a folder holding another run is refused without it)")
    add_fanout_arguments(p, "evaluations")
    p.set_defaults(func=run)


def run(args) -> int:
    from agents.evaluate import controller_path, default_out, evaluate_all

    with fanout_executor(args) as executor:
        outcomes = evaluate_all(args.controllers, episodes=args.episodes, seed=args.seed, out=args.out,
                                kind=args.kind, simulator=args.simulator, overwrite=args.overwrite,
                                model_error=args.model_error, executor=executor)
    for controller, outcome in zip(args.controllers, outcomes):
        if not outcome.ok:
            print(f"{controller}: failed: {outcome.error}")
            continue
        result = outcome.value
        out = args.out or default_out(controller_path(controller), args.simulator)
        violated = [k for k, v in result.constraints.items() if v is not None and v < 0]
        print(f"{result.method} ({result.extra['kind']}) on {result.model}: {result.objective_mps} m/s at T, "
              f"feasible {result.feasible}" + (f" (violated: {', '.join(violated)})" if violated else ""))
        if args.simulator == "opensim":
            rms = ", ".join(f"{c} {v:.2f}" for c, v in result.extra["joint_angle_rms_deg_vs_predkin"].items())
            print(f"  in OpenSim; predkin replays it to {result.extra['predkin_objective_mps']} m/s, feasible "
                  f"{result.extra['predkin_feasible']}; joint angles apart by RMS {rms} deg")
        print(f"  made with {result.n_rollouts} rollouts/episodes in {result.wall_s:.0f} s; "
              f"wrote {out}/result.json, trajectory, plots")
    return 0 if all(outcome.ok for outcome in outcomes) else 1
