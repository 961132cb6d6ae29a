"""GAE against a slow loop, analytic cases, SB3's RolloutBuffer, and truncation handling."""

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.buffers import RolloutBuffer

from algos.core.gae import compute_gae


def slow_gae(rewards, values, next_values, terminated, truncated, gamma, lam):
    """Textbook GAE, one sub-env and one step at a time, in Python floats."""
    T, N = len(rewards), len(rewards[0])
    advantages = np.zeros((T, N))
    for i in range(N):
        running = 0.0
        for t in reversed(range(T)):
            bootstrap = 0.0 if terminated[t][i] else gamma * next_values[t][i]
            delta = rewards[t][i] + bootstrap - values[t][i]
            if terminated[t][i] or truncated[t][i]:
                running = 0.0  # the next row is another episode
            running = delta + gamma * lam * running
            advantages[t, i] = running
    return advantages


def random_rollout(T=40, N=3, seed=0):
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=(T, N))
    values = rng.normal(size=(T, N))
    next_values = np.concatenate([values[1:], rng.normal(size=(1, N))])
    terminated = rng.random((T, N)) < 0.1
    truncated = ~terminated & (rng.random((T, N)) < 0.1)
    final_values = rng.normal(size=(T, N))  # V(final obs), used where truncated
    next_values = np.where(truncated, final_values, next_values)
    return rewards, values, next_values, terminated, truncated


def gae(rewards, values, next_values, terminated, truncated, gamma, lam):
    tensors = [torch.as_tensor(x, dtype=torch.float64) for x in (rewards, values, next_values)]
    flags = [torch.as_tensor(x) for x in (terminated, truncated)]
    return compute_gae(*tensors, *flags, gamma, lam)


@pytest.mark.parametrize(("gamma", "lam"), [(0.99, 0.95), (0.9, 0.0), (1.0, 1.0), (0.97, 0.5)])
def test_gae_matches_a_slow_loop(gamma, lam):
    data = random_rollout(seed=int(gamma * 100 + lam * 10))
    advantages, returns = gae(*data, gamma, lam)
    np.testing.assert_allclose(advantages.numpy(), slow_gae(*data, gamma, lam), atol=1e-12)
    np.testing.assert_allclose(returns.numpy(), advantages.numpy() + data[1], atol=1e-12)


def test_lambda_zero_gives_the_td_error():
    rewards, values, next_values, terminated, truncated = random_rollout(seed=3)
    advantages, _ = gae(rewards, values, next_values, terminated, truncated, 0.9, 0.0)
    td = rewards + 0.9 * (1 - terminated) * next_values - values
    np.testing.assert_allclose(advantages.numpy(), td, atol=1e-12)


def test_constant_reward_without_end_has_return_one_over_one_minus_gamma():
    gamma, T = 0.9, 400
    rewards = np.ones((T, 1))
    zeros = np.zeros((T, 1))
    flags = np.zeros((T, 1), dtype=bool)
    _, returns = gae(rewards, zeros, zeros, flags, flags, gamma, 1.0)
    # lambda = 1, V = 0: the return is the discounted sum, 1/(1 - gamma) far from the end.
    assert returns[0, 0].item() == pytest.approx(1 / (1 - gamma), rel=1e-12)
    assert returns[-1, 0].item() == pytest.approx(1.0)
    # With the true value everywhere, every advantage is zero and returns equal V.
    v = np.full((T, 1), 1 / (1 - gamma))
    advantages, returns = gae(rewards, v, v, flags, flags, gamma, 0.95)
    np.testing.assert_allclose(advantages.numpy(), 0.0, atol=1e-12)


def test_truncation_bootstraps_and_the_wrong_variant_fails():
    """SB3's infinite-horizon check: reward 1 forever, cut every 5 steps by a time limit.

    The value of every state is 1/(1 - gamma); with truncation bootstrapped from V(final obs)
    GAE leaves the true values unchanged (zero advantages). Treating the cut as a termination
    (the bug SB3 fixed in 2.x) drags the targets before each cut towards a 5-step return.
    """
    gamma, T, limit = 0.99, 20, 5
    v_true = 1 / (1 - gamma)
    rewards = np.ones((T, 1))
    values = np.full((T, 1), v_true)
    truncated = (np.arange(T) % limit == limit - 1)[:, None]
    terminated = np.zeros_like(truncated)
    next_values = np.full((T, 1), v_true)  # V(s_{t+1}), the final obs where truncated
    advantages, returns = gae(rewards, values, next_values, terminated, truncated, gamma, 0.95)
    np.testing.assert_allclose(returns.numpy(), v_true, rtol=1e-12)
    np.testing.assert_allclose(advantages.numpy(), 0.0, atol=1e-10)

    _, wrong_returns = gae(rewards, values, next_values, truncated, truncated, gamma, 0.95)
    assert wrong_returns[limit - 1, 0].item() == pytest.approx(1.0)  # no bootstrap at all
    assert np.abs(wrong_returns.numpy() - v_true).max() > 90


def test_gae_equals_sb3s_rollout_buffer():
    """The same rollout through SB3's RolloutBuffer, with SB3's timeout trick (a truncated
    step's reward += gamma * V(final obs), then done), gives the same advantages."""
    gamma, lam = 0.98, 0.9
    rewards, values, next_values, terminated, truncated = random_rollout(T=32, N=2, seed=9)
    T, N = rewards.shape
    space = gym.spaces.Box(-1, 1, (1,))
    buffer = RolloutBuffer(T, space, space, "cpu", gae_lambda=lam, gamma=gamma, n_envs=N)
    episode_start = np.zeros(N, dtype=bool)
    for t in range(T):
        sb3_reward = rewards[t] + np.where(truncated[t], gamma * next_values[t], 0.0)
        buffer.add(
            np.zeros((N, 1)),
            np.zeros((N, 1)),
            sb3_reward,
            episode_start,
            torch.as_tensor(values[t]),
            torch.zeros(N),
        )
        episode_start = terminated[t] | truncated[t]
    last_values = torch.as_tensor(next_values[-1])
    buffer.compute_returns_and_advantage(last_values, episode_start)
    ours, returns = gae(rewards, values, next_values, terminated, truncated, gamma, lam)
    # The last row: SB3 bootstraps from last_values unless done, which is what we pass.
    np.testing.assert_allclose(buffer.advantages, ours.numpy(), atol=1e-5)
    np.testing.assert_allclose(buffer.returns, returns.numpy(), atol=1e-5)
