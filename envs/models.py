"""The project's own definition of the report's arm models, as data.

Numbers are read from OpenSim's Arm26 (opensim-models ``Models/Arm26/arm26.osim``, OpenSim 4
format) and from the report's Arm28 (``Arm28_Optimize.osim`` of csu-hmc/OpenSimPredictiveModeling:
Arm26 without its wrap surfaces, plus anterior and posterior deltoids). Frames are OpenSim's:
y up, x anterior, z lateral (right arm); lengths in m, masses in kg, angles in rad.

From one :class:`ArmDefinition` the MuJoCo model (``envs.mjcf``) and, for validation, an OpenSim
model (``envs.opensim_model``) are generated.

OpenSim wraps on ellipsoids; MuJoCo wraps only on spheres and cylinders. Each OpenSim wrap object
therefore carries, besides its own geometry, the MuJoCo surface that stands in for it
(:class:`MjWrap`): a cylinder is kept as it is (MuJoCo's cylinder is infinite along its axis), an
ellipsoid is replaced by a cylinder whose centre, radius and side were fitted to OpenSim's path
lengths over the shoulder range; each stand-in's note records the fit error.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np


@dataclass(frozen=True)
class Joint:
    """A hinge about ``axis`` (parent frame = child frame at q = 0), OpenSim coordinate ``name``."""

    name: str
    location_in_parent: tuple[float, float, float]
    axis: tuple[float, float, float]
    default: float
    range: tuple[float, float]


@dataclass(frozen=True)
class Body:
    name: str
    parent: str
    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float]  # about the mass centre, body axes (xx, yy, zz)
    joint: Joint | None
    """None: welded to the parent at ``weld_offset``."""
    weld_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class MjWrap:
    """The MuJoCo wrap surface that stands in for an OpenSim wrap object (in its body's frame).

    ``kind`` is "cylinder" (axis ``axis``) or "sphere". ``side`` is the side site that tells MuJoCo
    on which side of the surface the path passes (OpenSim's quadrant).
    """

    kind: str
    center: tuple[float, float, float]
    radius: float
    side: tuple[float, float, float]
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    note: str = ""


@dataclass(frozen=True)
class WrapObject:
    """An OpenSim wrap object exactly as the .osim file gives it, plus its MuJoCo stand-in."""

    name: str
    body: str
    kind: str  # "WrapCylinder" | "WrapEllipsoid"
    xyz_body_rotation: tuple[float, float, float]
    translation: tuple[float, float, float]
    quadrant: str
    dimensions: tuple[float, ...]  # ellipsoid: semi-axes (3); cylinder: (radius, length)
    mujoco: MjWrap | None = None
    """None for a cylinder: MuJoCo uses it as it is (``envs.mjcf``)."""


@dataclass(frozen=True)
class PathWrap:
    """A muscle's use of a wrap object; ``points`` is OpenSim's 1-based range, (-1, -1) for all.

    MuJoCo wraps over at most one surface between two consecutive path points, so
    ``mujoco_segment`` names the segment (the 1-based index of its first point) where the MuJoCo
    stand-in goes; None drops the wrap from the MuJoCo model.
    """

    wrap: str
    points: tuple[int, int] = (-1, -1)
    method: str = "hybrid"
    mujoco_segment: int | None = 1


@dataclass(frozen=True)
class Muscle:
    """A Thelen 2003 muscle (OpenSim ``Thelen2003Muscle``) on a path of points."""

    name: str
    path: tuple[tuple[str, tuple[float, float, float]], ...]  # (body, location) per point
    max_isometric_force: float
    optimal_fiber_length: float
    tendon_slack_length: float
    pennation_angle: float
    wraps: tuple[PathWrap, ...] = ()
    max_contraction_velocity: float = 10.0  # optimal fibre lengths per second
    activation_time_constant: float = 0.01
    deactivation_time_constant: float = 0.04
    fmax_tendon_strain: float = 0.033
    fmax_muscle_strain: float = 0.6
    kshape_active: float = 0.5
    kshape_passive: float = 4.0
    af: float = 0.3
    flen: float = 1.8
    min_control: float = 0.0
    max_control: float = 1.0


@dataclass(frozen=True)
class Marker:
    name: str
    body: str
    location: tuple[float, float, float]


@dataclass(frozen=True)
class CoordinateStop:
    """OpenSim ``CoordinateLimitForce`` values (its units: degrees)."""

    coordinate: str
    lower_deg: float
    upper_deg: float
    stiffness_nm_per_deg: float = 222.0
    damping_nms_per_deg: float = 0.83
    transition_deg: float = 0.1


@dataclass(frozen=True)
class PathLimit:
    """A coordinate bound beyond which a muscle's OpenSim path is not a valid state of the model.

    Past ``lower`` (or ``upper``), rad, OpenSim's path of ``muscle`` changes discontinuously (e.g.
    a path point enters a wrap object and OpenSim stops wrapping): lengths and moment arms there
    are not the muscle's, and the MuJoCo stand-in does not follow the jump. Code that takes poses
    should refuse or flag those beyond a limit. The bound is the model's, independent of the
    other coordinates unless ``note`` says otherwise.
    """

    coordinate: str
    muscle: str
    lower: float = -np.inf
    upper: float = np.inf
    note: str = ""


@dataclass(frozen=True)
class ArmDefinition:
    name: str
    bodies: tuple[Body, ...]
    muscles: tuple[Muscle, ...]
    wrap_objects: tuple[WrapObject, ...]
    markers: tuple[Marker, ...]
    gravity: tuple[float, float, float] = (0.0, -9.80665, 0.0)
    stops: tuple[CoordinateStop, ...] = field(default_factory=tuple)
    """The passive joint stops of the report's later ``Arm28_OptimizeForceCoords.osim``."""
    hand_body: str = "r_ulna_radius_hand"
    path_limits: tuple[PathLimit, ...] = ()
    """Where muscle paths stop being valid (:class:`PathLimit`); none: valid over the model ranges."""

    def path_valid_range(self, coordinate: str) -> tuple[float, float]:
        """The interval (rad) of ``coordinate`` within every path limit of the definition (the
        other coordinates anywhere); (-inf, inf) if none names it."""
        limits = [p for p in self.path_limits if p.coordinate == coordinate]
        return (max((p.lower for p in limits), default=-np.inf), min((p.upper for p in limits), default=np.inf))

    @property
    def joints(self) -> tuple[Joint, ...]:
        return tuple(b.joint for b in self.bodies if b.joint is not None)

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    @property
    def muscle_names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.muscles)

    def body(self, name: str) -> Body:
        return _by_name(self.bodies, name, "body")

    def muscle(self, name: str) -> Muscle:
        return _by_name(self.muscles, name, "muscle")

    def wrap_object(self, name: str) -> WrapObject:
        return _by_name(self.wrap_objects, name, "wrap object")

    def marker(self, name: str) -> Marker:
        return _by_name(self.markers, name, "marker")

    def hand_com(self) -> tuple[float, float, float]:
        """Mass centre of the forearm-hand body: the point whose velocity the toss maximises."""
        return self.body(self.hand_body).com


