"""predkin optimize: shooting optimization of the toss by one method; a run folder and a summary.

Every method starts from the static-pose knots (feasible at t = 0) unless --warm-start names a
result.json with params or an excitation CSV/.sto (fitted to the spline by least squares). The
reported point is the best feasible toss any rollout of the run found.

The run folder holds config.json, status.json, result.json, history.csv, convergence.png, the
best trajectory and its plots; the population methods (CMA-ES with or without restarts,
cmaes+ipopt, PSO, NGOpt) also checkpoint.pkl (every generation, for --resume); IPOPT also ipopt_calls.csv and ipopt_calls.png (the report's Figure 8). --resume
continues only a checkpoint written under the folder's own config.json.
"""
from __future__ import annotations

import argparse
import json

from agents.cli.options import add_out_argument, add_progress_argument, add_task_arguments, default_out, task_from_args


def register(subparsers) -> None:
    from optim.methods import METHODS

    p = subparsers.add_parser("optimize",
                              help="shooting optimization of the toss (IPOPT, SLSQP, trust-constr, CMA-ES, PSO, NGOpt)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", choices=METHODS, help="optimizer (required unless --resume)")
    add_task_arguments(p)
    p.add_argument("--knots", type=int, default=None,
                   help="spline knots per muscle (default 5; arm26 in the report: 3)")
    p.add_argument("--seed", type=int, default=None, help="seed of the population methods (default 0)")
    p.add_argument("--max-rollouts", type=int, default=None, help="rollout budget (default 3000)")
    p.add_argument("--popsize", type=int, default=None,
                   help="CMA-ES (first run's) population or NGOpt's batch (default 4 + 3 ln n), or PSO particles "
                        "(default 20)")
    p.add_argument("--constraints", choices=("minmax", "sampled", "smooth"), default=None,
                   help="constraint form: the worst violation, every sampled row, or a smooth bound "
                        "(default sampled)")
    p.add_argument("--max-wall-s", type=float, default=None, help="wall-clock limit in s (default none)")
    p.add_argument("--warm-start", default=None, metavar="FILE",
                   help="start from a result.json's params or an excitation CSV/.sto fitted to the spline")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="any other option of the method, e.g. --set penalty_weight=500 (repeatable)")
    p.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the population method's run in DIR from its checkpoint")
    add_progress_argument(p)
    add_out_argument(p, None, "runs/optimize/<method>; none with --resume")
    p.set_defaults(func=run)


def summary(result) -> str:
    """One line on a finished run."""
    objective = "none" if result.objective_mps is None else f"{result.objective_mps:.4f} m/s"
    return (f"{result.method} on {result.model}: objective {objective}, feasible {result.feasible}, "
            f"rollouts {result.n_rollouts}, unique vectors {result.n_unique}, wall {result.wall_s:.1f} s, "
            f"status {result.status}")


def parse_set(items: list[str]) -> dict:
    """KEY=VALUE pairs; VALUE read as JSON where it parses (numbers, true, null, {...}), else a string."""
    options = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set expects KEY=VALUE, got {item!r}")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def run(args) -> int:
    from envs.records import check_output_folder
    from optim.methods import resume_method, run_method

    if args.resume is not None:
        flags = (("--method", args.method), ("--out", args.out), ("--warm-start", args.warm_start))
        given = [flag for flag, value in flags if value is not None] + (["--overwrite"] if args.overwrite else [])
        if given:
            raise ValueError(f"--resume takes the run's own settings; drop {', '.join(given)}")
        result, _, _ = resume_method(args.resume, progress=not args.no_progress)
        print(summary(result))
        print(f"  wrote {args.resume}/result.json")
        return 0
    if args.method is None:
        raise ValueError("--method is required (or --resume DIR)")
    out = check_output_folder(default_out("optimize", args.method) if args.out is None else args.out)
    options = parse_set(args.set)
    for key, value in (("n_knots", args.knots), ("seed", args.seed), ("max_rollouts", args.max_rollouts),
                       ("popsize", args.popsize), ("constraints", args.constraints), ("max_wall_s", args.max_wall_s),
                       ("warm_start", args.warm_start)):
        if value is not None:
            options[key] = value
    options.setdefault("progress", not args.no_progress)
    result, _, _ = run_method(args.method, task_from_args(args), options, out, overwrite=args.overwrite)
    print(summary(result))
    print(f"  wrote {out}/result.json, history.csv, convergence.png, the best trajectory and plots")
    return 0
