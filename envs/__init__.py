"""Models, the toss task, the rollout engine and the Gymnasium environments of predkin.

Importing this package registers ``Arm28Toss-v0`` and ``Arm26Toss-v0`` with Gymnasium. No
``max_episode_steps`` is registered: the episode ends by itself at T with ``terminated=True``.
"""
import os

# MuJoCo picks its OpenGL backend when it is first imported; without a display, render headless.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

from gymnasium.envs.registration import register  # noqa: E402

register(id="Arm28Toss-v0", entry_point="envs.toss_env:ArmTossEnv", kwargs={"model": "arm28"})
register(id="Arm26Toss-v0", entry_point="envs.toss_env:ArmTossEnv", kwargs={"model": "arm26"})
