"""The toss task and the rollout engine: static start, physics sanity, metrics, failures, bad input."""
import mujoco
import numpy as np
import pytest

from envs import thelen
from envs.mjcf import HandLoad
from envs.rollout import RolloutEngine, state_slices
from envs.task import TossTask


def test_static_activations_hold_the_pose(arm28, engine28):
    result = engine28.simulate(arm28.static_excitations())
    drift = np.degrees(np.abs(result.q[0, :51] - arm28.start_pose)).max()  # first 0.5 s
    assert drift < 1.0
    assert np.degrees(np.abs(result.q[0] - arm28.start_pose)).max() < 1e-6  # it holds exactly
    assert result.metrics.feasible[0]
    np.testing.assert_allclose(arm28.start_pose, [0.0, np.radians(20.0)])


@pytest.mark.parametrize("muscle", ["thelen", "rigid"])
def test_static_activations_come_from_static_optimization(muscle):
    """They hold the pose: at the start state with the static excitations the joints do not
    accelerate and neither activations nor fibres move. For the rigid muscle the torques are linear
    in the activations, and the static problem's equilibrium is exact; the compliant one's fibres
    rest at their tendon equilibrium."""
    task = TossTask(muscle=muscle).compile()
    m, d = task.model, mujoco.MjData(task.model)
    thelen.install_for(m)
    mujoco.mj_setState(m, d, task.initial_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    d.ctrl[: task.n_muscles] = task.static_excitations()[0]
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.qacc, 0.0, atol=1e-9)
    np.testing.assert_allclose(d.act_dot, 0.0, atol=1e-7)
    assert np.all(task.initial_activation >= 0.01 - 1e-12)
    assert task.initial_activation.max() > 0.02  # some muscles hold the arm against gravity
    if muscle == "rigid":
        problem = task.static_pose_problem()
        torque = problem.moment_arms @ (problem.max_forces * task.initial_activation)
        np.testing.assert_allclose(torque, problem.targets, atol=1e-6)


def test_zero_excitation_from_a_raised_arm_falls_under_gravity():
    task = TossTask(start_pose={"r_shoulder_elev": np.radians(90.0), "r_elbow_flex": np.radians(20.0)}).compile()
    result = RolloutEngine(task).simulate(np.zeros((task.n_controls, task.n_muscles)))
    assert result.q[0, 50, 0] < np.radians(60.0)  # shoulder dropped by > 30 deg within 0.5 s


def test_zero_gravity():
    task = TossTask(gravity=(0.0, 0.0, 0.0)).compile()
    engine = RolloutEngine(task)
    # With the static (here: passive-balancing) excitations the arm stays exactly at rest.
    held = engine.simulate(task.static_excitations())
    assert np.degrees(np.abs(held.q[0] - task.start_pose)).max() < 0.01  # IPOPT tol 1e-7 on the torques
    # With zero excitation the activations decay to OpenSim's floor of 0.01 and the muscles'
    # passive forces are no longer balanced: the forearm swings about the passive equilibrium
    # (elbow 20 to 55 deg) but nothing falls or runs away, as it would under gravity.
    free = engine.simulate(np.zeros((task.n_controls, task.n_muscles)))
    assert np.abs(free.hand_vel[0]).max() < 1.0
    assert np.degrees(np.abs(free.q[0, :, 0] - task.start_pose[0])).max() < 15.0


def test_engine_is_deterministic_and_independent_of_thread_count(arm28, engine28):
    exc = np.random.default_rng(3).uniform(0, 1, (5, arm28.n_controls, arm28.n_muscles))
    a = engine28.simulate(exc)
    b = engine28.simulate(exc)
    c = RolloutEngine(arm28, nthread=1).simulate(exc)
    for field in ("q", "qdot", "activation", "hand_vel", "muscle_force"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
        np.testing.assert_array_equal(getattr(a, field), getattr(c, field))
    # and each rollout equals itself simulated alone
    single = engine28.simulate(exc[3])
    np.testing.assert_array_equal(single.q[0], a.q[3])


def test_outputs_have_the_documented_shapes(arm28, engine28):
    r = engine28.simulate(arm28.static_excitations()[None].repeat(2, axis=0))
    n = arm28.n_controls + 1
    assert r.times.shape == (n,) and r.times[-1] == pytest.approx(2.0)
    assert r.q.shape == (2, n, 2) and r.activation.shape == (2, n, 8) and r.hand_vel.shape == (2, n, 3)
    assert r.tendon_length.shape == (2, n, 8) and r.muscle_force.shape == (2, n, 8)
    assert np.all(r.muscle_force > 0)  # tension


def test_sensors_are_read_at_exactly_T(arm28, engine28):
    """The objective is the hand's vertical velocity at T, not one step earlier (pitfall g)."""
    import mujoco

    exc = np.random.default_rng(0).uniform(0, 1, (arm28.n_controls, arm28.n_muscles))
    r = engine28.simulate(exc)
    model, data = arm28.model, mujoco.MjData(arm28.model)
    mujoco.mj_setState(model, data, arm28.initial_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    for row in exc:
        data.ctrl[: arm28.n_muscles] = row
        for _ in range(arm28.n_substeps):
            mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)
    assert data.time == pytest.approx(2.0)
    vel = np.empty(6)
    mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_SITE, model.site("hand").id, vel, 0)
    assert r.metrics.objective[0] == vel[4]
    np.testing.assert_array_equal(r.q[0, -1], data.qpos)


@pytest.mark.parametrize("bad, message", [
    (np.zeros((200, 7)), "shape"), (np.zeros((3, 199, 8)), "shape"), (np.zeros((0, 200, 8)), "empty"),
    (np.full((200, 8), np.nan), "NaN"), (np.full((200, 8), np.inf), "NaN or inf")])
