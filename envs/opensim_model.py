"""The OpenSim model of an arm, built through OpenSim's Python API from our definition, and its
forward simulation: the reference that the MuJoCo port (``envs.mjcf``) is validated against.

:func:`build_opensim_model` turns an :class:`~envs.models.ArmDefinition` into an ``opensim.Model``
(nothing is read from an .osim file): bodies; CustomJoints whose one rotation axis is the
definition's axis (the two other rotation axes orthogonal to it and fixed at 0, no translation,
as OpenSim 4 writes Arm26); coordinates with their defaults and ranges; Thelen2003Muscles with every
parameter of the definition on their path points; the original wrap objects (ellipsoids and
cylinders, not the MuJoCo stand-ins) and each muscle's PathWrap with its range; markers; gravity;
optionally the CoordinateLimitForce joint stops. The tendon is compliant, as in the report's model
(OpenSim's default). OpenSim 4.6's Thelen2003Muscle refuses ``ignore_tendon_compliance`` ("not
currently implemented"), so the rigid tendon that the MuJoCo mapping assumes is approached instead
by a stiffer tendon: ``tendon_strain`` overrides every muscle's ``FmaxTendonStrain`` (0.033).

:func:`forward_simulate_opensim` runs one toss of a compiled task (``envs.task``) with given
excitations from the task's start state (pose, zero velocity, the static-pose activations; a
compliant tendon's fibres equilibrated) and samples the result on the task's control times.

Zero-order hold: each muscle's control is a ``PiecewiseConstantFunction`` (a step function: value
``u_k`` on ``[t_k, t_k+1)``, exactly our rollout engine's hold) in a ``PrescribedController``; one
Manager (Runge-Kutta-Merson, error-controlled) integrates from one control time to the next. Its
steps may evaluate a stage at a jump; the error control absorbs that: on a random-spline Arm28
toss at accuracy 1e-6 the joint angles differ by at most 2e-4 deg from an exact per-interval
scheme (a fresh integrator per interval with a Constant control set between intervals, accuracy
1e-10), and by at most 0.09 deg at accuracy 1e-4.

``opensim`` is an optional dependency: it is imported inside the functions only.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Sequence

import numpy as np

from envs.models import ArmDefinition, CoordinateStop

if TYPE_CHECKING:  # pragma: no cover
    import opensim

    from envs.task import CompiledTask


def joint_name(coordinate: str) -> str:
    """OpenSim's joint name for a coordinate: ``r_shoulder_elev`` -> ``r_shoulder`` (the .osim names)."""
    return coordinate.rsplit("_", 1)[0]


def _vec3(v):
    import opensim

    return opensim.Vec3(*(float(x) for x in v))


def _orthonormal_complement(axis) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    helper = np.eye(3)[np.argmin(np.abs(a))]
    b = np.cross(a, helper)
    b /= np.linalg.norm(b)
    return b, np.cross(a, b)


def _custom_joint(joint, parent: "opensim.PhysicalFrame", child: "opensim.Body") -> "opensim.CustomJoint":
    """A CustomJoint rotating about ``joint.axis`` (parent frame = child frame at q = 0)."""
    import opensim

    transform = opensim.SpatialTransform()
    rotation = transform.updTransformAxis(0)
    rotation.append_coordinates(joint.name)
    rotation.setAxis(_vec3(np.asarray(joint.axis) / np.linalg.norm(joint.axis)))
    # set_function copies; setFunction would take ownership of a Python-owned object (a crash).
    rotation.set_function(opensim.LinearFunction(1.0, 0.0))
    fixed = list(_orthonormal_complement(joint.axis)) + list(np.eye(3))
    for index, axis in enumerate(fixed, start=1):
        transform.updTransformAxis(index).setAxis(_vec3(axis))
        transform.updTransformAxis(index).set_function(opensim.Constant(0.0))
    return opensim.CustomJoint(joint_name(joint.name), parent, _vec3(joint.location_in_parent), _vec3((0, 0, 0)),
                               child, _vec3((0, 0, 0)), _vec3((0, 0, 0)), transform)


def _set_coordinate(coordinate: "opensim.Coordinate", joint) -> None:
    coordinate.setDefaultValue(joint.default)
    coordinate.setDefaultSpeedValue(0.0)
    coordinate.setRangeMin(joint.range[0])
    coordinate.setRangeMax(joint.range[1])
    coordinate.setDefaultClamped(False)


