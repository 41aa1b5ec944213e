"""One trajectory writer and reader for every command.

A simulated toss is written as
- ``<name>.csv``: time, joint angles (rad) and velocities, excitations, activations, tendon
  lengths (m), muscle forces (N), normalised fibre lengths (compliant muscles), hand and wrist
  position and velocity;
- ``<name>.mot``: OpenSim motion, joint angles in degrees with OpenSim's coordinate names;
- ``<name>_controls.sto`` (excitations, OpenSim's controls format) and ``<name>_states.sto``
  (activations, ``/forceset/<muscle>/activation``, compliant fibre lengths in m,
  ``/forceset/<muscle>/fiber_length``, and coordinate values and speeds in OpenSim 4's state names), so that a biomechanist can replay it in the OpenSim GUI against the report's model;
- PNG plots: joint angles and velocities, excitations and activations, muscle lengths.

A trajectory CSV is read back as its columns and rows (:func:`read_trajectory_table`).
Excitations are also read back from CSV (``time`` plus one column per muscle, OpenSim names) or
from an OpenSim controls ``.sto``, and interpolated linearly onto the control times.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from envs.plotting import pyplot, save_figure
from envs.records import atomic_write
from envs.rollout import Rollouts
from envs.task import CompiledTask


def _excitation_rows(rollouts: Rollouts, i: int) -> np.ndarray:
    """Excitations at each control time (held; the last interval's value repeated at T)."""
    exc = rollouts.excitation[i]
    return np.vstack([exc, exc[-1:]])


def trajectory_table(task: CompiledTask, rollouts: Rollouts, i: int = 0) -> tuple[list[str], np.ndarray]:
    cols, data = ["time"], [rollouts.times]
    for j, c in enumerate(task.coordinates):
        cols += [c, f"{c}_speed"]
        data += [rollouts.q[i, :, j], rollouts.qdot[i, :, j]]
    exc = _excitation_rows(rollouts, i)
    for k, m in enumerate(task.muscles):
        cols += [f"{m}_excitation", f"{m}_activation", f"{m}_length", f"{m}_force"]
        data += [exc[:, k], rollouts.activation[i, :, k], rollouts.tendon_length[i, :, k], rollouts.muscle_force[i, :, k]]
        if rollouts.fiber_length is not None:
            cols.append(f"{m}_norm_fiber_length")
            data.append(rollouts.fiber_length[i, :, k])
    for point in ("hand", "wrist"):
        pos, vel = getattr(rollouts, f"{point}_pos")[i], getattr(rollouts, f"{point}_vel")[i]
        for a, axis in enumerate("xyz"):
            cols.append(f"{point}_{axis}")
            data.append(pos[:, a])
        for a, axis in enumerate("xyz"):
            cols.append(f"{point}_v{axis}")
            data.append(vel[:, a])
    return cols, np.column_stack(data)


def read_trajectory_table(path) -> tuple[list[str], np.ndarray]:
    """(column names, rows) of a trajectory CSV as :func:`write_trajectory` wrote it
    (:func:`trajectory_table`'s columns), read in one pass."""
    with open(path) as f:
        header = f.readline().strip().split(",")
        return header, np.loadtxt(f, delimiter=",", ndmin=2)


def _write_opensim_table(path: Path, name: str, cols: list[str], table: np.ndarray, in_degrees: bool):
    header = (f"{name}\nversion=1\nnRows={table.shape[0]}\nnColumns={table.shape[1]}\n"
              f"inDegrees={'yes' if in_degrees else 'no'}\nendheader\n" + "\t".join(cols))
    atomic_write(path, lambda tmp: np.savetxt(tmp, table, delimiter="\t", header=header, comments="", fmt="%.8f"))


def write_trajectory(task: CompiledTask, rollouts: Rollouts, out_dir, name: str = "trajectory", i: int = 0,
                     plots: bool = True) -> dict[str, Path]:
    """Write rollout ``i`` as CSV, .mot, .sto and plots into ``out_dir``; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cols, table = trajectory_table(task, rollouts, i)
    paths = {"csv": out / f"{name}.csv", "mot": out / f"{name}.mot",
             "controls": out / f"{name}_controls.sto", "states": out / f"{name}_states.sto"}
    atomic_write(paths["csv"], lambda tmp: np.savetxt(tmp, table, delimiter=",", header=",".join(cols), comments="",
                                                      fmt="%.10g"))
    t = rollouts.times
    _write_opensim_table(paths["mot"], name, ["time", *task.coordinates],
                         np.column_stack([t, np.degrees(rollouts.q[i])]), in_degrees=True)
    _write_opensim_table(paths["controls"], "controls", ["time", *task.muscles],
                         np.column_stack([t, _excitation_rows(rollouts, i)]), in_degrees=False)
    state_cols = ["time"]
    for c in task.coordinates:
        joint = "r_shoulder" if c == "r_shoulder_elev" else "r_elbow"
        state_cols += [f"/jointset/{joint}/{c}/value", f"/jointset/{joint}/{c}/speed"]
    state_cols += [f"/forceset/{m}/activation" for m in task.muscles]
    coords = np.column_stack([x for j in range(len(task.coordinates))
                              for x in (rollouts.q[i, :, j], rollouts.qdot[i, :, j])])
    states = [t, coords, rollouts.activation[i]]
    if rollouts.fiber_length is not None:  # OpenSim's fibre state is in metres
        state_cols += [f"/forceset/{m}/fiber_length" for m in task.muscles]
        lopt = np.array([task.definition.muscle(m).optimal_fiber_length for m in task.muscles])
        states.append(rollouts.fiber_length[i] * lopt)
    _write_opensim_table(paths["states"], "states", state_cols, np.column_stack(states), in_degrees=False)
    if plots:
        paths.update(plot_trajectory(task, rollouts, out, name, i))
    return paths


def plot_trajectory(task: CompiledTask, rollouts: Rollouts, out_dir, name: str = "trajectory", i: int = 0,
                    title: str | None = None) -> dict[str, Path]:
    plt = pyplot()

    out, t = Path(out_dir), rollouts.times
    title = title or f"{task.task.model}: {rollouts.metrics.record(i)['objective_mps'] or float('nan'):.3f} m/s at T"
    paths = {}

    fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    for j, c in enumerate(task.coordinates):
        axes[0].plot(t, np.degrees(rollouts.q[i, :, j]), label=c)
        axes[1].plot(t, np.degrees(rollouts.qdot[i, :, j]), label=c)
        lo, hi = np.degrees(task.ranges[c])
        axes[0].axhline(lo, color=f"C{j}", ls=":", lw=0.8)
        axes[0].axhline(hi, color=f"C{j}", ls=":", lw=0.8)
    axes[0].set_ylabel("joint angle (deg)")
    axes[1].set_ylabel("joint velocity (deg/s)")
    axes[1].set_xlabel("time (s)")
    axes[0].legend()
    axes[0].set_title(title)
    fig.tight_layout()
    paths["plot_joints"] = out / f"{name}_joints.png"
    save_figure(fig, paths["plot_joints"], dpi=110)

    n = task.n_muscles
    fig, axes = plt.subplots((n + 1) // 2, 2, figsize=(9, 1.6 * ((n + 1) // 2) + 1), sharex=True, sharey=True)
    exc = _excitation_rows(rollouts, i)
    for k, (ax, m) in enumerate(zip(axes.flat, task.muscles)):
        ax.step(t, exc[:, k], where="post", color="0.5", lw=0.8, label="excitation")
        ax.plot(t, rollouts.activation[i, :, k], color="C3", label="activation")
        ax.set_title(m, fontsize=9)
        ax.set_ylim(-0.02, 1.02)
    axes.flat[0].legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    fig.suptitle(title)
    fig.tight_layout()
    paths["plot_excitations"] = out / f"{name}_excitations.png"
    save_figure(fig, paths["plot_excitations"], dpi=110)

    fig, ax = plt.subplots(figsize=(7, 4))
    for k, m in enumerate(task.muscles):
        ax.plot(t, rollouts.tendon_length[i, :, k] * 100, label=m)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("muscle-tendon length (cm)")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(title)
    fig.tight_layout()
    paths["plot_lengths"] = out / f"{name}_lengths.png"
    save_figure(fig, paths["plot_lengths"], dpi=110)
    return paths


def _excitation_header(path: Path) -> tuple[list[str], int, str | None, list[str]]:
    """(lines, index of the header line, cell separator, column names) of an excitation file."""
    if not path.exists():
        raise FileNotFoundError(f"excitation file {path} does not exist")
    lines = path.read_text(errors="replace").splitlines()
    if path.suffix == ".sto":
        try:
            start = next(k for k, line in enumerate(lines) if line.strip() == "endheader") + 1
        except StopIteration:
            raise ValueError(f"{path}: no 'endheader' line; not an OpenSim .sto") from None
        sep = None
    else:
        start, sep = 0, ","
    if start >= len(lines) or not lines[start].strip():
        raise ValueError(f"{path}: no column header" + (" after 'endheader'" if start else " (the file is empty)"))
    return lines, start, sep, [h.strip() for h in lines[start].split(sep)]


def excitation_columns(path) -> list[str]:
    """The column names of an excitation CSV or .sto (ValueError naming the file if it has none)."""
    return _excitation_header(Path(path))[3]


def read_excitations(path, task: CompiledTask) -> np.ndarray:
    """Excitations (n_controls x n_muscles) from a CSV or an OpenSim controls .sto file.

    The file has a ``time`` column and one column per muscle, named as in OpenSim, each exactly
    once and no other; every cell is a finite number; times increase strictly and reach from 0 or
    before to the last control time or after; every value lies in [0, 1]. Values are interpolated
    linearly onto the control times. A file that breaks a rule raises ValueError naming the file,
    the line or column, and the rule.
    """
    path = Path(path)
    lines, start, sep, header = _excitation_header(path)
    repeated = sorted({h for h in header if header.count(h) > 1})
    missing = [m for m in ("time", *task.muscles) if m not in header]
    unknown = [h for h in header if h != "time" and h not in task.muscles]
    if missing or unknown or repeated:
        raise ValueError(f"{path}: columns must be 'time' and the muscles {list(task.muscles)}, each once; "
                         f"missing {missing}, unknown {unknown}, repeated {repeated}")
    rows = []
    for number, line in enumerate(lines[start + 1:], start=start + 2):
        if not line.strip():
            continue
        cells = line.split(sep)
        if len(cells) != len(header):
            raise ValueError(f"{path}, line {number}: {len(cells)} cells, the header has {len(header)} columns")
        try:
            row = [float(x) for x in cells]
        except ValueError as err:
            raise ValueError(f"{path}, line {number}: non-numeric value ({err})") from None
        bad = [h for h, x in zip(header, row) if not np.isfinite(x)]
        if bad:
            raise ValueError(f"{path}, line {number}: NaN or inf in column {bad[0]}")
        rows.append(row)
    if not rows:
        raise ValueError(f"{path}: no data rows below the header")
    table = np.array(rows)
    time = table[:, header.index("time")]
    not_increasing = np.flatnonzero(np.diff(time) <= 0)
    if not_increasing.size:
        k = not_increasing[0]
        raise ValueError(f"{path}: time must increase strictly; {time[k + 1]} s follows {time[k]} s "
                         f"(data rows {k + 1} and {k + 2})")
    t = task.control_times[:-1]
    if time[0] > t[0] or time[-1] < t[-1]:
        raise ValueError(f"{path}: its times {time[0]} to {time[-1]} s do not cover the control times "
                         f"{t[0]} to {t[-1]} s of the {task.task.duration}-s task")
    for m in task.muscles:
        column = table[:, header.index(m)]
        outside = np.flatnonzero((column < 0.0) | (column > 1.0))
        if outside.size:
            raise ValueError(f"{path}: column {m} has {column[outside[0]]} at data row {outside[0] + 1}; "
                             "excitations must lie in [0, 1]")
    return np.column_stack([np.interp(t, time, table[:, header.index(m)]) for m in task.muscles])
