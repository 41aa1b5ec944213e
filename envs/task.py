"""The vertical ball toss of the report, defined once for every method.

:class:`TossTask` is frozen user input (model, horizon, control interval, environment, objective
point, constraint ranges, joint stops); :meth:`TossTask.compile` validates it and returns a
:class:`CompiledTask`: the MuJoCo model, the static start state and :meth:`CompiledTask.metrics`,
the one function that turns a trajectory into task metrics. The rollout engine, the Gymnasium
environment, the shooting problems, collocation and the RL evaluation all read it.

Task (report section 3, with the report's later joint stops):

- start at rest in the pose of :data:`START_POSES` (shoulder 0, elbow 20 deg: Arm28's default pose,
  and Arm26's too, whose own default, elbow 0, lies on the hyperextension limit) with the muscle
  activations that hold it statically (minimum sum of squared activations, ``envs.static_pose``);
- maximise the vertical velocity (m/s) at ``T = duration`` of the forearm-hand body's mass centre
  (``objective_point="hand"``, the point of the report's own code) or of the wrist marker;
- subject to, each as ``g >= 0``:
  ``hand_anterior``: the objective point's x at T (ground frame, x anterior) minus ``anterior_limit``;
  ``elbow_hyperextension``: min over time of the elbow angle minus ``hyperextension_limit`` (0);
  ``<coordinate>_lower`` / ``<coordinate>_upper``: every joint within its range at every instant
  (path constraints, by default the model's coordinate ranges; the report's IPOPT runs used elbow
  15 to 130 deg and shoulder -70 to 160 deg).
- Passive joint stops (soft MuJoCo joint limits with the stiffness and damping of the report's
  ``CoordinateLimitForce``) sit ``stop_margin`` outside the ranges, so a feasible toss never
  touches one; they keep the unstable open-loop arm from spinning through the elbow.

A task with ``model_error > 0`` is robust: it is judged on a set of models at once (the nominal one,
the one with OpenSim's abrupt activation switch, and the ones with every muscle weaker and stronger
by ``model_error``), and a toss's metrics are its worst case over the set (:func:`worst_case`): its
objective the lowest, each constraint the lowest, feasible only where every model is. The same
excitations drive every model from the same start state.
"""
from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field

import mujoco
import numpy as np

from envs import thelen
from envs.mjcf import HandLoad, JointStop, ModelOptions, build_model, used_path_tables
from envs.models import ArmDefinition, get_definition
from envs.muscle import MIN_ACTIVATION
from envs.static_pose import StaticModel, hold_pose

OBJECTIVE_POINTS = ("hand", "wrist")


