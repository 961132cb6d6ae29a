"""The K-step ceiling: bounded IK certificates, limits of the box, and the two solvers agreeing."""

import numpy as np
import pytest

from kin_panda.oracle import (
    batched_closest,
    closest_distance,
    reachable_box,
    reachable_mask,
    success_ceiling,
)
from kin_panda.robot import load_panda


def test_reachable_box_is_q0_plus_minus_k_steps_within_limits():
    robot = load_panda()
    lower, upper = reachable_box(robot, max_steps=5)
    np.testing.assert_allclose(upper - robot.q0, np.minimum(0.25, robot.upper - robot.q0))
    np.testing.assert_allclose(robot.q0 - lower, np.minimum(0.25, robot.q0 - robot.lower))
    lower, upper = reachable_box(robot, max_steps=1000)
    np.testing.assert_allclose(lower, robot.lower)
    np.testing.assert_allclose(upper, robot.upper)


def test_ceiling_is_one_at_50_steps_and_strictly_lower_at_5():
    at_50 = success_ceiling(300, max_steps=50, seed=0)
    at_5 = success_ceiling(300, max_steps=5, seed=0)
    assert at_50 == 1.0
    assert 0.5 < at_5 < 1.0


def test_ceiling_grows_with_the_budget():
    goals = np.random.default_rng(3).uniform([-0.15, -0.15, 0], [0.15, 0.15, 0.3], (200, 3))
    ceilings = [success_ceiling(goals=goals, max_steps=k) for k in (1, 3, 5, 10)]
    assert ceilings == sorted(ceilings)
    assert ceilings[0] < ceilings[-1]


def test_batched_solver_certificates_are_real():
    """Every configuration stage 1 returns lies in the box and has the distance it claims."""
    robot = load_panda()
    lower, upper = reachable_box(robot, 5)
    goals = np.random.default_rng(4).uniform([-0.15, -0.15, 0], [0.15, 0.15, 0.3], (500, 3))
    q, distance = batched_closest(goals, robot, lower, upper)
    assert ((q >= lower - 1e-12) & (q <= upper + 1e-12)).all()
    reference = np.linalg.norm(np.array([robot.ee_position(qi) for qi in q]) - goals, axis=1)
    np.testing.assert_allclose(distance, reference, atol=1e-9)


def test_batched_solver_agrees_with_scipy_on_the_distance():
    robot = load_panda()
    lower, upper = reachable_box(robot, 5)
    goals = np.random.default_rng(5).uniform([-0.15, -0.15, 0], [0.15, 0.15, 0.3], (40, 3))
    _, batched = batched_closest(goals, robot, lower, upper)
    scipy_only = np.array([closest_distance(g, robot, lower, upper) for g in goals])
    np.testing.assert_allclose(batched, scipy_only, atol=2e-3)


def test_a_target_at_the_start_is_reachable_and_a_far_one_is_not():
    robot = load_panda()
    start = robot.ee_position(robot.q0)
    mask = reachable_mask(goals=np.array([start, start + [0.0, 0.0, 0.9]]), max_steps=1)
    assert mask.tolist() == [True, False]


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [({"max_steps": 0}, "max_steps"), ({"distance_threshold": 0}, "distance_threshold"),
     ({"n_targets": 0}, "n_targets")],
)  # fmt: skip
def test_bad_arguments_are_named(kwargs, field):
    with pytest.raises(ValueError, match=field):
        success_ceiling(**kwargs)
