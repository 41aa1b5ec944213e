"""Cached toss references: the :class:`Reference` record and its cache entries.

An entry ``<cache>/<model>-<free|spline>-<hash>/`` (:func:`cache_key`: hash of the task dict, the
compiled model, the start state, the settings and ``VERSION``) holds ``result.json``,
``excitations.npy``, the trajectory files and ``digests.json`` (the SHA-256 of each of them). An
entry whose files do not match their digests, or whose replay no longer gives its objective, is not
returned (:func:`load_reference`; one line on stderr says so); an entry appears and is replaced by
one rename (:func:`store_reference`), so a reader never sees half of one, and of concurrent writers
the last complete write wins. ``optim.reference.multistart.reference`` looks entries up and stores
them.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import uuid
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import mujoco
import numpy as np

from envs.records import atomic_write, read_json, user_cache
from envs.rollout import RolloutEngine, Rollouts
from envs.task import CompiledTask, TossTask
from optim.result import RunResult, replays_to, write_config, write_run
from optim.reference.settings import VERSION, ReferenceSettings

DEFAULT_CACHE = user_cache("reference")
"""Where ``reference`` keeps its entries unless told otherwise: ``$PREDKIN_CACHE/reference``, else
the user's cache directory (``envs.records.user_cache``; read when this module is imported)."""
BEATEN_TOL = 1e-3
"""Relative margin by which a feasible toss of the same spline space must beat reference (b) to
show that the reference solve missed its optimum (below it: solver tolerances)."""
DIGESTS = "digests.json"
"""A cache entry's file -> SHA-256 of its content, for every other file of the entry."""


@dataclass
class Reference:
    """A reference: the record, its replay through the engine, the excitations, where it lives."""

    result: RunResult
    rollouts: Rollouts
    excitations: np.ndarray
    task: CompiledTask
    """The compiled task the rollouts were simulated on."""
    path: Path | None = None
    from_cache: bool = False
    runs: list | None = None
    """The solves of a freshly computed reference (``optim.reference.multistart.Solve``); None from the cache."""

    @property
    def params(self) -> np.ndarray | None:
        return None if self.result.params is None else np.asarray(self.result.params)


def model_digest(model: mujoco.MjModel) -> str:
    """sha256 of the compiled model (MJB bytes): a change to the model generator changes the key."""
    buffer = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return hashlib.sha256(buffer.tobytes()).hexdigest()


def cache_key(task: TossTask, settings: ReferenceSettings, compiled: CompiledTask | None = None) -> str:
    """``<model>-<free|spline>-<12 hex of sha256(task dict, compiled model, start state, settings,
    VERSION)>``; ``compiled``: the caller's compilation of ``task``, if it has one. The start state
    is in the key because the open-loop toss is unstable: a start moved at the 1e-8 level (another
    static-pose solve) no longer replays a reference's objective."""
    compiled = task.compile() if compiled is None else compiled
    start = hashlib.sha256(np.ascontiguousarray(compiled.initial_state).tobytes()).hexdigest()
    blob = json.dumps({"task": task.to_dict(), "model_digest": model_digest(compiled.model), "start_digest": start,
                       "settings": asdict(settings), "version": VERSION}, sort_keys=True, default=str)
    digest = hashlib.sha256(blob.encode()).hexdigest()[:12]
    return f"{task.model}-{'spline' if settings.spline else 'free'}-{digest}"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _entry_fault(folder: Path) -> str | None:
    """What is wrong with the cache entry in ``folder`` (its files against their digests), or None."""
    try:
        digests = read_json(folder / DIGESTS)
    except FileNotFoundError:
        return f"has no {DIGESTS}"
    except ValueError as err:
        return str(err)
    for name in ("result.json", "excitations.npy"):
        if name not in digests:
            return f"{DIGESTS} lists no {name}"
    for name, digest in digests.items():
        if not (folder / name).is_file():
            return f"is missing {name}"
        if _sha256(folder / name) != digest:
            return f"{name} does not match its digest (changed or truncated)"
    return None


