"""The generated MuJoCo models: structure, muscle mapping, moment-arm signs, stops, loads."""
import mujoco
import numpy as np
import pytest

from envs import thelen
from envs.mjcf import HandLoad, JointStop, ModelOptions, build_model
from envs.models import ARM26, ARM28, get_definition
from envs.muscle import (ACTIVE_LMAX, ACTIVE_LMIN, series_passive_force_length, thelen_active_force_length,
                         thelen_passive_force_length, thelen_to_mujoco)
from envs.task import TossTask


@pytest.mark.parametrize("muscle, states", [("thelen", 2), ("rigid", 1)])
@pytest.mark.parametrize("definition, n", [(ARM28, 8), (ARM26, 6)])
def test_model_counts_and_names(definition, n, muscle, states):
    """A compliant muscle has two states (activation, fibre length), a rigid one its activation."""
    m = build_model(ModelOptions(model=definition.name, muscle=muscle))
    # Arm26's compliant two-joint muscles follow OpenSim's tables, with a companion actuator each
    # on their second joint (envs.path_tables).
    companions = ["TRIlong_r_elbow_flex", "BIClong_r_elbow_flex"] if (definition, muscle) == (ARM26, "thelen") else []
    assert (m.nq, m.nv, m.nu, m.na, m.ntendon) == (2, 2, n + len(companions), states * n, n)
    assert [m.actuator(i).name for i in range(m.nu)] == list(definition.muscle_names) + companions
    assert [m.joint(i).name for i in range(m.njnt)] == ["r_shoulder_elev", "r_elbow_flex"]
    for name in ("hand_pos", "hand_vel", "wrist_pos", "wrist_vel"):
        assert m.sensor(name).dim[0] == 3
    humerus = m.body("r_humerus")
    assert humerus.mass[0] == pytest.approx(1.864572)
    np.testing.assert_allclose(humerus.ipos, [0, -0.180496, 0])
    np.testing.assert_allclose(m.body("r_ulna_radius_hand").pos, [0.0061, -0.2904, -0.0123])


def test_unknown_model_and_options_are_rejected():
    with pytest.raises(ValueError, match="unknown model"):
        get_definition("arm99")
    with pytest.raises(ValueError, match="integrator"):
        ModelOptions(integrator="leapfrog")
    with pytest.raises(ValueError, match="timestep"):
        ModelOptions(timestep=0.0)
    with pytest.raises(ValueError, match="gravity"):
        ModelOptions(gravity=(0.0, np.nan, 0.0))


def test_thelen_mapping():
    tri = ARM28.muscle("TRIlong")
    mj = thelen_to_mujoco(tri, tausmooth=0.05)
    assert mj.force == pytest.approx(798.52 * np.cos(0.20943951))
    # Normalised length 1 at l = l_slack + l_opt: lengthrange is l_slack + l_opt * (0.5, 1.5).
    assert mj.lengthrange == pytest.approx((0.143 + 0.5 * 0.134, 0.143 + 1.5 * 0.134))
    # Force-velocity slope at zero velocity matched to Thelen's: 2 / vmax_mj = (1 + 1/Af) / vmax.
    assert 2.0 / mj.gainprm[6] == pytest.approx((1 + 1 / 0.3) / 10.0)
    assert mj.dynprm == (0.01, 0.04, 0.05)


def _mujoco_curves(name, L):
    """MuJoCo's active and passive (muscle bias plus tendon spring) curves of one rigid-tendon
    muscle, in F0."""
    m = build_model(ModelOptions(muscle="rigid"))
    i = m.actuator(name).id
    muscle = ARM28.muscle(name)
    lengths = muscle.tendon_slack_length + muscle.optimal_fiber_length * np.asarray(L)
    f0 = m.actuator_gainprm[i][2]
    active = np.array([-mujoco.mju_muscleGain(x, 0.0, m.actuator_lengthrange[i], m.actuator_acc0[i],
                                              m.actuator_gainprm[i][:9]) for x in lengths]) / f0
    bias = np.array([-mujoco.mju_muscleBias(x, m.actuator_lengthrange[i], m.actuator_acc0[i],
                                            m.actuator_biasprm[i][:9]) for x in lengths]) / f0
    t = m.tendon(name).id
    spring = m.tendon_stiffness[t] * np.maximum(0.0, lengths - m.tendon_lengthspring[t, 1]) / f0
    return active, bias + spring


