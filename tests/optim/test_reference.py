"""Toss references by multiple shooting (``optim.reference``): open-loop replay and feasibility,
the spline reference's parameters, the cache, derivatives, the command and bad input.

The default checks use a 0.2-s toss (20 control intervals, two guesses), which has the full
problem's structure at a tenth of its cost; the full Arm28 references are marked slow. The
machinery (guesses, screens, polishes, the cache, the closed-form muscle rows) is checked on the
rigid-tendon muscle, whose solves are five times cheaper and whose rows are closed form; the
default compliant muscle has its own checks below (short references, segment Jacobians).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import replace

import numpy as np
import pytest

from agents.cli import main as predkin
from envs.records import config_digest, run_status
from envs.rollout import RolloutEngine
from envs.task import TossTask
from optim.reference import cache as reference_cache
from optim.reference import multistart
from optim.reference.cache import cache_key, load_reference
from optim.reference.multistart import reference
from optim.reference.nlp import MultipleShooting, Replay
from optim.reference.settings import ITERATE_TOL, PATH_SHARPNESS, REPLAY_TOL, SCREEN_RANK_VIOLATION, ReferenceSettings
from optim.segments import Segments, muscle_step_derivatives
from optim.spline import SplineParameterization

from helpers import SHORT_REFERENCE, dense_jacobian, read_run_result, sparse_to_dense  # tests/helpers.py

SHORT = TossTask(muscle="rigid", duration=0.2)
FAST = ReferenceSettings(n_guesses=2, extra_guesses=0)
REPLAYS_TO = 1e-7
"""docs/results.md: the multiple-shooting references are trajectories of the simulator and replay to
1e-7 (the replayed objective's relative error against the method's own). Measured on the short
references below: rigid (b) 2e-9, (a) 1e-12; compliant (b) 9e-9, (a) 4e-8."""
ROBUST_REPLAYS_TO = 1e-4
"""On a model-error set the method's objective is the epigraph variable t of the worst case, which
IPOPT's barrier keeps below the chains' minimum: measured on the short robust (b), the chains'
minimum replays to 4e-8, and t lies 1.5e-5 below it."""
FROZEN = {("rigid", "spline"): 7.060395, ("rigid", "free"): 7.293469, ("rigid", "robust spline"): 6.978602,
          ("thelen", "spline"): 9.137119, ("thelen", "free"): 9.243165}
"""Objectives (m/s) of the short references: a frozen copy of this code's output (rigid at commit 237ff95, compliant
since its activation is stepped exactly within each physics step, with four guesses; a
regression check, not an independent value), to be met to FROZEN_TOL, on NumPy's AVX2 path (tests/conftest.py)."""
FROZEN_TOL = 1e-3
"""The method's own confirm_tol: solves this close count as one optimum."""


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    """(cache folder, reference (b), reference (a)) of the short toss; (a) starts from (b) too. The
    cache is this module's own, so the checks below see the solves whatever else ran."""
    cache = tmp_path_factory.mktemp("reference-cache")
    spline = reference(SHORT, replace(FAST, spline=True), cache, workers=1, progress=SPLINE_STAGES.append)
    free = reference(SHORT, FAST, cache, workers=1)
    return cache, spline, free


SPLINE_STAGES: list[str] = []
"""The stages the short reference (b) reported to its progress display as it was computed."""


def test_the_progress_display_hears_of_every_guess(short):
    """Every guess of (b) is screened, alone or as part of a whole solve, and each report names a stage."""
    _, spline, _ = short
    assert SPLINE_STAGES and set(SPLINE_STAGES) <= {"screen", "polish", "solve"}
    assert SPLINE_STAGES.count("screen") + SPLINE_STAGES.count("solve") >= spline.result.extra["spread"]["n"]
    assert SPLINE_STAGES.count("polish") + SPLINE_STAGES.count("solve") >= spline.result.extra["polished"]


def _check_replay(ref, tol=REPLAYS_TO):
    """Feasible, and its open-loop replay gives the method's objective to ``tol`` (relative)."""
    result, replay = ref.result, ref.result.extra["replay"]
    assert result.feasible and result.violation == 0.0
    assert replay["feasible"] and replay["within_tolerance"]
    assert tol <= REPLAY_TOL and replay["relative_error"] <= tol
    method, replayed = replay["objective_method_mps"], replay["objective_replayed_mps"]
    assert abs(replayed - method) <= tol * abs(method)
    assert result.objective_mps == replayed == ref.rollouts.metrics.objective[0]


def test_short_references_replay_their_objective_and_are_feasible(short):
    _, spline, free = short
    for ref, kind in ((spline, "spline"), (free, "free")):
        _check_replay(ref)
        assert ref.result.objective_mps == pytest.approx(FROZEN["rigid", kind], rel=FROZEN_TOL)
        assert ref.result.extra["max_defect"] <= ITERATE_TOL  # a trajectory, its nodes joined
    # The free reference is the upper one: it had the spline optimum among its guesses.
    assert free.result.objective_mps >= spline.result.objective_mps - 1e-9
    assert free.result.extra["warm_start"]["objective_mps"] == spline.result.objective_mps


def test_spline_reference_params_are_a_valid_knot_vector(short):
    _, spline, _ = short
    task = SHORT.compile()
    sp = SplineParameterization(task)
    params = spline.params
    assert params.shape == (32,) and np.all(np.isfinite(params))
    lo, hi = sp.bounds
    assert np.all(params >= lo - 1e-9) and np.all(params <= hi + 1e-9)
    np.testing.assert_array_equal(spline.excitations, sp.excitations(params)[0])
    clip = spline.result.extra["spline_clip"]
    unclipped = sp.basis @ sp.knots(params)[0]
    assert clip["unclipped_min"] == pytest.approx(unclipped.min())
    assert clip["unclipped_max"] == pytest.approx(unclipped.max())
    assert clip["active"] == bool(unclipped.min() < 0 or unclipped.max() > 1)
    assert spline.result.params == params.tolist()
    assert short[2].result.params is None


