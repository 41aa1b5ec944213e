"""The engine benchmark (``predkin bench``, suite ``engine``): 2-s toss rollouts per second through
the engine on all cores; the same model stepped by bare ``mujoco.rollout`` with precomputed
controls into preallocated buffers (the limit on this machine); their ratio; environment steps
per second; and, where opensim is installed, OpenSim's 2-s forward simulation of the same model
and the speed ratio; and the other muscle model (compliant ``thelen`` or ``rigid``) on the same
excitations, with the ratio of their wall times. Engine, bare and other-model runs are
interleaved (A B C A B C ...): figures are the best of ``repeats`` (at least 3), the ratios of
medians are reported beside the ratios of bests, so ratios compare like with like on a shared
machine. Also the smooth random excitations other checks share.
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
