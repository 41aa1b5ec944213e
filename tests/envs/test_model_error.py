"""The model-error set of a robust task (``TossTask.model_error``): its models, worst-case metrics
in the engine and the shooting problem, domain randomisation in the env, and collocation, which
refuses it (the robust multiple-shooting reference: tests/optim/test_reference.py)."""
import json

import numpy as np
import pytest

from agents.cli import build_parser
from envs.rollout import RolloutEngine
from agents.cli.options import task_from_args
from envs.task import TossTask
from envs.toss_env import ArmTossEnv
from optim.problem import ProblemOptions, ShootingProblem

SHORT = dict(duration=0.3, muscle="rigid")


@pytest.fixture(scope="module")
def robust():
    return TossTask(model_error=0.02, **SHORT).compile()


@pytest.fixture(scope="module")
def nominal():
    return TossTask(**SHORT).compile()


def test_the_set_holds_the_abrupt_switch_and_weaker_and_stronger_muscles(robust, nominal):
    assert list(nominal.variants) == ["nominal"]
    assert list(robust.variants) == ["nominal", "abrupt_switch", "weaker", "stronger"]
    n = robust.n_muscles
    base = robust.variants["nominal"]
    assert base is robust.model
    np.testing.assert_array_equal(robust.variants["abrupt_switch"].actuator_dynprm[:n, 2], 0.0)
    assert np.all(base.actuator_dynprm[:n, 2] == robust.task.tausmooth)
    for name, scale in (("weaker", 0.98), ("stronger", 1.02)):
        m = robust.variants[name]
        np.testing.assert_allclose(m.actuator_gainprm[:n, 2], scale * base.actuator_gainprm[:n, 2], rtol=1e-15)
        np.testing.assert_array_equal(m.actuator_dynprm, base.actuator_dynprm)
    # Without a smooth switch the abrupt one is the nominal model: no duplicate.
    assert list(TossTask(model_error=0.02, tausmooth=0.0, **SHORT).compile().variants) == ["nominal", "weaker", "stronger"]


def test_the_compliant_muscles_scale_their_max_isometric_force():
    task = TossTask(model_error=0.05, duration=0.3).compile()
    n, base = task.n_muscles, task.model
    np.testing.assert_allclose(task.variants["stronger"].actuator_biasprm[:n, 0], 1.05 * base.actuator_biasprm[:n, 0],
                               rtol=1e-15)
    np.testing.assert_array_equal(task.variants["stronger"].actuator_biasprm[:n, 1:], base.actuator_biasprm[:n, 1:])


@pytest.mark.parametrize("bad", [-0.01, 0.5, float("nan"), "0.1", True])
def test_bad_model_errors_are_refused(bad):
    with pytest.raises(ValueError, match="model_error must be a number in"):
        TossTask(model_error=bad, **SHORT).compile()


def test_the_engine_reports_the_worst_case_and_the_nominal_trajectory(robust, nominal):
    exc = np.random.default_rng(3).uniform(0, 1, (4, robust.n_controls, robust.n_muscles))
    with RolloutEngine(robust) as engine, RolloutEngine(nominal) as plain:
        ours, theirs = engine.simulate(exc), plain.simulate(exc)
    np.testing.assert_array_equal(ours.q, theirs.q)
    per = ours.variant_metrics
    np.testing.assert_array_equal(per["nominal"].objective, theirs.metrics.objective)
    stacked = np.array([m.objective for m in per.values()])
    assert not np.allclose(stacked, stacked[0])  # the variants move differently
    np.testing.assert_array_equal(ours.metrics.objective, stacked.min(axis=0))
    for name in robust.constraint_names:
        np.testing.assert_array_equal(ours.metrics.constraints[name],
                                      np.min([m.constraints[name] for m in per.values()], axis=0))
    np.testing.assert_array_equal(ours.metrics.feasible, np.all([m.feasible for m in per.values()], axis=0))
    assert theirs.variant_metrics is None


def test_the_shooting_problem_stacks_every_variants_rows(robust, nominal):
    one, four = ShootingProblem(nominal), ShootingProblem(robust)
    try:
        assert four.m == 4 * one.m
        assert four.constraint_names[0] == "hand_anterior@nominal" and four.constraint_names[-1].endswith("@stronger")
        X = np.random.default_rng(4).uniform(0, 1, (3, one.n))
        a, b = one.evaluate(X), four.evaluate(X)
        np.testing.assert_array_equal(b.constraints[:, : one.m], a.constraints)
        np.testing.assert_array_equal(four.worst_rows(b.constraints),
                                      b.constraints.reshape(3, 4, one.m).min(axis=1))
        assert np.all(b.objective <= a.objective)
        assert (one.n_rollouts, four.n_rollouts) == (3, 12)
        for i in range(3):
            assert b.objective[i] == four.engine.simulate(four.spline.excitations(X[i])).metrics.objective[0]
    finally:
        one.close()
        four.close()
    with pytest.raises(ValueError, match="difference='transition' takes one model"):
        ShootingProblem(robust, ProblemOptions(difference="transition"))


def test_the_env_draws_one_variant_per_episode():
    env = ArmTossEnv(task=TossTask(model_error=0.02, **SHORT))
    seen = []
    for seed in range(12):
        env.reset(seed=seed)
        done = False
        while not done:
            _, _, done, _, info = env.step(np.full(env.task.n_muscles, 0.3))
        seen.append(info["variant"])
        assert env.model is env.task.variants[info["variant"]]
    assert set(seen) == set(env.task.variants)
    env.reset(seed=5)
    first = env.variant
    env.reset(seed=5)
    assert env.variant == first


def test_collocation_refuses_a_robust_task(robust):
    from optim.arm_collocation import toss_problem

    with pytest.raises(ValueError, match="collocation optimises one model"):
        toss_problem(robust)


def test_the_flag_sets_the_task_option():
    args = build_parser().parse_args(["simulate", "--constant", "0.2", "--model-error", "0.01"])
    assert task_from_args(args).model_error == 0.01


def test_the_registered_env_takes_the_model_error():
    import gymnasium as gym

    import envs  # noqa: F401  (registers the ids)

    env = gym.make("Arm28Toss-v0", model_error=0.03)
    assert env.unwrapped.task.task.model_error == 0.03
    assert len(env.unwrapped.task.variants) == 4
    env.close()


def test_evaluate_judges_a_run_on_the_model_error_set(tmp_path, capsys):
    from agents.cli import main as predkin

    run = tmp_path / "run"
    assert predkin(["simulate", "--constant", "0.3", "--muscle", "rigid", "--out", str(run)]) == 0
    assert predkin(["evaluate", str(run), "--model-error", "0.02", "--out", str(tmp_path / "judged")]) == 0
    record = json.loads((tmp_path / "judged" / "result.json").read_text())
    assert set(record["variants"]) == {"nominal", "abrupt_switch", "weaker", "stronger"}
    assert record["objective_mps"] == min(v["objective_mps"] for v in record["variants"].values())
    nominal = json.loads((run / "result.json").read_text())
    assert record["variants"]["nominal"]["objective_mps"] == nominal["objective_mps"]
    assert predkin(["evaluate", str(run), "--model-error", "0.6", "--out", str(tmp_path / "bad")]) == 2
    assert "model_error must be a number in" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
