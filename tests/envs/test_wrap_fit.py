"""The wrap stand-in fit (envs.wrap_fit): its parametrisation, in-place candidates, and the
continuity of the committed stand-ins' paths."""
from dataclasses import replace

import numpy as np
import pytest

from envs import wrap_fit as wf
from envs.models import ARM26, ARM28, MjWrap

WRAPS = [(d, w.name) for d in (ARM28, ARM26) for w in d.wrap_objects if w.mujoco is not None]
# Every stand-in in the tilted frame; the untilted frame only for stand-ins along z (it has no tilt).
FRAMES = [(d, w, tilt) for d, w in WRAPS for tilt in (False, True)
          if tilt or np.linalg.norm(np.cross(d.wrap_object(w).mujoco.axis, (0, 0, 1))) == 0]


@pytest.mark.parametrize("definition, wrap, tilt", FRAMES, ids=[f"{w}-{'tilt' if t else 'z'}" for _, w, t in FRAMES])
def test_parameters_round_trip(definition, wrap, tilt):
    standin = definition.wrap_object(wrap).mujoco
    reference = replace(standin, axis=(0.0, 0.0, 1.0)) if tilt else standin
    frame = wf.StandinFrame(reference, tilt)
    again = frame.standin(frame.parameters(standin))
    np.testing.assert_allclose(again.center, standin.center, atol=2e-6)
    np.testing.assert_allclose(again.axis, np.asarray(standin.axis) / np.linalg.norm(standin.axis), atol=2e-6)
    assert again.radius == pytest.approx(standin.radius, abs=1e-6)
    # The side site's direction from the axis is what MuJoCo reads; its distance is the frame's.
    def side_direction(w):
        s = np.asarray(w.side) - np.asarray(w.center)
        a = np.asarray(w.axis) / np.linalg.norm(w.axis)
        s -= (s @ a) * a
        return s / np.linalg.norm(s)
    np.testing.assert_allclose(side_direction(again), side_direction(standin), atol=1e-4)


def test_candidate_written_in_place_equals_compiling_it():
    """The fit writes candidates into one compiled model; that must be the model the definition
    with the candidate compiles to, a tilted axis included (MuJoCo skips the pose of a geom it
    compiled as aligned with its body unless told otherwise)."""
    candidate = MjWrap("cylinder", center=(-0.01, 0.005, 0.152), radius=0.04, side=(-0.05, -0.07, 0.13),
                       axis=(0.3, -0.5, 0.81))
    poses = wf.pose_grid(ARM28, n=(12, 2))
    in_place = wf.compile_mujoco(ARM28)
    wf._set_standin(in_place, "DeltPostWrap", candidate)
    compiled = wf.compile_mujoco(wf.with_standin(ARM28, "DeltPostWrap", candidate))
    a, b = (wf.mujoco_paths(m, poses, ["DeltPost"]) for m in (in_place, compiled))
    np.testing.assert_allclose(a.lengths, b.lengths, atol=1e-12)
    np.testing.assert_allclose(a.moment_arms, b.moment_arms, atol=1e-10)
    assert np.ptp(a.lengths - wf.mujoco_paths(wf.compile_mujoco(ARM28), poses, ["DeltPost"]).lengths) > 1e-3


def test_continuity_defect_sees_a_jump():
    poses = np.stack([np.linspace(0.0, 1.0, 11), np.zeros(11)], axis=1)
    r = np.full((11, 1, 2), [0.03, 0.0])
    lengths = 0.2 - 0.03 * poses[:, :1]
    smooth = wf.Paths(("m",), lengths, r)
    assert np.abs(wf.continuity_defect(smooth, poses)).max() < 1e-15
    jumped = wf.Paths(("m",), lengths + 0.002 * (poses[:, :1] > 0.55), r)
    defect = wf.continuity_defect(jumped, poses)[:, 0]
    assert np.argmax(np.abs(defect)) == 5 and defect[5] == pytest.approx(0.002)


