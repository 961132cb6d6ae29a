"""SAC's gradient step with its gradients written out in NumPy: ``SACConfig(engine="numpy")``.

The same update as :func:`algos.sac.sac_update` (SB3's order: temperature, critics, actor), on
the same minibatch and the same noise drawn from the agent's generator in the same order, with
the same Adam (:class:`algos.core.optim.Adam`, on the agents' own flat buffers) and the same Polyak
step; only how the losses' gradients are computed differs. Autograd records every op of a
256-256 network's step and replays it backwards; here each layer's backward is its two products
and a mask, written next to its forward. Two things make it faster on CPU:

- **Fewer, cheaper calls.** A NumPy call on these arrays costs a fraction of a torch op with
  autograd, and a step is some 150 of them.
- **NumPy's BLAS.** One thread of OpenBLAS (NumPy's wheels) runs the critics' batched products,
  and above all a critic's Q head (a product with an output width of 1), faster than torch's
  MKL ``bmm`` on the CPUs we measured (docs/performance.md, "The figures behind the code").

The gradients are the exact derivatives; autograd's differ from them in the last bits (it
differentiates ``(u - mean) / std`` at ``u = mean + std * noise`` through both terms, which
cancel in exact arithmetic), so the two engines agree to float tolerance in one step
(``tests/algos/test_sac_numpy.py``) and learn alike, not bit for bit. Opt-in for that reason:
the default engine stays SB3's op for op. No gSDE and no bf16 products here.

Shapes: B the minibatch, O the observation, A the action, H a hidden width; the twin critics are
one stack of 2 members, (2, B, H).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from algos.core.distributions import LOG_SQRT_2PI, LOG_STD_MAX, LOG_STD_MIN, SQUASH_EPS

Array = np.ndarray


def _activate(name: str) -> tuple[Callable[[Array], Array], Callable[[Array, Array], Array]]:
    """(in-place activation of a pre-activation, gradient through it from its output ``h``):
    torch's own kernels, autograd's formulas, run on the NumPy arrays' memory (no copy), several
    times faster than ``np.maximum`` on these shapes."""
    t = torch.from_numpy
    if name == "relu":
        return (lambda z: torch.relu_(t(z)).numpy()), (
            lambda g, h: torch.ops.aten.threshold_backward(t(g), t(h), 0.0).numpy()
        )
    if name == "tanh":
        return (lambda z: torch.tanh_(t(z)).numpy()), (
            lambda g, h: torch.ops.aten.tanh_backward(t(g), t(h)).numpy()
        )
    if name == "elu":
        return (lambda z: torch.nn.functional.elu_(t(z)).numpy()), (
            lambda g, h: torch.ops.aten.elu_backward(t(g), 1.0, 1.0, 1.0, True, t(h)).numpy()
        )
    raise ValueError(f"activation={name!r}: the numpy engine has relu, tanh and elu")


def _views(flat: Any, buffer: torch.Tensor) -> list[Array]:
    """NumPy views of a :class:`~algos.core.optim.FlatParameters` buffer, one per parameter: they
    share its memory, so Adam's in-place steps show through and gradients written here reach
    it."""
    return [view.detach().numpy() for view in flat.views(buffer)]


class Layers:
    """An MLP's weights and their gradients as NumPy views, with its forward and backward: the
    layers of a :class:`~algos.core.networks.StackedMLP` of ``n`` members, weights (n, in, out) and
    biases (n, 1, out), a last layer of width 1 (Q) taken as a broadcast product in the backward
    pass; or the actor's trunk and its ``nn.Linear`` head as 2-D (in, out) arrays."""

    def __init__(
        self,
        weights: list[Array],
        biases: list[Array],
        grad_weights: list[Array],
        grad_biases: list[Array],
        activation: str,
    ) -> None:
        self.w, self.b, self.gw, self.gb = weights, biases, grad_weights, grad_biases
        self.act, self.act_grad = _activate(activation)

    def forward(self, x: Array) -> tuple[Array, list[Array]]:
        """(..., B, in) -> (output, inputs of each layer): the activation after every layer but
        the last; the inputs are what the backward pass needs."""
        inputs = []
        for i, (w, b) in enumerate(zip(self.w, self.b, strict=True)):
            inputs.append(x)
            if x.ndim < w.ndim:  # (B, in) shared by the members: one product, (B, n * out)
                n, _, out = w.shape
                wide = np.matmul(x, np.ascontiguousarray(w.transpose(1, 0, 2)).reshape(-1, n * out))
                x = wide.reshape(len(x), n, out).transpose(1, 0, 2)  # (n, B, out), a view
            else:
                x = np.matmul(x, w)
            x += b
            if i < len(self.w) - 1:
                x = self.act(x)
        return x, inputs

    def backward(self, grad: Array, inputs: list[Array], weights: bool, first_input: bool):
        """Back from the output's gradient ``grad``: writes each layer's weight and bias gradient
        into the gradient views (``weights``), and returns the first layer's input gradient
        (``first_input``; else None). A (..., B, 1) output layer's input gradient is a broadcast
        product (an inner size of 1 is one multiply per element)."""
        for i in range(len(self.w) - 1, -1, -1):
            w, x = self.w[i], inputs[i]
            if weights:
                np.matmul(np.swapaxes(x, -1, -2), grad, out=self.gw[i])
                np.sum(grad, axis=-2, keepdims=True, out=self.gb[i])
            if i == 0 and not first_input:
                return None
            wt = np.swapaxes(w, -1, -2)
            grad = grad * wt if w.shape[-1] == 1 else np.matmul(grad, wt)
            if i > 0:
                grad = self.act_grad(grad, x)  # x: layer i's input, layer i-1's output
        return grad


