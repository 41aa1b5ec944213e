"""Direct collocation: HS051, the report's pendulum (analytic and MuJoCo-numeric), the general
transcription, derivative checks, the command, and the Moco comparison."""
from __future__ import annotations

import json

import numpy as np
import pytest

from agents.cli import main
from optim.collocation import Collocation, EndpointFunction, OptimalControlProblem, PointFunction
from optim.hs051 import REPORT_ITERATIONS, SOLUTION, solve_hs051
from optim.pendulum import (AnalyticTorque, MujocoTorque, ReportPendulum, pendulum_problem,
                            solve_pendulum, solve_report)

from helpers import dense_jacobian, read_run_result, sparse_to_dense  # tests/helpers.py

# Analytic and MuJoCo-numeric solve the same NLP; they differ by MuJoCo's I = 1 + 1e-9 and
# finite-difference rounding, seen at ~1e-8.
MODE_ANGLE_TOL = 1e-6  # rad
MODE_TORQUE_TOL = 1e-5  # N m
# The report's formulation is first order in h (one-sided end velocities); at N = 100 it
# differs from the trapezoid and Hermite-Simpson solutions by about 0.011 rad / 0.7 N m (T = 1)
# and 0.034 rad / 0.22 N m (T = 3).
SCHEME_ANGLE_TOL = 0.05  # rad
SCHEME_TORQUE_REL_TOL = 0.05  # of the peak torque, at interior nodes


@pytest.fixture(scope="module")
def report_solutions():
    return {(T, mode): solve_report(T, 100, mode) for T in (1.0, 3.0) for mode in ("analytic", "numeric")}


def test_hs051_solution_and_iterations():
    result = solve_hs051()
    assert result.success, result.status_msg
    np.testing.assert_allclose(result.x, SOLUTION, atol=1e-7)
    assert abs(result.objective) < 1e-12
    assert result.n_iter == REPORT_ITERATIONS


@pytest.mark.parametrize("duration", [1.0, 3.0])
def test_pendulum_analytic_and_numeric_agree(report_solutions, duration):
    analytic, numeric = report_solutions[duration, "analytic"], report_solutions[duration, "numeric"]
    for run in (analytic, numeric):
        assert run.success and run.status_name == "Solve_Succeeded", run.status_name
        assert run.max_violation < 1e-8
        x = run.states[:, 0]
        assert x[0] == pytest.approx(0, abs=1e-9) and x[-1] == pytest.approx(np.pi, abs=1e-9)
    np.testing.assert_allclose(numeric.states, analytic.states, rtol=0, atol=MODE_ANGLE_TOL)
    np.testing.assert_allclose(numeric.controls, analytic.controls, rtol=0, atol=MODE_TORQUE_TOL)
    assert numeric.objective == pytest.approx(analytic.objective, rel=1e-7)


def test_countermovement_at_three_seconds(report_solutions):
    run = report_solutions[3.0, "analytic"]
    x = run.states[:, 0]
    lowest = int(np.argmin(x))
    assert x[lowest] < -0.5, "no countermovement"
    assert run.times[lowest] < run.times[np.argmax(x > np.pi / 2)], "the dip must come before the rise"
    # The other local optimum exists (reached from a fast early rise) and costs more.
    direct = solve_report(3.0, 100, guess=lambda t: (np.pi * np.sqrt(t / t[-1]), np.zeros_like(t)))
    assert direct.success
    assert direct.states.min() > -1e-6
    assert direct.objective > 1.5 * run.objective


@pytest.mark.parametrize("scheme", ["trapezoid", "hermite-simpson"])
@pytest.mark.parametrize("duration", [1.0, 3.0])
def test_general_transcription_agrees_with_report(report_solutions, scheme, duration):
    reference = report_solutions[duration, "analytic"]
    run = solve_pendulum(duration, 100, scheme, "analytic")
    assert run.success, run.status_name
    nodes = run.is_node
    assert nodes.sum() == 100 and run.times[nodes] == pytest.approx(reference.times)
    np.testing.assert_allclose(run.states[nodes, 0], reference.states[:, 0], rtol=0, atol=SCHEME_ANGLE_TOL)
    torque_gap = np.abs(run.controls[nodes, 0] - reference.controls[:, 0])[1:-1]
    assert torque_gap.max() < SCHEME_TORQUE_REL_TOL * np.abs(reference.controls).max()
    assert run.objective == pytest.approx(reference.objective, rel=0.03)


