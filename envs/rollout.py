"""The rollout engine: batches of excitation time series through MuJoCo's native ``mujoco.rollout``.

In: excitations (batch x n_controls x n_muscles), each held for one control interval. Out: a
:class:`Rollouts` record with joint angles and velocities, activations, tendon lengths, muscle
forces, hand (and wrist) position and velocity at every control time ``t = 0, dt_c, ..., T``, and
the task metrics of every rollout (``CompiledTask.metrics``, from the joint angles at every
physics step).

All rollouts of a call run in one ``mujoco.rollout`` call on a persistent thread pool (by default
``envs.fanout.cores()``: every core, or a Ray task's CPUs): no Python runs per physics step.
Results do not depend on the thread count.

A robust task (``model_error > 0``) is judged on its model-error set (``CompiledTask.variants``):
every rollout then runs once per variant in the same call, the trajectories returned are the
nominal model's, and the metrics are the worst case (``envs.task.worst_case``).

``mujoco.rollout`` records sensors before each step integrates (sensor row k is time k * dt), so
one extra physics step is taken to read the sensors at exactly T. A MuJoCo warning (which makes
``mujoco.rollout`` freeze the rest of that rollout), a non-finite state or a runaway velocity marks
that rollout failed, with a reason; the others are unaffected.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from mujoco import rollout as mj_rollout

from envs import thelen
from envs.fanout import cores
from envs.muscle import MIN_ACTIVATION
from envs.task import CompiledTask, TaskMetrics, worst_case

MAX_JOINT_SPEED = 500.0
"""rad/s above which a rollout is declared diverged (a toss peaks near 40 rad/s)."""


def state_slices(model: mujoco.MjModel, spec: int = mujoco.mjtState.mjSTATE_FULLPHYSICS.value) -> dict[str, slice]:
    """Where each component (time, qpos, qvel, act, ...) lies in a MuJoCo state vector of ``spec``."""
    spec = int(spec)
    out, offset, bit = {}, 0, 1
    while bit <= spec:
        if spec & bit:
            size = mujoco.mj_stateSize(model, bit)
            out[mujoco.mjtState(bit).name.removeprefix("mjSTATE_").lower()] = slice(offset, offset + size)
            offset += size
        bit <<= 1
    return out


def validate_excitations(excitations, n_controls: int, n_muscles: int) -> np.ndarray:
    """(B, n_controls, n_muscles) float array, clipped to [0, 1]; wrong shapes and NaN/inf raise."""
    exc = np.asarray(excitations, dtype=float)
    if exc.ndim == 2:
        exc = exc[None]
    if exc.ndim != 3 or exc.shape[1:] != (n_controls, n_muscles):
        raise ValueError(f"excitations must have shape (batch, {n_controls}, {n_muscles}) or "
                         f"({n_controls}, {n_muscles}), got {np.shape(excitations)}")
    if exc.shape[0] == 0:
        raise ValueError("excitations: empty batch")
    if not np.all(np.isfinite(exc)):
        bad = np.argwhere(~np.isfinite(exc))[0]
        raise ValueError(f"excitations contain NaN or inf (first at batch {bad[0]}, step {bad[1]}, muscle {bad[2]})")
    return np.clip(exc, 0.0, 1.0)


@dataclass
class Rollouts:
    """A batch of simulated tosses; arrays are (B, n_controls + 1, ...) at ``times`` unless noted."""

    times: np.ndarray
    excitation: np.ndarray  # (B, n_controls, n_muscles), as applied (clipped)
    q: np.ndarray
    qdot: np.ndarray
    activation: np.ndarray
    """The activation the force sees, in [``MIN_ACTIVATION``, 1] (a compliant muscle's state may lie below)."""
    fiber_length: np.ndarray | None
    """Normalised fibre lengths (compliant muscles); None for the rigid-tendon model."""
    tendon_length: np.ndarray
    muscle_force: np.ndarray  # N, tension (actuator plus tendon spring)
    hand_pos: np.ndarray
    hand_vel: np.ndarray
    wrist_pos: np.ndarray
    wrist_vel: np.ndarray
    metrics: TaskMetrics
    """The task's metrics: for a robust task, the worst case over its variants."""
    variant_metrics: dict[str, TaskMetrics] | None = None
    """Variant name -> its metrics (robust tasks only)."""

    def __len__(self) -> int:
        return self.q.shape[0]


class RolloutEngine:
    """Simulates batches of tosses of one compiled task."""

    def __init__(self, task: CompiledTask, nthread: int | None = None):
        self.task = task
        self.model = task.model
        self.nthread = cores() if nthread is None else int(nthread)
        if self.nthread < 1:
            raise ValueError(f"nthread must be >= 1, got {nthread}")
        self._datas = [mujoco.MjData(self.model) for _ in range(self.nthread)]
        self._pool = mj_rollout.Rollout(nthread=self.nthread if self.nthread > 1 else 0)
        thelen.install_for(self.model)
        self._slices = state_slices(self.model)
        m = self.model
        self._sensor = {name: slice(m.sensor(name).adr[0], m.sensor(name).adr[0] + m.sensor(name).dim[0])
                        for name in ("hand_pos", "hand_vel", "wrist_pos", "wrist_vel")}
        self._joint_sensors = [m.sensor(f"{c}_pos").adr[0] for c in task.coordinates]
        self._joint_vel_sensors = [m.sensor(f"{c}_vel").adr[0] for c in task.coordinates]
        self._length_sensors = [m.sensor(f"{mu}_length").adr[0] for mu in task.muscles]
        self._force_sensors = [m.sensor(f"{mu}_force").adr[0] for mu in task.muscles]
        tendons = [m.tendon(mu).id for mu in task.muscles]
        self._spring_k = m.tendon_stiffness[tendons]
        self._spring_start = m.tendon_lengthspring[tendons, 1]
        self.n_steps = task.n_controls * task.n_substeps + 1  # + 1: sensors at exactly T

    def controls(self, excitations: np.ndarray) -> np.ndarray:
        """Per-physics-step MuJoCo controls (B, n_steps, nu): held excitations, device actuators 0."""
        t = self.task
        batch = excitations.shape[0]
        ctrl = np.zeros((batch, self.n_steps, self.model.nu))
        ctrl[:, :-1, : t.n_muscles] = np.repeat(excitations, t.n_substeps, axis=1)
        ctrl[:, -1, : t.n_muscles] = excitations[:, -1]
        return ctrl

    def raw(self, excitations: np.ndarray, initial_state: np.ndarray | None = None, variants: bool = False):
        """One ``mujoco.rollout`` call: (state0, state, sensordata) at every physics step.

        ``initial_state``: None (the task's static start), one full-physics state, or one per rollout.
        ``variants``: run every rollout on each of the task's K variants; the outputs then hold
        B * K rows, rollout b on variant k at row b * K + k.
        """
        ctrl = self.controls(excitations)
        batch = ctrl.shape[0]
        models = list(self.task.variants.values()) if variants else [self.model]
        state0 = np.asarray(self.task.initial_state if initial_state is None else initial_state, dtype=float)
        nstate = self.task.initial_state.size
        if state0.shape == (nstate,):
            state0 = np.tile(state0, (batch, 1))
        elif state0.shape != (batch, nstate):
            raise ValueError(f"initial_state must have shape ({nstate},) or ({batch}, {nstate}), got {state0.shape}")
        if len(models) > 1:
            ctrl, state0 = np.repeat(ctrl, len(models), axis=0), np.repeat(state0, len(models), axis=0)
        state0 = np.ascontiguousarray(state0)
        rows = state0.shape[0]
        state = np.empty((rows, self.n_steps, nstate))
        sensordata = np.empty((rows, self.n_steps, self.model.nsensordata))
        self._pool.rollout(models * batch, self._datas, state0, ctrl, state=state,
                           sensordata=sensordata, skip_checks=True, nstep=self.n_steps,
                           initial_warmstart=None)
        return state0, state, sensordata

    def q_path(self, state0: np.ndarray, state: np.ndarray) -> np.ndarray:
        """Joint angles at every physics step t = 0 .. T (state row k is time (k + 1) dt)."""
        s = self._slices["qpos"]
        return np.concatenate([state0[:, None, s], state[:, :-1, s]], axis=1)

    def variant_metrics(self, state0: np.ndarray, state: np.ndarray, sensordata: np.ndarray,
                        q_path: np.ndarray | None = None) -> dict[str, TaskMetrics]:
        """Variant name -> task metrics of the rollouts of :meth:`raw` with ``variants=True``
        (``q_path``: their :meth:`q_path`, if the caller has it)."""
        names = list(self.task.variants)
        point = "hand" if self.task.task.objective_point == "hand" else "wrist"
        failure = self.failures(state, state0)
        if len(names) > 1:
            failure = [None if f is None else f"{names[i % len(names)]} model: {f}" for i, f in enumerate(failure)]
        q_path = self.q_path(state0, state) if q_path is None else q_path
        metrics = self.task.metrics(q_path, sensordata[:, -1, self._sensor[f"{point}_pos"]],
                                    sensordata[:, -1, self._sensor[f"{point}_vel"]], failure)
        return {name: metrics.take(slice(k, None, len(names))) for k, name in enumerate(names)}

    def simulate(self, excitations, initial_state: np.ndarray | None = None) -> Rollouts:
        """Simulate a batch; ``initial_state`` as in :meth:`raw` (default: the static start)."""
        t = self.task
        exc = validate_excitations(excitations, t.n_controls, t.n_muscles)
        state0, state, sens = self.raw(exc, initial_state, variants=True)
        q_path = self.q_path(state0, state)
        by_variant = self.variant_metrics(state0, state, sens, q_path)
        n_variants = len(by_variant)
        nominal = slice(None, None, n_variants)  # rollout b on the nominal model is row b * K
        state0, state, sens, q_path = state0[nominal], state[nominal], sens[nominal], q_path[nominal]
        s = self._slices

        idx = np.arange(t.n_controls + 1) * t.n_substeps
        at = sens[:, idx]
        act_rows = np.concatenate([state0[:, None, s["act"]], state[:, idx[1:] - 1, s["act"]]], axis=1)
        length = at[:, :, self._length_sensors]
        # The activation the force sees: OpenSim's rule lets a compliant muscle's state fall below
        # the minimum (envs/native/thelen.c); the force, and OpenSim's getActivation, clamp it.
        activation = np.clip(act_rows[:, :, t.activation_index], MIN_ACTIVATION, 1.0)
        if t.compliant:
            # The compliant muscles' path lengths (tabulated paths from the joint angles) and tension.
            length = t.muscle_lengths(q_path[:, idx], length)
            fiber = act_rows[:, :, t.fiber_index]
            force = t.tendon_forces(activation, fiber, length)
        else:
            # Muscle tension: the actuator's force plus the tendon spring's (the stiff passive part).
            fiber = None
            force = -at[:, :, self._force_sensors] + self._spring_k * np.maximum(0.0, length - self._spring_start)
        metrics = worst_case(list(by_variant.values()))
        return Rollouts(
            times=t.control_times.copy(), excitation=exc,
            q=at[:, :, self._joint_sensors], qdot=at[:, :, self._joint_vel_sensors],
            activation=activation, fiber_length=fiber, tendon_length=length, muscle_force=force,
            hand_pos=at[:, :, self._sensor["hand_pos"]], hand_vel=at[:, :, self._sensor["hand_vel"]],
            wrist_pos=at[:, :, self._sensor["wrist_pos"]], wrist_vel=at[:, :, self._sensor["wrist_vel"]],
            metrics=metrics, variant_metrics=by_variant if n_variants > 1 else None)

    def failures(self, state: np.ndarray, state0: np.ndarray) -> list:
        """Per rollout None, or why it failed (MuJoCo warning/reset, non-finite state, divergence)."""
        s, dt = self._slices, self.model.opt.timestep
        expected = state0[:, None, s["time"]][..., 0] + dt * np.arange(1, self.n_steps + 1)
        time_ok = np.isclose(state[:, :, s["time"]][..., 0], expected, rtol=0, atol=dt * 1e-6)
        finite = np.all(np.isfinite(state), axis=2)
        speed_ok = np.all(np.abs(np.nan_to_num(state[:, :, s["qvel"]], nan=np.inf)) < MAX_JOINT_SPEED, axis=2)
        out = []
        for b in range(state.shape[0]):
            reason = None
            for ok, what in ((finite[b], "non-finite state"), (time_ok[b], "MuJoCo warning (simulation reset or frozen)"),
                             (speed_ok[b], f"divergence (joint speed above {MAX_JOINT_SPEED:g} rad/s)")):
                if not ok.all():
                    k = int(np.argmin(ok))
                    reason = f"{what} at t = {(k + 1) * dt:.4f} s"
                    break
            out.append(reason)
        return out

    def close(self):
        self._pool.close()

    def __enter__(self) -> "RolloutEngine":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
