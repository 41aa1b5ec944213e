"""Shooting optimization: finite differences, the cached problem, every optimizer, resume."""
import json

import numpy as np
import pytest

from envs.task import TossTask
from optim.derivatives import finite_difference, stencil
from optim.problem import ProblemOptions, RolloutFailed, ShootingProblem, smooth_max


@pytest.fixture(scope="module")
def short_task():
    return TossTask(duration=0.5).compile()


@pytest.fixture()
def problem(short_task):
    p = ShootingProblem(short_task, ProblemOptions(constraints="sampled"))
    yield p
    p.close()


def _smooth(X):
    """f: R^3 -> R^2, row-wise, and its analytic Jacobian."""
    X = np.atleast_2d(X)
    return np.stack([np.sin(X[:, 0]) * X[:, 1] + X[:, 2] ** 3, np.exp(0.5 * X[:, 0]) - X[:, 1] * X[:, 2]], axis=1)


def _smooth_jacobian(x):
    return np.array([[np.cos(x[0]) * x[1], np.sin(x[0]), 3 * x[2] ** 2],
                     [0.5 * np.exp(0.5 * x[0]), -x[2], -x[1]]])


@pytest.mark.parametrize("x", [np.array([0.3, 0.5, 0.7]), np.array([0.0, 1.0, 0.5]), np.array([1.0, 0.0, 1.0])])
def test_differences_match_analytic_jacobian(x):
    exact = _smooth_jacobian(x)
    errors = {}
    for scheme in ("forward", "central"):
        for h in (1e-2, 1e-3):
            value, jac = finite_difference(_smooth, x, 0.0, 1.0, scheme, h)
            assert np.allclose(value, _smooth(x)[0])
            errors[scheme, h] = np.abs(jac - exact).max()
    assert errors["forward", 1e-3] < 1e-2 and errors["central", 1e-3] < 1e-5
    # first order vs second order, also one-sided at a bound
    assert errors["forward", 1e-2] / errors["forward", 1e-3] > 5
    assert errors["central", 1e-2] / errors["central", 1e-3] > 50


def test_stencil_sizes_and_bounds():
    n = 32
    lb, ub = np.zeros(n), np.ones(n)
    for x in (np.zeros(n), np.ones(n), np.full(n, 0.5), np.r_[np.zeros(16), np.ones(16)]):
        assert stencil(x, lb, ub, "forward", 1e-3).points.shape == (33, n)
        assert stencil(x, lb, ub, "central", 1e-3).points.shape == (65, n)
        for scheme in ("forward", "central"):
            points = stencil(x, lb, ub, scheme, 1e-3).points
            assert np.all(points >= lb) and np.all(points <= ub)
    with pytest.raises(ValueError, match="unknown difference scheme"):
        stencil(np.zeros(2), 0, 1, "backward")
    with pytest.raises(ValueError, match="does not fit"):
        stencil(np.zeros(2), 0, 1e-4, "central", 1e-3)


def test_smooth_max_bounds_the_maximum():
    rng = np.random.default_rng(0)
    values = rng.normal(size=(4, 500))
    top = values.max(axis=1)
    s = smooth_max(values, 0.01)
    assert np.all(s >= top) and np.all(s <= top + 0.01 * np.log(500))


def test_rollout_gradient_matches_central_with_tiny_step(short_task):
    x = ShootingProblem(short_task).spline.static_params() + 0.2
    coarse = ShootingProblem(short_task, ProblemOptions(constraints="smooth", difference="forward", step=1e-4))
    fine = ShootingProblem(short_task, ProblemOptions(constraints="smooth", difference="central", step=1e-6))
    g, ref = coarse.gradient(x), fine.gradient(x)
    assert np.linalg.norm(g - ref) <= 1e-2 * np.linalg.norm(ref)
    J, Jref = coarse.jacobian(x), fine.jacobian(x)
    assert np.linalg.norm(J - Jref) <= 1e-2 * np.linalg.norm(Jref)
    coarse.close(), fine.close()


