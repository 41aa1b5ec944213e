"""The start pose's activations (``envs.static_pose``): torques met to rounding, least sum of
squares, and clear errors for unreachable torques and bad bounds."""
import numpy as np
import pytest

from envs.mjcf import HandLoad
from envs.muscle import MIN_ACTIVATION
from envs.static_pose import StaticModel, hold_pose
from envs.task import TossTask

TWO_MUSCLES = StaticModel(name="two", muscle_names=("flexor", "extensor"), dof_names=("elbow",),
                          moment_arms=np.array([[0.02, -0.02]]), max_forces=np.array([1000.0, 1000.0]),
                          targets=np.array([15.0]))


@pytest.mark.parametrize("options", [{}, {"model": "arm26"}, {"muscle": "rigid"}, {"gravity": (0.0, -1.62, 0.0)},
                                     {"hand_load": HandLoad(kind="free_weight", mass=1.0)}])
def test_the_start_activations_meet_the_torques_and_no_feasible_neighbour_is_better(options):
    task = TossTask(**options).compile()
    problem = task.static_pose_problem(about=task.initial_activation if task.compliant else None)
    a, result = hold_pose(problem, lower=MIN_ACTIVATION, upper=1.0)
    assert result.success
    if not task.compliant:  # a compliant model's start is the fixed point of re-linearised solves
        np.testing.assert_array_equal(a, task.initial_activation)
    G = problem.moment_arms * problem.max_forces
    assert np.max(np.abs(G @ a - problem.targets)) < 1e-10  # N m
    assert np.all(a >= MIN_ACTIVATION) and np.all(a <= 1.0)
    null = np.linalg.svd(G)[2][G.shape[0]:]  # directions that keep the torques
    rng = np.random.default_rng(0)
    tried = 0
    for _ in range(2000):
        other = a + null.T @ rng.normal(scale=1e-3, size=null.shape[0])
        if np.all(other >= MIN_ACTIVATION) and np.all(other <= 1.0):
            tried += 1
            assert other @ other > a @ a
    assert tried > 0


def test_a_two_muscle_joint_uses_the_flexor_alone():
    a, result = hold_pose(TWO_MUSCLES, lower=0.0, upper=1.0)
    assert result.success
    np.testing.assert_allclose(a, [0.75, 0.0], atol=1e-7)
    assert abs(TWO_MUSCLES.moment_arms[0] @ (TWO_MUSCLES.max_forces * a) - 15.0) < 1e-12


def test_unreachable_torques_and_bad_bounds_are_named():
    with pytest.raises(ValueError, match=r"model 'two': target moments \[15.0\] N m are unreachable"):
        hold_pose(TWO_MUSCLES, lower=0.0, upper=0.5)
    with pytest.raises(ValueError, match="activation bounds need 0 <= lower <= upper <= 1"):
        hold_pose(TWO_MUSCLES, lower=0.6, upper=0.5)
    with pytest.raises(ValueError, match=r"lower must be a scalar or 2 values \(one per muscle\)"):
        hold_pose(TWO_MUSCLES, lower=[0.0, 0.0, 0.0], upper=1.0)
