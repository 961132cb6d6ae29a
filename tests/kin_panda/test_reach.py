"""KinPandaReach-v0: the Gymnasium contract, the task's rules, determinism and bad input."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import kin_panda
from kin_panda.reach import GOAL_HIGH_M, GOAL_LOW_M, KinPandaReachEnv, KinPandaReachGoalEnv


def test_check_env_passes_without_a_warning():
    for obs_type in ("state", "dict"):
        env = gym.make(kin_panda.ENV_ID, obs_type=obs_type)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            check_env(env.unwrapped)


def test_registration_and_spaces():
    env = gym.make(kin_panda.ENV_ID)
    assert env.spec.max_episode_steps == 50
    assert env.action_space == gym.spaces.Box(-1, 1, (7,), np.float32)
    assert env.observation_space.shape == (13,)
    assert env.observation_space.dtype == np.float32


def test_reset_starts_at_neutral_with_a_goal_in_the_box():
    env = KinPandaReachEnv()
    for seed in range(20):
        obs, info = env.reset(seed=seed)
        np.testing.assert_allclose(obs[:7], [0, 0.41, 0, -1.85, 0, 2.26, 0.79], atol=1e-7)
        goal = obs[10:]
        assert (goal >= GOAL_LOW_M - 1e-7).all() and (goal <= GOAL_HIGH_M + 1e-7).all()
        np.testing.assert_allclose(obs[7:10], env.robot.ee_position(env.q), atol=1e-6)
        assert info["distance"] == pytest.approx(np.linalg.norm(obs[7:10] - goal), abs=1e-6)


def test_step_moves_joints_by_0_05_times_the_clipped_action():
    env = KinPandaReachEnv()
    env.reset(seed=0)
    q_before = env.q
    action = np.array([1, -1, 0.5, 3.0, -7.0, 0, 0.2], dtype=np.float32)
    env.step(action)
    np.testing.assert_allclose(env.q - q_before, 0.05 * np.clip(action, -1, 1), atol=1e-7)


def test_joints_stay_within_limits():
    env = KinPandaReachEnv()
    env.reset(seed=0)
    for _ in range(200):
        env.step(np.ones(7, dtype=np.float32))
    np.testing.assert_allclose(env.q, env.robot.upper)
    for _ in range(300):
        env.step(-np.ones(7, dtype=np.float32))
    np.testing.assert_allclose(env.q, env.robot.lower)


def test_dense_reward_is_minus_distance_and_terminates_below_5_cm():
    env = KinPandaReachEnv()
    env.reset(seed=0)
    q_target = env.q + np.array([0.1, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0])
    goal = env.robot.ee_position(q_target)
    env.reset(options={"goal": goal})
    _, reward, terminated, truncated, info = env.step(np.zeros(7, dtype=np.float32))
    assert reward == pytest.approx(-info["distance"])
    assert info["distance"] > 0.05 and not terminated and not info["is_success"]
    action = np.array([1.0, 0, 0, 0.5, 0, 0, 0], dtype=np.float32)
    _, reward, terminated, truncated, info = env.step(action)
    _, reward, terminated, truncated, info = env.step(action)
    assert info["distance"] < 1e-9 and terminated and info["is_success"] and not truncated


def test_sparse_reward():
    env = KinPandaReachEnv(reward_type="sparse")
    env.reset(seed=0, options={"goal": env.robot.ee_position(env.robot.q0) + [0, 0, 0.02]})
    _, reward, terminated, _, _ = env.step(np.zeros(7, dtype=np.float32))
    assert reward == 0.0 and terminated
    env.reset(seed=0, options={"goal": [0.15, 0.15, 0.3]})
    _, reward, terminated, _, _ = env.step(np.zeros(7, dtype=np.float32))
    assert reward == -1.0 and not terminated


def test_time_limit_truncates_at_50_and_at_5_when_asked():
    for limit in (50, 5):
        env = gym.make(kin_panda.ENV_ID, max_episode_steps=limit)
        env.reset(seed=0, options={"goal": [0.15, 0.15, 0.3]})
        flags = [env.step(np.zeros(7, dtype=np.float32))[3] for _ in range(limit)]
        assert flags == [False] * (limit - 1) + [True]


def test_compute_reward_works_on_batches():
    env = gym.make(kin_panda.ENV_ID, obs_type="dict").unwrapped
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    achieved = np.zeros((4, 3))
    desired = np.array([[0, 0, 0.01], [0, 0, 0.1], [0.3, 0.4, 0], [0, 0, 0]])
    np.testing.assert_allclose(env.compute_reward(achieved, desired, {}), [-0.01, -0.1, -0.5, 0])
    sparse = KinPandaReachGoalEnv(reward_type="sparse")
    np.testing.assert_array_equal(sparse.compute_reward(achieved, desired, {}), [0, -1, -1, 0])


def test_same_seed_same_trajectory():
    def rollout(seed):
        env = gym.make(kin_panda.ENV_ID)
        env.action_space.seed(seed)
        out = [env.reset(seed=seed)[0]]
        for _ in range(120):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            out.append(np.append(obs, reward))
            if terminated or truncated:
                out.append(env.reset()[0])
        return np.concatenate(out)

    np.testing.assert_array_equal(rollout(7), rollout(7))
    assert not np.array_equal(rollout(7), rollout(8))


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.array([np.nan, 0, 0, 0, 0, 0, 0]), "finite"),
        (np.array([0, 0, np.inf, 0, 0, 0, 0]), "finite"),
        (np.zeros(6), "shape"),
        (np.zeros((1, 7)), "shape"),
        (np.array(["a"] * 7), "real numbers"),
    ],
)
def test_bad_action_raises_and_leaves_the_state_unchanged(action, message):
    env = KinPandaReachEnv()
    env.reset(seed=0)
    env.step(np.full(7, 0.3, dtype=np.float32))
    q, goal = env.q, env.goal
    with pytest.raises(ValueError, match=message):
        env.step(action)
    np.testing.assert_array_equal(env.q, q)
    np.testing.assert_array_equal(env.goal, goal)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"distance_threshold": -0.01}, "distance_threshold"),
        ({"distance_threshold": float("nan")}, "distance_threshold"),
        ({"max_joint_delta_rad": 0}, "max_joint_delta_rad"),
        ({"reward_type": "shaped"}, "reward_type"),
        ({"obs_type": "pixels"}, "obs_type"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_constructor_arguments_are_named(kwargs, name):
    with pytest.raises(ValueError, match=name):
        KinPandaReachEnv(**kwargs)


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"goal": [0.5, 0, 0.1]}, "outside the goal box"),
        ({"goal": [np.nan, 0, 0.1]}, "finite"),
        ({"q": [0, 0, 0, 0, 0, 0, 0]}, "outside the joint limits"),  # joint 4 must be < -0.07
        ({"target": [0, 0, 0]}, "unknown reset option"),
        ({"goal": [0.1, 0.1]}, r"options\['goal'\] has shape \(2,\); expected \(3,\) \(metres\)"),
        ({"goal": "abc"}, r"options\['goal'\] must be numbers in metres"),
        ({"q": [0.0] * 6}, r"options\['q'\] has shape \(6,\); expected \(7,\) \(radians\)"),
    ],
)
def test_bad_reset_options_are_named(options, message):
    env = KinPandaReachEnv()
    with pytest.raises(ValueError, match=message):
        env.reset(seed=0, options=options)


def test_pinned_start_configuration():
    env = KinPandaReachEnv()
    q = env.robot.q0 + 0.1
    obs, _ = env.reset(seed=0, options={"q": q})
    np.testing.assert_allclose(obs[:7], q, atol=1e-6)


def test_rgb_array_render_shows_something():
    env = gym.make(kin_panda.ENV_ID, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.std() > 10  # not a blank canvas
    env.step(np.ones(7, dtype=np.float32))
    assert not np.array_equal(env.render(), frame)  # the arm moved
    env.close()


@pytest.mark.parametrize("obs_type", ["state", "dict"])
def test_sb3_accepts_the_env(obs_type):
    env_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        env_checker.check_env(gym.make(kin_panda.ENV_ID, obs_type=obs_type).unwrapped, warn=True)
