"""``predkin bench --suite baselines`` (``agents.bench_baselines``): fractions of reference (b)
read from run histories, the goals, and the benchmark on a short toss with tiny budgets."""
from __future__ import annotations

import json

import numpy as np
import pytest

from agents.bench_baselines import GOALS, bench_baselines, fraction_at, goals, method_fractions
from agents.cli import main as predkin
from agents.compare import Budget
from envs.task import TossTask

from helpers import SHORT_REFERENCE  # tests/helpers.py

NAN = float("nan")
# rows (rollouts, best feasible so far, best of any kind), as the shooting methods write them
LATE = np.array([[100, NAN, 1.0], [1_000, 4.0, 4.0], [5_000, 9.0, 9.5], [10_000, 9.6, 9.6]])
NEVER = np.array([[100, NAN, 3.0], [10_000, NAN, 12.0]])


def test_fraction_at_reads_the_best_feasible_toss_by_a_count():
    assert fraction_at(LATE, 500, 10.0) == 0.0  # nothing feasible yet
    assert fraction_at(LATE, 1_000, 10.0) == pytest.approx(0.4)
    assert fraction_at(LATE, 4_999, 10.0) == pytest.approx(0.4)
    assert fraction_at(LATE, 10_000, 10.0) == pytest.approx(0.96)
    assert fraction_at(NEVER, 10_000, 10.0) == 0.0  # infeasible tosses reach nothing, however fast


def test_median_over_seeds_and_the_goals():
    fractions = {"cmaes": method_fractions({0: LATE, 1: NEVER, 2: LATE}, 10.0, (5_000, 10_000)),
                 "pso-20": method_fractions({0: LATE, 1: NEVER, 2: NEVER}, 10.0, (5_000, 10_000)),
                 "cmaes+ipopt": method_fractions({0: LATE}, 10.0, (5_000, 10_000))}
    assert fractions["cmaes"]["per_seed"][10_000] == pytest.approx([0.96, 0.0, 0.96])
    assert fractions["cmaes"]["median"][10_000] == pytest.approx(0.96)
    assert fractions["pso-20"]["median"][10_000] == 0.0 and fractions["pso-20"]["max"][10_000] == pytest.approx(0.96)
    judged = goals(fractions)
    assert judged["black-box"]["method"] == "cmaes" and judged["black-box"]["met"]  # 0.96 >= 0.95
    assert judged["cmaes+ipopt"]["median_fraction"] == pytest.approx(0.9)  # by 5,000 rollouts
    assert not judged["cmaes+ipopt"]["met"] and judged["cmaes+ipopt"]["shortfall"] == pytest.approx(0.09)
    assert "cmaes+ipopt" not in goals({"cmaes": fractions["cmaes"]})  # a goal whose method did not run


def test_benchmark_on_a_short_toss(tmp_path):
    """Each run's fraction at its budget is its record's feasible objective over (b); a method
    runs its own rollouts; a resumed benchmark reuses every run and gives the same figures. Its
    reference (b) goes to the suite's cache (tests/conftest.py), where test_compare finds it."""
    budget = Budget(seeds=2, max_rollouts=150, timesteps={}, method_rollouts={"pso-20": 100},
                    reference=SHORT_REFERENCE)
    out = tmp_path / "bench"
    kwargs = {"methods": ("cmaes", "pso-20"), "seeds": (0, 1), "task": TossTask(duration=0.2), "budget": budget}
    bench = bench_baselines(out, **kwargs)
    summary = json.loads((out / "summary.json").read_text())
    reference = bench["reference_spline_mps"]
    assert reference == summary["reference_spline_mps"] > 0
    for run in (r for r in summary["runs"] if r["method"] != "reference-spline"):
        assert run["n_rollouts"] <= (100 if run["method"] == "pso-20" else 150)
        reached = bench["fractions"][run["method"]]["per_seed"][150][run["seed"]]
        assert reached == pytest.approx(run["objective_mps"] / reference if run["feasible"] else 0.0)
    assert bench["checkpoints"] == [100, 150, *sorted(g["rollouts"] for g in GOALS.values())]
    assert set(bench["goals"]) == {"black-box"} and (out / "anytime.png").exists()
    again = bench_baselines(out, resume=True, **kwargs)
    assert again["fractions"] == bench["fractions"] and again["reference_spline_mps"] == reference


def test_bad_input_is_refused(tmp_path, capsys):
    assert predkin(["bench", "--suite", "baselines", "--methods", "bogus", "--out", str(tmp_path / "b")]) == 2
    assert "unknown or no shooting methods ['bogus']" in capsys.readouterr().err
    assert predkin(["bench", "--suite", "rl", "--resume", "--out", str(tmp_path / "r")]) == 2
    assert "--resume is for --suite baselines only" in capsys.readouterr().err
