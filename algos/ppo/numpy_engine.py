"""PPO's minibatch gradients written out in NumPy: ``PPOConfig(engine="numpy")``.

The same loss as :func:`algos.ppo.ppo_loss` (SB3's clipped surrogate, value MSE, entropy
bonus) on the same minibatches, clipped to the same global norm and stepped by the same Adam on
the agent's own flat buffer; only how the gradients are computed differs. At PPO's 64-wide
layers a minibatch is about 30 MFLOP, and autograd's per-op cost, not the arithmetic, is most
of its time (issue 49: 2.9 ms a minibatch): recording a graph of some 60 ops and replaying it
backwards. Here each layer's backward is two products and the activation's gradient, written
next to its forward (:class:`algos.sac.numpy_engine.Layers`, which SAC's engine uses too).

The gradients are the exact derivatives of the same float32 loss, including autograd's rules
at the kinks: ``min(r A, clip(r) A)`` sends half its gradient to each side where the two are
equal (inside the clip range), and ``clamp`` passes the gradient at its bounds. The engines
agree to float tolerance in one update (``tests/algos/test_ppo_numpy.py``) and learn alike,
not bit for bit; opt-in for that reason. No gSDE here.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from algos.core.distributions import LOG_SQRT_2PI
from algos.sac.numpy_engine import Layers

Array = np.ndarray


class NumpyPPOLoss:
    """The loss and gradients of one PPO minibatch of a :class:`~algos.ppo.PPO` agent, in NumPy.

    Holds NumPy views of the policy's parameters and of their gradients (which are views of the
    agent's flat buffers, :class:`~algos.core.optim.FlatParameters`): calling it writes every
    gradient, so no zeroing is needed before it, and returns the loss terms in the order of
    :class:`~algos.ppo.agent.PPOLoss` (total, policy, value, entropy, ratio, log ratio)."""

    def __init__(self, agent: Any) -> None:
        cfg, policy = agent.config, agent.policy
        if cfg.use_sde:
            raise ValueError("engine='numpy': no gSDE (use_sde=False, or engine='torch')")
        self.cfg = cfg

        trunk_w, trunk_b = list(policy.trunks.weights), list(policy.trunks.biases)
        w, b = [t.detach().numpy() for t in trunk_w], [t.detach().numpy() for t in trunk_b]
        gw, gb = [t.grad.numpy() for t in trunk_w], [t.grad.numpy() for t in trunk_b]
        heads = (policy.mean_head, policy.value_head)
        self.members = []
        for member, head in enumerate(heads):  # 0: the actor, 1: the critic
            self.members.append(Layers(
                [x[member] for x in w] + [head.weight.detach().numpy().T],
                [x[member] for x in b] + [head.bias.detach().numpy()],
                [x[member] for x in gw] + [head.weight.grad.numpy().T],
                [x[member] for x in gb] + [head.bias.grad.numpy()[None]],
                cfg.activation,
            ))  # fmt: skip
        self.log_std = policy.log_std.detach().numpy()
        self.log_std_grad = policy.log_std.grad.numpy()

    def __call__(self, batch: tuple[torch.Tensor, ...], clip: float) -> tuple[torch.Tensor, ...]:
        """The loss terms of ``batch`` (obs, actions, old log-probs, old values, advantages,
        returns), its gradients written into the agent's gradient buffer."""
        cfg = self.cfg
        obs, actions, old_log_prob, old_values, advantages, returns = (t.numpy() for t in batch)
        rows, action_dim = actions.shape
        actor, critic = self.members
        mean, actor_inputs = actor.forward(obs)
        value, critic_inputs = critic.forward(obs)
        value = value[:, 0]

        log_std = self.log_std
        inv_std = np.exp(-log_std)
        z = (actions - mean) * inv_std
        log_prob = -0.5 * (z * z).sum(-1) - (log_std.sum() + action_dim * np.float32(LOG_SQRT_2PI))
        entropy = log_std.sum() + action_dim * np.float32(0.5 + LOG_SQRT_2PI)
        log_ratio = log_prob - old_log_prob
        ratio = np.exp(log_ratio)
        low, high = np.float32(1 - clip), np.float32(1 + clip)
        clipped = np.clip(ratio, low, high)
        surrogate, surrogate_clipped = advantages * ratio, advantages * clipped
        policy_loss = -np.minimum(surrogate, surrogate_clipped).mean()
        if cfg.clip_range_vf is not None:
            bound = np.float32(cfg.clip_range_vf)
            change = value - old_values
            value_passes = (change >= -bound) & (change <= bound)
            fitted = old_values + np.clip(change, -bound, bound)
        else:
            value_passes, fitted = None, value
        error = fitted - returns
        value_loss = (error * error).mean()
        entropy_loss = -entropy
        total = policy_loss + np.float32(cfg.vf_coef) * value_loss
        if cfg.ent_coef != 0:
            total = total + np.float32(cfg.ent_coef) * entropy_loss

        # d total / d ratio: min's gradient to the smaller side, half to each where they tie;
        # clamp's passes where low <= ratio <= high (autograd's rules).
        tie = surrogate == surrogate_clipped
        to_ratio = np.where(tie, 0.5, surrogate < surrogate_clipped)
        inside = (ratio >= low) & (ratio <= high)
        to_clipped = np.where(tie, 0.5, surrogate_clipped < surrogate) * inside
        grad_ratio = np.float32(-1.0 / rows) * advantages * (to_ratio + to_clipped)
        grad_log_prob = (grad_ratio * ratio).astype(np.float32)
        # log pi = -0.5 |z|^2 - sum(log std) - ...: d/d mean = z / std; d/d log std = z^2 - 1.
        grad_mean = grad_log_prob[:, None] * (z * inv_std)
        grad_log_std = (grad_log_prob[:, None] * (z * z)).sum(0) - grad_log_prob.sum()
        if cfg.ent_coef != 0:
            grad_log_std = grad_log_std - np.float32(cfg.ent_coef)  # d(-entropy)/d log std = -1
        self.log_std_grad[...] = grad_log_std
        grad_value = np.float32(cfg.vf_coef * 2.0 / rows) * error
        if value_passes is not None:
            grad_value = grad_value * value_passes
        actor.backward(grad_mean.astype(np.float32), actor_inputs, True, False)
        critic.backward(grad_value.astype(np.float32)[:, None], critic_inputs, True, False)
        scalars = (torch.from_numpy(np.asarray(x, np.float32))
                   for x in (total, policy_loss, value_loss, entropy_loss))  # fmt: skip
        return (*scalars, torch.from_numpy(ratio), torch.from_numpy(log_ratio))
