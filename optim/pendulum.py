"""The report's pendulum by direct collocation (section 4.4, Figures 16 to 19).

    I x'' = -m g d sin x + u,   m = d = I = 1, g = 9.81;
    x(0) = 0, x'(0) = 0, x(T) = pi, x'(T) = 0;   minimise integral_0^T u^2 dt.

The report's formulation (``scheme='report'``, the default): N nodes, h = T / (N - 1), unknowns
y = (x_1 .. x_N, u_1 .. u_N), cost h sum(u_i^2), and at the interior nodes i = 2 .. N-1

    tau(x_i, v_i, a_i) - u_i = 0,  a_i = (x_{i+1} - 2 x_i + x_{i-1}) / h^2,  v_i = (x_{i+1} - x_{i-1}) / (2 h),

where tau is the inverse dynamics (the torque that gives acceleration a); the task constraints
are x_1 = 0, (x_2 - x_1) / h = 0, x_N = pi, (x_N - x_{N-1}) / h = 0. u_1 and u_N enter only the
cost, so they come out 0.

Derivatives: ``analytic`` uses tau = I a + m g d sin q and its closed-form derivatives;
``numeric`` takes tau from MuJoCo (``envs.pendulum_model``, one pendulum per node, so one
``mj_inverse`` call evaluates every node) and its derivatives by forward differences. The
general transcription (``optim.collocation``, trapezoid or Hermite-Simpson) solves the same task
with states (x, x') and forward dynamics (MuJoCo's ``mj_forward`` in the numeric mode).

The default initial guess hangs at rest with zero torque (van den Bogert's): at T = 3 s it leads
to the countermovement optimum.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from envs.pendulum_model import pendulum_model
from optim.collocation import (CENTRAL_STEP, Collocation, OptimalControlProblem, PointFunction,
                               Trajectory, check_grid, coo_sum_index)
from envs.ipopt import solve_ipopt
from optim.result import RunResult, write_run

SCHEMES = ("report", "trapezoid", "hermite-simpson")
DERIVATIVES = ("analytic", "numeric")
PENDULUM_HESSIANS = ("exact", "limited-memory")
"""exact: closed form (analytic) or forward differences of MuJoCo's derivatives (numeric)."""
REPORT_SECONDS = {"analytic": 0.61, "numeric (OpenSim)": 17.38}
MIN_REPORT_NODES = 4  # two task constraints at each end


@dataclass(frozen=True)
class PendulumParameters:
    """m (kg), d (m), I about the hinge (kg m^2), g (m s^-2)."""

    mass: float = 1.0
    distance: float = 1.0
    inertia: float = 1.0
    gravity: float = 9.81


# ---- inverse dynamics tau(q, v, a), all nodes at once ---------------------------------------
class AnalyticTorque:
    """tau = I a + m g d sin q and its closed-form derivatives with respect to (q, v, a)."""

    def __init__(self, params: PendulumParameters = PendulumParameters()):
        self.p = params

    def torque(self, q, v, a):
        return self.p.inertia * a + self.p.mass * self.p.gravity * self.p.distance * np.sin(q)

    def derivatives(self, q, v, a):
        """(n, 3): d tau / d(q, v, a)."""
        mgd = self.p.mass * self.p.gravity * self.p.distance
        return np.stack([mgd * np.cos(q), np.zeros_like(q), np.full_like(q, self.p.inertia)], axis=1)

    def second_derivatives(self, q, v, a):
        """(n, 3, 3): only d2 tau / dq2 = -m g d sin q is non-zero."""
        out = np.zeros((q.size, 3, 3))
        out[:, 0, 0] = -self.p.mass * self.p.gravity * self.p.distance * np.sin(q)
        return out