def _by_name(items, name, what):
    for item in items:
        if item.name == name:
            return item
    raise KeyError(f"no {what} named {name!r}; have {[i.name for i in items]}")


# ---------------------------------------------------------------------------------------------
# Bodies and joints (identical in both files; Arm26 puts them on a 'base' welded 0.8 m up).
# Joint axes are OpenSim's CustomJoint rotation3 axes, not exactly z: the arm is almost, not
# quite, planar.

SHOULDER_AXIS = (-0.05889802, 0.0023, 0.99826136)
ELBOW_AXIS = (0.04940001, 0.03660001, 0.99810825)


def _arm_bodies(root: str, shoulder_range, elbow_default) -> tuple[Body, ...]:
    humerus = Body(
        name="r_humerus", parent=root, mass=1.864572, com=(0.0, -0.180496, 0.0),
        inertia=(0.01481, 0.004551, 0.013193),
        joint=Joint("r_shoulder_elev", (-0.017545, -0.007, 0.17), SHOULDER_AXIS, 0.0, shoulder_range),
    )
    forearm = Body(
        name="r_ulna_radius_hand", parent="r_humerus", mass=1.534315, com=(0.0, -0.181479, 0.0),
        inertia=(0.019281, 0.001571, 0.020062),
        joint=Joint("r_elbow_flex", (0.0061, -0.2904, -0.0123), ELBOW_AXIS, elbow_default, (0.0, 2.26892803)),
    )
    return humerus, forearm


