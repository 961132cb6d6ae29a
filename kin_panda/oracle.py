"""The ceiling: the best success rate any policy can reach under a K-step budget.

From the start configuration q0, K steps of at most ``max_joint_delta_rad`` per joint reach exactly
the joint box ``|q - q0| <= K * max_joint_delta_rad`` within the limits (any point in it is reached
by K equal steps along the straight line, and the box grows with K, so success at an earlier step
is included). A target is reachable iff the tool can get within ``distance_threshold`` of it
somewhere in that box: a bounded inverse-kinematics problem, solved in two stages:

1. all targets at once: damped least squares (Levenberg-Marquardt on the 3x3 task-space system,
   joints at a bound that the step pushes outward frozen, the step clipped to the box) on the
   batched FK, with a finite-difference Jacobian. A target it brings within the threshold is
   certified reachable: the configuration found is in the box.
2. each target left over: ``scipy.optimize.least_squares`` (trust-region reflective, bounds) on
   Pinocchio's FK and analytic Jacobian, from stage 1's answer and from q0.

Both are local solvers, so a target reported unreachable could in rare cases be reachable from a
start not tried: the ceiling is a lower bound on the true one (a tight one: at K=50 it is 1.0 on
the goal box). scipy alone costs milliseconds a target (its own per-iteration overhead, not the
microseconds of FK), which is why stage 1 exists.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from kin_panda.robot import GOAL_HIGH_M, GOAL_LOW_M, PandaKinematics, load_panda


def reachable_box(
    robot: PandaKinematics, max_steps: int, max_joint_delta_rad: float = 0.05
) -> tuple[np.ndarray, np.ndarray]:
    """(7,), (7,) joint bounds reachable from q0 in ``max_steps`` steps, radians."""
    reach = max_steps * max_joint_delta_rad
    return np.maximum(robot.lower, robot.q0 - reach), np.minimum(robot.upper, robot.q0 + reach)


def closest_distance(
    goal: np.ndarray,
    robot: PandaKinematics,
    lower: np.ndarray,
    upper: np.ndarray,
    starts: tuple[np.ndarray, ...] = (),
    stop_below_m: float = 0.0,
) -> float:
    """Smallest tool-to-goal distance (m) over joint configurations in [lower, upper], by scipy.

    Solves from q0 and each of ``starts``; stops early once below ``stop_below_m``.
    """
    goal = np.asarray(goal, dtype=np.float64)

    def residual(q: np.ndarray) -> np.ndarray:
        return robot.ee_position(q) - goal

    best = np.inf
    for start in (*starts, robot.q0):
        result = least_squares(
            residual, np.clip(start, lower, upper), jac=robot.ee_jacobian, bounds=(lower, upper),
            method="trf", xtol=1e-8, ftol=1e-8, gtol=1e-8,
        )  # fmt: skip
        best = min(best, float(np.linalg.norm(result.fun)))
        if best < stop_below_m:
            break
    return best


def batched_closest(
    goals: np.ndarray,
    robot: PandaKinematics,
    lower: np.ndarray,
    upper: np.ndarray,
    iterations: int = 40,
    fd_step_rad: float = 1e-6,
) -> tuple[np.ndarray, np.ndarray]:
    """Box-constrained damped least squares for (M, 3) goals at once, from q0.

    Returns the (M, 7) configurations found (inside the box) and their (M,) distances, metres.
    """
    m = goals.shape[0]
    q = np.tile(np.clip(robot.q0, lower, upper), (m, 1))  # (M, 7)
    error = goals - robot.ee_positions(q)  # (M, 3)
    distance = np.linalg.norm(error, axis=1)
    damping = np.full(m, 1e-3)
    eye3, offsets = np.eye(3), np.eye(7) * fd_step_rad
    for _ in range(iterations):
        ee = goals - error
        jac = np.stack(
            [(robot.ee_positions(q + offsets[j]) - ee) / fd_step_rad for j in range(7)], axis=2
        )  # (M, 3, 7)
        gradient = np.einsum("mij,mi->mj", jac, error)  # (M, 7): the direction that helps
        frozen = ((q <= lower + 1e-12) & (gradient < 0)) | ((q >= upper - 1e-12) & (gradient > 0))
        jac = jac * ~frozen[:, None, :]
        system = jac @ jac.transpose(0, 2, 1) + damping[:, None, None] * eye3  # (M, 3, 3)
        step = np.einsum("mij,mi->mj", jac, np.linalg.solve(system, error[..., None])[..., 0])
        q_try = np.clip(q + step, lower, upper)
        error_try = goals - robot.ee_positions(q_try)
        distance_try = np.linalg.norm(error_try, axis=1)
        better = distance_try < distance
        q[better], error[better] = q_try[better], error_try[better]
        distance[better] = distance_try[better]
        damping = np.where(better, damping / 3.0, damping * 4.0).clip(1e-9, 1e3)
    return q, distance


def success_ceiling(
    n_targets: int = 10_000,
    max_steps: int = 5,
    seed: int = 0,
    distance_threshold: float = 0.05,
    max_joint_delta_rad: float = 0.05,
    goals: np.ndarray | None = None,
    robot: PandaKinematics | None = None,
) -> float:
    """Fraction of targets within ``distance_threshold`` of some K-step-reachable configuration.

    Targets are ``n_targets`` uniform draws from the goal box with ``numpy.random.default_rng(
    seed)``, or the (M, 3) array ``goals`` when given (then ``n_targets`` and ``seed`` are unused).
    """
    return float(
        reachable_mask(
            n_targets, max_steps, seed, distance_threshold, max_joint_delta_rad, goals, robot
        ).mean()
    )


def reachable_mask(
    n_targets: int = 10_000,
    max_steps: int = 5,
    seed: int = 0,
    distance_threshold: float = 0.05,
    max_joint_delta_rad: float = 0.05,
    goals: np.ndarray | None = None,
    robot: PandaKinematics | None = None,
) -> np.ndarray:
    """(M,) bool: which targets are reachable (see :func:`success_ceiling` for the arguments)."""
    if max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    if distance_threshold <= 0:
        raise ValueError(f"distance_threshold must be > 0 metres, got {distance_threshold}")
    robot = robot or load_panda()
    if goals is None:
        if n_targets < 1:
            raise ValueError(f"n_targets must be >= 1, got {n_targets}")
        goals = np.random.default_rng(seed).uniform(GOAL_LOW_M, GOAL_HIGH_M, (n_targets, 3))
    goals = np.asarray(goals, dtype=np.float64).reshape(-1, 3)
    lower, upper = reachable_box(robot, max_steps, max_joint_delta_rad)
    q_found, distance = batched_closest(goals, robot, lower, upper)
    reachable = distance < distance_threshold
    for i in np.flatnonzero(~reachable):
        best = closest_distance(goals[i], robot, lower, upper, (q_found[i],), distance_threshold)
        reachable[i] = best < distance_threshold
    return reachable
