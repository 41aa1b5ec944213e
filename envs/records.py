"""Run folders: ``config.json`` before a run, ``status.json`` through it, ``result.json`` after it.

A run folder is a transaction. :func:`start_run` checks the output path, refuses a folder that
holds another run (its config's digest differs) unless told to overwrite, empties it, and writes
``config.json`` (with its ``digest``) and ``status.json`` saying ``running``. :func:`finish_run`
sets ``complete`` once every output is written; a run that raised leaves ``interrupted`` (with the
error), one killed outright leaves ``running``. :func:`require_complete` is what a reader calls
before it trusts ``result.json``. Every file goes to a temporary sibling first and is renamed over
its name (:func:`atomic_write`), so a reader sees the old file or the new one, never half of one.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import shutil
import uuid
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import numpy as np

CONFIG = "config.json"
STATUS = "status.json"
RESULT = "result.json"
STATUSES = ("running", "interrupted", "complete")


def _plain(value):
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.bool_,)):
        return bool(value)
    return value


CACHE_VARIABLE = "PREDKIN_CACHE"
"""An environment variable naming the folder for predkin's caches (a shared file system, say)."""


def user_cache(kind: str) -> Path:
    """The cache folder of ``kind`` (e.g. 'reference'): under ``$PREDKIN_CACHE`` when it is set,
    else under the user's cache directory (``platformdirs``: ``~/.cache/predkin`` on Linux)."""
    import platformdirs

    root = os.environ.get(CACHE_VARIABLE) or platformdirs.user_cache_dir("predkin", appauthor=False)
    return Path(root).expanduser() / kind


def atomic_write(path, write: Callable[[Path], object]) -> Path:
    """``write(tmp)`` writes the file's content to ``tmp``, a unique sibling of ``path``, which is
    then renamed over ``path``; if ``write`` raises, ``path`` is untouched and ``tmp`` removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}-{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_json(path, data: dict) -> Path:
    """Write ``data`` as indented JSON (atomically); non-finite floats become null."""
    text = json.dumps(_plain(data), indent=2) + "\n"
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def read_json(path) -> dict:
    """The JSON object in ``path``; ValueError naming the file if it is empty, not JSON or not an object."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    text = path.read_text(errors="replace")
    if not text.strip():
        raise ValueError(f"{path} is empty")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} holds a JSON {type(data).__name__}, not an object")
    return data


def config_digest(config: dict) -> str:
    """What identifies a run: SHA-256 of the config's JSON without its ``machine`` and ``digest``."""
    identity = {k: v for k, v in _plain(config).items() if k not in ("machine", "digest")}
    return hashlib.sha256(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]


