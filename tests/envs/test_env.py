"""The Gymnasium environments: API checks, parity with the engine, rewards, options, bad input."""
import inspect

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import envs  # noqa: F401 - registers the environments
from envs.mjcf import HandLoad
from envs.muscle import MIN_ACTIVATION
from envs.rollout import RolloutEngine
from envs.toss_env import ArmTossEnv


@pytest.fixture(scope="module")
def env():
    e = gym.make("Arm28Toss-v0")
    yield e
    e.close()


def _episode(env, actions, seed=0):
    obs, _ = env.reset(seed=seed)
    u = env.unwrapped
    qpos, act, rewards = [u.data.qpos.copy()], [u.data.act.copy()], []
    for a in actions:
        obs, r, terminated, truncated, info = env.step(a)
        qpos.append(u.data.qpos.copy())
        act.append(u.data.act.copy())
        rewards.append(r)
    return np.array(qpos), np.array(act), np.array(rewards), terminated, truncated, info


@pytest.mark.parametrize("env_id", ["Arm28Toss-v0", "Arm26Toss-v0"])
def test_gymnasium_and_sb3_checks(env_id):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    e = gym.make(env_id, render_mode="rgb_array")
    check_env(e.unwrapped, skip_render_check=False)
    sb3_check_env(e.unwrapped, warn=False)
    n = 8 if env_id.startswith("Arm28") else 6
    compliant = e.unwrapped.task.compliant  # the default muscle: activation and fibre length each
    assert compliant
    assert e.action_space.shape == (n,) and e.observation_space.shape == (2 * 2 + 2 * n + 7,)
    companions = 2 if env_id.startswith("Arm26") else 0  # Arm26's two-joint tabulated muscles (envs.path_tables)
    assert e.unwrapped.model.nu == n + companions and e.unwrapped.model.na == 2 * n
    e.close()


def test_env_and_engine_give_the_same_trajectory(env):
    """README, The rollout engine: the same actions give the same trajectory to the last bit, so
    every comparison here is exact equality: angles, activations, fibre lengths, metrics."""
    task = env.unwrapped.task
    actions = np.random.default_rng(7).uniform(0, 1, (task.n_controls, task.n_muscles))
    qpos, act, _, _, _, info = _episode(env, actions)
    r = RolloutEngine(task).simulate(actions)
    np.testing.assert_array_equal(qpos, r.q[0])
    # The record's activation is the one the force sees, the state clamped to [MIN_ACTIVATION, 1].
    np.testing.assert_array_equal(np.clip(act[:, task.activation_index], MIN_ACTIVATION, 1.0), r.activation[0])
    np.testing.assert_array_equal(act[:, task.fiber_index], r.fiber_length[0])
    assert info["objective_mps"] == r.metrics.objective[0]
    assert info["violation"] == r.metrics.violation[0] > 0  # these random actions break a constraint
    assert info["constraints"] == {name: values[0] for name, values in r.metrics.constraints.items()}


def test_episode_terminates_at_T_with_the_documented_reward(env):
    task = env.unwrapped.task
    actions = np.random.default_rng(1).uniform(0, 1, (task.n_controls, task.n_muscles))
    _, _, rewards, terminated, truncated, info = _episode(env, actions)
    assert terminated and truncated  # gymnasium.make's TimeLimit (200 steps) marks the same last step
    raw = ArmTossEnv()
    assert _episode(raw, actions)[3:5] == (True, False)  # the environment itself: a terminal state
    raw.close()
    assert np.all(rewards[:-1] == 0.0)
    expected = info["objective_mps"] - env.unwrapped.penalty_weight * info["violation"]
    assert rewards[-1] == pytest.approx(expected)
    assert set(info) >= {"objective_mps", "constraints", "violation", "feasible", "failure"}
    with pytest.raises(RuntimeError, match=r"after the episode ended; call reset\(\)"):
        env.step(actions[0])


def test_dense_reward_has_the_same_return():
    dense = gym.make("Arm28Toss-v0", dense_reward=True)
    task = dense.unwrapped.task
    actions = np.random.default_rng(2).uniform(0, 1, (task.n_controls, task.n_muscles))
    _, _, rewards, _, _, info = _episode(dense, actions)
    assert np.count_nonzero(rewards[:-1]) > 100
    expected = info["objective_mps"] - dense.unwrapped.penalty_weight * info["violation"]
    assert rewards.sum() == pytest.approx(expected, abs=1e-9)


