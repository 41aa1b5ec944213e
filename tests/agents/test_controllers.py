"""Controller kinds for evaluate/render: spline run folders, trajectory runs, excitation files."""
import json

import numpy as np
import pytest

from agents.cli import main
from agents.evaluate import evaluate_controller, load_controller
from optim.result import RunResult, write_config, write_run
from optim.spline import SplineParameterization


@pytest.fixture(scope="module")
def spline_run(tmp_path_factory, arm28):
    from envs.rollout import RolloutEngine

    out = tmp_path_factory.mktemp("run")
    sp = SplineParameterization(arm28)
    params = np.random.default_rng(4).uniform(0.05, 0.4, sp.n_params)
    rollouts = RolloutEngine(arm28).simulate(sp.excitations(params))
    write_config(out, "cmaes", arm28, {"knots": 5})
    result = RunResult.from_rollout("cmaes", arm28, rollouts, seed=3, n_rollouts=100, wall_s=1.5, status="test",
                                    params=params.tolist())
    write_run(out, result, arm28, rollouts)
    return out, rollouts.metrics.objective[0]


def test_params_run_folder_replays_to_the_same_objective(spline_run):
    out, objective = spline_run
    controller = load_controller(out)
    assert controller.kind == "params" and controller.method == "cmaes" and controller.n_rollouts == 100
    evaluation = evaluate_controller(controller)
    assert evaluation.result.objective_mps == pytest.approx(objective, abs=1e-12)
    assert load_controller(out / "result.json").kind == "params"


def test_trajectory_and_excitation_files(spline_run, tmp_path):
    out, objective = spline_run
    traj = load_controller(out, kind="trajectory")
    # trajectory.csv holds 10 significant digits
    assert evaluate_controller(traj).result.objective_mps == pytest.approx(objective, abs=1e-8)
    sto = load_controller(out / "trajectory_controls.sto")
    assert sto.kind == "excitations" and sto.task.model == "arm28"
    # the .sto holds 8-digit excitations: the same toss within that precision
    assert evaluate_controller(sto).result.objective_mps == pytest.approx(objective, abs=1e-4)


def test_unknown_controllers_are_rejected(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("time,Foo\n0,1\n")
    with pytest.raises(ValueError, match="name the muscles of no model"):
        load_controller(bad)
    with pytest.raises(FileNotFoundError, match="missing does not exist"):
        load_controller(tmp_path / "missing")
    with pytest.raises(ValueError, match="unknown controller kind"):
        load_controller(bad, kind="rocket")


def test_several_controllers_are_each_evaluated_into_their_own_folder(spline_run, tmp_path, capsys, local_ray):
    """Each controller a unit, into its default folder; serially and on Ray the same records; every
    controller is checked before any runs."""
    import shutil

    from agents.evaluate import evaluate_all

    out, objective = spline_run
    runs = [tmp_path / "one", tmp_path / "two"]
    for run in runs:
        shutil.copytree(out, run, ignore=shutil.ignore_patterns("evaluate*"))
    assert main(["evaluate", *map(str, runs)]) == 0
    records = [json.loads((run / "evaluate" / "result.json").read_text()) for run in runs]
    assert [r["objective_mps"] for r in records] == [pytest.approx(objective, abs=1e-12)] * 2
    on_ray = evaluate_all([str(run) for run in runs], executor=local_ray, overwrite=True)
    assert [o.value.objective_mps for o in on_ray] == [r["objective_mps"] for r in records]
    capsys.readouterr()
    assert main(["evaluate", str(runs[0]), str(tmp_path / "missing")]) == 2
    assert "missing does not exist" in capsys.readouterr().err
    assert main(["evaluate", *map(str, runs), "--out", str(tmp_path / "both")]) == 2
    assert "--out names the folder of one evaluation" in capsys.readouterr().err
    assert not (tmp_path / "both").exists()


def test_evaluate_and_render_commands(spline_run, tmp_path, capsys):
    out, objective = spline_run
    assert main(["evaluate", str(out), "--out", str(tmp_path / "eval")]) == 0
    record = json.loads((tmp_path / "eval" / "result.json").read_text())
    assert record["objective_mps"] == pytest.approx(objective, abs=1e-12)
    assert main(["render", str(out), "--out", str(tmp_path / "toss.gif"), "--width", "64", "--height", "48",
                 "--every", "50"]) == 0
    assert (tmp_path / "toss.gif").stat().st_size > 0
    capsys.readouterr()
    assert main(["render", str(out), "--out", str(tmp_path / "toss.avi")]) == 2
    assert "video file must end in .gif or .mp4, got toss.avi" in capsys.readouterr().err


@pytest.mark.parametrize("n_knots, n_params, message", [
    (5, 24, "24 parameters, but its run's 5-knot spline over 8 muscles has 32"),
    (4, 32, "32 parameters, but its run's 4-knot spline over 8 muscles has 24"),
    (4, 24, None)])
def test_a_params_run_is_read_with_its_own_knots(tmp_path, arm28, n_knots, n_params, message):
    """The spline's knots come from the run's config, not from how many numbers result.json holds."""
    from envs.rollout import RolloutEngine

    sp = SplineParameterization(arm28, n_knots=n_knots if n_params == 8 * (n_knots - 1) else 5)
    params = np.random.default_rng(1).uniform(0.05, 0.4, sp.n_params)
    rollouts = RolloutEngine(arm28).simulate(sp.excitations(params))
    write_config(tmp_path, "cmaes", arm28, {"n_knots": n_knots})
    write_run(tmp_path, RunResult.from_rollout("cmaes", arm28, rollouts, seed=0, n_rollouts=1, wall_s=0.1,
                                               status="test", params=params[:n_params].tolist()), arm28, rollouts)
    if message is None:
        controller = load_controller(tmp_path)
        assert controller.extra["n_knots"] == n_knots
        assert evaluate_controller(controller).result.objective_mps == pytest.approx(rollouts.metrics.objective[0],
                                                                                      abs=1e-12)
    else:
        with pytest.raises(ValueError, match=message):
            load_controller(tmp_path)
