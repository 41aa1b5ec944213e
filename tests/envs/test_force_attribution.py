"""The force-attribution study (``envs.force_attribution``, ``predkin attribute-forces``; needs opensim).

Tolerances are measured on this machine (OpenSim 4.6) with headroom; each test states the value.
"""
import json

import numpy as np
import opensim  # noqa: F401 - these tests need it: fail, do not skip, without it
import pytest

from envs.force_attribution import (STEPS, OpenSimArm, cylinder_wrap, find_wrap_releases, thelen_active_fl,
                                    thelen_fv, thelen_rigid_force)
from envs.models import ARM26, ARM28, xyz_body_rotation_matrix

pytestmark = pytest.mark.opensim

# States (q rad, qdot rad/s, activation) spanning shortening, lengthening and rest.
Q = np.array([[0.0, 0.3], [1.0, 1.5], [-0.8, 2.0], [2.5, 0.2]])
QDOT = np.array([[0.0, 0.0], [4.0, -6.0], [-3.0, 8.0], [1.0, -1.0]])
ACTIVATION = np.array([0.02, 0.5, 1.0, 0.2])


def test_numpy_fv_is_opensims_active_force():
    """Thelen's active force along the tendon, OpenSim's own (calcActiveFiberForceAlongTendon) vs
    numpy, in all four regions of the force-velocity curve (measured: < 1e-9 N)."""
    arm = OpenSimArm(ARM26, ARM26.coordinate_names, ("TRIlong",))  # owns the muscle: keep it alive
    muscle = opensim.Thelen2003Muscle.safeDownCast(arm.muscles[0])
    spec = ARM26.muscle("TRIlong")
    height = spec.optimal_fiber_length * np.sin(spec.pennation_angle)
    for a, fiber, speed in ((0.05, 0.12, -0.2), (0.3, 0.13, -1.2), (1.0, 0.14, 0.5), (0.6, 0.10, 3.0),
                            (0.8, 0.13, -2.0), (0.01, 0.15, 2.0)):
        theirs = muscle.calcActiveFiberForceAlongTendon(a, fiber, speed)
        cos_phi = np.sqrt(1.0 - (height / fiber) ** 2)
        ours = (spec.max_isometric_force * a * thelen_active_fl(fiber / spec.optimal_fiber_length) * cos_phi
                * thelen_fv(a, speed / (spec.optimal_fiber_length * spec.max_contraction_velocity)))
        assert ours == pytest.approx(theirs, abs=1e-6)


def test_near_rigid_opensim_tendon_converges_to_numpy_rigid_force():
    """OpenSim's equilibrated near-rigid tendon force vs numpy's rigid-tendon Thelen force on
    OpenSim's path length and speed. Measured (Arm26, these states): largest difference 0.31 N at
    strain 1e-4 (7e-4 Fmax), 0.031 N at 1e-5: it shrinks with the strain, to a rigid tendon."""
    muscles = [ARM26.muscle(m) for m in ARM26.muscle_names]
    fmax = np.array([m.max_isometric_force for m in muscles])
    worst = {}
    for strain in (1e-4, 1e-5):
        arm = OpenSimArm(ARM26, ARM26.coordinate_names, ARM26.muscle_names, tendon_strain=strain)
        activation = np.repeat(ACTIVATION[:, None], len(muscles), axis=1)
        theirs = arm.equilibrium_forces(Q, QDOT, activation)
        lengths, speeds, _ = arm.paths(Q, QDOT, moment_arms=False)
        ours = np.column_stack([thelen_rigid_force(m, lengths[:, k], speeds[:, k], activation[:, k])
                                for k, m in enumerate(muscles)])
        assert np.all(np.isfinite(theirs))
        worst[strain] = float(np.max(np.abs(theirs - ours) / fmax))
    assert worst[1e-5] < 1e-4
    assert worst[1e-5] < 0.2 * worst[1e-4]


def test_cylinder_stand_in_keeps_axis_and_side():
    """The OpenSim cylinder of a MuJoCo stand-in: same centre and axis; its quadrant "x" points at
    the side site."""
    for wrap in (*ARM28.wrap_objects, ARM26.wrap_object("TRIlonghh")):
        cyl = cylinder_wrap(wrap)
        rot = xyz_body_rotation_matrix(cyl.xyz_body_rotation)
        axis = np.asarray(wrap.mujoco.axis) / np.linalg.norm(wrap.mujoco.axis)
        assert cyl.kind == "WrapCylinder" and cyl.quadrant == "x"
        assert np.allclose(rot[:, 2], axis) and np.allclose(cyl.translation, wrap.mujoco.center)
        side = np.asarray(wrap.mujoco.side) - np.asarray(wrap.mujoco.center)
        assert rot[:, 0] @ side > 0.9 * np.linalg.norm(side - (side @ axis) * axis)


def test_deltant_wrap_release_found():
    """Arm28's DeltAnt slips off its ellipsoid near -70.9 deg of shoulder elevation; states below it
    are the flagged side. Expected: OpenSim 4.6's own release, by bisection of its path length
    (docs/decisions.md, Where Arm28's paths stop being valid: -70.8865 deg, 0.2471 -> 0.1343 m);
    this search measured -70.887 deg, 0.2470 -> 0.1342 m."""
    releases = [r for r in find_wrap_releases(ARM28) if r.muscle == "DeltAnt"]
    assert len(releases) == 1
    r = releases[0]
    assert r.coordinate == "r_shoulder_elev" and r.beyond == "below"
    assert r.at_deg == pytest.approx(-70.9, abs=0.3)
    assert r.length_before_m == pytest.approx(0.247, abs=0.003) and r.length_after_m == pytest.approx(0.134, abs=0.003)


def test_unknown_model_is_a_value_error(tmp_path):
    from envs.force_attribution_study import attribute_forces

    with pytest.raises(ValueError, match="arm27"):
        attribute_forces("arm27", tmp_path)


def test_command_writes_its_files_and_the_steps_add_up(tmp_path):
    """A 50-ms Arm26 toss: the files are written, the steps telescope to the total (signed means),
    and the numpy reconstruction of predkin's force from MuJoCo's curves is exact."""
    from agents.cli import main

    out = tmp_path / "attr"
    assert main(["attribute-forces", "--model", "arm26", "--cases", "const:0.2", "--duration", "0.05",
                 "--grid", "2", "--path-grid", "3", "--out", str(out)]) == 0
    for name in ("summary.json", "attribution.csv", "attribution_forces.png", "attribution_torques.png",
                 "forward_joints.png", "wrap_paths.png"):
        assert (out / name).stat().st_size > 0, name
    summary = json.loads((out / "summary.json").read_text())
    pooled = summary["trajectories"]["pooled"]
    assert set(pooled["steps"]) == set(STEPS)
    for muscle, total in pooled["total"]["force_n"].items():
        steps = sum(pooled["steps"][s]["force_n"][muscle]["mean"] for s in STEPS)
        assert steps == pytest.approx(total["mean"], abs=1e-6 * total["reference_rms"] + 1e-9)
    assert summary["trajectories"]["checks"]["predkin_reconstruction_max_n"] < 1e-6
    assert summary["trajectories"]["checks"]["near_rigid_failures"] == 0
    assert "tendon_compliance" in summary["forward"]["const:0.2"]["steps"]