def test_reset_is_deterministic_and_noise_is_seeded():
    noisy = gym.make("Arm28Toss-v0", reset_noise_scale=0.01)
    a, _ = noisy.reset(seed=5)
    b, _ = noisy.reset(seed=5)
    c, _ = noisy.reset(seed=6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    plain = gym.make("Arm28Toss-v0")
    d, _ = plain.reset(seed=1)
    e, _ = plain.reset(seed=2)
    np.testing.assert_array_equal(d, e)  # noise 0: the static start, whatever the seed


def test_observation_layout(env):
    obs, _ = env.reset(seed=0)
    task = env.unwrapped.task
    np.testing.assert_allclose(obs[:2], task.start_pose, atol=1e-6)
    np.testing.assert_allclose(obs[4:12], task.initial_activation, atol=1e-6)
    start = mujoco.MjData(task.model)
    mujoco.mj_setState(task.model, start, task.initial_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    fibres = start.act[task.fiber_index]  # at rest: the fibre-tendon equilibrium of the static start
    assert np.all((fibres > 0.5) & (fibres < 1.5))
    np.testing.assert_allclose(obs[12:20], fibres, atol=1e-6)
    assert obs[20] == pytest.approx(2.0)
    np.testing.assert_allclose(obs[24:27], 0.0, atol=1e-6)
    assert obs.dtype == np.float32


@pytest.mark.parametrize("action, message", [
    (np.zeros(7), r"shape \(8,\), got \(7,\)"), (np.full(8, np.nan), "NaN"), (np.full(8, np.inf), "NaN or inf"),
    (np.full(8, 0.5 + 0.5j), "real numbers, got an array of dtype complex128"),
    (np.array([0.5] * 7 + ["0.5"], dtype=object), "real numbers, got an array of dtype object"),
    (np.ones(8, dtype=bool), "real numbers, got an array of dtype bool")])
def test_bad_actions_raise(env, action, message):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_step_raises_before_the_first_reset():
    raw = ArmTossEnv()
    with pytest.raises(RuntimeError, match=r"step\(\) called before reset\(\); call reset\(\) to start an episode"):
        raw.step(np.zeros(8))


def test_a_failure_termination_ends_the_episode_until_reset():
    raw = ArmTossEnv()
    raw.reset(seed=0)
    raw.data.qvel[:] = np.nan  # a blown-up state: MuJoCo warns (and resets its data) on the first step
    _, reward, terminated, _, info = raw.step(np.zeros(8))
    assert terminated and reward == -raw.failure_penalty and info["failure"] == "MuJoCo warning at t = 0.0100 s"
    with pytest.raises(RuntimeError, match=r"step\(\) called after the episode ended; call reset\(\)"):
        raw.step(np.zeros(8))
    raw.reset(seed=0)
    _, reward, terminated, _, _ = raw.step(np.zeros(8))
    assert not terminated and reward == 0.0


def test_out_of_range_actions_are_clipped(env):
    """predkin clips the action before MuJoCo sees it: the control it writes is the clipped value
    (MuJoCo's own ctrlrange clamp works on a copy and leaves ``data.ctrl`` as written), and the step
    is the one of the clipped action."""
    action = np.array([3.0, -2.0, 0.5, 1.0, 0.0, 1.5, -0.1, 0.7])
    env.reset(seed=0)
    a, *_ = env.step(action)
    np.testing.assert_array_equal(env.unwrapped.data.ctrl[:8], np.clip(action, 0.0, 1.0))
    env.reset(seed=0)
    b, *_ = env.step(np.clip(action, 0.0, 1.0))
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("kwargs, message", [
    (dict(model="arm99"), "unknown model"), (dict(gravity=(0, 1)), "3-vector"), (dict(gravity=np.nan), "finite"),
    (dict(gravity="9.81"), "a number"), (dict(gravity=-9.81), "points down"), (dict(gravity=True), "a number"),
    (dict(gravity=(0, "a", 0)), "real numbers"), (dict(gravity=1.62j), "real number"),
    (dict(hand_load={"kind": "rocket"}), "hand load kind"), (dict(hand_load={"heft": 1}), "unknown fields"),
    (dict(control_dt=0.0013), "multiple of timestep"), (dict(penalty_weight=-1.0), "penalty_weight"),
    (dict(render_mode="ansi"), "render_mode")])
def test_bad_options_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        gym.make("Arm28Toss-v0", **kwargs)


def test_options_reach_the_model():
    moon = gym.make("Arm28Toss-v0", gravity=1.62, hand_load={"kind": "ball", "mass": 0.06, "radius": 0.035},
                    control_dt=0.05)
    u = moon.unwrapped
    np.testing.assert_allclose(u.model.opt.gravity, [0.0, -1.62, 0.0])
    assert u.model.body("load").mass[0] == pytest.approx(0.06)
    assert u.task.n_controls == 40
    assert u.task.task.hand_load == HandLoad(kind="ball", mass=0.06, radius=0.035)


def test_render_returns_an_image_and_step_never_renders():
    e = gym.make("Arm28Toss-v0", render_mode="rgb_array", width=160, height=120)
    e.reset(seed=0)
    for _ in range(3):
        e.step(np.full(8, 0.3))
    assert e.unwrapped._renderer is None  # stepping in rgb_array mode made no frame
    frame = e.render()
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8 and frame.std() > 0
    e.close()


@pytest.mark.parametrize("control_dt", [0.01, 0.02])
def test_dt_and_frame_rate_follow_the_control_interval(control_dt):
    e = gym.make("Arm28Toss-v0", control_dt=control_dt)
    assert e.unwrapped.dt == control_dt
    assert e.unwrapped.metadata["render_fps"] == pytest.approx(1.0 / control_dt)
    assert type(e.unwrapped).metadata["render_fps"] == 100  # the class default is left alone
    e.close()


def test_docstring_arguments_match_the_signature():
    """The Arguments section gives each constructor default as the signature does (reacher's 0.1/1 lesson)."""
    doc = ArmTossEnv.__doc__
    section = doc.split("## Arguments", 1)[1].split("##", 1)[0]
    parameters = inspect.signature(ArmTossEnv.__init__).parameters
    for name, param in parameters.items():
        if name == "self":
            continue
        if name in ("width", "height"):
            assert f"({parameters['width'].default}, {parameters['height'].default})" in section
            continue
        assert f"``{name}`` ({param.default!r}" in section, name