def test_report_formulation_converges_to_general_at_first_order():
    gaps = []
    for nodes in (100, 200):
        report = solve_report(1.0, nodes)
        general = solve_pendulum(1.0, nodes, "hermite-simpson")
        gaps.append(np.abs(general.states[general.is_node, 0] - report.states[:, 0]).max())
    assert 0.4 < gaps[1] / gaps[0] < 0.6


@pytest.mark.parametrize("scheme", ["trapezoid", "hermite-simpson"])
def test_general_numeric_matches_analytic(scheme):
    analytic = solve_pendulum(3.0, 60, scheme, "analytic")
    numeric = solve_pendulum(3.0, 60, scheme, "numeric")
    assert analytic.success and numeric.success
    np.testing.assert_allclose(numeric.states, analytic.states, rtol=0, atol=MODE_ANGLE_TOL)
    np.testing.assert_allclose(numeric.controls, analytic.controls, rtol=0, atol=MODE_TORQUE_TOL)


def test_control_bounds_hold():
    problem = pendulum_problem(1.0)
    free = Collocation(problem, 60, "trapezoid", hessian="finite-difference").solve()
    problem.control_bounds = (-15.0, 15.0)
    bounded = Collocation(problem, 60, "trapezoid", hessian="finite-difference").solve()
    assert free.success and bounded.success
    assert np.abs(free.controls).max() > 18
    assert np.abs(bounded.controls).max() == pytest.approx(15.0, abs=1e-6)
    assert bounded.objective > free.objective
    assert bounded.states[-1] == pytest.approx([np.pi, 0.0], abs=1e-9)


# ---- derivative checks ------------------------------------------------------------------------
def _check_derivatives(nlp, z, lagrange, n_constraints, tol):
    jac = sparse_to_dense(nlp.jacobianstructure(), nlp.jacobian(z), (n_constraints, z.size))
    reference = dense_jacobian(nlp.constraints, z)
    covered = sparse_to_dense(nlp.jacobianstructure(), np.ones(len(nlp.jacobianstructure()[0])), jac.shape) > 0
    assert np.abs(reference[~covered]).max(initial=0) < 1e-7, "a non-zero outside the Jacobian structure"
    np.testing.assert_allclose(jac, reference, rtol=0, atol=tol * max(1.0, np.abs(reference).max()))
    np.testing.assert_allclose(nlp.gradient(z), dense_jacobian(nlp.objective, z), rtol=0, atol=tol)

    def lagrangian_gradient(y):
        return 0.7 * nlp.gradient(y) + lagrange @ sparse_to_dense(
            nlp.jacobianstructure(), nlp.jacobian(y), (n_constraints, y.size))

    reference_hessian = dense_jacobian(lagrangian_gradient, z, step=1e-5)
    rows, cols = nlp.hessianstructure()
    assert np.all(rows >= cols), "the Hessian structure must be the lower triangle"
    lower = sparse_to_dense((rows, cols), nlp.hessian(z, lagrange, 0.7), reference_hessian.shape)
    hessian = lower + np.tril(lower, -1).T
    covered = sparse_to_dense((rows, cols), np.ones(rows.size), hessian.shape) > 0
    covered |= covered.T
    scale = max(1.0, np.abs(reference_hessian).max())
    assert np.abs(reference_hessian[~covered]).max(initial=0) < 1e-4 * scale, "a non-zero outside the Hessian"
    np.testing.assert_allclose(hessian, reference_hessian, rtol=0, atol=1e-4 * scale)


@pytest.mark.parametrize("mode", ["analytic", "numeric"])
def test_report_derivatives(mode):
    nodes = 12
    torque = AnalyticTorque() if mode == "analytic" else MujocoTorque(nodes - 2)
    nlp = ReportPendulum(1.0, nodes, torque)
    rng = np.random.default_rng(1)
    _check_derivatives(nlp, rng.normal(size=2 * nodes), rng.normal(size=nodes + 2), nodes + 2, tol=1e-6)


