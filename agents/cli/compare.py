"""predkin compare: every method on one toss, against the two references; one table, one set of plots.

Methods (--methods, default all): the multiple-shooting references (b) reference-spline (the
32-knot spline space; the table's fractions are of (b)) and (a) reference-free (excitations free
every 10 ms), the shooting methods ipopt, slsqp, cmaes, cmaes-ipop, cmaes-bipop, cmaes+ipopt,
pso-20, pso-95 and ngopt (cold from the static-pose knots) and the learned controllers ppo and
sac (trained at the budget, or a finished predkin train folder given by --ppo / --sac; --quick
evaluates the policies that ship in agents/trained/ unless --retrain). Every result is replayed through the same engine and judged by
the same task metrics, by default on the model-error set (--model-error), so that the table's
tosses hold in OpenSim too; --model-error 0 judges them on the nominal model alone.

Budgets: --quick (about half an hour on 2 cores, with OpenSim replays, one seed, 2,000 rollouts a
shooting run) and the full one (five seeds, three for PPO and SAC; 10,000 rollouts a shooting
run, 5,000 for cmaes+ipopt, the budgets of the goals of predkin bench --suite baselines); the
stochastic methods (the population methods, PPO, SAC) run the budget's seeds or every seed of
--seeds, the deterministic ones once. The references come from the reference cache (--cache) and
are computed there if missing.

--out gets one run folder per method and seed (<method>/seed<k>/), table.md and table.csv,
summary.json, convergence.png, anytime.png and anytime.csv (when each run first reached 50 to 99 %
of reference (b)), joints.png, excitations.png and toss.gif (--no-render skips it).
--resume keeps the finished runs in --out and continues the others.

Each method and seed is one unit: one after another in this process, or as Ray tasks with --ray
(this machine's cores) or --ray-address (a cluster); the OpenSim replays then run as Ray tasks
too. Every run writes its own folder and the table is assembled from the folders, so table.csv is
the same either way. A run that fails is listed in table.md and summary.json, the others go on,
the command exits with 1, and --resume retries the failed ones.
"""
from __future__ import annotations

from pathlib import Path

from agents.cli.options import (RawDescriptionHelpFormatter, add_fanout_arguments, add_list_argument,
                                add_out_argument, add_progress_argument, fanout_executor)


def register(subparsers) -> None:
    from agents.compare import METHODS
    from envs import ENV_IDS
    from envs.task import PREDICTION_MODEL_ERROR

    p = subparsers.add_parser("compare", help="every method against the references: table.md/csv, plots, video",
                              description=__doc__, formatter_class=RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="the quick budgets (about half an hour on 2 cores)")
    add_list_argument(p, "--seeds", int, default=None,
                      help="seeds of the stochastic methods, comma-separated, e.g. 0,1,2; a lone number is one "
                           "seed (default: the budget's, 0 to 4 and 0 to 2 for ppo and sac, quick: 0)")
    p.add_argument("--model", choices=sorted(ENV_IDS), default="arm28", help="arm model (default arm28)")
    add_list_argument(p, "--methods", default=None,
                      help=f"comma-separated subset of {','.join(METHODS)} (default: all; without the rl extra, "
                           "all but the learned ones)")
    p.add_argument("--ppo", default=None, help="a finished 'predkin train --algo ppo' folder to evaluate, not train")
    p.add_argument("--sac", default=None, help="a finished 'predkin train --algo sac' folder to evaluate, not train")
    p.add_argument("--retrain", action="store_true",
                   help="with --quick: train ppo and sac at the quick budget instead of evaluating the shipped "
                        "policies (agents/trained/)")
    p.add_argument("--model-error", type=float, default=PREDICTION_MODEL_ERROR, metavar="E",
                   help="judge every method on the model-error set (nominal, OpenSim's abrupt activation switch, "
                        "every muscle weaker and stronger by the fraction E), worst case (default "
                        f"{PREDICTION_MODEL_ERROR:g}: tosses that hold in OpenSim; 0: the nominal model alone)")
    p.add_argument("--cache", default=None,
                   help="reference cache folder (default: $PREDKIN_CACHE/reference, else the user cache, "
                        "~/.cache/predkin/reference)")
    p.add_argument("--resume", action="store_true", help="keep finished runs in --out and continue the others")
    p.add_argument("--no-render", action="store_true", help="skip the video")
    p.add_argument("--no-opensim", action="store_true",
                   help="skip the OpenSim replays of the best tosses (done by default where opensim is installed)")
    add_fanout_arguments(p, "runs (each method and seed)")
    add_progress_argument(p)
    add_out_argument(p, "runs/compare")
    p.set_defaults(func=run)


def _opensim_installed() -> bool:
    import importlib.util

    return importlib.util.find_spec("opensim") is not None


def run(args) -> int:
    from agents import compare, policies
    from envs.records import check_output_folder, user_cache
    from envs.task import TossTask

    check_output_folder(args.out)
    if args.methods is None:
        methods = compare.METHODS if not policies.missing_rl_packages() else compare.REFERENCES + compare.SHOOTING
        if methods != compare.METHODS:
            print(f"[compare] {', '.join(compare.LEARNED)} left out: the rl extra is not installed", flush=True)
    else:
        methods = tuple(args.methods)
    learned = {m: getattr(args, m) for m in compare.LEARNED if getattr(args, m) is not None}
    options = compare.CompareOptions(
        out=args.out, model=args.model, quick=args.quick, seeds=args.seeds, methods=methods,
        task=TossTask(model=args.model, model_error=args.model_error), learned_runs=learned, retrain=args.retrain,
        cache=args.cache or str(user_cache("reference")), resume=args.resume, overwrite=args.overwrite,
        render=not args.no_render, opensim=not args.no_opensim and _opensim_installed(),
        progress=not args.no_progress, log=lambda line: print(f"[compare] {line}", flush=True))
    with fanout_executor(args) as executor:
        options.executor = executor
        summary = compare.compare(options)
    print(Path(summary["files"]["table_md"]).read_text())
    print(f"wrote {args.out}/table.md, table.csv, summary.json, " + ", ".join(
        Path(v).name for k, v in summary["files"].items() if not k.startswith("table")))
    return 1 if summary["failed"] else 0