@pytest.mark.parametrize("muscle, tol, rollouts", [("rigid", 1e-5, 26), ("thelen", 2e-3, 58)])
@pytest.mark.parametrize("form", ["sampled", "smooth", "minmax"])
def test_transition_derivatives_match_central_differences(form, muscle, tol, rollouts):
    """Chained one-step derivatives against central differences of whole rollouts with a tiny step, at a
    point where one muscle's spline dips below 0 and is clipped (its slope there must be 0). The
    rigid muscle's rows are closed form (1 + 2 nx rollouts' worth of steps); the compliant
    fibre's are MuJoCo's central differences of its stiff implicit step (1 + 2 (nx + nu); measured
    1.2e-3 apart)."""
    task = TossTask(duration=0.5, muscle=muscle).compile()
    exact = ShootingProblem(task, ProblemOptions(constraints=form, difference="transition"))
    fine = ShootingProblem(task, ProblemOptions(constraints=form, difference="central", step=1e-6))
    x = np.clip(exact.spline.static_params() + np.random.default_rng(3).uniform(0.0, 0.3, exact.n), 0, 1)
    x[:4] = [0.6, 0.0, 0.0, 0.5]  # muscle 0 undershoots between its zero knots
    assert (exact.spline.basis @ exact.spline.knots(x)[0])[:, 0].min() < -0.01
    g, ref = exact.gradient(x), fine.gradient(x)
    assert np.linalg.norm(g - ref) <= tol * np.linalg.norm(ref)
    J, Jref = exact.jacobian(x), fine.jacobian(x)
    assert np.linalg.norm(J - Jref) <= tol * np.linalg.norm(Jref)
    # the values are the engine's; the derivatives' steps are counted in rollouts
    assert exact.objective(x) == fine.objective(x)
    assert exact.n_rollouts == 1 + exact._transition.rollouts_per_call == rollouts and exact.n_engine_calls == 1
    exact.close(), fine.close()


def test_values_match_the_engine_and_are_cached(problem, short_task):
    x = problem.spline.static_params() + 0.1
    f = problem.objective(x)
    c = problem.constraints(x)
    assert problem.n_rollouts == 1 and problem.calls["objective"] == 1 and problem.calls["constraints"] == 1
    problem.objective(x.copy())  # the same bytes: no rollout
    assert problem.n_rollouts == 1 and problem.n_cache_hits >= 2 and problem.n_unique == 1
    ref = problem.engine.simulate(problem.spline.excitations(x)).metrics
    assert f == pytest.approx(-problem.options.objective_scale * ref.objective[0])
    assert c.shape == (1 + 2 * len(short_task.coordinates) * short_task.n_controls,)
    assert (c.min() >= 0) == bool(ref.feasible[0])
    problem.gradient(x)
    problem.jacobian(x)  # shares the gradient's batch
    assert problem.n_rollouts == 1 + problem.n and problem.n_engine_calls == 2
    assert problem.call_log == [("objective", 0), ("constraints", 0), ("objective", 0), ("gradient", 0),
                                ("jacobian", 0)]


def test_batch_evaluation_is_one_engine_call(problem):
    x0 = problem.spline.static_params()
    X = np.vstack([x0, x0 + 0.05, x0 + 0.1, x0 + 0.05])
    ev = problem.evaluate(X)
    assert problem.n_engine_calls == 1 and problem.n_rollouts == 3 and problem.n_unique == 3
    assert ev.objective[1] == ev.objective[3] and ev.constraints.shape == (4, problem.m)
    ref = problem.engine.simulate(problem.spline.excitations(X)).metrics
    assert np.allclose(ev.objective, ref.objective) and np.array_equal(ev.feasible, ref.feasible)
    assert np.allclose(ev.violation, ref.violation)


def test_constraint_forms_agree_on_feasibility(short_task):
    x0 = ShootingProblem(short_task).spline.static_params()
    X = np.clip(x0 + np.random.default_rng(1).normal(0, 0.3, (12, x0.size)), 0, 1)
    rows = {}
    for form in ("minmax", "sampled", "smooth"):
        p = ShootingProblem(short_task, ProblemOptions(constraints=form))
        ev = p.evaluate(X)
        rows[form] = ev.constraints.min(axis=1) >= 0
        if form != "smooth":
            assert np.array_equal(rows[form], ev.feasible)  # exact reformulations of the task's constraints
        p.close()
    assert np.all(rows["smooth"] <= rows["minmax"])  # the smooth maximum is conservative


@pytest.mark.parametrize("bad, message", [(np.zeros(31), "length 32"), (np.full(32, np.nan), "NaN or inf"),
                                          (np.r_[np.zeros(31), np.inf], "NaN or inf")])
def test_bad_parameter_vectors_raise(bad, message, short_task):
    p = ShootingProblem(short_task)
    for call in (p.objective, p.constraints, p.gradient, p.evaluate):
        with pytest.raises(ValueError, match=message):
            call(bad)
    assert p.n_rollouts == 0
    p.close()


