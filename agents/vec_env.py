"""Stable-Baselines3's ``VecEnv`` over predkin's vector environment (``envs.vector``): the N arms
of an ``ArmTossVector`` or ``HoldActionVector`` as SB3's N environments, stepped together.

    venv = VecMonitor(learnable_vec_env(64, dense_reward=True, penalty_weight=50.0))
    PPO("MlpPolicy", VecNormalize(venv, gamma=1.0), gamma=1.0).learn(100_000)

:class:`TossVecEnv` keeps SB3's conventions, as its ``DummyVecEnv`` gives them for the same
single environments: an ended episode resets in the same step (the vector runs in Gymnasium's
``SAME_STEP`` autoreset mode); ``dones`` is terminated or truncated; the ended arm's info is its
last step's, with its last observation (``terminal_observation``) and ``TimeLimit.truncated``
(truncated and not terminated), every other info ``{"TimeLimit.truncated": False}``; rewards are
float32; ``seed(s)`` seeds the next reset, arm i with s + i. Episode statistics come from SB3's
``VecMonitor`` on top, which plays ``Monitor``'s part.
"""
from __future__ import annotations

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from envs.vector import ArmTossVector, make_learnable_vector


class TossVecEnv(VecEnv):
    """SB3's ``VecEnv`` API over ``vector`` (an ``ArmTossVector`` in ``SAME_STEP`` autoreset mode).

    ``get_attr`` reads an attribute of the vector, which its arms share (``task``, ``dt``,
    ``hold``); ``set_attr`` and ``env_method`` have no per-arm environment to act on and raise.
    """

    def __init__(self, vector: ArmTossVector):
        if not isinstance(vector, ArmTossVector):
            raise ValueError(f"TossVecEnv needs an envs.vector.ArmTossVector, got {type(vector).__name__}")
        if vector.metadata["autoreset_mode"] != AutoresetMode.SAME_STEP:
            raise ValueError("TossVecEnv needs a vector in SAME_STEP autoreset mode (SB3 resets an episode in "
                             f"the step that ends it), got {vector.metadata['autoreset_mode']}")
        self.vector = vector
        self._actions: np.ndarray | None = None
        super().__init__(vector.num_envs, vector.single_observation_space, vector.single_action_space)

    def reset(self):
        if any(self._options):
            raise ValueError("TossVecEnv: the toss environments take no reset options")
        obs, _ = self.vector.reset(seed=self._seeds)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        obs, rewards, terminated, truncated, per_arm = self.vector.step_each(self._actions)
        self._actions = None
        dones = terminated | truncated
        infos = []
        for i, info in enumerate(per_arm):
            if dones[i]:
                info = {**info["final_info"], "terminal_observation": info["final_obs"]}
            infos.append({**info, "TimeLimit.truncated": bool(truncated[i] and not terminated[i])})
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        self.vector.close()

    def get_attr(self, attr_name: str, indices=None) -> list:
        value = getattr(self.vector, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        raise NotImplementedError(f"set_attr({attr_name!r}): the arms of a TossVecEnv share one set of options; "
                                  "make a new vector to change them")

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        raise NotImplementedError(f"env_method({method_name!r}): a TossVecEnv has no per-arm environment objects")

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


def learnable_vec_env(num_envs: int, env_id: str = "predkin/Arm28Toss-v0", action_repeat: int = 5,
                      action_centre: str = "static", **kwargs) -> TossVecEnv:
    """``num_envs`` copies of ``envs.wrappers.make_learnable(env_id, action_repeat, action_centre,
    **env_kwargs)`` as one SB3 ``VecEnv`` (``kwargs``: those of ``make_learnable_vector``)."""
    return TossVecEnv(make_learnable_vector(num_envs, env_id, action_repeat, action_centre,
                                            autoreset_mode=AutoresetMode.SAME_STEP, **kwargs))
