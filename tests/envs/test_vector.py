"""The vector environment: N arms in one native call give, to the last bit, what N single
environments give in Gymnasium's SyncVectorEnv (SB3's adapter: tests/agents/test_vec_env.py)."""
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import envs  # noqa: F401 - registers the environments
from envs.task import TossTask
from envs.vector import ArmTossVector, HoldActionVector, make_learnable_vector
from envs.wrappers import make_learnable
from helpers import assert_same  # tests/helpers.py

N = 3
SHORT = TossTask(duration=0.1, model_error=0.01)
"""10 control intervals on the model-error set: a triceps burst reaches the elbow's stop by the
fifth, where the constraint solver's warm start counts."""


def actions(rng, steps, low, high):
    """Random actions, with triceps bursts on arm 0 so that its elbow meets its stop."""
    a = rng.uniform(low, high, (steps, N, 8))
    a[:, 0, :3] = high
    return a


def run_both(reference, vector, steps, low, high, seed=5, corrupt_at=None):
    """Reset both with ``seed``, step both with the same actions; every output must be the same.
    ``corrupt_at``: the step before which arm 1's velocities become NaN in both (a failure)."""
    first = reference.reset(seed=seed), vector.reset(seed=seed)
    assert_same(*first, "reset")
    ended = 0
    for t, a in enumerate(actions(np.random.default_rng(seed), steps, low, high)):
        if t == corrupt_at:
            reference.envs[1].unwrapped.data.qvel[:] = np.nan
            vector._batch.state[1, vector._row["qvel"]] = np.nan
        out = reference.step(a), vector.step(a)
        assert_same(*out, f"step {t}")
        ended += int(np.sum(out[0][2] | out[0][3]))
    return ended


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
@pytest.mark.parametrize("options", [dict(dense_reward=True, reset_noise_scale=0.02), dict(max_episode_steps=4)],
                         ids=["dense-noise", "time-limit"])
def test_the_vector_steps_as_single_envs_do(mode, options):
    kwargs = dict(task=SHORT, **options)
    reference = gym.make_vec("Arm28Toss-v0", N, vectorization_mode="sync", vector_kwargs={"autoreset_mode": mode},
                             **kwargs)
    vector = gym.make_vec("Arm28Toss-v0", N, autoreset_mode=mode, **kwargs)
    assert isinstance(vector, ArmTossVector) and vector.metadata["autoreset_mode"] == mode
    ended = run_both(reference, vector, 23, -0.2, 1.2)
    assert ended >= 2 * N  # across episode boundaries
    assert vector.max_episode_steps == options.get("max_episode_steps", envs.EPISODE_STEPS)


def test_the_joint_stop_is_reached_in_the_short_task():
    """What makes the tests above exact where it is hard: an active stop (a constraint row)."""
    env = gym.make("Arm28Toss-v0", task=SHORT)
    env.reset(seed=0)
    reached = []
    for _ in range(SHORT.compile().n_controls):
        env.step(np.r_[np.ones(3), np.zeros(5)])
        reached.append(env.unwrapped.data.nefc > 0)
    assert any(reached)


def test_a_failing_arm_ends_as_the_single_env_ends():
    reference = gym.make_vec("Arm28Toss-v0", N, vectorization_mode="sync", task=SHORT, dense_reward=True)
    vector = gym.make_vec("Arm28Toss-v0", N, task=SHORT, dense_reward=True)
    run_both(reference, vector, 6, 0.0, 1.0, corrupt_at=3)


@pytest.mark.parametrize("options", [dict(dense_reward=True, penalty_weight=50.0), dict(max_episode_steps=7)],
                         ids=["whole-decisions", "limit-inside-a-decision"])
def test_the_learnable_vector_steps_as_make_learnable_does(options):
    kwargs = dict(task=SHORT, **options)
    reference = gym.vector.SyncVectorEnv([lambda: make_learnable("predkin/Arm28Toss-v0", 5, "static", **kwargs)] * N)
    vector = make_learnable_vector(N, "predkin/Arm28Toss-v0", 5, "static", **kwargs)
    assert isinstance(vector, HoldActionVector) and vector.dt == 0.05
    assert run_both(reference, vector, 7, -1.2, 1.2) >= 2 * N


