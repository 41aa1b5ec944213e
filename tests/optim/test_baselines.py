"""The black-box baselines: CMA-ES with IPOP/BIPOP restarts (against pycma's own fmin2), cmaes+ipopt,
nevergrad's NGOpt and the MATLAB-algorithm PSO: budgets, seeds, run folders, resume, bad options."""
import json
from types import SimpleNamespace

import numpy as np
import pytest

from envs.task import TossTask
from optim.problem import Evaluation, ShootingProblem

NEW_METHODS = ("cmaes-ipop", "cmaes-bipop", "cmaes+ipopt", "ngopt")


@pytest.fixture(scope="module")
def short_task():
    return TossTask(duration=0.5).compile()


def _rastrigin(x):
    x = np.asarray(x, float)
    return float(10 * x.size + np.sum(x ** 2 - 10 * np.cos(2 * np.pi * x)))


class _Unconstrained:
    """The few parts of a ShootingProblem that the CMA-ES fitness reads, for a plain test function:
    one constraint row that always holds, so the fitness is the function itself."""

    options = SimpleNamespace(constraints="minmax")

    @staticmethod
    def worst_rows(rows):
        return np.asarray(rows)

    @staticmethod
    def evaluation(X, f) -> Evaluation:
        values = np.array([f(x) for x in X])
        n = len(X)
        return Evaluation(-values, np.ones((n, 1)), np.zeros(n), np.ones(n, bool), np.zeros(n, bool), [None] * n)


@pytest.mark.parametrize("regime", ["ipop", "bipop"])
def test_restarts_reproduce_pycma_fmin2(regime, monkeypatch, tmp_path):
    """RestartCMAES driven by its own loop takes exactly the runs, populations and samples of
    pycma's cma.fmin2 with restarts (fmin2 told not to evaluate each run's final mean, which the
    ask/tell runs do not do)."""
    import cma

    from optim.restarts import RestartCMAES, RestartCMAESOptions

    monkeypatch.chdir(tmp_path)
    x0, lb, ub, seed, restarts = np.full(3, 2.0), np.full(3, -5.0), np.full(3, 5.0), 4, 4
    sizes = []
    opts = {"bounds": [list(lb), list(ub)], "seed": seed + 1, "verbose": -9, "verb_log": 0, "eval_final_mean": False}
    xbest, es = cma.fmin2(_rastrigin, x0, 0.5, opts, restarts=restarts, bipop=regime == "bipop",
                          callback=lambda es: sizes.append(es.popsize))

    optimizer = RestartCMAES(x0, lb, ub, seed, RestartCMAESOptions(sigma0=0.5, max_restarts=restarts), regime)
    ours, best, evaluations = [], np.inf, 0
    while not optimizer.stop():
        X = optimizer.ask()
        ours.append(len(X))
        evaluation = _Unconstrained.evaluation(X, _rastrigin)
        best, evaluations = min(best, -evaluation.objective.max()), evaluations + len(X)
        optimizer.tell(X, evaluation, _Unconstrained)
    assert ours == sizes and evaluations == es.countevals
    assert best == _rastrigin(xbest)
    assert len(optimizer.runs) > 2  # the schedule really restarted
    if regime == "bipop":
        assert len({run["popsize"] for run in optimizer.runs}) > 2 and optimizer.schedule.small_runs > 0


def test_restart_schedule_rejects_an_unknown_regime():
    from optim.restarts import RestartSchedule

    with pytest.raises(ValueError, match="unknown restart regime 'lipop'"):
        RestartSchedule("lipop", 3)


