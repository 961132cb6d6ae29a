"""SAC for continuous actions (Haarnoja et al., 2018), behaving as Stable-Baselines3 2.x's SAC.

Read top to bottom: the config (SB3's names and defaults), the presets, the actor and the twin
critics, the loss terms as pure functions, then the agent. Its loop is the off-policy agents'
(:mod:`algos.core.off_policy`, SB3's ``OffPolicyAlgorithm``): act in the batched env (uniform random
actions before ``learning_starts``), store transitions in the replay buffer, and every
``train_freq`` env steps take ``gradient_steps`` updates, here in SB3's order: temperature,
critics, actor, then the Polyak-averaged target critics.

SB3 behaviours kept on purpose (``../shared/PROTOCOL.md``): 256-256 ReLU actor and twin critics
with PyTorch's default init, a state-dependent log std clamped to [-20, 2], tanh squashing with
the ``log(1 - tanh^2 + 1e-6)`` correction, ``ent_coef="auto"`` learning log alpha from alpha = 1
against a target entropy of -dim(A), one Adam per network with PyTorch's default eps, the
temperature used in an update read before its own step, time limits bootstrapped (the buffer's
``terminated`` is 1 only for true terminals), gSDE with SB3's sampling rules, and SB3's counting
of ``target_update_interval`` (see ``SACConfig.target_update_per_call``).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from gymnasium.vector import VectorEnv
from torch import nn

from algos.core.distributions import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    StateDependentNoise,
    squashed_gaussian_log_prob,
)
from algos.core.export import FirstOutput
from algos.core.networks import StackedMLP, TwinCritics, numpy_layers, numpy_mlp
from algos.core.off_policy import OffPolicyAgent
from algos.core.optim import Adam, FlatParameters, polyak_update
from algos.core.provenance import BF16_FLAGS, native_bf16
from algos.sac.config import SACConfig


class Actor(nn.Module):
    """Squashed Gaussian policy: MLP trunk, then mean and log std heads (or gSDE), then tanh."""

    def __init__(self, obs_dim: int, action_dim: int, config: SACConfig) -> None:
        super().__init__()
        self.action_dim = action_dim
        self.trunk = StackedMLP(
            1, obs_dim, config.net_arch, config.activation, compute_dtype=config.compute_dtype
        )
        width = self.trunk.out_width
        # Without gSDE the mean and log-std heads are one Linear(width, 2A): PyTorch's default
        # init depends on fan_in only, so it is the same distribution as two Linear(width, A).
        out = action_dim if config.use_sde else 2 * action_dim
        self.head = nn.Linear(width, out)
        self.sde = (
            StateDependentNoise(width, action_dim, config.log_std_init) if config.use_sde else None
        )
        self.clip_mean = config.clip_mean

    def gaussian(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, A) pre-tanh mean, (B, A) std of the Gaussian and (B, width) trunk features."""
        latent = self.trunk(obs)[0]
        out = F.linear(latent, self.head.weight, self.head.bias)
        if self.sde is not None:
            return out.clamp(-self.clip_mean, self.clip_mean), self.sde.action_std(latent), latent
        mean, log_std = out.split(self.action_dim, dim=-1)
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX).exp(), latent

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, A) pre-tanh mean and (B, A) std of the Gaussian."""
        mean, std, _ = self.gaussian(obs)
        return mean, std

    def sample(
        self, obs: torch.Tensor, generator: torch.Generator
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparametrised (B, A) action in (-1, 1) and its (B,) log-prob."""
        mean, std, latent = self.gaussian(obs)
        if self.sde is not None:
            pre_tanh = mean + self.sde.noise(latent)
        else:
            pre_tanh = mean + std * torch.randn(mean.shape, generator=generator)
        return torch.tanh(pre_tanh), squashed_gaussian_log_prob(pre_tanh, mean, std)

    def numpy_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Trunk and head as NumPy views, for acting in the env between updates."""
        weights = [w[0] for w in self.trunk.weights] + [self.head.weight.T]
        biases = [b[0, 0] for b in self.trunk.biases] + [self.head.bias]
        return numpy_layers(weights, biases)


def soft_target(
    rewards: torch.Tensor,
    terminated: torch.Tensor,
    next_q: torch.Tensor,
    next_log_prob: torch.Tensor,
    ent_coef: torch.Tensor | float,
    gamma: float,
) -> torch.Tensor:
    """``r + gamma (1 - terminated) (min_i Q'_i(s', a') - alpha log pi(a'|s'))``.

    next_q is (..., 2, B), the rest (..., B): a leading axis of seeds trained together
    (:class:`algos.sac.stacked.StackedSAC`) passes through every loss term here.
    """
    soft_value = next_q.min(dim=-2).values - ent_coef * next_log_prob
    return rewards + gamma * (1.0 - terminated) * soft_value


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """SB3's ``0.5 * sum_i MSE(Q_i(s, a), target)`` for (..., 2, B) q-values, (..., B) targets."""
    return 0.5 * ((q - target.unsqueeze(-2)) ** 2).mean(dim=-1).sum(dim=-1)


def actor_loss(q_pi: torch.Tensor, log_prob: torch.Tensor, ent_coef: torch.Tensor | float):
    """``mean(alpha log pi(a|s) - min_i Q_i(s, a))``, a ~ pi reparametrised; q_pi (..., 2, B)."""
    return (ent_coef * log_prob - q_pi.min(dim=-2).values).mean(dim=-1)


def temperature_loss(
    log_ent_coef: torch.Tensor, log_prob: torch.Tensor, target_entropy: float
) -> torch.Tensor:
    """SB3's ``-mean(log alpha * (log pi + target_entropy))``: alpha rises when the policy's
    entropy (-log pi) is below the target, and falls when above."""
    return -(log_ent_coef * (log_prob.detach() + target_entropy)).mean(dim=-1)


Sample = Callable[[torch.Tensor, bool], tuple[torch.Tensor, torch.Tensor]]
"""``(obs, for_target) -> (actions, log pi)``: the actor's reparametrised sample (for the
target: the next observations', under ``no_grad``)."""


Critics = Callable[[torch.Tensor, torch.Tensor, bool, bool], torch.Tensor]
"""``(obs, actions, target, frozen) -> (..., 2, B)`` twin q-values: the critics' or, with
``target``, the target critics'; ``frozen``: the critics as constants (the actor's loss)."""


def sac_update(
    cfg: SACConfig,
    batch: Any,
    sample: Sample,
    critics: Critics,
    log_ent_coef: torch.Tensor | None,
    target_entropy: float,
    optimizers: Sequence[tuple[Any, Any]],
) -> torch.Tensor:
    """One SAC gradient step's three updates, in SB3's order: temperature, critics, actor.

    The one step of one seed (:meth:`SAC._train`) and of a stack of seeds
    (:class:`~algos.sac.stacked.StackedSAC`): with a leading axis of seeds, every loss term is
    reduced per seed and summed only for the backward pass, where each seed's gradient is its own
    term's. ``optimizers``: the (flat
    parameters, Adam) of the temperature, the critics and the actor. Returns the (..., 3)
    losses, critic, actor and temperature, for the caller to check before its Polyak step."""
    (ent_flat, ent_optimizer), (critic_flat, critic_optimizer), (actor_flat, actor_optimizer) = (
        optimizers
    )
    actions_pi, log_prob = sample(batch.obs, False)
    if cfg.learn_ent_coef:
        assert log_ent_coef is not None
        ent_coef: torch.Tensor | float = log_ent_coef.detach().exp()  # read before its own step
        ent_loss = temperature_loss(log_ent_coef, log_prob, target_entropy)
        ent_flat.zero_grad()
        _backward(ent_loss)
        ent_optimizer.step()
    else:
        ent_coef, ent_loss = cfg.ent_coef, torch.zeros(log_prob.shape[:-1])

    with torch.no_grad():
        next_actions, next_log_prob = sample(batch.next_obs, True)
        next_q = critics(batch.next_obs, next_actions, True, False)
        target = soft_target(batch.rewards, batch.terminated, next_q, next_log_prob, ent_coef,
                             cfg.gamma)  # fmt: skip
    q_loss = critic_loss(critics(batch.obs, batch.actions, False, False), target)
    critic_flat.zero_grad()
    _backward(q_loss)
    critic_optimizer.step()

    # The critics as constants: the actor's loss trains the actor only.
    pi_loss = actor_loss(critics(batch.obs, actions_pi, False, True), log_prob, ent_coef)
    actor_flat.zero_grad()
    _backward(pi_loss)
    actor_optimizer.step()
    return torch.stack([q_loss.detach(), pi_loss.detach(), ent_loss.detach()], dim=-1)


def _backward(loss: torch.Tensor) -> None:
    """The backward pass of a loss per seed: their sum's (each seed's gradient its own term's),
    one seed's as it is."""
    (loss if loss.dim() == 0 else loss.sum()).backward()


class SAC(OffPolicyAgent):
    """SAC agent: ``SAC(config, env="KinPandaReach-v0").learn(100_000)``."""

    algo = "sac"
    config_class = SACConfig

    def __init__(
        self,
        config: SACConfig | None = None,
        env: str | gym.Env | VectorEnv | None = None,
        spaces: dict[str, Any] | None = None,
    ) -> None:
        config = config or SACConfig()
        super().__init__(config, env, spaces)
        if config.compute_dtype == "bfloat16" and native_bf16() is False:
            warnings.warn(
                "compute_dtype='bfloat16' on a CPU without bf16 units (lscpu shows neither "
                f"{' nor '.join(BF16_FLAGS)}): torch emulates the products, slower than float32",
                stacklevel=2,
            )
        self.actor = Actor(self.obs_dim, self.action_dim, config).to(self.device)
        dims, dtype = (self.obs_dim, self.action_dim), config.compute_dtype
        self.critic = TwinCritics(*dims, config, dtype).to(self.device)
        self.critic_target = TwinCritics(*dims, config, dtype).to(self.device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.actor_flat = FlatParameters(list(self.actor.parameters()))
        self.critic_flat = FlatParameters(list(self.critic.parameters()))
        self.target_flat = FlatParameters(list(self.critic_target.parameters()))
        lr = config.learning_rate
        self.actor_optimizer = Adam(self.actor_flat, lr=lr)
        self.critic_optimizer = Adam(self.critic_flat, lr=lr)
        self.log_ent_coef = nn.Parameter(torch.tensor([math.log(max(config.ent_coef, 1e-300))]))
        self.ent_coef_flat = FlatParameters([self.log_ent_coef])
        self.ent_coef_optimizer = Adam(self.ent_coef_flat, lr=lr)
        self.target_entropy = (
            float(-self.action_dim) if config.target_entropy is None else config.target_entropy
        )
        self._theta: np.ndarray | None = None  # gSDE's matrices for acting, (N, latent, A)
        self._numpy_step: Any = None  # engine="numpy": its views of the parameters, built once
        if config.engine == "numpy":
            from algos.sac.numpy_engine import NumpySACStep  # it reads this module's constants

            self._numpy_step = NumpySACStep(self)
        self.group: Any = None  # the StackedSAC this agent trains in, if any
        # Provenance, kept in the run state: the seeds of the group the saved state was trained
        # in (None: alone), and of the last group it ever trained in (``algos.runs.trainer``
        # records an exact resume only where the training mode goes on as it was).
        self.saved_in_group: tuple[int, ...] | None = None
        self.stacked_with: tuple[int, ...] | None = None

    # --- inference ------------------------------------------------------------------------------
    def _deterministic_actor(self) -> nn.Module:
        return FirstOutput(self.actor, squash=True)

    def _policy(self, obs: torch.Tensor, deterministic: bool) -> torch.Tensor:
        if deterministic:
            return torch.tanh(self.actor(obs)[0])
        return self.actor.sample(obs, self.generator)[0]

    def ent_coef(self) -> float:
        """The current temperature alpha."""
        if self.config.learn_ent_coef:
            return float(self.log_ent_coef.detach().exp())
        return self.config.ent_coef

    # --- training -------------------------------------------------------------------------------
    def _start_learning(self) -> None:
        if self.group is not None:
            raise RuntimeError("this agent trains in a StackedSAC: call the group's learn")

    def reset_exploration(self) -> None:
        self._theta = None  # gSDE's exploration matrices for acting, drawn at the first act

    def _actor_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return self.actor.numpy_layers()

    def _checked_modules(self) -> tuple[nn.Module, ...]:
        return self.actor, self.critic

    def _extra_metrics(self) -> dict[str, float]:
        return {"ent_coef": self.ent_coef()}

    def _random_warmup(self) -> bool:
        cfg = self.config
        return super()._random_warmup() and not (cfg.use_sde and cfg.use_sde_at_warmup)

    def _explore(self, obs: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """A tanh-squashed Gaussian sample through the NumPy actor ``layers`` (gSDE's noise
        drawn per collection window, as SB3 draws it)."""
        cfg = self.config
        sde = self.actor.sde
        k = self._window_steps  # SB3: noise reset per collection window
        if sde is not None and (
            self._theta is None
            or k == 0
            or (cfg.sde_sample_freq > 0 and k % cfg.sde_sample_freq == 0)
        ):
            sde.resample(cfg.n_envs, self.generator)
            self._theta = sde.exploration().detach().numpy()
        out, latent = numpy_mlp(layers, obs, cfg.activation, len(cfg.net_arch))
        if sde is not None:
            mean = np.clip(out, -cfg.clip_mean, cfg.clip_mean)
            pre = mean + np.matmul(latent[:, None, :], self._theta)[:, 0]
        else:
            mean, log_std = out[:, : self.action_dim], out[:, self.action_dim :]
            std = np.exp(np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX))
            pre = mean + std * self._rng.standard_normal(mean.shape, dtype=np.float32)
        return np.tanh(pre).astype(np.float32)

    loss_names: ClassVar[tuple[str, ...]] = ("critic_loss", "actor_loss", "ent_coef_loss")

    def _train(self, gradient_steps: int) -> None:
        """``gradient_steps`` updates in SB3's order: temperature, critics, actor, targets."""
        cfg = self.config
        self.schedule_learning_rate(self.ent_coef_optimizer, self.critic_optimizer,
                                    self.actor_optimizer)  # fmt: skip
        optimizers = [(self.ent_coef_flat, self.ent_coef_optimizer),
                      (self.critic_flat, self.critic_optimizer),
                      (self.actor_flat, self.actor_optimizer)]  # fmt: skip

        def sample(obs: torch.Tensor, for_target: bool) -> tuple[torch.Tensor, torch.Tensor]:
            return self.actor.sample(obs, self.generator)

        def critics(
            obs: torch.Tensor, actions: torch.Tensor, target: bool, frozen: bool
        ) -> torch.Tensor:
            return (self.critic_target if target else self.critic)(obs, actions, frozen=frozen)

        def update(batch: Any) -> torch.Tensor:
            return sac_update(cfg, batch, sample, critics, self.log_ent_coef,
                              self.target_entropy, optimizers)  # fmt: skip

        if self._numpy_step is not None:  # the same update, its gradients written out (opt-in)
            update = self._numpy_step
        for step in range(gradient_steps):
            if self.actor.sde is not None:
                self.actor.sde.resample(1, self.generator)  # one Theta for the batch (SB3)
            losses = update(self.buffer.sample(cfg.batch_size, self.generator))
            self._check_losses(losses, ("critic loss", "actor loss", "temperature loss"))
            self.record_losses(losses)
            counter = step if cfg.target_update_per_call else self.num_gradient_steps
            if counter % cfg.target_update_interval == 0:
                polyak_update(self.target_flat.param, self.critic_flat.param, cfg.tau)
            self.num_gradient_steps += 1
        self.num_updates += 1

    # --- files ----------------------------------------------------------------------------------
    def _learner_state(self) -> dict[str, Any]:
        # Copies: in a StackedSAC the weights are views of the group's storage, which
        # torch.save would write whole into every seed's file.
        return {
            "actor": _copies(self.actor.state_dict()),
            "critic": _copies(self.critic.state_dict()),
            "critic_target": _copies(self.critic_target.state_dict()),
            "log_ent_coef": self.log_ent_coef.detach().clone(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "ent_coef_optimizer": self.ent_coef_optimizer.state_dict(),
        }

    def _extra_run_state(self) -> dict[str, Any]:
        # Besides the generator and the window: the group it trains in, and the last it did.
        group = None if self.group is None else [m.seed for m in self.group.members]
        stacked = None if self.stacked_with is None else list(self.stacked_with)
        return {**super()._extra_run_state(), "group": group, "stacked_with": stacked}

    def _load_extra_run_state(self, state: dict[str, Any]) -> None:
        super()._load_extra_run_state(state)
        group, stacked = state.get("group"), state.get("stacked_with")  # absent in older files
        self.saved_in_group = None if group is None else tuple(int(s) for s in group)
        self.stacked_with = None if stacked is None else tuple(int(s) for s in stacked)

    def _load_learner_state(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.critic_target.load_state_dict(state["critic_target"])
        with torch.no_grad():
            self.log_ent_coef.copy_(state["log_ent_coef"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.ent_coef_optimizer.load_state_dict(state["ent_coef_optimizer"])


def _copies(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {name: tensor.clone() for name, tensor in state.items()}