@dataclass(frozen=True)
class TossTask:
    """The toss, as data. Every field is validated by :meth:`compile`."""

    model: str = "arm28"
    """'arm28' (the report's model, 8 muscles) or 'arm26' (OpenSim's Arm26, 6 muscles)."""
    duration: float = 2.0
    """Horizon T in s."""
    control_dt: float = 0.01
    """Excitations are held for one control interval (s); a multiple of ``timestep``."""
    timestep: float = 0.001
    """Physics step (s)."""
    integrator: str = "Euler"
    """MuJoCo integrator: Euler, implicitfast, implicit or RK4. Euler at 1 ms is within 0.02 m/s of
    RK4 at 0.1 ms on smooth random excitations and 2.4 times faster than RK4 at 1 ms."""
    gravity: tuple[float, float, float] | None = None
    """Gravity vector (m/s^2, y up); None: Earth's (0, -9.80665, 0)."""
    hand_load: HandLoad = field(default_factory=HandLoad)
    """A mass, ball or exercise-device load at the hand (``envs.mjcf.HandLoad``)."""
    objective_point: str = "hand"
    """'hand' (forearm-hand mass centre) or 'wrist' (r_radius_styloid marker)."""
    ranges: dict[str, tuple[float, float]] | None = None
    """Coordinate name -> (lower, upper) rad for the path constraints; None: model ranges."""
    hyperextension_limit: float = 0.0
    """Elbow angle (rad) below which the elbow is hyperextended."""
    anterior_limit: float = 0.0
    """Hand x (m) at T must be at least this (the torso's front at x = 0)."""
    joint_stops: bool = True
    """Passive joint stops outside the ranges."""
    stop_margin: float = float(np.radians(5.0))
    """How far (rad) outside each range its stop sits."""
    start_pose: dict[str, float] | None = None
    """Coordinate name -> start angle (rad), over :data:`START_POSES`; a coordinate named in
    neither starts at the model's default."""
    start_activation: float | None = None
    """Every muscle's activation at the start (in [0.01, 1], as the report's runs started at 0.05);
    None: the static-pose activations that hold the start pose."""
    angle_margin: float = 0.0
    """Safety margin (rad) by which every angle constraint is tightened: the path ranges narrow by
    it and the hyperextension limit rises by it (the stops stay where the ranges place them)."""
    position_margin: float = 0.0
    """Safety margin (m) by which the hand must clear ``anterior_limit`` at T."""
    tausmooth: float = 0.05
    """Width of the smooth switch between activation and deactivation time constants."""
    muscle: str = "thelen"
    """Muscle model (``envs.mjcf.MUSCLE_MODELS``): ``thelen``, OpenSim's Thelen 2003 muscle with its
    compliant tendon (a fibre-length state per muscle), or ``rigid``, MuJoCo's muscle with a rigid
    tendon and fitted curves."""
    model_error: float = 0.0
    """Relative strength error of the model-error set (in [0, 0.5)); 0: the task is judged on its
    one model; > 0: on its model-error set (see the module docstring), worst case."""

    def compile(self) -> "CompiledTask":
        return CompiledTask(self)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hand_load"] = asdict(self.hand_load)
        return d

    @classmethod
    def from_dict(cls, data: dict) -> "TossTask":
        data = dict(data)
        unknown = set(data) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"unknown task fields {sorted(unknown)}")
        if "hand_load" in data and isinstance(data["hand_load"], dict):
            data["hand_load"] = HandLoad(**{k: tuple(v) if isinstance(v, list) else v
                                            for k, v in data["hand_load"].items()})
        for key in ("gravity",):
            if data.get(key) is not None:
                data[key] = tuple(data[key])
        if data.get("ranges") is not None:
            data["ranges"] = {k: tuple(v) for k, v in data["ranges"].items()}
        return cls(**data)


START_POSES = {"arm28": {}, "arm26": {"r_elbow_flex": float(np.radians(20.0))}}
"""Model -> the task's start angles (rad) where they are not the model's default pose. Arm26's
default elbow angle, 0, is the hyperextension limit itself: a start there is on the constraint's
bound, where a model-error set's stronger arm drifts past it before any excitation can act
(``docs/decisions.md``, The start pose)."""


@dataclass
class TaskMetrics:
    """Task metrics of a batch of rollouts (arrays of length B; ``constraints`` name -> (B,))."""

    objective: np.ndarray
    constraints: dict[str, np.ndarray]
    violation: np.ndarray
    feasible: np.ndarray
    failed: np.ndarray
    failure: list

    def record(self, i: int = 0) -> dict:
        """Rollout ``i`` as a JSON-ready dict (the metrics part of every result record)."""
        return {
            "objective_mps": None if self.failed[i] else float(self.objective[i]),
            "constraints": {k: float(v[i]) for k, v in self.constraints.items()},
            "violation": None if self.failed[i] else float(self.violation[i]),
            "feasible": bool(self.feasible[i]),
            "failure": self.failure[i],
        }

    def take(self, index) -> "TaskMetrics":
        """The metrics of the rollouts ``index`` (an index array or slice) of this batch."""
        rows = np.arange(len(self.objective))[index]
        return TaskMetrics(self.objective[rows], {k: v[rows] for k, v in self.constraints.items()},
                           self.violation[rows], self.feasible[rows], self.failed[rows],
                           [self.failure[i] for i in rows])


