"""The engine benchmark (``predkin bench``, suite ``engine``): 2-s toss rollouts per second through
the engine on all cores; the same model stepped by bare ``mujoco.rollout`` with precomputed
controls into preallocated buffers (the limit on this machine); their ratio; environment steps
per second; and, where opensim is installed, OpenSim's 2-s forward simulation of the same model
and the speed ratio; and the other muscle model (compliant ``thelen`` or ``rigid``) on the same
excitations, with the ratio of their wall times. The engine, bare, other-model and OpenSim runs
are interleaved (A B C D A B C D ...), ``repeats`` times (at least 3): each side's minimum and
median time are in ``times_s``, figures are of the minimum, and each ratio is given of the minima
and of the medians (``..._median``), so ratios compare like with like on a shared machine. Also
the smooth random excitations other checks share, and :func:`interleaved`, which the other
speed comparisons time by.
"""
from __future__ import annotations

import os
import time

import numpy as np


def smooth_random_excitations(task, batch: int, seed: int = 0) -> np.ndarray:
    """Cubic splines through 5 random knots per muscle (first knot: the static activations)."""
    from scipy.interpolate import CubicSpline

    rng = np.random.default_rng(seed)
    knots = rng.uniform(0.0, 0.6, (batch, 5, task.n_muscles))
    knots[:, 0] = task.initial_activation
    spline = CubicSpline(np.linspace(0.0, task.task.duration, 5), knots, axis=1)
    return np.clip(spline(task.control_times[:-1]), 0.0, 1.0)


def interleaved(fns: dict, repeats: int, own_time: tuple = ()) -> dict:
    """Wall times of each callable, run in turn (A B A B ...) ``repeats`` times: name -> {"min",
    "median", "repeats"} (s). The callables named in ``own_time`` return their own time (s): that
    of the part of their work they measure."""
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            own = fn()
            times[name].append(float(own) if name in own_time else time.perf_counter() - start)
    return {name: {"min": float(np.min(t)), "median": float(np.median(t)), "repeats": repeats}
            for name, t in times.items()}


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

    # The other muscle model's engine is timed under its model's name ("rigid" beside the default).
    sides = {"engine": lambda: engine.simulate(exc), "bare": bare, other: lambda: other_engine.simulate(exc)}
    opensim_version = _opensim_version() if opensim else None
    if opensim_version:
        from envs.opensim_model import forward_simulate_opensim

        sides["opensim"] = lambda: forward_simulate_opensim(task, exc[0]).wall_s  # its integration, as timed there
    timed = interleaved(sides, max(repeats, 3), own_time=("opensim",))
    engine_s, bare_s = timed["engine"]["min"], timed["bare"]["min"]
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
        "engine_vs_bare_ratio_median": timed["bare"]["median"] / timed["engine"]["median"],
        f"{task.task.muscle}_rollouts_per_s": batch / engine_s,
        f"{other}_rollouts_per_s": batch / timed[other]["min"],
        "compliant_vs_rigid_time_ratio": _compliant_vs_rigid(timed, other, "min"),
        "compliant_vs_rigid_time_ratio_median": _compliant_vs_rigid(timed, other, "median"),
        "env_steps_per_s": len(actions) / env_s,
        "env_physics_steps_per_s": len(actions) * task.n_substeps / env_s,
        "cores": os.cpu_count(), "mujoco": mujoco.__version__, "numpy": np.__version__,
        "opensim": (opensim_version or "not installed") if opensim else "not run",
        "opensim_rollout_s": None, "speedup_vs_opensim": None, "times_s": timed,
    }
    engine.close()
    if opensim_version:
        # OpenSim's one rollout against the engine's share of a batch per rollout, minima and medians.
        for stat, suffix in (("min", ""), ("median", "_median")):
            per_rollout = {name: timed[name][stat] / batch for name in ("engine", other)}
            result[f"opensim_rollout_s{suffix}"] = timed["opensim"][stat]
            result[f"speedup_vs_opensim{suffix}"] = timed["opensim"][stat] / per_rollout["engine"]
            result[f"{task.task.muscle}_speedup_vs_opensim{suffix}"] = result[f"speedup_vs_opensim{suffix}"]
            result[f"{other}_speedup_vs_opensim{suffix}"] = timed["opensim"][stat] / per_rollout[other]
    return result


def _compliant_vs_rigid(timed: dict, other: str, stat: str) -> float:
    """The compliant model's time over the rigid one's (``stat`` of each side)."""
    compliant, rigid = ("engine", other) if other == "rigid" else (other, "engine")
    return timed[compliant][stat] / timed[rigid][stat]


def _opensim_version() -> str | None:
    try:
        import opensim
    except ImportError:
        return None
    return opensim.__version__
