"""``predkin compare`` (``agents.compare``): the table, the plots and the video on a short toss,
references against shooting methods, the same table on Ray, a failed run retried on resume, and
bad input.

A 0.2-s toss with 150-rollout budgets and a two-guess reference keeps it to seconds; the
learned methods are covered by test_rl (they train on the default toss only).
"""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest
from PIL import Image

from agents.cli import main as predkin
from agents.compare import Budget, CompareOptions, compare
from envs.records import run_status
from envs.task import TossTask

from helpers import SHORT_REFERENCE, read_run_result  # tests/helpers.py

SHORT = TossTask(duration=0.2)
TINY = Budget(seeds=2, max_rollouts=150, timesteps={}, reference=SHORT_REFERENCE)
METHODS = ("reference-spline", "cmaes", "pso-20", "slsqp")


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """(output folder, reference cache, summary) of the short comparison; the cache is the suite's
    (tests/conftest.py), which test_bench_baselines's short reference (b), the same, may fill first."""
    from envs.records import user_cache

    out, cache = tmp_path_factory.mktemp("compare"), user_cache("reference")
    options = CompareOptions(out=str(out), methods=METHODS, task=SHORT, cache=str(cache), budget_override=TINY)
    return out, cache, compare(options)


def test_table_has_every_method_and_its_seeds(compared):
    out, _, summary = compared
    with open(out / "table.csv") as f:
        rows = {r["method"]: r for r in csv.DictReader(f)}
    assert list(rows) == list(METHODS)
    assert [int(rows[m]["runs"]) for m in METHODS] == [1, 2, 2, 1]  # seeds for the stochastic ones only
    reference = summary["reference_spline_mps"]
    assert float(rows["reference-spline"]["fraction_of_spline_reference"]) == 1.0
    for method in METHODS[1:]:
        row = rows[method]
        assert float(row["objective_min_mps"]) <= float(row["objective_median_mps"]) <= float(row["objective_max_mps"])
        objectives = [r["objective_mps"] for r in summary["runs"] if r["method"] == method]
        assert np.isclose(float(row["objective_q1_mps"]), np.percentile(objectives, 25))
        assert np.isclose(float(row["objective_q3_mps"]), np.percentile(objectives, 75))
        assert np.isclose(float(row["fraction_of_spline_reference"]), float(row["objective_median_mps"]) / reference)
    table = (out / "table.md").read_text()
    assert all(f"| {m} |" in table for m in METHODS) and "T = 0.2 s" in table
    cmaes = rows["cmaes"]
    assert (f"| cmaes | 2 | {float(cmaes['objective_median_mps']):.3f} ({float(cmaes['objective_min_mps']):.3f} - "
            f"{float(cmaes['objective_max_mps']):.3f}) [{float(cmaes['objective_q1_mps']):.3f} - "
            f"{float(cmaes['objective_q3_mps']):.3f}] |") in table
    assert "learned:" not in table  # none in this comparison: no empty budget clause


def test_no_method_beats_the_spline_reference_in_its_own_space(compared):
    """Reference (b) optimizes the same 32 knots: a shooting method above it by more than the
    reference's tolerances would mean the reference is not an optimum (or the metrics differ)."""
    _, _, summary = compared
    reference = summary["reference_spline_mps"]
    for run in summary["runs"]:
        assert run["objective_mps"] is not None
        if run["feasible"]:
            assert run["objective_mps"] <= reference * 1.001, run["method"]


def test_every_run_replays_to_its_record(compared):
    """The table's numbers are the engine's: each run folder's controller replays to its result."""
    from agents.compare import load_run

    out, _, summary = compared
    for run in summary["runs"]:
        if run["method"].startswith("reference"):
            assert read_run_result(out / run["method"]).objective_mps == run["objective_mps"]
            continue
        folder = out / run["method"] / f"seed{run['seed'] or 0}"
        again = load_run(run["method"], folder)
        assert again.result.objective_mps == run["objective_mps"] == read_run_result(folder).objective_mps