def check_output_folder(out, option: str = "--out") -> Path:
    """``out`` as a Path, if a run folder can be made there; else ValueError naming ``option``: an
    empty name, an existing file, a path under a file, or a folder that cannot be written."""
    if out is None or not str(out).strip():
        raise ValueError(f"{option} is empty; name the output folder")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{option} {out} is a file, not a folder")
    parent = out
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{option} {out} lies under the file {parent}")
    made = [p for p in (out, *out.parents) if not p.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
        CREATED.extend(made)
        probe = out / f".write-test-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        probe.touch()
        probe.unlink()
    except OSError as err:
        raise ValueError(f"{option} {out} cannot be written ({err.strerror or err})") from None
    return out


CREATED: list[Path] = []
"""Folders :func:`check_output_folder` made in this process (for :func:`remove_empty_created`)."""


def remove_empty_created() -> None:
    """Remove the folders :func:`check_output_folder` made that are still empty (a command that
    failed on bad input leaves nothing behind), deepest first."""
    for folder in sorted(set(CREATED), key=lambda p: len(p.parts), reverse=True):
        try:
            folder.rmdir()  # only an empty folder goes
        except OSError:
            pass
    CREATED.clear()


def run_status(folder) -> dict | None:
    """The folder's status record (``status``, ``digest``, ``error``), or None if it has none."""
    path = Path(folder) / STATUS
    return read_json(path) if path.exists() else None


def _write_status(folder: Path, status: str, digest: str, error: str | None = None) -> None:
    write_json(folder / STATUS, {"status": status, "digest": digest, "pid": os.getpid(), "error": error})


def start_run(out, config: dict, overwrite: bool = False, option: str = "--out") -> str:
    """Open ``out`` for a new run of ``config`` -> the config's digest.

    A folder holding another run (its config.json's digest differs) is refused unless
    ``overwrite``; a folder holding files but no config.json is not a run folder and is always
    refused. Otherwise the folder is emptied, then config.json (with ``digest``) and status.json
    (``running``) are written.
    """
    out = check_output_folder(out, option)
    digest = config_digest(config)
    entries = list(out.iterdir())
    if entries:
        if not (out / CONFIG).exists():
            raise ValueError(f"{option} {out} holds files but no {CONFIG}, so it is not a predkin run folder; "
                             "choose a new or empty folder")
        try:
            held = read_json(out / CONFIG).get("digest")
        except ValueError:
            held = None
        if held != digest and not overwrite:
            raise ValueError(f"{option} {out} holds another run (config digest {held}; this run's is {digest}); "
                             "pass --overwrite to replace it, or choose another folder")
        for entry in entries:
            shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
    write_json(out / CONFIG, {**config, "digest": digest})
    _write_status(out, "running", digest)
    return digest


def run_digest(out) -> str:
    """The digest of the run in ``out``, checked against its config.json's content (read only)."""
    config = read_json(Path(out) / CONFIG)
    digest = config.get("digest")
    if digest != config_digest(config):
        raise ValueError(f"{Path(out) / CONFIG} has digest {digest}, but its content digests to "
                         f"{config_digest(config)}: it was edited or is not predkin's; pass --overwrite to start again")
    return digest


def reopen_run(out, digest: str) -> None:
    """Open ``out``'s run (``digest``: :func:`run_digest`) to continue it: the stale result.json,
    if any, is removed and the status set to ``running``."""
    (Path(out) / RESULT).unlink(missing_ok=True)
    _write_status(Path(out), "running", digest)


def resume_run(out, config: dict) -> str:
    """Reopen the run in ``out`` to continue it as ``config`` (:func:`reopen_run`) -> its digest;
    ValueError naming both digests if the folder holds a run of another config."""
    digest = run_digest(out)
    if digest != config_digest(config):
        raise ValueError(f"--resume: {out} holds a run of other options (config digest {digest}; this run's is "
                         f"{config_digest(config)}); pass --overwrite to start again")
    reopen_run(out, digest)
    return digest


def finish_run(out, digest: str) -> None:
    """Mark the run in ``out`` complete: call it after every output is written."""
    _write_status(Path(out), "complete", digest)


def interrupt_run(out, digest: str, error: BaseException) -> None:
    """Mark the run in ``out`` interrupted by ``error`` (its result files, if any, are not final)."""
    _write_status(Path(out), "interrupted", digest, f"{type(error).__name__}: {error}")


@contextmanager
def running(out, digest: str):
    """The block that writes ``out``'s run: on leaving it the run is marked complete
    (:func:`finish_run`), or interrupted by the error it raised (:func:`interrupt_run`)."""
    try:
        yield
    except BaseException as err:
        interrupt_run(out, digest, err)
        raise
    finish_run(out, digest)


@contextmanager
def run_folder(out, config: dict, overwrite: bool = False):
    """``out`` opened for the run of ``config`` (:func:`start_run`: refused when it holds another
    run unless ``overwrite``) for the block to write its outputs in; ``complete`` when the block
    ends, ``interrupted`` by what it raised. Yields the folder."""
    digest = start_run(out, config, overwrite)
    with running(out, digest):
        yield Path(out)


def study_folder(out, command: str, options: dict, overwrite: bool = False):
    """``out`` as the run folder (:func:`run_folder`) of the study ``command`` with ``options``,
    emptied first, so that no file of an earlier study stays beside the new ones."""
    return run_folder(out, {"command": command, "options": options, "machine": machine_info()}, overwrite)


def require_complete(folder) -> None:
    """ValueError unless the run in ``folder`` completed; a folder without status.json (assembled
    by hand, not by a predkin command) is taken as it is."""
    status = run_status(folder)
    if status is not None and status.get("status") != "complete":
        error = f" ({status['error']})" if status.get("error") else ""
        raise ValueError(f"{folder}: the run's status is {status.get('status')!r}{error}, so its results are not "
                         "final; --resume it or run it again with --overwrite")


def machine_info() -> dict:
    import mujoco

    return {"cores": os.cpu_count(), "python": platform.python_version(), "mujoco": mujoco.__version__,
            "numpy": np.__version__, "platform": platform.platform()}
