"""Generate the MuJoCo model (MJCF) of an arm from its definition (``envs.models``).

One function, :func:`build_model`, turns an :class:`ArmDefinition` and :class:`ModelOptions`
(gravity, a load at the hand, joint stops, timestep, integrator) into an ``MjModel``; no XML is
kept by hand. The ground frame is OpenSim's (y up), so every number of the definition is used as
it is.

Names in the generated model: joints are OpenSim's coordinates (``r_shoulder_elev``,
``r_elbow_flex``), tendons and actuators are the muscles' names, sites ``hand`` (the forearm-hand
body's mass centre) and ``wrist`` (the ``r_radius_styloid`` marker), and sensors
``<muscle>_length``, ``<muscle>_force``, ``hand_pos``, ``hand_vel``, ``wrist_pos``, ``wrist_vel``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from xml.sax.saxutils import quoteattr

import mujoco
import numpy as np

from envs.models import ArmDefinition, WrapObject, get_definition, xyz_body_rotation_matrix
from envs import path_tables, thelen
from envs.muscle import MIN_ACTIVATION, thelen_to_mujoco

INTEGRATORS = ("Euler", "implicitfast", "implicit", "RK4")
MUSCLE_MODELS = ("thelen", "rigid")
"""``thelen``: OpenSim's Thelen 2003 muscle with its compliant tendon, natively (``envs.thelen``);
``rigid``: MuJoCo's own muscle with a rigid tendon and curves fitted to Thelen's (``envs.muscle``)."""
LOAD_KINDS = ("none", "mass", "ball", "free_weight", "inertial", "constant_force", "spring", "damper")


@dataclass(frozen=True)
class HandLoad:
    """A load at the hand (the ``wrist`` site), after the report's exercise-device profiles.

    - ``mass``/``free_weight``: a point mass ``mass`` kg under gravity (a dumbbell);
    - ``ball``: a solid sphere of ``mass`` kg and ``radius`` m held in the hand;
    - ``inertial``: a mass without weight (``gravcomp``): inertia only, as a flywheel device;
    - ``constant_force``: a force of ``force`` N along ``direction`` whatever the motion;
    - ``spring``: an elastic device, force ``-stiffness * displacement`` along ``direction`` from the
      hand's position in the start pose;
    - ``damper``: a resistive device, force ``-damping * velocity`` along ``direction``.
    """

    kind: str = "none"
    mass: float = 0.0
    radius: float = 0.0
    force: float = 0.0
    stiffness: float = 0.0
    damping: float = 0.0
    direction: tuple[float, float, float] = (0.0, -1.0, 0.0)

    def __post_init__(self):
        if self.kind not in LOAD_KINDS:
            raise ValueError(f"unknown hand load kind {self.kind!r}; choose one of {LOAD_KINDS}")
        for name in ("mass", "radius", "force", "stiffness", "damping"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
                raise ValueError(f"hand load {name} must be a real number, got {value!r}")
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"hand load {name} must be finite and >= 0, got {value}")
        if self.kind in ("mass", "ball", "free_weight", "inertial") and self.mass <= 0:
            raise ValueError(f"hand load {self.kind!r} needs mass > 0")
        if self.kind == "ball" and self.radius <= 0:
            raise ValueError("hand load 'ball' needs radius > 0")
        try:
            d = np.asarray(self.direction, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"hand load direction must be a non-zero 3-vector, got {self.direction!r}") from None
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
            raise ValueError(f"hand load direction must be a non-zero 3-vector, got {self.direction}")

    @property
    def is_device(self) -> bool:
        """Loads that are an extra (non-muscle) actuator of the model."""
        return self.kind in ("constant_force", "spring", "damper")


@dataclass(frozen=True)
class JointStop:
    """A passive stop: a soft MuJoCo joint limit at [lower, upper] rad."""

    lower: float
    upper: float
    stiffness: float  # N m / rad
    damping: float  # N m s / rad


@dataclass(frozen=True)
class ModelOptions:
    model: str = "arm28"
    gravity: tuple[float, float, float] | None = None
    """None: the definition's (0, -9.80665, 0)."""
    hand_load: HandLoad = field(default_factory=HandLoad)
    stops: dict[str, JointStop] | None = None
    """Joint name -> stop; None or empty: no stops."""
    timestep: float = 0.001
    integrator: str = "Euler"
    tausmooth: float = 0.05
    muscle: str = "thelen"
    """One of :data:`MUSCLE_MODELS`."""
    fiber_mode: str | None = None
    """Thelen fibre integration (``envs.thelen.MODES``); None: ``continuous`` under RK4, else ``implicit``."""
    path_tables: bool = True
    """Thelen muscles follow OpenSim's own tabulated paths where the model has them
    (``envs.path_tables``: Arm28's deltoids, Arm26's long heads of biceps and triceps); False:
    MuJoCo's wrap stand-ins."""

    def __post_init__(self):
        get_definition(self.model)
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator {self.integrator!r}; choose one of {INTEGRATORS}")
        if self.muscle not in MUSCLE_MODELS:
            raise ValueError(f"unknown muscle model {self.muscle!r}; choose one of {MUSCLE_MODELS}")
        if self.fiber_mode is not None and self.fiber_mode not in thelen.MODES:
            raise ValueError(f"unknown fibre integration mode {self.fiber_mode!r}; choose one of {sorted(thelen.MODES)}")
        if not (np.isfinite(self.timestep) and 0 < self.timestep <= 0.01):
            raise ValueError(f"timestep must be in (0, 0.01] s, got {self.timestep}")
        if self.gravity is not None:
            g = np.asarray(self.gravity, dtype=float)
            if g.shape != (3,) or not np.all(np.isfinite(g)):
                raise ValueError(f"gravity must be a finite 3-vector, got {self.gravity}")
        if not (np.isfinite(self.tausmooth) and self.tausmooth >= 0):
            raise ValueError(f"tausmooth must be >= 0, got {self.tausmooth}")


