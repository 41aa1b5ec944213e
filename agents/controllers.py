"""Controller kinds beyond learned policies, for ``predkin evaluate``, ``render`` and ``compare``.

A run folder is read only once its run completed (``envs.records.require_complete``).

- ``params``: a run folder (or its ``result.json``) whose record holds a spline parameter vector
  (IPOPT, SLSQP, CMA-ES, PSO, the spline-constrained collocation reference); the task comes from
  the folder's ``config.json``, the number of knots from the vector's length.
- ``trajectory``: a run folder with ``trajectory.csv`` and ``config.json`` but no parameters (e.g.
  the free-excitation collocation reference): its excitation columns, as applied.
- ``excitations``: a CSV (``time`` plus one column per muscle, OpenSim names) or an OpenSim
  controls ``.sto``; the model is the one whose muscles the columns name.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from agents.evaluate import Controller, Loader, register_loader
from envs.models import MODELS
from envs.records import read_json, require_complete
from envs.task import TossTask


def _record_path(path: Path) -> Path:
    return path / "result.json" if path.is_dir() else path


def _task_of(folder: Path) -> TossTask:
    config = folder / "config.json"
    if not config.exists():
        raise FileNotFoundError(f"{folder}: no config.json to say which task this run solved")
    task = read_json(config).get("task")
    if not isinstance(task, dict):
        raise ValueError(f"{config} has no 'task' object to say which task this run solved")
    return TossTask.from_dict(task)


def _knots_of(folder: Path) -> int:
    """The spline knots per muscle of the run in ``folder`` (its config's options; 5 by default)."""
    from optim.spline import SplineParameterization

    options = read_json(folder / "config.json").get("options")
    n_knots = options.get("n_knots") if isinstance(options, dict) else None
    if n_knots is None:
        return SplineParameterization.__dataclass_fields__["n_knots"].default
    if isinstance(n_knots, bool) or not isinstance(n_knots, int) or n_knots < 2:
        raise ValueError(f"{folder / 'config.json'}: n_knots must be an integer >= 2, got {n_knots!r}")
    return n_knots


def _has_params(path: Path) -> bool:
    record = _record_path(path)
    if record.name != "result.json" or not record.exists():
        return False
    return read_json(record).get("params") is not None


def _tiled(excitations: np.ndarray):
    return lambda episodes, seed: np.repeat(excitations[None], episodes, axis=0)


def _load_params(path: Path) -> Controller:
    from optim.spline import SplineParameterization

    record_path = _record_path(path)
    require_complete(record_path.parent)
    record = read_json(record_path)
    if not isinstance(record.get("method"), str):
        raise ValueError(f"{record_path} has no 'method' naming what made it")
    task = _task_of(record_path.parent)
    compiled = task.compile()
    params = np.asarray(record["params"], dtype=float)
    n_knots = _knots_of(record_path.parent)
    expected = compiled.n_muscles * (n_knots - 1)
    if params.ndim != 1 or params.size != expected:
        raise ValueError(f"{record_path}: {params.size} parameters, but its run's {n_knots}-knot spline over "
                         f"{compiled.n_muscles} muscles has {expected} (the first knot of each muscle is its "
                         "start activation)")
    if not np.all(np.isfinite(params)):
        raise ValueError(f"{record_path}: the parameters are not all finite")
    spline = SplineParameterization(compiled, n_knots=n_knots)
    return Controller(kind="params", method=record["method"], task=task, source=str(path),
                      excitations=_tiled(spline.excitations(params)[0]), seed=record.get("seed"),
                      n_rollouts=int(record.get("n_rollouts") or 0), wall_s=float(record.get("wall_s") or 0.0),
                      extra={"n_knots": spline.n_knots})


def _is_trajectory_run(path: Path) -> bool:
    return path.is_dir() and (path / "trajectory.csv").exists() and (path / "config.json").exists()


def _load_trajectory(path: Path) -> Controller:
    require_complete(path)
    task = _task_of(path)
    compiled = task.compile()
    from envs.trajectory import read_trajectory_table

    header, table = read_trajectory_table(path / "trajectory.csv")
    try:
        columns = [header.index(f"{m}_excitation") for m in compiled.muscles]
    except ValueError:
        raise ValueError(f"{path}/trajectory.csv has no excitation column for every muscle") from None
    if table.shape[0] != compiled.n_controls + 1:
        raise ValueError(f"{path}/trajectory.csv has {table.shape[0]} rows, the task {compiled.n_controls + 1}")
    excitations = table[:-1, columns]
    if (path / "excitations.npy").exists():  # exact, where the CSV holds 10 significant digits (a reference)
        excitations = np.load(path / "excitations.npy")
        if excitations.shape != (compiled.n_controls, compiled.n_muscles):
            raise ValueError(f"{path}/excitations.npy holds {excitations.shape} excitations, the task "
                             f"{(compiled.n_controls, compiled.n_muscles)}")
    record = read_json(path / "result.json") if (path / "result.json").exists() else {}
    return Controller(kind="trajectory", method=record.get("method", path.name), task=task, source=str(path),
                      excitations=_tiled(excitations), seed=record.get("seed"),
                      n_rollouts=int(record.get("n_rollouts") or 0), wall_s=float(record.get("wall_s") or 0.0))


def _is_excitation_file(path: Path) -> bool:
    return path.is_file() and path.suffix in (".csv", ".sto") and path.name != "trajectory.csv"


def _load_excitations(path: Path) -> Controller:
    from envs.trajectory import excitation_columns, read_excitations

    header = set(excitation_columns(path))
    model = next((name for name, d in MODELS.items() if set(d.muscle_names) == header - {"time"}), None)
    if model is None:
        raise ValueError(f"{path}: its columns {sorted(header)} name the muscles of no model "
                         f"({ {n: list(d.muscle_names) for n, d in MODELS.items()} })")
    task = TossTask(model=model)
    excitations = read_excitations(path, task.compile())
    return Controller(kind="excitations", method="excitations", task=task, source=str(path),
                      excitations=_tiled(excitations))


register_loader(Loader("params", "a run folder or result.json holding a spline parameter vector", _has_params,
                       _load_params))
register_loader(Loader("trajectory", "a run folder with trajectory.csv and config.json", _is_trajectory_run,
                       _load_trajectory))
register_loader(Loader("excitations", "a CSV (time + one column per muscle) or an OpenSim controls .sto",
                       _is_excitation_file, _load_excitations))
