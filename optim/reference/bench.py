"""The benchmark of the toss references: wall times of (b) and (a) from scratch, and this machine's speed."""
from __future__ import annotations

import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np

from envs.rollout import RolloutEngine
from envs.task import CompiledTask, TossTask
from optim.reference.cache import Reference, cache_key, store_reference
from optim.reference.multistart import compute_reference
from optim.reference.settings import ReferenceSettings
from optim.segments import TRANSITION_EPS

def bench_reference(model: str = "arm28", settings: ReferenceSettings | None = None,
                    workers: int | None = None) -> dict:
    """Wall times (s) of references (a) and (b) computed from scratch (no cache): (b), then (a)
    with that (b) as its warm start (its time excludes (b)'s, see ``RunResult.wall_s``); and this
    machine's speed (:func:`machine_speed`), measured first, in the same run."""
    settings = ReferenceSettings() if settings is None else settings
    task = TossTask(model=model)
    compiled = task.compile()
    speed = machine_speed(compiled)
    spline = compute_reference(task, replace(settings, spline=True), workers, compiled=compiled)
    with tempfile.TemporaryDirectory() as cache:
        folder = Path(cache) / cache_key(task, replace(settings, spline=True), compiled)
        store_reference(folder, spline)
        free = compute_reference(task, replace(settings, spline=False), workers, cache, compiled=compiled)

    def summary(ref: Reference) -> dict:
        e = ref.result.extra
        return {"wall_s": ref.result.wall_s, "objective_mps": ref.result.objective_mps,
                "feasible": ref.result.feasible, "replay_relative_error": e["replay"]["relative_error"],
                "iterations_best": e["iterations"], "guesses": len(e["guesses"]), "confirmed": e["confirmed"],
                "per_guess_wall_s": [g["wall_s"] for g in e["guesses"]],
                "per_guess_search_wall_s": [g["search_wall_s"] for g in e["guesses"]],
                "per_guess_iterations": [g["iterations"] for g in e["guesses"]],
                # per IPOPT iteration, CMA-ES searches excluded, with the other solves running beside it
                "seconds_per_iteration": float(sum(g["wall_s"] - g["search_wall_s"] for g in e["guesses"])
                                               / max(1, sum(g["iterations"] for g in e["guesses"]))),
                "spread": e["spread"]}

    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"model": model, "cores": os.cpu_count(), "load_average": load, "workers": workers,
            "machine_speed": speed, "spline_b": summary(spline), "free_a": summary(free), "goal_spline_b_s": 30.0,
            "spline_b_meets_goal": spline.result.wall_s <= 30.0}


def machine_speed(compiled: CompiledTask, calls: int = 2000, rollouts: int = 10) -> dict:
    """This machine's speed on the task, one core, best of three: one transition derivative as the
    solves take it (``mjd_transitionFD``, forward differences, state columns) and one whole toss
    rollout at the static excitations. The solves' time scales with them, so they set a reference
    time measured elsewhere against this one."""
    m, d = compiled.model, mujoco.MjData(compiled.model)
    mujoco.mj_setState(m, d, compiled.initial_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d.ctrl[: compiled.n_muscles] = compiled.initial_activation
    A = np.empty((2 * m.nv + m.na, 2 * m.nv + m.na))
    excitations = np.tile(compiled.initial_activation, (rollouts, compiled.n_controls, 1))
    derivative, rollout = [], []
    with RolloutEngine(compiled, nthread=1) as engine:
        for _ in range(3):
            start = time.perf_counter()
            for _ in range(calls):
                mujoco.mjd_transitionFD(m, d, TRANSITION_EPS["forward"], False, A, None, None, None)
            derivative.append((time.perf_counter() - start) / calls)
            start = time.perf_counter()
            engine.simulate(excitations)
            rollout.append((time.perf_counter() - start) / rollouts)
    return {"transition_derivative_us": 1e6 * min(derivative), "toss_rollout_ms": 1e3 * min(rollout)}