def test_bad_options_raise(short_task):
    from optim.methods import run_method

    with pytest.raises(ValueError, match="unknown method"):
        run_method("newton", short_task)
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['sigma'\]"):
        run_method("cmaes", short_task, {"sigma": 0.1})
    with pytest.raises(ValueError, match="unknown constraint form"):
        ProblemOptions(constraints="soft")
    with pytest.raises(ValueError, match="popsize"):
        run_method("ipopt", short_task, {"popsize": 10})


def test_diverged_rollout_is_reported_not_cached_as_numbers(short_task, monkeypatch, tmp_path):
    import envs.rollout

    monkeypatch.chdir(tmp_path)  # pycma's augmented Lagrangian makes an (empty) outcmaes/ folder

    monkeypatch.setattr(envs.rollout, "MAX_JOINT_SPEED", 1.0)  # any brisk motion now counts as divergence
    p = ShootingProblem(short_task)
    calm, wild = p.spline.static_params(), np.ones(p.n)
    ev = p.evaluate(np.vstack([calm, wild]))
    assert list(ev.failed) == [False, True] and "divergence" in ev.failure[1]
    assert np.isnan(ev.objective[1]) and np.all(np.isnan(ev.constraints[1])) and np.isinf(ev.violation[1])
    assert np.isfinite(ev.objective[0]) and ev.feasible[0]
    rollouts = p.n_rollouts
    for call in (p.objective, p.constraints, p.gradient):
        with pytest.raises(RolloutFailed, match="divergence"):
            call(wild)
    assert p.n_rollouts == rollouts  # the failure itself is cached
    assert p.objective(calm) == pytest.approx(-p.options.objective_scale * ev.objective[0])
    assert p.best_feasible[0] == ev.objective[0]
    from optim.population import CMAES, CMAESOptions

    for handling in ("al", "penalty"):
        cma = CMAES(calm, p.lb, p.ub, 0, CMAESOptions(popsize=2, constraint_handling=handling))
        cma.ask()
        cma.tell(np.vstack([calm, wild]), ev, p)  # the failure becomes a finite penalty
        assert np.all(np.isfinite(cma.es.fit.fit))
    p.close()


# SLSQP's first steps leave the feasible set; how soon it returns depends on the machine's floating
# point (its path is chaotic): between 300 and 371 rollouts on the machines measured.
METHOD_BUDGETS = {"ipopt": 300, "slsqp": 600, "trust-constr": 300, "cmaes": 140, "pso": 100}


@pytest.mark.parametrize("method, difference", [(m, None) for m in METHOD_BUDGETS] + [("ipopt", "transition")])
def test_each_method_improves_on_the_static_start(method, difference, short_task, tmp_path):
    from optim.methods import run_method

    static = ShootingProblem(short_task)
    v0 = static.evaluate(static.spline.static_params()[None]).objective[0]
    static.close()
    options = {"max_rollouts": METHOD_BUDGETS[method], "seed": 1}
    if difference is not None:
        options["difference"] = difference
    result, best, history = run_method(method, short_task, options, tmp_path / method)
    assert result.feasible and result.objective_mps > v0 + 0.05, result
    assert result.n_rollouts <= METHOD_BUDGETS[method] + 2 * 32 + 1  # gradient methods: one iteration past
    if difference == "transition":
        assert result.extra["calls"]["gradient"] > 0 and result.n_rollouts > result.n_unique
    assert np.all(np.asarray(result.params) >= 0) and np.all(np.asarray(result.params) <= 1)
    assert best.metrics.objective[0] == result.objective_mps and history[-1, 0] == result.n_rollouts
    for name in ("config.json", "result.json", "history.csv", "convergence.png"):
        assert (tmp_path / method / name).exists()
    record = json.loads((tmp_path / method / "result.json").read_text())
    assert record["n_unique"] == result.n_unique and record["params"] == result.params
    if method == "ipopt":
        calls = result.extra["call_order"]["calls"]
        assert calls["objective"] >= result.n_unique - 1
        assert result.extra["ipopt_calls"]["objective"] == calls["objective"]
        assert (tmp_path / method / "ipopt_calls.csv").exists()


@pytest.mark.parametrize("method", ["cmaes", "pso"])
def test_population_methods_are_deterministic_by_seed(method, short_task):
    from optim.methods import run_method

    runs = [run_method(method, short_task, {"max_rollouts": 60, "seed": s, "popsize": 6})[0] for s in (3, 3, 4)]
    assert runs[0].params == runs[1].params and runs[0].objective_mps == runs[1].objective_mps
    assert runs[0].params != runs[2].params


