"""TD3 for continuous actions (Fujimoto et al., 2018), behaving as Stable-Baselines3 2.x's TD3.

Read top to bottom: the config (SB3's names and defaults), the presets and the search space, the
deterministic actor, the loss terms as pure functions, the agent, and SB3's TD3 built from the
same config (the peer it is checked against). The loop is the off-policy agents'
(:mod:`algos.core.off_policy`, SB3's ``OffPolicyAlgorithm``): uniform random actions before
``learning_starts``, then the actor's action plus Gaussian noise (``action_noise``; SB3's
default is none), every transition in the replay buffer, and every ``train_freq`` vector steps
``gradient_steps`` updates in SB3's order:

1. the critics, against ``r + gamma (1 - terminated) min_i Q'_i(s', clip(pi'(s') + eps))``
   with ``eps = clip(N(0, target_policy_noise), +-target_noise_clip)``: target policy
   smoothing;
2. every ``policy_delay``-th gradient step (counted over the run, as SB3's ``_n_updates``), the
   actor against ``-Q_1(s, pi(s))``, then the Polyak-averaged target critics and target actor.

What sets TD3 apart from SAC (:mod:`algos.sac`, whose twin critics and replay cap it shares): a
deterministic policy explored by external noise instead of a learned entropy bonus, a target
policy smoothed by clipped noise, and delayed actor and target updates. SB3 behaviours kept on
purpose: a 400-300 ReLU actor and twin critics with PyTorch's default init and a tanh output,
one Adam per network with PyTorch's default eps, the critic loss the *sum* of the two critics'
MSEs (no 1/2, unlike SAC's), time limits bootstrapped.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import VectorEnv
from torch import nn

from algos.core.networks import StackedMLP, TwinCritics, numpy_layers, numpy_mlp
from algos.core.off_policy import OffPolicyAgent
from algos.core.optim import Adam, FlatParameters, polyak_update
from algos.td3.config import TD3Config


class Actor(nn.Module):
    """Deterministic policy: an MLP to A outputs, then tanh (SB3's ``create_mlp(...,
    squash_output=True)``)."""

    def __init__(self, obs_dim: int, action_dim: int, config: TD3Config) -> None:
        super().__init__()
        self.mu = StackedMLP(1, obs_dim, config.net_arch, config.activation, action_dim)

    def forward(self, obs: torch.Tensor, frozen: bool = False) -> torch.Tensor:
        """(B, A) actions in (-1, 1)."""
        return torch.tanh(self.mu(obs, frozen=frozen)[0])

    def numpy_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The layers as NumPy views, for acting in the env between updates."""
        return numpy_layers([w[0] for w in self.mu.weights], [b[0, 0] for b in self.mu.biases])


def smoothed_target_actions(
    target_actions: torch.Tensor, noise: torch.Tensor, clip: float
) -> torch.Tensor:
    """Target policy smoothing: ``clip(pi'(s') + clip(noise, -c, c), -1, 1)``."""
    return (target_actions + noise.clamp(-clip, clip)).clamp(-1.0, 1.0)


def clipped_double_q_target(
    rewards: torch.Tensor, terminated: torch.Tensor, next_q: torch.Tensor, gamma: float
) -> torch.Tensor:
    """``r + gamma (1 - terminated) min_i Q'_i(s', a')`` for (2, B) ``next_q``, (B,) the rest."""
    return rewards + gamma * (1.0 - terminated) * next_q.min(dim=-2).values


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """SB3's ``sum_i MSE(Q_i(s, a), target)`` for (2, B) q-values and (B,) targets."""
    return ((q - target.unsqueeze(-2)) ** 2).mean(dim=-1).sum(dim=-1)


def actor_loss(q1_pi: torch.Tensor) -> torch.Tensor:
    """``-mean(Q_1(s, pi(s)))``: the first critic only, as in the paper and SB3."""
    return -q1_pi.mean(dim=-1)


