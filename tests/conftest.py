import atexit
import os
import shutil
import sys
import tempfile

# Headless rendering; must be set before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")
# One SIMD path of NumPy on every machine: with its AVX-512 kernels (X86_V4) the last bits of some
# functions differ, and a nonconvex solve (the references' frozen objectives) may end in another
# local optimum. Set before NumPy is first imported; reference workers inherit it.
assert "numpy" not in sys.modules, "tests/conftest.py must run before NumPy is imported"
os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", "X86_V4 AVX512_ICL AVX512_SPR")
# The tests' caches are their own, never the user's (envs.records.user_cache), and go with the run.
os.environ["PREDKIN_CACHE"] = tempfile.mkdtemp(prefix="predkin-test-cache-")
atexit.register(shutil.rmtree, os.environ["PREDKIN_CACHE"], True)

import pytest  # noqa: E402

from envs.task import TossTask  # noqa: E402


@pytest.fixture(scope="module")
def local_ray():
    """An ``envs.fanout`` executor on a local Ray instance of two CPUs, stopped after the module's tests."""
    pytest.importorskip("ray")
    from envs.fanout import RayExecutor

    with RayExecutor(num_cpus=2) as executor:
        yield executor


@pytest.fixture(scope="module")
def two_nodes():
    """A local Ray cluster of two nodes of one CPU each, connected, stopped after the module's
    tests; -> their node ids."""
    ray = pytest.importorskip("ray")
    from ray.cluster_utils import Cluster

    cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
    try:
        cluster.wait_for_nodes()
        yield {node["NodeID"] for node in ray.nodes() if node["Alive"]}
    finally:
        ray.shutdown()
        cluster.shutdown()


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
