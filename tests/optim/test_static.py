"""Static optimization (report Appendix B): Table 1, moments, muscle discretization, minmax limit,
model validation and the ``static-opt`` command."""
from __future__ import annotations

import csv

import numpy as np
import pytest

from agents import cli
from optim import static_study
from envs.static_pose import StaticModel
from optim.static import CRITERIA, LEG, holmberg_factor, solve_static

# The report's Table 1 (forces in N, p = 2), typed from its text; "Vast 1" is the unsplit Vast.
REPORT_TABLE1 = {
    "poly baseline": {"Ilio": 0, "Glut": 184, "Hams": 539, "Rect": 7, "Vast 1": 1740, "Gast": 256, "Sol": 688,
                      "Tib": 0},
    "poly 2 Vast x0.5": {"Ilio": 0, "Glut": 236, "Hams": 519, "Rect": 59, "Vast 1": 820, "Vast 2": 820,
                         "Gast": 210, "Sol": 733, "Tib": 0},
    "poly 2 Vast Holmberg": {"Ilio": 0, "Glut": 184, "Hams": 539, "Rect": 7, "Vast 1": 870, "Vast 2": 870,
                             "Gast": 256, "Sol": 688, "Tib": 0},
    "minmax baseline": {"Ilio": 0, "Glut": 331, "Hams": 546, "Rect": 289, "Vast 1": 1437, "Gast": 314,
                        "Sol": 629, "Tib": 0},
    "minmax 2 Vast x0.5": {"Ilio": 0, "Glut": 331, "Hams": 546, "Rect": 289, "Vast 1": 719, "Vast 2": 719,
                           "Gast": 314, "Sol": 629, "Tib": 0},
}
VAST = LEG.muscle_names.index("Vast")
OTHERS = [i for i in range(LEG.n_muscles) if i != VAST]


def merge_split(forces: np.ndarray) -> np.ndarray:
    """Forces of the model with Vast split (Vast 1, Vast 2 at VAST, VAST + 1) with the halves summed."""
    return np.concatenate([forces[:VAST], [forces[VAST] + forces[VAST + 1]], forces[VAST + 2:]])


def test_table1_matches_report_to_1_newton():
    columns = static_study.table1(LEG, "Vast")
    assert [col.label for col in columns] == list(REPORT_TABLE1)
    for col in columns:
        assert col.result.ipopt.success, col.label
        assert col.forces.keys() >= REPORT_TABLE1[col.label].keys()
        for muscle, report in REPORT_TABLE1[col.label].items():
            assert col.forces[muscle] == pytest.approx(report, abs=1.0), (col.label, muscle)
    assert columns[2].factor == pytest.approx(2 ** -0.5)


@pytest.mark.parametrize("criterion", list(CRITERIA))
@pytest.mark.parametrize("p", [2.0, 3.0])
def test_moments_met(criterion, p):
    result = solve_static(LEG, criterion, p)
    assert result.ipopt.success, result.ipopt.status_msg
    assert np.abs(LEG.moment_arms @ result.forces - LEG.targets).max() < 1e-6
    assert np.allclose(result.moments, LEG.moment_arms @ result.forces)
    assert np.allclose(result.activations, result.forces / LEG.max_forces)
    assert np.all(result.activations > -1e-6) and np.all(result.activations < 1 + 1e-6)


def test_activation_floor_is_honoured():
    result = solve_static(LEG, "activation", 2.0, lower=0.01)
    assert result.ipopt.success
    assert result.activations.min() >= 0.01 - 1e-8
    assert result.moment_error < 1e-6
    # Without the floor Ilio and Tib are off, so the floor binds for them.
    free = solve_static(LEG, "activation", 2.0)
    assert free.activations[[0, 7]].max() < 1e-4
    assert result.activations[[0, 7]] == pytest.approx(0.01, abs=1e-6)


@pytest.mark.parametrize("p", [2.0, 3.0])
def test_holmberg_split_equals_baseline(p):
    baseline = solve_static(LEG, "activation-scaled", p)
    split = solve_static(LEG.split_muscle("Vast", holmberg_factor(p)), "activation-scaled", p)
    assert baseline.ipopt.success and split.ipopt.success
    assert split.forces[VAST] == pytest.approx(split.forces[VAST + 1], abs=1e-3)
    np.testing.assert_allclose(merge_split(split.forces), baseline.forces, atol=1e-3)
    # The naive halves (Fmax / 2) do change the solution: the effect Holmberg's factor removes.
    naive = solve_static(LEG.split_muscle("Vast", 0.5), "activation-scaled", p)
    assert np.abs(merge_split(naive.forces) - baseline.forces).max() > 40.0