def test_a_failure_inside_a_decision_ends_as_make_learnable_does():
    reference = gym.vector.SyncVectorEnv([lambda: make_learnable(task=SHORT, dense_reward=True)] * N)
    vector = make_learnable_vector(N, task=SHORT, dense_reward=True)
    run_both(reference, vector, 4, -1.0, 1.0, corrupt_at=1)


@pytest.fixture(scope="module")
def vector():
    v = ArmTossVector(2, task=SHORT)
    yield v
    v.close()


@pytest.mark.parametrize("action, message", [
    (np.zeros((2, 7)), r"actions must have shape \(2, 8\), got \(2, 7\)"),
    (np.zeros(8), r"actions must have shape \(2, 8\), got \(8,\)"),
    (np.array([[np.nan] * 8, [0.1] * 8]), r"actions\[0\] contains NaN or inf"),
    (np.array([[0.1] * 8, [np.inf] * 8]), r"actions\[1\] contains NaN or inf"),
    (np.zeros((2, 8), dtype=complex), "actions must be real numbers"),
    (np.zeros((2, 8), dtype=bool), "actions must be real numbers"),
])
def test_bad_actions_raise(vector, action, message):
    vector.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        vector.step(action)


def test_out_of_range_actions_are_clipped(vector):
    action = np.array([[3.0, -2.0, 0.5, 1.0, 0.0, 1.5, -0.1, 0.7]] * 2)
    vector.reset(seed=0)
    a = vector.step(action)
    vector.reset(seed=0)
    b = vector.step(np.clip(action, 0.0, 1.0))
    assert_same(a, b)


def test_stepping_before_reset_or_an_ended_arm_without_autoreset_raises():
    v = ArmTossVector(2, task=TossTask(duration=0.02), autoreset_mode="Disabled")
    with pytest.raises(RuntimeError, match=r"step\(\) called before reset\(\)"):
        v.step(np.zeros((2, 8)))
    v.reset(seed=0)
    v.step(np.zeros((2, 8)))
    _, _, terminated, _, _ = v.step(np.zeros((2, 8)))
    assert terminated.all()
    with pytest.raises(RuntimeError, match=r"episodes of arms \[0, 1\] ended"):
        v.step(np.zeros((2, 8)))
    obs, _ = v.reset(options={"reset_mask": np.array([True, False])})
    with pytest.raises(RuntimeError, match=r"episodes of arms \[1\] ended"):
        v.step(np.zeros((2, 8)))


@pytest.mark.parametrize("kwargs, message", [
    (dict(num_envs=0), "num_envs must be a whole number >= 1"),
    (dict(num_envs=2, nthread=0), "nthread must be a whole number >= 1"),
    (dict(num_envs=2, max_episode_steps=2.5), "max_episode_steps must be a whole number"),
    (dict(num_envs=2, autoreset_mode="later"), "autoreset_mode must be one of"),
    (dict(num_envs=2, render_mode="rgb_array"), "does not render"),
    (dict(num_envs=2, penalty_weight=-1.0), "penalty_weight must be finite and >= 0"),
])
def test_bad_options_raise(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ArmTossVector(**kwargs)


def test_bad_seeds_and_reset_masks_raise(vector):
    with pytest.raises(ValueError, match=r"one per arm \(2\), got 3"):
        vector.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="seed must be None, an int or a list"):
        vector.reset(seed="0")
    with pytest.raises(ValueError, match="resets no arm"):
        vector.reset(options={"reset_mask": np.zeros(2, dtype=bool)})
    with pytest.raises(ValueError, match="must be a bool array of shape"):
        vector.reset(options={"reset_mask": [True, True]})


def test_make_learnable_vector_names_a_bad_option():
    with pytest.raises(ValueError, match="env_kwargs for predkin/Arm28Toss-v0: .*colour"):
        make_learnable_vector(2, colour="red")
    with pytest.raises(ValueError, match="action_repeat must divide"):
        make_learnable_vector(2, action_repeat=7)
