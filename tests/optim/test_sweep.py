"""``predkin sweep`` (``optim.sweep``): conditions from the options, a short two-gravity sweep end to end,
failed conditions reported as rows, the same table.csv on a local Ray instance, a resumed sweep solving
only what failed or was killed, no Ray imported by a serial sweep, and bad input.

The sweep runs on a 0.2-s toss (reference (b) from two guesses of 100 iterations, one worker; CMA-ES
a few hundred rollouts), the structure of the full sweep at a small fraction of its cost.
"""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

import pytest

import agents.cli as cli
import optim.sweep as sweep_module
from envs.mjcf import LOAD_KINDS, HandLoad
from envs.records import run_status
from optim.reference.settings import ReferenceSettings
from optim.sweep import (DEFAULT_LOADS, EARTH, MAGNITUDE_FIELDS, Condition, SweepSettings, conditions, judge,
                         parse_gravities, parse_loads, sweep)

from helpers import read_run_result  # tests/helpers.py

SHORT_DURATION = 0.2
SHORT_REFERENCE = ReferenceSettings(spline=True, n_guesses=2, extra_guesses=0, max_iter=300)
PLOTS = ("sweep_joints.png", "sweep_hand_velocity.png", "sweep_excitations.png", "sweep_objectives.png")


def _short_settings(cache, **changes) -> SweepSettings:
    values = dict(duration=SHORT_DURATION, muscle="rigid", reference=SHORT_REFERENCE, cmaes_rollouts=300,
                  cache_dir=cache, workers=1)  # the rigid arm: a fifth of the compliant one's solve time
    return SweepSettings(**{**values, **changes})


@pytest.fixture
def predkin():
    return cli.main


def _table(out) -> bytes:
    return (out / "table.csv").read_bytes()


def _kill_task(name: str, timeout: float = 120.0) -> bool:
    """SIGKILL the Ray worker running the task ``name`` (process title 'ray::<name>') once it starts."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for pid in filter(str.isdigit, os.listdir("/proc")):
            try:
                title = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].strip()
            except OSError:
                continue
            if title == f"ray::{name}".encode():
                os.kill(int(pid), signal.SIGKILL)
                return True
        time.sleep(0.05)
    return False


@pytest.fixture(scope="module")
def earth_and_weightless(tmp_path_factory):
    """(output folder, cache, rows) of the short sweep over Earth's gravity and none."""
    out, cache = tmp_path_factory.mktemp("sweep"), tmp_path_factory.mktemp("reference")
    rows = sweep([Condition(EARTH), Condition(0.0)], out, _short_settings(cache), log=lambda *a, **k: None)
    return out, cache, rows


def test_every_load_kind_has_a_default_and_a_magnitude():
    assert set(DEFAULT_LOADS) == set(LOAD_KINDS) == set(MAGNITUDE_FIELDS) | {"none"}
    assert all(DEFAULT_LOADS[kind].kind == kind for kind in LOAD_KINDS)


def test_parse_gravities_and_loads():
    assert parse_gravities("9.81, 3.71,1.62,0") == [9.81, 3.71, 1.62, 0.0]
    loads = parse_loads("none,ball,free_weight:2.5,damper")
    assert loads == [HandLoad(), DEFAULT_LOADS["ball"], HandLoad("free_weight", mass=2.5), DEFAULT_LOADS["damper"]]


@pytest.mark.parametrize("text, message", [
    ("", "empty"), ("9.81,,1.62", "empty"), ("-1", ">= 0"), ("earth", "not a number"), ("nan", "finite"),
    ("inf", "finite"), ("1.62,1.62", "twice"), ("1.62,1.620", "twice"),
])
def test_bad_gravities_raise(text, message):
    with pytest.raises(ValueError, match=message):
        parse_gravities(text)


@pytest.mark.parametrize("text, message", [
    ("", "empty"), ("rocket", "unknown load kind 'rocket'"), ("none:2", "no magnitude"), ("ball:-1", "> 0"),
    ("damper:x", "not a number"), ("inertial:0", "> 0"), ("ball,ball", "twice"),
])
def test_bad_loads_raise(text, message):
    with pytest.raises(ValueError, match=message):
        parse_loads(text)


