"""``predkin train --seeds`` (``agents.train_seeds``): one run folder per seed, the table assembled
from them, the same table on Ray, a failed seed retried on resume, and bad input."""
from __future__ import annotations

import json

import pytest

from agents.cli import main as predkin
from agents.train import TrainOptions
from agents.train_seeds import train_seeds
from envs.records import run_status
from envs.tables import check_seeds

from helpers import SMALL_CONFIGS, write_config  # tests/helpers.py

pytest.importorskip("stable_baselines3")


def _options(tmp_path, out, **changes) -> TrainOptions:
    config = write_config(tmp_path / "ppo.yaml", SMALL_CONFIGS["ppo"])
    return TrainOptions(**{"algo": "ppo", "timesteps": 512, "out": str(out), "config": config,
                           "progress_bar": False, **changes})


@pytest.fixture(scope="module")
def two_seeds(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("seeds")
    return tmp, train_seeds(_options(tmp, tmp / "out"), (0, 1))


def test_each_seed_is_a_training_run_and_the_table_is_read_from_them(two_seeds):
    tmp, summary = two_seeds
    out = tmp / "out"
    assert summary["failed"] == {} and [row["seed"] for row in summary["rows"]] == [0, 1]
    for row in summary["rows"]:
        record = json.loads((out / f"seed{row['seed']}" / "result.json").read_text())
        assert record["seed"] == row["seed"] and record["objective_mps"] == row["objective_mps"]
        assert row["timesteps"] == 512 and run_status(out / f"seed{row['seed']}")["status"] == "complete"
    assert summary["rows"][0]["objective_mps"] != summary["rows"][1]["objective_mps"]  # two seeds, two runs
    objectives = sorted(row["objective_mps"] for row in summary["rows"])
    assert summary["statistics"]["objective_min_mps"] == objectives[0]
    assert summary["statistics"]["objective_max_mps"] == objectives[1]
    header = (out / "table.csv").read_text().splitlines()[0]
    assert header == "seed,objective_mps,feasible,episodes,timesteps,best_at_timesteps"
    assert "| 1 |" in (out / "table.md").read_text() and "Median" in (out / "table.md").read_text()
    assert (out / "learning_curves.png").stat().st_size > 10_000
    assert run_status(out)["status"] == "complete"


def test_on_ray_the_seeds_give_the_same_table(two_seeds, local_ray, tmp_path):
    tmp, _ = two_seeds
    summary = train_seeds(_options(tmp_path, tmp_path / "out"), (0, 1), executor=local_ray)
    assert (tmp_path / "out" / "table.csv").read_bytes() == (tmp / "out" / "table.csv").read_bytes()
    assert summary["executor"] == "ray" and all(unit["node"] for unit in summary["units"].values())


def test_a_failed_seed_is_listed_and_trained_on_resume(two_seeds, tmp_path, monkeypatch):
    import agents.train

    tmp, _ = two_seeds
    train = agents.train.train

    def crash_seed_1(options):
        if options.seed == 1:
            raise RuntimeError("simulated crash")
        return train(options)

    monkeypatch.setattr("agents.train.train", crash_seed_1)
    first = train_seeds(_options(tmp_path, tmp_path / "out"), (0, 1))
    assert first["failed"] == {"seed 1": "RuntimeError: simulated crash"} and len(first["rows"]) == 1
    assert "- seed 1: RuntimeError: simulated crash" in (tmp_path / "out" / "table.md").read_text()
    monkeypatch.undo()
    lines = []
    again = train_seeds(_options(tmp_path, tmp_path / "out", resume=True), (0, 1), log=lines.append)
    assert again["kept"] == [0] and list(again["units"]) == ["seed 1"] and again["failed"] == {}
    assert lines[0] == "seed 0: kept from the earlier run (512 decision steps)"
    assert (tmp_path / "out" / "table.csv").read_bytes() == (tmp / "out" / "table.csv").read_bytes()


def test_bad_seeds_and_options_are_clear_errors(tmp_path, capsys):
    for seeds in ((), (1, 1), (-1,), (True,)):
        with pytest.raises(ValueError, match="--seeds must be distinct non-negative integers"):
            check_seeds(seeds, "--seeds")
    out = str(tmp_path / "out")
    assert predkin(["train", "--algo", "ppo", "--seed", "1", "--seeds", "0,1", "--out", out]) == 2
    assert "give --seed or --seeds, not both" in capsys.readouterr().err
    assert predkin(["train", "--algo", "ppo", "--ray", "--out", out]) == 2
    assert "--ray and --ray-address run the seeds of --seeds" in capsys.readouterr().err