def _vec(v) -> str:
    return " ".join(f"{float(x):.10g}" for x in v)


def _stop_solref(model: mujoco.MjModel, dof: int, stop: JointStop, impedance: float) -> tuple[float, float]:
    """Negative solref (direct stiffness, damping) giving the stop's physical stiffness and damping.

    With constant impedance ``d`` (solimp d0 = d1) and ``solref = (-k, -b)`` a MuJoCo limit of a
    joint with inverse inertia ``A`` pushes back, quasi-statically, as a spring of stiffness
    ``k / (A (1 - d))`` and a damper ``b / (A (1 - d))`` (from MuJoCo's reference acceleration
    ``aref = -b v - k d r`` and regularisation ``R = A (1 - d) / d``). ``A`` is taken as ``dof_invweight0``; a test measures the stiffness.
    """
    a = model.dof_invweight0[dof]
    stiffness = stop.stiffness * (1 - impedance) * a
    damping = stop.damping * (1 - impedance) * a
    return -stiffness, -damping


STOP_IMPEDANCE = 0.5  # solimp d: 0.1 to 0.3 are unstable at the 1-ms step, 0.5 is stable


def _wrap_geometry(wrap: WrapObject) -> tuple[str, np.ndarray, float, np.ndarray | None, np.ndarray]:
    """(kind, centre, radius, side point or None, axis) of the MuJoCo surface for an OpenSim wrap."""
    if wrap.mujoco is not None:
        mj = wrap.mujoco
        side = None if mj.side is None else np.asarray(mj.side)
        return mj.kind, np.asarray(mj.center), mj.radius, side, np.asarray(mj.axis)
    if wrap.kind != "WrapCylinder":
        raise ValueError(f"wrap object {wrap.name}: {wrap.kind} needs a fitted MuJoCo stand-in")
    rot = xyz_body_rotation_matrix(wrap.xyz_body_rotation)
    centre = np.asarray(wrap.translation)
    radius = wrap.dimensions[0]
    side = None
    if wrap.quadrant != "all":
        sign = -1.0 if wrap.quadrant.startswith("-") else 1.0
        axis_index = "xyz".index(wrap.quadrant[-1])
        side = centre + sign * 2.0 * radius * rot[:, axis_index]
    return "cylinder", centre, radius, side, rot[:, 2]