def _markers(root: str) -> tuple[Marker, ...]:
    return (
        Marker("r_acromion", root, (-0.01256, 0.04, 0.17)),
        Marker("r_humerus_epicondyle", "r_humerus", (0.005, -0.2904, 0.03)),
        Marker("r_radius_styloid", "r_ulna_radius_hand", (-0.0011, -0.23559, 0.0943)),
    )


def _muscles_arm26(root: str, bra_fmax: float, min_control: float) -> tuple[Muscle, ...]:
    H, U = "r_humerus", "r_ulna_radius_hand"
    tri_distal = ((H, (-0.03184, -0.22637, -0.01217)), (H, (-0.01743, -0.26757, -0.01208)),
                  (U, (-0.0219, 0.01046, -0.00078)))
    common = dict(min_control=min_control)
    return (
        Muscle("TRIlong", ((root, (-0.05365, -0.01373, 0.14723)), (H, (-0.02714, -0.11441, -0.00664))) + tri_distal,
               798.52, 0.134, 0.143, 0.20943951, **common),
        Muscle("TRIlat", ((H, (-0.00599, -0.12646, 0.00428)), (H, (-0.02344, -0.14528, 0.00928))) + tri_distal,
               624.3, 0.1138, 0.098, 0.15707963, **common),
        Muscle("TRImed", ((H, (-0.00838, -0.13695, -0.00906)), (H, (-0.02601, -0.15139, -0.0108))) + tri_distal,
               624.3, 0.1138, 0.0908, 0.15707963, **common),
        Muscle("BIClong", ((root, (-0.039235, 0.00347, 0.14795)), (root, (-0.028945, 0.01391, 0.15639)),
                           (H, (0.02131, 0.01793, 0.01028)), (H, (0.02378, -0.00511, 0.01201)),
                           (H, (0.01345, -0.02827, 0.00136)), (H, (0.01068, -0.07736, -0.00165)),
                           (H, (0.01703, -0.12125, 0.00024)), (H, (0.0228, -0.1754, -0.0063)),
                           (U, (0.00751, -0.04839, 0.02179))),
               624.3, 0.1157, 0.2723, 0.0, **common),
        Muscle("BICshort", ((root, (0.004675, -0.01231, 0.13475)), (root, (-0.007075, -0.04004, 0.14507)),
                            (H, (0.01117, -0.07576, -0.01101)), (H, (0.01703, -0.12125, -0.01079)),
                            (H, (0.0228, -0.1754, -0.0063)), (U, (0.00751, -0.04839, 0.02179))),
               435.56, 0.1321, 0.1923, 0.0, **common),
        Muscle("BRA", ((H, (0.0068, -0.1739, -0.0036)), (U, (-0.0032, -0.0239, 0.0009))),
               bra_fmax, 0.0858, 0.0535, 0.0, **common),
    )


# ---------------------------------------------------------------------------------------------
# Arm28 (the report's model): no Arm26 wraps; deltoids wrap over ellipsoids fixed to the ground.
# The compliant muscle model follows OpenSim's own deltoid paths (envs.path_tables); these
# stand-ins serve the rigid model and the drawing. Cylinders along ground z (the ellipsoids' long
# axes after their 1.57-rad rotation about x) whose centre, radius and side were fitted
# (differential evolution, then Nelder-Mead) to OpenSim 4.6's DeltAnt and DeltPost path lengths of
# Arm28_Optimize over the shoulder range at elbow 20 deg. They sit at the humeral head, not where
# the ellipsoids are: a cylinder there reproduces the path; one in the ellipsoid's place does not
# (40 to 48 mm errors). Tilted cylinders fitted to the moment arms too (envs.wrap_fit)
# halve the moment-arm error but roughen the rigid model's transition derivatives: not shipped
# (docs/decisions.md, "Wrap stand-ins").