def test_bad_excitations_raise(engine28, bad, message):
    with pytest.raises(ValueError, match=message):
        engine28.simulate(bad)


def test_out_of_range_excitations_are_clipped(arm28, engine28, monkeypatch):
    """The engine clips before MuJoCo sees the controls: the control series it hands to
    ``mujoco.rollout`` and the excitations it records lie in [0, 1] (MuJoCo's own ctrlrange clamp
    would give the same trajectory whether or not predkin clipped, so the trajectory alone proves nothing)."""
    exc = np.random.default_rng(1).uniform(-0.5, 1.5, (arm28.n_controls, arm28.n_muscles))
    handed = []
    controls = engine28.controls
    monkeypatch.setattr(engine28, "controls", lambda e: handed.append(controls(e)) or handed[-1])
    r = engine28.simulate(exc)
    clipped = np.clip(exc, 0, 1)
    np.testing.assert_array_equal(r.excitation[0], clipped)
    (ctrl,) = handed
    np.testing.assert_array_equal(ctrl[0, :-1, : arm28.n_muscles], np.repeat(clipped, arm28.n_substeps, axis=0))
    np.testing.assert_array_equal(r.q, engine28.simulate(clipped).q)


def test_a_failing_rollout_is_reported_and_does_not_spoil_the_batch(arm28, engine28):
    states = np.tile(arm28.initial_state, (3, 1))
    qvel = state_slices(arm28.model)["qvel"]
    states[1, qvel] = 1e4  # a runaway start
    states[2, qvel] = np.nan
    exc = np.tile(arm28.static_excitations(), (3, 1, 1))
    r = engine28.simulate(exc, initial_state=states)
    assert r.metrics.failure[0] is None and r.metrics.feasible[0]
    assert "divergence" in r.metrics.failure[1] or "warning" in r.metrics.failure[1]
    assert r.metrics.failure[2] is not None
    assert list(r.metrics.failed) == [False, True, True]
    assert not r.metrics.feasible[1:].any() and np.isnan(r.metrics.objective[1:]).all()
    assert r.metrics.record(1)["objective_mps"] is None


def test_metrics_flag_each_constraint(arm28):
    n = 11
    q = np.tile(arm28.start_pose, (4, n, 1))
    q[1, 5, 1] = -0.1  # hyperextension
    q[2, 3, 0] = 3.0  # shoulder above 2.79
    pos = np.zeros((4, 3))
    pos[:, 0] = 0.05
    pos[3, 0] = -0.02  # hand behind the torso
    vel = np.zeros((4, 3))
    vel[:, 1] = 1.5
    m = arm28.metrics(q, pos, vel)
    assert list(m.feasible) == [True, False, False, False]
    assert m.constraints["elbow_hyperextension"][1] == pytest.approx(-0.1)
    assert m.constraints["r_elbow_flex_lower"][1] == pytest.approx(-0.1)
    assert m.constraints["r_shoulder_elev_upper"][2] == pytest.approx(2.79 - 3.0)
    assert m.constraints["hand_anterior"][3] == pytest.approx(-0.02)
    assert m.violation[1] == pytest.approx(0.2) and m.violation[3] == pytest.approx(0.02)
    np.testing.assert_allclose(m.objective, 1.5)


def test_task_options_are_validated():
    with pytest.raises(ValueError, match="multiple of timestep"):
        TossTask(control_dt=0.0015).compile()
    with pytest.raises(ValueError, match="objective_point"):
        TossTask(objective_point="elbow").compile()
    with pytest.raises(ValueError, match="unknown coordinates"):
        TossTask(ranges={"r_knee": (0.0, 1.0)}).compile()
    with pytest.raises(ValueError, match="lower < upper"):
        TossTask(ranges={"r_elbow_flex": (1.0, 0.0)}).compile()
    with pytest.raises(ValueError, match="unknown task fields"):
        TossTask.from_dict({"modle": "arm28"})
    with pytest.raises(ValueError, match="cannot hold the start pose.*unreachable"):
        TossTask(hand_load=HandLoad(kind="mass", mass=500.0),
                 start_pose={"r_shoulder_elev": np.radians(90.0)}).compile()


def test_task_round_trips_through_a_dict():
    task = TossTask(model="arm26", gravity=(0.0, -1.62, 0.0), hand_load=HandLoad(kind="ball", mass=0.06, radius=0.033),
                    ranges={"r_elbow_flex": (0.26, 2.27)})
    assert TossTask.from_dict(task.to_dict()) == task


def test_wrist_objective_and_ranges_change_the_metrics():
    """``objective_point="wrist"``: the objective is the wrist marker's vertical velocity at T, not
    the hand's (on a moving toss they differ); ``ranges`` move the range constraints."""
    ranges = {"r_elbow_flex": (np.radians(15), np.radians(130))}
    task = TossTask(objective_point="wrist", ranges=ranges).compile()
    r = RolloutEngine(task).simulate(task.static_excitations())
    assert r.metrics.constraints["r_elbow_flex_lower"][0] == pytest.approx(np.radians(5), abs=1e-9)
    exc = np.random.default_rng(0).uniform(0, 1, (task.n_controls, task.n_muscles))
    wrist = RolloutEngine(task).simulate(exc)
    hand = RolloutEngine(TossTask(ranges=ranges).compile()).simulate(exc)
    np.testing.assert_array_equal(wrist.q, hand.q)  # the same toss, judged at two points
    assert wrist.metrics.objective[0] == wrist.wrist_vel[0, -1, 1]
    assert hand.metrics.objective[0] == hand.hand_vel[0, -1, 1]
    assert abs(wrist.metrics.objective[0] - hand.metrics.objective[0]) > 0.01