class MujocoPendulum:
    """The MuJoCo pendulum with one copy per point: one call evaluates all points."""

    def __init__(self, points: int):
        self.model = pendulum_model(points)
        self.data = mujoco.MjData(self.model)

    def inverse(self, q, v, a, skip_stage: int = 0) -> np.ndarray:
        """Joint torque giving acceleration a at (q, v); ``skip_stage`` reuses computed stages."""
        d = self.data
        d.qpos[:], d.qvel[:], d.qacc[:] = q, v, a
        mujoco.mj_inverseSkip(self.model, d, skip_stage, 1)
        return d.qfrc_inverse.copy()

    def forward(self, q, v, u) -> np.ndarray:
        """Joint acceleration under motor torque u at (q, v)."""
        d = self.data
        d.qpos[:], d.qvel[:], d.ctrl[:] = q, v, u
        mujoco.mj_forward(self.model, d)
        return d.qacc.copy()


class MujocoTorque:
    """tau from MuJoCo's ``mj_inverse``, derivatives by finite differences batched over nodes.

    The steps use the form of inverse dynamics, tau = M(q) a + c(q, v) with c at most quadratic
    in v (rigid bodies, no fluid forces): a unit forward step in a and unit central steps in v
    are exact, so only the q-differences carry truncation error. Calls that change only a or v
    skip the stages they cannot change (velocity, position).
    """

    def __init__(self, nodes: int):
        self.sim = MujocoPendulum(nodes)
        self._skip_position, self._skip_velocity = mujoco.mjtStage.mjSTAGE_POS, mujoco.mjtStage.mjSTAGE_VEL

    def torque(self, q, v, a):
        return self.sim.inverse(q, v, a)

    def _q_step(self, q):
        return CENTRAL_STEP * np.maximum(np.abs(q), 1.0)

    def derivatives(self, q, v, a):
        """(n, 3): d tau / d(q, v, a)."""
        inverse = self.sim.inverse
        base = inverse(q, v, a)
        d_a = inverse(q, v, a + 1.0, self._skip_velocity) - base
        d_v = 0.5 * (inverse(q, v + 1.0, a, self._skip_position) - inverse(q, v - 1.0, a, self._skip_position))
        dq = self._q_step(q)
        d_q = (inverse(q + dq, v, a) - inverse(q - dq, v, a)) / (2 * dq)
        return np.stack([d_q, d_v, d_a], axis=1)

    def second_derivatives(self, q, v, a):
        """(n, 3, 3) in (q, v, a): the q row and column by central differences of
        :meth:`derivatives`, d2/dv2 by a unit central second difference, d2/da2 = d2/dadv = 0."""
        dq = self._q_step(q)
        by_q = (self.derivatives(q + dq, v, a) - self.derivatives(q - dq, v, a)) / (2 * dq)[:, None]
        out = np.zeros((q.size, 3, 3))
        out[:, :, 0] = by_q
        out[:, 0, :] = by_q
        inverse = self.sim.inverse
        out[:, 1, 1] = (inverse(q, v + 1.0, a) - 2 * inverse(q, v, a) + inverse(q, v - 1.0, a))
        return out


def _torque_model(derivatives: str, nodes: int, params: PendulumParameters):
    if derivatives == "analytic":
        return AnalyticTorque(params)
    if derivatives == "numeric":
        return MujocoTorque(nodes)
    raise ValueError(f"unknown derivatives {derivatives!r}; choose from {', '.join(DERIVATIVES)}")