def worst_case(per_variant: list[TaskMetrics]) -> TaskMetrics:
    """The metrics of a robust task from those of its variants (same batch): the lowest objective,
    each constraint's lowest value, the largest violation, feasible where every variant is, failed
    where any variant failed (with the first failing variant's reason)."""
    if len(per_variant) == 1:
        return per_variant[0]
    objective = np.min([m.objective for m in per_variant], axis=0)
    constraints = {k: np.min([m.constraints[k] for m in per_variant], axis=0) for k in per_variant[0].constraints}
    violation = np.max([m.violation for m in per_variant], axis=0)
    feasible = np.all([m.feasible for m in per_variant], axis=0)
    failed = np.any([m.failed for m in per_variant], axis=0)
    failure = [next((f for f in fs if f is not None), None) for fs in zip(*(m.failure for m in per_variant))]
    return TaskMetrics(objective, constraints, violation, feasible, failed, failure)


PREDICTION_MODEL_ERROR = 0.01
"""The ``model_error`` of the commands whose tosses are predictions to be trusted in another
simulator (``predkin compare``, ``predkin sweep``) unless told otherwise (``docs/decisions.md``)."""

FEASIBILITY_TOL = 1e-9
"""Total violation (rad or m) up to which a rollout counts as feasible (round-off only)."""