def test_plots_and_video_are_written(compared):
    out, _, summary = compared
    for name in ("convergence.png", "joints.png", "excitations.png"):
        assert (out / name).stat().st_size > 10_000
    with Image.open(out / "toss.gif") as gif:
        # Three columns of 240-px tiles, two rows for four methods; one frame per 5 control steps.
        assert gif.size == (3 * 240, 2 * 240)
        assert gif.n_frames == len(range(0, 21, 5))
    assert json.loads((out / "summary.json").read_text())["files"]["video"].endswith("toss.gif")


def test_the_anytime_files_say_when_each_run_first_reached_each_target(compared):
    """anytime.csv: a row per run with a history (not the references) and target; a count is the
    first history row whose best feasible objective reached the target, an empty one means no row did."""
    from optim.result import read_history

    out, _, summary = compared
    reference = summary["reference_spline_mps"]
    with open(out / "anytime.csv") as f:
        rows = list(csv.DictReader(f))
    assert {(r["method"], r["seed"]) for r in rows} == {("cmaes", "0"), ("cmaes", "1"), ("pso-20", "0"),
                                                        ("pso-20", "1"), ("slsqp", "")}
    assert len(rows) == 5 * 5 and {r["unit"] for r in rows} == {"rollouts"}
    for row in rows:
        history = read_history(out / row["method"] / f"seed{row['seed'] or 0}" / "history.csv")
        reached = history[:, 1] >= float(row["target"]) * reference
        if row["rollouts_to_target"]:
            first = np.flatnonzero(reached)[0]
            assert float(row["rollouts_to_target"]) == history[first, 0]
        else:
            assert not reached.any()
    assert (out / "anytime.png").stat().st_size > 10_000
    files = json.loads((out / "summary.json").read_text())["files"]
    assert files["anytime"].endswith("anytime.png") and files["anytime_csv"].endswith("anytime.csv")
    assert "Anytime: anytime.png and anytime.csv" in (out / "table.md").read_text()


def _history_run(method, seed, rows):
    from agents.compare import MethodRun

    return MethodRun(method, seed, None, None, np.array(rows, dtype=float), None)


def test_a_run_reaches_the_targets_below_its_best_feasible_toss_only():
    """Reference 10 m/s: 9.0 feasible at 1,000 rollouts reaches 50, 80 and 90 % there (the infeasible
    9.8 before it does not count), 95 and 99 % never; a run never feasible reaches nothing."""
    from agents.anytime import reached_fraction, run_lengths

    ninety = _history_run("cmaes", 0, [(100, np.nan, 9.8), (500, 4.0, 9.8), (1000, 9.0, 9.8), (2000, 9.2, 9.8)])
    infeasible = _history_run("cmaes", 1, [(100, np.nan, 9.9), (2000, np.nan, 12.0)])
    reference = _history_run("reference-spline", None, [])
    lengths = run_lengths([reference, ninety, infeasible], 10.0)
    assert [(run.seed, run.first, run.spent) for run in lengths] == [(0, 100.0, 2000.0), (1, 100.0, 2000.0)]
    assert lengths[0].to_target == {0.5: 1000.0, 0.8: 1000.0, 0.9: 1000.0, 0.95: None, 0.99: None}
    assert set(lengths[1].to_target.values()) == {None}
    counts, fraction = reached_fraction(lengths)
    assert counts.tolist() == [1000.0] * 3 and fraction.tolist() == [0.1, 0.2, 0.3]  # of 10 (run, target) pairs


def test_learned_runs_count_episodes_in_the_csv(tmp_path):
    from agents.anytime import run_lengths, write_anytime_csv

    lengths = run_lengths([_history_run("ppo", 2, [(40, 9.85, 9.85)])], 10.0, learned=("ppo",))
    with open(write_anytime_csv(tmp_path / "anytime.csv", lengths)) as f:
        rows = list(csv.DictReader(f))
    assert [(r["target"], r["seed"], r["rollouts_to_target"], r["unit"]) for r in rows] == [
        ("0.5", "2", "40", "episodes"), ("0.8", "2", "40", "episodes"), ("0.9", "2", "40", "episodes"),
        ("0.95", "2", "40", "episodes"), ("0.99", "2", "", "episodes")]


