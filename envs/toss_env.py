"""``Arm28Toss-v0`` / ``Arm26Toss-v0``: the report's vertical ball toss as a Gymnasium environment.

## Action
Muscle excitations in [0, 1]^n (n = 8 for Arm28: TRIlong, TRIlat, TRImed, BIClong, BICshort, BRA,
DeltAnt, DeltPost; 6 for Arm26), held for one control interval (``control_dt``, default 10 ms, 200
decisions per 2-s episode). Values outside [0, 1] are clipped; a wrong shape, a dtype that is not
real numbers (complex, object, bool), NaN or inf raises ValueError.

## Observation (float32)
| index | what | unit |
|---|---|---|
| 0 .. nq-1 | joint angles r_shoulder_elev, r_elbow_flex | rad |
| nq .. 2nq-1 | joint velocities | rad/s |
| next n | muscle activations | - |
| next n_f | normalised fibre lengths l_fibre / l_opt (compliant ``thelen`` muscles: n_f = n; rigid: 0) | - |
| next 1 | time remaining T - t | s |
| next 3 | hand position (forearm-hand mass centre), ground frame, y up | m |
| next 3 | hand velocity | m/s |

## Reward
Sparse by default: 0 on every step but the last, where it is
``objective - penalty_weight * violation``: the hand's vertical velocity at T (m/s) minus the
weighted total constraint violation (``CompiledTask.metrics``: hand behind the torso in m, joint
angles outside their ranges in rad). With ``dense_reward=True`` the same total is paid out as it
accrues: each step gets the change of the objective point's vertical velocity and minus
``penalty_weight`` times the growth of the running violation; the episode's return is identical
for every trajectory, so the optimum does not move.

## Starting state
The model's default pose at rest with the static-optimization activations that hold it (the same
start as every optimizer). ``reset_noise_scale`` adds uniform noise to the joint angles.

## Model error
A robust task (``TossTask.model_error > 0``) runs each episode on one model of its model-error set,
drawn uniformly at ``reset`` (domain randomisation); ``info`` at the end names it (``variant``).
The rollout engine judges a controller on every model of the set (worst case).

## Episode end
``terminated=True`` at T: the task ends there and the time remaining is observed, so it is a true
terminal state, not a truncation. A numerical failure (non-finite state, MuJoCo warning) also
terminates, with reward ``-failure_penalty``. ``info`` carries the task metrics at the end
(``objective_mps``, ``constraints``, ``violation``, ``feasible``, ``failure``). After either
termination, and before the first ``reset()``, ``step()`` raises RuntimeError.

## Arguments
``model`` ('arm28'), ``gravity`` (None: Earth's; a number >= 0 is its magnitude downward, or a
3-vector), ``hand_load`` (None, a ``HandLoad`` or a dict of its fields), ``control_dt`` (0.01),
``penalty_weight`` (10.0), ``dense_reward`` (False), ``reset_noise_scale`` (0.0),
``failure_penalty`` (100.0), ``render_mode`` (None or 'rgb_array'), ``task`` (None, or a whole
``TossTask`` instead of the individual task options), ``width`` and ``height`` of rendered frames
(480, 480), ``model_error`` (0.0: ``TossTask.model_error``, see Model error).

## Registration
``predkin/Arm28Toss-v0`` and ``predkin/Arm26Toss-v0`` (also without the namespace), with
``max_episode_steps`` 200: the default task's decisions, so that Gymnasium's ``TimeLimit`` also
reports ``truncated=True`` on the step where the episode terminates at T. Gymnasium applies that
limit outside the environment, where the environment cannot see it: with a ``control_dt`` below
10 ms pass ``gymnasium.make(..., max_episode_steps=round(2 / control_dt))``.

## Version history
v0: first version.
"""
from __future__ import annotations

import dataclasses

import gymnasium as gym
import mujoco
import numpy as np

from envs.mjcf import HandLoad
from envs.rollout import state_slices
from envs.task import TossTask

TASK_OPTIONS = ("model", "gravity", "hand_load", "control_dt")


