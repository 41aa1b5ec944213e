"""Several seeds of one training (``predkin train --seeds``), each seed one unit of ``envs.fanout``.

``out`` is a run folder (``envs.records``) holding a ``predkin train`` run folder per seed
(``seed<k>/``) and, assembled from those folders, so the same whether the seeds ran one after
another or as Ray tasks:

- ``table.csv``: a row per seed: its best snapshot's objective and feasibility (replayed through
  the rollout engine), the training episodes and decision steps, and the step of the best snapshot;
- ``table.md``: the rows, their median, minimum and maximum, and each seed's wall time;
- ``summary.json``: the rows, the options, where and how long each seed ran, failures, the machine;
- ``learning_curves.png``: every seed's evaluated objective against decision steps.

With ``resume``: a seed whose folder holds a finished run of at least the decision steps asked for
is kept, one with a checkpoint continues from it, the others start again. A seed that fails is
listed in table.md and summary.json (``failed``) and the others go on; resuming retries it.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from agents.train import TrainOptions, read_curve
from envs.plotting import pyplot, save_figure
from envs.records import atomic_write
from envs.tables import check_seeds, fmt, spread, write_csv

COLUMNS = ("seed", "objective_mps", "feasible", "episodes", "timesteps", "best_at_timesteps")


def seed_folder(out, seed: int) -> Path:
    return Path(out) / f"seed{seed}"


def train_unit(options: TrainOptions) -> dict:
    """One seed's training into ``options.out`` (``agents.train.train``) -> its headline."""
    from agents.train import train

    result = train(options)
    return {"objective_mps": result.objective_mps, "feasible": result.feasible, "episodes": result.n_rollouts,
            "wall_s": result.wall_s}


def _finished_steps(folder: Path) -> int | None:
    """The decision steps of the finished run in ``folder``, None if it holds none."""
    from envs.records import run_status

    status = run_status(folder)
    if status is None or status.get("status") != "complete" or not (folder / "result.json").exists():
        return None
    return json.loads((folder / "result.json").read_text()).get("extra", {}).get("timesteps")


def seed_row(seed: int, folder: Path) -> dict:
    """A seed's row of the table, read from its finished run folder."""
    record = json.loads((folder / "result.json").read_text())
    extra = record.get("extra", {})
    return {"seed": seed, "objective_mps": record["objective_mps"], "feasible": record["feasible"],
            "episodes": record["n_rollouts"], "timesteps": extra.get("timesteps"),
            "best_at_timesteps": extra.get("best_at_timesteps"), "wall_s": record["wall_s"]}


def train_seeds(options: TrainOptions, seeds, executor=None, progress: bool = False, log=None) -> dict:
    """Train ``options`` once per seed of ``seeds`` into ``options.out/seed<k>/``; write the table,
    the plot and summary.json -> the summary. ``options.resume`` continues the seeds of the same
    options in ``options.out`` (a resume may add seeds or decision steps); ``options.overwrite``
    replaces a folder holding another run. ``executor``: ``envs.fanout``'s (None: serial)."""
    from agents.train import load_config
    from envs.records import CONFIG, machine_info, resume_run, running, start_run

    seeds = check_seeds(seeds, "--seeds")
    out = Path(options.out)
    config = load_config(options.algo, options.env, options.config)  # a bad config fails before any folder
    target = options.timesteps or config.n_timesteps
    identity = {k: v for k, v in asdict(options).items()
                if k not in ("seed", "timesteps", "resume", "progress_bar", "out", "overwrite")}
    record = {"command": "train-seeds", "options": identity, "machine": machine_info()}
    if options.resume and (out / CONFIG).exists():
        digest = resume_run(out, record)
    else:
        digest = start_run(out, record, options.overwrite)
    with running(out, digest):
        return _train_seeds(options, seeds, out, target, executor, progress, log or (lambda line: None))