@pytest.mark.parametrize("reference_mps", [None, 0.0, -1.5, float("nan")])
def test_without_a_positive_reference_there_are_no_run_lengths(reference_mps, tmp_path):
    """Fractions of no reference, or of a non-positive one, are refused; the comparison's files are
    then empty, the plot saying why."""
    from agents.anytime import run_lengths, write_anytime

    run = _history_run("cmaes", 0, [(100, 1.0, 1.0)])
    with pytest.raises(ValueError, match="positive number of m/s"):
        run_lengths([run], reference_mps)
    paths = write_anytime(tmp_path, [run], reference_mps, {}, "Anytime", missing_reference="reference (b) failed")
    assert (tmp_path / "anytime.csv").read_text().strip() == "method,target,seed,rollouts_to_target,unit"
    assert paths["anytime"].stat().st_size > 5_000


def test_the_full_budget_runs_five_seeds_and_three_of_the_learned_methods(tmp_path):
    """The quick budget keeps its one seed (its table stays as it was); given seeds apply to every stochastic method."""
    from agents.compare import seeds_clause

    full = CompareOptions(out=str(tmp_path), methods=("cmaes", "slsqp", "ppo"))
    assert full.seeds_of("cmaes") == (0, 1, 2, 3, 4) and full.seeds_of("ppo") == (0, 1, 2)
    assert full.seeds_of("slsqp") == (0,)
    assert seeds_clause(full) == "stochastic methods over 5 seed(s), ppo over 3 (their training is long)"
    quick = CompareOptions(out=str(tmp_path), methods=("cmaes", "ppo"), quick=True)
    assert quick.seeds_of("cmaes") == quick.seeds_of("ppo") == (0,)
    assert seeds_clause(quick) == "stochastic methods over 1 seed(s)"
    given = CompareOptions(out=str(tmp_path), methods=("cmaes", "ppo"), seeds=(0, 7))
    assert given.seeds_of("ppo") == given.seeds_of("cmaes") == (0, 7)


def test_a_comparison_folder_holds_one_comparison(compared, tmp_path):
    """The comparison's folder is a run folder: complete when done; another comparison (here another
    task) is refused without --overwrite."""
    out, cache, _ = compared
    assert run_status(out)["status"] == "complete"
    with pytest.raises(ValueError, match="holds another run"):
        compare(CompareOptions(out=str(out), methods=("cmaes",), task=TossTask(duration=0.3), cache=str(cache),
                               budget_override=TINY, render=False))
    assert run_status(out)["status"] == "complete" and (out / "summary.json").exists()


def test_resume_reuses_finished_runs(compared, capsys):
    out, cache, summary = compared
    again = compare(CompareOptions(out=str(out), methods=METHODS, task=SHORT, cache=str(cache),
                                   budget_override=TINY, resume=True, render=False))
    assert all(r["reused"] for r in again["runs"])
    assert [r["objective_mps"] for r in again["runs"]] == [r["objective_mps"] for r in summary["runs"]]


def test_on_ray_the_comparison_writes_the_same_table(compared, local_ray, tmp_path):
    """Each method and seed a Ray task (reference (b) from the cache: test_sweep solves one on Ray)."""
    out, cache, _ = compared
    summary = compare(CompareOptions(out=str(tmp_path), methods=METHODS, task=SHORT, cache=str(cache),
                                     budget_override=TINY, render=False, executor=local_ray))
    assert (tmp_path / "table.csv").read_bytes() == (out / "table.csv").read_bytes()
    assert summary["executor"] == "ray" and summary["failed"] == {}
    assert list(summary["units"]) == ["reference-spline", "cmaes seed 0", "cmaes seed 1", "pso-20 seed 0",
                                      "pso-20 seed 1", "slsqp"]
    assert all(unit["node"] and unit["error"] is None for unit in summary["units"].values())
    assert [run["reused"] for run in summary["runs"]] == [True] + [False] * 5  # (b) read from the cache


def test_a_serial_comparison_imports_no_ray(tmp_path):
    import subprocess
    import sys

    script = ("import sys; from agents.compare import Budget, CompareOptions, compare; from envs.task import TossTask; "
              "compare(CompareOptions(out=sys.argv[1], methods=('cmaes',), task=TossTask(duration=0.2), cache=None, "
              "budget_override=Budget(seeds=1, max_rollouts=40, timesteps={}), render=False)); "
              "assert 'ray' not in sys.modules, 'ray imported'")
    done = subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert json.loads((tmp_path / "summary.json").read_text())["executor"] == "serial"


