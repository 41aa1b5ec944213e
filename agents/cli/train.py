"""predkin train: a Stable-Baselines3 PPO or SAC controller trained on the toss.

Hyperparameters come per algorithm and environment from agents/configs/<algo>.yaml (--config FILE
replaces the file; an unknown key or a wrong type is an error). Timesteps are decision steps,
each holding its excitation for action_repeat 10-ms control intervals. The environment is the
toss of --model (arm28 or arm26), or any Gymnasium id given by --env.

The run folder holds config.json, result.json (the best evaluated snapshot replayed through the
rollout engine), history.csv and convergence.png, the best trajectory and plots,
learning_curve.csv and .png, best_model.* and model.* snapshots, checkpoints/ for --resume and
tb/ TensorBoard logs.

--seeds 0,1,2 trains once per seed, each into --out/seed<k>/ (default --out runs/<algo>-seeds),
and assembles table.md, table.csv, summary.json and learning_curves.png from those folders. Each
seed is one unit: one after another here, or as Ray tasks with --ray (this machine's cores) or
--ray-address (a cluster; --out and --config on a file system every node reaches), --unit-cpus
each (give it the config's n_envs: the training environments run in processes of their own).
table.csv is the same either way. A seed that fails is listed, the others go on, and the command
exits with 1; --resume keeps the finished seeds, continues the checkpointed ones, retries the rest.
"""
from __future__ import annotations

from pathlib import Path

from agents.cli.options import (RawDescriptionHelpFormatter, add_fanout_arguments, add_list_argument,
                                add_progress_argument, fanout_executor)


def register(subparsers) -> None:
    from agents.policies import ALGOS
    from envs.models import MODELS

    p = subparsers.add_parser("train", help="train an SB3 PPO or SAC controller on the toss", description=__doc__,
                              formatter_class=RawDescriptionHelpFormatter)
    p.add_argument("--algo", choices=ALGOS, required=True, help="algorithm")
    environment = p.add_mutually_exclusive_group()
    environment.add_argument("--model", choices=sorted(MODELS), default=None,
                             help="arm model whose toss to learn (default arm28: Arm28Toss-v0)")
    environment.add_argument("--env", default=None, help="a Gymnasium environment id instead of --model")
    p.add_argument("--timesteps", type=int, default=None,
                   help="total decision steps (default: the config's n_timesteps)")
    p.add_argument("--seed", type=int, default=None, help="seed (default 0)")
    add_list_argument(p, "--seeds", int, default=None,
                      help="several seeds, comma-separated, e.g. 0,1,2: one training each (see below)")
    p.add_argument("--config", default=None, help="YAML config replacing agents/configs/<algo>.yaml")
    p.add_argument("--resume", action="store_true", help="continue from the last checkpoint in --out")
    p.add_argument("--n-envs", type=int, default=None, help="parallel environments (default: the config's)")
    p.add_argument("--eval-freq", type=int, default=None,
                   help="decision steps between evaluations (default: the config's)")
    p.add_argument("--model-error", type=float, default=0.0, metavar="E",
                   help="train on the model-error set (nominal, OpenSim's abrupt activation switch, every "
                        "muscle weaker and stronger by the fraction E), one model per episode (default 0)")
    add_fanout_arguments(p, "seeds of --seeds")
    add_progress_argument(p)
    p.add_argument("--out", default=None, help="run folder (default runs/<algo>, with --seeds runs/<algo>-seeds)")
    p.add_argument("--overwrite", action="store_true", help="replace the run in --out instead of refusing it")
    p.set_defaults(func=run)


def run(args) -> int:
    from agents.train import TrainOptions, train
    from envs import ENV_IDS
    from envs.records import check_output_folder

    if args.seeds is not None and args.seed is not None:
        raise ValueError("give --seed or --seeds, not both")
    if args.seeds is None and (args.ray or args.ray_address or args.unit_cpus):
        raise ValueError("--ray and --ray-address run the seeds of --seeds as Ray tasks; give --seeds")
    if args.out is not None:
        check_output_folder(args.out)
    env = args.env or ENV_IDS[args.model or "arm28"]
    out = args.out if args.out is not None or args.seeds is None else f"runs/{args.algo}-seeds"
    options = TrainOptions(algo=args.algo, env=env, timesteps=args.timesteps, seed=args.seed or 0, out=out,
                           config=args.config, resume=args.resume, n_envs=args.n_envs, eval_freq=args.eval_freq,
                           progress_bar=not args.no_progress, model_error=args.model_error, overwrite=args.overwrite)
    if args.seeds is not None:
        return _train_seeds(args, options)
    result = train(options)
    print(f"{result.method} on {result.model}: best snapshot {result.objective_mps} m/s, feasible {result.feasible}, "
          f"{result.n_rollouts} training episodes, {result.wall_s:.0f} s")
    print(f"  wrote {options.out}/result.json, learning_curve.csv/.png, best_model.zip, tb/")
    return 0


def _train_seeds(args, options) -> int:
    from agents.train_seeds import train_seeds
    from envs.tables import check_seeds

    seeds = check_seeds(args.seeds, "--seeds")
    with fanout_executor(args) as executor:
        summary = train_seeds(options, seeds, executor, progress=not args.no_progress,
                              log=lambda line: print(f"[train] {line}", flush=True))
    print((Path(options.out) / "table.md").read_text())
    print(f"wrote {options.out}/table.md, table.csv, summary.json, learning_curves.png, seed<k>/")
    return 1 if summary["failed"] else 0