def load_reference(folder: Path | str, task: TossTask, compiled: CompiledTask | None = None) -> Reference | None:
    """The reference stored in ``folder``, replayed; None if absent, if its files do not match their
    digests or if the replay disagrees (the last two say so in one line on stderr).
    ``compiled``: the caller's compilation of ``task``, if it has one."""
    folder = Path(folder)
    if not folder.exists():
        return None
    fault = _entry_fault(folder)
    if fault is not None:
        print(f"predkin: reference cache entry {folder} {fault}; recomputing it", file=sys.stderr)
        return None
    record = read_json(folder / "result.json")
    excitations = np.load(folder / "excitations.npy")
    compiled = task.compile() if compiled is None else compiled
    engine = RolloutEngine(compiled)
    try:
        rollouts = engine.simulate(excitations[None])
    finally:
        engine.close()
    if not replays_to(record.get("objective_mps"), rollouts.metrics.record(0)["objective_mps"]):
        print(f"predkin: reference cache entry {folder} no longer replays to its objective "
              f"{record.get('objective_mps')} m/s (the model changed); recomputing it", file=sys.stderr)
        return None
    return Reference(RunResult.from_dict(record), rollouts, excitations, compiled, folder, from_cache=True)


def _write_entry(folder: Path | str, ref: Reference) -> dict[str, Path]:
    """config.json (task, settings), result.json (the reference's RunResult), trajectory, plots and
    the exact excitations (excitations.npy)."""
    def save(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # np.save to a path would add its own suffix
            np.save(f, ref.excitations)

    write_config(folder, ref.result.method, ref.task, ref.result.extra["settings"])
    paths = write_run(folder, ref.result, ref.task, ref.rollouts)
    return {**paths, "excitations": atomic_write(Path(folder) / "excitations.npy", save)}


def succeeded(result: RunResult) -> bool:
    """Whether a reference's record is a solution: feasible, and its replay reproduces the method's
    own objective (``extra['replay']``)."""
    return bool(result.feasible and result.extra["replay"]["within_tolerance"])


def write_reference_run(folder: Path | str, ref: Reference) -> dict[str, Path]:
    """A run folder of the reference (the files of its cache entry but the digests),
    ``predkin evaluate`` and ``predkin render`` take it like any run folder, its exact excitations
    from ``excitations.npy``; its result.json's ``extra`` also says where the entry is (``cache``:
    its folder, None if not stored; ``from_cache``: whether it was read from there) and whether it
    ``succeeded`` (:func:`succeeded`)."""
    extra = {**ref.result.extra, "cache": None if ref.path is None else str(ref.path), "from_cache": ref.from_cache,
             "success": succeeded(ref.result)}
    return _write_entry(folder, replace(ref, result=replace(ref.result, extra=extra)))


def store_reference(folder: Path, ref: Reference) -> Path:
    """Write the entry into a temporary sibling with its digests, then rename it into place; an
    existing entry is renamed aside first and removed, so ``folder`` holds one whole entry or none,
    and of concurrent writers the last complete write wins."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}-", dir=folder.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp's 0700 would hide the cache from the user's group
    ref.result.extra["task"] = ref.task.task.to_dict()
    _write_entry(tmp, ref)
    digests = {p.name: _sha256(p) for p in sorted(tmp.iterdir()) if p.is_file()}
    (tmp / DIGESTS).write_text(json.dumps(digests, indent=2) + "\n")
    try:
        os.replace(tmp, folder)
        return folder
    except OSError:  # the entry exists
        pass
    aside = folder.with_name(f".{folder.name}-replaced-{uuid.uuid4().hex[:8]}")
    try:
        os.replace(folder, aside)
    except FileNotFoundError:  # another writer moved it aside first
        pass
    try:
        os.replace(tmp, folder)
    except OSError:  # another writer's whole entry went in between: it is as good as this one
        shutil.rmtree(tmp, ignore_errors=True)
    shutil.rmtree(aside, ignore_errors=True)
    return folder


def reference_doubt(reference_mps: float | None, reference_feasible: bool, rivals: dict[str, float]) -> str | None:
    """Why reference (b) cannot be the yardstick of fractions, or None: it is infeasible, or a
    feasible toss of the same spline space (``rivals``: name -> m/s) beats it by more than BEATEN_TOL."""
    if not reference_feasible or reference_mps is None:
        return "reference (b) is infeasible; no fractions"
    name, best = max(rivals.items(), key=lambda item: item[1], default=(None, -np.inf))
    if name is not None and best > reference_mps + BEATEN_TOL * max(1.0, abs(reference_mps)):
        return (f"reference (b) ({reference_mps:.3f} m/s) is below {name}'s {best:.3f} m/s in the same spline "
                f"space: its solve did not find the optimum; no fractions")
    return None
