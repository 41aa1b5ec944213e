"""The trained policies that ship with predkin: bundling a train run, loading by name, the quick comparison's default."""
import json
import shutil

import pytest

pytest.importorskip("stable_baselines3")

from agents import compare, shipped  # noqa: E402
from agents import evaluate as ev  # noqa: E402
from envs import ENV_IDS  # noqa: E402
from envs.task import TossTask  # noqa: E402
from helpers import small_run  # noqa: E402


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A small PPO run bundled into a shipped-policies folder of its own."""
    tmp = tmp_path_factory.mktemp("shipped")
    run, result = small_run(tmp, "ppo", 1024)
    root = tmp / "trained"
    shipped.bundle(run, root / "ppo-arm28", command="predkin train --algo ppo --seed 1", commit="0" * 7,
                   note="a test bundle")
    return root, run, result


@pytest.fixture
def in_package(trained, monkeypatch):
    root, run, result = trained
    monkeypatch.setattr(shipped, "TRAINED", root)
    return root / "ppo-arm28", run, result


def test_a_bundle_holds_the_snapshot_and_its_provenance(trained):
    root, run, result = trained
    folder = root / "ppo-arm28"
    assert sorted(p.name for p in folder.iterdir()) == sorted(shipped.FILES + ("provenance.json",))
    record = shipped.provenance(folder)
    assert record["algo"] == "ppo" and record["model"] == "arm28" and record["env_id"] == ENV_IDS["arm28"]
    assert record["command"] == "predkin train --algo ppo --seed 1" and record["seed"] == 1
    assert record["trained_timesteps"] == result.extra["timesteps"] and record["objective_mps"] == result.objective_mps


def test_a_shipped_policy_evaluates_by_name_as_its_run_does(in_package, tmp_path):
    folder, run, result = in_package
    assert shipped.available() == {"ppo-arm28": folder}
    assert ev.controller_path("ppo-arm28") == folder
    by_name = ev.evaluate("ppo-arm28", out=tmp_path / "eval")
    assert by_name.objective_mps == result.objective_mps and by_name.constraints == result.constraints
    assert by_name.n_rollouts == result.n_rollouts
    # Its default output goes under runs/, never into the package's folder.
    assert ev.default_out(folder) == ev.Path("runs") / "ppo-arm28_evaluate"


def test_an_unknown_name_lists_the_shipped_policies(in_package):
    with pytest.raises(FileNotFoundError, match="ppo-arm28"):
        ev.controller_path("sac-arm99")


def test_bundling_refuses_an_unfinished_run(trained, tmp_path):
    _, run, _ = trained
    partial = tmp_path / "partial"
    shutil.copytree(run, partial)
    (partial / "model.json").unlink()
    with pytest.raises(ValueError, match="model.json"):
        shipped.bundle(partial, tmp_path / "out", "cmd", "abc")
    status = json.loads((run / "status.json").read_text())
    shutil.copy2(run / "model.json", partial / "model.json")
    (partial / "status.json").write_text(json.dumps({**status, "status": "interrupted"}))
    with pytest.raises(ValueError, match="interrupted"):
        shipped.bundle(partial, tmp_path / "out", "cmd", "abc")


def test_the_quick_comparison_evaluates_the_shipped_policy(in_package, tmp_path):
    folder, _, _ = in_package
    # The test run trained on the nominal toss: the shipped policy serves a comparison of that task only.
    nominal = TossTask(model="arm28")
    assert compare.trained_task(folder) == nominal
    quick = compare.CompareOptions(out=str(tmp_path / "a"), quick=True, methods=("ppo",), task=nominal)
    assert quick.learned_runs == {"ppo": folder}
    assert "the shipped agents/trained/ppo-arm28" in compare.learned_budgets(quick)[0]
    retrain = compare.CompareOptions(out=str(tmp_path / "b"), quick=True, methods=("ppo",), task=nominal,
                                     retrain=True)
    assert retrain.learned_runs == {}
    other_task = compare.CompareOptions(out=str(tmp_path / "c"), quick=True, methods=("ppo",),
                                        task=TossTask(model="arm28", model_error=0.01))
    assert other_task.learned_runs == {}
    full = compare.CompareOptions(out=str(tmp_path / "d"), methods=("ppo",), task=nominal)
    assert full.learned_runs == {}


@pytest.mark.parametrize("name", sorted(shipped.available()))
def test_each_shipped_policy_replays_to_its_record(name, tmp_path):
    """The policies in agents/trained/ load with this predkin and reach the objective they shipped with."""
    folder = shipped.resolve(name)
    record = shipped.provenance(folder)
    assert record["env_id"] in ENV_IDS.values() and record["command"].startswith("predkin train")
    assert len(record["commit"]) >= 7 and record["trained_timesteps"] >= record["snapshot_timesteps"]
    assert sum(p.stat().st_size for p in folder.iterdir()) < 5_000_000
    result = ev.evaluate(name, out=tmp_path / name)
    assert result.objective_mps == record["objective_mps"] and result.feasible == record["feasible"]