class NumpySACStep:
    """One SAC gradient step of an :class:`~algos.sac.SAC` agent, its gradients in NumPy.

    Holds NumPy views of the agent's actor, critics, target critics and their gradient buffers
    (built once; the agent's parameters stay where they are, for its optimisers, checkpoints and
    Polyak step)."""

    def __init__(self, agent: Any) -> None:
        cfg = agent.config  # SACConfig refuses gSDE and bf16 with this engine
        self.agent, self.cfg = agent, cfg
        self.obs_dim, self.action_dim = agent.obs_dim, agent.action_dim
        depth = len(cfg.net_arch) + 1

        def critic(flat: Any) -> Layers:
            params, grads = _views(flat, flat.param), _views(flat, flat.grad)
            return Layers(params[:depth], params[depth:], grads[:depth], grads[depth:],
                          cfg.activation)  # fmt: skip

        self.critic, self.target = critic(agent.critic_flat), critic(agent.target_flat)
        # The actor: trunk weights (1, in, out), trunk biases (1, 1, out), head (2A, H), (2A,).
        p, g = (
            _views(agent.actor_flat, agent.actor_flat.param),
            _views(agent.actor_flat, agent.actor_flat.grad),
        )
        n = depth - 1
        self.actor = Layers(
            [w[0] for w in p[:n]] + [p[2 * n].T],
            [b[0] for b in p[n : 2 * n]] + [p[2 * n + 1]],
            [w[0] for w in g[:n]] + [g[2 * n].T],
            [b[0] for b in g[n : 2 * n]] + [g[2 * n + 1][None]],
            cfg.activation,
        )
        self.log_ent_coef = agent.log_ent_coef.detach().numpy()
        self.ent_grad = agent.ent_coef_flat.grad.numpy()

    def _policy(self, obs: Array, noise: Array):
        """The reparametrised sample at ``obs`` (n, O) with N(0, 1) ``noise`` (n, A): actions,
        log pi (n,), and what its gradient needs."""
        out, inputs = self.actor.forward(obs)
        a = self.action_dim
        mean, log_std = out[:, :a], out[:, a:]
        clipped = np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
        std = np.exp(clipped)
        pre_tanh = mean + std * noise
        actions = np.tanh(pre_tanh)
        z = (pre_tanh - mean) / std
        gauss = (-0.5 * z * z - np.log(std) - np.float32(LOG_SQRT_2PI)).sum(-1)
        log_prob = gauss - np.log(1.0 - actions * actions + SQUASH_EPS).sum(-1)
        return actions, log_prob, (inputs, std, noise, actions, log_std == clipped)

    def __call__(self, batch: Any) -> torch.Tensor:
        """One update on ``batch`` (a :class:`~algos.core.buffers.Batch` of torch views);
        returns the losses (critic, actor, temperature) as :func:`~algos.sac.sac_update` does."""
        cfg, agent, gen = self.cfg, self.agent, self.agent.generator
        shape = (batch.obs.shape[0], self.action_dim)
        # The noise of the actor's two samples, drawn as sac_update draws them: obs's, then next's.
        noise, next_noise = (torch.randn(shape, generator=gen).numpy() for _ in range(2))
        obs, next_obs = batch.obs.numpy(), batch.next_obs.numpy()
        rows = obs.shape[0]
        # Both samples in one pass (2B rows): the actor does not change before its own step.
        actions, log_probs, saved = self._policy(
            np.concatenate([obs, next_obs]), np.concatenate([noise, next_noise])
        )
        actions_pi, next_actions = actions[:rows], actions[rows:]
        log_prob, next_log_prob = log_probs[:rows], log_probs[rows:]

        if cfg.learn_ent_coef:
            ent_coef = np.exp(self.log_ent_coef[0])  # read before its own step
            centred = log_prob + np.float32(agent.target_entropy)
            ent_loss = -(self.log_ent_coef[0] * centred).mean()
            self.ent_grad[0] = -centred.mean()
            agent.ent_coef_optimizer.step()
        else:
            ent_coef, ent_loss = np.float32(cfg.ent_coef), np.float32(0.0)

        next_q, _ = self.target.forward(np.concatenate([next_obs, next_actions], axis=1))
        soft_value = next_q[..., 0].min(axis=0) - ent_coef * next_log_prob
        rewards, terminated = batch.rewards.numpy(), batch.terminated.numpy()
        target = rewards + np.float32(cfg.gamma) * (1.0 - terminated) * soft_value  # (B,)

        # The critics: 0.5 * sum_i mean_b (Q_i - target)^2.
        q, inputs = self.critic.forward(np.concatenate([obs, batch.actions.numpy()], axis=1))
        error = q[..., 0] - target  # (2, B)
        q_loss = 0.5 * (error * error).mean(axis=-1).sum()
        self.critic.backward((error / np.float32(rows))[..., None], inputs, True, False)
        agent.critic_optimizer.step()

        # The actor: mean(alpha log pi - min_i Q_i(s, a)), through the updated critics as
        # constants; the gradient reaches the actions only.
        q_pi, inputs = self.critic.forward(np.concatenate([obs, actions_pi], axis=1))
        q_pi = q_pi[..., 0]  # (2, B)
        low = (q_pi.argmin(axis=0), np.arange(rows))  # min's gradient: the first smallest's
        pi_loss = (ent_coef * log_prob - q_pi[low]).mean()
        grad_q = np.zeros_like(q_pi)
        grad_q[low] = np.float32(-1.0 / rows)
        grad_input = self.critic.backward(grad_q[..., None], inputs, False, True)
        grad_actions = grad_input[..., self.obs_dim :].sum(axis=0)  # (B, A), both critics
        self._actor_backward(grad_actions, ent_coef / np.float32(rows), saved)
        agent.actor_optimizer.step()
        return torch.from_numpy(np.array([q_loss, pi_loss, ent_loss], dtype=np.float32))

    def _actor_backward(self, grad_actions: Array, scale: Array, saved: tuple) -> None:
        """The actor's gradients of ``mean(alpha log pi) + (terms whose gradient at the actions is
        grad_actions)``; ``scale`` is alpha / B.

        With ``u = mean + std * noise``, ``a = tanh(u)``: d log pi / du = 2a (1 - a^2) / (1 - a^2 +
        eps) (the squash's correction; the Gaussian term's (u - mean) / std is the noise, whatever
        mean and std are), and d log pi / d log std = -1 from ``-log std``."""
        rows = len(grad_actions)  # the first rows of the pass are obs's
        inputs, std, noise, actions, inside = (
            [x[:rows] for x in saved[0]],
            *(x[:rows] for x in saved[1:]),
        )
        slope = 1.0 - actions * actions
        grad_pre = grad_actions * slope + scale * (2.0 * actions * slope / (slope + SQUASH_EPS))
        grad_log_std = (grad_pre * std * noise - scale) * inside  # the clamp passes inside only
        grad_out = np.concatenate([grad_pre, grad_log_std], axis=1)  # (B, 2A)
        self.actor.backward(grad_out, inputs, True, False)