def _toy_problem(derivatives: str) -> OptimalControlProblem:
    """The pendulum plus a path constraint, an endpoint constraint and an endpoint cost, so that
    every block of the transcription is exercised (supplied and differenced Jacobians)."""
    base = pendulum_problem(2.0, derivatives)
    power = PointFunction(lambda X, U: np.stack([U[:, 0] * X[:, 1], np.sin(X[:, 0]) + U[:, 0]], axis=1))
    ends = EndpointFunction(lambda x0, xT: np.array([x0[0] ** 2 + xT[1], np.cos(xT[0]) * x0[1]]))
    final_cost = EndpointFunction(lambda x0, xT: np.array([xT[0] ** 2 * xT[1]]),
                                  lambda x0, xT: np.array([[0, 0, 2 * xT[0] * xT[1], xT[0] ** 2]]))
    base.path_constraints, base.path_bounds = power, (-5.0, 5.0)
    base.endpoint_constraints, base.endpoint_bounds = ends, (0.0, 0.0)
    base.endpoint_cost = final_cost
    base.objective_scale = 0.1
    return base


@pytest.mark.parametrize("scheme", ["trapezoid", "hermite-simpson"])
@pytest.mark.parametrize("derivatives", ["analytic", "numeric"])
def test_collocation_derivatives(scheme, derivatives):
    nlp = Collocation(_toy_problem(derivatives), 6, scheme, hessian="finite-difference")
    rng = np.random.default_rng(2)
    z = rng.normal(size=nlp.n)
    _check_derivatives(nlp, z, rng.normal(size=nlp.m), nlp.m, tol=1e-6)


def test_collocation_layout_and_scaling():
    nlp = Collocation(pendulum_problem(1.0), 5, "hermite-simpson")
    assert nlp.n_points == 9 and nlp.n == 27 and nlp.m == 2 * 4 * 2
    X = np.stack([np.arange(9.0), -np.arange(9.0)], axis=1)
    U = np.full((9, 1), 7.0)
    z = nlp.pack(X, U)
    # z[j M + p] = Z[p, j] / scale[j] with state scales (1, 3) and control scale 10
    assert z[1 * 9 + 4] == pytest.approx(-4.0 / 3.0) and z[2 * 9 + 8] == pytest.approx(0.7)
    X2, U2 = nlp.unpack(z)
    np.testing.assert_allclose(X2, X)
    np.testing.assert_allclose(U2, U)


# ---- command --------------------------------------------------------------------------------
def test_cli_pendulum_writes_result(tmp_path):
    """The command's record of the report's pendulum (T = 3 s, N = 100). The cost 36.733 and the
    peak torque between 5 and 7 N m (5.81) are a frozen copy of this code's output (analytic and
    MuJoCo-numeric derivatives agree to 3e-10): a regression check, with no independent source here."""
    out = tmp_path / "pendulum"
    assert main(["report", "pendulum", "--duration", "3", "--derivatives", "both", "--out", str(out)]) == 0
    result = read_run_result(out)
    record = result.extra
    assert result.model == "pendulum" and result.method == "report/analytic" and result.objective_mps is None
    assert result.feasible is True and record["success"] is True and result.status == "Solve_Succeeded"
    assert record["ipopt_status_name"] == "Solve_Succeeded" and record["iterations"] > 0
    assert record["cost"] == pytest.approx(36.733, rel=1e-3)
    assert 5 < record["peak_control"] < 7
    assert [run["method"] for run in record["runs"]] == ["report/analytic", "report/numeric"]
    assert record["agreement"]["max_angle_difference_rad"] < MODE_ANGLE_TOL
    assert (out / "pendulum.png").stat().st_size > 1000


