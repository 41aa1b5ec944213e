"""One toss rollout from given excitations, written as a run folder (``predkin simulate``)."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from optim.result import RunResult


def simulation_excitations(task, constant: float | None = None, path=None) -> tuple[np.ndarray, str]:
    """(excitations, what they are) for the compiled ``task``: the same ``constant`` for every muscle
    throughout, or read from ``path`` (CSV or OpenSim controls .sto), or else the static-pose
    activations, which hold the start pose. ValueError for a constant outside [0, 1]."""
    from envs.trajectory import read_excitations

    if constant is not None:
        if not (np.isfinite(constant) and 0.0 <= constant <= 1.0):
            raise ValueError(f"--constant must be in [0, 1], got {constant}")
        return np.full((task.n_controls, task.n_muscles), constant), f"constant {constant}"
    if path is not None:
        return read_excitations(path, task), str(path)
    return task.static_excitations(), "static-pose activations (holds the start pose)"


def simulate_run(task, excitations: np.ndarray, source: str, out, overwrite: bool = False) -> tuple[RunResult, dict]:
    """Roll the compiled ``task`` out under ``excitations`` into the run folder ``out``
    (``envs.records.run_folder``: refused if it holds another run unless ``overwrite``):
    config.json, result.json (``optim.result.write_run``; ``extra``: the excitations' ``source``
    and the rollout's ``failure``, None if it ran through), the trajectory (CSV, .mot, .sto) and
    its plots -> (the record, the written paths by kind)."""
    from envs.records import run_folder
    from envs.rollout import RolloutEngine
    from optim.result import run_config, write_run

    with run_folder(out, run_config("simulate", task, {"excitations": source}), overwrite):
        with RolloutEngine(task) as engine:
            start = time.perf_counter()
            rollouts = engine.simulate(excitations)
            wall = time.perf_counter() - start
        failure = rollouts.metrics.record(0)["failure"]
        result = RunResult.from_rollout("simulate", task, rollouts, seed=None, n_rollouts=1, wall_s=wall,
                                        status="simulated" if failure is None else "failed",
                                        extra={"excitations": source, "failure": failure})
        paths = write_run(Path(out), result, task, rollouts)
    return result, paths