def _wrap_object(wrap) -> "opensim.WrapObject":
    import opensim

    if wrap.kind == "WrapEllipsoid":
        obj = opensim.WrapEllipsoid()
        obj.set_dimensions(_vec3(wrap.dimensions))
    elif wrap.kind == "WrapCylinder":
        obj = opensim.WrapCylinder()
        obj.set_radius(float(wrap.dimensions[0]))
        obj.set_length(float(wrap.dimensions[1]))
    else:
        raise ValueError(f"wrap object {wrap.name}: unsupported kind {wrap.kind!r}")
    obj.setName(wrap.name)
    obj.set_xyz_body_rotation(_vec3(wrap.xyz_body_rotation))
    obj.set_translation(_vec3(wrap.translation))
    obj.set_quadrant(wrap.quadrant)
    return obj


def _thelen_muscle(muscle, frames: dict, wrap_objects: dict, tendon_strain: float | None) -> "opensim.Thelen2003Muscle":
    import opensim

    m = opensim.Thelen2003Muscle(muscle.name, muscle.max_isometric_force, muscle.optimal_fiber_length,
                                 muscle.tendon_slack_length, muscle.pennation_angle)
    m.set_max_contraction_velocity(muscle.max_contraction_velocity)
    m.set_activation_time_constant(muscle.activation_time_constant)
    m.set_deactivation_time_constant(muscle.deactivation_time_constant)
    m.set_FmaxTendonStrain(muscle.fmax_tendon_strain if tendon_strain is None else tendon_strain)
    m.set_FmaxMuscleStrain(muscle.fmax_muscle_strain)
    m.set_KshapeActive(muscle.kshape_active)
    m.set_KshapePassive(muscle.kshape_passive)
    m.set_Af(muscle.af)
    m.set_Flen(muscle.flen)
    # OpenSim rejects min_control below minimum_activation (0.01; arm26.osim has 0.01 where our ARM26
    # definition has 0). Forward dynamics does not use it: activation dynamics clamp excitation anyway.
    m.set_min_control(max(muscle.min_control, m.get_minimum_activation()))
    m.set_max_control(muscle.max_control)
    for i, (body, location) in enumerate(muscle.path, start=1):
        m.addNewPathPoint(f"{muscle.name}-P{i}", frames[body], _vec3(location))
    path = m.updGeometryPath()
    for pw in muscle.wraps:
        path.addPathWrap(wrap_objects[pw.wrap])
        added = path.updWrapSet().get(path.getWrapSet().getSize() - 1)
        added.setName(f"{muscle.name}-wrap-{pw.wrap}")
        added.setMethod(getattr(opensim.PathWrap, pw.method))
        added.set_range(0, pw.points[0])
        added.set_range(1, pw.points[1])
    return m


def build_opensim_model(definition: ArmDefinition, *, stops: Sequence[CoordinateStop] | None = None,
                        gravity: Sequence[float] | None = None,
                        tendon_strain: float | None = None) -> "opensim.Model":
    """The OpenSim model of ``definition`` (connections finalised, system not yet initialised).

    ``stops``: CoordinateLimitForces (OpenSim's units, degrees); None: none (the report's
    Arm28_Optimize has none; ``definition.stops`` are those of its later ForceCoords model).
    ``gravity`` (m/s^2): None for the definition's. ``tendon_strain``: None for each muscle's
    ``FmaxTendonStrain``, else that value for every muscle (a diagnostic: 0.001 is nearly rigid).
    """
    import opensim

    if tendon_strain is not None and not tendon_strain > 0:
        raise ValueError(f"tendon_strain must be positive, got {tendon_strain}")

    model = opensim.Model()
    model.setName(definition.name)
    model.setGravity(_vec3(definition.gravity if gravity is None else gravity))
    frames: dict[str, opensim.PhysicalFrame] = {"ground": model.getGround()}
    for b in definition.bodies:
        body = opensim.Body(b.name, b.mass, _vec3(b.com), opensim.Inertia(*b.inertia, 0.0, 0.0, 0.0))
        parent = frames[b.parent]
        if b.joint is None:
            joint = opensim.WeldJoint(f"{b.name}_offset", parent, _vec3(b.weld_offset), _vec3((0, 0, 0)),
                                      body, _vec3((0, 0, 0)), _vec3((0, 0, 0)))
        else:
            joint = _custom_joint(b.joint, parent, body)
        model.addBody(body)
        model.addJoint(joint)
        frames[b.name] = body
    model.finalizeFromProperties()  # a CustomJoint creates its coordinates here
    for j in definition.joints:
        _set_coordinate(model.updCoordinateSet().get(j.name), j)
    wrap_objects = {}
    for w in definition.wrap_objects:
        obj = _wrap_object(w)
        frames[w.body].addWrapObject(obj)
        wrap_objects[w.name] = obj
    for marker in definition.markers:
        model.addMarker(opensim.Marker(marker.name, frames[marker.body], _vec3(marker.location)))
    for muscle in definition.muscles:
        model.addForce(_thelen_muscle(muscle, frames, wrap_objects, tendon_strain))
    for stop in stops or ():
        model.addForce(coordinate_limit_force(stop))
    model.finalizeConnections()
    return model