def test_a_robust_reference_holds_on_every_variant(short):
    """Reference (b) of the short toss on its model-error set: one chain per variant, the worst
    case maximised (FROZEN: 6.979 m/s robust against 7.060 nominal)."""
    cache, nominal, _ = short
    robust = reference(replace(SHORT, model_error=0.05), replace(FAST, spline=True), cache, workers=1)
    _check_replay(robust, ROBUST_REPLAYS_TO)
    assert robust.result.objective_mps == pytest.approx(FROZEN["rigid", "robust spline"], rel=FROZEN_TOL)
    variants = robust.result.variants
    assert set(variants) == {"nominal", "abrupt_switch", "weaker", "stronger"}
    assert all(v["feasible"] for v in variants.values())
    assert robust.result.objective_mps == min(v["objective_mps"] for v in variants.values())
    assert robust.result.objective_mps < nominal.result.objective_mps
    # The nominal reference's own excitations are worse than the robust one's in the worst case.
    with RolloutEngine(replace(SHORT, model_error=0.05).compile()) as engine:
        assert engine.simulate(nominal.excitations[None]).metrics.objective[0] < robust.result.objective_mps


def test_result_json_records_the_solve_the_replay_and_the_spread(short):
    cache, spline, free = short
    for ref, n_guesses in ((spline, FAST.n_guesses), (free, FAST.n_guesses + 1)):
        record = json.loads((ref.path / "result.json").read_text())
        extra = record["extra"]
        for key in ("cost", "iterations", "ipopt_status", "ipopt_status_name", "replay", "spread", "guesses"):
            assert key in extra
        assert extra["cost"] == pytest.approx(-extra["replay"]["objective_method_mps"])
        assert extra["spread"]["n"] == len(extra["guesses"]) == n_guesses
        assert extra["spread"]["best_mps"] == pytest.approx(record["objective_mps"])
        assert record["n_rollouts"] > 0 and record["wall_s"] > 0
        assert (ref.path / "excitations.npy").exists() and (ref.path / "trajectory.csv").exists()
        assert ref.path.parent == cache


def test_guesses_include_a_cmaes_search_and_solves_stop_on_a_stalled_replay(short):
    """The second guess starts from a CMA-ES toss (better than the resting arm); every solve ends
    on its replay stall or IPOPT's own tests, and the kept iterate is the best replayed one."""
    _, spline, _ = short
    guesses = {g["guess"]: g for g in spline.result.extra["guesses"]}
    assert set(guesses) == {"static", "cmaes-0"}
    search = guesses["cmaes-0"]
    assert 0 < search["search_rollouts"] <= FAST.cmaes_rollouts and search["search_wall_s"] > 0
    assert search["guess_feasible"] and search["guess_mps"] > guesses["static"]["guess_mps"] + 1.0
    assert guesses["static"]["search_rollouts"] == 0
    for g in guesses.values():
        assert g["stalled"] == (g["ipopt_status_name"] == "User_Requested_Stop")
        assert g["best_iteration"] <= g["iterations"]
        assert g["stalled"] or g["iterations"] == FAST.max_iter or g["ipopt_status_name"].startswith("Solve")


def test_an_unconfirmed_best_gets_more_guesses(tmp_path):
    """One guess cannot confirm itself: rounds follow (a hop from the best, then a CMA-ES seed) until
    a second solve reaches the best (to confirm_tol) or extra_guesses are spent."""
    settings = replace(FAST, spline=True, n_guesses=1, extra_guesses=2, fit_free_round=False)
    extra = multistart.compute_reference(SHORT, settings, workers=1).result.extra
    names = [g["guess"] for g in extra["guesses"]]
    assert names[0] == "static" and names[1].startswith("hop-1 of static (x")
    assert names[2:] in ([], ["cmaes-0"])
    assert 1 <= extra["extra_guesses_run"] == len(names) - 1 <= 2
    assert [g["independent"] for g in extra["guesses"]] == [not n.startswith("hop-") for n in names]
    ok = [(g["objective_mps"], g["independent"]) for g in extra["guesses"] if g["feasible"]]
    best = max(v for v, _ in ok)
    close = sum(v >= best - settings.confirm_tol * best for v, independent in ok if independent)
    assert extra["confirmations"] == close and extra["confirmed"] == (close >= 2)
    # A hop cannot confirm: after static and hop-1 only a CMA-ES seed can; it stops once confirmed.
    assert extra["extra_guesses_run"] == 2 and not (extra["confirmed"] and names[2:] == [])


def test_the_best_screened_guesses_are_polished_until_one_is_confirmed():
    """Every guess is screened; the best by its screen is polished, then the next ones until two
    independent solves agree; the others keep their screen's numbers and no trajectory."""
    settings = replace(FAST, spline=True, n_guesses=4, cmaes_guesses=1, polish_guesses=1)
    extra = multistart.compute_reference(SHORT, settings, workers=1).result.extra
    guesses = extra["guesses"]

    def screened(g):
        return max(g["screen_mps"] if g["screen_violation"] <= SCREEN_RANK_VIOLATION else -np.inf,
                   g["guess_mps"] if g["guess_feasible"] else -np.inf)

    # result.json records the rank (None: neither the screen nor the start counts)
    assert all(g["screen_rank"] == (screened(g) if np.isfinite(screened(g)) else None) for g in guesses)
    order = sorted(guesses, key=screened, reverse=True)
    n = extra["polished"]
    assert 2 <= n <= 4 and [g["polished"] for g in order] == [True] * n + [False] * (4 - n)
    assert extra["confirmed"] or n == 4
    if n < 4:  # the last one polished confirmed the best
        earlier = [_solve(g["objective_mps"], g["origin"], feasible=g["feasible"], method_mps=g["method_objective_mps"])
                   for g in order[: n - 1]]
        assert multistart._confirmations(earlier, settings.confirm_tol) < 2
    for g in guesses:
        assert g["screen_iterations"] <= g["iterations"] and g["screen_mps"] is not None
        if not g["polished"]:
            assert g["objective_mps"] is None and not g["feasible"] and g["method_objective_mps"] is None
            assert g["iterations"] == g["screen_iterations"]
    best = max(g["objective_mps"] for g in guesses if g["feasible"])
    assert extra["spread"]["n"] == 4 and extra["spread"]["best_mps"] == best
    assert extra["spread"]["n_feasible"] == sum(g["feasible"] for g in guesses) <= n
    assert extra["screen_spread"]["n"] == 4