ARM28_WRAPS = (
    WrapObject(
        "DeltAntWrap", "ground", "WrapEllipsoid", (1.57, 0.0, 0.0), (-0.13, 0.0, 0.14), "y", (0.15, 0.5, 0.05),
        mujoco=MjWrap("cylinder", center=(-0.004020, -0.000273, 0.14), radius=0.023383, side=(0.042150, 0.007171, 0.14),
                      note="path length vs OpenSim 4.6, shoulder -70..160 deg: RMS 0.12 mm, max 0.68 mm"),
    ),
    WrapObject(
        "DeltPostWrap", "ground", "WrapEllipsoid", (1.57, 0.0, 0.0), (-0.017545, 0.1, 0.152), "y", (0.05, 0.2, 0.15),
        mujoco=MjWrap("cylinder", center=(-0.017068, -0.023169, 0.152), radius=0.025736,
                      side=(-0.011573, -0.074346, 0.152),
                      note="path length vs OpenSim 4.6, shoulder -70..160 deg: RMS 0.23 mm, max 1.37 mm"),
    ),
)

ARM28 = ArmDefinition(
    name="arm28",
    bodies=_arm_bodies("ground", shoulder_range=(-1.22, 2.79), elbow_default=0.349065850398866),
    muscles=_muscles_arm26("ground", bra_fmax=987.0, min_control=0.05) + (
        Muscle("DeltAnt", (("ground", (-0.05, 0.07, 0.15)), ("r_humerus", (0.01, -0.1, 0.004))),
               16000.0, 0.16, 0.05, 0.0, wraps=(PathWrap("DeltAntWrap"),), min_control=0.05),
        Muscle("DeltPost", (("ground", (-0.08, 0.02, 0.15)), ("r_humerus", (-0.01, -0.125, 0.004))),
               5000.0, 0.108, 0.0535, 0.0, wraps=(PathWrap("DeltPostWrap"),), min_control=0.05),
    ),
    wrap_objects=ARM28_WRAPS,
    markers=_markers("ground"),
    stops=(CoordinateStop("r_elbow_flex", 0.0, 160.0), CoordinateStop("r_shoulder_elev", -70.0, 160.0)),
    # Where a deltoid's insertion (its humerus point) enters its wrap ellipsoid, OpenSim stops
    # wrapping: the path drops to the straight line through the ellipsoid (DeltAnt 0.247 -> 0.134 m,
    # moment arm +33 -> -63 mm; DeltPost 0.274 -> 0.145 m) and a muscle force there is not the
    # model's. Located by bisection of OpenSim 4.6's path length (generated model and the report's
    # Arm28_Optimize.osim alike, at any elbow angle): DeltAnt -70.8865 deg, DeltPost 161.0274 deg,
    # each the insertion's ellipsoid level 1.000. Stored rounded inward (the last valid 1e-6 rad).
    path_limits=(
        PathLimit("r_shoulder_elev", "DeltAnt", lower=-1.237203,
                  note="insertion inside DeltAntWrap below -1.2372032 rad (-70.8865 deg)"),
        PathLimit("r_shoulder_elev", "DeltPost", upper=2.810457,
                  note="insertion inside DeltPostWrap above 2.8104580 rad (161.0274 deg)"),
    ),
)


# ---------------------------------------------------------------------------------------------
# Arm26 (OpenSim's model, with its wrap surfaces). The humeral-head ellipsoids are replaced by
# cylinders on the humerus; the cylinders TRI and TRIlongglen are kept as they are.
# BIClonghh's is fitted as Arm28's are (envs.wrap_fit; shoulder -90..180 deg in 1-deg steps,
# elbow 0): it wraps from OpenSim's -79 deg onwards and leaves the bone where OpenSim does, near
# 31 deg, where OpenSim's own path drops 2.3 mm and MuJoCo's 1.1 mm. TRIlonghh's is fitted to
# lengths only (at elbow 0.5 rad): OpenSim's TRIlong path over TRIlonghh, TRIlongglen and TRI
# jumps by 1 to 8 mm at about 41, 71, 112 to 118 and 145 deg, and between about 40 and 145 deg its
# computeMomentArm departs from -dL/dq by up to 8 mm, so no continuous path matches both; the
# fit to both trades length for moment arm (docs/decisions.md, "Wrap stand-ins"). It also has a
# 0.9-mm jump of its own at 110 deg. Each note: errors over the 25 x 25 grid of both model ranges.

