"""Task options of the start state and the constraints' safety margins, and their command-line flags."""
import numpy as np
import pytest

from agents.cli import build_parser
from agents.cli.options import task_from_args
from envs.task import TossTask


def test_start_activation_sets_every_muscle():
    task = TossTask(start_activation=0.05).compile()
    np.testing.assert_array_equal(task.initial_activation, np.full(task.n_muscles, 0.05))
    default = TossTask().compile()
    assert not np.allclose(default.initial_activation, 0.05)  # the static-pose solution otherwise
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="start_activation must be in"):
            TossTask(start_activation=bad).compile()


def test_margins_tighten_the_constraints_but_not_the_stops():
    plain, tight = TossTask().compile(), TossTask(angle_margin=0.1, position_margin=0.02).compile()
    for name, (lo, hi) in plain.ranges.items():
        assert tight.ranges[name] == pytest.approx((lo + 0.1, hi - 0.1))
    assert tight.hyperextension_limit == pytest.approx(0.1) and tight.anterior_limit == pytest.approx(0.02)
    np.testing.assert_array_equal(tight.model.jnt_range, plain.model.jnt_range)
    q = np.tile(plain.start_pose, (1, 5, 1))
    pos, vel = np.array([[0.05, 0.0, 0.0]]), np.zeros((1, 3))
    a, b = plain.metrics(q, pos, vel), tight.metrics(q, pos, vel)
    assert b.constraints["hand_anterior"][0] == pytest.approx(a.constraints["hand_anterior"][0] - 0.02)
    assert b.constraints["elbow_hyperextension"][0] == pytest.approx(a.constraints["elbow_hyperextension"][0] - 0.1)
    with pytest.raises(ValueError, match="angle_margin must be >= 0"):
        TossTask(angle_margin=-0.1).compile()
    with pytest.raises(ValueError, match="closes the range of r_elbow_flex"):
        TossTask(angle_margin=2.0).compile()


def test_flags_are_in_degrees_and_metres():
    args = build_parser().parse_args(["simulate", "--constant", "0.2", "--start-activation", "0.05", "--stop-margin",
                                      "3", "--angle-margin", "1", "--position-margin", "0.01", "--muscle", "thelen"])
    task = task_from_args(args)
    assert task.start_activation == 0.05 and task.muscle == "thelen" and task.position_margin == 0.01
    assert task.stop_margin == pytest.approx(np.radians(3.0)) and task.angle_margin == pytest.approx(np.radians(1.0))
    default = task_from_args(build_parser().parse_args(["simulate", "--constant", "0.2"]))
    assert default == TossTask()
