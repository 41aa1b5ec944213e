"""The simulator over shooting segments: batched MuJoCo steps from given nodes and their Jacobians.

A segment is L control intervals of MuJoCo steps (``n_substeps`` per interval: the engine's
dynamics exactly) from a node s = (qpos, qvel, act). :class:`Segments` simulates a batch of them
and chains MuJoCo's one-step transition derivatives (``mjd_transitionFD``, forward differences by
default) over each into the Jacobians of its end state and inner angles. The muscles' rows and
excitation columns are closed form (:func:`muscle_step_derivatives`: an excitation moves only its
own activation within a step, and an activation depends on no other state), which leaves MuJoCo
the joint rows; those change smoothly with the state, so they may be differenced every ``hold``-th
physics step and interpolated in between (why and how accurate: docs/decisions.md#transition-derivatives).
:class:`Endpoint` is the objective point at T.

The multiple-shooting references (``optim.reference``) and the shooting methods' transition
derivatives (``optim.derivatives.TransitionDerivatives``) both stand on this module.
"""
from __future__ import annotations

import copy

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from envs import thelen
from envs.fanout import cores
from envs.rollout import state_slices
from envs.task import CompiledTask

TRANSITION_EPS = {"forward": 1e-7, "central": 1e-6}
"""Steps of MuJoCo's forward and central transition differences (docs/decisions.md#transition-derivatives)."""


def check_count(name: str, value) -> None:
    """ValueError naming ``name`` unless ``value`` is a positive integer (a bool is not one)."""
    if isinstance(value, bool) or int(value) != value or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


def without_sensors(model: mujoco.MjModel) -> mujoco.MjModel:
    """A copy of ``model`` that skips MuJoCo's sensors, for dynamics that never read them
    (docs/decisions.md#transition-derivatives)."""
    copied = copy.deepcopy(model)
    copied.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_SENSOR
    return copied


def node_state_index(model: mujoco.MjModel) -> np.ndarray:
    """Where (qpos, qvel, act), a node's state, lie in MuJoCo's full-physics state vector."""
    s = state_slices(model)
    return np.concatenate([np.arange(s[k].start, s[k].stop) for k in ("qpos", "qvel", "act")])



