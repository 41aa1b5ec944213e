"""OpenSim's deltoid paths as tables (envs.path_tables) and the compliant model that follows them.

Expected values come from OpenSim 4.6 evaluating the project's own definition.
"""
import mujoco
import numpy as np
import opensim
import pytest

from envs.models import ARM28
from envs.opensim_model import build_opensim_model
from envs.path_tables import tables, tabulate
from envs.task import TossTask


@pytest.mark.opensim
def test_shipped_tables_are_what_the_definition_gives():
    """The shipped tables regenerate from the definition (a regression check of envs/data)."""
    fresh = {row["muscle"]: row for row in tabulate("arm28")["tables"]}
    for name, table in tables("arm28").items():
        row = fresh[name]
        assert (row["start"], row["step"], len(row["length"])) == (table.start, table.step, len(table.length))
        np.testing.assert_allclose(table.length, row["length"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(table.moment_arm, row["moment_arm"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(table.valid, row["valid"], rtol=0, atol=1e-9)


def test_tables_know_where_the_wraps_release():
    """DeltAnt's path is valid above -70.89 deg of shoulder elevation, DeltPost's below 161.03 deg
    (OpenSim's paths jump there); both tables cover the task's range with the stops' 5 deg."""
    t = tables("arm28")
    assert np.degrees(t["DeltAnt"].valid[0]) == pytest.approx(-70.8865, abs=1e-3)
    assert np.degrees(t["DeltPost"].valid[1]) == pytest.approx(161.0274, abs=1e-3)
    for table in t.values():
        end = table.start + table.step * (len(table.length) - 1)
        assert table.start <= np.radians(-70.0) + 1e-9 and end >= np.radians(160.0) - 1e-9


@pytest.mark.opensim
def test_table_interpolation_is_opensims_path():
    """Between the grid points the interpolated length and moment arm are OpenSim's (measured over
    [-70, 150] deg: length within 0.5 um, moment arm within 42 um)."""
    opensim.Logger.setLevelString("warn")
    model = build_opensim_model(ARM28)
    state = model.initSystem()
    shoulder = model.getCoordinateSet().get("r_shoulder_elev")
    for name, table in tables("arm28").items():
        muscle = model.getMuscles().get(name)
        q = np.radians(np.linspace(-70.0, 150.0, 157)) + 0.5 * table.step
        lengths, arms = [], []
        for x in q:
            shoulder.setValue(state, float(x), False)
            model.realizePosition(state)
            lengths.append(muscle.getLength(state))
            arms.append(muscle.computeMomentArm(state, shoulder))
        length, minus_arm = table.evaluate(q)
        assert np.abs(length - lengths).max() < 1e-6
        assert np.abs(-minus_arm - arms).max() < 5e-5


def test_tabulated_muscles_act_on_their_joint():
    """In the compliant model the deltoids' actuators act on the shoulder with the table's moment arm
    times the tendon force; the rigid model keeps its tendons."""
    task = TossTask(model="arm28", muscle="thelen").compile()
    m = task.model
    shoulder = m.joint("r_shoulder_elev").id
    for name in ("DeltAnt", "DeltPost"):
        actuator = m.actuator(name)
        assert actuator.trntype[0] == mujoco.mjtTrn.mjTRN_JOINT and actuator.trnid[0] == shoulder
    data = mujoco.MjData(m)
    mujoco.mj_setState(m, data, task.initial_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_forward(m, data)
    lengths = task.muscle_lengths(data.qpos, data.ten_length[: task.n_muscles])
    forces = task.tendon_forces(data.act[task.activation_index], data.act[task.fiber_index], lengths)
    for i, table in task.path_tables.items():
        minus_arm = table.evaluate(data.qpos[m.joint(table.coordinate).qposadr[0]])[1]
        assert data.actuator_force[i] == pytest.approx(-forces[i] * minus_arm, rel=1e-12)
    rigid = TossTask(model="arm28", muscle="rigid").compile()
    assert rigid.path_tables == {}
    assert rigid.model.actuator("DeltAnt").trntype[0] == mujoco.mjtTrn.mjTRN_TENDON


def test_a_diverged_angle_gives_a_nan_path_not_a_crash():
    """A NaN coordinate (a state that diverged, or an RK4 stage from one) has no grid index: the
    native table returns NaN instead of reading outside its data, and MuJoCo's own check of the
    state then reports the failure."""
    from envs import thelen

    table = next(iter(tables("arm28").values()))
    length, slope = thelen.table_path(table.data(), np.array([np.nan, 0.1]))
    assert np.isnan(length[0]) and np.isnan(slope[0])
    assert np.isfinite(length[1]) and np.isfinite(slope[1])