@pytest.mark.parametrize("name", ["BRA", "BIClong", "DeltPost"])
def test_force_length_curves_follow_thelen(name):
    L = np.linspace(0.4, 1.6, 25)
    active, _ = _mujoco_curves(name, L)
    assert np.abs(active - thelen_active_force_length(L)).max() < 0.07
    assert (ACTIVE_LMIN, ACTIVE_LMAX) != (0.5, 1.6)  # MuJoCo's defaults are far narrower
    # Passive: Thelen's fibre in series with its compliant tendon; measured worst 30 % (L = 1.55, 2.0).
    muscle = ARM28.muscle(name)
    L = np.linspace(1.2, 2.0, 17)
    _, passive = _mujoco_curves(name, L)
    target = series_passive_force_length(L, muscle.tendon_slack_length / muscle.optimal_fiber_length)
    assert np.abs(passive / target - 1).max() < 0.35
    # ... and far closer to it than the fibre curve alone (rigid tendon) beyond 1.6.
    assert thelen_passive_force_length(2.0) > 1.5 * target[-1]


def _moment_arms(task, q):
    """d(path length)/dq per muscle and coordinate: negative for a muscle that flexes the joint
    when it shortens. A tabulated muscle's actuators (its own and a two-joint muscle's companion)
    act on their tables' coordinates with gear 1, its path's slopes are the tables' (OpenSim's
    moment arms, negated)."""
    m = task.model
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_fwdPosition(m, d)
    moment = np.zeros((m.nu, m.nv))
    mujoco.mju_sparse2dense(moment, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
    for i, path in task.path_tables.items():
        actuators = [i] + [m.actuator(f"{path.muscle}_{c}").id for c in path.coordinates[1:]]
        moment[i] = 0.0
        for actuator, part in zip(actuators, path.parts):
            j = m.joint(part.coordinate).qposadr[0]
            slope = thelen.table_path(part.data(), np.array([q[j]]))[1][0]
            assert m.actuator_trnid[actuator, 0] == m.joint(part.coordinate).id and slope != 0.0
            moment[i, j] = slope
    return moment[: task.n_muscles]


@pytest.mark.parametrize("muscle", ["thelen", "rigid"])
@pytest.mark.parametrize("model", ["arm28", "arm26"])
def test_moment_arms_have_anatomical_signs(model, muscle):
    task = TossTask(model=model, muscle=muscle).compile()
    assert bool(task.path_tables) == (muscle == "thelen")
    shoulder, elbow = 0, 1
    flexors, extensors = ("BIClong", "BICshort", "BRA"), ("TRIlong", "TRIlat", "TRImed")
    lo_s, hi_s = task.ranges["r_shoulder_elev"]
    lo_e, hi_e = task.ranges["r_elbow_flex"]
    for qs in np.linspace(lo_s, hi_s, 7):
        # From 0.2 rad: Arm28 has no wrap at the elbow, and there BRA's straight path passes
        # behind the joint near full extension (test_bra_moment_arm_near_extension).
        for qe in np.linspace(lo_e + 0.2, hi_e, 7):
            r = -_moment_arms(task, [qs, qe])  # torque per newton of tension
            for name in flexors:
                assert r[task.muscles.index(name), elbow] > 0, (name, qs, qe)
            for name in extensors:
                assert r[task.muscles.index(name), elbow] < 0, (name, qs, qe)
            if model == "arm28":
                assert r[task.muscles.index("DeltAnt"), shoulder] > 0, ("DeltAnt", qs)
                assert r[task.muscles.index("DeltPost"), shoulder] < 0, ("DeltPost", qs)


def test_bra_moment_arm_near_extension(arm28):
    """Arm28 (no elbow wrap surface) gives BRA a small extension moment arm below ~0.13 rad, as
    OpenSim 4.6 does on Arm28_Optimize.osim: -0.0016377 m at elbow 0.05 rad, 0.0033250 m at 0.3."""
    bra = arm28.muscles.index("BRA")
    assert -_moment_arms(arm28, [0.0, 0.05])[bra, 1] == pytest.approx(-0.0016377, abs=2e-6)
    assert -_moment_arms(arm28, [0.0, 0.3])[bra, 1] == pytest.approx(0.0033250, abs=2e-6)


def test_joint_stop_has_the_reports_stiffness():
    k = 222.0 * 180.0 / np.pi  # N m / rad
    lower = np.radians(-5.0)
    m = build_model(ModelOptions(gravity=(0.0, 0.0, 0.0), muscle="rigid",  # act[:] = 0.01 is every muscle's activation
                                 stops={"r_elbow_flex": JointStop(lower, 2.4, k, 47.6)}))

    def penetration(torque):
        d = mujoco.MjData(m)
        d.qpos[:] = [0.5, lower]
        d.act[:] = 0.01
        for _ in range(3000):
            d.qfrc_applied[1] = -torque
            mujoco.mj_step(m, d)
        return lower - d.qpos[1]

    measured = 200.0 / (penetration(300.0) - penetration(100.0))
    assert measured == pytest.approx(k, rel=0.01)


def test_stops_are_outside_the_task_ranges(arm28):
    m = arm28.model
    for name, (lo, hi) in arm28.ranges.items():
        j = m.joint(name)
        assert j.limited[0]
        np.testing.assert_allclose(j.range, [lo - np.radians(5), hi + np.radians(5)])
    free = TossTask(joint_stops=False).compile().model
    assert not free.jnt_limited.any()


@pytest.mark.parametrize("bad, message", [
    (dict(kind="rocket"), "unknown hand load kind"), (dict(kind="mass"), "needs mass > 0"),
    (dict(kind="ball", mass=0.1), "needs radius > 0"), (dict(kind="spring", stiffness=-1.0), "stiffness must be"),
    (dict(kind="damper", direction=(0, 0, 0)), "non-zero 3-vector"), (dict(kind="mass", mass="2"), "mass must be a real"),
    (dict(kind="mass", mass=True), "mass must be a real"), (dict(kind="damper", direction="down"), "3-vector")])
def test_bad_hand_loads_are_rejected(bad, message):
    with pytest.raises(ValueError, match=message):
        HandLoad(**bad)


def _hand_torques(load: HandLoad, qvel=(0.0, 0.0)):
    m = build_model(ModelOptions(hand_load=load, muscle="rigid"))  # act[:] = 0: no muscle force at all
    d = mujoco.MjData(m)
    d.qpos[:] = [np.pi / 2, 0.0]
    d.qvel[:] = qvel
    d.act[:] = 0.0
    mujoco.mj_forward(m, d)
    device = d.qfrc_actuator.copy() if load.is_device else np.zeros(2)
    if load.is_device:
        device -= _muscle_torque(m, d)
    # Gravity compensation (the inertial load) is a passive force in MuJoCo, not part of the bias.
    return d.qfrc_bias - d.qfrc_passive, device


def _muscle_torque(m, d):
    moment = np.zeros((m.nu, m.nv))
    mujoco.mju_sparse2dense(moment, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
    return moment[:-1].T @ d.actuator_force[:-1]


def test_hand_loads_act_as_described():
    bias_none, _ = _hand_torques(HandLoad())
    bias_mass, _ = _hand_torques(HandLoad(kind="mass", mass=2.0))
    bias_inertial, _ = _hand_torques(HandLoad(kind="inertial", mass=2.0))
    # Arm horizontal (shoulder 90 deg, elbow straight): a 2-kg weight at the wrist adds
    # m g x to the shoulder's gravity torque; the weightless (inertial) mass adds nothing.
    wrist_x = 0.0061 - 0.0011 + 0.2904 + 0.23559  # lever arm along the horizontal arm, approx
    assert bias_mass[0] - bias_none[0] == pytest.approx(2.0 * 9.80665 * wrist_x, rel=0.05)
    np.testing.assert_allclose(bias_inertial, bias_none, atol=1e-9)
    _, force = _hand_torques(HandLoad(kind="constant_force", force=20.0))
    assert force[0] == pytest.approx(-20.0 * wrist_x, rel=0.05)  # pulls the raised arm down
    _, damper = _hand_torques(HandLoad(kind="damper", damping=10.0), qvel=(1.0, 0.0))
    assert damper[0] < 0  # resists the motion
    _, damper_rest = _hand_torques(HandLoad(kind="damper", damping=10.0))
    np.testing.assert_allclose(damper_rest, 0.0, atol=1e-12)


def test_spring_load_is_relaxed_in_the_start_pose():
    spring = TossTask(hand_load=HandLoad(kind="spring", stiffness=500.0)).compile()
    d = mujoco.MjData(spring.model)
    d.qpos[:] = spring.start_pose
    mujoco.mj_forward(spring.model, d)
    assert d.actuator_force[-1] == pytest.approx(0.0, abs=1e-6)  # anchor written to 10 digits
    d.qpos[0] += 0.3  # raise the arm: the spring pulls it back down (force along -y, torque < 0)
    mujoco.mj_forward(spring.model, d)
    assert d.actuator_force[-1] > 1.0
    assert (d.qfrc_actuator - _muscle_torque(spring.model, d))[0] < -0.1


def test_mujoco_warnings_leave_no_log_file_in_the_working_directory(tmp_path, monkeypatch):
    """MuJoCo's default log appends every warning to MUJOCO_LOG.TXT in the working directory of the
    process; predkin's models send MuJoCo's warnings to the console only."""
    monkeypatch.chdir(tmp_path)
    m = build_model(ModelOptions(muscle="rigid"))
    d = mujoco.MjData(m)
    d.qvel[:] = 1e12  # a diverged state: MuJoCo warns and resets it
    mujoco.mj_step(m, d)
    assert d.warning[mujoco.mjtWarning.mjWARN_BADQVEL].number > 0
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