def arm_mjcf(definition: ArmDefinition, options: ModelOptions, stop_solref: dict | None = None,
             load_anchor: np.ndarray | None = None) -> str:
    """The MJCF text. ``stop_solref`` (joint -> solref) and ``load_anchor`` come from a first pass."""
    gravity = definition.gravity if options.gravity is None else options.gravity
    stops = options.stops or {}
    load = options.hand_load

    # Sites: every path point, named <muscle>_p<i>; wrap side sites; hand and wrist.
    sites: dict[str, list[str]] = {b.name: [] for b in definition.bodies}
    sites["ground"] = []
    for muscle in definition.muscles:
        for i, (body, loc) in enumerate(muscle.path, start=1):
            sites[body].append(f'<site name="{muscle.name}_p{i}" pos="{_vec(loc)}" size="0.003" group="4"/>')
    geoms: dict[str, list[str]] = {name: [] for name in sites}
    for wrap in definition.wrap_objects:
        kind, centre, radius, side, axis = _wrap_geometry(wrap)
        size = f"{radius:.10g} 0.05" if kind == "cylinder" else f"{radius:.10g}"
        geoms[wrap.body].append(
            f'<geom name="{wrap.name}" type="{kind}" size="{size}" pos="{_vec(centre)}" zaxis="{_vec(axis)}" '
            f'contype="0" conaffinity="0" group="3" rgba="0.3 0.6 0.9 0.25" mass="0"/>'
        )
        if side is not None:
            sites[wrap.body].append(f'<site name="{wrap.name}_side" pos="{_vec(side)}" size="0.002" group="4"/>')
    hand = definition.hand_body
    wrist = definition.marker("r_radius_styloid")
    sites[hand].append(f'<site name="hand" pos="{_vec(definition.hand_com())}" size="0.01" rgba="1 0.5 0 1"/>')
    sites[wrist.body].append(f'<site name="wrist" pos="{_vec(wrist.location)}" size="0.008" rgba="0 0.7 0 1"/>')

    def body_xml(name: str, indent: str) -> str:
        lines = []
        for child in (b for b in definition.bodies if b.parent == name):
            pos = child.joint.location_in_parent if child.joint else child.weld_offset
            lines.append(f'{indent}<body name="{child.name}" pos="{_vec(pos)}">')
            if child.mass > 0:
                lines.append(f'{indent}  <inertial pos="{_vec(child.com)}" mass="{child.mass:.10g}" '
                             f'diaginertia="{_vec(child.inertia)}"/>')
            if child.joint is not None:
                j = child.joint
                attrs = f'name="{j.name}" type="hinge" axis="{_vec(j.axis)}" damping="0" armature="0"'
                if j.name in stops:
                    stop = stops[j.name]
                    solref = (stop_solref or {}).get(j.name, (0.02, 1.0))
                    attrs += (f' limited="true" range="{stop.lower:.10g} {stop.upper:.10g}" '
                              f'solreflimit="{_vec(solref)}" '
                              f'solimplimit="{STOP_IMPEDANCE} {STOP_IMPEDANCE} 0.001 0.5 2"')
                else:
                    attrs += ' limited="false"'
                lines.append(f"{indent}  <joint {attrs}/>")
                # A bone for the eye: from the joint to the child's first joint or mass centre.
                tip = next((np.asarray(b.joint.location_in_parent) for b in definition.bodies
                            if b.parent == child.name and b.joint), 2 * np.asarray(child.com))
                lines.append(f'{indent}  <geom type="capsule" fromto="0 0 0 {_vec(tip)}" size="0.018" '
                             f'contype="0" conaffinity="0" mass="0" rgba="0.9 0.85 0.75 1"/>')
            lines += [f"{indent}  {g}" for g in geoms[child.name]]
            lines += [f"{indent}  {s}" for s in sites[child.name]]
            if child.name == hand:
                lines += _load_body_xml(load, wrist.location, indent + "  ")
            lines.append(body_xml(child.name, indent + "  "))
            lines.append(f"{indent}</body>")
        return "\n".join(line for line in lines if line)

    tendons, actuators, sensors, numerics, companions = [], [], [], [], []
    tables = used_path_tables(definition, options)
    for muscle in definition.muscles:
        path = [f'<site site="{muscle.name}_p1"/>']
        wraps_after: dict[int, list[str]] = {}
        for pw in muscle.wraps:
            if pw.mujoco_segment is None:
                continue
            _, _, _, side, _ = _wrap_geometry(definition.wrap_object(pw.wrap))
            side_attr = f' sidesite="{pw.wrap}_side"' if side is not None else ""
            wraps_after.setdefault(pw.mujoco_segment, []).append(f'<geom geom="{pw.wrap}"{side_attr}/>')
        for i in range(2, len(muscle.path) + 1):
            path += wraps_after.get(i - 1, [])
            path.append(f'<site site="{muscle.name}_p{i}"/>')
        if options.muscle == "thelen":
            # A tabulated muscle's tendon is drawn only: its actuator acts on the table's joint.
            tendons.append(f'<spatial name="{muscle.name}" width="0.004" rgba="0.8 0.15 0.15 1">'
                           + "".join(path) + "</spatial>")
            muscle_path = tables.get(muscle.name)
            if muscle_path is None:
                actuators.append(_thelen_actuator_xml(muscle, options, None, -1, -1))
            else:
                first = len(numerics)
                for part in muscle_path.parts:
                    numerics.append(f'<numeric name="{muscle.name}_path_{part.coordinate}" '
                                    f'data="{_vec17(part.data())}"/>')
                companion = -1
                if len(muscle_path.parts) == 2:
                    companion = len(definition.muscles) + len(companions)
                    companions.append(_companion_actuator_xml(muscle, muscle_path.parts[1], len(actuators), first + 1))
                elif len(muscle_path.parts) > 2:
                    raise ValueError(f"{muscle.name}'s path has {len(muscle_path.parts)} parts; at most two are supported")
                actuators.append(_thelen_actuator_xml(muscle, options, muscle_path.parts[0], first, companion))
        else:
            mj = thelen_to_mujoco(muscle, options.tausmooth)
            # The tendon's spring (beyond a dead band) is the stiff part of the passive force-length.
            tendons.append(f'<spatial name="{muscle.name}" width="0.004" rgba="0.8 0.15 0.15 1" '
                           f'stiffness="{mj.tendon_stiffness:.10g}" springlength="0 {mj.tendon_springlength:.10g}">'
                           + "".join(path) + "</spatial>")
            actuators.append(
                f'<general name="{muscle.name}" tendon="{muscle.name}" dyntype="muscle" gaintype="muscle" '
                f'biastype="muscle" dynprm="{_vec(mj.dynprm)}" gainprm="{_vec(mj.gainprm)}" '
                f'biasprm="{_vec(mj.biasprm)}" lengthrange="{_vec(mj.lengthrange)}" ctrllimited="true" '
                f'ctrlrange="0 1" actlimited="true" actrange="{MIN_ACTIVATION} 1"/>'
            )
        sensors.append(f'<tendonpos name="{muscle.name}_length" tendon="{muscle.name}"/>')
        sensors.append(f'<actuatorfrc name="{muscle.name}_force" actuator="{muscle.name}"/>')
    actuators += companions
    if load.is_device:
        actuators.append(_device_actuator_xml(load, load_anchor))
        sites["ground"].append(f'<site name="load_anchor" pos="{_vec(load_anchor if load_anchor is not None else (0, 0, 0))}" size="0.005"/>')
    for j in definition.joints:
        sensors.append(f'<jointpos name="{j.name}_pos" joint="{j.name}"/>')
        sensors.append(f'<jointvel name="{j.name}_vel" joint="{j.name}"/>')
    for site in ("hand", "wrist"):
        sensors.append(f'<framepos name="{site}_pos" objtype="site" objname="{site}"/>')
        sensors.append(f'<framelinvel name="{site}_vel" objtype="site" objname="{site}"/>')

    ground = [f"    {g}" for g in geoms["ground"]] + [f"    {s}" for s in sites["ground"]]
    return f"""<mujoco model={quoteattr(definition.name)}>
  <compiler angle="radian" autolimits="false"/>
  <option timestep="{options.timestep:.10g}" integrator="{options.integrator}" gravity="{_vec(gravity)}">
    <flag contact="disable"/>
  </option>
  <visual>
    <global offwidth="1280" offheight="960"/>
  </visual>
  <asset>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="0.95 0.96 0.98" rgb2="0.75 0.8 0.88" width="64" height="64"/>
  </asset>
  <statistic center="0.1 0 0.17" extent="0.8"/>
  <worldbody>
    <light pos="0.5 0.8 2" dir="-0.2 -0.3 -1" directional="true" diffuse="0.8 0.8 0.8"/>
    <!-- Sagittal view from the right (+z, lateral): x anterior to the right, y up. -->
    <camera name="side" pos="0.15 0.0 2.0" xyaxes="1 0 0 0 1 0" fovy="40"/>
    <!-- The torso; its front face is the plane x = 0 that the hand must end in front of. -->
    <geom name="torso" type="box" pos="-0.09 -0.15 0.0" size="0.09 0.25 0.12" contype="0" conaffinity="0" rgba="0.55 0.6 0.7 0.6"/>
{chr(10).join(ground)}
{body_xml("ground", "    ")}
  </worldbody>
  <custom>
    {chr(10).join("    " + n for n in numerics).strip()}
  </custom>
  <tendon>
    {chr(10).join("    " + t for t in tendons).strip()}
  </tendon>
  <actuator>
    {chr(10).join("    " + a for a in actuators).strip()}
  </actuator>
  <sensor>
    {chr(10).join("    " + s for s in sensors).strip()}
  </sensor>
</mujoco>
"""