@pytest.mark.parametrize("method", NEW_METHODS)
def test_each_new_method_keeps_its_budget_and_writes_its_record(method, short_task, tmp_path, monkeypatch):
    from optim.methods import run_method

    monkeypatch.chdir(tmp_path)
    static = ShootingProblem(short_task)
    v0 = static.evaluate(static.spline.static_params()[None]).objective[0]
    static.close()
    budget = 150
    result, best, history = run_method(method, short_task, {"max_rollouts": budget, "seed": 1}, tmp_path / method)
    assert result.method == method and result.seed == 1 and result.feasible
    assert result.objective_mps >= v0  # the reported point is the best feasible one, the start included
    if method == "cmaes+ipopt":  # IPOPT ends at most one iteration past the budget (58 rollouts a gradient)
        phase = result.extra["polish"]
        assert result.extra["generations"] * result.extra["popsize"] <= budget - budget // 3
        assert phase["from_mps"] <= result.objective_mps and result.extra["calls"]["gradient"] > 0
        assert result.n_rollouts <= budget + 2 * 58
    else:
        assert budget - result.extra["popsize"] < result.n_rollouts <= budget
    assert best.metrics.objective[0] == result.objective_mps and history[-1, 0] == result.n_rollouts
    for name in ("config.json", "result.json", "history.csv", "convergence.png", "checkpoint.pkl"):
        assert (tmp_path / method / name).exists(), name
    record = json.loads((tmp_path / method / "result.json").read_text())
    assert record["params"] == result.params and record["method"] == method
    rows = np.loadtxt(tmp_path / method / "history.csv", delimiter=",", skiprows=1, ndmin=2)
    assert rows[-1, 0] == result.n_rollouts and np.all(np.diff(rows[:, 0]) > 0)


@pytest.mark.parametrize("method", ["cmaes-bipop", "ngopt", "pso"])
def test_new_and_matlab_methods_are_deterministic_by_seed(method, short_task, tmp_path, monkeypatch):
    from optim.methods import run_method

    monkeypatch.chdir(tmp_path)
    runs = [run_method(method, short_task, {"max_rollouts": 48, "seed": s, "popsize": 6})[0] for s in (3, 3, 4)]
    assert runs[0].params == runs[1].params and runs[0].objective_mps == runs[1].objective_mps
    assert runs[0].extra == runs[1].extra
    assert runs[0].params != runs[2].params


def test_ngopt_budget_counts_every_model_of_the_model_error_set(tmp_path, monkeypatch):
    from optim.methods import run_method

    monkeypatch.chdir(tmp_path)
    robust = TossTask(duration=0.2, model_error=0.05).compile()
    variants = len(robust.variants)
    assert variants > 1
    result, _, _ = run_method("ngopt", robust, {"max_rollouts": 20 * variants, "popsize": 4})
    assert result.n_rollouts == 20 * variants and result.n_unique == 20  # 5 batches of 4 vectors
    assert result.extra["nevergrad_optimizer"] == "NGOpt" and result.extra["nevergrad_choice"]


@pytest.mark.parametrize("method", ["cmaes-bipop", "ngopt"])
def test_new_population_methods_resume_as_uninterrupted(method, short_task, tmp_path, monkeypatch):
    from optim.methods import population_optimizer
    from optim.population import read_checkpoint, run_population
    from optim.restarts import RestartCMAESOptions
    from optim.portfolio import NevergradOptions

    monkeypatch.chdir(tmp_path)
    options = RestartCMAESOptions(popsize=6) if method == "cmaes-bipop" else NevergradOptions(popsize=6)

    def fresh():
        p = ShootingProblem(short_task)
        return p, population_optimizer(method, p, p.spline.static_params(), 5, options, 72)

    def outcome(p):
        best = [None if b is None else (b[0], b[1].tolist()) for b in (p.best_feasible, p.best_any)]
        return best, np.nan_to_num(np.asarray(p.history), nan=-1.0).tolist(), p.n_rollouts

    p, opt = fresh()
    run_population(opt, p, 72, progress=False)
    whole = outcome(p)
    p.close()
    p, opt = fresh()
    checkpoint = tmp_path / "checkpoint.pkl"
    run_population(opt, p, 72, checkpoint=checkpoint, progress=False, max_generations=4)
    p.close()
    np.random.seed(123)
    p, _ = fresh()
    run = run_population(None, p, 72, checkpoint=checkpoint, resume=read_checkpoint(checkpoint), progress=False)
    assert run.generations == 12 and outcome(p) == whole
    p.close()


