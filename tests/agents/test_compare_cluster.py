"""``predkin compare`` on a two-node local Ray cluster (``ray.cluster_utils.Cluster``, one CPU a
node): the runs land on both nodes, each writes its folder in the shared ``out``, and the table
is the serial one. Its own module: a process holds one Ray connection, and test_compare's is a
one-node instance."""
from __future__ import annotations

from agents.compare import Budget, CompareOptions, compare
from envs.fanout import RayExecutor
from envs.task import TossTask

SHORT = TossTask(duration=0.2)
TWO_SEEDS = Budget(seeds=2, max_rollouts=150, timesteps={})


def test_the_runs_of_a_comparison_land_on_both_nodes(two_nodes, tmp_path):
    options = dict(methods=("cmaes",), task=SHORT, cache=None, budget_override=TWO_SEEDS, render=False)
    serial = compare(CompareOptions(out=str(tmp_path / "serial"), **options))
    with RayExecutor() as executor:
        clustered = compare(CompareOptions(out=str(tmp_path / "cluster"), executor=executor, **options))
    assert {unit["node"] for unit in clustered["units"].values()} == two_nodes and len(two_nodes) == 2
    assert (tmp_path / "cluster" / "table.csv").read_bytes() == (tmp_path / "serial" / "table.csv").read_bytes()
    assert all((tmp_path / "cluster" / "cmaes" / f"seed{k}" / "result.json").exists() for k in (0, 1))
    assert serial["executor"] == "serial" and clustered["executor"] == "ray"
