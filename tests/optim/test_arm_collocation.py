"""Collocation of the arm's continuous MuJoCo dynamics (``optim.arm_collocation``) and
``predkin collocate arm28 --scheme trapezoid|hermite-simpson``, on a 0.2-s toss."""
from __future__ import annotations

import copy
import json
import re

import mujoco
import numpy as np
import pytest

from agents.cli import main as predkin
from envs import thelen
from envs.records import config_digest, run_status
from envs.task import TossTask
from optim.arm_collocation import MujocoDynamics, interval_excitations, replay, solve_toss
from optim.collocation import Trajectory

from helpers import read_run_result  # tests/helpers.py

SHORT = TossTask(duration=0.2)


@pytest.fixture(scope="module")
def short_task():
    return SHORT.compile()


@pytest.mark.parametrize("muscle", ["thelen", "rigid"])
def test_dynamics_are_the_derivative_of_mujocos_step(muscle):
    """xdot of a state is the limit of MuJoCo's Euler step from it: (step(x) - x) / h for the
    velocities and activations, and qpos_dot = qvel (semi-implicit Euler moves qpos by h qvel').
    The compliant fibres' rate is the continuous one: the engine's implicit fibre step is compared
    in the continuous mode, whose Euler step is that rate."""
    task = TossTask(duration=0.2, muscle=muscle).compile()
    m = task.model
    if task.compliant:
        m = copy.deepcopy(m)
        m.actuator_dynprm[thelen.is_thelen(m), thelen.MODE_SLOT] = thelen.MODES["continuous"]
        thelen.install_for(m)
    d = mujoco.MjData(m)
    dyn = MujocoDynamics(task)
    rng = np.random.default_rng(0)
    nq, nv = m.nq, m.nv
    for _ in range(5):
        mujoco.mj_setState(m, d, task.initial_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        d.qvel[:] = rng.uniform(-2, 2, nv)
        d.act[task.activation_index] = rng.uniform(0.05, 0.95, task.n_muscles)
        d.act[task.fiber_index] *= rng.uniform(0.95, 1.05, task.fiber_index.size)
        u = rng.uniform(0, 1, task.n_muscles)
        x = np.concatenate([d.qpos, d.qvel, d.act])
        xdot = dyn.value(x[None], u[None])[0]
        d.ctrl[: task.n_muscles] = u
        mujoco.mj_step(m, d)
        h = m.opt.timestep
        assert np.allclose((d.qvel - x[nq: nq + nv]) / h, xdot[nq: nq + nv], rtol=1e-9, atol=1e-9)
        assert np.allclose((d.act - x[nq + nv:]) / h, xdot[nq + nv:], rtol=1e-9, atol=1e-9)
        assert np.allclose(xdot[:nq], x[nq: nq + nv])
        if task.compliant:
            assert np.abs(xdot[nq + nv:][task.fiber_index]).max() > 0.1  # the fibres move


def test_interval_excitations_are_the_means_of_the_collocated_controls(short_task):
    """A control linear in time: each interval plays its mean, the value at the interval's middle."""
    times = np.linspace(0.0, 0.2, 7)  # points that do not fall on the 10-ms edges
    controls = np.stack([0.1 + 2.0 * times, 0.9 - 3.0 * times], axis=1)
    controls = np.hstack([controls, np.full((times.size, short_task.n_muscles - 2), 0.3)])
    traj = Trajectory("t", times, np.zeros((times.size, 1)), controls, 0.0, 0.0, 0.0, 0, "", True, 0, 0.0,
                      np.ones(times.size, bool))
    played = interval_excitations(short_task, traj)
    middles = (np.arange(short_task.n_controls) + 0.5) * short_task.task.control_dt
    assert played.shape == (short_task.n_controls, short_task.n_muscles)
    assert np.allclose(played[:, 0], 0.1 + 2.0 * middles) and np.allclose(played[:, 1], 0.9 - 3.0 * middles)
    assert np.allclose(played[:, 2:], 0.3)


COLLOCATED_MPS = {"trapezoid": 10.290, "hermite-simpson": 10.227}
"""The short toss's collocation objectives (21 nodes): a frozen copy of this code's output at commit
237ff95 (a regression check), met to 1e-3. Like the full toss's (docs/results.md) they lie above
the short reference (a), 9.264 m/s, as they satisfy their own discretisation, not the 1-ms steps."""


@pytest.mark.parametrize("scheme", ["trapezoid", "hermite-simpson"])
def test_short_toss_collocates_and_replays_close(short_task, scheme):
    """Over 0.2 s the unstable arm drifts little: the replay of the collocated excitations is
    feasible and near the collocation's own objective (over 2 s it is not: docs/results.md)."""
    traj, excitations = solve_toss(short_task, nodes=21, scheme=scheme)
    assert traj.success and traj.max_violation < 1e-6
    own = -traj.objective
    assert own == pytest.approx(COLLOCATED_MPS[scheme], rel=1e-3)
    assert np.all((traj.controls >= -1e-8) & (traj.controls <= 1 + 1e-8))
    record = replay(short_task, excitations).metrics.record(0)
    assert record["feasible"]
    assert abs(record["objective_mps"] - own) / own < 0.05


def test_command_writes_the_collocation_and_its_replay(tmp_path, capsys):
    out = tmp_path / "trapezoid"
    code = predkin(["collocate", "arm28", "--scheme", "trapezoid", "--duration", "0.2", "--nodes", "21",
                    "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr()
    assert "by its own defects" in printed.out and "replayed open loop" in printed.out
    result = read_run_result(out)
    extra = result.extra
    shown = [int(k) for k in re.findall(r"collocation of arm28: .*?\| (\d+)/3000", printed.err)]
    assert shown and 0 < max(shown) <= extra["iterations"] and shown == sorted(shown)  # a bar that advances
    assert result.method == "collocation/trapezoid" and extra["nodes"] == 21 and extra["success"]
    own = extra["objective_collocation_mps"]
    assert own == extra["replay"]["objective_method_mps"]
    assert result.objective_mps == extra["replay"]["objective_replayed_mps"]
    assert extra["replay"]["relative_error"] == pytest.approx(abs(result.objective_mps - own) / own)
    for name in ("collocation_vs_replay.png", "trajectory_joints.png", "trajectory_excitations.png",
                 "trajectory_lengths.png"):
        assert (out / name).stat().st_size > 10_000, name
    assert (out / "trajectory.csv").exists()
    status, config = run_status(out), json.loads((out / "config.json").read_text())
    assert status["status"] == "complete" and status["digest"] == config["digest"] == config_digest(config)