def _gravity(value):
    """None, a magnitude (m/s^2, >= 0, pointing down) or a 3-vector -> the task's gravity vector."""
    if value is None:
        return None
    if isinstance(value, (bool, str, bytes)) or not (np.isscalar(value) or np.ndim(value) == 1):
        raise ValueError(f"gravity must be None, a number (its magnitude downward) or a 3-vector, got {value!r}")
    if np.isscalar(value):
        if not isinstance(value, (int, float, np.integer, np.floating)):
            raise ValueError(f"gravity must be a real number, got {value!r}")
        if not np.isfinite(value) or value < 0:
            raise ValueError(f"gravity's magnitude must be finite and >= 0 (it points down), got {value}; "
                             "give a 3-vector for another direction")
        return (0.0, -float(value), 0.0)
    if len(value) != 3 or not all(isinstance(x, (int, float, np.integer, np.floating))
                                  and not isinstance(x, bool) for x in value):
        raise ValueError(f"gravity must be a number or a 3-vector of real numbers, got {value!r}")
    g = tuple(float(x) for x in value)
    if not np.all(np.isfinite(g)):
        raise ValueError(f"gravity must be finite, got {value!r}")
    return g


def _hand_load(value) -> HandLoad:
    if value is None:
        return HandLoad()
    if isinstance(value, HandLoad):
        return value
    if isinstance(value, dict):
        unknown = set(value) - {f.name for f in dataclasses.fields(HandLoad)}
        if unknown:
            raise ValueError(f"hand_load: unknown fields {sorted(unknown)}")
        return HandLoad(**value)
    raise ValueError(f"hand_load must be None, a HandLoad or a dict, got {type(value).__name__}")


def real_array(value, shape: tuple, name: str) -> np.ndarray:
    """``value`` as a float array of ``shape``; a dtype that is not real numbers (complex, object,
    bool) or another shape is a ValueError naming ``name``."""
    a = np.asarray(value)
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise ValueError(f"{name} must be real numbers, got an array of dtype {a.dtype}")
    a = a.astype(float)
    if a.shape != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {a.shape}")
    return a