def coordinate_limit_force(stop: CoordinateStop) -> "opensim.CoordinateLimitForce":
    import opensim

    force = opensim.CoordinateLimitForce(stop.coordinate, stop.upper_deg, stop.stiffness_nm_per_deg,
                                         stop.lower_deg, stop.stiffness_nm_per_deg, stop.damping_nms_per_deg,
                                         stop.transition_deg)
    force.setName(f"{stop.coordinate}_stop")
    return force


def task_stops(task: "CompiledTask") -> tuple[CoordinateStop, ...]:
    """The compiled task's MuJoCo joint stops (rad, N m/rad) as CoordinateLimitForce values."""
    stops = task.model_options.stops or {}
    return tuple(CoordinateStop(name, np.degrees(s.lower), np.degrees(s.upper),
                                stiffness_nm_per_deg=s.stiffness * np.pi / 180.0,
                                damping_nms_per_deg=s.damping * np.pi / 180.0)
                 for name, s in stops.items())


@dataclass
class OpenSimRun:
    """One OpenSim forward simulation sampled at ``times``; arrays are (K, ...)."""

    times: np.ndarray  # s
    q: np.ndarray  # (K, n_coordinates) rad
    qdot: np.ndarray  # rad/s
    activation: np.ndarray  # (K, n_muscles)
    muscle_length: np.ndarray  # muscle-tendon (path) length, m
    fiber_length: np.ndarray  # m
    tendon_force: np.ndarray  # N
    wall_s: float
    """Wall time of the integration alone (not model building, initialisation or sampling)."""
    moment_arm: np.ndarray | None = None
    """(K, n_muscles, n_coordinates) m, when sampled (``moment_arms=True``)."""
    points: dict | None = None
    """``{"hand_pos", "hand_vel", "wrist_pos", "wrist_vel"}``: (K, 3) ground-frame positions (m) and
    velocities (m/s) of the forearm-hand mass centre and the wrist marker."""


def _step_function(times: np.ndarray, values: np.ndarray) -> "opensim.PiecewiseConstantFunction":
    import opensim

    f = opensim.PiecewiseConstantFunction()
    for t, v in zip(times, values):
        f.addPoint(float(t), float(v))
    return f


