"""N toss environments as one Gymnasium ``VectorEnv``, their arms stepped together natively.

    venv = gymnasium.make_vec("predkin/Arm28Toss-v0", num_envs=64)      # after ``import envs``

is :class:`ArmTossVector`: for the same keyword arguments, seeds and actions it gives the
observations, rewards, terminations, truncations and infos of N copies of
``gymnasium.make("predkin/Arm28Toss-v0")`` (``TimeLimit`` included) in ``SyncVectorEnv``, to the
last bit. :class:`HoldActionVector` is N copies of ``envs.wrappers.make_learnable`` likewise
(:func:`make_learnable_vector`). ``agents.vec_env`` serves either to Stable-Baselines3.

## Stepping
The arms are the simulations of one ``mujoco.batch.Batch`` (MuJoCo's native batch, on a thread
pool of ``envs.fanout.cores()`` by default; the native Thelen muscle runs inside its threads). A step is one
native call that advances every stepping arm by its control interval (``HoldActionVector``: by
the k intervals of a decision) and records its state at every physics step, for the path
constraints, and one that computes the kinematics at the new states, for the observations. Each
arm runs on the model of its episode (``model_error``: the one drawn at its reset). Arms do not
go through ``mujoco.rollout``: each of its calls starts from a state without the constraint
solver's warm start, which the joint stops' forces depend on in the last bits
(docs/decisions.md, The vector environment). An arm whose call raises a MuJoCo warning, which
makes the native batch stop stepping it, is set back and stepped on as the single environment
steps, so its failure is the single environment's.

## Autoreset
``metadata["autoreset_mode"]`` is Gymnasium's: ``NEXT_STEP`` (the default, as ``SyncVectorEnv``):
the step after an arm's episode ended resets that arm, ignores its action and returns its first
observation, reward 0 and an empty info; ``SAME_STEP``: the arm resets in the step that ended its
episode, whose observation and info are then ``info["final_obs"]`` and ``info["final_info"]``;
``DISABLED``: an ended arm waits for ``reset(options={"reset_mask": mask})``, and a step before
that raises RuntimeError. ``step`` packs infos as Gymnasium's vector environments do (key ->
array, ``"_" + key`` -> which arms have it); :meth:`ArmTossVector.step_each` gives one dict per arm.

## Arguments
``num_envs``; ``max_episode_steps`` (None: no time limit; ``make_vec`` passes the registration's
200, as ``make`` wraps each environment in ``TimeLimit``); ``autoreset_mode`` (an
``AutoresetMode`` or its value); ``nthread`` (None: ``envs.fanout.cores()``); and the keyword arguments of
``ArmTossEnv`` but ``render_mode``, ``width`` and ``height``: a vector does not render.
"""
from __future__ import annotations

import importlib

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from mujoco import batch as mj_batch

from envs import thelen
from envs.fanout import cores
from envs.rollout import state_slices
from envs.toss_env import ArmTossEnv, real_array
from envs.wrappers import HoldAction

FULL = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
INTEGRATION = int(mujoco.mjtState.mjSTATE_INTEGRATION)
"""A batch row: the full physics state with the controls and the constraint solver's warm start."""
VELOCITY_STAGE = int(mujoco.mjtStage.mjSTAGE_VEL)
_NUMBER = 1
"""Where the count lies in MuJoCo's ``mjWarningStat`` (``lastinfo``, ``number``)."""