def used_path_tables(definition: ArmDefinition, options: ModelOptions) -> dict:
    """Muscle name -> the :class:`envs.path_tables.MusclePath` its actuators follow in this model."""
    if options.muscle != "thelen" or not options.path_tables:
        return {}
    return path_tables.tables(definition.name)


def _vec17(v) -> str:
    return " ".join(repr(float(x)) for x in v)


def _thelen_actuator_xml(muscle, options: ModelOptions, table, numeric: int, companion: int) -> str:
    mode = options.fiber_mode or ("continuous" if options.integrator == "RK4" else "implicit")
    dyn, gain, bias = thelen.actuator_params(muscle, options.tausmooth, mode, numeric, companion)
    transmission = f'joint="{table.coordinate}"' if table is not None else f'tendon="{muscle.name}"'
    return (f'<general name="{muscle.name}" {transmission} dyntype="user" actdim="2" '
            f'gaintype="fixed" biastype="user" dynprm="{_vec(dyn)}" gainprm="{_vec(gain)}" '
            f'biasprm="{_vec(bias)}" ctrllimited="true" ctrlrange="0 1" actlimited="false"/>')


def _companion_actuator_xml(muscle, table, actuator: int, numeric: int) -> str:
    """The actuator that applies a two-joint tabulated muscle's torque on its second joint (no
    control: its force is the native bias, the muscle's tendon force times the table's moment arm)."""
    return (f'<general name="{muscle.name}_{table.coordinate}" joint="{table.coordinate}" gaintype="fixed" '
            f'gainprm="0" biastype="user" dynprm="{_vec(thelen.companion_params(actuator, numeric))}" '
            'ctrllimited="false"/>')


