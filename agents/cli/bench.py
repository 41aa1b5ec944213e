"""predkin bench: speed figures, printed and written to bench.json (not timed tests).

Suite engine (default): 2-s toss rollouts per second through the engine on all cores; the same
model stepped by bare mujoco.rollout with precomputed controls (the limit on this machine);
their ratio; environment steps per second; where opensim is installed, OpenSim's 2-s forward
simulation of the same model and the speed ratio; the other muscle model on the same
excitations; and, with the rl extra, the vector environment of --batch arms against SB3's
SubprocVecEnv with --workers processes (default one per core), environment steps per second of
each and their ratio (vector_vs_subproc_ratio), for the toss and the learnable setup
(--no-vector skips it). Each comparison's runs are interleaved (A B A B ...), --repeats times (at
least 3): times_s and vector_times_s hold each side's minimum and median, figures are of the
minima, and every ratio is given of the minima and of the medians (..._median), so ratios compare
like with like on a shared machine.

Suite collocation: the report's pendulum by direct collocation (analytic and MuJoCo-numeric
derivatives, T = 1 and 3 s), and the toss references (b) and (a) of --model solved from scratch,
without the cache (--no-reference skips them).

Suite baselines: reference (b) and the shooting methods (--methods, default the pure black-box
methods and cmaes+ipopt) over --seeds (default 0 to 4) on the prediction task (Arm28, worst case
over the model-error set), at the full comparison's budget (10,000 rollouts a run, 5,000 for
cmaes+ipopt; --max-rollouts for another): a `predkin compare` in --out (every run, table.md,
anytime.png), and in bench.json each run's fraction of (b) at 500 to 10,000 rollouts, the median
over seeds, and the goals: the best pure black-box method at or above 95 % of (b) within 10,000
rollouts, cmaes+ipopt at or above 99 % within 5,000. Long: --resume continues an interrupted run.

Suite rl: PPO (--algo) trained on Arm28Toss-v0: steps per second, the learning curve and the
final deterministic objective (--timesteps, --reference).
"""
from __future__ import annotations

from agents.cli.options import RawDescriptionHelpFormatter, add_list_argument, add_out_argument, study_options

SUITES = ("engine", "collocation", "baselines", "rl")


def register(subparsers) -> None:
    from agents.bench_baselines import DEFAULT_METHODS
    from envs.models import MODELS

    p = subparsers.add_parser("bench", help="speed benchmarks; prints figures and writes bench.json",
                              description=__doc__, formatter_class=RawDescriptionHelpFormatter)
    p.add_argument("--suite", choices=SUITES, default="engine", help="which benchmark (default engine)")
    p.add_argument("--model", choices=sorted(MODELS), default="arm28", help="arm model (default arm28)")
    p.add_argument("--batch", type=int, default=64, help="rollouts per batch (default 64)")
    p.add_argument("--repeats", type=int, default=3, help="runs of each side (engine suite: interleaved, at least 3; default 3)")
    p.add_argument("--threads", type=int, default=None, help="rollout threads (default: all cores)")
    p.add_argument("--no-opensim", action="store_true", help="skip the OpenSim comparison")
    p.add_argument("--no-vector", action="store_true", help="skip the vector environment's comparison")
    p.add_argument("--workers", type=int, default=None,
                   help="SubprocVecEnv processes against the vector environment (default: one per core)")
    p.add_argument("--max-rollouts", type=int, default=None,
                   help="baselines: rollouts of every run (default: the full comparison's, 10,000 and 5,000 for "
                        "cmaes+ipopt)")
    add_list_argument(p, "--seeds", int, default=[0, 1, 2, 3, 4],
                      help="baselines: seeds of the stochastic methods, comma-separated (default 0,1,2,3,4)")
    add_list_argument(p, "--methods", default=list(DEFAULT_METHODS),
                      help=f"baselines: shooting methods, comma-separated (default {','.join(DEFAULT_METHODS)})")
    p.add_argument("--resume", action="store_true", help="baselines: keep the finished runs in --out, continue the others")
    p.add_argument("--reference", type=float, default=None,
                   help="rl: the spline-constrained reference in m/s, for the fractions "
                        "(default: reference (b) from the cache, computed if missing)")
    p.add_argument("--no-reference", action="store_true", help="collocation: skip the arm references")
    p.add_argument("--algo", choices=("ppo", "sac"), default="ppo", help="rl: algorithm (default ppo)")
    p.add_argument("--timesteps", type=int, default=None, help="rl: training steps (default: the config's)")
    add_out_argument(p, "runs/bench")
    p.set_defaults(func=run)


def _spline_reference(args, model: str) -> float:
    """``--reference``, else the objective of reference (b) of ``model``'s default toss."""
    if args.reference is not None:
        return args.reference
    from envs.task import TossTask
    from optim.reference.multistart import reference
    from optim.reference.settings import ReferenceSettings

    return reference(TossTask(model=model), ReferenceSettings(spline=True)).result.objective_mps  # the user cache


def run(args) -> int:
    from envs.records import check_output_folder, study_folder

    check_output_folder(args.out)
    if args.suite == "baselines":  # a comparison, which opens --out itself, so that it can resume
        return _report(args, _baselines(args))
    if args.resume:
        raise ValueError("--resume is for --suite baselines only")
    with study_folder(args.out, "bench", study_options(args), args.overwrite):
        return _report(args, _suite(args))


def _baselines(args) -> dict:
    from dataclasses import replace

    from agents.bench_baselines import bench_baselines
    from agents.compare import BUDGETS
    from envs.task import PREDICTION_MODEL_ERROR, TossTask

    budget = None
    if args.max_rollouts is not None:
        budget = replace(BUDGETS["full"], max_rollouts=args.max_rollouts, method_rollouts={})
    return bench_baselines(args.out, tuple(args.methods), tuple(args.seeds), resume=args.resume,
                           overwrite=args.overwrite, log=lambda line: print(line, flush=True),
                           task=TossTask(model=args.model, model_error=PREDICTION_MODEL_ERROR), budget=budget)


def _suite(args) -> dict:
    if args.suite == "engine":
        from envs.bench import bench_engine

        result = bench_engine(args.model, args.batch, args.repeats, args.threads, opensim=not args.no_opensim)
        if not args.no_vector:
            from agents.policies import missing_rl_packages

            if missing_rl_packages():
                result["vector"] = f"not run: needs the rl extra ({', '.join(missing_rl_packages())})"
            else:
                from agents.bench_vector import bench_vector

                result.update(bench_vector(args.model, args.batch, args.repeats, args.threads, args.workers))
        return result
    if args.suite == "collocation":
        from optim.pendulum import bench_pendulum

        result = {"suite": "collocation", **bench_pendulum(repeats=args.repeats)}
        if not args.no_reference:
            from optim.reference.bench import bench_reference

            result["reference"] = bench_reference(args.model)
        return result
    from agents.bench_rl import bench_rl

    return bench_rl(args.algo, args.timesteps, out=args.out, reference=_spline_reference(args, "arm28"),
                    progress_bar=True)


def _report(args, result: dict) -> int:
    from envs.records import write_json

    path = write_json(f"{args.out}/bench.json", result)
    width = max(len(k) for k in result)
    for key, value in result.items():
        print(f"{key:<{width}}  {_shown(value)}")
    print(f"wrote {path}")
    return 0


def _shown(value) -> str:
    """A figure as printed: floats to 4 digits, lists by their length, dicts (times per side) inline."""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, list):
        return f"{len(value)} entries (see bench.json)"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_shown(v)}" for k, v in value.items()) + "}"
    return str(value)
