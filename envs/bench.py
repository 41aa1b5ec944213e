"""``predkin bench``: speed figures, printed and written to ``bench.json`` (not timed tests).

Suite ``collocation``: the report's pendulum by direct collocation (analytic and MuJoCo-numeric
derivatives, T = 1 and 3 s; ``optim.pendulum.bench_pendulum``), and the toss references (b) and
(a) of ``--model`` solved from scratch, without the cache (``optim.reference.bench.bench_reference``;
``--no-reference`` skips them).

Suite ``shooting``: every shooting method on the default Arm28 toss from the static pose, best
feasible objective, rollouts and wall time (``optim.bench_shooting``; ``--max-rollouts``,
``--seeds``; the fractions are of the spline-constrained reference (b), taken from the
reference cache, or ``--reference`` m/s).

Suite ``rl``: PPO (``--algo``) trained on Arm28Toss-v0, steps per second, the learning curve and
the final deterministic objective (``agents.bench_rl``; ``--timesteps``, ``--reference``).

Suite ``engine`` (default): 2-s toss rollouts per second through the engine on all cores; the same
model stepped by bare ``mujoco.rollout`` with precomputed controls into preallocated buffers (the
limit on this machine); their ratio; environment steps per second; and, where opensim is
installed, OpenSim's 2-s forward simulation of the same model and the speed ratio; and the other
muscle model (compliant ``thelen`` or ``rigid``) on the same excitations, with the ratio of their
wall times. Engine, bare and other-model runs are interleaved (A B C A B C ...): figures are the
best of ``--repeats`` (at least 3), the ratios of medians are reported beside the ratios of bests,
so ratios compare like with like on a shared machine.
"""
from __future__ import annotations

import os
import time

import numpy as np

SUITES = ("engine", "collocation", "shooting", "rl")


def register(subparsers):
    p = subparsers.add_parser("bench", help="speed benchmarks; prints figures and writes bench.json",
                              description=__doc__)
    p.add_argument("--suite", choices=SUITES, default="engine", help="which benchmark (default engine)")
    p.add_argument("--model", default="arm28", help="arm model (default arm28)")
    p.add_argument("--batch", type=int, default=64, help="rollouts per batch (default 64)")
    p.add_argument("--repeats", type=int, default=3, help="take the best of this many runs (default 3)")
    p.add_argument("--threads", type=int, default=None, help="rollout threads (default: all cores)")
    p.add_argument("--no-opensim", action="store_true", help="skip the OpenSim comparison")
    p.add_argument("--max-rollouts", type=int, default=3000, help="shooting: rollout budget per method (default 3000)")
    p.add_argument("--seeds", default="0,1,2", help="shooting: seeds of the stochastic methods (default 0,1,2)")
    p.add_argument("--reference", type=float, default=None,
                   help="shooting/rl: the spline-constrained reference in m/s, for the fractions "
                        "(default: reference (b) from the cache, computed if missing)")
    p.add_argument("--no-reference", action="store_true", help="collocation: skip the arm references")
    p.add_argument("--algo", choices=("ppo", "sac"), default="ppo", help="rl: algorithm (default ppo)")
    p.add_argument("--timesteps", type=int, default=None, help="rl: training steps (default: the config's)")
    p.add_argument("--out", default="runs/bench", help="output folder (default runs/bench)")
    p.set_defaults(func=run)


def smooth_random_excitations(task, batch: int, seed: int = 0) -> np.ndarray:
    """Cubic splines through 5 random knots per muscle (first knot: the static activations)."""
    from scipy.interpolate import CubicSpline

    rng = np.random.default_rng(seed)
    knots = rng.uniform(0.0, 0.6, (batch, 5, task.n_muscles))
    knots[:, 0] = task.initial_activation
    spline = CubicSpline(np.linspace(0.0, task.task.duration, 5), knots, axis=1)
    return np.clip(spline(task.control_times[:-1]), 0.0, 1.0)


def _interleaved(fns: dict, repeats: int) -> dict:
    """Wall times of each callable, run in turn (A B A B ...) ``repeats`` times: name -> (min, median)."""
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: (float(np.min(t)), float(np.median(t))) for name, t in times.items()}


