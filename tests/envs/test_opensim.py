"""The OpenSim model built from our definition, and MuJoCo's agreement with it (needs opensim).

Tolerances are the values measured on this machine (OpenSim 4.6, MuJoCo 4.0.1) with headroom; each
test states the measured value.
"""
import json
import subprocess
import sys

import numpy as np
import pytest

from envs.validate_opensim import Case

opensim_test = pytest.mark.opensim

# Path length and moment arms, MuJoCo vs OpenSim path, on a 25 x 25 grid of the coordinate ranges
# (mm), per (model, muscle model). Muscles without wraps are the same polyline in both (measured
# < 1e-12 mm). Rigid: MuJoCo's stand-ins replace OpenSim's ellipsoids (fitted by envs.wrap_fit; the
# TRI cylinder is kept). Compliant: the ellipsoid-wrapped muscles follow OpenSim's tabulated paths
# (envs.path_tables), the others MuJoCo's (TRI cylinder). Bounds: about 10 % above the measured
# values given per muscle.
# Length max, measured. Rigid: Arm28 DeltAnt 0.861, DeltPost 1.708; Arm26 TRIlong 2.760, BIClong
# 0.487, BRA 0.0237, TRIlat/TRImed 0.00214. Compliant: Arm28 DeltAnt 1.05e-4, DeltPost 1.43e-4;
# Arm26 TRIlong 2.09e-4, BIClong 2.01e-3, BRA and TRIlat/TRImed as rigid.
PATH_TOLERANCE_MM = {
    ("arm28", "rigid"): {"DeltAnt": 0.95, "DeltPost": 1.9},
    ("arm26", "rigid"): {"TRIlong": 3.0, "BIClong": 0.54, "BRA": 0.026, "TRIlat": 0.0024, "TRImed": 0.0024},
    ("arm28", "thelen"): {"DeltAnt": 1.2e-4, "DeltPost": 1.6e-4},
    ("arm26", "thelen"): {"TRIlong": 2.3e-4, "BIClong": 2.2e-3, "BRA": 0.026, "TRIlat": 0.0024, "TRImed": 0.0024},
}
# Moment arm (RMS, max) per coordinate, measured. Rigid: Arm28 shoulder DeltAnt 2.303, 11.24 (4.7 %
# of its RMS), DeltPost 2.773, 13.42 (5.8 %); Arm26 shoulder TRIlong 5.644, 12.95 (23 %: its
# stand-in is fitted to lengths, see envs.models), BIClong 0.112, 0.464 (0.7 %); Arm26 elbow BRA
# 0.0691, 0.2145, TRIlat/TRImed 0.00787, 0.0229, TRIlong 0.00043, 0.00104 (the kept TRI cylinder's
# small error). Compliant: Arm28 shoulder DeltAnt 8.8e-5, 3.8e-4, DeltPost 9.2e-5, 4.3e-4; Arm26
# shoulder TRIlong 3.4e-5, 1.7e-4, BIClong 3.8e-3, 0.0192 (at -78.75 deg, by OpenSim's step at
# -78.43), elbow TRIlong 4.5e-6, 2.2e-5, BRA and TRIlat/TRImed as rigid. Every other (muscle,
# coordinate) < 1e-9.
MOMENT_ARM_TOLERANCE_MM = {
    ("arm28", "rigid"): {("DeltAnt", "r_shoulder_elev"): (2.55, 12.4), ("DeltPost", "r_shoulder_elev"): (3.05, 14.8)},
    ("arm26", "rigid"): {("TRIlong", "r_shoulder_elev"): (6.2, 14.2), ("BIClong", "r_shoulder_elev"): (0.125, 0.52),
                         ("BRA", "r_elbow_flex"): (0.076, 0.236), ("TRIlong", "r_elbow_flex"): (0.0005, 0.0012),
                         ("TRIlat", "r_elbow_flex"): (0.0087, 0.025), ("TRImed", "r_elbow_flex"): (0.0087, 0.025)},
    ("arm28", "thelen"): {("DeltAnt", "r_shoulder_elev"): (1e-4, 4.2e-4),
                          ("DeltPost", "r_shoulder_elev"): (1e-4, 4.8e-4)},
    ("arm26", "thelen"): {("TRIlong", "r_shoulder_elev"): (3.8e-5, 1.9e-4), ("BIClong", "r_shoulder_elev"): (4.2e-3, 0.021),
                          ("BIClong", "r_elbow_flex"): (1e-7, 1e-7),
                          ("BRA", "r_elbow_flex"): (0.076, 0.236), ("TRIlong", "r_elbow_flex"): (5e-6, 2.5e-5),
                          ("TRIlat", "r_elbow_flex"): (0.0087, 0.025), ("TRImed", "r_elbow_flex"): (0.0087, 0.025)},
}
EXACT_MM = 1e-9


def test_cases_parse_and_reject():
    assert [Case.parse(c).name for c in ("static", "const:0.20", "ramp:1", "random:3")] == \
        ["static", "const:0.2", "ramp:1", "random:3"]
    for bad in ("const", "const:1.5", "random:-1", "random:0.5", "ramp:x", "spline:1", "static:1"):
        with pytest.raises(ValueError, match=f"case '{bad}'"):  # the message quotes the case
            Case.parse(bad)