def _load_body_xml(load: HandLoad, at, indent: str) -> list[str]:
    if load.kind in ("none",):
        return []
    if load.is_device:
        return [f'{indent}<site name="load" pos="{_vec(at)}" size="0.01" rgba="0.2 0.2 0.9 1"/>']
    gravcomp = ' gravcomp="1"' if load.kind == "inertial" else ""
    if load.kind == "ball":
        inertia = 0.4 * load.mass * load.radius**2
        geom = (f'<geom type="sphere" size="{load.radius:.10g}" contype="0" conaffinity="0" mass="0" '
                f'rgba="0.9 0.2 0.2 1"/>')
    else:
        inertia = 1e-6 * load.mass  # a point mass: negligible own inertia
        geom = '<geom type="sphere" size="0.02" contype="0" conaffinity="0" mass="0" rgba="0.2 0.2 0.2 1"/>'
    return [f'{indent}<body name="load" pos="{_vec(at)}"{gravcomp}>',
            f'{indent}  <inertial pos="0 0 0" mass="{load.mass:.10g}" diaginertia="{_vec([inertia] * 3)}"/>',
            f"{indent}  {geom}",
            f'{indent}  <site name="load" size="0.005"/>',
            f"{indent}</body>"]


def _device_actuator_xml(load: HandLoad, anchor) -> str:
    """A passive device: a ``general`` actuator on the load site, in the ground frame (refsite).

    Its force ``b0 + b1 * length + b2 * velocity`` is independent of ctrl (gain 0); length and
    velocity are the load site's displacement and velocity along ``direction`` from the anchor.
    """
    d = np.asarray(load.direction, dtype=float)
    d = d / np.linalg.norm(d)
    bias = {"constant_force": (load.force, 0.0, 0.0), "spring": (0.0, -load.stiffness, 0.0),
            "damper": (0.0, 0.0, -load.damping)}[load.kind]
    return (f'<general name="device" site="load" refsite="load_anchor" gear="{_vec(d)} 0 0 0" '
            f'gaintype="fixed" gainprm="0" biastype="affine" biasprm="{_vec(bias)}" ctrllimited="false"/>')


def build_model(options: ModelOptions | None = None) -> mujoco.MjModel:
    """Compile the MuJoCo model for ``options`` (two passes: stops and the device anchor need
    quantities of the compiled model: ``dof_invweight0`` and the hand's start position)."""
    options = options or ModelOptions()
    definition = get_definition(options.model)
    thelen.log_to_console()
    if options.muscle == "thelen":
        thelen.install()
    first = mujoco.MjModel.from_xml_string(arm_mjcf(definition, options))
    solref = {}
    for name, stop in (options.stops or {}).items():
        joint = first.joint(name)
        solref[name] = _stop_solref(first, int(joint.dofadr[0]), stop, STOP_IMPEDANCE)
    anchor = None
    if options.hand_load.is_device:
        data = mujoco.MjData(first)
        for j in definition.joints:
            data.joint(j.name).qpos[0] = j.default
        mujoco.mj_kinematics(first, data)
        anchor = data.site("load").xpos.copy()
    if not solref and anchor is None:
        return first
    return mujoco.MjModel.from_xml_string(arm_mjcf(definition, options, solref, anchor))