class Segments:
    """Batched simulation of shooting segments: L control intervals from given (qpos, qvel, act)."""

    def __init__(self, task: CompiledTask, block: int = 1, nthread: int | None = None, centered: bool = False):
        if int(block) != block or block < 1 or task.n_controls % block:
            raise ValueError(f"block must be a whole divisor of the {task.n_controls} control intervals, got {block}")
        self.task, self.block = task, int(block)
        self.models = [without_sensors(m) for m in task.variants.values()]
        """The task's variants (``CompiledTask.variants``), sensors off; the nominal one first."""
        self.model = self.models[0]
        self.nthread = cores() if nthread is None else int(nthread)
        self._pool = mj_rollout.Rollout(nthread=self.nthread if self.nthread > 1 else 0)
        thelen.install_for(self.model)
        self._datas = [mujoco.MjData(self.model) for _ in range(self.nthread)]
        s = state_slices(self.model)
        self.state_index = node_state_index(self.model)
        self._qpos = np.arange(s["qpos"].start, s["qpos"].stop)
        self.nq, self.nv, self.na = self.model.nq, self.model.nv, self.model.na
        self.nx = self.state_index.size
        self.n_steps = self.block * task.n_substeps
        self.centered = int(bool(centered))
        self.eps = TRANSITION_EPS["central" if centered else "forward"]
        self.steps_run = 0
        """Physics steps simulated so far, perturbed steps of the transition derivatives included."""
        self._act = np.arange(s["act"].start, s["act"].stop)
        m = self.model
        limited = m.jnt_limited.astype(bool)
        self._stop_lo = np.full(self.nq, -np.inf)  # MuJoCo's joint limits: where their constraint acts
        self._stop_hi = np.full(self.nq, np.inf)
        self._stop_lo[m.jnt_qposadr[limited]] = m.jnt_range[limited, 0] + m.jnt_margin[limited]
        self._stop_hi[m.jnt_qposadr[limited]] = m.jnt_range[limited, 1] - m.jnt_margin[limited]
        self.closed_form_muscles = all(_muscles_in_closed_form(m, task.n_muscles) for m in self.models)
        """Whether the muscles' rows and excitation columns of the transition derivatives are the
        closed form of :func:`muscle_step_derivatives` (else ``mjd_transitionFD``'s differences)."""

    def full_state(self, x: np.ndarray) -> np.ndarray:
        """(B, nx) -> (B, nstate) MuJoCo full-physics states (time 0; the dynamics do not read it)."""
        full = np.tile(self.task.initial_state, (x.shape[0], 1))
        full[:, 0] = 0.0
        full[:, self.state_index] = x
        return full

    def _controls(self, u: np.ndarray) -> np.ndarray:
        ctrl = np.zeros((u.shape[0], self.n_steps, self.model.nu))
        ctrl[:, :, : self.task.n_muscles] = np.repeat(u, self.task.n_substeps, axis=1)
        return ctrl

    def _models(self, variant: np.ndarray | None, batch: int) -> list:
        """The model of every row: ``variant`` (B,) indexes :attr:`models`; None: the nominal one."""
        return [self.model] * batch if variant is None else [self.models[v] for v in variant]

    def _rollout(self, start: np.ndarray, ctrl: np.ndarray, variant: np.ndarray | None = None) -> np.ndarray:
        state = np.empty((start.shape[0], self.n_steps, start.shape[1]))
        self._pool.rollout(self._models(variant, start.shape[0]), self._datas, start, ctrl, state=state,
                           skip_checks=True, nstep=self.n_steps, initial_warmstart=None)
        self.steps_run += start.shape[0] * self.n_steps
        return state

    def simulate(self, x: np.ndarray, u: np.ndarray, variant: np.ndarray | None = None) -> np.ndarray:
        """B segments from states x (B, nx) with excitations u (B, L, n_muscles), each on its
        ``variant`` (B,) of :attr:`models` (None: the nominal model): the full-physics states after
        every physics step (B, L n_substeps, nstate)."""
        return self._rollout(self.full_state(x), self._controls(u), variant)

    def outputs(self, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The end states (B, nx) and the angles at the physics steps strictly inside (B, L n_substeps - 1, nq)."""
        return state[:, -1, self.state_index], state[:, :-1, self._qpos]

    def run(self, x: np.ndarray, u: np.ndarray, variant: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`outputs` of :meth:`simulate`."""
        return self.outputs(self.simulate(x, u, variant))

    def linearize(self, x: np.ndarray, u: np.ndarray, state: np.ndarray | None = None, hold: int = 1,
                  variant: np.ndarray | None = None):
        """:meth:`run` and the Jacobians of its outputs with respect to (x, u): ``d_end`` (B, nx,
        nx + L n_muscles) and ``d_inner`` (B, L n_substeps - 1, nq, nx + L n_muscles). ``state``:
        :meth:`simulate` of (x, u), if the caller has it; ``variant`` as there.

        One-step transition derivatives chained over each segment: D_{t+1} = A_t D_t + B_t E_t,
        D_0 = [I 0], where E_t puts the muscle columns of B_t on the interval that holds at step t.
        ``mjd_transitionFD`` (forward, or central if ``centered``) takes A_t at every ``hold``-th
        physics step and at the last, and A_t is linear in t in between (``hold`` = 1: every step);
        at every step in a segment that reaches a joint stop (MuJoCo's limit constraint stiffens A_t
        abruptly there). Where :attr:`closed_form_muscles`, only the joint rows of A_t are
        differenced: the activation rows, which jump with the excitations while the joint rows change
        smoothly with the state, are closed form at every step (:func:`muscle_step_derivatives`;
        accuracy and cost: docs/decisions.md#transition-derivatives).
        """
        check_count("hold", hold)
        hold = int(hold)
        if self.nq != self.nv:
            raise ValueError("transition derivatives need nq == nv (hinge and slide joints only)")
        if self.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
            raise ValueError("MuJoCo's transition derivatives do not support the RK4 integrator; use Euler or implicit")
        nm, batch, T = self.task.n_muscles, x.shape[0], self.n_steps
        start, ctrl = self.full_state(x), self._controls(u)
        state = self._rollout(start, ctrl, variant) if state is None else state
        models = self._models(variant, batch)
        before = np.concatenate([start[:, None], state[:, :-1]], axis=1)
        m, d, spec = self.model, self._datas[0], mujoco.mjtState.mjSTATE_FULLPHYSICS
        closed = self.closed_form_muscles
        taken = np.unique(np.append(np.arange(0, T, hold), T - 1))
        q = before[..., self._qpos]
        stopped = np.any((q < self._stop_lo) | (q > self._stop_hi), axis=(1, 2))
        A = np.empty((batch, T, self.nx, self.nx))
        B = None if closed else np.empty((batch, T, self.nx, m.nu))
        for b in range(batch):
            for t in (range(T) if stopped[b] else taken):
                mujoco.mj_setState(models[b], d, before[b, t], spec)
                d.ctrl[:] = ctrl[b, t]
                mujoco.mjd_transitionFD(models[b], d, self.eps, self.centered, A[b, t],
                                        None if B is None else B[b, t], None, None)
        n_taken = np.where(stopped, T, taken.size).sum()
        self.steps_run += int(n_taken) * (1 + self.centered) * (self.nx + (0 if closed else m.nu))
        nqv = self.nq + self.nv
        if closed:
            A = A[:, :, :nqv]  # the joint rows
        smooth = ~stopped
        if taken.size < T and smooth.any():
            between = np.setdiff1d(np.arange(T), taken)
            k = np.searchsorted(taken, between, side="right") - 1
            w = ((between - taken[k]) / (taken[k + 1] - taken[k]))[None, :, None, None]
            for M in (A, B) if B is not None else (A,):
                part = M[smooth]
                part[:, between] = (1 - w) * part[:, taken[k]] + w * part[:, taken[k + 1]]
                M[smooth] = part
        D = np.zeros((batch, self.nx, self.nx + self.block * nm))
        D[:, :, : self.nx] = np.eye(self.nx)
        inner = np.empty((batch, T - 1, self.nq, D.shape[2]))
        if closed:
            act, excitation = before[..., self._act], ctrl[..., :nm]
            d_act, d_ctrl = np.empty(act.shape), np.empty(excitation.shape)
            variant_of = np.zeros(batch, int) if variant is None else np.asarray(variant)
            for v in np.unique(variant_of):
                rows = variant_of == v
                d_act[rows], d_ctrl[rows] = muscle_step_derivatives(self.models[v], act[rows], excitation[rows])
            self._chain_muscles(A, d_act, d_ctrl, D, inner)
        else:
            for t in range(T):
                col = self.nx + (t // self.task.n_substeps) * nm
                D[:] = A[:, t] @ D
                D[:, :, col: col + nm] += B[:, t, :, :nm]
                if t < T - 1:
                    inner[:, t] = D[:, : self.nq]
        return state[:, -1, self.state_index], state[:, :-1, self._qpos], D, inner

    def _chain_muscles(self, A: np.ndarray, d_act: np.ndarray, d_ctrl: np.ndarray, D: np.ndarray,
                       inner: np.ndarray) -> None:
        """The chain of :meth:`linearize` from the joint rows A (B, T, nq + nv, nx) and the muscles'
        closed-form derivatives (B, T, n_muscles) into D (given as D_0) and inner. The activation rows of D_t are
        diagonal on each group of n_muscles columns (its own activations', then each interval's
        excitations'): a scalar recursion per entry. The joint rows then follow
        D_{t+1} = A_qv,t D_t + A_act,t D_t^act, whose second term is known for every t at once."""
        batch, T, nqv, _ = A.shape
        nm, ns, groups = d_act.shape[2], self.task.n_substeps, 1 + self.block
        diag = np.zeros((batch, T + 1, groups, nm))  # activation rows after t steps, per column group
        diag[:, 0, 0] = 1.0
        for t in range(T):
            diag[:, t + 1] = d_act[:, t, None] * diag[:, t]
            diag[:, t + 1, 1 + t // ns] += d_ctrl[:, t]
        forcing = np.zeros((batch, T, nqv, D.shape[2]))
        forcing[..., nqv:] = (A[:, :, :, None, nqv:] * diag[:, :T, None]).reshape(batch, T, nqv, groups * nm)
        joints = np.zeros((batch, nqv, D.shape[2]))
        joints[:, :, :nqv] = np.eye(nqv)
        A_qv = A[..., :nqv]
        for t in range(T):
            joints = A_qv[:, t] @ joints
            joints += forcing[:, t]
            if t < T - 1:
                inner[:, t] = joints[:, : self.nq]
        D[:, :nqv] = joints
        cols = nqv + np.arange(groups)[:, None] * nm + np.arange(nm)
        D[:, nqv + np.arange(nm)[None, :], cols] = diag[:, T]

    def close(self):
        self._pool.close()


def _muscles_in_closed_form(model: mujoco.MjModel, n_muscles: int) -> bool:
    """Whether :func:`muscle_step_derivatives` is the whole excitation part and activation part of a
    MuJoCo step: the muscles are the first actuators and the only ones with an activation, with
    muscle dynamics on their own activation (one each, in order), limited activations and the force
    from the activation before the step (not actearly)."""
    if model.na != n_muscles:
        return False
    muscles = slice(0, n_muscles)
    return bool(np.all(model.actuator_dyntype[muscles] == mujoco.mjtDyn.mjDYN_MUSCLE)
                and np.all(model.actuator_actadr[muscles] == np.arange(n_muscles))
                and np.all(model.actuator_actnum[muscles] == 1)
                and np.all(model.actuator_actlimited[muscles]) and not np.any(model.actuator_actearly[muscles]))


def muscle_step_derivatives(model: mujoco.MjModel, act: np.ndarray, ctrl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d act_i(t + h) / d act_i and d act_i(t + h) / d ctrl_i of one MuJoCo step for the first n
    muscles, from their activations ``act`` (..., n) and excitations ``ctrl`` (..., n) before it:
    the closed form of MuJoCo's muscle dynamics (``mju_muscleDynamics``; Millard's time constants,
    which depend on the activation, blended by the quintic ``mju_sigmoid`` over ``tausmooth``),
    integrated by Euler and clamped to the activation range. The other derivatives of these rows
    are zero (:func:`_muscles_in_closed_form`): an activation depends on no other state and an
    excitation moves no other activation. They replace the 2 nu perturbed steps of the excitation
    columns of ``mjd_transitionFD`` and its activation rows."""
    n = act.shape[-1]
    lo, hi = model.actuator_ctrlrange[:n].T
    limited = model.actuator_ctrllimited[:n].astype(bool)
    u = np.where(limited, np.clip(ctrl, lo, hi), ctrl)
    passes = (~limited | ((ctrl >= lo) & (ctrl <= hi))) & (u >= 0.0) & (u <= 1.0)  # the clamps' slopes
    u = np.clip(u, 0.0, 1.0)
    tau_act0, tau_deact0, width = model.actuator_dynprm[:n, :3].T
    inside = (act > 0.0) & (act < 1.0)  # MuJoCo clamps the activation in the time constants
    scale = 0.5 + 1.5 * np.clip(act, 0.0, 1.0)
    tau_act, tau_deact = tau_act0 * scale, tau_deact0 / scale
    dtau_act = np.where(inside, 1.5 * tau_act0, 0.0)
    dtau_deact = np.where(inside, -1.5 * tau_deact0 / scale ** 2, 0.0)
    excess = u - act
    smooth = width >= mujoco.mjMINVAL
    w = np.where(smooth, width, 1.0)
    x = np.clip(excess / w + 0.5, 0.0, 1.0)
    blend = np.where(smooth, x ** 3 * (3 * x * (2 * x - 5) + 10), (excess > 0).astype(float))
    tau = tau_deact + (tau_act - tau_deact) * blend
    dtau_dexcess = np.where(smooth, (tau_act - tau_deact) * 30 * x ** 2 * (x - 1) ** 2 / w, 0.0)
    floored = np.maximum(tau, mujoco.mjMINVAL)  # MuJoCo divides by max(mjMINVAL, tau)
    live = tau > mujoco.mjMINVAL
    d_excess = np.where(live, (tau - excess * dtau_dexcess) / floored ** 2, 1.0 / mujoco.mjMINVAL)
    d_scale = np.where(live, -excess * (blend * dtau_act + (1 - blend) * dtau_deact) / floored ** 2, 0.0)
    h = model.opt.timestep
    act_lo, act_hi = model.actuator_actrange[:n].T
    after = act + h * excess / floored
    free = (after >= act_lo) & (after <= act_hi)
    return np.where(free, 1.0 + h * (d_scale - d_excess), 0.0), np.where(passes & free, h * d_excess, 0.0)


class Endpoint:
    """Objective-point x position (m) and vertical velocity (m/s) at T from y = (qpos, qvel), by
    ``mj_forward`` (the sensors the engine reads at T), with central-difference derivatives."""

    def __init__(self, task: CompiledTask):
        m = task.model
        self.model, self.data = m, mujoco.MjData(m)
        point = "hand" if task.task.objective_point == "hand" else "wrist"
        self._pos = m.sensor(f"{point}_pos").adr[0]
        self._vel = m.sensor(f"{point}_vel").adr[0] + 1  # y: vertical
        self.n = m.nq + m.nv

    def value(self, y: np.ndarray) -> np.ndarray:
        m, d = self.model, self.data
        d.qpos[:], d.qvel[:] = y[: m.nq], y[m.nq:]
        mujoco.mj_forward(m, d)
        return np.array([d.sensordata[self._pos], d.sensordata[self._vel]])

    def jacobian(self, y: np.ndarray, step: float = np.finfo(float).eps ** (1 / 3)) -> np.ndarray:
        """(2, nq + nv)."""
        cols = []
        for j in range(self.n):
            e = np.zeros(self.n)
            e[j] = step * max(1.0, abs(y[j]))
            cols.append((self.value(y + e) - self.value(y - e)) / (2 * e[j]))
        return np.stack(cols, axis=1)

    def hessian(self, y: np.ndarray, weights: np.ndarray, step: float = 1e-4) -> np.ndarray:
        """(nq + nv)^2 Hessian of weights . value, by central differences of :meth:`jacobian`."""
        cols = []
        for j in range(self.n):
            e = np.zeros(self.n)
            e[j] = step
            cols.append(weights @ (self.jacobian(y + e) - self.jacobian(y - e)) / (2 * step))
        h = np.stack(cols, axis=1)
        return 0.5 * (h + h.T)
