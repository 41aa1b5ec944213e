"""SB3's VecEnv over the vector environment (agents.vec_env): the same steps as SB3's DummyVecEnv
of the same single environments, and PPO learning on it."""
import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

from agents.vec_env import TossVecEnv, learnable_vec_env
from envs.task import TossTask
from envs.vector import ArmTossVector
from envs.wrappers import make_learnable
from helpers import assert_same  # tests/helpers.py

N = 3
SHORT = TossTask(duration=0.1, model_error=0.01)
"""10 control intervals on the model-error set: two learnable decisions an episode."""


def test_the_sb3_adapter_steps_as_dummy_vec_env_does():
    kwargs = dict(task=SHORT, dense_reward=True)
    reference = DummyVecEnv([lambda: make_learnable(**kwargs)] * N)
    adapter = learnable_vec_env(N, **kwargs)
    for venv in (reference, adapter):
        venv.seed(3)
    assert_same(reference.reset(), adapter.reset())
    dones = 0
    for t, a in enumerate(np.random.default_rng(3).uniform(-1, 1, (5, N, 8)).astype(np.float32)):
        out = reference.step(a), adapter.step(a)
        assert_same(*out, f"step {t}")
        dones += int(out[0][2].sum())
    assert dones == 2 * N
    assert adapter.get_attr("dt") == [0.05] * N and adapter.env_is_wrapped(object) == [False] * N


def test_sb3_ppo_learns_on_the_adapter():
    venv = VecMonitor(learnable_vec_env(4, task=SHORT, dense_reward=True))
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, gamma=1.0, seed=0,
                policy_kwargs={"net_arch": [16, 16]})
    model.learn(256)
    assert model.num_timesteps == 256 and len(model.ep_info_buffer) > 0
    venv.close()


def test_the_sb3_adapter_needs_same_step_autoreset():
    with pytest.raises(ValueError, match="SAME_STEP"):
        TossVecEnv(ArmTossVector(2, task=SHORT))