# ---- the report's formulation ------------------------------------------------------------------
class ReportPendulum:
    """The report's NLP in y = (x_1 .. x_N, u_1 .. u_N), cyipopt's callback names.

    Constraints: N - 2 dynamics rows (N m), then x_1, (x_2 - x_1)/h, x_N - target, (x_N - x_{N-1})/h.
    """

    def __init__(self, duration: float, nodes: int, torque_model, target: float = np.pi):
        check_grid(duration, nodes, MIN_REPORT_NODES)
        self.N, self.h, self.target = int(nodes), duration / (nodes - 1), target
        self.tau = torque_model
        N, h = self.N, self.h
        interior = np.arange(1, N - 1)
        self._interior = interior
        # (q, v, a) = L (x_{i-1}, x_i, x_{i+1})
        self._stencil = np.array([[0.0, 1.0, 0.0], [-0.5 / h, 0.0, 0.5 / h], [1 / h**2, -2 / h**2, 1 / h**2]])
        rows = np.arange(N - 2)
        task_rows = N - 2 + np.array([0, 1, 1, 2, 3, 3])
        task_cols = np.array([0, 0, 1, N - 1, N - 2, N - 1])
        self._task_values = np.array([1.0, -1 / h, 1 / h, 1.0, -1 / h, 1 / h])
        self._jac_rows = np.concatenate([np.repeat(rows, 4), task_rows])
        self._jac_cols = np.concatenate([np.stack([interior - 1, interior, interior + 1, N + interior], 1).ravel(),
                                         task_cols])
        # Hessian: the 3x3 block of each interior node on (x_{i-1}, x_i, x_{i+1}), plus the u diagonal.
        local_a, local_b = np.tril_indices(3)
        self._local = (local_a, local_b)
        block_rows = (interior[:, None] - 1 + local_a).ravel()
        block_cols = (interior[:, None] - 1 + local_b).ravel()
        u = np.arange(N, 2 * N)
        self._hess_rows, self._hess_cols, self._hess_index = coo_sum_index(
            np.concatenate([block_rows, u]), np.concatenate([block_cols, u]), 2 * N)

    @property
    def times(self) -> np.ndarray:
        return self.h * np.arange(self.N)

    def _kinematics(self, y):
        x = y[:self.N]
        i = self._interior
        window = np.stack([x[i - 1], x[i], x[i + 1]], axis=1)
        q, v, a = (window @ self._stencil.T).T
        return q, v, a

    def objective(self, y):
        u = y[self.N:]
        return self.h * float(u @ u)

    def gradient(self, y):
        grad = np.zeros_like(y)
        grad[self.N:] = 2 * self.h * y[self.N:]
        return grad

    def constraints(self, y):
        N, h, x = self.N, self.h, y[:self.N]
        dynamics = self.tau.torque(*self._kinematics(y)) - y[N + self._interior]
        task = [x[0], (x[1] - x[0]) / h, x[-1] - self.target, (x[-1] - x[-2]) / h]
        return np.concatenate([dynamics, task])

    def jacobianstructure(self):
        return self._jac_rows, self._jac_cols

    def jacobian(self, y):
        local = self.tau.derivatives(*self._kinematics(y)) @ self._stencil  # (N-2, 3): d/d(x_{i-1}, x_i, x_{i+1})
        dynamics = np.hstack([local, -np.ones((self.N - 2, 1))])
        return np.concatenate([dynamics.ravel(), self._task_values])

    def hessianstructure(self):
        return self._hess_rows, self._hess_cols

    def hessian(self, y, lagrange, obj_factor):
        second = self.tau.second_derivatives(*self._kinematics(y))  # (N-2, 3, 3) in (q, v, a)
        local = np.einsum("ia,nab,bj->nij", self._stencil.T, second, self._stencil)
        local *= lagrange[:self.N - 2, None, None]
        a, b = self._local
        values = np.concatenate([local[:, a, b].ravel(), np.full(self.N, 2 * self.h * obj_factor)])
        return np.bincount(self._hess_index, values, minlength=self._hess_rows.size)