def test_product_imports_without_opensim():
    """opensim is optional: the modules and the CLI parser import without it, and the command
    reports the missing package as a clear error (exit 2), not a traceback."""
    code = ("import sys; sys.modules['opensim'] = None\n"
            "import envs.opensim_model, envs.validate_opensim\n"
            "from agents.cli import main\n"
            "sys.exit(main(['validate-opensim', '--model', 'arm28', '--cases', 'static', '--out', sys.argv[1]]))\n")
    proc = subprocess.run([sys.executable, "-c", code, "unused"], capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    assert "needs the optional opensim package" in proc.stderr


@pytest.fixture(scope="module")
def osim():
    import opensim  # the test extra installs it: a missing judge must fail, not skip

    return opensim


@opensim_test
@pytest.mark.parametrize("model", ["arm28", "arm26"])
def test_generated_model_follows_definition(osim, model, request):
    from envs.opensim_model import build_opensim_model

    task = request.getfixturevalue(model)
    d = task.definition
    m = build_opensim_model(d, stops=d.stops)
    m.initSystem()
    for b in d.bodies:
        body = m.getBodySet().get(b.name)
        assert body.getMass() == b.mass
        np.testing.assert_array_equal(body.getMassCenter().to_numpy(), b.com)
    for j in d.joints:
        c = m.getCoordinateSet().get(j.name)
        assert (c.getDefaultValue(), c.getRangeMin(), c.getRangeMax()) == (j.default, *j.range)
    for spec in d.muscles:
        mu = osim.Thelen2003Muscle.safeDownCast(m.getMuscles().get(spec.name))
        assert (mu.get_max_isometric_force(), mu.get_optimal_fiber_length(), mu.get_tendon_slack_length(),
                mu.get_pennation_angle_at_optimal(), mu.get_FmaxTendonStrain(), mu.get_ignore_tendon_compliance()) == \
            (spec.max_isometric_force, spec.optimal_fiber_length, spec.tendon_slack_length, spec.pennation_angle,
             spec.fmax_tendon_strain, False)
        wraps = mu.getGeometryPath().getWrapSet()
        assert [wraps.get(i).getWrapObjectName() for i in range(wraps.getSize())] == [w.wrap for w in spec.wraps]
    stops = [f for f in (m.getForceSet().get(i) for i in range(m.getForceSet().getSize()))
             if f.getConcreteClassName() == "CoordinateLimitForce"]
    assert len(stops) == len(d.stops)


@opensim_test
@pytest.mark.parametrize("muscle", ["thelen", "rigid"])
@pytest.mark.parametrize("model", ["arm28", "arm26"])
def test_path_lengths_match_mujoco_tendons(osim, model, muscle):
    from envs.task import TossTask
    from envs.validate_opensim import path_check

    result = path_check(TossTask(model=model, muscle=muscle).compile(), n_grid=25)
    for name, r in result["muscles"].items():
        assert r["length_max_mm"] <= PATH_TOLERANCE_MM[model, muscle].get(name, EXACT_MM), (name, r)
        for coordinate, rms in r["moment_arm_rms_mm"].items():
            rms_bound, max_bound = MOMENT_ARM_TOLERANCE_MM[model, muscle].get((name, coordinate), (EXACT_MM, EXACT_MM))
            assert rms <= rms_bound and r["moment_arm_max_mm"][coordinate] <= max_bound, (name, coordinate, r)


@opensim_test
@pytest.mark.parametrize("model, case, shoulder, elbow", [
    # Measured RMS joint-angle errors (deg) over the 2-s movement, MuJoCo's rigid-tendon mapping
    # against OpenSim's compliant Thelen muscles (envs.validate_opensim). Bounds: 1.5 x measured.
    ("arm28", "random:0", 5.05, 0.50),
    ("arm26", "ramp:0.3", 1.45, 1.25),
])
def test_forward_comparison(osim, model, case, shoulder, elbow):
    from envs.rollout import RolloutEngine
    from envs.task import TossTask
    from envs.validate_opensim import compare_case

    task = TossTask(model=model).compile()
    engine = RolloutEngine(task, nthread=1)
    try:
        result, mj, os_run = compare_case(task, engine, Case.parse(case), timing_repeats=1)
    finally:
        engine.close()
    np.testing.assert_allclose(os_run.q[0], task.start_pose, atol=1e-12)
    np.testing.assert_allclose(os_run.activation[0], task.initial_activation, atol=1e-12)
    assert os_run.times.shape == mj.times.shape and np.all(os_run.times == mj.times)
    assert result.rms_deg["r_shoulder_elev"] <= 1.5 * shoulder
    assert result.rms_deg["r_elbow_flex"] <= 1.5 * elbow
    assert result.rms_activation <= 1.5 * 0.0024
    assert result.opensim_wall_s > 0 and result.mujoco_wall_s > 0


@opensim_test
def test_cli_writes_summary(osim, tmp_path):
    from agents.cli import main

    out = tmp_path / "v"
    assert main(["validate-opensim", "--model", "arm28", "--cases", "const:0.2,static", "--grid", "4",
                 "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [c["case"] for c in summary["cases"]] == ["const:0.2", "static"]
    assert set(summary["cases"][0]["rms_deg"]) == {"r_shoulder_elev", "r_elbow_flex"}
    assert summary["static"]["arm28"]["paths"]["length_max_mm"] < 2.5
    assert len((out / "summary.csv").read_text().splitlines()) == 1 + 2 * 2
    assert (out / "arm28_const_0.2_joints.png").stat().st_size > 0
