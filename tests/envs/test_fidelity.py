"""The compliant Arm28 and Arm26 against OpenSim 4.6 on the same definition: the fidelity targets.

Targets (the judge is OpenSim): tendon force per muscle within 2 % of its RMS and net joint muscle
torques within 3 % along OpenSim's own motion (``forces_along``), joint angles within 3 deg RMS
over the 2-s toss, and the static-pose activations hold the start pose in OpenSim (drift below
1 deg over 0.5 s). Measured values are stated per test.
"""
import numpy as np
import opensim  # noqa: F401  (CI installs it: a missing judge must fail, not skip)
import pytest

from envs.opensim_model import forward_simulate_opensim
from envs.rollout import RolloutEngine
from envs.task import TossTask
from envs.validate_opensim import Case, compare_case

pytestmark = pytest.mark.opensim


@pytest.fixture(scope="module")
def compliant28():
    task = TossTask(model="arm28", muscle="thelen").compile()
    with RolloutEngine(task, nthread=1) as engine:
        yield task, engine


@pytest.mark.parametrize("case", ["const:0.5", "random:1"])
def test_forces_torques_and_angles_follow_opensim(compliant28, case):
    """Measured: const:0.5 forces 0.03 %, torques 0.68 / 0.01 %, angles 0.02 deg; random:1 forces
    0.04 %, torques 0.6 / 0.01 %, angles 0.94 deg."""
    task, engine = compliant28
    result, _, _ = compare_case(task, engine, Case.parse(case), timing_repeats=1)
    assert max(result.force_rms_pct.values()) < 2.0
    assert max(result.torque_rms_pct.values()) < 3.0
    assert max(result.rms_deg.values()) < 3.0


def test_activation_below_its_minimum_follows_opensim():
    """Every muscle at zero excitation for 0.8 s, then a ramp to 0.4: OpenSim's activation state
    falls below the minimum activation and the force waits for it to climb back. predkin, with
    OpenSim's abrupt switch, follows (measured: activations within 0.0008, angles 0.009 / 0.026 deg
    RMS; with the state clamped at the minimum, as MuJoCo's muscle clamps it: 0.019 and 0.37 deg)."""
    task = TossTask(model="arm28", muscle="thelen", tausmooth=0.0).compile()
    t = task.control_times[:-1, None]
    exc = np.where(t < 0.8, 0.0, np.minimum(0.4, 0.5 * (t - 0.8))) * np.ones(task.n_muscles)
    with RolloutEngine(task, nthread=1) as engine:
        mj = engine.simulate(exc[None])
    os_run = forward_simulate_opensim(task, exc)
    assert np.abs(mj.activation[0] - os_run.activation).max() < 0.003
    assert np.degrees(np.sqrt(np.mean((mj.q[0] - os_run.q) ** 2, axis=0))).max() < 0.1


@pytest.mark.parametrize("case", ["random:0", "random:2"])
def test_arm26_follows_opensim_off_its_path_glitches(case):
    """Arm26's long heads follow OpenSim's own tabulated paths. OpenSim's motion in random:0 crosses
    the glitch of TRIlong's path at -16.6 deg twice (at 0.926 and 1.452 s; OpenSim's tendon force
    spikes and then goes slack for tens of milliseconds), which predkin's table bridges; away from
    the crossings forces and torques follow OpenSim (measured: random:0 forces 0.04 %, torques 0.03
    / 0.22 %, angles 0.69 / 0.36 deg; random:2 forces 0.03 %, torques 0.10 / 0.13 %, angles 0.13 /
    0.27 deg)."""
    task = TossTask(model="arm26", muscle="thelen").compile()
    with RolloutEngine(task, nthread=1) as engine:
        result, _, _ = compare_case(task, engine, Case.parse(case), timing_repeats=1)
    assert set(result.glitch_crossings) == {"TRIlong"}
    if case == "random:0":
        np.testing.assert_allclose(result.glitch_crossings["TRIlong"], [0.926, 1.452], atol=0.002)
        assert max(result.force_rms_pct.values()) > 5.0  # the glitch, as OpenSim has it
    assert max(result.force_rms_pct_off_glitches.values()) < 2.0
    assert max(result.torque_rms_pct_off_glitches.values()) < 3.0
    assert max(result.rms_deg.values()) < 3.0