def test_an_unconfirmed_spline_reference_also_starts_from_the_fits_of_a_free_one():
    """Unconfirmed after its rounds, (b) solves (a) from its best and starts once more from the spline
    fits of that (a)'s best solves. A fit is as independent as its (a) solve's start: the one from (b)'s
    best is not, and one from a start (b) solved itself counts once with it."""
    settings = replace(FAST, spline=True, n_guesses=1, extra_guesses=0)
    ref = multistart.compute_reference(SHORT, settings, workers=1)
    extra = ref.result.extra
    guesses = extra["guesses"]
    assert guesses[0]["guess"] == "static" and extra["extra_guesses_run"] == 0
    fits, round_ = guesses[1:], extra["fit_free_round"]
    assert 1 <= len(fits) <= multistart.FIT_FREE_STARTS and len(round_["fits"]) == len(fits)
    for fit, entry in zip(fits, round_["fits"]):
        assert fit["guess"] == f"spline fit of (a) from {entry['from']}" and entry["objective_mps"] == fit["objective_mps"]
        assert fit["independent"] == (entry["from"] != "best spline solve (b)") == entry["independent"]
        assert entry["free_mps"] >= round_["free_objective_mps"] * (1 - multistart.FIT_FREE_TOL)
    # Every start here is the static guess or (b)'s own best: one origin, so (b) stays unconfirmed.
    assert {g["origin"] for g in guesses if g["independent"]} == {"static"}
    assert extra["confirmations"] == 1 and not extra["confirmed"] and round_["free_wall_s"] > 0
    # The free reference started from (b)'s best solve, so it is at least as fast as that toss.
    assert round_["free_objective_mps"] >= guesses[0]["objective_mps"] - 1e-9
    assert ref.result.objective_mps == max(g["objective_mps"] for g in guesses if g["feasible"])
    # Without the round (or once confirmed) no free reference is solved.
    off = multistart.compute_reference(SHORT, replace(settings, fit_free_round=False), workers=1).result.extra
    assert [g["guess"] for g in off["guesses"]] == ["static"] and off["fit_free_round"] is None


def _solve(objective_mps, origin, independent=True, feasible=True, method_mps=None):
    """A polished solve's record with only what the confirmations read: its start and its replay."""
    replay = Replay(None, None, None, None, objective_mps if method_mps is None else method_mps,
                    {"objective_mps": objective_mps, "feasible": feasible, "violation": 0.0}, 0)
    screen = multistart.ScreenRecord(origin, independent, origin, None, False, objective_mps, 0.0, 0, objective_mps,
                                     0, 0.0)
    return multistart.Solve(screen, None, 0, False, objective_mps, 0.0, replay)


def test_the_solves_rank_by_the_one_feasible_first_order():
    """A solve counts if its replay is feasible and reproduces its method's objective; those rank
    first, by objective; a replay that does not reproduce its objective ranks as an infeasible one."""
    from optim.result import rank

    good, better = _solve(3.0, "a"), _solve(3.1, "b")
    drifted = _solve(3.5, "c", method_mps=3.5 * (1 + 10 * REPLAY_TOL))
    infeasible = _solve(4.0, "d", feasible=False)
    assert good.counts and not drifted.counts and not infeasible.counts
    assert max([drifted, good, infeasible, better], key=multistart.Solve.rank) is better
    assert drifted.rank() == rank({"feasible": False, "objective_mps": 3.5, "violation": 0.0}) == (0, 3.5)
    assert multistart._best([drifted, infeasible]) is infeasible  # neither counts: by objective - 10 * violation


def test_two_solves_from_one_start_confirm_once():
    same = [_solve(3.0, "cmaes-1"), _solve(3.0, "cmaes-1")]
    assert multistart._confirmations(same, 1e-3) == 1
    assert multistart._confirmations(same + [_solve(3.0, "static")], 1e-3) == 2
    assert multistart._confirmations(same + [_solve(3.0, "hop", independent=False)], 1e-3) == 1


def test_the_initial_guesses_are_independent_starts(arm28, engine28):
    guesses = multistart.initial_guesses(arm28, ReferenceSettings(), engine28)
    assert [g.name.split(" (x")[0] for g in guesses] == ["static", "cmaes-0", "cmaes-1", "random-1", "random-2"]
    assert all(g.independent for g in guesses) and [g.cmaes_seed for g in guesses[1:3]] == [0, 1]


def test_a_hop_perturbs_the_knots_and_stays_feasible(arm28, engine28):
    """A hop moves the knots, shrunk until the toss is feasible."""
    sp = SplineParameterization(arm28)
    static = sp.static_params()
    delta = np.random.default_rng(0).uniform(0.0, 0.1, sp.n_params)  # co-contraction: the elbow stays off its stop
    hop = multistart._perturbed("hop", sp, engine28, delta, static, independent=False)
    assert engine28.simulate(hop.excitations[None]).metrics.feasible[0]
    assert np.abs(hop.params - static).max() > 1e-4 and hop.name.startswith("hop (x") and not hop.independent
    np.testing.assert_array_equal(hop.excitations, sp.excitations(hop.params)[0])


def test_a_stalled_replay_stops_the_solve_early():
    """With a 5-iteration stall window the same solve stops sooner, at a replay no better than the full one's."""
    task = SHORT.compile()
    guess = multistart.initial_guesses(task, replace(FAST, spline=True, n_guesses=1), RolloutEngine(task))[0]
    full = multistart.solve_guess(task, replace(FAST, spline=True), guess, nthread=1)
    short_window = multistart.solve_guess(task, replace(FAST, spline=True, stall_iterations=5, stall_tol=1e-2),
                                          guess, nthread=1)
    assert short_window.stalled and short_window.ipopt.n_iter < full.ipopt.n_iter
    assert short_window.chosen.record["feasible"]
    assert short_window.chosen.record["objective_mps"] <= full.chosen.record["objective_mps"] * (1 + 1e-2)


def test_a_solve_never_ends_below_its_feasible_start(short):
    """Started at the reference (b) and cut off after one iteration (IPOPT first pushes the knots
    off their bounds), the solve returns its start, not a worse iterate."""
    _, spline, _ = short
    task = SHORT.compile()
    run = multistart.solve_guess(task, replace(FAST, spline=True, max_iter=1),
                                 multistart.Guess("reference (b)", params=spline.params), nthread=1)
    assert run.screen.guess_feasible and run.screen.guess_mps == spline.result.objective_mps
    record = run.chosen.record
    assert record["feasible"] and record["objective_mps"] >= spline.result.objective_mps
    assert run.chosen.iteration == 0 or record["objective_mps"] > spline.result.objective_mps