def test_cmaes_ipopt_resumed_in_its_ipopt_phase_reruns_it_to_the_same_result(short_task, tmp_path, monkeypatch):
    """The checkpoint holds the last CMA-ES generation; a resume after it reruns the IPOPT phase
    from the same start, a cache hit as in the uninterrupted run."""
    from optim.methods import run_method

    monkeypatch.chdir(tmp_path)
    out = tmp_path / "run"
    whole, _, history = run_method("cmaes+ipopt", short_task, {"max_rollouts": 120, "seed": 2}, out)
    resumed, _, resumed_history = run_method("cmaes+ipopt", short_task, {"max_rollouts": 120, "seed": 2}, out,
                                             resume=True)
    for key in ("objective_mps", "params", "n_rollouts", "n_unique", "status"):
        assert getattr(resumed, key) == getattr(whole, key), key
    assert np.array_equal(np.nan_to_num(history, nan=-1), np.nan_to_num(resumed_history, nan=-1))


def test_cmaes_ipopt_splits_the_budget_and_takes_the_derivatives_the_task_allows():
    from optim.methods import split_options

    run, problem, _ = split_options("cmaes+ipopt", {"max_rollouts": 3000})
    assert run.polish_rollouts == 1000 and problem.difference == "transition"
    run, problem, _ = split_options("cmaes+ipopt", {"max_rollouts": 3000, "polish_rollouts": 500}, robust=True)
    assert run.polish_rollouts == 500 and problem.difference == "forward"
    with pytest.raises(ValueError, match="cmaes\\+ipopt needs polish_rollouts >= 1"):
        split_options("cmaes+ipopt", {"polish_rollouts": 0})


@pytest.mark.parametrize("method, options, message", [
    ("cmaes-bipop", {"max_restarts": -1}, "max_restarts must be an integer >= 0"),
    ("cmaes-ipop", {"restarts": 3}, r"unknown option\(s\) \['restarts'\] for method 'cmaes-ipop'"),
    ("ngopt", {"optimizer": "NoSuchOpt"}, "unknown nevergrad optimizer 'NoSuchOpt'"),
    ("ngopt", {"popsize": 0}, "popsize must be an integer >= 1"),
    ("ngopt", {"sigma0": -1.0}, "sigma0 must be positive"),
    ("pso", {"inertia_range": [1.1, 0.1]}, "inertia_range must be two numbers 0 < low <= high"),
    ("pso", {"min_neighbors_fraction": 0.0}, r"min_neighbors_fraction must be in \(0, 1\]"),
    ("pso", {"inertia": 0.7}, r"unknown option\(s\) \['inertia'\]"),
])
def test_bad_options_name_themselves(method, options, message, short_task):
    from optim.methods import run_method

    with pytest.raises(ValueError, match=message):
        run_method(method, short_task, options)


def test_gradient_methods_refuse_resume_naming_the_methods_that_checkpoint(short_task, tmp_path):
    from optim.methods import run_method

    with pytest.raises(ValueError, match=r"--resume: only the population methods .*'ngopt'.* checkpoint; slsqp"):
        run_method("slsqp", short_task, {}, tmp_path, resume=True)


def test_pso_follows_matlabs_adaptation():
    """MATLAB particleswarm's neighbourhood and inertia rules, step by step: growth by minN while
    the best stalls, reset and inertia doubling on improvement, halving after a long stall."""
    from optim.population import PSO, PSOOptions

    swarm = PSO(np.zeros(4), np.zeros(4), np.ones(4), 0, PSOOptions(popsize=20))
    assert swarm.min_neighbors == 5 and swarm.neighbors == 5 and swarm.inertia == 1.1 and swarm.stall == 0
    assert np.all((swarm.x >= 0) & (swarm.x <= 1)) and np.all(swarm.x[0] == 0)
    for expected in (10, 15, 20, 20, 20, 20, 20):
        swarm._adapt(improved=False)
        assert swarm.neighbors == expected
    assert swarm.stall == 7
    swarm._adapt(improved=True)  # c = 6 > 5: W halves
    assert (swarm.stall, swarm.neighbors, swarm.inertia) == (6, 5, 0.55)
    for _ in range(4):
        swarm._adapt(improved=True)  # c = 5, 4, 3, 2: W stays
    assert (swarm.stall, swarm.inertia) == (2, 0.55)
    swarm._adapt(improved=True)  # c = 1 < 2: W doubles, clipped to the range's top
    swarm._adapt(improved=True)
    assert (swarm.stall, swarm.inertia) == (0, 1.1)