@pytest.mark.parametrize("model", ["arm28", "arm26"])
def test_static_pose_holds_in_opensim(model):
    """predkin's static-pose activations, held in OpenSim for 0.5 s, keep the pose (measured: Arm28
    1.2e-5 deg, its deltoids on OpenSim's own paths; Arm26 0.05 deg, its long heads on OpenSim's
    paths, its cylinder-wrapped muscles on MuJoCo's own cylinder)."""
    task = TossTask(model=model, muscle="thelen", duration=0.5).compile()
    run = forward_simulate_opensim(task, task.static_excitations())
    assert np.degrees(np.abs(run.q - run.q[0]).max()) < 1.0


def test_a_run_is_judged_by_opensim_too(tmp_path):
    """``evaluate --simulator opensim`` replays a run in OpenSim and writes the same record, with
    predkin's objective and the joint-angle difference beside it; a CMA-ES toss on the compliant
    model keeps its feasibility and its objective within 3 % (measured on a 600-rollout run: 4.395
    m/s in predkin, 4.351 in OpenSim, 0.6 / 0.7 deg RMS apart)."""
    import json

    from agents.cli import main

    run = tmp_path / "cmaes"
    assert main(["optimize", "--method", "cmaes", "--max-rollouts", "600", "--muscle", "thelen", "--seed", "0",
                 "--out", str(run)]) == 0
    assert main(["evaluate", str(run), "--simulator", "opensim"]) == 0
    record = json.loads((run / "evaluate_opensim" / "result.json").read_text())
    extra = record["extra"]
    assert extra["simulator"] == "opensim" and extra["predkin_muscle"] == "thelen"
    assert record["feasible"] == extra["predkin_feasible"]
    assert abs(record["objective_mps"] - extra["predkin_objective_mps"]) <= 0.03 * abs(extra["predkin_objective_mps"])
    assert max(extra["joint_angle_rms_deg_vs_predkin"].values()) < 3.0
    assert (run / "evaluate_opensim" / "trajectory.mot").exists()


def test_several_runs_are_replayed_in_opensim_side_by_side(tmp_path):
    """Two controllers, two OpenSim replays in a pool of processes (OpenSim is single-threaded),
    each into its own folder, to the same record."""
    import json
    import shutil

    from agents.cli import main
    from optim.result import RunResult, write_config, write_run
    from optim.spline import SplineParameterization

    task = TossTask(duration=0.2, muscle="thelen").compile()
    params = np.full(SplineParameterization(task).n_params, 0.3)
    rollouts = RolloutEngine(task).simulate(SplineParameterization(task).excitations(params))
    runs = [tmp_path / "one", tmp_path / "two"]
    write_config(runs[0], "cmaes", task, {"knots": 5})
    write_run(runs[0], RunResult.from_rollout("cmaes", task, rollouts, seed=0, n_rollouts=1, wall_s=0.0,
                                              status="test", params=params.tolist()), task, rollouts)
    shutil.copytree(runs[0], runs[1])
    assert main(["evaluate", *map(str, runs), "--simulator", "opensim"]) == 0
    records = [json.loads((run / "evaluate_opensim" / "result.json").read_text()) for run in runs]
    assert records[0]["extra"]["simulator"] == "opensim" and records[0]["objective_mps"] == records[1]["objective_mps"]
    assert abs(records[0]["objective_mps"] - records[0]["extra"]["predkin_objective_mps"]) < 0.05


def test_export_osim_writes_the_tasks_model(tmp_path):
    from agents.cli import main

    path = tmp_path / "arm28.osim"
    assert main(["export-osim", "--stop-margin", "3", "--out", str(path)]) == 0
    model = opensim.Model(str(path))
    model.initSystem()
    stops = [model.getForceSet().get(i) for i in range(model.getForceSet().getSize())
             if model.getForceSet().get(i).getConcreteClassName() == "CoordinateLimitForce"]
    assert len(stops) == 2 and model.getMuscles().getSize() == 8
    elbow = opensim.CoordinateLimitForce.safeDownCast(model.getForceSet().get("r_elbow_flex_stop"))
    assert elbow.get_lower_limit() == pytest.approx(-3.0)