class ArmTossVector(VectorEnv):
    __doc__ = __doc__

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int, max_episode_steps: int | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, nthread: int | None = None,
                 **env_kwargs):
        for name, value, least in (("num_envs", num_envs, 1), ("max_episode_steps", max_episode_steps, 1),
                                   ("nthread", nthread, 1)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer))
                                      or value < least):
                raise ValueError(f"{name} must be a whole number >= {least}, got {value!r}")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ValueError(f"autoreset_mode must be one of {[m.value for m in AutoresetMode]}, "
                             f"got {autoreset_mode!r}") from None
        for name in ("render_mode", "width", "height"):
            if name in env_kwargs:
                raise ValueError(f"{name}: a vector environment does not render; render an ArmTossEnv")
        self.env = ArmTossEnv(**env_kwargs)
        """The arms' options and task; each arm's episodes start on it (``ArmTossEnv.begin_episode``)."""
        self.task = self.env.task
        self.num_envs = int(num_envs)
        self.max_episode_steps = None if max_episode_steps is None else int(max_episode_steps)
        self.hold = self._hold(self.env)
        """None, or the ``HoldAction`` whose checks, action map and repeat every arm follows."""
        self._repeat = 1 if self.hold is None else self.hold.k
        self.single_observation_space = self.env.observation_space
        self.single_action_space = (self.env if self.hold is None else self.hold).action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        self.render_mode = None

        model = self.task.model
        thelen.install_for(model)
        self.nthread = cores() if nthread is None else int(nthread)
        self._batch = mj_batch.Batch(model, self.num_envs, nthread=self.nthread)
        self._models = [model] * self.num_envs
        self._batch.set_models(self._models)
        self._models_changed = False
        self._sensordata = self._batch.bind("sensordata")  # bound before any call: refreshed by every call
        self._row = state_slices(model, INTEGRATION)
        self._full = state_slices(model, FULL)
        point = "hand" if self.task.task.objective_point == "hand" else "wrist"
        self._sensor = {f"{kind}_{what}": slice(model.sensor(f"{name}_{what}").adr[0],
                                                model.sensor(f"{name}_{what}").adr[0] + 3)
                        for kind, name in (("hand", "hand"), ("point", point)) for what in ("pos", "vel")}

        n, shape = self.num_envs, self.single_observation_space.shape
        self._rng: list[np.random.Generator | None] = [None] * n
        self._started = np.zeros(n, dtype=bool)
        self._ended = np.zeros(n, dtype=bool)
        self._steps = np.zeros(n, dtype=int)
        self._extrema = np.zeros((n, 2, model.nq))
        """Each arm's lowest and highest joint angles so far: all its episode's path the metrics read."""
        self._potential = np.zeros(n)
        self._variant = ["nominal"] * n
        self._obs = np.zeros((n, *shape), dtype=self.single_observation_space.dtype)
        self._series = np.zeros((n, self.task.n_controls, self.task.n_muscles)) if self.hold is not None else None
        """Each arm's excitations so far (``HoldAction``'s ``info["excitations"]``)."""

    @property
    def dt(self) -> float:
        """Seconds of simulated time per ``step``."""
        return self.env.dt * self._repeat

    def _hold(self, env: ArmTossEnv) -> HoldAction | None:
        return None

    def _excitations(self, actions: np.ndarray) -> np.ndarray:
        """The excitations that the arms' actions (m, n) apply, as the single environment (under
        the ``HoldAction``) applies them."""
        return np.clip(actions if self.hold is None else self.hold.excitation(actions), 0.0, 1.0)

    # -- Gymnasium API --------------------------------------------------------------------------
    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        """Start the episodes of every arm (or of ``options["reset_mask"]``'s); seeds as
        ``SyncVectorEnv``'s: None, an int (arm i gets seed + i) or one seed (or None) per arm."""
        if seed is None or isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [None if seed is None else int(seed) + i for i in range(self.num_envs)]
        elif not isinstance(seed, (list, tuple)):
            raise ValueError(f"seed must be None, an int or a list of one seed (or None) per arm, got {seed!r}")
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed: a list of seeds needs one per arm ({self.num_envs}), got {len(seeds)}")
        mask = np.ones(self.num_envs, dtype=bool)
        if options is not None and "reset_mask" in options:
            mask = options["reset_mask"]
            if not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == (self.num_envs,)):
                raise ValueError(f"options['reset_mask'] must be a bool array of shape ({self.num_envs},), "
                                 f"got {mask!r}")
            if not mask.any():
                raise ValueError("options['reset_mask'] resets no arm")
        for i in np.flatnonzero(mask):
            if seeds[i] is not None or self._rng[i] is None:
                self._rng[i] = seeding.np_random(seeds[i])[0]
            self._start(i)
        return self._obs.copy(), {}

    def step(self, actions):
        obs, rewards, terminations, truncations, per_arm = self.step_each(actions)
        infos: dict = {}
        for i, info in enumerate(per_arm):
            infos = self._add_info(infos, info, i)
        return obs, rewards, terminations, truncations, infos

    def step_each(self, actions):
        """:meth:`step` with ``infos`` as a list of one dict per arm."""
        if not self._started.all():
            raise RuntimeError("step() called before reset(); call reset() to start an episode")
        mode = self.metadata["autoreset_mode"]
        if mode == AutoresetMode.DISABLED and self._ended.any():
            raise RuntimeError(f"step() called after the episodes of arms {np.flatnonzero(self._ended).tolist()} "
                               "ended; call reset(options={'reset_mask': ...}) for them")
        a = real_array(actions, self.action_space.shape, "actions")
        resetting = self._ended if mode == AutoresetMode.NEXT_STEP else np.zeros(self.num_envs, dtype=bool)
        ids = np.flatnonzero(~resetting)
        bad = ids[~np.all(np.isfinite(a[ids]), axis=1)]
        if bad.size:
            raise ValueError(f"actions[{bad[0]}] contains NaN or inf: {a[bad[0]]}")
        rewards = np.zeros(self.num_envs)
        terminations = np.zeros(self.num_envs, dtype=bool)
        truncations = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict] = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(resetting):
            self._start(i)
        if ids.size:
            excitations = np.zeros((self.num_envs, self.task.n_muscles))
            excitations[ids] = self._excitations(a[ids])
            self._advance(ids, excitations, rewards, terminations, truncations, infos)
        ended = terminations | truncations
        if mode == AutoresetMode.SAME_STEP:
            for i in np.flatnonzero(ended):
                infos[i] = {"final_obs": self._obs[i].copy(), "final_info": infos[i]}
                self._start(i)
            ended[:] = False
        self._ended = ended
        return self._obs.copy(), rewards, terminations, truncations, infos

    def close_extras(self, **kwargs) -> None:
        self._batch = None
        self.env.close()

    # -- internals ------------------------------------------------------------------------------
    def _start(self, i: int) -> None:
        """Arm i at the start of an episode drawn from its generator, as ``ArmTossEnv.reset``."""
        env = self.env
        env.begin_episode(self._rng[i])
        mujoco.mj_getState(env.model, env.data, self._batch.state[i], INTEGRATION)
        self._batch.warning[i] = np.stack([env.data.warning.lastinfo, env.data.warning.number], axis=1)
        if self._models[i] is not env.model:
            self._models[i] = env.model
            self._models_changed = True
        self._variant[i] = env.variant
        self._steps[i] = 0
        self._extrema[i] = env.data.qpos
        self._potential[i] = 0.0
        self._obs[i] = env.observation()
        self._started[i], self._ended[i] = True, False

    def _advance(self, ids, excitations, rewards, terminations, truncations, infos) -> None:
        """Step arms ``ids`` by ``_repeat`` control intervals at ``excitations`` (rows ``ids``),
        filling their entries of the step's outputs; an arm's episode may end at any interval."""
        b, k = self._batch, self._repeat
        if self._models_changed:
            b.set_models(self._models)
            self._models_changed = False
        b.bind("ctrl")[ids, : self.task.n_muscles] = excitations[ids]
        outputs = (excitations, rewards, terminations, truncations, infos)
        alive = ids
        # A whole decision in one call, unless a time limit may fall inside it.
        if k > 1 and (self.max_episode_steps is None or self.max_episode_steps % k == 0):
            S = self.task.n_substeps
            states, sensors, warned, redo = self._simulate(ids, k)
            going = ~redo
            for j in range(k):
                rows = np.flatnonzero(going)
                if not rows.size:
                    break
                ended = self._interval(ids[rows], states[rows, j * S:(j + 1) * S], sensors[rows, j],
                                       warned[rows, j], *outputs)
                going[rows[ended]] = False
            alive = ids[redo]
        for _ in range(k):
            if not alive.size:
                break
            states, sensors, warned, _ = self._simulate(alive, 1)
            ended = self._interval(alive, states, sensors[:, 0], warned[:, 0], *outputs)
            alive = alive[~ended]

    def _simulate(self, ids, k: int):
        """Advance arms ``ids`` by k control intervals at the controls in their rows.

        Returns (their full-physics states at every physics step (m, k * n_substeps, nstate), their
        sensors at the end of each interval (m, k, nsensordata), whether a MuJoCo warning stood at
        each interval's end (m, k), which arms the caller must step one interval at a time: those
        set back to their rows before the call, because a warning or a non-finite state came before
        the last interval or a warning stood at the start). With k = 1 no arm is set back: an arm
        whose warning stopped the native batch is set back and stepped on without stopping.
        """
        b, S = self._batch, self.task.n_substeps
        state0, warning0 = b.state[ids].copy(), b.warning[ids].copy()
        record = (FULL, "sensordata") if k > 1 else (FULL,)
        records = b.rollout(k * S, record=record, ids=ids)
        b.forward(ids, stage=VELOCITY_STAGE)
        states = records[FULL]
        sensors = np.empty((len(ids), k, self.task.model.nsensordata))
        if k > 1:  # a physics step records the sensors at its start: the last interval's end is the forward's
            sensors[:, :-1] = records["sensordata"][:, S::S]
        sensors[:, -1] = self._sensordata[ids]
        now = b.warning[ids, :, _NUMBER]
        warned = np.zeros((len(ids), k), dtype=bool)
        warned[:, -1] = np.any(now > 0, axis=1)
        stopped = np.any(now > warning0[:, :, _NUMBER], axis=1)
        redo = np.zeros(len(ids), dtype=bool)
        if k > 1:
            inner = states[:, S - 1:(k - 1) * S:S]
            finite = np.all(np.isfinite(inner[..., self._full["qpos"]]), axis=(1, 2)) & \
                np.all(np.isfinite(inner[..., self._full["qvel"]]), axis=(1, 2))
            redo = stopped | ~finite | np.any(warning0[:, :, _NUMBER] > 0, axis=1)
            b.state[ids[redo]], b.warning[ids[redo]] = state0[redo], warning0[redo]
        elif stopped.any():
            rows = np.flatnonzero(stopped)
            b.state[ids[rows]], b.warning[ids[rows]] = state0[rows], warning0[rows]
            b.step(ids[rows], nstep=S, stage=VELOCITY_STAGE)
            for name, where in self._full.items():
                states[rows, -1, where] = b.state[ids[rows], self._row[name]]
            sensors[rows, -1] = self._sensordata[ids[rows]]
            warned[rows, -1] = np.any(b.warning[ids[rows], :, _NUMBER] > 0, axis=1)
        return states, sensors, warned, redo

    def _interval(self, arms, states, sensors, warned, excitations, rewards, terminations, truncations,
                  infos) -> np.ndarray:
        """One control interval's outcome for ``arms``, as ``ArmTossEnv.step`` and ``TimeLimit``
        give it, from their states at its physics steps (m, n_substeps, nstate), sensors at its end
        and whether a warning stood then; fills their outputs and returns which episodes ended."""
        t, f = self.task, self._full
        end = states[:, -1]
        q = states[:, :, f["qpos"]]
        self._extrema[arms, 0] = np.minimum(self._extrema[arms, 0], q.min(axis=1))
        self._extrema[arms, 1] = np.maximum(self._extrema[arms, 1], q.max(axis=1))
        self._steps[arms] += 1
        if self._series is not None:
            self._series[arms, self._steps[arms] - 1] = excitations[arms]
        finite = np.all(np.isfinite(end[:, f["qpos"]]), axis=1) & np.all(np.isfinite(end[:, f["qvel"]]), axis=1)
        failed = ~finite | warned
        done = failed | (self._steps[arms] == t.n_controls)
        truncated = (np.zeros(len(arms), dtype=bool) if self.max_episode_steps is None
                     else self._steps[arms] >= self.max_episode_steps)
        reward = np.zeros(len(arms))
        reward[failed] = -self.env.failure_penalty
        paid = np.flatnonzero(~failed & (done | self.env.dense_reward))
        if paid.size:
            # The potential: objective-point vertical velocity minus weighted violation so far.
            metrics = t.metrics(self._extrema[arms[paid]], sensors[paid, self._sensor["point_pos"]],
                                sensors[paid, self._sensor["point_vel"]])
            potential = metrics.objective - self.env.penalty_weight * metrics.violation
            reward[paid] = potential - self._potential[arms[paid]] if self.env.dense_reward else potential
            self._potential[arms[paid]] = potential
        # HoldAction sums its intervals' rewards from 0.0; the single environment's is the reward itself.
        rewards[arms] = reward if self.hold is None else rewards[arms] + reward
        for r in np.flatnonzero(done):
            i = arms[r]
            if failed[r]:
                what = "non-finite state" if not finite[r] else "MuJoCo warning"
                info = {"objective_mps": None, "feasible": False, "failure": f"{what} at t = {end[r, f['time']][0]:.4f} s"}
            else:
                info = metrics.record(int(np.searchsorted(paid, r)))
                if len(t.variants) > 1:
                    info["variant"] = self._variant[i]
            infos[i] = self._final_info(i, info)
        for r in np.flatnonzero(truncated & ~done):
            infos[arms[r]] = self._final_info(arms[r], {})
        terminations[arms], truncations[arms] = done, truncated
        remaining = t.task.duration - self._steps[arms] * t.task.control_dt
        act = end[:, f["act"]]
        self._obs[arms] = np.concatenate(
            [end[:, f["qpos"]], end[:, f["qvel"]], act[:, t.activation_index], act[:, t.fiber_index],
             remaining[:, None], sensors[:, self._sensor["hand_pos"]], sensors[:, self._sensor["hand_vel"]]],
            axis=1).astype(np.float32)
        return done | truncated

    def _final_info(self, i: int, info: dict) -> dict:
        """Arm i's info at the end of its episode; under a ``HoldAction`` with its excitations."""
        if self._series is None:
            return info
        series = self._series[i].copy()
        series[self._steps[i]:] = series[self._steps[i] - 1]  # a failure's early end, padded as HoldAction pads it
        return {**info, "excitations": series}


