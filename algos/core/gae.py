"""Generalised advantage estimation with termination and truncation kept apart.

rlax-style: the caller passes ``next_values[t] = V(s_{t+1})`` where ``s_{t+1}`` is the state the
transition really reached, the true final observation when the episode was truncated at t. Then

    delta_t = r_t + gamma * (1 - terminated_t) * next_values_t - values_t
    A_t     = delta_t + gamma * lambda * (1 - done_t) * A_{t+1},   done = terminated | truncated

A terminated step does not bootstrap (the episode really ended); a truncated step bootstraps from
V(final observation) and does not carry the next episode's advantage back. This is equivalent to
SB3's trick of adding ``gamma * V(final obs)`` to a truncated step's reward.
"""

from __future__ import annotations

import torch


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    terminated: torch.Tensor,
    truncated: torch.Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns (both (T, N)) from (T, N) rollout tensors.

    Args:
        rewards: r_t.
        values: V(s_t) under the policy that collected the rollout.
        next_values: ``V(s_{t+1})`` of the state reached (the final observation on truncation).
        terminated: 1 where ``s_{t+1}`` is terminal (no bootstrap).
        truncated: 1 where the episode was cut after t by a time limit (bootstrap, then stop).
    Returns:
        ``(advantages, returns)`` with ``returns = advantages + values`` (the value target).
    """
    not_terminated = 1.0 - terminated.to(rewards.dtype)
    not_done = not_terminated * (1.0 - truncated.to(rewards.dtype))
    deltas = rewards + gamma * not_terminated * next_values - values  # (T, N)
    advantages = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[0])  # (N,)
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = deltas[t] + gamma * gae_lambda * not_done[t] * running
        advantages[t] = running
    return advantages, advantages + values
