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

Excitations are also read back from CSV (``time`` plus one column per muscle, OpenSim names) or
from an OpenSim controls ``.sto``, and interpolated linearly onto the control times.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from envs.plotting import pyplot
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
    atomic_write(paths["plot_joints"], lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)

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
    atomic_write(paths["plot_excitations"], lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    for k, m in enumerate(task.muscles):
        ax.plot(t, rollouts.tendon_length[i, :, k] * 100, label=m)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("muscle-tendon length (cm)")
    ax.legend(fontsize=7, ncol=2)
    ax.set_title(title)
    fig.tight_layout()
    paths["plot_lengths"] = out / f"{name}_lengths.png"
    atomic_write(paths["plot_lengths"], lambda tmp: fig.savefig(tmp, dpi=110))
    plt.close(fig)
    return paths


def read_excitations(path, task: CompiledTask) -> np.ndarray:
    """Excitations (n_controls x n_muscles) from a CSV or an OpenSim controls .sto file.

    The file has a ``time`` column and one column per muscle, named as in OpenSim; values are
    interpolated linearly onto the control times (held constant beyond the file's ends). Every
    muscle of the model must be present; unknown columns raise ValueError.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"excitation file {path} does not exist")
    text = path.read_text().splitlines()
    if path.suffix == ".sto":
        try:
            start = next(k for k, line in enumerate(text) if line.strip() == "endheader") + 1
        except StopIteration:
            raise ValueError(f"{path}: no 'endheader' line; not an OpenSim .sto") from None
        header, rows, sep = text[start].split(), text[start + 1:], None
    else:
        header, rows, sep = [h.strip() for h in text[0].split(",")], text[1:], ","
    missing = [m for m in ("time", *task.muscles) if m not in header]
    unknown = [h for h in header if h != "time" and h not in task.muscles]
    if missing or unknown:
        raise ValueError(f"{path}: columns must be 'time' and the muscles {list(task.muscles)}; "
                         f"missing {missing}, unknown {unknown}")
    try:
        table = np.array([[float(x) for x in (r.split(sep) if sep else r.split())] for r in rows if r.strip()])
    except ValueError as err:
        raise ValueError(f"{path}: non-numeric value ({err})") from None
    if table.ndim != 2 or table.shape[1] != len(header):
        raise ValueError(f"{path}: no data rows, or rows that do not match the header's {len(header)} columns")
    time = table[:, header.index("time")]
    if not np.all(np.diff(time) > 0):
        raise ValueError(f"{path}: time must increase strictly")
    if not np.all(np.isfinite(table)):
        raise ValueError(f"{path}: contains NaN or inf")
    t = task.control_times[:-1]
    return np.column_stack([np.interp(t, time, table[:, header.index(m)]) for m in task.muscles])
