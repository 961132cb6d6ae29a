"""The paper's evaluation protocol against a plain loop over single envs."""

import gymnasium as gym
import numpy as np
import pytest

import kin_panda
from algos.evaluate import EVAL_SEED, as_policy_fn, evaluate, evaluation_targets
from kin_panda.reach import GOAL_HIGH_M, GOAL_LOW_M


def towards_goal(obs: np.ndarray) -> np.ndarray:
    """A deterministic policy that is neither perfect nor useless: a Jacobian-free heuristic."""
    delta = obs[..., 10:13] - obs[..., 7:10]
    action = np.zeros((*obs.shape[:-1], 7), dtype=np.float32)
    action[..., 0] = 8 * delta[..., 1]
    action[..., 1] = 8 * delta[..., 0]
    action[..., 3] = 8 * delta[..., 0] - 8 * delta[..., 2]
    return np.clip(action, -1, 1)


def single_env_reference(policy, goals, max_steps):
    env = gym.make(kin_panda.ENV_ID, max_episode_steps=max_steps)
    success, steps = [], []
    for goal in goals:
        obs, _ = env.reset(options={"goal": goal})
        taken, terminated, truncated = 0, False, False
        while not (terminated or truncated):
            obs, _, terminated, truncated, _ = env.step(policy(obs[None])[0])
            taken += 1
        success.append(terminated)
        steps.append(taken if terminated else 0)
    return np.array(success), np.array(steps)


def test_batched_evaluation_equals_a_loop_over_single_envs():
    goals = evaluation_targets(300, seed=5)
    result = evaluate(towards_goal, goals=goals, max_steps=5)
    success, steps = single_env_reference(towards_goal, goals, 5)
    assert 0.02 < success.mean() < 0.98  # a policy that tells success from failure
    assert result.success_rate == pytest.approx(success.mean())
    expected = np.bincount(steps[success], minlength=6)[1:]
    assert result.steps_histogram == tuple(expected)
    assert result.mean_steps_on_success == pytest.approx(steps[success].mean())
    assert result.n_targets == 300 and result.max_steps == 5


def test_chunks_do_not_change_the_result():
    goals = evaluation_targets(500, seed=1)
    whole = evaluate(towards_goal, goals=goals)
    chunked = evaluate(towards_goal, goals=goals, chunk_size=64)
    assert whole == chunked


def test_targets_are_fixed_by_the_seed_and_inside_the_box():
    goals = evaluation_targets(1000)
    np.testing.assert_array_equal(goals, evaluation_targets(1000, EVAL_SEED))
    assert (goals >= GOAL_LOW_M).all() and (goals <= GOAL_HIGH_M).all()
    assert not np.array_equal(goals, evaluation_targets(1000, seed=1))
    with pytest.raises(ValueError, match="n_targets must be >= 1"):
        evaluation_targets(0)


def test_policies_of_every_kind():
    class SB3Like:
        def predict(self, obs, deterministic=True):
            return towards_goal(obs), None

    act = as_policy_fn(SB3Like())
    obs = np.zeros((2, 13), dtype=np.float32)
    np.testing.assert_array_equal(act(obs), towards_goal(obs))
    assert as_policy_fn(towards_goal) is towards_goal
    with pytest.raises(TypeError, match="predict"):
        as_policy_fn(42)


def test_the_ceiling_bounds_the_success_rate():
    result = evaluate(towards_goal, n_targets=200, with_ceiling=True)
    assert result.ceiling is not None and result.success_rate <= result.ceiling <= 1.0


def test_a_reloaded_checkpoint_scores_the_same(tmp_path):
    from algos.ppo import PPO, PPOConfig

    agent = PPO(PPOConfig(n_steps=256, batch_size=64, seed=0), env=kin_panda.ENV_ID)
    agent.learn(512)
    agent.save(tmp_path / "ppo.pt")
    again = PPO.load(tmp_path / "ppo.pt")
    assert evaluate(again, n_targets=2_000) == evaluate(agent, n_targets=2_000)