def _crash(monkeypatch, method: str) -> None:
    """``optim.methods.run_method`` raises for ``method`` (its optimizer's name) until the monkeypatch is undone."""
    import optim.methods

    solve = optim.methods.run_method

    def crashing(name, *args, **kwargs):
        if name == method:
            raise RuntimeError("simulated optimizer crash")
        return solve(name, *args, **kwargs)

    monkeypatch.setattr("optim.methods.run_method", crashing)


def test_a_failed_run_is_listed_and_retried_on_resume(compared, tmp_path, monkeypatch):
    """A run that raises is left out of the table and listed below it; the others finish, and
    --resume runs only the failed ones, to the table of the comparison that did not fail."""
    out, cache, _ = compared
    _crash(monkeypatch, "pso")
    options = dict(out=str(tmp_path), methods=METHODS, task=SHORT, cache=str(cache), budget_override=TINY,
                   render=False)
    first = compare(CompareOptions(**options))
    crash = "RuntimeError: simulated optimizer crash"
    assert first["failed"] == {"pso-20 seed 0": crash, "pso-20 seed 1": crash}
    assert [row["method"] for row in first["table"]] == ["reference-spline", "cmaes", "slsqp"]
    assert f"- pso-20 seed 1: {crash}" in (tmp_path / "table.md").read_text()
    assert run_status(tmp_path)["status"] == "complete"
    monkeypatch.undo()
    again = compare(CompareOptions(**options, resume=True))
    # the reference read from the cache again, the failed runs run
    assert again["failed"] == {} and list(again["units"]) == ["reference-spline", "pso-20 seed 0", "pso-20 seed 1"]
    assert (tmp_path / "table.csv").read_bytes() == (out / "table.csv").read_bytes()
    assert [run["reused"] for run in again["runs"]] == [True, True, True, False, False, True]


def test_the_command_exits_with_1_when_a_run_failed(tmp_path, monkeypatch, capsys):
    _crash(monkeypatch, "slsqp")
    monkeypatch.setitem(__import__("agents.compare").compare.BUDGETS, "quick", TINY)
    argv = ["compare", "--quick", "--methods", "cmaes,slsqp", "--seeds", "0", "--model-error", "0", "--no-render",
            "--no-opensim", "--no-progress", "--out", str(tmp_path)]
    assert predkin(argv) == 1
    printed = capsys.readouterr().out
    assert "[compare] slsqp: unit failed: RuntimeError: simulated optimizer crash" in printed
    assert "| cmaes | 1 |" in printed and "- slsqp: RuntimeError" in printed


@pytest.mark.parametrize("argv, message", [
    (["--methods", "cmaes,gradient-descent"], "unknown or no methods"),
    (["--methods", "cmaes", "--unit-cpus", "2"], "--unit-cpus needs --ray or --ray-address"),
    (["--seeds", "1,1"], "seeds must be distinct non-negative integers"),
    (["--ppo", "no/such/run"], "not a finished `predkin train` folder"),
])
def test_bad_input_is_a_clear_error(argv, message, tmp_path, capsys):
    assert predkin(["compare", "--out", str(tmp_path), *argv]) == 2
    assert message in capsys.readouterr().err


def test_learned_methods_need_the_default_toss(tmp_path):
    with pytest.raises(ValueError, match="learned methods train on the default toss"):
        CompareOptions(out=str(tmp_path), methods=("cmaes", "ppo"), task=SHORT)
    # The model-error set is theirs too: they train on it, one variant per episode.
    CompareOptions(out=str(tmp_path), methods=("cmaes", "ppo"), task=TossTask(model_error=0.01))


def test_resume_refuses_the_runs_of_another_task(compared):
    """A folder of the nominal comparison is not reused by a robust one (its worst case differs)."""
    out, cache, _ = compared
    with pytest.raises(ValueError, match=r"--resume: .* holds a run of other options \(config digest [0-9a-f]{16}; "
                                         r"this run's is [0-9a-f]{16}\); pass --overwrite"):
        compare(CompareOptions(out=str(out), methods=("cmaes",), task=TossTask(duration=0.2, model_error=0.01),
                               cache=str(cache), budget_override=TINY, resume=True, render=False))