def test_conditions_change_one_factor_at_a_time_or_all():
    loads = parse_loads("none,ball,inertial")
    names = [c.name for c in conditions([9.81, 1.62], loads)]
    assert names == ["g9.81_none", "g1.62_none", "g9.81_ball_0.145", "g9.81_inertial_1"]
    product = conditions([9.81, 1.62], loads, product=True)
    assert len(product) == 6 and len({c.name for c in product}) == 6
    assert Condition(1.62, DEFAULT_LOADS["free_weight"]).label == "Moon (1.62), free_weight 1 kg"
    with pytest.raises(ValueError, match="at least one"):
        conditions([], loads)


def test_short_sweep_writes_one_row_per_condition(earth_and_weightless):
    out, _, rows = earth_and_weightless
    with open(out / "table.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["condition"] for r in table] == ["g9.80665_none", "g0_none"]
    table_md = (out / "table.md").read_text()
    assert all(f"| {row['label']} |" in table_md for row in rows)
    record = json.loads((out / "summary.json").read_text())
    assert [c["condition"] for c in record["conditions"]] == ["g9.80665_none", "g0_none"]
    assert record["cmaes"]["max_rollouts"] == 300 and record["reference_settings"]["max_iter"] == SHORT_REFERENCE.max_iter
    for name in PLOTS:
        assert (out / name).stat().st_size > 10_000, name
    for row in rows:
        assert row["feasible"] and row["reference_feasible"] and not row.get("error")
        reference = read_run_result(out / row["condition"] / "reference")
        assert row["reference_confirmed"] is reference.extra["confirmed"] and reference.extra["success"]
        assert row["cmaes_rollouts"] <= 300 and row["cmaes_mps"] is not None
        for run in ("reference", "cmaes"):
            assert read_run_result(out / row["condition"] / run).model == "arm28"
            assert (out / row["condition"] / run / "trajectory.csv").exists()


def test_without_gravity_the_same_muscles_toss_faster(earth_and_weightless):
    """Over 0.2 s Earth's gravity costs a free body 2 m/s; the optimal toss of the rigid-tendon arm
    loses 0.27 m/s of it (Earth 7.060, weightless 7.330 m/s, the solves stopping at 113 to 210
    iterations), so 0.1 m/s is a safe margin. The compliant arm's short references do not order so
    (Earth 9.217, weightless 4.311 m/s from the same two guesses each), so this is the rigid arm's."""
    assert earth_and_weightless[2][0]["muscle"] == "rigid"
    _, _, (earth, weightless) = earth_and_weightless
    assert weightless["reference_mps"] > earth["reference_mps"] + 0.1
    # The measured values above are a frozen copy of this code's output (a regression check), to
    # the references' confirm_tol; Earth's is the short rigid reference (b) of test_reference too.
    assert earth["reference_mps"] == pytest.approx(7.060, rel=1e-3)
    assert weightless["reference_mps"] == pytest.approx(7.330, rel=1e-3)
    for row in (earth, weightless):
        assert row["onset_s"] is not None and 0.0 <= row["onset_s"] <= row["peak_velocity_s"] <= SHORT_DURATION
        assert row["hand_rise_m"] > 0


def test_a_condition_that_cannot_be_solved_is_a_row_not_a_crash(earth_and_weightless, tmp_path, monkeypatch):
    _, cache, _ = earth_and_weightless
    too_heavy = Condition(EARTH, HandLoad("free_weight", mass=500.0))  # the start pose cannot be held

    def broken_cmaes(*args, **kwargs):
        raise RuntimeError("simulated optimizer crash")

    monkeypatch.setattr("optim.methods.run_method", broken_cmaes)
    rows = sweep([too_heavy, Condition(0.0)], tmp_path, _short_settings(cache), log=lambda *a, **k: None)
    assert not rows[0]["feasible"] and "start pose" in rows[0]["error"]
    assert rows[1]["feasible"] and "simulated optimizer crash" in rows[1]["error"]
    assert rows[1]["reference_from_cache"]  # the fixture's reference, reused
    assert "Notes:" in (tmp_path / "table.md").read_text()
    assert all((tmp_path / name).exists() for name in PLOTS)


def test_a_reference_below_cmaes_is_flagged():
    """Both search the same spline space: a reference below CMA-ES's best feasible run has not
    converged; the fraction is of CMA-ES's median."""
    def row(reference_mps, cmaes_mps, best=None, reference_feasible=True):
        return {"reference_feasible": reference_feasible, "reference_mps": reference_mps, "cmaes_feasible": True,
                "cmaes_mps": cmaes_mps, "cmaes_best_feasible_mps": cmaes_mps if best is None else best}

    stuck = judge(row(0.0, 2.9))
    assert stuck["feasible"] and "did not find the optimum" in stuck["warning"] and "cmaes_fraction" not in stuck
    above = judge(row(7.0, 7.2))
    assert "below CMA-ES's 7.200" in above["warning"] and "cmaes_fraction" not in above  # no fraction > 1
    tie = judge(row(7.0, 7.004))
    assert "warning" not in tie and tie["cmaes_fraction"] == pytest.approx(7.004 / 7.0)  # within BEATEN_TOL
    fine = judge(row(7.3, 5.1))
    assert "warning" not in fine and fine["cmaes_fraction"] == pytest.approx(5.1 / 7.3)
    one_seed_above = judge(row(7.0, 5.0, best=7.5))  # the median below, one seed above
    assert "below CMA-ES's 7.500" in one_seed_above["warning"] and "cmaes_fraction" not in one_seed_above
    infeasible = judge(row(7.0, 5.0, reference_feasible=False))
    assert not infeasible["feasible"] and "warning" not in infeasible and "cmaes_fraction" not in infeasible


def test_every_cmaes_seed_is_a_run_and_the_row_takes_their_median(earth_and_weightless, tmp_path):
    """--cmaes-seeds 3: cmaes/ of --seed and cmaes_seed<k>/ of the others, the row their median, min and max."""
    import statistics

    _, cache, rows = earth_and_weightless
    out_rows = sweep([Condition(0.0)], tmp_path, _short_settings(cache, cmaes_seeds=3), log=lambda *a, **k: None)
    row, folder = out_rows[0], tmp_path / Condition(0.0).name
    objectives = [json.loads((folder / run / "result.json").read_text())["objective_mps"]
                  for run in ("cmaes", "cmaes_seed1", "cmaes_seed2")]
    assert len(set(objectives)) == 3 and row["cmaes_runs"] == 3
    assert row["cmaes_mps"] == statistics.median(objectives)
    assert (row["cmaes_min_mps"], row["cmaes_max_mps"]) == (min(objectives), max(objectives))
    assert objectives[0] == rows[1]["cmaes_mps"]  # cmaes/ is the run of --seed, the one-seed sweep's
    assert "cmaes_runs,cmaes_mps,cmaes_min_mps,cmaes_max_mps" in (tmp_path / "table.csv").read_text()
    with pytest.raises(ValueError, match="cmaes_seeds must be a positive integer, got 0"):
        _short_settings(cache, cmaes_seeds=0).validate()


def test_command_runs_quick_from_the_cache(earth_and_weightless, tmp_path, predkin, capsys, monkeypatch):
    _, cache, rows = earth_and_weightless
    monkeypatch.setattr(sweep_module, "QUICK_CMAES_ROLLOUTS", 100)
    monkeypatch.setattr(sweep_module, "quick_reference_settings", lambda: SHORT_REFERENCE)  # the fixture's cache
    code = predkin(["sweep", "--gravity", "0", "--quick", "--duration", str(SHORT_DURATION), "--cache", str(cache),
                    "--muscle", "rigid", "--model-error", "0", "--out", str(tmp_path)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "[1/1] weightless (0)" in printed and "cached" in printed
    record = json.loads((tmp_path / "summary.json").read_text())
    assert record["conditions"][0]["reference_mps"] == rows[1]["reference_mps"]
    assert record["conditions"][0]["muscle"] == "rigid"
    assert record["cmaes"]["max_rollouts"] == 100


@pytest.mark.parametrize("argv, message", [
    (["--gravity", "9.81,-3"], "gravity"), (["--gravity", "moon"], "not a number"), (["--gravity", ""], "gravity"),
    (["--load", "rocket"], "rocket"), (["--cmaes-rollouts", "0"], "cmaes_rollouts"),
    (["--duration", "0.123"], "duration"), (["--ray-address", "nowhere"], "not a Ray address"),
    (["--unit-cpus", "2"], "--unit-cpus needs --ray or --ray-address"),
])
def test_command_rejects_bad_input(argv, message, tmp_path, predkin, capsys):
    assert predkin(["sweep", *argv, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "error" in err and message in err
    assert not (tmp_path / "table.csv").exists()


def test_bad_settings_raise(tmp_path):
    with pytest.raises(ValueError, match="spline=True"):
        sweep([Condition(EARTH)], tmp_path, SweepSettings(reference=ReferenceSettings()))
    with pytest.raises(ValueError, match="repeat"):
        sweep([Condition(EARTH), Condition(EARTH)], tmp_path)
    with pytest.raises(ValueError, match="at least one"):
        sweep([], tmp_path)


def test_the_model_error_reaches_every_condition(tmp_path):
    settings = _short_settings(tmp_path, model_error=0.02)
    settings.validate()
    task = Condition(0.0).task(settings.model, settings.duration, **settings.task_options())
    assert (task.model_error, task.muscle) == (0.02, "rigid")
    with pytest.raises(ValueError, match="model_error must be a number in"):
        _short_settings(tmp_path, model_error=0.7).validate()


def test_a_sweep_folder_holds_one_sweep(earth_and_weightless, tmp_path):
    """The sweep's folder is a run folder (envs.records.start_run): another sweep is refused and
    leaves it as it was, --overwrite replaces it whole, and its status says the sweep completed."""
    _, cache, _ = earth_and_weightless
    out, quiet = tmp_path / "S", (lambda *a, **k: None)
    weightless, earth = Condition(0.0), Condition(EARTH)
    sweep([weightless], out, _short_settings(cache), log=quiet)
    assert run_status(out)["status"] == "complete"
    with pytest.raises(ValueError, match="holds another run"):
        sweep([earth], out, _short_settings(cache), log=quiet)
    assert [r["condition"] for r in json.loads((out / "summary.json").read_text())["conditions"]] == [weightless.name]
    sweep([earth], out, _short_settings(cache), log=quiet, overwrite=True)
    assert not (out / weightless.name).exists() and (out / earth.name / "reference" / "result.json").exists()
    assert run_status(out)["status"] == "complete"


def test_on_ray_the_sweep_writes_the_same_table(earth_and_weightless, local_ray, tmp_path):
    """Each condition a Ray task, with a cache of its own, so that the references are solved there too."""
    out, _, _ = earth_and_weightless
    sweep([Condition(EARTH), Condition(0.0)], tmp_path, _short_settings(tmp_path / "cache"), executor=local_ray)
    assert _table(tmp_path) == _table(out)
    record = json.loads((tmp_path / "summary.json").read_text())
    assert [row["reference_from_cache"] for row in record["conditions"]] == [False, False]
    assert record["executor"] == "ray" and json.loads((out / "summary.json").read_text())["executor"] == "serial"
    assert all(not unit["reused"] and unit["node"] and unit["error"] is None for unit in record["units"].values())
    for name in PLOTS:
        assert (tmp_path / name).stat().st_size > 10_000, name


def test_a_killed_condition_is_solved_again_on_resume(earth_and_weightless, local_ray, tmp_path):
    """The worker of one condition is killed: that condition is a row with the error, the other is
    solved; the resumed sweep solves the killed one and keeps the other, to the same table."""
    out, cache, _ = earth_and_weightless
    earth, weightless = Condition(EARTH), Condition(0.0)
    lines = []
    with ThreadPoolExecutor(1) as pool:
        killed = pool.submit(_kill_task, earth.name)
        rows = sweep([earth, weightless], tmp_path, _short_settings(cache), executor=local_ray,
                     log=lambda *a, **k: lines.extend(a))
    assert killed.result()
    assert rows[0]["error"].startswith("unit failed: ") and not rows[0]["feasible"]
    assert any(line.startswith("[") and "Earth" in line and "unit failed: " in line for line in lines)
    assert not (tmp_path / earth.name / "condition.json").exists()
    assert rows[1]["feasible"] and not rows[1].get("error")
    assert run_status(tmp_path)["status"] == "complete" and _table(tmp_path) != _table(out)
    kept = (tmp_path / weightless.name / "condition.json").stat().st_mtime_ns
    sweep([earth, weightless], tmp_path, _short_settings(cache), executor=local_ray, resume=True)
    assert _table(tmp_path) == _table(out)
    units = json.loads((tmp_path / "summary.json").read_text())["units"]
    assert not units[earth.name]["reused"] and units[earth.name]["error"] is None
    assert units[weightless.name] == {"reused": True}
    assert (tmp_path / weightless.name / "condition.json").stat().st_mtime_ns == kept
    assert run_status(tmp_path)["status"] == "complete"


def test_a_resumed_sweep_solves_only_the_conditions_that_failed(earth_and_weightless, tmp_path, monkeypatch):
    import optim.methods

    out, cache, _ = earth_and_weightless
    earth, weightless, solve = Condition(EARTH), Condition(0.0), optim.methods.run_method

    def crash_under_gravity(method, compiled, *args, **kwargs):
        if compiled.task.gravity[1]:
            raise RuntimeError("simulated optimizer crash")
        return solve(method, compiled, *args, **kwargs)

    monkeypatch.setattr("optim.methods.run_method", crash_under_gravity)
    rows = sweep([earth, weightless], tmp_path, _short_settings(cache))
    assert "cmaes: RuntimeError: simulated optimizer crash" in rows[0]["error"] and not rows[1].get("error")
    kept = (tmp_path / weightless.name / "condition.json").stat().st_mtime_ns
    monkeypatch.undo()
    lines = []
    sweep([earth, weightless], tmp_path, _short_settings(cache), resume=True, log=lambda *a, **k: lines.extend(a))
    assert lines[0] == "[1/2] weightless (0): kept from the earlier run" and lines[1].startswith("[2/2] Earth")
    assert (tmp_path / weightless.name / "condition.json").stat().st_mtime_ns == kept
    assert _table(tmp_path) == _table(out)
    with pytest.raises(ValueError, match="holds a run of other options"):  # another list of conditions
        sweep([earth], tmp_path, _short_settings(cache), resume=True)


def _command(cache, out) -> list[str]:
    """The short sweep of weightlessness, its reference from ``cache``, as predkin's arguments."""
    return ["sweep", "--gravity", "0", "--quick", "--cmaes-rollouts", "100", "--duration", str(SHORT_DURATION),
            "--cache", str(cache), "--muscle", "rigid", "--model-error", "0", "--no-progress", "--out", str(out)]


def test_command_on_ray_and_resumed(earth_and_weightless, local_ray, tmp_path, predkin, monkeypatch, capsys):
    """--ray runs on the Ray instance already connected (the fixture's); --resume keeps its one condition."""
    _, cache, _ = earth_and_weightless
    monkeypatch.setattr(sweep_module, "quick_reference_settings", lambda: SHORT_REFERENCE)  # the fixture's cache
    assert predkin([*_command(cache, tmp_path), "--ray", "--unit-cpus", "2"]) == 0
    record = json.loads((tmp_path / "summary.json").read_text())
    assert record["executor"] == "ray" and not record["units"]["g0_none"]["reused"]
    assert predkin([*_command(cache, tmp_path), "--resume"]) == 0
    assert "[1/1] weightless (0): kept from the earlier run" in capsys.readouterr().out
    assert json.loads((tmp_path / "summary.json").read_text())["units"] == {"g0_none": {"reused": True}}
    assert predkin([*_command(cache, tmp_path), "--ray", "--unit-cpus", "3"]) == 2  # more than a node has
    assert "--unit-cpus 3: no node of the Ray cluster has that many CPUs" in capsys.readouterr().err
    assert (tmp_path / "g0_none" / "condition.json").exists()  # refused before the folder was opened


def test_a_serial_sweep_imports_no_ray(earth_and_weightless, tmp_path):
    _, cache, _ = earth_and_weightless
    script = ("import sys; import agents.cli as cli; import optim.sweep as s; "
              "from optim.reference.settings import ReferenceSettings; "
              f"s.quick_reference_settings = lambda: ReferenceSettings(**{asdict(SHORT_REFERENCE)!r}); "
              "code = cli.main(sys.argv[1:]); assert 'ray' not in sys.modules, 'ray imported'; sys.exit(code)")
    done = subprocess.run([sys.executable, "-c", script, *_command(cache, tmp_path)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert json.loads((tmp_path / "summary.json").read_text())["executor"] == "serial"


def test_ray_options_without_ray_say_how_to_install_it(tmp_path, predkin, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if ray were not installed
    assert predkin(["sweep", "--ray", "--out", str(tmp_path)]) == 2
    assert "Ray is not installed: pip install 'predkin[ray]'" in capsys.readouterr().err