def hanging_guess(times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hanging at rest, no torque: x = 0, x' = 0, u = 0 at every time (s)."""
    return np.zeros(times.size), np.zeros(times.size)


def solve_report(duration: float = 1.0, nodes: int = 100, derivatives: str = "analytic",
                 hessian: str = "exact", guess=hanging_guess, options: dict | None = None,
                 params: PendulumParameters = PendulumParameters()) -> Trajectory:
    """The report's formulation, solved with IPOPT; states of the result are the angles only."""
    check_grid(duration, nodes, MIN_REPORT_NODES)
    if hessian not in PENDULUM_HESSIANS:
        raise ValueError(f"unknown hessian {hessian!r}; choose from {', '.join(PENDULUM_HESSIANS)}")
    problem = ReportPendulum(duration, nodes, _torque_model(derivatives, nodes - 2, params))
    x0, u0 = guess(problem.times)
    merged = {} if hessian == "exact" else {"hessian_approximation": "limited-memory"}
    merged.update(options or {})
    n = 2 * problem.N
    zeros = np.zeros(problem.N + 2)
    result = solve_ipopt(problem, np.concatenate([x0, u0]), np.full(n, -np.inf), np.full(n, np.inf),
                         zeros, zeros, merged)
    return Trajectory(
        method=f"report/{derivatives}", times=problem.times, states=result.x[:problem.N, None].copy(),
        controls=result.x[problem.N:, None].copy(), objective=problem.objective(result.x),
        ipopt_objective=result.objective,
        max_violation=float(np.max(np.abs(result.constraints))), status=result.status,
        status_name=result.status_name, success=result.success, n_iter=result.n_iter,
        wall_s=result.wall_s, state_names=("angle",), control_names=("torque",),
        is_node=np.ones(problem.N, bool),
    )


# ---- the general transcription ------------------------------------------------------------------
def pendulum_problem(duration: float, derivatives: str = "analytic", target: float = np.pi,
                     params: PendulumParameters = PendulumParameters()) -> OptimalControlProblem:
    """The task as an :class:`OptimalControlProblem`: x = (angle, angular velocity), u = torque.

    ``numeric``: the acceleration from MuJoCo's ``mj_forward`` (the model's own m, d, I, g; one
    pendulum per point), its Jacobian by the transcription's batched differences.
    """
    mgd_over_i = params.mass * params.gravity * params.distance / params.inertia
    if derivatives == "analytic":
        def forward(X, U):
            return np.stack([X[:, 1], (U[:, 0] / params.inertia - mgd_over_i * np.sin(X[:, 0]))], axis=1)

        def forward_jacobian(X, U):
            jac = np.zeros((X.shape[0], 2, 3))
            jac[:, 0, 1] = 1.0
            jac[:, 1, 0] = -mgd_over_i * np.cos(X[:, 0])
            jac[:, 1, 2] = 1.0 / params.inertia
            return jac

        dynamics = PointFunction(forward, forward_jacobian, np.array([[0, 1, 0], [1, 0, 1]], bool))
    elif derivatives == "numeric":
        sims: dict[int, MujocoPendulum] = {}

        def forward(X, U):
            points = X.shape[0]
            if points not in sims:
                sims[points] = MujocoPendulum(points)
            return np.stack([X[:, 1], sims[points].forward(X[:, 0], X[:, 1], U[:, 0])], axis=1)

        # qdot = v is kinematics; MuJoCo's acceleration may depend on everything.
        dynamics = PointFunction(forward, None, np.array([[0, 1, 0], [1, 1, 1]], bool))
    else:
        raise ValueError(f"unknown derivatives {derivatives!r}; choose from {', '.join(DERIVATIVES)}")

    def effort(X, U):
        return U[:, 0] ** 2

    def effort_gradient(X, U):
        grad = np.zeros((X.shape[0], 1, 3))
        grad[:, 0, 2] = 2 * U[:, 0]
        return grad

    return OptimalControlProblem(
        n_states=2, n_controls=1, duration=duration, dynamics=dynamics,
        running_cost=PointFunction(effort, effort_gradient),
        initial_state=np.array([0.0, 0.0]), final_state=np.array([target, 0.0]),
        state_scale=np.array([1.0, 3.0]), control_scale=10.0, state_names=("angle", "angular velocity"),
        control_names=("torque",),
    )


def solve_pendulum(duration: float = 1.0, nodes: int = 100, scheme: str = "report",
                   derivatives: str = "analytic", options: dict | None = None) -> Trajectory:
    """Solve the swing-up with one scheme and derivative mode from the hanging guess."""
    check_grid(duration, nodes, MIN_REPORT_NODES if scheme == "report" else 2)
    if scheme == "report":
        return solve_report(duration, nodes, derivatives, options=options)
    if scheme not in SCHEMES:
        raise ValueError(f"unknown scheme {scheme!r}; choose from {', '.join(SCHEMES)}")
    nlp = Collocation(pendulum_problem(duration, derivatives), nodes, scheme, hessian="finite-difference")
    angle, torque = hanging_guess(nlp.times)
    guess = (np.stack([angle, np.zeros_like(angle)], axis=1), torque[:, None])
    return nlp.solve(guess, options, method=f"collocation/{scheme}/{derivatives}")


# ---- benchmark ------------------------------------------------------------------------------------
def bench_pendulum(repeats: int = 3, nodes: int = 100) -> dict:
    """Best-of-``repeats`` IPOPT wall times (s) of the report's formulation, both modes, T = 1 and 3.

    Keys ``{analytic,numeric}_T{1,3}_s``; also iterations, success and the report's times.
    """
    out: dict = {"nodes": nodes, "repeats": repeats, "report_s": dict(REPORT_SECONDS)}
    for derivatives in DERIVATIVES:
        for duration in (1.0, 3.0):
            runs = [solve_report(duration, nodes, derivatives) for _ in range(repeats)]
            key = f"{derivatives}_T{duration:g}"
            out[f"{key}_s"] = min(run.wall_s for run in runs)
            out[f"{key}_iterations"] = runs[0].n_iter
            out[f"{key}_success"] = all(run.success for run in runs)
    return out


# ---- the report's run ----------------------------------------------------------------------------
def trajectory_numbers(run: Trajectory) -> dict:
    """What one solved :class:`optim.collocation.Trajectory` reports beside its method and wall time."""
    return {"objective": run.ipopt_objective, "cost": run.objective,
            "peak_control": float(np.max(np.abs(run.controls))), "iterations": run.n_iter,
            "ipopt_status": run.status, "ipopt_status_name": run.status_name, "success": bool(run.success),
            "max_violation": run.max_violation}


def pendulum_runs(out, duration: float = 1.0, nodes: int = 100, scheme: str = "report",
                  derivatives: tuple[str, ...] = DERIVATIVES) -> tuple[list[Trajectory], RunResult]:
    """The swing-up solved once per derivative mode, plotted into ``out/pendulum.png`` and recorded
    in ``out/result.json`` (``optim.result.write_run``) -> (the solves, the record: the first
    solve's method, wall time, status and numbers, ``RunResult.of_problem``; with two modes also
    every solve under ``extra['runs']``, their ``agreement``, and success and feasibility only if
    both succeeded)."""
    from pathlib import Path

    runs = [solve_pendulum(duration, nodes, scheme, mode) for mode in derivatives]
    plot_pendulum(runs, Path(out) / "pendulum.png", f"pendulum to 180 deg in {duration:g} s ({scheme}, N = {nodes})")
    first = runs[0]
    extra = {**trajectory_numbers(first), "duration": duration, "nodes": nodes, "scheme": scheme}
    if len(runs) > 1:
        extra["runs"] = [{"method": run.method, "wall_s": run.wall_s, **trajectory_numbers(run)} for run in runs]
        extra["success"] = all(run.success for run in runs)
        extra["agreement"] = {
            "max_angle_difference_rad": float(np.max(np.abs(runs[0].states[:, 0] - runs[1].states[:, 0]))),
            "max_torque_difference_Nm": float(np.max(np.abs(runs[0].controls[:, 0] - runs[1].controls[:, 0]))),
        }
    result = RunResult.of_problem(first.method, "pendulum", first.max_violation, extra["success"], first.wall_s,
                                  first.status_name, extra)
    write_run(out, result)
    return runs, result


def plot_pendulum(runs: list[Trajectory], path, title: str) -> None:
    """Joint angle and torque against time of every solve, overlaid (the report's Figures 18, 19)."""
    from envs.plotting import pyplot, save_figure

    plt = pyplot()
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
    save_figure(fig, path, dpi=120)