def test_a_learned_run_of_another_algorithm_is_refused(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "model.json").write_text(json.dumps({"algo": "sac", "env_id": "Arm28Toss-v0"}))
    (run / "result.json").write_text("{}")
    assert predkin(["compare", "--out", str(tmp_path / "out"), "--ppo", str(run)]) == 2
    assert "a sac run on Arm28Toss-v0, not ppo" in capsys.readouterr().err


def test_the_free_reference_starts_from_the_spline_reference_of_the_same_budget():
    """(a) may take fewer guesses of its own, but its warm start is the (b) the table shows (one cache entry)."""
    from agents.compare import BUDGETS, reference_settings
    from optim.reference.cache import cache_key

    for budget in BUDGETS.values():
        free, spline = reference_settings(budget, spline=False), reference_settings(budget, spline=True)
        assert free.warm_settings() == spline
        assert cache_key(SHORT, free.warm_settings()) == cache_key(SHORT, spline)
    assert reference_settings(BUDGETS["quick"], spline=False).n_guesses == 1


def test_a_reference_below_a_shooting_method_is_flagged_and_gives_no_fractions(tmp_path):
    """In the same spline space a shooting method above reference (b) means the reference solve failed."""
    from pathlib import Path

    from agents.compare import MethodRun, reference_warning, table_rows
    from optim.result import RunResult

    def run(method, mps, feasible=True):
        result = RunResult(method, "arm26", 0, mps, {}, 0.0 if feasible else 1.0, feasible, 100, 1.0, "done")
        return MethodRun(method, 0, result, None, None, Path("ref"))

    good = [run("reference-spline", 7.0), run("cmaes", 6.5), run("ppo", 7.5)]  # a policy may beat (b)
    assert reference_warning(good, 7.0) is None
    bad = [run("reference-spline", 0.28), run("cmaes", 1.7)]
    assert "below cmaes's 1.700 m/s" in reference_warning(bad, 0.28)
    assert "infeasible" in reference_warning([run("reference-spline", 1.0, feasible=False)], 1.0)
    assert all(r["fraction_of_spline_reference"] is None for r in table_rows(bad, None))


def test_an_unconfirmed_reference_gets_a_caveat():
    """Fractions of a reference (b) that only one guess reached are upper bounds, and say so."""
    from pathlib import Path

    from agents.compare import MethodRun, unconfirmed_note
    from optim.result import RunResult

    def run(confirmed):
        extra = {"confirmed": confirmed, "spread": {"n": 10, "worst_mps": 1.8, "best_mps": 2.26}}
        result = RunResult("reference-spline", "arm26", 0, 2.26, {}, 0.0, True, 100, 1.0, "done", extra=extra)
        return MethodRun("reference-spline", 0, result, None, None, Path("ref"))

    assert unconfirmed_note([run(True)]) is None
    note = unconfirmed_note([run(False)])
    assert "one of its 10 guesses" in note and "1.800 to 2.260" in note and "upper bounds" in note


@pytest.mark.opensim
def test_opensim_judges_each_best_toss(tmp_path):
    """With ``opensim`` each method's best toss is replayed in OpenSim: two columns in the table,
    the same metrics as the engine's (measured on the compliant model: 0.171 m/s in predkin, 0.161 in
    OpenSim; the rigid model's run was 0.33 m/s away)."""
    import opensim  # noqa: F401  (CI installs it: fail, do not skip)

    task = TossTask(duration=0.2, muscle="thelen")
    summary = compare(CompareOptions(out=str(tmp_path), methods=("cmaes",), task=task, cache=None,
                                     budget_override=Budget(seeds=1, max_rollouts=60, timesteps={}),
                                     render=False, opensim=True))
    row = summary["table"][0]
    assert isinstance(row["opensim_feasible"], bool) and np.isfinite(row["opensim_objective_mps"])
    assert abs(row["opensim_objective_mps"] - row["objective_median_mps"]) < 0.05
    assert "OpenSim m/s | OpenSim feasible" in (tmp_path / "table.md").read_text()
    with open(tmp_path / "table.csv") as f:
        assert "opensim_objective_mps" in next(csv.reader(f))