def test_cache_returns_the_same_reference_without_recomputing(short, monkeypatch):
    cache, spline, free = short

    def fail(*args, **kwargs):
        raise AssertionError("recomputed a cached reference")

    monkeypatch.setattr(multistart, "compute_reference", fail)
    for ref, settings in ((spline, replace(FAST, spline=True)), (free, FAST)):
        again = reference(SHORT, settings, cache)
        assert again.from_cache and again.path == ref.path
        np.testing.assert_array_equal(again.excitations, ref.excitations)
        assert again.result.objective_mps == ref.result.objective_mps
        assert again.result.params == ref.result.params
        np.testing.assert_array_equal(again.rollouts.q, ref.rollouts.q)


def test_cache_key_follows_task_and_settings():
    key = cache_key(SHORT, FAST)
    assert key == cache_key(TossTask(muscle="rigid", duration=0.2), ReferenceSettings(n_guesses=2, extra_guesses=0))
    assert key.startswith("arm28-free-")
    assert cache_key(SHORT, replace(FAST, spline=True)).startswith("arm28-spline-")
    others = {cache_key(SHORT, replace(FAST, spline=True)), cache_key(SHORT, replace(FAST, seed=1)),
              cache_key(TossTask(muscle="rigid", duration=0.2, gravity=(0.0, -1.62, 0.0)), FAST),
              cache_key(TossTask(muscle="rigid", duration=0.2, model="arm26"), FAST)}
    assert key not in others and len(others) == 4


def test_cache_key_follows_the_compiled_model(monkeypatch):
    """The same task dict over a changed model generator is another reference."""
    key = cache_key(SHORT, FAST)
    monkeypatch.setattr(reference_cache, "model_digest", lambda model: "a changed model")
    assert cache_key(SHORT, FAST) != key


def test_stale_cache_entry_is_not_returned(short, tmp_path, capsys):
    _, spline, _ = short
    folder = tmp_path / spline.path.name
    shutil.copytree(spline.path, folder)
    assert load_reference(folder, SHORT).result.objective_mps == spline.result.objective_mps
    np.save(folder / "excitations.npy", np.clip(spline.excitations + 0.05, 0, 1))
    digests = json.loads((folder / "digests.json").read_text())
    digests["excitations.npy"] = hashlib.sha256((folder / "excitations.npy").read_bytes()).hexdigest()
    (folder / "digests.json").write_text(json.dumps(digests))
    capsys.readouterr()
    assert load_reference(folder, SHORT) is None  # sound files, but the replay no longer gives the stored objective
    assert capsys.readouterr().err == (f"predkin: reference cache entry {folder} no longer replays to its objective "
                                       f"{spline.result.objective_mps} m/s (the model changed); recomputing it\n")