def _best_time(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def bench_engine(model: str = "arm28", batch: int = 64, repeats: int = 3, threads: int | None = None,
                 opensim: bool = True) -> dict:
    import gymnasium as gym
    import mujoco

    import envs  # noqa: F401 - registers the environments
    from envs.rollout import RolloutEngine
    from envs.task import TossTask

    if batch < 1 or repeats < 1:
        raise ValueError("--batch and --repeats must be >= 1")
    task = TossTask(model=model).compile()
    engine = RolloutEngine(task, nthread=threads)
    exc = smooth_random_excitations(task, batch)
    other = "rigid" if task.task.muscle == "thelen" else "thelen"
    other_engine = RolloutEngine(TossTask(model=model, muscle=other).compile(), nthread=threads)

    # Bare mujoco.rollout: controls precomputed, outputs preallocated, no checks, no metrics.
    ctrl = engine.controls(exc)
    state0 = np.tile(task.initial_state, (batch, 1))
    state = np.empty((batch, engine.n_steps, state0.shape[1]))
    sensordata = np.empty((batch, engine.n_steps, task.model.nsensordata))
    models = [task.model] * batch

    def bare():
        engine._pool.rollout(models, engine._datas, state0, ctrl, state=state, sensordata=sensordata,
                             skip_checks=True, nstep=engine.n_steps, initial_warmstart=None)

    timed = _interleaved({"engine": lambda: engine.simulate(exc), "bare": bare,
                          "other": lambda: other_engine.simulate(exc)}, max(repeats, 3))
    engine_s, bare_s = timed["engine"][0], timed["bare"][0]
    other_engine.close()

    env = gym.make(f"{model.capitalize()}Toss-v0")
    env.reset(seed=0)
    actions = exc[0]

    def episode():
        env.reset()
        for a in actions:
            env.step(a)

    env_s = _best_time(episode, repeats)
    result = {
        "suite": "engine", "model": model, "batch": batch, "threads": engine.nthread,
        "physics_steps_per_rollout": engine.n_steps, "timestep_s": task.model.opt.timestep,
        "integrator": task.task.integrator,
        "muscle": task.task.muscle,
        "engine_rollouts_per_s": batch / engine_s, "bare_rollouts_per_s": batch / bare_s,
        "engine_vs_bare_ratio": bare_s / engine_s,
        "engine_vs_bare_ratio_median": timed["bare"][1] / timed["engine"][1],
        f"{task.task.muscle}_rollouts_per_s": batch / engine_s, f"{other}_rollouts_per_s": batch / timed["other"][0],
        "compliant_vs_rigid_time_ratio": (timed["engine"][1] / timed["other"][1] if other == "rigid"
                                          else timed["other"][1] / timed["engine"][1]),
        "env_steps_per_s": len(actions) / env_s,
        "env_physics_steps_per_s": len(actions) * task.n_substeps / env_s,
        "cores": os.cpu_count(), "mujoco": mujoco.__version__, "numpy": np.__version__,
        "opensim_rollout_s": None, "speedup_vs_opensim": None,
    }
    engine.close()
    if opensim:
        result.update(_bench_opensim(task, exc[0], result["engine_rollouts_per_s"]))
        if result.get("opensim_rollout_s"):
            from envs.mjcf import MUSCLE_MODELS

            for muscle in MUSCLE_MODELS:
                result[f"{muscle}_speedup_vs_opensim"] = result["opensim_rollout_s"] * result[f"{muscle}_rollouts_per_s"]
    return result


def _bench_opensim(task, excitation, engine_rollouts_per_s) -> dict:
    try:
        import opensim
    except ImportError:
        return {"opensim": "not installed"}
    from envs.opensim_model import forward_simulate_opensim

    run = forward_simulate_opensim(task, excitation)
    return {"opensim": opensim.__version__, "opensim_rollout_s": run.wall_s,
            "speedup_vs_opensim": run.wall_s * engine_rollouts_per_s}


def _spline_reference(args, model: str) -> float:
    """``--reference``, else the objective of reference (b) of ``model``'s default toss."""
    if args.reference is not None:
        return args.reference
    from envs.task import TossTask
    from optim.reference.multistart import reference
    from optim.reference.settings import ReferenceSettings

    return reference(TossTask(model=model), ReferenceSettings(spline=True)).result.objective_mps


def run(args) -> int:
    from envs.records import check_output_folder, write_json

    check_output_folder(args.out)

    if args.suite == "engine":
        result = bench_engine(args.model, args.batch, args.repeats, args.threads, opensim=not args.no_opensim)
    elif args.suite == "collocation":
        from optim.pendulum import bench_pendulum

        result = {"suite": "collocation", **bench_pendulum(repeats=args.repeats)}
        if not args.no_reference:
            from optim.reference.bench import bench_reference

            result["reference"] = bench_reference(args.model)
    elif args.suite == "shooting":
        from optim.bench_shooting import DEFAULT_METHODS, bench_shooting

        seeds = tuple(int(s) for s in args.seeds.split(","))
        reference_mps = _spline_reference(args, "arm28")
        result = bench_shooting(DEFAULT_METHODS, args.max_rollouts, seeds, reference_mps, out=args.out)
    else:
        from agents.bench_rl import bench_rl

        result = bench_rl(args.algo, args.timesteps, out=args.out, reference=_spline_reference(args, "arm28"),
                          progress_bar=True)
    path = write_json(f"{args.out}/bench.json", result)
    width = max(len(k) for k in result)
    for key, value in result.items():
        shown = f"{value:.4g}" if isinstance(value, float) else value
        if isinstance(value, list):
            shown = f"{len(value)} entries (see bench.json)"
        print(f"{key:<{width}}  {shown}")
    print(f"wrote {path}")
    return 0