class HoldActionVector(ArmTossVector):
    """N copies of ``envs.wrappers.make_learnable`` (``HoldAction`` over the toss): actions in
    [-1, 1] mapped to excitations about ``action_centre``, each held for ``action_repeat``
    control intervals, the intervals' rewards summed, and ``info["excitations"]`` at an episode's
    end. A decision is one native call for all arms. Arguments: ``action_repeat`` (5),
    ``action_centre`` ('static'), then those of :class:`ArmTossVector`."""

    def __init__(self, num_envs: int, action_repeat: int = 5, action_centre: str = "static", **kwargs):
        self._hold_options = (action_repeat, action_centre)
        super().__init__(num_envs, **kwargs)

    def _hold(self, env: ArmTossEnv) -> HoldAction:
        return HoldAction(env, *self._hold_options)


def make_learnable_vector(num_envs: int, env_id: str = "predkin/Arm28Toss-v0", action_repeat: int = 5,
                          action_centre: str = "static", **kwargs):
    """``num_envs`` copies of ``make_learnable(env_id, action_repeat, action_centre, **env_kwargs)``
    as one :class:`HoldActionVector`. ``kwargs``: the env options, ``max_episode_steps``
    (default: the registration's, as ``gymnasium.make``), and ``autoreset_mode`` and ``nthread``
    of the vector."""
    module, _, name = env_id.rpartition(":")
    if module:
        importlib.import_module(module)
    spec = gym.spec(name)
    if spec.vector_entry_point != "envs.vector:ArmTossVector":
        raise ValueError(f"{env_id} is not a toss environment; make_learnable_vector vectorizes only those")
    options = {**spec.kwargs, "max_episode_steps": spec.max_episode_steps, **kwargs}
    try:
        return HoldActionVector(num_envs, action_repeat, action_centre, **options)
    except TypeError as err:
        raise ValueError(f"env_kwargs for {env_id}: {err}") from None