class CompiledTask:
    """A validated task: the MuJoCo model, start state, and the metrics function."""

    def __init__(self, task: TossTask):
        self.task = task
        definition: ArmDefinition = get_definition(task.model)
        self.definition = definition
        self._validate()
        self.coordinates = definition.coordinate_names
        self.muscles = definition.muscle_names
        joints = {j.name: j for j in definition.joints}
        ranges = {name: tuple(map(float, (task.ranges or {}).get(name, joints[name].range)))
                  for name in self.coordinates}
        self.ranges = {name: (lo + task.angle_margin, hi - task.angle_margin) for name, (lo, hi) in ranges.items()}
        """The path constraints' ranges, narrowed by ``angle_margin``."""
        self.hyperextension_limit = task.hyperextension_limit + task.angle_margin
        self.anterior_limit = task.anterior_limit + task.position_margin
        for name, (lo, hi) in self.ranges.items():
            if lo >= hi:
                raise ValueError(f"angle_margin {task.angle_margin} rad closes the range of {name}")
        stops = None
        if task.joint_stops:
            stops = {}
            for name, (lo, hi) in ranges.items():
                stops[name] = JointStop(lo - task.stop_margin, hi + task.stop_margin,
                                        stiffness=222.0 * 180.0 / np.pi, damping=0.83 * 180.0 / np.pi)
        self.model_options = ModelOptions(
            model=task.model, gravity=task.gravity, hand_load=task.hand_load, stops=stops,
            timestep=task.timestep, integrator=task.integrator, tausmooth=task.tausmooth, muscle=task.muscle)
        self.model = build_model(self.model_options)
        self.n_substeps = int(round(task.control_dt / task.timestep))
        self.n_controls = int(round(task.duration / task.control_dt))
        self.n_muscles = len(self.muscles)
        self.compliant = task.muscle == "thelen"
        self.activation_index = np.asarray(self.model.actuator_actadr[: self.n_muscles], dtype=int)
        """Where each muscle's activation lies in ``act`` (the muscle's first activation state)."""
        self.fiber_index = self.activation_index + 1 if self.compliant else np.zeros(0, dtype=int)
        """Where each muscle's normalised fibre length lies in ``act`` (compliant muscles only)."""
        self.thelen_params = ([thelen.model_params(self.model, i) for i in range(self.n_muscles)]
                              if self.compliant else [])
        """Each compliant muscle's parameter row for ``envs.thelen``'s functions."""
        tables = used_path_tables(definition, self.model_options)
        self.path_tables = {i: tables[m] for i, m in enumerate(self.muscles) if m in tables}
        """Muscle index -> the OpenSim path (``envs.path_tables.MusclePath``) its actuators follow."""
        self._table_qadr = {i: [int(self.model.joint(c).qposadr[0]) for c in t.coordinates]
                            for i, t in self.path_tables.items()}
        pose = {**START_POSES[task.model], **(task.start_pose or {})}
        self.start_pose = np.array([pose.get(n, joints[n].default) for n in self.coordinates])
        self.initial_activation = (self._static_activations() if task.start_activation is None
                                   else np.full(self.n_muscles, float(task.start_activation)))
        self.initial_state = self._initial_state()
        self.control_times = np.arange(self.n_controls + 1) * task.control_dt
        elbow = self.coordinates.index("r_elbow_flex")
        self._elbow = elbow
        self.constraint_names = ("hand_anterior", "elbow_hyperextension") + tuple(
            f"{n}_{side}" for n in self.coordinates for side in ("lower", "upper"))
        self.variants = self._variants()
        """Variant name -> MjModel: the models the task is judged on, the nominal ``model`` first
        (only it when ``model_error`` is 0). They share sizes, start state and controls."""

    def _variants(self) -> dict[str, mujoco.MjModel]:
        variants = {"nominal": self.model}
        error = self.task.model_error
        if error == 0:
            return variants
        muscles = slice(0, self.n_muscles)
        if self.task.tausmooth > 0:
            abrupt = copy.copy(self.model)
            abrupt.actuator_dynprm[muscles, 2] = 0.0  # tausmooth, in both muscle models
            variants["abrupt_switch"] = abrupt
        for name, scale in (("weaker", 1.0 - error), ("stronger", 1.0 + error)):
            m = copy.copy(self.model)
            if self.compliant:  # the Thelen actuator's biasprm[0] is F_max
                m.actuator_biasprm[muscles, 0] *= scale
            else:  # MuJoCo's muscle holds its force in gainprm[2] and biasprm[2]
                m.actuator_gainprm[muscles, 2] *= scale
                m.actuator_biasprm[muscles, 2] *= scale
            variants[name] = m
        return variants

    # -- validation -----------------------------------------------------------------------------
    def _validate(self):
        t = self.task
        for name in ("duration", "control_dt", "timestep", "stop_margin", "hyperextension_limit",
                     "anterior_limit", "tausmooth", "angle_margin", "position_margin"):
            if not np.isfinite(getattr(t, name)):
                raise ValueError(f"task {name} must be finite, got {getattr(t, name)}")
        if t.duration <= 0 or t.control_dt <= 0:
            raise ValueError("task duration and control_dt must be positive")
        ratio = t.control_dt / t.timestep
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError(f"control_dt {t.control_dt} must be a whole multiple of timestep {t.timestep}")
        steps = t.duration / t.control_dt
        if abs(steps - round(steps)) > 1e-9:
            raise ValueError(f"duration {t.duration} must be a whole multiple of control_dt {t.control_dt}")
        if t.objective_point not in OBJECTIVE_POINTS:
            raise ValueError(f"unknown objective_point {t.objective_point!r}; choose one of {OBJECTIVE_POINTS}")
        if not (isinstance(t.model_error, (int, float)) and not isinstance(t.model_error, bool)
                and np.isfinite(t.model_error) and 0 <= t.model_error < 0.5):
            raise ValueError(f"model_error must be a number in [0, 0.5), got {t.model_error!r}")
        for name in ("stop_margin", "angle_margin", "position_margin"):
            if getattr(t, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(t, name)}")
        if t.start_activation is not None and not (np.isfinite(t.start_activation)
                                                   and MIN_ACTIVATION <= t.start_activation <= 1.0):
            raise ValueError(f"start_activation must be in [{MIN_ACTIVATION}, 1], got {t.start_activation}")
        names = set(self.definition.coordinate_names)
        for label, mapping in (("ranges", t.ranges), ("start_pose", t.start_pose)):
            unknown = set(mapping or {}) - names
            if unknown:
                raise ValueError(f"task {label}: unknown coordinates {sorted(unknown)}; have {sorted(names)}")
        for name, bounds in (t.ranges or {}).items():
            lo, hi = bounds
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ValueError(f"task range of {name} must be finite with lower < upper, got {bounds}")

    # -- start state ----------------------------------------------------------------------------
    def muscle_lengths(self, qpos: np.ndarray, tendon_length: np.ndarray) -> np.ndarray:
        """The muscles' path lengths (..., n_muscles): the model's tendon lengths (``tendon_length``,
        the ``<muscle>_length`` sensors), with the tabulated paths' lengths from ``qpos`` (..., nq)."""
        out = np.array(tendon_length, dtype=float, copy=True)
        for i, path in self.path_tables.items():
            out[..., i] = path.evaluate(qpos[..., self._table_qadr[i]])[0]
        return out

    def tendon_forces(self, activation: np.ndarray, fiber_length: np.ndarray, length: np.ndarray) -> np.ndarray:
        """Compliant muscles' tendon forces (N) from activations, normalised fibre lengths and path
        lengths (arrays (..., n_muscles))."""
        out = np.empty(np.broadcast(activation, fiber_length, length).shape)
        for i, params in enumerate(self.thelen_params):
            out[..., i] = thelen.fiber_state(params, activation[..., i], fiber_length[..., i], length[..., i])[0]
        return out

    def _tendon_forces_of(self, data: mujoco.MjData) -> np.ndarray:
        lengths = self.muscle_lengths(data.qpos, data.ten_length[: self.n_muscles])
        return self.tendon_forces(data.act[self.activation_index], data.act[self.fiber_index], lengths)

    def set_muscles_at_rest(self, data: mujoco.MjData, activation: np.ndarray) -> None:
        """Set the muscles' activations and, for compliant muscles, their fibre lengths at rest
        (zero fibre velocity) at ``data.qpos``; then ``mj_forward``."""
        data.act[self.activation_index] = activation
        if self.compliant:
            mujoco.mj_fwdPosition(self.model, data)
            lengths = self.muscle_lengths(data.qpos, data.ten_length[: self.n_muscles])
            for i, params in enumerate(self.thelen_params):
                data.act[self.fiber_index[i]] = thelen.equilibrium_fiber_length(params, activation[i], lengths[i])
        mujoco.mj_forward(self.model, data)

    def static_pose_problem(self, pose: np.ndarray | None = None, about: np.ndarray | None = None):
        """The static-optimization data at a pose: muscle moment arms, force capacities, targets.

        At rest, ``G a + tau_passive = qfrc_bias - qfrc_passive``: ``G`` (nv x nu) is the joint
        torque per unit activation (tendon moment arm times the force-length gain at the pose),
        ``tau_passive`` the torque of the muscles' passive forces and of any device load. Returns
        ``envs.static_pose.StaticModel`` with D = G / capacity and Fmax = capacity. A compliant muscle's
        force is not linear in its activation (its tendon stretches): the problem is then its
        linearisation about the activations ``about`` (default ``MIN_ACTIVATION``), a difference in
        each activation with the fibres at rest (central, one-sided at the activation floor).
        """
        model, data = self.model, mujoco.MjData(self.model)
        data.qpos[:] = self.start_pose if pose is None else pose
        if self.compliant:
            base = np.full(self.n_muscles, MIN_ACTIVATION) if about is None else np.asarray(about, dtype=float)
            step = 1e-6
            self.set_muscles_at_rest(data, base)
            torque0 = data.qfrc_actuator.copy()
            capacity, torque_per_activation = np.empty(self.n_muscles), np.empty((model.nv, self.n_muscles))
            for i in range(self.n_muscles):
                # Central where it can be; one-sided above the activation floor (the muscle clamps below it).
                ends = (base[i] + step, max(base[i] - step, MIN_ACTIVATION))
                columns = []
                for end in ends:
                    a = base.copy()
                    a[i] = end
                    self.set_muscles_at_rest(data, a)
                    columns.append((self._tendon_forces_of(data)[i], data.qfrc_actuator.copy()))
                width = ends[0] - ends[1]
                capacity[i] = (columns[0][0] - columns[1][0]) / width
                torque_per_activation[:, i] = (columns[0][1] - columns[1][1]) / width
            self.set_muscles_at_rest(data, base)
            tau_passive = torque0 - torque_per_activation @ base
        else:
            data.act[:] = 0.0
            mujoco.mj_forward(model, data)
            passive_force = data.actuator_force[: self.n_muscles].copy()
            tau_passive = data.qfrc_actuator.copy()
            capacity, torque_per_activation = np.empty(self.n_muscles), np.empty((model.nv, self.n_muscles))
            for i in range(self.n_muscles):
                data.act[:] = 0.0
                data.act[i] = 1.0
                mujoco.mj_forward(model, data)
                capacity[i] = -(data.actuator_force[i] - passive_force[i])
                torque_per_activation[:, i] = data.qfrc_actuator - tau_passive
        required = data.qfrc_bias - data.qfrc_passive - tau_passive
        if np.any(capacity <= 0):
            weak = [m for m, c in zip(self.muscles, capacity) if c <= 0]
            raise ValueError(f"muscles {weak} produce no active force at the start pose")
        return StaticModel(
            name=f"{self.task.model} static pose", muscle_names=self.muscles, dof_names=self.coordinates,
            moment_arms=torque_per_activation / capacity, max_forces=capacity, targets=required)

    STATIC_ITERATIONS = 30
    """Linearisations of a compliant model's static problem before it counts as unsolved."""

    def _static_activations(self) -> np.ndarray:
        a = self._static_solve(None)
        if self.compliant:
            # Newton on the nonlinear torque balance: re-solve about the last answer until it stays.
            for _ in range(self.STATIC_ITERATIONS):
                previous, a = a, self._static_solve(a)
                if np.max(np.abs(a - previous)) < 1e-8:
                    break
            else:
                raise ValueError("the muscles cannot hold the start pose statically (the compliant static "
                                 f"problem did not settle in {self.STATIC_ITERATIONS} linearisations)")
        return a

    def _static_solve(self, about: np.ndarray | None) -> np.ndarray:
        try:
            activations, result = hold_pose(self.static_pose_problem(about=about),
                                            lower=MIN_ACTIVATION, upper=1.0)
        except ValueError as err:
            raise ValueError(f"the muscles cannot hold the start pose statically: {err}") from err
        if not result.success:
            raise ValueError(f"the muscles cannot hold the start pose statically ({result.status}); "
                             "a lighter load or another pose is needed")
        return activations

    def _initial_state(self) -> np.ndarray:
        data = mujoco.MjData(self.model)
        data.qpos[:] = self.start_pose
        data.qvel[:] = 0.0
        self.set_muscles_at_rest(data, self.initial_activation)
        state = np.empty(mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_FULLPHYSICS))
        mujoco.mj_getState(self.model, data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        return state

    def static_excitations(self) -> np.ndarray:
        """Excitations (n_controls x n_muscles) that hold the start pose: the baseline control."""
        return np.tile(self.initial_activation, (self.n_controls, 1))

    # -- metrics --------------------------------------------------------------------------------
    def metrics(self, q_path: np.ndarray, point_pos_T: np.ndarray, point_vel_T: np.ndarray,
                failure: list | None = None) -> TaskMetrics:
        """Task metrics from joint angles at every physics step and the objective point at T.

        ``q_path``: (B, K, nq), the angles at t = 0, dt, ..., T; ``point_*_T``: (B, 3), position and
        velocity of the objective point at T; ``failure``: per rollout None or the reason it failed.
        The path enters only through each angle's minimum and maximum over time, so (B, 2, nq)
        running extrema give the same metrics (``envs.vector`` keeps those).
        """
        q_path = np.asarray(q_path)
        batch = q_path.shape[0]
        failure = list(failure) if failure is not None else [None] * batch
        failed = np.array([f is not None for f in failure])
        cons = {
            "hand_anterior": point_pos_T[:, 0] - self.anterior_limit,
            "elbow_hyperextension": q_path[:, :, self._elbow].min(axis=1) - self.hyperextension_limit,
        }
        qmin, qmax = q_path.min(axis=1), q_path.max(axis=1)
        for j, name in enumerate(self.coordinates):
            lo, hi = self.ranges[name]
            cons[f"{name}_lower"] = qmin[:, j] - lo
            cons[f"{name}_upper"] = hi - qmax[:, j]
        violation = sum(np.maximum(0.0, -g) for g in cons.values())
        objective = point_vel_T[:, 1].astype(float).copy()
        objective[failed] = np.nan
        violation = np.where(failed, np.inf, violation)
        for g in cons.values():
            g[failed] = np.nan
        feasible = ~failed & (violation <= FEASIBILITY_TOL)
        return TaskMetrics(objective, cons, violation, feasible, failed, failure)