def test_cli_hs051_and_bad_input(tmp_path, capsys):
    assert main(["report", "hs051", "--out", str(tmp_path)]) == 0
    result = read_run_result(tmp_path)
    assert result.model == "hs051" and result.feasible is True and result.violation < 1e-8
    assert result.extra["iterations"] == REPORT_ITERATIONS and result.extra["success"] is True
    np.testing.assert_allclose(result.extra["x"], SOLUTION, atol=1e-8)
    assert main(["collocate", "arm99", "--out", str(tmp_path / "x")]) == 2
    assert "unknown model 'arm99'" in capsys.readouterr().err
    assert main(["report", "pendulum", "--duration", "-1", "--out", str(tmp_path / "y")]) == 2
    assert "duration must be positive" in capsys.readouterr().err


def test_command_runs_through_its_own_parser(tmp_path):
    import argparse

    from agents.cli import collocate, report

    parser = argparse.ArgumentParser()
    commands = parser.add_subparsers(dest="command")
    report.register(commands)
    collocate.register(commands)
    args = parser.parse_args(["report", "pendulum", "--scheme", "trapezoid", "--derivatives", "numeric",
                              "--nodes", "40", "--out", str(tmp_path)])
    assert args.func(args) == 0
    result = read_run_result(tmp_path)
    assert result.method == "collocation/trapezoid/numeric" and result.extra["nodes"] == 40
    args = parser.parse_args(["collocate", "nope", "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="unknown model 'nope'; choose from arm28, arm26"):
        args.func(args)


# ---- bad input --------------------------------------------------------------------------------
@pytest.mark.parametrize("call, message", [
    (lambda: solve_pendulum(1.0, 100, "euler"), "unknown scheme 'euler'"),
    (lambda: Collocation(pendulum_problem(1.0), 10, "euler"), "unknown scheme 'euler'"),
    (lambda: solve_pendulum(0.0, 100), "duration must be positive"),
    (lambda: solve_pendulum(-3.0, 100, "trapezoid"), "duration must be positive"),
    (lambda: Collocation(pendulum_problem(-1.0), 10), "duration must be positive"),
    (lambda: solve_pendulum(1.0, 3), "nodes must be an integer >= 4"),
    (lambda: Collocation(pendulum_problem(1.0), 1), "nodes must be an integer >= 2"),
    (lambda: solve_pendulum(1.0, 100, "report", "symbolic"), "unknown derivatives 'symbolic'"),
    (lambda: pendulum_problem(1.0, "symbolic"), "unknown derivatives 'symbolic'"),
    (lambda: Collocation(pendulum_problem(1.0), 10, hessian="exact"), "unknown hessian 'exact'"),
    (lambda: solve_report(1.0, 10, options={"no_such_option": 1}), "invalid IPOPT option"),
])
def test_bad_input_raises_value_error(call, message):
    with pytest.raises(ValueError, match=message):
        call()


# ---- timing and Moco ------------------------------------------------------------------------------
@pytest.mark.slow
def test_benchmark_goals():
    from optim.pendulum import bench_pendulum

    bench = bench_pendulum(repeats=3)
    for duration in (1, 3):
        assert bench[f"analytic_T{duration}_success"] and bench[f"numeric_T{duration}_success"]
        assert bench[f"analytic_T{duration}_s"] <= 0.05
        assert bench[f"numeric_T{duration}_s"] <= 0.5


@pytest.mark.opensim
def test_moco_agrees_with_our_hermite_simpson():
    import opensim  # noqa: F401  (the test extra installs it: a missing judge must fail, not skip)
    from optim.moco_pendulum import compare

    (row,) = compare(durations=(1.0,), nodes=100)
    assert row["moco_success"], row["moco_status"]
    ours = row["hermite-simpson"]
    assert ours["cost"] == pytest.approx(row["moco_cost"], rel=1e-5)
    assert ours["max_angle_gap_rad"] < 1e-5 and ours["max_torque_gap_Nm"] < 1e-3


@pytest.mark.opensim
def test_report_moco_writes_its_summary(tmp_path):
    assert main(["report", "moco", "--durations", "1", "--nodes", "20", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "summary.json").read_text())
    (row,) = summary["rows"]
    assert summary["success"] and row["duration"] == 1.0 and row["nodes"] == 20
    assert row["hermite-simpson"]["cost"] == pytest.approx(row["moco_cost"], rel=1e-3)
    assert json.loads((tmp_path / "status.json").read_text())["status"] == "complete"