ARM26_WRAPS = (
    WrapObject(
        "TRIlongglen", "base", "WrapCylinder", (1.37532, -0.294612, 2.43596), (-0.043905, -0.0039, 0.1478), "x",
        (0.003, 0.03),
    ),
    WrapObject(
        "TRIlonghh", "r_humerus", "WrapEllipsoid", (3.00162, -0.853466, 2.57419), (-0.0078, -0.0041, -0.0014), "z",
        (0.035, 0.02, 0.02),
        mujoco=MjWrap("cylinder", center=(-0.006436, -0.021530, -0.0014), radius=0.029819,
                      side=(-0.020252, -0.079545, -0.0014),
                      note="TRIlong vs OpenSim 4.6, 25 x 25 grid: length RMS 0.80 mm, max 2.8 mm; shoulder "
                           "moment arm RMS 5.6 mm (23 % of its RMS), max 12.9 mm; a 0.88-mm jump at 110 deg"),
    ),
    WrapObject(
        "BIClonghh", "r_humerus", "WrapEllipsoid", (-2.00434, -1.00164, 0.975465), (0.0033, 0.0073, 0.0003), "-y",
        (0.025, 0.02, 0.02),
        mujoco=MjWrap("cylinder", center=(0.00355, 0.007344, 0.0003), radius=0.019517,
                      side=(0.039176, 0.023254, 0.001451), axis=(-0.123336, 0.205963, 0.970756),
                      note="BIClong vs OpenSim 4.6, shoulder -90..180 deg (1-deg sweep): length RMS 0.21 mm, "
                           "max 0.55 mm; moment arm RMS 0.12 mm (0.7 % of its RMS), max 0.90 mm. 25 x 25 grid: "
                           "length 0.20 / 0.49 mm, moment arm 0.11 / 0.46 mm (0.7 %); a 1.1-mm jump at 31 deg"),
    ),
    WrapObject(
        "TRI", "r_humerus", "WrapCylinder", (-0.14015, -0.00628319, 0.154985), (0.0028, -0.2919, -0.0069), "all",
        (0.016, 0.05),
    ),
)


def _with_arm26_wraps(muscles: tuple[Muscle, ...]) -> tuple[Muscle, ...]:
    wraps = {
        # TRIlong's 3-mm glenoid cylinder shares the shoulder segment with TRIlonghh: dropped.
        "TRIlong": (PathWrap("TRI", mujoco_segment=4), PathWrap("TRIlonghh", mujoco_segment=1),
                    PathWrap("TRIlongglen", mujoco_segment=None)),
        "TRIlat": (PathWrap("TRI", mujoco_segment=4),),
        "TRImed": (PathWrap("TRI", mujoco_segment=4),),
        "BIClong": (PathWrap("BIClonghh", (2, 3), mujoco_segment=2),),
        "BRA": (PathWrap("TRI", mujoco_segment=1),),
    }
    return tuple(replace(m, wraps=wraps.get(m.name, ())) for m in muscles)


ARM26 = ArmDefinition(
    name="arm26",
    bodies=(Body("base", "ground", 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), joint=None, weld_offset=(0.0, 0.8, 0.0)),)
    + _arm_bodies("base", shoulder_range=(-1.57079633, 3.14159265), elbow_default=0.0),
    muscles=_with_arm26_wraps(_muscles_arm26("base", bra_fmax=987.26, min_control=0.0)),
    wrap_objects=ARM26_WRAPS,
    markers=_markers("base"),
)

MODELS = {"arm28": ARM28, "arm26": ARM26}


def get_definition(name: str) -> ArmDefinition:
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}") from None


def xyz_body_rotation_matrix(angles) -> np.ndarray:
    """OpenSim's body-fixed X-Y-Z Euler rotation, as a matrix (child axes in parent frame)."""
    a, b, c = angles
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rx @ ry @ rz
