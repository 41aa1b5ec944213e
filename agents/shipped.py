"""The trained policies that ship with predkin, one folder per algorithm and model in
``agents/trained/<algo>-<model>/``.

A shipped folder is a finished ``predkin train`` run folder trimmed to what evaluating it needs:
the best snapshot (``best_model.zip``, its VecNormalize statistics ``best_model.vecnormalize.pkl``
and its ``best_model.json``: algorithm, env id, env kwargs, action repeat, task, seed), the run's
``config.json``, ``model.json`` (the whole training's length and wall time), ``result.json`` (the
best snapshot replayed through the engine on the training task), ``history.csv``,
``learning_curve.csv``, and ``provenance.json``: the command and commit that trained it, the
machine, the date, and the env id and predkin version it expects. It loads everywhere a train run
folder does (``predkin evaluate ppo-arm28``, ``predkin compare --ppo``), and ``predkin compare
--quick`` evaluates it instead of training a token budget.
"""
from __future__ import annotations

import shutil
from pathlib import Path

TRAINED = Path(__file__).parent / "trained"
FILES = ("best_model.zip", "best_model.vecnormalize.pkl", "best_model.json", "config.json", "model.json",
         "result.json", "history.csv", "learning_curve.csv")


def shipped_name(algo: str, model: str) -> str:
    return f"{algo}-{model}"


def available() -> dict[str, Path]:
    """Shipped policy name (``<algo>-<model>``) -> its folder, for every folder holding all of FILES."""
    if not TRAINED.is_dir():
        return {}
    return {d.name: d for d in sorted(TRAINED.iterdir())
            if d.is_dir() and all((d / name).exists() for name in FILES + ("provenance.json",))}


def shipped_policy(algo: str, model: str) -> Path | None:
    """The folder of the shipped ``algo`` policy for ``model``, or None if none ships."""
    return available().get(shipped_name(algo, model))


def resolve(name: str) -> Path:
    """A shipped policy's folder by name (``ppo-arm28``); an unknown name raises FileNotFoundError
    listing the shipped ones."""
    folder = available().get(name)
    if folder is None:
        raise FileNotFoundError(f"no shipped policy {name!r}; shipped: {', '.join(available()) or 'none'}")
    return folder


def is_shipped(folder: str | Path) -> bool:
    """Whether ``folder`` is one of the shipped policies' folders (whose files stay as shipped)."""
    return Path(folder).resolve().parent == TRAINED.resolve()


def provenance(folder: str | Path) -> dict:
    from envs.records import read_json

    return read_json(Path(folder) / "provenance.json")


def bundle(run: str | Path, dest: str | Path, command: str, commit: str, note: str = "") -> Path:
    """Copy the finished train run folder ``run`` into the shipped folder ``dest`` (FILES and a
    ``provenance.json`` naming ``command`` and ``commit``; ``note``: anything a reproducer must know,
    such as a resumed run) -> ``dest``. A run that is not a finished train run raises ValueError."""
    import datetime
    import importlib.metadata

    from envs.records import read_json, run_status, write_json

    run, dest = Path(run), Path(dest)
    missing = [name for name in FILES if not (run / name).exists()]
    if missing:
        raise ValueError(f"{run}: not a finished `predkin train` folder (missing {', '.join(missing)})")
    status = (run_status(run) or {}).get("status")
    if status != "complete":
        raise ValueError(f"{run}: the training is {status or 'unmarked'}, not complete")
    snapshot, final, config, result = (read_json(run / f"{name}.json")
                                       for name in ("best_model", "model", "config", "result"))
    dest.mkdir(parents=True, exist_ok=True)
    for name in FILES:
        shutil.copy2(run / name, dest / name)
    write_json(dest / "provenance.json", {
        "algo": snapshot["algo"], "model": snapshot["task"]["model"], "env_id": snapshot["env_id"],
        "predkin_version": importlib.metadata.version("predkin"), "seed": snapshot["seed"], "command": command, "commit": commit,
        "note": note, "machine": config.get("machine"), "trained_timesteps": final["num_timesteps"],
        "trained_episodes": final["episodes"], "training_wall_s": final["wall_s"],
        "snapshot_timesteps": snapshot["num_timesteps"], "objective_mps": result["objective_mps"],
        "feasible": result["feasible"],
        "finished": datetime.datetime.fromtimestamp((run / "model.json").stat().st_mtime, datetime.timezone.utc)
        .strftime("%Y-%m-%d")})
    return dest
