"""The spline excitation parameterization and the run record."""
import json

import numpy as np
import pytest

from optim.result import RunResult, write_run
from optim.spline import SplineParameterization


def test_layout_and_first_knot(arm28):
    sp = SplineParameterization(arm28)
    assert sp.n_params == 32 and sp.basis.shape == (200, 5)
    x = np.random.default_rng(0).uniform(0.1, 0.6, 32)
    exc = sp.excitations(x)[0]
    np.testing.assert_allclose(exc[0], arm28.initial_activation)  # t = 0: the fixed first knot
    # params[m * 4 + k] is knot k + 1 of muscle m: the spline passes through it at its time
    # (knots at 0.5, 1.0, 1.5 s are control times; the last, at T, is not).
    for m in range(8):
        for k in range(3):
            assert exc[(k + 1) * 50, m] == pytest.approx(x[m * 4 + k], abs=1e-12)


def test_interpolation_is_scipys_cubic_spline(arm28):
    from scipy.interpolate import CubicSpline

    sp = SplineParameterization(arm28, n_knots=5)
    x = np.random.default_rng(1).uniform(0.2, 0.5, 32)
    knots = sp.knots(x)[0]
    expected = CubicSpline(np.linspace(0, 2, 5), knots, axis=0)(arm28.control_times[:-1])
    np.testing.assert_allclose(sp.excitations(x)[0], np.clip(expected, 0, 1), atol=1e-12)


def test_static_params_hold_the_pose(arm28, engine28):
    sp = SplineParameterization(arm28)
    r = engine28.simulate(sp.excitations(sp.static_params()))
    assert np.degrees(np.abs(r.q[0] - arm28.start_pose)).max() < 1e-6


def test_arm26_with_three_knots(arm26):
    sp = SplineParameterization(arm26, n_knots=3)
    assert sp.n_params == 12 and sp.excitations(np.full(12, 0.3)).shape == (1, 200, 6)


@pytest.mark.parametrize("params, message", [(np.zeros(31), "length 32"), (np.full(32, np.nan), "NaN"),
                                             (np.full((2, 3, 32), 0.1), "length 32")])
def test_bad_parameter_vectors_raise(arm28, params, message):
    with pytest.raises(ValueError, match=message):
        SplineParameterization(arm28).excitations(params)


@pytest.mark.parametrize("kwargs", [dict(n_knots=1), dict(n_knots=2.5), dict(lower=0.5, upper=0.4), dict(upper=1.5)])
def test_bad_settings_raise(arm28, kwargs):
    with pytest.raises(ValueError, match="n_knots must be an integer|knot bounds must satisfy"):
        SplineParameterization(arm28, **kwargs)


def test_fit_recovers_knots(arm28):
    sp = SplineParameterization(arm28)
    x = np.random.default_rng(2).uniform(0.1, 0.5, 32)
    exc = sp.excitations(x)[0]
    assert np.all((exc > 0) & (exc < 1))  # no clipping, so the fit is exact
    np.testing.assert_allclose(sp.fit(exc), x, atol=1e-9)


def test_fit_respects_the_clip(arm28, engine28):
    """Knots whose spline passes below 0 and above 1: the fit of the clipped series recovers them, which
    the linear least squares of the unclipped spline does not (it bends the spline towards the clip)."""
    sp = SplineParameterization(arm28)
    x = np.tile([0.9, 0.0, 0.0, 0.6], 8)
    x[4:8] = [1.0, 1.0, 0.2, 1.0]
    unclipped = sp.basis @ sp.knots(x)[0]
    assert unclipped.min() < -0.05 and unclipped.max() > 1.05
    exc = sp.excitations(x)[0]
    fitted = sp.fit(exc)
    np.testing.assert_allclose(sp.excitations(fitted)[0], exc, atol=1e-8)
    np.testing.assert_allclose(fitted, x, atol=1e-6)
    assert np.all((fitted >= sp.lower) & (fitted <= sp.upper))


def test_run_folder(tmp_path, arm28, engine28):
    sp = SplineParameterization(arm28)
    r = engine28.simulate(sp.excitations(sp.static_params()))
    result = RunResult.from_rollout("static", arm28, r, seed=None, n_rollouts=1, wall_s=0.01, status="done",
                                    params=sp.static_params().tolist())
    paths = write_run(tmp_path, result, arm28, r, history=[(1, 0.0, 0.0), (2, 0.5, 0.7)])
    record = json.loads(paths["result"].read_text())
    assert record["method"] == "static" and record["feasible"] is True and len(record["params"]) == 32
    assert paths["plot_convergence"].stat().st_size > 0 and paths["csv"].exists()
    assert paths["history"].read_text().splitlines()[0] == "n_rollouts,best_feasible_mps,best_any_mps"
