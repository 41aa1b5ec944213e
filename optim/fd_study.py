"""``predkin fd-study --out DIR``: how noisy are finite-difference gradients of the toss? (Figures 10, 11)

The report perturbed one triceps activation by hand, plotted the hand velocity against the
perturbation for several ODE solvers, tolerances and steps h (Figures 10 and 11), found the slope
noisy at small h, and tried adaptive robust differentiation (Ref. 16), which cost too many
simulations. Here, for each integrator (Euler, implicitfast, RK4) and each physics timestep, at a
base parameter vector x (default: every free knot 0.3, the probe's flat start; or ``--params``,
a result.json):

1. Figure 10: v(x + d e_i) against d in [0, ``--span``] for one knot i (default TRIlong's free
   knot 3, at t = 1.5 s), one batch per task;
2. Figure 11: the same on [0, ``--span`` / 1000], where noise would show;
3. the forward-difference slope (v(x + h e_i) - v(x)) / h for h from 1e-10 to 1e-1 and its error
   against numdifftools' adaptive Richardson derivative (``numdifftools.Derivative``, its error
   estimate and how many rollouts it needed): the gradient noise.

Writes ``fd_study.csv`` (one row per rollout: integrator, timestep, kind, delta, v),
``fd_summary.json`` (per task: the adaptive derivative, its error estimate and cost, the
forward-difference error at each h, the best h) and ``fig10_sweep.png``, ``fig11_zoom.png``,
``fd_error.png``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from envs.plotting import pyplot, save_figure

INTEGRATORS = ("Euler", "implicitfast", "RK4")
TIMESTEPS = (0.001, 0.0005)
STEPS_H = np.logspace(-10, -1, 19)


def _task_velocity(task, base: np.ndarray, index: int, n_knots: int):
    """v(deltas) for one task: a batch function of perturbations of knot ``index`` (and its counter)."""
    from envs.rollout import RolloutEngine
    from optim.spline import SplineParameterization

    compiled = task.compile()
    spline = SplineParameterization(compiled, n_knots)
    engine = RolloutEngine(compiled)
    calls = {"rollouts": 0}

    def velocity(deltas) -> np.ndarray:
        deltas = np.atleast_1d(np.asarray(deltas, float))
        X = np.repeat(base[None], deltas.size, axis=0)
        X[:, index] += deltas
        calls["rollouts"] += deltas.size
        m = engine.simulate(spline.excitations(X)).metrics
        return np.where(m.failed, np.nan, m.objective)

    return velocity, calls, engine


def fd_study(out, params=None, muscle: str = "TRIlong", knot: int = 3, span: float = 0.02, n_points: int = 41,
             integrators=INTEGRATORS, timesteps=TIMESTEPS, model: str = "arm28", n_knots: int = 5) -> dict:
    """Run the study (see the module docstring) and write its files into ``out``; returns the summary."""
    import numdifftools as nd

    from envs.task import TossTask
    from optim.spline import SplineParameterization

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    reference = TossTask(model=model).compile()
    spline = SplineParameterization(reference, n_knots)
    if muscle not in reference.muscles:
        raise ValueError(f"unknown muscle {muscle!r}; the model has {reference.muscles}")
    if not 1 <= knot < n_knots:
        raise ValueError(f"knot must be a free knot, 1 .. {n_knots - 1}, got {knot}")
    index = reference.muscles.index(muscle) * (n_knots - 1) + knot - 1
    base = np.full(spline.n_params, 0.3) if params is None else spline.check(params)[0]
    if not 0.0 <= base[index] <= 1.0 - span:
        raise ValueError(f"the knot ({base[index]:.3f}) + span {span} leaves [0, 1]")
    sweep, zoom = np.linspace(0.0, span, n_points), np.linspace(0.0, span / 1000, n_points)
    rows, summary = [], {"muscle": muscle, "knot": knot, "knot_time_s": float(spline.knot_times[knot]),
                         "parameter_index": int(index), "base_value": float(base[index]), "tasks": []}
    for integrator in integrators:
        for dt in timesteps:
            velocity, calls, engine = _task_velocity(TossTask(model=model, timestep=dt, integrator=integrator),
                                                     base, index, n_knots)
            start = time.perf_counter()
            v_sweep, v_zoom = velocity(sweep), velocity(zoom)
            v_steps = velocity(np.concatenate([[0.0], STEPS_H]))
            fd_seconds = time.perf_counter() - start
            before = calls["rollouts"]
            start = time.perf_counter()
            estimate = nd.Derivative(lambda d: velocity(d).reshape(np.shape(d)), full_output=True)(0.0)
            derivative = float(estimate.estimate)
            adaptive = {"slope": derivative, "error_estimate": float(estimate.error_estimate),
                        "final_step": float(estimate.final_step), "rollouts": calls["rollouts"] - before,
                        "wall_s": time.perf_counter() - start}
            engine.close()
            slopes = (v_steps[1:] - v_steps[0]) / STEPS_H
            errors = np.abs(slopes - derivative)
            label = f"{integrator} dt={dt * 1000:g} ms"
            summary["tasks"].append({
                "integrator": integrator, "timestep_s": dt, "label": label, "v0_mps": float(v_steps[0]),
                "adaptive": adaptive, "forward_steps": STEPS_H.tolist(), "forward_slopes": slopes.tolist(),
                "forward_abs_error": errors.tolist(), "best_step": float(STEPS_H[np.nanargmin(errors)]),
                "rollout_s": fd_seconds / (2 * n_points + STEPS_H.size + 1),
                "sweep": v_sweep.tolist(), "zoom": v_zoom.tolist()})
            for kind, deltas, values in (("sweep", sweep, v_sweep), ("zoom", zoom, v_zoom),
                                         ("step", np.concatenate([[0.0], STEPS_H]), v_steps)):
                rows += [(integrator, dt, kind, d, v) for d, v in zip(deltas, values)]
            at_1e4 = errors[np.argmin(np.abs(STEPS_H - 1e-4))]
            print(f"{label}: v = {v_steps[0]:.6f} m/s, dv/dx = {derivative:.6g} +- {adaptive['error_estimate']:.2g} "
                  f"(numdifftools, {adaptive['rollouts']} rollouts); forward FD best at h = "
                  f"{summary['tasks'][-1]['best_step']:.0e}, error at h = 1e-4: {at_1e4:.2g}")
    with open(out / "fd_study.csv", "w") as fh:
        fh.write("integrator,timestep_s,kind,delta,v_mps\n")
        fh.writelines(f"{i},{dt:g},{k},{d:.12g},{v:.15g}\n" for i, dt, k, d, v in rows)
    (out / "fd_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    _plot(out, summary, sweep, zoom)
    return summary


def _plot(out: Path, summary: dict, sweep: np.ndarray, zoom: np.ndarray):
    plt = pyplot()

    what = f"{summary['muscle']} knot {summary['knot']} (t = {summary['knot_time_s']:g} s)"
    for name, deltas, key, title in (("fig10_sweep.png", sweep, "sweep", "Figure 10"),
                                     ("fig11_zoom.png", zoom, "zoom", "Figure 11: small perturbations")):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for t in summary["tasks"]:
            values = np.asarray(t[key])
            ax.plot(deltas, values - values[0], label=t["label"], lw=1)
        ax.set_xlabel(f"perturbation of {what}")
        ax.set_ylabel("change in hand vertical velocity at T (m/s)")
        ax.set_title(title)
        ax.legend(fontsize=7)
        fig.tight_layout()
        save_figure(fig, out / name, dpi=110)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for t in summary["tasks"]:
        ax.loglog(t["forward_steps"], np.maximum(t["forward_abs_error"], 1e-16), marker=".", label=t["label"], lw=1)
    ax.set_xlabel("finite-difference step h")
    ax.set_ylabel("|forward difference - adaptive derivative| (m/s per unit)")
    ax.set_title(f"gradient error, {what}")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, out / "fd_error.png", dpi=110)


def register(subparsers):
    p = subparsers.add_parser("fd-study", help="finite-difference noise of the toss objective (report Figures 10, 11)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", choices=("arm28", "arm26"), default="arm28", help="arm model (default arm28)")
    p.add_argument("--params", default=None, metavar="RESULT_JSON",
                   help="base point: a run's result.json (default: every knot 0.3)")
    p.add_argument("--muscle", default="TRIlong", help="muscle whose knot is perturbed (default TRIlong)")
    p.add_argument("--knot", type=int, default=3,
                   help="free knot k = 1 .. K-1, at t = k T / (K - 1) (default 3: 1.5 s)")
    p.add_argument("--span", type=float, default=0.02, help="largest perturbation of Figure 10 (default 0.02)")
    p.add_argument("--points", type=int, default=41, help="perturbations per curve (default 41)")
    p.add_argument("--integrators", default=",".join(INTEGRATORS),
                   help="comma-separated (default Euler,implicitfast,RK4)")
    p.add_argument("--timesteps", default=",".join(f"{t:g}" for t in TIMESTEPS),
                   help="comma-separated, s (default 0.001,0.0005)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--overwrite", action="store_true", help="replace a study of other options in --out")
    p.set_defaults(func=run)


def run(args) -> int:
    from envs.records import check_output_folder, study_folder

    check_output_folder(args.out)
    params = None
    if args.params is not None:
        path = Path(args.params)
        if not path.exists():
            raise FileNotFoundError(f"--params {path} does not exist")
        params = json.loads(path.read_text()).get("params")
        if params is None:
            raise ValueError(f"{path} has no 'params'")
    timesteps = tuple(float(t) for t in args.timesteps.split(","))
    integrators = tuple(s.strip() for s in args.integrators.split(","))
    with study_folder(args):
        fd_study(args.out, params, args.muscle, args.knot, args.span, args.points, integrators, timesteps, args.model)
        print(f"wrote {args.out}/fd_study.csv, fd_summary.json, fig10_sweep.png, fig11_zoom.png, fd_error.png")
    return 0
