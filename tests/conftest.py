import atexit
import os
import shutil
import tempfile

# Headless rendering; must be set before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")
# The tests' caches are their own, never the user's (envs.records.user_cache), and go with the run.
os.environ["PREDKIN_CACHE"] = tempfile.mkdtemp(prefix="predkin-test-cache-")
atexit.register(shutil.rmtree, os.environ["PREDKIN_CACHE"], True)

import pytest  # noqa: E402

from envs.task import TossTask  # noqa: E402


@pytest.fixture(scope="session")
def arm28():
    return TossTask().compile()


@pytest.fixture(scope="session")
def arm26():
    return TossTask(model="arm26").compile()


@pytest.fixture(scope="session")
def engine28(arm28):
    from envs.rollout import RolloutEngine

    engine = RolloutEngine(arm28)
    yield engine
    engine.close()