@pytest.mark.parametrize("method", ["cmaes", "pso"])
def test_resume_equals_uninterrupted(method, short_task, tmp_path):
    from optim.population import CMAES, PSO, CMAESOptions, PSOOptions, read_checkpoint, run_population

    def fresh():
        p = ShootingProblem(short_task)
        x0 = p.spline.static_params()
        opt = (CMAES(x0, p.lb, p.ub, 5, CMAESOptions(popsize=6)) if method == "cmaes"
               else PSO(x0, p.lb, p.ub, 5, PSOOptions(popsize=6)))
        return p, opt

    def outcome(p):
        best = [None if b is None else (b[0], b[1].tolist()) for b in (p.best_feasible, p.best_any)]
        history = np.nan_to_num(np.asarray(p.history), nan=-1.0).tolist()  # NaN: no feasible point yet
        return best, history, p.n_rollouts, p.n_unique

    p, opt = fresh()
    run_population(opt, p, 72, progress=False)
    whole = outcome(p)
    assert whole[0][1] is not None
    p.close()

    p, opt = fresh()
    checkpoint = tmp_path / "checkpoint.pkl"
    run_population(opt, p, 72, checkpoint=checkpoint, progress=False, max_generations=4)  # "killed" here
    p.close()
    np.random.seed(123)  # the global RNG moves on in between; the checkpoint restores it
    p, _ = fresh()
    run = run_population(None, p, 72, checkpoint=checkpoint, resume=read_checkpoint(checkpoint), progress=False)
    assert run.generations == 12 and outcome(p) == whole
    p.close()


def test_polish_labels_the_run_and_keeps_the_budget(short_task):
    from optim.methods import run_method

    result, _, _ = run_method("cmaes", short_task, {"max_rollouts": 200, "polish_rollouts": 100, "seed": 1})
    assert result.method == "cmaes+ipopt" and result.feasible
    assert result.objective_mps >= result.extra["polish"]["from_mps"]
    assert result.n_rollouts <= 200 + 2 * 32 + 1
    with pytest.raises(ValueError, match="polish_rollouts is for the population methods"):
        run_method("ipopt", short_task, {"polish_rollouts": 10})


def test_warm_start_from_a_result(short_task, tmp_path):
    from optim.methods import run_method, warm_start_params

    first, _, _ = run_method("pso", short_task, {"max_rollouts": 40, "popsize": 5}, tmp_path / "first")
    p = ShootingProblem(short_task)
    assert warm_start_params(tmp_path / "first" / "result.json", p).tolist() == first.params
    p.close()
    second, _, _ = run_method("pso", short_task, {"max_rollouts": 40, "popsize": 5, "seed": 9,
                                                  "warm_start": str(tmp_path / "first" / "result.json")})
    assert second.objective_mps >= first.objective_mps  # its first particle is the warm start
    with pytest.raises(FileNotFoundError, match="warm start .*missing.json does not exist"):
        run_method("pso", short_task, {"warm_start": str(tmp_path / "missing.json")})


def test_optimize_command_writes_its_run_folder(tmp_path, capsys):
    from agents.cli import main

    out = tmp_path / "run"
    assert main(["optimize", "--method", "pso", "--popsize", "4", "--max-rollouts", "8", "--no-progress",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "pso-4 on arm28: objective" in printed and "rollouts 8" in printed and "unique vectors" in printed
    config = json.loads((out / "config.json").read_text())
    assert config["method"] == "pso" and config["options"]["popsize"] == 4 and config["task"]["model"] == "arm28"
    for name in ("result.json", "history.csv", "convergence.png", "checkpoint.pkl"):
        assert (out / name).exists()
    assert main(["optimize", "--method", "pso", "--set", "bogus=1", "--out", str(out)]) == 2
    assert "unknown option(s) ['bogus']" in capsys.readouterr().err


def test_fd_study_smoke(tmp_path):
    from optim.fd_study import fd_study

    summary = fd_study(tmp_path, integrators=("Euler",), timesteps=(0.001,), n_points=3)
    task = summary["tasks"][0]
    assert task["adaptive"]["rollouts"] > 0 and np.isfinite(task["adaptive"]["slope"])
    for name in ("fd_study.csv", "fd_summary.json", "fig10_sweep.png", "fig11_zoom.png", "fd_error.png"):
        assert (tmp_path / name).exists()