class TD3(OffPolicyAgent):
    """TD3 agent: ``TD3(config, env="KinPandaReach-v0").learn(100_000)``."""

    algo = "td3"
    config_class = TD3Config
    loss_names: ClassVar[tuple[str, ...]] = ("critic_loss", "actor_loss")

    def __init__(
        self,
        config: TD3Config | None = None,
        env: str | gym.Env | VectorEnv | None = None,
        spaces: dict[str, Any] | None = None,
    ) -> None:
        config = config or TD3Config()
        super().__init__(config, env, spaces)
        obs_dim, action_dim = self.obs_dim, self.action_dim
        self.actor = Actor(obs_dim, action_dim, config).to(self.device)
        self.actor_target = Actor(obs_dim, action_dim, config).to(self.device)
        self.critic = TwinCritics(obs_dim, action_dim, config).to(self.device)
        self.critic_target = TwinCritics(obs_dim, action_dim, config).to(self.device)
        for net, target in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
            target.load_state_dict(net.state_dict())
            target.requires_grad_(False)
        self.actor_flat = FlatParameters(list(self.actor.parameters()))
        self.critic_flat = FlatParameters(list(self.critic.parameters()))
        self.actor_target_flat = FlatParameters(list(self.actor_target.parameters()))
        self.critic_target_flat = FlatParameters(list(self.critic_target.parameters()))
        self.actor_optimizer = Adam(self.actor_flat, lr=config.learning_rate)
        self.critic_optimizer = Adam(self.critic_flat, lr=config.learning_rate)

    # --- acting ---------------------------------------------------------------------------------
    def _deterministic_actor(self) -> nn.Module:
        return self.actor

    def _policy(self, obs: torch.Tensor, deterministic: bool) -> torch.Tensor:
        return self.actor(obs)  # deterministic either way, as SB3's TD3 policy

    def _actor_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return self.actor.numpy_layers()

    def _explore(self, obs: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """The NumPy actor's action plus ``N(0, action_noise)``, clipped to [-1, 1] (SB3)."""
        cfg = self.config
        out, _ = numpy_mlp(layers, obs, cfg.activation, len(cfg.net_arch))
        actions = np.tanh(out)
        if cfg.action_noise > 0:
            noise = self._rng.standard_normal(actions.shape, dtype=np.float32)
            actions = np.clip(actions + cfg.action_noise * noise, -1.0, 1.0)
        return actions.astype(np.float32)

    def _checked_modules(self) -> tuple[nn.Module, ...]:
        return self.actor, self.critic

    # --- training -------------------------------------------------------------------------------
    def _train(self, gradient_steps: int) -> None:
        """``gradient_steps`` updates: critics, then every ``policy_delay``-th the actor and
        the targets (SB3's ``TD3.train``)."""
        cfg = self.config
        self.schedule_learning_rate(self.actor_optimizer, self.critic_optimizer)
        nan = torch.full((), float("nan"))
        for _ in range(gradient_steps):
            self.num_gradient_steps += 1  # SB3's _n_updates: counted before the step
            batch = self.buffer.sample(cfg.batch_size, self.generator)
            with torch.no_grad():
                noise = torch.empty_like(batch.actions).normal_(
                    0.0, cfg.target_policy_noise, generator=self.generator
                )
                next_actions = smoothed_target_actions(
                    self.actor_target(batch.next_obs), noise, cfg.target_noise_clip
                )
                next_q = self.critic_target(batch.next_obs, next_actions)
                target = clipped_double_q_target(batch.rewards, batch.terminated, next_q, cfg.gamma)
            q_loss = critic_loss(self.critic(batch.obs, batch.actions), target)
            self.critic_flat.zero_grad()
            q_loss.backward()
            self.critic_optimizer.step()

            pi_loss = nan
            if self.num_gradient_steps % cfg.policy_delay == 0:
                # The critics as constants: the actor's loss trains the actor only.
                q_pi = self.critic(batch.obs, self.actor(batch.obs), frozen=True)
                pi_loss = actor_loss(q_pi[0])
                self.actor_flat.zero_grad()
                pi_loss.backward()
                self.actor_optimizer.step()
                polyak_update(self.critic_target_flat.param, self.critic_flat.param, cfg.tau)
                polyak_update(self.actor_target_flat.param, self.actor_flat.param, cfg.tau)
            losses = torch.stack([q_loss.detach(), pi_loss.detach()])
            computed = losses if pi_loss is not nan else losses[:1]  # one check, one sync
            self._check_losses(computed, ("critic loss", "actor loss"))
            self.record_losses(losses)
        self.num_updates += 1

    # --- files ----------------------------------------------------------------------------------
    def _learner_state(self) -> dict[str, Any]:
        return {
            "actor": self.actor.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
        }

    def _load_learner_state(self, state: dict[str, Any]) -> None:
        for name in ("actor", "actor_target", "critic", "critic_target"):
            getattr(self, name).load_state_dict(state[name])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
