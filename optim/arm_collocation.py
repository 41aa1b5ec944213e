"""The toss by direct collocation of MuJoCo's continuous dynamics (``optim.collocation``), and
its open-loop replay through the rollout engine.

This is the transcription first tried for the references, kept to show why they use multiple
shooting instead (``optim.reference``): a collocation solution satisfies its own defects, not
the simulator's steps, and the arm's open-loop dynamics are unstable, so the replay of its
excitations drifts away from it. ``result.json`` records both objectives.

States x = (qpos, qvel, act) of the task's model, controls u = the muscles' excitations, on N
nodes over the toss. xdot = (qvel, qacc, act_dot) from ``mj_forward`` (joint stops and muscles
as the engine has them), its Jacobian by forward differences batched over the points
(``optim.collocation.row_jacobian``). Bounds: the coordinates' ranges (elbow above its
hyperextension limit), activations in [0.01, 1] (compliant fibre lengths free), excitations in [0, 1];
the start is the task's static pose; the hand in front of the torso at T; maximise the
objective point's vertical velocity at T. The replay holds, on each 10-ms control interval, the
mean of the collocated excitations over it (the trapezoid rule's own reading of the interval).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import mujoco
import numpy as np

from envs import thelen
from envs.muscle import MIN_ACTIVATION
from envs.plotting import pyplot, save_figure
from envs.rollout import RolloutEngine
from envs.task import CompiledTask
from optim.collocation import Collocation, EndpointFunction, OptimalControlProblem, PointFunction, Trajectory
from optim.result import RunResult, run_config, write_config, write_run
from optim.reference.nlp import ShootingScales, angle_bounds, replay_summary
from optim.segments import Endpoint, node_state_index, without_sensors

DEFAULT_NODES = 201
"""One node per 10-ms control interval of the 2-s toss: coarser nodes cannot follow the 10-ms
activation time constant (evidence: ``docs/decisions.md``, collocation nodes)."""


class MujocoDynamics:
    """xdot = f(x, u) of a compiled task by ``mj_forward``, x = (qpos, qvel, act), u = excitations."""

    def __init__(self, task: CompiledTask):
        if task.model.nq != task.model.nv:
            raise ValueError("collocation of the arm needs nq == nv (hinge and slide joints only)")
        m = without_sensors(task.model)
        # Compliant muscles give their fibres' continuous rates, not the engine's implicit steps.
        m.actuator_dynprm[thelen.is_thelen(m), thelen.MODE_SLOT] = thelen.MODES["continuous"]
        self.model, self.data, self.task = m, mujoco.MjData(m), task
        self.nq, self.nv, self.na, self.nm = m.nq, m.nv, m.na, task.n_muscles
        self.nx = self.nq + self.nv + self.na

    def value(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        m, d, nq, nv = self.model, self.data, self.nq, self.nv
        out = np.empty((X.shape[0], self.nx))
        for p in range(X.shape[0]):
            d.qpos[:], d.qvel[:], d.act[:] = X[p, :nq], X[p, nq: nq + nv], X[p, nq + nv:]
            d.ctrl[: self.nm] = U[p]
            mujoco.mj_forward(m, d)
            out[p, :nq] = d.qvel
            out[p, nq: nq + nv] = d.qacc
            out[p, nq + nv:] = d.act_dot
        return out


def toss_problem(task: CompiledTask, scales: ShootingScales = ShootingScales()) -> OptimalControlProblem:
    """The toss of ``task`` with free excitations as an :class:`OptimalControlProblem`."""
    m, t = task.model, task.task
    if t.model_error:
        raise ValueError(f"collocation optimises one model, and this task is robust (model_error "
                         f"{t.model_error}); optimise it with a shooting method")
    dynamics = MujocoDynamics(task)
    nq, nv, na, nm = dynamics.nq, dynamics.nv, dynamics.na, dynamics.nm
    q_lo, q_hi = angle_bounds(task)
    act_lo, act_hi = np.full(na, -np.inf), np.full(na, np.inf)
    act_lo[task.activation_index], act_hi[task.activation_index] = MIN_ACTIVATION, 1.0
    lower = np.concatenate([q_lo, np.full(nv, -np.inf), act_lo])
    upper = np.concatenate([q_hi, np.full(nv, np.inf), act_hi])
    end = Endpoint(task)

    def hand(xT: np.ndarray) -> np.ndarray:
        return end.value(xT[: nq + nv])  # (x position, vertical velocity)

    start = task.initial_state[node_state_index(m)]
    return OptimalControlProblem(
        n_states=dynamics.nx, n_controls=nm, duration=t.duration, dynamics=PointFunction(dynamics.value),
        endpoint_cost=EndpointFunction(lambda x0, xT: -hand(xT)[1:]),
        endpoint_constraints=EndpointFunction(lambda x0, xT: hand(xT)[:1]),
        endpoint_bounds=(task.anterior_limit, np.inf),
        state_bounds=(lower, upper), control_bounds=(0.0, 1.0), initial_state=start,
        state_scale=np.concatenate([np.full(nq, scales.qpos), np.full(nv, scales.qvel), np.full(na, scales.act)]),
        control_scale=scales.control, objective_scale=scales.objective,
        state_names=tuple(m.joint(j).name for j in range(m.njnt)) + tuple(f"{m.joint(j).name}_speed" for j in range(m.njnt))
        + tuple(f"{name}_activation" for name in task.muscles), control_names=tuple(task.muscles))


def interval_excitations(task: CompiledTask, trajectory: Trajectory) -> np.ndarray:
    """(n_controls, n_muscles) excitations the engine plays: the mean over each control interval
    of the collocated controls, read as linear between the points (the trapezoid rule's reading)."""
    t, u = trajectory.times, trajectory.controls
    integral = np.concatenate([np.zeros((1, u.shape[1])), np.cumsum(0.5 * np.diff(t)[:, None] * (u[1:] + u[:-1]), axis=0)])
    edges = np.arange(task.n_controls + 1) * task.task.control_dt
    i = np.clip(np.searchsorted(t, edges, side="right") - 1, 0, t.size - 2)  # the piece that holds each edge
    u_edge = np.stack([np.interp(edges, t, u[:, j]) for j in range(u.shape[1])], axis=1)
    at_edges = integral[i] + 0.5 * (edges - t[i])[:, None] * (u[i] + u_edge)  # exact: the pieces are linear
    return np.clip(np.diff(at_edges, axis=0) / task.task.control_dt, 0.0, 1.0)


def solve_toss(task: CompiledTask, nodes: int = DEFAULT_NODES, scheme: str = "trapezoid",
               max_iter: int = 3000, options: dict | None = None,
               progress: Callable[[int], None] | None = None) -> tuple[Trajectory, np.ndarray]:
    """Collocate the toss from the static pose held (static excitations throughout); returns the
    trajectory and the engine's excitations for its replay (:func:`interval_excitations`).
    ``progress`` hears IPOPT's iteration count after every iteration."""
    problem = Collocation(toss_problem(task), nodes, scheme, hessian="limited-memory", differences="forward")
    if progress is not None:  # optim.ipopt calls the problem's own intermediate callback
        problem.intermediate = lambda alg_mod, iter_count, *rest: progress(int(iter_count))
    X = np.tile(problem.ocp.initial_state, (problem.n_points, 1))
    U = np.tile(task.initial_activation, (problem.n_points, 1))
    settings = {"max_iter": int(max_iter), "tol": 1e-6, "constr_viol_tol": 1e-8} | (options or {})
    trajectory = problem.solve((X, U), settings, method=f"collocation/{scheme}")
    return trajectory, interval_excitations(task, trajectory)


def replay(task: CompiledTask, excitations: np.ndarray):
    """The engine's open-loop rollout of ``excitations`` (Rollouts, one toss)."""
    with RolloutEngine(task) as engine:
        return engine.simulate(excitations[None])


MAX_ITER = 3000
FEASIBLE_VIOLATION = 1e-6
"""Largest violation of its own constraints (scaled defects, rad, m) of a successful arm collocation."""


def collocation_config(task: CompiledTask, nodes: int = DEFAULT_NODES, scheme: str = "trapezoid",
                       max_iter: int = MAX_ITER) -> dict:
    """The config.json of :func:`collocate_toss`'s run folder."""
    return run_config(f"collocation/{scheme}", task, {"nodes": int(nodes), "scheme": scheme, "max_iter": int(max_iter)})


def collocate_toss(task: CompiledTask, out, nodes: int = DEFAULT_NODES, scheme: str = "trapezoid",
                   max_iter: int = MAX_ITER, progress: Callable[[int], None] | None = None) -> RunResult:
    """Solve, replay and write a run folder in ``out`` (``optim.result.write_run``: the replay's
    record, trajectory and plots, plus ``collocation_vs_replay.png``, and config.json:
    :func:`collocation_config`) -> the record, the collocation's own numbers in ``extra``, and
    there ``success``: IPOPT ended at a point that meets its own constraints (the limited-memory
    solve can end there with a failed step computation), whatever the replay gives.
    ``progress``: :func:`solve_toss`'s."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    config = collocation_config(task, nodes, scheme, max_iter)
    write_config(out, config["method"], task, config["options"])
    trajectory, excitations = solve_toss(task, nodes, scheme, max_iter, progress=progress)
    rollouts = replay(task, excitations)
    own = -trajectory.objective
    extra = {"scheme": scheme, "nodes": int(nodes), "objective_collocation_mps": own,
             "max_violation": trajectory.max_violation, "iterations": trajectory.n_iter,
             "ipopt_status": trajectory.status, "ipopt_status_name": trajectory.status_name,
             "replay": replay_summary(own, rollouts.metrics.record(0))
             | {"max_angle_drift_rad": _angle_drift(task, trajectory, rollouts)},
             "peak_control": float(np.max(trajectory.controls)), "cost": trajectory.objective,
             "success": trajectory.max_violation <= FEASIBLE_VIOLATION}
    result = RunResult.from_rollout(f"collocation/{scheme}", task, rollouts, seed=None, n_rollouts=1,
                                    wall_s=trajectory.wall_s, status=trajectory.status_name, extra=extra)
    write_run(out, result, task, rollouts)
    _plot_against_replay(out / "collocation_vs_replay.png", task, trajectory, rollouts)
    return result


def _collocated_angles(task: CompiledTask, trajectory: Trajectory) -> np.ndarray:
    """(points, coordinates) joint angles of the collocation, in the task's coordinate order."""
    adr = [task.model.joint(c).qposadr[0] for c in task.coordinates]
    return trajectory.states[:, adr]


def _angle_drift(task: CompiledTask, trajectory: Trajectory, rollouts) -> float:
    """Largest gap (rad) between the replay's joint angles and the collocation's, at the replay's samples."""
    angles = _collocated_angles(task, trajectory)
    at = np.stack([np.interp(rollouts.times, trajectory.times, angles[:, j]) for j in range(angles.shape[1])], axis=1)
    return float(np.max(np.abs(rollouts.q[0] - at)))


def _plot_against_replay(path, task: CompiledTask, trajectory: Trajectory, rollouts) -> None:
    plt = pyplot()
    angles = np.degrees(_collocated_angles(task, trajectory))
    fig, axes = plt.subplots(1, len(task.coordinates), figsize=(6.4 * len(task.coordinates), 4.2))
    for j, (ax, name) in enumerate(zip(np.atleast_1d(axes), task.coordinates)):
        ax.plot(trajectory.times, angles[:, j], label="collocation (its own defects)")
        ax.plot(rollouts.times, np.degrees(rollouts.q[0, :, j]), "--", label="its excitations replayed open loop")
        ax.set_title(name)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("joint angle (deg)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{trajectory.method}: {-trajectory.objective:.3f} m/s by its defects, "
                 f"{rollouts.metrics.record(0)['objective_mps']:.3f} m/s replayed")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