# Jumps of the stand-in paths inside the shoulder range (mm, where, deg), measured on a 0.1-deg
# sweep: Arm26 BIClong leaves its cylinder near 31 deg with a 1.12-mm drop, where OpenSim's own
# path drops 2.3 mm; TRIlong's (length-fitted) stand-in jumps 0.88 mm at 109.8 deg. Bounds ~10 %
# above. Every other path: continuous (measured defect < 1e-5 mm).
KNOWN_JUMPS_MM = {"arm26": {"BIClong": (1.23, 31.3), "TRIlong": (0.97, 109.8)}}


@pytest.mark.parametrize("definition", [ARM28, ARM26], ids=["arm28", "arm26"])
def test_standin_paths_are_continuous_over_the_ranges(definition):
    """No stand-in releases or flips side inside the shoulder's model range, at any elbow angle,
    beyond the known jumps: along 0.1-deg steps the length changes by the moment arms' integral
    (a jump shows as its size)."""
    shoulder, elbow = definition.joints
    stood_in = {w.name for w in definition.wrap_objects if w.mujoco is not None}
    muscles = [m.name for m in definition.muscles if any(pw.wrap in stood_in for pw in m.wraps)]
    assert muscles
    n = int(round(np.degrees(np.ptp(shoulder.range)) * 10)) + 1
    known = KNOWN_JUMPS_MM.get(definition.name, {})
    for e in np.linspace(*elbow.range, 3):
        jumps = wf.path_jumps(definition, muscles, shoulder.name, *shoulder.range, n=n, others={elbow.name: e})
        for name, j in jumps.items():
            if name in known:
                bound, at_deg = known[name]
                assert j["max_defect_mm"] <= bound and j["defect_at_deg"] == pytest.approx(at_deg, abs=0.3), (name, j)
            else:
                assert j["max_defect_mm"] < 1e-3, (name, e, j)


def test_arm28_path_limits_are_outside_the_ranges_and_the_task_stops_inside():
    """The deltoids' path limits are OpenSim 4.6's wrap releases, located by bisection of its path
    length (docs/decisions.md, Where Arm28's paths stop being valid: -70.8865 and 161.0274 deg),
    stored rounded inward to 1e-6 rad (envs/models.py: 2.810457 rad is 161.0273 deg)."""
    lower, upper = ARM28.path_valid_range("r_shoulder_elev")
    assert np.degrees(lower) == pytest.approx(-70.8865, abs=1e-4)
    assert np.degrees(upper) == pytest.approx(161.0273, abs=1e-4)
    lo, hi = ARM28.body("r_humerus").joint.range
    assert lower < lo and hi < upper
    assert ARM28.path_valid_range("r_elbow_flex") == (-np.inf, np.inf)
    assert ARM26.path_limits == ()


@pytest.mark.opensim
def test_fit_never_returns_worse_than_its_start():
    """The fit keeps the best of its start and its searches: a few cheap generations from the
    committed stand-in cannot make it worse."""
    import opensim  # noqa: F401  (the test extra installs it: a missing judge must fail, not skip)
    poses = wf.shoulder_sweep(ARM28, step_deg=10.0)
    reference = wf.opensim_paths(ARM28, poses, ["DeltAnt"])
    before = wf.path_errors(wf.mujoco_paths(wf.compile_mujoco(ARM28), poses, ["DeltAnt"]), reference,
                            ARM28.coordinate_names)["DeltAnt"]
    standin, errors = wf.fit_wrap_standin(ARM28, "DeltAntWrap", ["DeltAnt"], poses, reference, continuity_weight=0.0,
                                          popsize=3, maxiter=3, seeds=(0,))
    after = errors["DeltAnt"]

    def cost(e):
        return e["length_rms_mm"] ** 2 + (wf.ARM_WEIGHT * e["r_shoulder_elev"]["arm_rms_mm"]) ** 2

    assert standin.kind == "cylinder"
    assert cost(after) <= cost(before) * (1 + 1e-6)
