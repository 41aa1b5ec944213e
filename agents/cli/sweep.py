"""predkin sweep: the report's question, how the predicted toss changes with gravity and the hand's load.

Conditions: --gravity lists downward gravity magnitudes (m/s^2; Earth 9.81, Mars 3.71, Moon 1.62,
weightless 0), --load hand loads as KIND or KIND:MAGNITUDE (kg, N, N s/m or N/m by kind), both
comma-separated. By default one factor changes at a time: every gravity with no load, then every
other load at the first gravity listed; --product solves every gravity with every load.

Per condition, in <out>/<condition>/: reference/, the spline-constrained toss reference (b)
(multiple shooting, cached under --cache), and cmaes/, CMA-ES from the static pose over the same
spline knots (--cmaes-seeds N: also cmaes_seed<k>/, one run per further seed; the table gives
their median, minimum and maximum). Every condition is solved on its model-error set by default (--model-error), so
each predicted toss holds in OpenSim too. --out gets table.md, table.csv, summary.json and plots
with one line per condition. A line per condition as it ends, and one progress line.

Each condition is an independent unit: one after another here by default, or as Ray tasks with
--ray (a local Ray instance) or --ray-address (a cluster; --out and --cache on a shared file
system), --unit-cpus each. table.csv is the same either way (the wall times are in table.md and
summary.json), but for one thing: a reference solved with the full budget polishes and adds guesses
in batches of one per core of a serial run, or per CPU of a Ray task, so it is the same when
--unit-cpus matches the serial run's cores (or the reference comes from the cache); the quick
budget's references do not depend on it. --resume keeps the finished conditions in --out and
solves the others (those that failed or were interrupted).
"""
from __future__ import annotations

from pathlib import Path

from agents.cli.options import (RawDescriptionHelpFormatter, add_fanout_arguments, add_out_argument,
                                add_progress_argument, default_out, fanout_executor)


def register(subparsers) -> None:
    from envs.mjcf import LOAD_KINDS, MUSCLE_MODELS
    from envs.models import MODELS
    from envs.task import PREDICTION_MODEL_ERROR
    from optim.sweep import DEFAULT_GRAVITIES, FULL_CMAES_ROLLOUTS, QUICK_CMAES_ROLLOUTS

    p = subparsers.add_parser("sweep", help="the report's question: the toss under other gravities and hand loads",
                              description=__doc__, formatter_class=RawDescriptionHelpFormatter)
    p.add_argument("--gravity", default=DEFAULT_GRAVITIES, metavar="LIST",
                   help=f"downward gravity magnitudes in m/s^2, comma-separated (default {DEFAULT_GRAVITIES})")
    p.add_argument("--load", default="none", metavar="LIST",
                   help=f"hand loads KIND[:MAGNITUDE], comma-separated; kinds {', '.join(LOAD_KINDS)} (default none)")
    p.add_argument("--product", action="store_true",
                   help="every gravity with every load (default: loads at the first gravity only)")
    p.add_argument("--quick", action="store_true",
                   help=f"reference with 2 guesses (500 iterations), CMA-ES {QUICK_CMAES_ROLLOUTS} rollouts")
    p.add_argument("--model", choices=sorted(MODELS), default="arm28", help="arm model (default arm28)")
    p.add_argument("--duration", type=float, default=2.0, help="movement time T in s (default 2)")
    p.add_argument("--muscle", choices=MUSCLE_MODELS, default=None,
                   help="muscle model (default: the task's, thelen: compliant tendon; rigid: MuJoCo's muscle)")
    p.add_argument("--model-error", type=float, default=PREDICTION_MODEL_ERROR, metavar="E",
                   help="solve every condition on the model-error set (nominal, OpenSim's abrupt activation "
                        "switch, every muscle weaker and stronger by the fraction E), worst case (default "
                        f"{PREDICTION_MODEL_ERROR:g}: tosses that hold in OpenSim; 0: the nominal model alone)")
    p.add_argument("--cmaes-rollouts", type=int, default=None,
                   help=f"CMA-ES rollout budget (default {FULL_CMAES_ROLLOUTS}; --quick {QUICK_CMAES_ROLLOUTS})")
    p.add_argument("--seed", type=int, default=0, help="seed of CMA-ES and of the reference's guesses (default 0)")
    p.add_argument("--cmaes-seeds", type=int, default=1, metavar="N",
                   help="CMA-ES runs per condition, of seeds --seed to --seed + N - 1; the table gives their median, "
                        "minimum and maximum (default 1)")
    p.add_argument("--cache", type=Path, default=None,
                   help="reference cache folder (default: $PREDKIN_CACHE/reference, else the user cache, "
                        "~/.cache/predkin/reference)")
    p.add_argument("--resume", action="store_true",
                   help="keep the finished conditions in --out and solve the others")
    add_fanout_arguments(p, "conditions")
    add_progress_argument(p)
    add_out_argument(p, None, "runs/sweep/<model>")
    p.set_defaults(func=run)


def run(args) -> int:
    from dataclasses import replace

    from envs.records import check_output_folder, user_cache
    from optim.reference.settings import ReferenceSettings
    from optim.sweep import (FULL_CMAES_ROLLOUTS, QUICK_CMAES_ROLLOUTS, SweepSettings, conditions, parse_gravities,
                             parse_loads, quick_reference_settings, sweep)

    out = check_output_folder(default_out("sweep", args.model) if args.out is None else args.out)
    condition_list = conditions(parse_gravities(args.gravity), parse_loads(args.load), args.product)
    budget = args.cmaes_rollouts
    if budget is None:
        budget = QUICK_CMAES_ROLLOUTS if args.quick else FULL_CMAES_ROLLOUTS
    reference = quick_reference_settings() if args.quick else ReferenceSettings(spline=True)
    settings = SweepSettings(model=args.model, duration=args.duration, muscle=args.muscle,
                             model_error=args.model_error, reference=replace(reference, seed=args.seed),
                             cmaes_rollouts=budget, seed=args.seed, cmaes_seeds=args.cmaes_seeds,
                             cache_dir=args.cache or user_cache("reference"))
    with fanout_executor(args) as executor:
        rows = sweep(condition_list, out, settings, log=print, overwrite=args.overwrite, resume=args.resume,
                     executor=executor, progress=not args.no_progress)
    return 0 if all(row["feasible"] for row in rows) else 1