def test_minmax_split_halves_exactly():
    baseline = solve_static(LEG, "minmax")
    split = solve_static(LEG.split_muscle("Vast", 0.5), "minmax")
    assert baseline.ipopt.success and split.ipopt.success
    np.testing.assert_allclose(split.forces[[VAST, VAST + 1]], baseline.forces[VAST] / 2, atol=1e-3)
    # The other muscles compared in activation, IPOPT's variable (tol 1e-7): one at its zero bound
    # (Tib) sits about 1e-6 off it in one solve and 1e-8 in the other, 1.1e-3 N apart on some machines.
    np.testing.assert_allclose(merge_split(split.forces)[OTHERS] / LEG.max_forces[OTHERS],
                               baseline.activations[OTHERS], atol=1e-6)


def test_polynomial_approaches_minmax():
    minmax = solve_static(LEG, "minmax")
    s_min = minmax.activations.max()
    gaps = []
    for p in (2.0, 5.0, np.sqrt(5.0 * 50.0), 50.0):
        result = solve_static(LEG, "maxnorm", p)
        assert result.ipopt.success
        gaps.append(np.abs(result.activations - minmax.activations).max())
        # max a >= min max a = s, and max a <= |a|_p <= |a_minmax|_p <= n^(1/p) s.
        assert s_min - 1e-6 <= result.activations.max() <= LEG.n_muscles ** (1 / p) * s_min + 1e-6, p
    assert all(later < earlier for earlier, later in zip(gaps, gaps[1:])), gaps
    assert gaps[0] > 0.1 and gaps[-1] < 0.01, gaps


def leg_with(**changes) -> StaticModel:
    fields = dict(name="bad", muscle_names=LEG.muscle_names, dof_names=LEG.dof_names,
                  moment_arms=LEG.moment_arms, max_forces=LEG.max_forces, targets=LEG.targets)
    return StaticModel(**{**fields, **changes})


@pytest.mark.parametrize("changes, message", [
    (dict(moment_arms=LEG.moment_arms[:2]), r"moment_arms must be \(ndof, nmus\) = \(3, 8\)"),
    (dict(moment_arms=LEG.moment_arms.ravel()), "moment_arms must be 2-D"),
    (dict(max_forces=LEG.max_forces[:7]), "max_forces must have 8 entries"),
    (dict(targets=[1.0, 2.0]), "targets must have 3 entries"),
    (dict(max_forces=np.where(np.arange(8) == 2, 0.0, LEG.max_forces)), r"max_forces must be > 0 N.*Hams"),
    (dict(max_forces=np.where(np.arange(8) == 4, -5.0, LEG.max_forces)), r"max_forces must be > 0 N.*Vast"),
    (dict(targets=[np.nan, 50.0, -50.0]), "targets has non-finite entries"),
    (dict(moment_arms=np.where(LEG.moment_arms == 0.05, np.inf, LEG.moment_arms)), "non-finite"),
    (dict(targets=100 * LEG.targets), "unreachable"),
    (dict(muscle_names=LEG.muscle_names[:7] + ("Ilio",)), "not unique"),
])
def test_bad_models_raise_clear_errors(changes, message):
    with pytest.raises(ValueError, match=message):
        leg_with(**changes)


def test_bad_solve_arguments_raise_clear_errors():
    with pytest.raises(ValueError, match="unknown criterion 'fatigue'; valid: poly, poly-scaled, maxnorm, minmax"):
        solve_static(LEG, "fatigue")
    with pytest.raises(ValueError, match="p must be finite and >= 1"):
        solve_static(LEG, "poly", 0.5)
    with pytest.raises(ValueError, match="fixes the prescale at 10"):
        solve_static(LEG, "poly-scaled", 2.0, scale=3.0)
    with pytest.raises(ValueError, match="0 <= lower <= upper <= 1"):
        solve_static(LEG, lower=0.5, upper=0.4)
    with pytest.raises(ValueError, match="x0 must be a scalar or 8 values"):
        solve_static(LEG, x0=np.zeros(7))
    # Reachable from [0, 1] but not once every muscle is capped at 5% activation.
    with pytest.raises(ValueError, match="unreachable"):
        solve_static(LEG, upper=0.05)
    with pytest.raises(ValueError, match="has no muscle 'Soleus'"):
        LEG.split_muscle("Soleus", 0.5)