def _train_seeds(options: TrainOptions, seeds: tuple, out: Path, target: int, executor, progress: bool,
                 log) -> dict:
    from envs.fanout import SerialExecutor, Unit, failures, logger, units_record
    from envs.records import CONFIG, machine_info, write_json

    executor = executor or SerialExecutor()
    start = time.perf_counter()
    units, kept = [], []
    for seed in seeds:
        folder = seed_folder(out, seed)
        steps = _finished_steps(folder) if options.resume else None
        if steps is not None and steps >= target:
            kept.append(seed)
            log(f"seed {seed}: kept from the earlier run ({steps} decision steps)")
            continue
        continuing = options.resume and any((folder / "checkpoints").glob("*.zip"))
        # The seed folders belong to this study: a seed that starts again replaces what it left.
        unit_options = replace(options, seed=seed, out=str(folder), resume=continuing, overwrite=not continuing,
                               progress_bar=options.progress_bar and executor.in_process)
        units.append(Unit(f"seed {seed}", train_unit, (unit_options,)))

    done = logger(log, lambda r: f"{r['objective_mps']} m/s, feasible {r['feasible']}, {r['episodes']} episodes")

    outcomes = {o.key: o for o in executor.run(units, shared=out / CONFIG, on_done=done, progress=progress)}
    failed = failures(outcomes.values())
    rows = [seed_row(seed, seed_folder(out, seed)) for seed in seeds if f"seed {seed}" not in failed]
    summary = {"command": "train-seeds", "algo": options.algo, "env_id": options.env, "seeds": list(seeds),
               "timesteps": target, "rows": rows, "statistics": statistics(rows), "failed": failed,
               "executor": executor.name, "kept": kept,
               "units": units_record(outcomes.values()),
               "wall_s": time.perf_counter() - start, "machine": machine_info(),
               "files": {"table_md": str(out / "table.md"), "table_csv": str(out / "table.csv")}}
    if rows:
        write_csv(out / "table.csv", rows, COLUMNS)
        summary["files"]["learning_curves"] = str(plot_learning_curves(out / "learning_curves.png", out, rows,
                                                                       f"{options.algo} on {options.env}"))
    write_table_md(out / "table.md", rows, summary)
    write_json(out / "summary.json", summary)
    return summary


def statistics(rows: list[dict]) -> dict:
    """Median, minimum and maximum over the seeds of the best snapshot's objective; the feasible fraction."""
    values = spread(r["objective_mps"] for r in rows)
    return {"objective_median_mps": values["median"], "objective_min_mps": values["min"],
            "objective_max_mps": values["max"],
            "feasible_fraction": float(np.mean([r["feasible"] for r in rows])) if rows else None}


def write_table_md(path: Path, rows: list[dict], summary: dict) -> Path:
    stats = summary["statistics"]
    lines = [f"# predkin train: {summary['algo']} on {summary['env_id']}, {len(summary['seeds'])} seed(s)", "",
             f"Best evaluated snapshot of each seed, replayed through the rollout engine; "
             f"{summary['timesteps']:,} decision steps per seed; ran {summary['executor']}.", "",
             "| seed | objective m/s | feasible | episodes | decision steps | best at step | wall s |",
             "|---:|---:|---|---:|---:|---:|---:|"]
    lines += [f"| {r['seed']} | {fmt(r['objective_mps'])} | {r['feasible']} | {r['episodes']} | {r['timesteps']} | "
              f"{r['best_at_timesteps']} | {r['wall_s']:.0f} |" for r in rows]
    if rows:
        lines += ["", f"Median {fmt(stats['objective_median_mps'])} m/s (min {fmt(stats['objective_min_mps'])}, "
                      f"max {fmt(stats['objective_max_mps'])}); feasible {stats['feasible_fraction']:.2f}."]
    if summary["failed"]:
        lines += ["", "Failed, not in the table (rerun with --resume to retry them):", "",
                  *(f"- {key}: {error}" for key, error in summary["failed"].items())]
    text = "\n".join(lines) + "\n"
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def plot_learning_curves(path: Path, out: Path, rows: list[dict], title: str) -> Path:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for k, row in enumerate(rows):
        curve = read_curve(seed_folder(out, row["seed"]) / "learning_curve.csv")
        x = [r["timesteps"] for r in curve]
        y = [np.nan if r["objective_mps"] is None else r["objective_mps"] for r in curve]
        ax.plot(x, y, color=f"C{k % 10}", lw=1.4, marker=".", label=f"seed {row['seed']}")
    ax.set_xlabel("decision steps")
    ax.set_ylabel("evaluated hand velocity at T (m/s)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)