def forward_simulate_opensim(task: "CompiledTask", excitation, *, tendon_strain: float | None = None,
                             stops: bool = True, accuracy: float = 1e-6, moment_arms: bool = False,
                             samples_per_interval: int = 1) -> OpenSimRun:
    """Simulate the task's toss in OpenSim with ``excitation`` (n_controls x n_muscles, held).

    Same start as the MuJoCo engine: the task's pose at rest with its static-pose activations, the
    fibre lengths equilibrated (``Model.equilibrateMuscles``). Excitations are clipped to [0, 1] as
    the engine clips them. ``tendon_strain``: see :func:`build_opensim_model`. ``stops``: the task's
    joint stops as CoordinateLimitForces (same place, stiffness and damping). ``accuracy``: the
    integrator's. Samples at the task's control times, or ``samples_per_interval`` times per
    control interval, with every muscle's moment arms when ``moment_arms``. A task with a hand load raises ValueError (the OpenSim model has none).
    """
    import opensim

    opensim.Logger.setLevelString("warn")  # the Manager logs every integration at info level
    if task.task.hand_load.kind != "none":
        raise ValueError("the OpenSim model has no hand load; use a task without one")
    exc = np.clip(np.asarray(excitation, dtype=float), 0.0, 1.0)
    if exc.shape != (task.n_controls, task.n_muscles) or not np.all(np.isfinite(exc)):
        raise ValueError(f"excitation must be finite with shape ({task.n_controls}, {task.n_muscles}), "
                         f"got {np.shape(excitation)}")
    if not accuracy > 0:
        raise ValueError(f"accuracy must be positive, got {accuracy}")
    if int(samples_per_interval) != samples_per_interval or samples_per_interval < 1:
        raise ValueError(f"samples_per_interval must be a positive integer, got {samples_per_interval}")
    model = build_opensim_model(task.definition, stops=task_stops(task) if stops else None,
                                gravity=task.task.gravity, tendon_strain=tendon_strain)
    controller = opensim.PrescribedController()
    controller.setName("excitations")
    for k, name in enumerate(task.muscles):
        controller.addActuator(model.getMuscles().get(name))
        controller.prescribeControlForActuator(name, _step_function(task.control_times[:-1], exc[:, k]))
    times = np.arange(task.n_controls * int(samples_per_interval) + 1) * (task.task.control_dt / samples_per_interval)
    model.addController(controller)
    state = model.initSystem()
    coordinates = [model.getCoordinateSet().get(c) for c in task.coordinates]
    muscles = [model.getMuscles().get(m) for m in task.muscles]
    for coordinate, q in zip(coordinates, task.start_pose):
        coordinate.setValue(state, float(q), False)
        coordinate.setSpeedValue(state, 0.0)
    for muscle, a in zip(muscles, task.initial_activation):
        muscle.setActivation(state, float(a))
    model.equilibrateMuscles(state)

    shape = (len(times), len(muscles))
    out = {k: np.empty(shape) for k in ("activation", "muscle_length", "fiber_length", "tendon_force")}
    q, qdot = np.empty((len(times), len(coordinates))), np.empty((len(times), len(coordinates)))
    arms = np.empty((len(times), len(muscles), len(coordinates))) if moment_arms else None
    hand_body = model.getBodySet().get(task.definition.hand_body)
    wrist = task.definition.marker("r_radius_styloid")
    wrist_body = model.getBodySet().get(wrist.body)
    stations = {"hand": (hand_body, _vec3(task.definition.hand_com())), "wrist": (wrist_body, _vec3(wrist.location))}
    points = {f"{name}_{kind}": np.empty((len(times), 3)) for name in stations for kind in ("pos", "vel")}

    def sample(i: int, s) -> None:
        model.realizeDynamics(s)
        q[i] = [c.getValue(s) for c in coordinates]
        qdot[i] = [c.getSpeedValue(s) for c in coordinates]
        for k, m in enumerate(muscles):
            out["activation"][i, k] = m.getActivation(s)
            out["muscle_length"][i, k] = m.getLength(s)
            out["fiber_length"][i, k] = m.getFiberLength(s)
            out["tendon_force"][i, k] = m.getTendonForce(s)
            if arms is not None:
                arms[i, k] = [m.computeMomentArm(s, c) for c in coordinates]
        for name, (body, station) in stations.items():
            points[f"{name}_pos"][i] = body.findStationLocationInGround(s, station).to_numpy()
            points[f"{name}_vel"][i] = body.findStationVelocityInGround(s, station).to_numpy()

    sample(0, state)
    manager = opensim.Manager(model)
    manager.setIntegratorMethod(opensim.Manager.IntegratorMethod_RungeKuttaMerson)
    manager.setIntegratorAccuracy(accuracy)
    state.setTime(float(times[0]))
    manager.initialize(state)
    wall = 0.0
    for i, t in enumerate(times[1:], start=1):
        start = time.perf_counter()
        s = manager.integrate(float(t))
        wall += time.perf_counter() - start
        sample(i, s)
    return OpenSimRun(times=times.copy(), q=q, qdot=qdot, wall_s=wall, moment_arm=arms, points=points, **out)


def opensim_rollouts(task: "CompiledTask", excitation, *, accuracy: float = 1e-6):
    """The toss of ``excitation`` (n_controls x n_muscles, held) replayed open loop in OpenSim, as a
    one-rollout :class:`envs.rollout.Rollouts` with the task's metrics: OpenSim as a second judge of
    any result. The joint angles are sampled at every physics step of the task for the path
    constraints, like the engine's."""
    from envs.rollout import Rollouts, validate_excitations

    exc = validate_excitations(excitation, task.n_controls, task.n_muscles)[0]
    run = forward_simulate_opensim(task, exc, accuracy=accuracy, samples_per_interval=task.n_substeps)
    every = task.n_substeps
    at = slice(None, None, every)
    metrics = task.metrics(run.q[None], run.points[f"{task.task.objective_point}_pos"][None, -1],
                           run.points[f"{task.task.objective_point}_vel"][None, -1])
    lopt = np.array([task.definition.muscle(m).optimal_fiber_length for m in task.muscles])
    return Rollouts(times=run.times[at], excitation=exc[None], q=run.q[None, at], qdot=run.qdot[None, at],
                    activation=run.activation[None, at], fiber_length=run.fiber_length[None, at] / lopt,
                    tendon_length=run.muscle_length[None, at], muscle_force=run.tendon_force[None, at],
                    hand_pos=run.points["hand_pos"][None, at], hand_vel=run.points["hand_vel"][None, at],
                    wrist_pos=run.points["wrist_pos"][None, at], wrist_vel=run.points["wrist_vel"][None, at],
                    metrics=metrics), run.wall_s


def write_osim(task: "CompiledTask", path) -> "Path":
    """The task's OpenSim model (the definition with the task's gravity and its joint stops as
    CoordinateLimitForces) written as an .osim file (to a temporary file renamed over ``path``), to
    open predkin's .mot and .sto files against."""
    from envs.records import atomic_write

    model = build_opensim_model(task.definition, stops=task_stops(task), gravity=task.task.gravity)
    model.initSystem()
    return atomic_write(path, lambda tmp: model.printToXML(str(tmp)))