def test_scale_is_the_prescale_of_the_named_criterion():
    explicit = solve_static(LEG, "poly", 3.0, scale=10.0)
    named = solve_static(LEG, "poly-scaled", 3.0)
    assert explicit.prescale == named.prescale == 10.0
    np.testing.assert_allclose(explicit.forces, named.forces, atol=1e-6)


def read_csv(path) -> list[dict]:
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


def test_cli_writes_tables_and_plots(tmp_path, capsys):
    code = cli.main(["report", "static-opt", "--model", "leg", "--criterion", "poly-scaled,minmax", "--p", "2,3",
                     "--trials", "2", "--out", str(tmp_path)])
    assert code == 0
    for stem in ("forces", "activations", "status", "global_check", "table1"):
        assert (tmp_path / f"{stem}.csv").is_file() and (tmp_path / f"{stem}.md").is_file(), stem
    for png in ("poly-scaled_force.png", "poly-scaled_activation.png", "minmax_activation.png"):
        assert (tmp_path / png).stat().st_size > 1000, png
    forces = read_csv(tmp_path / "forces.csv")
    assert [(row["criterion"], row["p"]) for row in forces] == [
        ("poly-scaled", "2.0"), ("poly-scaled", "3.0"), ("minmax", "")]
    assert all(row["status"] == "Solve_Succeeded" for row in forces)
    assert float(forces[0]["Glut N"]) == pytest.approx(184, abs=1.0)
    checks = read_csv(tmp_path / "global_check.csv")
    assert len(checks) == 3 and all(row["converged"] == "2" for row in checks)
    deviation = next(row for row in read_csv(tmp_path / "table1.csv") if row["row"] == "max |ours-report| N")
    assert all(float(value) <= 1.0 for key, value in deviation.items() if key.endswith("ours"))
    assert "| max \\|ours-report\\| N |" in (tmp_path / "table1.md").read_text()
    assert "Table 1 poly baseline" in capsys.readouterr().out


def test_cli_solves_the_arm_at_its_start_pose(tmp_path):
    """``report static-opt --model arm28``: minimum sum of squared activations on [0, 1] whose muscle
    torques equal the gravity torques at the toss's start pose (``static_pose_problem``, the
    compliant muscles linearised about the activation floor; unlike the toss's start, no floor of
    0.01). Checked against an independent solver, SciPy's SLSQP on the same problem: measured
    3e-6 apart at most (IPOPT's interior point holds the zero bounds about 1e-6 off), so 1e-5; the
    muscles that hold the pose (biceps, brachialis, posterior deltoid) are each well above that."""
    from scipy.optimize import minimize

    from envs.task import TossTask

    assert cli.main(["report", "static-opt", "--model", "arm28", "--criterion", "activation", "--p", "2",
                     "--trials", "0", "--out", str(tmp_path)]) == 0
    row = read_csv(tmp_path / "activations.csv")[0]
    assert row["status"] == "Solve_Succeeded"
    task = TossTask().compile()
    problem = task.static_pose_problem()
    ours = np.array([float(row[next(k for k in row if k.startswith(name))]) for name in task.muscles])
    torque_per_activation = problem.moment_arms * problem.max_forces
    np.testing.assert_allclose(torque_per_activation @ ours, problem.targets, rtol=0, atol=1e-6)  # N m
    independent = minimize(lambda a: a @ a, np.full(task.n_muscles, 0.1), jac=lambda a: 2 * a, method="SLSQP",
                           bounds=[(0.0, 1.0)] * task.n_muscles, options={"ftol": 1e-15, "maxiter": 500},
                           constraints=[{"type": "eq", "fun": lambda a: torque_per_activation @ a - problem.targets,
                                         "jac": lambda a: torque_per_activation}])
    assert independent.success, independent.message
    np.testing.assert_allclose(ours, independent.x, rtol=0, atol=1e-5)
    holding = [task.muscles.index(name) for name in ("BIClong", "BICshort", "BRA", "DeltPost")]
    assert np.all(independent.x[holding] > 5e-4)
    assert np.all(np.delete(independent.x, holding) < 1e-5)  # the triceps and the anterior deltoid rest


def test_cli_rejects_bad_input(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli.main(["report", "static-opt", "--model", "arm99", "--out", str(tmp_path)])
    assert "invalid choice: 'arm99'" in capsys.readouterr().err
    assert cli.main(["report", "static-opt", "--trials", "-1", "--out", str(tmp_path)]) == 2
    assert "--trials must be >= 0" in capsys.readouterr().err
