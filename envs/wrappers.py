"""The learnable setup of the toss: the environment the project's PPO and SAC solve, for any RL
library.

    env = make_learnable("predkin/Arm28Toss-v0", action_repeat=5, action_centre="static",
                         dense_reward=True, penalty_weight=50.0)

is ``HoldAction(gymnasium.make("predkin/Arm28Toss-v0", dense_reward=True, penalty_weight=50.0),
5, "static")``: the settings of ``agents/configs/ppo.yaml`` (SB3's ``VecNormalize`` goes on top
there); ``envs.vector.make_learnable_vector(64, ...)`` is 64 of them stepped together. It
makes the toss learnable without changing it:

- ``HoldAction`` holds each decision for k control intervals (k = 5: 50 ms, 40 decisions per
  episode). The policy is still a 10-ms excitation series of the same task: the 200 excitations
  it applied (``info["excitations"]`` at the end) replay through the rollout engine.
- Actions in [-1, 1] map to excitations piecewise linearly, -1 -> 0, 0 -> the static activations
  that hold the start pose, 1 -> 1 (``action_centre="static"``; ``"mid"`` is (a + 1) / 2). The
  start pose is a fine balance: 0.01 more excitation on every muscle throws the elbow into its stop.
- The environment's dense reward (potential-based: the return of every trajectory equals the
  sparse ``objective - penalty_weight * violation``) with gamma = 1 leaves the optimum where it is.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np

ACTION_CENTRES = ("static", "mid")


class HoldAction(gym.Wrapper):
    """Holds each action for ``k`` control intervals; actions in [-1, 1] become excitations in [0, 1].

    The map is linear on each side of 0: -1 -> 0, 0 -> ``centre``, 1 -> 1 (``centre`` 0.5 makes it
    (a + 1) / 2; the static activations make a fresh policy hold the start pose). The wrapped env
    still steps every ``control_dt``; rewards of the k steps are summed (gamma = 1 within a
    decision). At the episode's end ``info['excitations']`` holds the (n_controls, n) excitations
    applied, padded with the last one if a numerical failure ended it early (the engine fails the
    same way when they are replayed).
    """

    def __init__(self, env: gym.Env, k: int, centre: str = "static"):
        super().__init__(env)
        task = env.unwrapped.task
        self.n_controls = task.n_controls
        if k < 1 or self.n_controls % k:
            raise ValueError(f"action_repeat must divide the episode's {self.n_controls} control intervals, got {k}")
        if centre not in ACTION_CENTRES:
            raise ValueError(f"action centre must be one of {ACTION_CENTRES}, got {centre!r}")
        self.k = k
        self.centre = task.initial_activation.copy() if centre == "static" else np.full(task.n_muscles, 0.5)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(task.n_muscles,), dtype=np.float32)
        self._applied: list[np.ndarray] = []

    def excitation(self, action) -> np.ndarray:
        a, c = np.clip(np.asarray(action, dtype=float), -1.0, 1.0), self.centre
        return np.where(a >= 0.0, c + a * (1.0 - c), c * (1.0 + a))

    def reset(self, **kwargs):
        self._applied = []
        return self.env.reset(**kwargs)

    def step(self, action):
        excitation = self.excitation(action)
        total = 0.0
        for _ in range(self.k):
            obs, reward, terminated, truncated, info = self.env.step(excitation)
            self._applied.append(excitation)
            total += reward
            if terminated or truncated:
                series = np.array(self._applied)
                pad = np.repeat(series[-1:], self.n_controls - len(series), axis=0)
                info = {**info, "excitations": np.vstack([series, pad])}
                break
        return obs, total, terminated, truncated, info


def make_learnable(env_id: str = "predkin/Arm28Toss-v0", action_repeat: int = 5, action_centre: str = "static",
                   **env_kwargs) -> HoldAction:
    """``HoldAction(gymnasium.make(env_id, **env_kwargs), action_repeat, action_centre)``; an env
    option of the wrong kind is a ValueError naming the environment."""
    import envs  # noqa: F401  (registers the toss environments, also inside subprocesses)

    try:
        env = gym.make(env_id, **env_kwargs)
    except TypeError as err:
        raise ValueError(f"env_kwargs for {env_id}: {err}") from None
    return HoldAction(env, action_repeat, action_centre)