class ArmTossEnv(gym.Env):
    __doc__ = __doc__  # the module docstring documents the environment, as Gymnasium's envs do

    metadata = {"render_modes": ["rgb_array"], "render_fps": 100}

    def __init__(self, model: str = "arm28", gravity=None, hand_load=None, control_dt: float = 0.01,
                 penalty_weight: float = 10.0, dense_reward: bool = False, reset_noise_scale: float = 0.0,
                 failure_penalty: float = 100.0, render_mode: str | None = None, task: TossTask | None = None,
                 width: int = 480, height: int = 480, model_error: float = 0.0):
        if task is None:
            task = TossTask(model=model, gravity=_gravity(gravity), hand_load=_hand_load(hand_load),
                            control_dt=float(control_dt), model_error=model_error)
        for name, value in (("penalty_weight", penalty_weight), ("reset_noise_scale", reset_noise_scale),
                            ("failure_penalty", failure_penalty)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.task = task.compile()
        self.penalty_weight, self.dense_reward = float(penalty_weight), bool(dense_reward)
        self.reset_noise_scale, self.failure_penalty = float(reset_noise_scale), float(failure_penalty)
        self.render_mode, self._size = render_mode, (height, width)
        # One frame per decision: a frame rate that follows the control interval.
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / self.task.task.control_dt}
        self.model = self.task.model
        self.variant = "nominal"
        """The model-error variant the episode runs on (``Model error``)."""
        self.data = mujoco.MjData(self.model)
        self._renderer = None
        t = self.task
        nq, n = self.model.nq, t.n_muscles
        self.action_space = gym.spaces.Box(0.0, 1.0, shape=(n,), dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(2 * nq + n + len(t.fiber_index) + 7,), dtype=np.float32)
        self._slices = state_slices(self.model)
        self._point = self.model.site("hand" if t.task.objective_point == "hand" else "wrist").id
        self._hand = self.model.site("hand").id
        self._q_path = np.empty((1, t.n_controls * t.n_substeps + 1, nq))
        self._phase = "new"
        """'new' (never reset), 'running', or 'ended' (terminated; step() waits for reset())."""

    # -- Gymnasium API --------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.begin_episode(self.np_random)
        return self.observation(), {}

    def begin_episode(self, rng: np.random.Generator) -> None:
        """Put ``data`` (and ``model``, ``variant``) at the start of an episode, drawing the variant
        and the start noise from ``rng`` as ``reset`` does with ``np_random`` (the vector
        environment, ``envs.vector``, starts each of its arms through this)."""
        t, d = self.task, self.data
        if len(t.variants) > 1:  # the variants share sizes, so one MjData serves them all
            self.variant = list(t.variants)[int(rng.integers(len(t.variants)))]
            self.model = t.variants[self.variant]
        mujoco.mj_resetData(self.model, d)
        mujoco.mj_setState(self.model, d, t.initial_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        if self.reset_noise_scale > 0:
            d.qpos[:] += rng.uniform(-self.reset_noise_scale, self.reset_noise_scale, self.model.nq)
            t.set_muscles_at_rest(d, t.initial_activation)  # compliant fibres at rest in the moved pose
        mujoco.mj_forward(self.model, d)
        self._step, self._failure, self._phase = 0, None, "running"
        self._q_path[0, 0] = d.qpos
        self._last_potential = 0.0  # at rest in the start pose: no velocity, no violation

    def step(self, action):
        t, d = self.task, self.data
        if self._phase == "new":
            raise RuntimeError("step() called before reset(); call reset() to start an episode")
        if self._phase == "ended":
            raise RuntimeError("step() called after the episode ended; call reset()")
        a = real_array(action, (t.n_muscles,), "action")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action contains NaN or inf: {a}")
        d.ctrl[: t.n_muscles] = np.clip(a, 0.0, 1.0)
        start = self._step * t.n_substeps
        for k in range(t.n_substeps):
            mujoco.mj_step(self.model, d)
            self._q_path[0, start + k + 1] = d.qpos
        self._step += 1
        mujoco.mj_forward(self.model, d)
        self._check_failure()
        done = self._step == t.n_controls or self._failure is not None
        if done:
            self._phase = "ended"
        info = {}
        if self._failure is not None:
            reward = -self.failure_penalty
            info = {"objective_mps": None, "feasible": False, "failure": self._failure}
        elif done or self.dense_reward:
            # The potential: objective-point vertical velocity minus weighted violation so far.
            metrics = self._metrics()
            potential = float(metrics.objective[0] - self.penalty_weight * metrics.violation[0])
            reward = potential - self._last_potential if self.dense_reward else potential
            self._last_potential = potential
            if done:
                info = metrics.record(0)
                if len(t.variants) > 1:
                    info["variant"] = self.variant
        else:
            reward = 0.0
        return self.observation(), reward, done, False, info

    @property
    def dt(self) -> float:
        """Seconds of simulated time per ``step`` (the control interval)."""
        return self.task.task.control_dt

    def render(self):
        """The current frame (``rgb_array`` mode), rendered on demand: ``step`` never renders."""
        if self.render_mode != "rgb_array":
            return None
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.model, *self._size)
        self._renderer.update_scene(self.data, camera="side")
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- internals ------------------------------------------------------------------------------
    def observation(self) -> np.ndarray:
        """The observation of the current state (module docstring, Observation)."""
        d, t = self.data, self.task
        vel = np.empty(6)
        mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_SITE, self._hand, vel, 0)
        remaining = t.task.duration - self._step * t.task.control_dt
        return np.concatenate([d.qpos, d.qvel, d.act[t.activation_index], d.act[t.fiber_index], [remaining],
                               d.site_xpos[self._hand], vel[3:]]).astype(np.float32)

    def _metrics(self):
        d, k = self.data, self._step * self.task.n_substeps + 1
        vel = np.empty(6)
        mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_SITE, self._point, vel, 0)
        return self.task.metrics(self._q_path[:, :k], d.site_xpos[self._point][None], vel[3:][None])

    def _check_failure(self):
        d = self.data
        if not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            self._failure = f"non-finite state at t = {d.time:.4f} s"
        elif d.warning.number.any():  # one array read; iterating the warning structs costs 40 times more
            self._failure = f"MuJoCo warning at t = {d.time:.4f} s"
