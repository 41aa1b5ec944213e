"""Models, the toss task, the rollout engine and the Gymnasium environments of predkin.

Importing this package registers ``predkin/Arm28Toss-v0`` and ``predkin/Arm26Toss-v0`` with
Gymnasium, and the same environments as ``Arm28Toss-v0`` and ``Arm26Toss-v0``. Gymnasium 1.x
loads no plugins, so a process that has not imported ``envs`` names the module in the id:
``gymnasium.make("envs:predkin/Arm28Toss-v0")`` (SB3's ``SubprocVecEnv`` workers too).
``max_episode_steps`` is the default task's number of decisions (2 s at 10 ms); the episode ends
by itself at T with ``terminated=True``, and a task with more decisions needs
``gymnasium.make(..., max_episode_steps=N)`` (``envs.toss_env``, Registration).
``gymnasium.make_vec(id, num_envs=N)`` gives ``envs.vector.ArmTossVector``, N arms stepped in
one native call (``vectorization_mode="sync"`` or ``"async"`` gives Gymnasium's own vectors).

Importing it also limits NumPy's and SciPy's BLAS to one thread in this process: a multithreaded
BLAS sums in an order that depends on its thread count (a Ray task's is its CPUs), and a
nonconvex solve (SLSQP, say) then ends in another optimum; predkin's parallelism is MuJoCo's
thread pools and ``envs.fanout``'s units.
"""
import os

import scipy.linalg  # noqa: F401 - loads SciPy's BLAS, so that the limit below reaches it
from threadpoolctl import threadpool_limits

# MuJoCo picks its OpenGL backend when it is first imported; without a display, render headless.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

from gymnasium.envs.registration import register  # noqa: E402

threadpool_limits(1, user_api="blas")

EPISODE_STEPS = 200
"""Decisions of the default toss (``TossTask``: 2 s at ``control_dt`` 10 ms)."""

ENV_IDS = {"arm28": "Arm28Toss-v0", "arm26": "Arm26Toss-v0"}
"""Model -> its environment's id; each is registered as ``predkin/<id>`` too."""

for _model, _id in ENV_IDS.items():
    for _registered in (f"predkin/{_id}", _id):
        register(id=_registered, entry_point="envs.toss_env:ArmTossEnv", kwargs={"model": _model},
                 max_episode_steps=EPISODE_STEPS, vector_entry_point="envs.vector:ArmTossVector")
