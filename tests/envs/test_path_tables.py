"""OpenSim's own muscle paths as tables (envs.path_tables) and the compliant models that follow them.

Expected values come from OpenSim 4.6 evaluating the project's own definition.
"""
import mujoco
import numpy as np
import opensim
import pytest

from envs.models import ARM26, ARM28
from envs.opensim_model import build_opensim_model
from envs.path_tables import tables
from envs.path_tabulation import tabulate
from envs.task import TossTask


@pytest.mark.opensim
@pytest.mark.parametrize("model", ["arm28", "arm26"])
def test_shipped_tables_are_what_the_definition_gives(model):
    """The shipped tables regenerate from the definition (a regression check of envs/data)."""
    fresh = {(row["muscle"], row["coordinate"]): row for row in tabulate(model)["tables"]}
    shipped = [part for path in tables(model).values() for part in path.parts]
    assert sorted((p.muscle, p.coordinate) for p in shipped) == sorted(fresh)
    for table in shipped:
        row = fresh[table.muscle, table.coordinate]
        assert (row["start"], row["step"], len(row["length"])) == (table.start, table.step, len(table.length))
        np.testing.assert_allclose(table.length, row["length"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(table.moment_arm, row["moment_arm"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(table.valid, row["valid"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.reshape(table.steps, (-1, 2)), np.reshape(row.get("steps", []), (-1, 2)), atol=1e-9)
        np.testing.assert_allclose(np.reshape(table.bridged, (-1, 2)), np.reshape(row.get("bridged", []), (-1, 2)), atol=1e-9)


def test_tables_know_where_the_wraps_release():
    """DeltAnt's path is valid above -70.89 deg of shoulder elevation, DeltPost's below 161.03 deg
    (OpenSim's paths jump there); both tables cover the task's range with the stops' 5 deg."""
    t = {name: path.parts[0] for name, path in tables("arm28").items()}
    assert np.degrees(t["DeltAnt"].valid[0]) == pytest.approx(-70.8865, abs=1e-3)
    assert np.degrees(t["DeltPost"].valid[1]) == pytest.approx(161.0274, abs=1e-3)
    for table in t.values():
        end = table.start + table.step * (len(table.length) - 1)
        assert table.start <= np.radians(-70.0) + 1e-9 and end >= np.radians(160.0) - 1e-9


def test_tables_know_where_opensims_paths_jump():
    """Arm26's long heads wrap over ellipsoids on which OpenSim's path is not continuous (scanned by
    tabulate in OpenSim 4.6): BIClong's length glitches by 87 mm between 29.50 and 29.64 deg of
    shoulder elevation (bridged), TRIlong's by 8.5 mm between -16.60 and -16.52 deg and by 0.8 mm
    between 113.02 and 113.13 deg; TRIlong's steps by +1.98, +2.70, -0.84, -0.51 and -7.95 mm at
    41.61, 70.83, 113.16, 117.85 and 144.59 deg and BIClong's by -0.59 and -1.69 mm at -78.43 and
    31.27 deg stay in the tables, as OpenSim has them. Both paths cover the whole scanned range (no
    release)."""
    t = tables("arm26")
    tri, bic = t["TRIlong"].parts[0], t["BIClong"].parts[0]
    np.testing.assert_allclose(np.degrees(bic.bridged), [[29.50, 29.64]], atol=0.01)
    np.testing.assert_allclose(np.degrees(tri.bridged), [[-16.60, -16.52], [113.02, 113.13]], atol=0.01)
    np.testing.assert_allclose(np.degrees([at for at, _ in tri.steps]), [41.61, 70.83, 113.16, 117.85, 144.59],
                               atol=0.01)
    np.testing.assert_allclose([1e3 * jump for _, jump in tri.steps], [1.98, 2.70, -0.84, -0.51, -7.95], atol=0.01)
    np.testing.assert_allclose(np.degrees([at for at, _ in bic.steps]), [-78.43, 31.27], atol=0.01)
    np.testing.assert_allclose([1e3 * jump for _, jump in bic.steps], [-0.59, -1.69], atol=0.01)
    for path in t.values():
        assert path.coordinates == ("r_shoulder_elev", "r_elbow_flex")
        for part in path.parts:
            assert part.valid[0] < part.start + 1e-9 and part.start + part.step * (len(part.length) - 1) <= part.valid[1] + 1e-9
            assert not part.bridged or part.coordinate == "r_shoulder_elev"


def _opensim_paths(definition, poses):
    """OpenSim's path lengths and moment arms (shoulder, elbow) of the tabulated muscles at poses."""
    opensim.Logger.setLevelString("warn")
    model = build_opensim_model(definition)
    state = model.initSystem()
    coords = [model.getCoordinateSet().get(c) for c in definition.coordinate_names]
    out = {}
    for name in tables(definition.name):
        muscle = model.getMuscles().get(name)
        lengths, arms = [], []
        for pose in poses:
            for c, q in zip(coords, pose):
                c.setValue(state, float(q), False)
            model.realizePosition(state)
            lengths.append(muscle.getLength(state))
            arms.append([muscle.computeMomentArm(state, c) for c in coords])
        out[name] = np.array(lengths), np.array(arms)
    return out


@pytest.mark.opensim
@pytest.mark.parametrize("definition", [ARM28, ARM26], ids=["arm28", "arm26"])
def test_table_interpolation_is_opensims_path(definition):
    """Between the grid points the interpolated length and moment arms are OpenSim's, at random
    poses over the task's ranges, away from the jumps that OpenSim's own path makes (within a grid
    step of them the table steps smoothly where OpenSim's path jumps). Measured, OpenSim 4.6, 200
    poses: Arm28 length within 0.5 um, moment arms within 42 um; Arm26 within 0.9 um and 0.17 um at
    every pose but one, BIClong at 91.07 deg of shoulder elevation, 34 um and 0.37 mm off, where
    OpenSim's moment arm jumps by 1.25 mm, below the tables' ``ARM_JUMP``."""
    rng = np.random.default_rng(0)
    task = TossTask(model=definition.name).compile()
    lo, hi = np.array([task.ranges[c] for c in task.coordinates]).T
    poses = rng.uniform(lo, hi, size=(200, 2))
    paths = tables(definition.name)
    for part in (p for path in paths.values() for p in path.parts):
        if part.coordinate == "r_shoulder_elev":
            jumps = [at for at, _ in part.steps + part.arm_steps] + [e for g in part.bridged for e in g]
            poses = poses[[all(abs(q - at) > part.step for at in jumps) for q in poses[:, 0]]]
    assert len(poses) > 150
    expected = _opensim_paths(definition, poses)
    for name, path in paths.items():
        columns = [task.coordinates.index(c) for c in path.coordinates]
        length, arms = path.evaluate(poses[:, columns])
        os_length, os_arms = expected[name]
        length_error = np.abs(length - os_length)
        arm_error = np.abs(arms - os_arms[:, columns]).max(axis=1)
        assert np.count_nonzero(length_error >= 1e-6) <= (1 if definition is ARM26 else 0), name
        assert np.count_nonzero(arm_error >= 5e-5) <= (1 if definition is ARM26 else 0), name
        assert length_error.max() < 5e-5 and arm_error.max() < 5e-4, name
        others = [j for j in range(2) if j not in columns]
        assert np.abs(os_arms[:, others]).max(initial=0.0) < 1e-12  # the table covers every coordinate it moves


@pytest.mark.parametrize("model", ["arm28", "arm26"])
def test_tabulated_muscles_act_on_their_joints(model):
    """In the compliant model a tabulated muscle's actuator acts on its first table's joint, and a
    two-joint muscle's companion actuator on the second's, each with the table's moment arm times
    the tendon force; the rigid model keeps its tendons."""
    task = TossTask(model=model, muscle="thelen").compile()
    m = task.model
    data = mujoco.MjData(m)
    mujoco.mj_setState(m, data, task.initial_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    data.qpos[:] += [0.3, 0.2]  # away from the start, where the muscles are at rest
    data.qvel[:] = [1.0, -2.0]
    mujoco.mj_forward(m, data)
    lengths = task.muscle_lengths(data.qpos, data.ten_length[: task.n_muscles])
    forces = task.tendon_forces(data.act[task.activation_index], data.act[task.fiber_index], lengths)
    assert set(task.path_tables) == {task.muscles.index(n) for n in
                                     (("DeltAnt", "DeltPost") if model == "arm28" else ("TRIlong", "BIClong"))}
    torque = np.zeros(m.nv)
    for i, path in task.path_tables.items():
        actuators = [i] + [m.actuator(f"{path.muscle}_{c}").id for c in path.coordinates[1:]]
        arms = path.evaluate(data.qpos[[m.joint(c).qposadr[0] for c in path.coordinates]])[1]
        for actuator, coordinate, arm in zip(actuators, path.coordinates, arms):
            assert m.actuator_trntype[actuator] == mujoco.mjtTrn.mjTRN_JOINT
            assert m.actuator_trnid[actuator, 0] == m.joint(coordinate).id
            assert data.actuator_force[actuator] == pytest.approx(forces[i] * arm, rel=1e-12)
            torque[m.joint(coordinate).dofadr[0]] += forces[i] * arm
    tabulated_joints = {m.joint(c).dofadr[0] for path in task.path_tables.values() for c in path.coordinates}
    assert all(abs(torque[j]) > 0.1 for j in tabulated_joints)
    rigid = TossTask(model=model, muscle="rigid").compile()
    assert rigid.path_tables == {} and rigid.model.nu == rigid.n_muscles
    for i in task.path_tables:
        assert rigid.model.actuator(task.muscles[i]).trntype[0] == mujoco.mjtTrn.mjTRN_TENDON


def test_a_two_joint_muscle_lengthens_at_its_moment_arms():
    """The fibre of a two-joint tabulated muscle sees the lengthening speed -(r1 qdot1 + r2 qdot2):
    its path length over one physics step of a moving arm changes by that speed times the step
    (to second order)."""
    task = TossTask(model="arm26", muscle="thelen").compile()
    path = task.path_tables[task.muscles.index("TRIlong")]
    q0, qdot, h = np.array([0.4, 1.1]), np.array([2.0, -3.0]), 1e-5
    l0, arms = path.evaluate(q0)
    l1, _ = path.evaluate(q0 + h * qdot)
    assert (l1 - l0) / h == pytest.approx(-(arms @ qdot), rel=1e-3)


def test_a_diverged_angle_gives_a_nan_path_not_a_crash():
    """A NaN coordinate (a state that diverged, or an RK4 stage from one) has no grid index: the
    native table returns NaN instead of reading outside its data, and MuJoCo's own check of the
    state then reports the failure."""
    from envs import thelen

    table = next(iter(tables("arm28").values())).parts[0]
    length, slope = thelen.table_path(table.data(), np.array([np.nan, 0.1]))
    assert np.isnan(length[0]) and np.isnan(slope[0])
    assert np.isfinite(length[1]) and np.isfinite(slope[1])
