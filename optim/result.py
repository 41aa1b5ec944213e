"""The one result record of every single-method run (simulation, optimizers, references,
collocation, learned controllers, the report's pendulum and HS051) and its run folder.

A run folder ``runs/<name>/`` holds ``config.json`` (written before the run), ``status.json``
(``envs.records``: running, interrupted or complete), ``result.json`` (:class:`RunResult`, written
by :func:`write_run`), ``history.csv`` (rollouts against the best feasible objective so far), the
best trajectory (``envs.trajectory``: CSV, .mot, .sto) and PNG plots: convergence, joint angles,
excitations and activations, muscle lengths. Studies of several runs write ``summary.json`` instead.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from envs.plotting import pyplot, save_figure
from envs.records import atomic_write, config_digest, machine_info, write_json
from envs.rollout import Rollouts
from envs.task import CompiledTask, TossTask


@dataclass
class RunResult:
    """What every method reports; the metrics come from ``CompiledTask.metrics`` of its best rollout."""

    method: str
    model: str
    seed: int | None
    objective_mps: float | None
    constraints: dict
    violation: float | None
    feasible: bool
    n_rollouts: int
    """Full 2-s rollouts (or environment episodes) the method used."""
    wall_s: float
    status: str
    n_unique: int | None = None
    """Distinct parameter vectors evaluated (shooting methods)."""
    params: list | None = None
    """Best parameter vector (spline methods), for ``predkin evaluate``."""
    extra: dict = field(default_factory=dict)
    """Method-specific numbers: iterations, IPOPT status, call counts, cost, ..."""
    variants: dict | None = None
    """A robust task's metrics on each model of its model-error set (name -> objective_mps,
    violation, feasible); the record's own metrics are their worst case. None: one model."""

    @classmethod
    def of_problem(cls, method: str, model: str, violation: float, feasible: bool, wall_s: float, status: str,
                   extra: dict) -> "RunResult":
        """The record of a solve that is not an arm toss (:func:`problem_config`'s: the report's
        pendulum, HS051): no toss metrics (objective_mps None, constraints empty, no rollouts);
        ``violation`` and ``feasible`` are its own NLP's (largest constraint violation, IPOPT's
        success), its numbers in ``extra``."""
        return cls(method=method, model=model, seed=None, objective_mps=None, constraints={}, violation=violation,
                   feasible=feasible, n_rollouts=0, wall_s=wall_s, status=status, extra=extra)

    @classmethod
    def from_rollout(cls, method: str, task: CompiledTask, rollouts: Rollouts, i: int = 0, **fields) -> "RunResult":
        m = rollouts.metrics.record(i)
        variants = None
        if rollouts.variant_metrics is not None:
            variants = {name: {k: v for k, v in vm.record(i).items() if k in ("objective_mps", "violation", "feasible")}
                        for name, vm in rollouts.variant_metrics.items()}
        return cls(method=method, model=task.task.model, objective_mps=m["objective_mps"],
                   constraints=m["constraints"], violation=m["violation"], feasible=m["feasible"],
                   variants=variants, **fields)

    def rank(self) -> tuple:
        """:func:`rank` of this record."""
        return rank({"feasible": self.feasible, "objective_mps": self.objective_mps, "violation": self.violation})

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, record: dict) -> "RunResult":
        """The record of a result.json; keys that are not fields (an earlier release's additions) are left out."""
        return cls(**{k: v for k, v in record.items() if k in cls.__dataclass_fields__})


def rank(record) -> tuple:
    """The one order of tosses (a training run's evaluations, a controller's episodes, a comparison's
    runs, a reference's candidate replays and solves), as a sort key: feasible ones first, by
    objective; infeasible ones by objective - 10 * violation; a numerical failure (objective None)
    last. ``record`` maps ``feasible``, ``objective_mps`` and ``violation`` (a metrics record)."""
    if record["feasible"]:
        return (1, record["objective_mps"])
    if record["objective_mps"] is None:
        return (0, -np.inf)
    return (0, record["objective_mps"] - 10.0 * record["violation"])


def replays_to(recorded_mps: float | None, replayed_mps: float | None) -> bool:
    """Whether a stored objective is what its controller replays to now, to round-off: a stored run
    that no longer does was made with another model or task."""
    return (recorded_mps is not None and replayed_mps is not None
            and abs(replayed_mps - recorded_mps) <= 1e-9 * max(1.0, abs(recorded_mps)))


def write_history(path, history) -> Path:
    """``history``: rows (n_rollouts, best feasible objective so far or NaN, best objective of any kind)."""
    rows = np.asarray(history, dtype=float).reshape(-1, 3)
    return atomic_write(path, lambda tmp: np.savetxt(tmp, rows, delimiter=",", comments="", fmt="%.10g",
                                                     header="n_rollouts,best_feasible_mps,best_any_mps"))


def read_history(path) -> np.ndarray | None:
    """The rows :func:`write_history` wrote to ``path``; None if there is no such file."""
    path = Path(path)
    return np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2) if path.exists() else None


def plot_convergence(path, history, title: str) -> Path:
    plt = pyplot()

    rows = np.asarray(history, dtype=float).reshape(-1, 3)
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(rows[:, 0], rows[:, 2], color="0.6", lw=1, label="best objective (any)")
    ax.plot(rows[:, 0], rows[:, 1], color="C0", lw=2, label="best feasible objective")
    ax.set_xlabel("rollouts")
    ax.set_ylabel("hand vertical velocity at T (m/s)")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    return Path(path)


def run_config(method: str, task: CompiledTask | TossTask, options: dict) -> dict:
    """What ``config.json`` holds: the method, the task, the method's options and the machine."""
    task = task.task if isinstance(task, CompiledTask) else task
    return {"method": method, "task": task.to_dict(), "options": options, "machine": machine_info()}


def problem_config(model: str, options: dict) -> dict:
    """The config.json of a collocation run that is not an arm toss (no task): the report's
    pendulum, HS051."""
    return {"method": f"collocation/{model}", "model": model, "options": options, "machine": machine_info()}


def write_config(out_dir, method: str, task: CompiledTask, options: dict) -> Path:
    """``config.json`` with its digest (``envs.records.config_digest``), written before the run starts;
    commands that own their run folder go through ``envs.records.start_run`` instead."""
    config = run_config(method, task, options)
    return write_json(Path(out_dir) / "config.json", {**config, "digest": config_digest(config)})


def write_run(out_dir, result: RunResult, task: CompiledTask | None = None, best: Rollouts | None = None,
              history=None, best_index: int = 0) -> dict[str, Path]:
    """Write ``result.json`` (the one writer of every single-method run's record), ``history.csv``
    (if ``history`` has rows), the trajectory of ``best``'s rollout ``best_index`` on ``task`` and
    the plots into ``out_dir`` -> the written paths by kind."""
    from envs.trajectory import write_trajectory

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"result": write_json(out / "result.json", result.to_dict())}
    if history is not None and len(history):
        paths["history"] = write_history(out / "history.csv", history)
        paths["plot_convergence"] = plot_convergence(out / "convergence.png", history,
                                                     f"{result.method} on {result.model}")
    if best is not None:
        paths.update(write_trajectory(task, best, out, i=best_index))
    return paths