def test_a_damaged_cache_entry_is_recomputed_once_and_replaced(short, tmp_path, monkeypatch, capsys):
    _, spline, _ = short
    settings = replace(FAST, spline=True)
    entry = tmp_path / spline.path.name
    umask = os.umask(0)
    os.umask(umask)
    assert spline.path.stat().st_mode & 0o777 == 0o777 & ~umask  # not mkdtemp's 0700
    recomputed = []

    def compute(task, settings, workers=None, cache_dir=None, compiled=None, progress=None):
        recomputed.append(task)
        # The solve itself is tested above; this checks the cache around it.
        return replace(spline, path=None, from_cache=False)

    monkeypatch.setattr(multistart, "compute_reference", compute)
    excitations = (spline.path / "excitations.npy").read_bytes()
    mismatch = "excitations.npy does not match its digest (changed or truncated)"
    damages = [(mismatch, lambda: (entry / "excitations.npy").write_bytes(b"")),
               (mismatch, lambda: (entry / "excitations.npy").write_bytes(excitations[: len(excitations) // 2])),
               ("is missing excitations.npy", lambda: (entry / "excitations.npy").unlink()),
               ("has no digests.json", lambda: (entry / "digests.json").unlink())]
    for n, (fault, damage) in enumerate(damages, start=1):
        shutil.rmtree(entry, ignore_errors=True)
        shutil.copytree(spline.path, entry)
        damage()
        capsys.readouterr()
        ref = reference(SHORT, settings, tmp_path)
        assert capsys.readouterr().err == f"predkin: reference cache entry {entry} {fault}; recomputing it\n"
        assert len(recomputed) == n and ref.path == entry and not ref.from_cache
        again = reference(SHORT, settings, tmp_path)  # the replaced entry is sound: no second recomputation
        assert len(recomputed) == n and again.from_cache
        np.testing.assert_array_equal(again.excitations, spline.excitations)
    assert sorted(p.name for p in tmp_path.iterdir()) == [entry.name]  # no temporary or replaced folders left


def test_command_writes_the_cached_reference(short, tmp_path, capsys):
    cache, spline, _ = short
    out = tmp_path / "b"
    code = predkin(["reference", "arm28", "--spline", "--duration", "0.2", "--guesses", "2", "--extra-guesses", "0",
                    "--muscle", "rigid", "--cache", str(cache), "--out", str(out)])
    assert code == 0
    assert "(cached)" in capsys.readouterr().out
    result = read_run_result(out)
    entry = json.loads((spline.path / "result.json").read_text())
    assert result.extra == {**entry["extra"], "cache": str(spline.path), "from_cache": True, "success": True}
    assert {k: v for k, v in result.to_dict().items() if k not in ("extra", "wall_s")} == \
        {k: v for k, v in entry.items() if k not in ("extra", "wall_s")}
    assert result.objective_mps == spline.result.objective_mps and result.params == spline.result.params
    for name in ("trajectory.csv", "trajectory_joints.png", "trajectory_excitations.png", "trajectory_lengths.png"):
        assert (out / name).exists()
    # one transaction: the config evaluate reads is the one the run opened with
    status, config = run_status(out), json.loads((out / "config.json").read_text())
    assert status["status"] == "complete" and status["digest"] == config["digest"] == config_digest(config)
    assert config["method"] == "multiple-shooting/spline" and config["task"]["duration"] == 0.2


@pytest.mark.parametrize("command, extra, message", [
    ("collocate", ["--scheme", "report"], "arm28: --scheme report is the pendulum's formulation"),
    ("reference", ["--nodes", "7"], "--nodes must be 1 + a divisor of the 200 control intervals, got 7"),
    ("reference", ["--guesses", "0"], "n_guesses >= 1"),
    ("reference", ["--extra-guesses", "-1"], "extra_guesses >= 0"),
    ("reference", ["--model", "arm26"], "MODEL arm28 and --model arm26 disagree"),
])
def test_command_rejects_bad_arm_options(command, extra, message, tmp_path, capsys):
    """Exit 2 with one line that names the bad option."""
    assert predkin([command, "arm28", *extra, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"predkin {command}: error: ") and message in err and err.count("\n") == 1, err


@pytest.mark.parametrize("extra", [["--scheme", "trapezoid", "--spline"], ["--derivatives", "analytic"]])
def test_collocate_takes_no_reference_options(extra, tmp_path, capsys):
    """The references are their own command: collocation refuses their options at parsing."""
    with pytest.raises(SystemExit) as exit_:
        predkin(["collocate", "arm28", *extra, "--out", str(tmp_path)])
    assert exit_.value.code == 2 and f"unrecognized arguments: {extra[-2 if extra[0] == '--derivatives' else -1]}" \
        in capsys.readouterr().err


@pytest.mark.parametrize("bad", [
    {"hessian": "newton"}, {"n_guesses": 0}, {"block": 7}, {"n_knots": 1}, {"max_iter": 0},
    {"tol": 0.0}, {"margin": -1.0}, {"guess_amplitude": float("nan")}, {"n_guesses": 2.5},
    {"differences": "backward"}, {"cmaes_guesses": -1}, {"cmaes_rollouts": 0}, {"stall_iterations": 0},
    {"stall_tol": float("nan")}, {"block": 0}, {"block": True}, {"path_sharpness": 0.0},
    {"path_sharpness": float("inf")}, {"path_sharpness": "1e4"}, {"hold_steps": 0}, {"hold_steps": 2.5},
])
def test_bad_settings_raise(bad, tmp_path):
    with pytest.raises(ValueError, match=next(iter(bad))):  # the message names the setting
        reference(SHORT, ReferenceSettings(**bad), tmp_path)


def test_bad_task_and_workers_raise(tmp_path):
    with pytest.raises(ValueError, match="TossTask"):
        reference(SHORT.compile(), FAST, tmp_path)
    with pytest.raises(ValueError, match="ReferenceSettings"):
        reference(SHORT, {"spline": True}, tmp_path)
    with pytest.raises(ValueError, match="workers"):
        reference(SHORT, replace(FAST, n_guesses=1, warm_from_spline=False), tmp_path, workers=0)


# ---- the transcription ----------------------------------------------------------------------
@pytest.mark.parametrize("spline", [False, True])
@pytest.mark.parametrize("differences, jacobian_tol", [("forward", 1e-5), ("central", 1e-7)])
@pytest.mark.parametrize("model_error", [0.0, 0.05])
def test_jacobian_gradient_and_fd_hessian_match_differences(spline, differences, jacobian_tol, model_error):
    """On a 70-ms toss away from the joint stops and the activation clamp (kinks); its last two
    segments bound their inner steps by the smooth max and min, the first five step by step. A mild
    rho spreads the smooth max over many steps (and keeps the second differences of the check accurate).
    A robust task: one chain per variant and the epigraph of the worst case."""
    task = TossTask(muscle="rigid", duration=0.07, model_error=model_error).compile()
    sp = SplineParameterization(task) if spline else None
    problem = MultipleShooting(task, spline=sp, hessian="finite-difference", differences=differences,
                               path_sharpness=100.0)
    assert problem.n_exact == 5 < problem.N == 7
    engine = RolloutEngine(task)
    rng = np.random.default_rng(3)
    knots = np.clip(sp.static_params() + rng.uniform(0.1, 0.3, sp.n_params), 0, 1) if spline else None
    exc = sp.excitations(knots)[0] if spline else rng.uniform(0.1, 0.4, (task.n_controls, task.n_muscles))
    _, state, _ = engine.raw(exc[None], variants=True)
    S = state[:, np.arange(1, problem.N + 1) * problem.seg.n_steps - 1][:, :, problem.seg.state_index]
    S = S.reshape(problem.NT, -1)
    assert problem.NT == len(task.variants) * problem.N and problem.epigraph == (model_error > 0)
    kinematic = problem.nq + problem.nv  # nodes off the trajectory (non-zero defects), activations
    S[:, :kinematic] += rng.normal(0.0, 1e-3, (problem.NT, kinematic))  # kept off their clamp at 0.01
    z = problem.pack(S, exc, knots)
    structure = problem.jacobianstructure()

    def jacobian(zz):
        return sparse_to_dense(structure, problem.jacobian(zz), (problem.m, problem.n))

    J = jacobian(z)
    assert np.abs(J - dense_jacobian(problem.constraints, z)).max() < jacobian_tol * max(1.0, np.abs(J).max())
    np.testing.assert_allclose(problem.gradient(z), dense_jacobian(problem.objective, z), atol=1e-9)
    lam, sigma = rng.normal(size=problem.m), 0.7
    H = sparse_to_dense(problem.hessianstructure(), problem.hessian(z, lam, sigma), (problem.n, problem.n))
    H = H + np.tril(H, -1).T
    numeric = dense_jacobian(lambda zz: sigma * problem.gradient(zz) + jacobian(zz).T @ lam, z, 1e-4)
    numeric = 0.5 * (numeric + numeric.T)
    assert np.abs(H - numeric).max() < 2e-3 * np.abs(numeric).max()
    problem.close()
    engine.close()


def test_segments_reproduce_the_engine():
    """Segments started from the engine's own states land on its states (to rounding). A node's
    state (qpos, qvel, act) does not carry MuJoCo's constraint warm start, on which the solver's
    answer depends to its tolerance while a stop is active (this toss's elbow rests in its stop:
    with the warm start, 2.5e-9 rad/s apart), so both run without it."""
    import mujoco

    task = TossTask(model="arm28").compile()
    task.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_WARMSTART
    rng = np.random.default_rng(0)
    exc = np.clip(task.static_excitations() + rng.uniform(0, 0.2, (task.n_controls, task.n_muscles)), 0, 1)
    with RolloutEngine(task) as engine:
        state0, state, _ = engine.raw(exc[None])
    seg = Segments(task, block=4)
    rows = np.arange(0, task.n_controls + 1, 4) * task.n_substeps - 1
    nodes = np.vstack([state0[:, seg.state_index], state[0, rows[1:]][:, seg.state_index]])
    end, q = seg.run(nodes[:-1], exc.reshape(-1, 4, task.n_muscles))
    assert np.degrees(state[0, :, seg._qpos[1]].min()) < -5.0  # the elbow in its stop
    np.testing.assert_allclose(end, nodes[1:], rtol=0, atol=1e-12)
    inner = state[0, : rows[1]][:, seg._qpos]
    np.testing.assert_allclose(q[0], inner, rtol=0, atol=1e-12)
    seg.close()



@pytest.mark.parametrize("options", [{}, {"tausmooth": 0.0}, {"model": "arm26"}])
def test_the_excitation_columns_are_mujocos_own(options):
    """The closed-form d act(t + h) / d ctrl and d act(t + h) / d act equal MuJoCo's central transition
    differences (to their error) on steps with excitations beyond [0, 1] and activations on their
    clamp, excitation i moves nothing but activation i, and activation i depends on no other state
    (so ``Segments.linearize`` may skip the 2 nu control columns and difference only the joint rows)."""
    import mujoco

    task = TossTask(muscle="rigid", duration=0.1, **options).compile()
    m, nm = task.model, task.n_muscles
    seg = Segments(task, block=10, nthread=1)
    assert seg.closed_form_muscles
    rng = np.random.default_rng(5)
    x = np.tile(task.initial_state[seg.state_index], (4, 1))
    u = rng.uniform(-0.3, 1.3, (4, 10, nm))
    u[0] = -0.1  # every activation falls onto its clamp at 0.01
    state = seg.simulate(x, u)
    before = np.concatenate([seg.full_state(x)[:, None], state[:, :-1]], axis=1)
    ctrl = seg._controls(u)
    own, exact = muscle_step_derivatives(m, before[..., seg._act], ctrl[..., :nm])
    assert (exact == 0).mean() > 0.3 and exact.max() > 0.1  # clamped and free steps both occur
    d, A, B = mujoco.MjData(m), np.zeros((seg.nx, seg.nx)), np.zeros((seg.nx, m.nu))
    for b in range(4):
        for t in range(0, seg.n_steps, 7):
            mujoco.mj_setState(m, d, before[b, t], mujoco.mjtState.mjSTATE_FULLPHYSICS)
            d.ctrl[:] = ctrl[b, t]
            mujoco.mjd_transitionFD(m, d, 1e-6, 1, A, B, None, None)
            expected = np.zeros((seg.nx, nm))
            expected[seg.nq + seg.nv + np.arange(nm), np.arange(nm)] = exact[b, t]
            assert np.abs(B[:, :nm] - expected).max() < 1e-7
            rows = seg.nq + seg.nv + np.arange(nm)  # the activation rows: diagonal, closed form
            np.testing.assert_array_equal(A[rows][:, : seg.nq + seg.nv], 0.0)
            np.testing.assert_allclose(A[rows][:, rows], np.diag(own[b, t]), rtol=0, atol=1e-7)
    seg.close()


def test_without_the_closed_form_the_control_columns_are_mujocos_differences():
    """With actearly the excitation moves this step's force too: the closed form no longer holds, and
    the Jacobians come from ``mjd_transitionFD`` alone (checked against differences of the segment
    map). RK4, which MuJoCo's transition derivatives do not support, is a clear error."""
    task = TossTask(muscle="rigid", duration=0.04).compile()
    task.model.actuator_actearly[:] = 1
    seg = Segments(task, block=4, nthread=1)
    assert not seg.closed_form_muscles
    rng = np.random.default_rng(2)
    x = task.initial_state[seg.state_index][None]
    u = rng.uniform(0.2, 0.6, (1, 4, task.n_muscles))
    D, h, n = seg.linearize(x, u)[2], 1e-6, task.n_muscles
    for j in (0, n - 1):
        du = np.zeros_like(u)
        du[0, 2, j] = h
        numeric = (seg.run(x, u + du)[0] - seg.run(x, u - du)[0])[0] / (2 * h)
        assert np.abs(numeric[: seg.nq + seg.nv]).max() > 0  # the excitation reaches the joints
        np.testing.assert_allclose(D[0, :, seg.nx + 2 * n + j], numeric, rtol=0, atol=1e-5 * np.abs(numeric).max())
    seg.close()
    rk4 = TossTask(muscle="rigid", duration=0.04, integrator="RK4").compile()
    seg = Segments(rk4, block=4, nthread=1)
    with pytest.raises(ValueError, match="RK4"):
        seg.linearize(rk4.initial_state[seg.state_index][None], u)
    seg.close()


def test_interpolated_transition_derivatives_cost_a_fraction():
    """hold = 10 differences the joint rows at every tenth step and the segment's last (5 of 40) and
    interpolates them in between: the same outputs, exact after the first step, close to every step's
    (within 10% while the muscles activate from rest) but not equal; a segment that reaches a joint
    stop (the first: the elbow at step 39) is differenced at every step."""
    task = TossTask(muscle="rigid", duration=0.04).compile()
    seg = Segments(task, block=4, nthread=1)
    rng = np.random.default_rng(4)
    x = np.tile(task.initial_state[seg.state_index], (3, 1))
    u = rng.uniform(0.1, 0.7, (3, 4, task.n_muscles))
    q = seg.simulate(x, u)[..., seg._qpos]
    assert (q[0] < seg._stop_lo).any() and not (q[1:] < seg._stop_lo).any() and not (q > seg._stop_hi).any()
    before = seg.steps_run
    exact = seg.linearize(x, u)
    exact_steps, before = seg.steps_run - before, seg.steps_run
    held = seg.linearize(x, u, hold=10)
    held_steps = seg.steps_run - before
    rollout = 3 * seg.n_steps  # the nominal segments, simulated by both
    assert (held_steps - rollout) * 3 * seg.n_steps == (exact_steps - rollout) * (seg.n_steps + 2 * 5)
    for a, b in zip(exact[:2], held[:2]):
        np.testing.assert_array_equal(a, b)  # the same outputs
    np.testing.assert_allclose(held[3][:, 0], exact[3][:, 0], rtol=1e-12, atol=1e-15)  # after one step
    np.testing.assert_array_equal(held[2][0], exact[2][0])
    for b in (1, 2):
        error = np.linalg.norm(held[2][b] - exact[2][b]) / np.linalg.norm(exact[2][b])
        assert 0 < error < 0.1
    with pytest.raises(ValueError, match="hold"):
        seg.linearize(x, u, hold=0)
    seg.close()


def test_a_solve_cut_by_ipopt_goes_on_from_its_point(monkeypatch):
    """A screen runs ``screen_iterations`` at most and its polish goes on from there; a problem's
    ``hold_steps`` sets its Jacobians (close to, not equal to, every step's). A solve that IPOPT ends
    without success (here: cut at 5 iterations) goes on from its point, multipliers and barrier."""
    task = SHORT.compile()
    settings = replace(FAST, spline=True, n_guesses=1)
    guess = multistart.initial_guesses(task, settings, RolloutEngine(task))[0]
    run = multistart.solve_guess(task, settings, guess, nthread=1)
    assert run.polished and run.screen.iterations == min(settings.screen_iterations, run.ipopt.n_iter)
    assert run.stalled or run.ipopt.success or run.ipopt.n_iter == settings.max_iter

    sp = SplineParameterization(task)
    held = MultipleShooting(task, 4, sp, hold_steps=10, nthread=1)
    exact = MultipleShooting(task, 4, sp, nthread=1)
    S = multistart._node_states(held, sp.excitations(sp.static_params())[0])
    z = held.pack(S, None, sp.static_params() + 0.05)
    approximate, every_step = held.jacobian(z), exact.jacobian(z)
    assert not np.array_equal(approximate, every_step)
    assert np.linalg.norm(approximate - every_step) < 2e-2 * np.linalg.norm(every_step)
    held.close()
    exact.close()

    calls = []
    real = multistart.solve_ipopt

    def cut_first(problem, z0, lb, ub, cl, cu, options, multipliers=None):
        calls.append((z0.copy(), dict(options), multipliers))
        result = real(problem, z0, lb, ub, cl, cu, options | ({"max_iter": 5} if len(calls) == 1 else {}),
                      multipliers=multipliers)
        results.append(result)
        return result

    results = []
    monkeypatch.setattr(multistart, "solve_ipopt", cut_first)
    cut = multistart.solve_guess(task, settings, guess, nthread=1)
    assert results[0].status_name == "Maximum_Iterations_Exceeded"
    assert len(calls) >= 2 and calls[1][1]["max_iter"] == settings.max_iter - 5
    # The continuation starts where the cut solve ended, from its multipliers.
    np.testing.assert_array_equal(calls[1][0], results[0].x)
    assert calls[1][2] is results[0] and calls[1][1]["warm_start_init_point"] == "yes"
    assert calls[1][1]["mu_init"] == results[0].mu > 0  # where the barrier parameter had got to
    assert calls[0][2] is None and "warm_start_init_point" not in calls[0][1]
    assert cut.screen.iterations == 5 < cut.ipopt.n_iter and cut.chosen.record["feasible"]


def test_a_screen_cut_at_its_limit_is_polished_on_from_there():
    """A screen stops at ``screen_iterations`` (IPOPT stopped by the callback); its polish continues
    from that point to a feasible replay."""
    task = SHORT.compile()
    settings = replace(FAST, spline=True, n_guesses=1, screen_iterations=10)
    guess = multistart.initial_guesses(task, settings, RolloutEngine(task))[0]
    screened = multistart.screen_guess(task, settings, guess, nthread=1)
    assert screened.record.iterations == 10 and not screened.snapshot["stalled"]
    assert screened.ipopt.status_name == "User_Requested_Stop"
    run = multistart.polish_guess(task, settings, screened, nthread=1)
    assert run.ipopt.n_iter > 10 and run.chosen.record["feasible"]


# ---- the compliant muscle (the default) -----------------------------------------------------
def test_short_compliant_references_replay_their_objective_and_are_feasible(tmp_path):
    """Solved into a fresh cache (tmp_path), so the solve itself is checked, never a cache entry."""
    task = TossTask(duration=0.2)
    assert task.muscle == "thelen"
    settings = replace(FAST, fit_free_round=False, **SHORT_REFERENCE)  # four guesses each, confirmed or not
    spline = reference(task, replace(settings, spline=True), tmp_path, workers=1)
    free = reference(task, settings, tmp_path, workers=1)
    assert not spline.from_cache and free.result.extra["warm_start"]["from_cache"]
    for ref, kind in ((spline, "spline"), (free, "free")):
        _check_replay(ref)
        assert ref.result.extra["spread"]["n"] == settings.n_guesses + (ref is free)
        assert ref.result.objective_mps == pytest.approx(FROZEN["thelen", kind], rel=FROZEN_TOL)
        assert ref.result.extra["max_defect"] <= ITERATE_TOL
        assert ref.rollouts.fiber_length.shape[-1] == task.compile().n_muscles
    assert free.result.objective_mps >= spline.result.objective_mps - 1e-9


@pytest.mark.parametrize("differences, tol", [("central", 1e-2), ("forward", 0.3)])
def test_compliant_segment_jacobians_against_differences_of_the_segment_map(differences, tol):
    """The compliant fibre's step is stiff and curved (Thelen's force-velocity slope halves within
    FV_BLEND of isometric): the chained one-step derivatives of a 10-ms segment agree with central
    differences of the whole segment to 0.4 % with central transition differences (measured 0.09
    to 0.40 %), but only to 1 to 25 % with forward ones (measured 1.3, 1.3 and 24.8 %, the largest
    the elbow's velocity against DeltAnt's fibre length; docs/decisions.md: the references converge
    either way)."""
    task = TossTask(duration=0.07).compile()
    engine = RolloutEngine(task)
    rng = np.random.default_rng(3)
    exc = rng.uniform(0.1, 0.4, (task.n_controls, task.n_muscles))
    _, state, _ = engine.raw(exc[None])
    seg = Segments(task, block=1, nthread=1, centered=differences == "central")
    assert not seg.closed_form_muscles
    errors = []
    for k in (19, 29, 49):
        x = state[0, k][seg.state_index][None]
        u = exc[(k + 1) // 10][None, None]
        D = seg.linearize(x, u)[2][0, :, : seg.nx]
        numeric = np.stack([(seg.run(x + e, u)[0] - seg.run(x - e, u)[0])[0] / 2e-6
                            for e in 1e-6 * np.eye(seg.nx)], axis=1)
        errors.append(np.abs(D - numeric).max() / np.abs(numeric).max())
    assert max(errors) < tol
    if differences == "forward":
        assert max(errors) > 1e-2  # so that the central check above is the stronger claim
    seg.close()
    engine.close()


# ---- the full references --------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.parametrize("spline", [True, False])
def test_full_arm28_references(spline, tmp_path_factory):
    cache = tmp_path_factory.getbasetemp() / "full-reference"
    ref = reference(TossTask(), ReferenceSettings(spline=spline), cache)
    _check_replay(ref)  # docs/results.md's table: (b) 9e-9, (a) 9e-8
    assert ref.result.extra["spread"]["n"] >= 5
    if spline:
        assert ref.params.shape == (32,)


def test_machine_speed_times_a_derivative_and_a_rollout():
    from optim.reference.bench import machine_speed

    speed = machine_speed(SHORT.compile(), calls=20, rollouts=2)
    assert set(speed) == {"transition_derivative_us", "toss_rollout_ms"}
    assert all(np.isfinite(v) and v > 0 for v in speed.values())


@pytest.mark.slow
def test_bench_reference_reports_both_times():
    from optim.reference.bench import bench_reference

    out = bench_reference("arm28", ReferenceSettings(n_guesses=2))
    for key in ("spline_b", "free_a"):
        assert out[key]["wall_s"] > 0 and out[key]["feasible"]
        assert out[key]["replay_relative_error"] <= REPLAYS_TO and isinstance(out[key]["confirmed"], bool)
        n = out[key]["guesses"]
        assert len(out[key]["per_guess_iterations"]) == len(out[key]["per_guess_search_wall_s"]) == n
        assert 0 < out[key]["seconds_per_iteration"] < max(out[key]["per_guess_wall_s"])


def test_a_reference_folder_is_a_controller_for_evaluate(short, tmp_path):
    """Written with its config, a reference replays through ``predkin evaluate`` to its objective,
    exactly: (b) from its knots, (a) from excitations.npy (trajectory.csv holds 10 digits)."""
    from agents.evaluate import evaluate
    from optim.reference.cache import write_reference_run

    for ref in short[1:]:
        folder = tmp_path / ref.path.name
        write_reference_run(folder, ref)
        for source in (folder, ref.path):
            replayed = evaluate(source, out=tmp_path / f"{source.name}-{source.parent.name}-evaluated")
            assert replayed.feasible
            assert replayed.objective_mps == ref.result.objective_mps


def test_a_start_on_a_bound_is_held_to_the_bound_not_the_margin_at_first():
    """A start on a bound (Arm26 in its own default pose, elbow 0, the hyperextension limit): while
    the activations build up the arm cannot leave it by the margin whatever the controls, so for
    START_WINDOW_S the bound applies. A start off the bounds (the task's 20 deg) gets the margin."""
    from optim.reference.nlp import START_WINDOW_S

    for options, relaxed in (({"model": "arm26", "start_pose": {"r_elbow_flex": 0.0}}, True),
                             ({"model": "arm26"}, False), ({"model": "arm28"}, False)):
        task = TossTask(**options, muscle="rigid", duration=0.2).compile()
        elbow = task.model.joint("r_elbow_flex").qposadr[0]
        nodes = round(START_WINDOW_S / task.task.control_dt)
        start = 0.0 if relaxed else 1e-6
        for sharpness in (None, PATH_SHARPNESS):
            problem = MultipleShooting(task, margin=1e-6, path_sharpness=sharpness)
            lb, _, cl, cu = problem.bounds()
            node = (lb[: problem.off_c] * problem.scale[: problem.off_c]).reshape(problem.N, -1)[:, elbow]
            assert np.all(node[nodes:] == 1e-6) and np.all(node[:nodes] == start)
            path_lo, path_hi = cl[problem.n_def: problem.row_end], cu[problem.n_def: problem.row_end]
            steps = nodes * problem.n_sub  # the window's segments: a row per inner step
            assert np.all(path_lo[: steps * problem.nq].reshape(steps, -1)[:, elbow] == start)
            if sharpness is None:
                assert problem.n_path == problem.N * problem.n_sub * problem.nq
                assert np.all(path_lo.reshape(-1, problem.nq)[steps:, elbow] == 1e-6)
            else:  # then per segment and coordinate: smooth max <= hi, smooth min >= lo + margin
                rows = (problem.N - nodes) * 2 * problem.nq
                assert problem.n_path == steps * problem.nq + rows
                smooth_lo = path_lo[steps * problem.nq:].reshape(-1, 2, problem.nq)
                smooth_hi = path_hi[steps * problem.nq:].reshape(-1, 2, problem.nq)
                assert np.all(smooth_lo[:, 1, elbow] == 1e-6) and np.all(smooth_lo[:, 0] == -np.inf)
                assert np.all(smooth_hi[:, 1] == np.inf) and np.all(np.isfinite(smooth_hi[:, 0, elbow]))
            problem.close()


def test_the_smooth_path_bounds_are_conservative_and_tight():
    """The smooth max of a segment's angles is >= their max (a feasible row keeps every step in
    range) and at most log(n_sub) / rho above it; likewise the smooth min below the min."""
    task = TossTask(muscle="rigid", duration=0.2).compile()
    problem = MultipleShooting(task, block=4)
    q = np.random.default_rng(1).uniform(-1.0, 2.0, (problem.N, problem.n_sub, problem.nq))
    values, _ = problem._path(q)
    smooth_max, smooth_min = values[:, : problem.nq], values[:, problem.nq: 2 * problem.nq]
    slack = np.log(problem.n_sub) / PATH_SHARPNESS
    assert np.all(smooth_max >= q.max(axis=1)) and np.all(smooth_max <= q.max(axis=1) + slack)
    assert np.all(smooth_min <= q.min(axis=1)) and np.all(smooth_min >= q.min(axis=1) - slack)
    np.testing.assert_array_equal(values[:, 2 * problem.nq:], q.reshape(problem.N, -1))
    problem.close()


def test_only_the_node_angles_are_bounded():
    """Node velocities and activations are free variables (the simulator clamps the activations at
    the first step); the angles keep their ranges at every node."""
    task = TossTask(muscle="rigid", duration=0.2).compile()
    problem = MultipleShooting(task, block=4)
    lb, ub, _, _ = problem.bounds()
    lo = (lb[: problem.off_c] * problem.scale[: problem.off_c]).reshape(problem.N, problem.nx)
    hi = (ub[: problem.off_c] * problem.scale[: problem.off_c]).reshape(problem.N, problem.nx)
    assert np.all(np.isfinite(lo[:, : problem.nq])) and np.all(np.isfinite(hi[:, : problem.nq]))
    assert np.all(lo[:, problem.nq:] == -np.inf) and np.all(hi[:, problem.nq:] == np.inf)
    problem.close()
