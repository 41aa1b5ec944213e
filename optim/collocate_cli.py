"""``predkin collocate MODEL --out DIR``: a direct-collocation solve, its record and its plots.

Writes ``DIR/result.json`` (method, model, objective, cost, peak control, iterations, IPOPT
status, wall_s, success; with ``--derivatives both`` also every run under ``runs`` and their
agreement) and, for trajectories, ``DIR/<model>.png`` (joint angle and torque against time, like
the report's Figures 18 and 19).

Models are entries of :data:`MODELS` (name -> runner); a runner takes the parsed arguments and
the output folder and returns the record to write. Other models register the same way.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Callable

import numpy as np

SCHEME_CHOICES = ("report", "trapezoid", "hermite-simpson")
DERIVATIVE_CHOICES = ("analytic", "numeric", "both")


def _trajectory_record(model: str, run) -> dict:
    """The result.json fields of one solved :class:`optim.collocation.Trajectory`."""
    return {
        "method": run.method, "model": model, "objective": run.ipopt_objective, "cost": run.objective,
        "peak_control": float(np.max(np.abs(run.controls))), "iterations": run.n_iter,
        "ipopt_status": run.status, "ipopt_status_name": run.status_name, "wall_s": run.wall_s,
        "success": bool(run.success), "max_violation": run.max_violation,
    }


def _plot_pendulum(runs, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_angle, ax_torque) = plt.subplots(2, 1, sharex=True, figsize=(6.4, 6.0))
    for run, style in zip(runs, ("-", "--")):
        label = run.method.split("/")[-1] if "/" in run.method else run.method
        ax_angle.plot(run.times, np.degrees(run.states[:, 0]), style, label=label)
        ax_torque.plot(run.times, run.controls[:, 0], style, label=label)
    ax_angle.set_ylabel("joint angle (deg)")
    ax_torque.set_ylabel("torque (N m)")
    ax_torque.set_xlabel("time (s)")
    ax_angle.set_title(title)
    for ax in (ax_angle, ax_torque):
        ax.grid(True)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _run_pendulum(args: argparse.Namespace, out: Path) -> dict:
    from optim.pendulum import DERIVATIVES, REPORT_SECONDS, solve_pendulum

    duration = 1.0 if args.duration is None else args.duration
    nodes = 100 if args.nodes is None else args.nodes
    scheme = args.scheme or "report"
    modes = DERIVATIVES if args.derivatives in (None, "both") else (args.derivatives,)
    runs = [solve_pendulum(duration, nodes, scheme, mode) for mode in modes]
    for run in runs:
        print(f"{run.method}: {run.wall_s:.4f} s, {run.n_iter} iterations, {run.status_name}, "
              f"cost {run.objective:.6g}")
    print(f"report: analytic {REPORT_SECONDS['analytic']} s, OpenSim-numeric {REPORT_SECONDS['numeric (OpenSim)']} s")
    _plot_pendulum(runs, out / "pendulum.png", f"pendulum to 180 deg in {duration:g} s ({scheme}, N = {nodes})")
    record = _trajectory_record("pendulum", runs[0])
    record.update(duration=duration, nodes=nodes, scheme=scheme, plots=["pendulum.png"])
    if len(runs) > 1:
        record["runs"] = [_trajectory_record("pendulum", run) for run in runs]
        record["success"] = all(run.success for run in runs)
        record["agreement"] = {
            "max_angle_difference_rad": float(np.max(np.abs(runs[0].states[:, 0] - runs[1].states[:, 0]))),
            "max_torque_difference_Nm": float(np.max(np.abs(runs[0].controls[:, 0] - runs[1].controls[:, 0]))),
        }
    return record


def _run_hs051(args: argparse.Namespace, out: Path) -> dict:
    from optim.hs051 import REPORT_ITERATIONS, solve_hs051

    given = [name for name in ("duration", "nodes", "scheme", "derivatives") if getattr(args, name) is not None]
    if given:
        raise ValueError(f"hs051 takes none of --{', --'.join(given)}")
    result = solve_hs051()
    print(f"HS051: {result.status_name}, {result.n_iter} iterations (report: {REPORT_ITERATIONS}), "
          f"f = {result.objective:.3e}")
    return {
        "method": "ipopt", "model": "hs051", "objective": result.objective, "cost": result.objective,
        "x": result.x.tolist(), "iterations": result.n_iter, "ipopt_status": result.status,
        "ipopt_status_name": result.status_name, "wall_s": result.wall_s, "success": bool(result.success),
    }


MODELS: dict[str, Callable[[argparse.Namespace, Path], dict]] = {
    "pendulum": _run_pendulum,
    "hs051": _run_hs051,
}


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "collocate", help="direct collocation with IPOPT (the report's pendulum; HS051)",
        description="Solve a direct-collocation problem with IPOPT; write result.json and plots.")
    parser.add_argument("model", metavar="{" + ",".join(MODELS) + "}", help="what to solve")
    parser.add_argument("--duration", type=float, default=None, help="movement time T (s); default 1")
    parser.add_argument("--nodes", type=int, default=None, help="collocation nodes N; default 100")
    parser.add_argument("--scheme", choices=SCHEME_CHOICES, default=None,
                        help="report: the report's three-point formulation (default)")
    parser.add_argument("--derivatives", choices=DERIVATIVE_CHOICES, default=None,
                        help="analytic, numeric (MuJoCo), or both overlaid (default)")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    runner = MODELS.get(args.model)
    if runner is None:
        raise ValueError(f"unknown model {args.model!r}; choose from {', '.join(MODELS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    record = runner(args, args.out)
    (args.out / "result.json").write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {args.out / 'result.json'}")
    return 0 if record["success"] else 1
