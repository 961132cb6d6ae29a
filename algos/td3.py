"""TD3 for continuous actions (Fujimoto et al., 2018), behaving as Stable-Baselines3 2.x's TD3.

Read top to bottom: the config (SB3's names and defaults), the presets and the search space, the
deterministic actor, the loss terms as pure functions, the agent, and SB3's TD3 built from the
same config (the peer it is checked against). The loop is the off-policy agents'
(:mod:`algos.off_policy`, SB3's ``OffPolicyAlgorithm``): uniform random actions before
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

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import VectorEnv
from torch import nn

import kin_panda
from algos.config import Param, check_field_types, config_from_preset, require, require_int
from algos.networks import ACTIVATIONS, StackedMLP, numpy_layers, numpy_mlp
from algos.off_policy import OffPolicyAgent
from algos.optim import Adam, FlatParameters, polyak_update
from algos.sac import TwinCritics
from algos.sac import fit_sampled as fit_sampled  # the batched space's replay cap, as SAC's


@dataclass(frozen=True)
class TD3Config:
    """TD3 hyperparameters; field names and defaults are SB3's (``stable_baselines3.TD3``).

    SB3's ``action_noise`` is an object; here it is the standard deviation of SB3's
    ``NormalActionNoise(0, sigma)`` on every action dimension, in the [-1, 1] action scale, and
    0.0 is SB3's ``None`` (no exploration noise: the default).
    """

    learning_rate: float = 1e-3
    """Adam step size of the actor and the critics."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity, in transitions."""
    learning_starts: int = 100
    """Env steps of uniform random actions before the first update."""
    batch_size: int = 256
    """Minibatch size of each gradient step."""
    tau: float = 0.005
    """Polyak coefficient of the target networks (1: hard copy)."""
    gamma: float = 0.99
    """Discount factor."""
    train_freq: int = 1
    """Update every this many steps of the vector env (each step is n_envs transitions)."""
    gradient_steps: int = 1
    """Gradient steps per update (-1: as many as transitions collected since the last)."""
    action_noise: float = 0.0
    """Exploration: std of the Gaussian added to the actor's action, then clipped to [-1, 1]."""
    policy_delay: int = 2
    """The actor and the targets are updated every this many critic updates."""
    target_policy_noise: float = 0.2
    """Std of the Gaussian added to the target policy's action (target policy smoothing)."""
    target_noise_clip: float = 0.5
    """That noise is clipped to [-target_noise_clip, target_noise_clip]."""
    n_envs: int = 1
    """Parallel sub-envs of the batched env."""
    net_arch: tuple[int, ...] = (400, 300)
    """Hidden sizes of the actor and of each critic (SB3's TD3 default, the paper's)."""
    activation: str = "relu"
    """Hidden activation: relu (SB3's default), tanh or elu."""
    seed: int | None = None
    """Seed of the networks, the sampling, the buffer and the env (None: random)."""
    device: str = "cpu"
    """Torch device."""

    def __post_init__(self) -> None:
        check_field_types(self)
        require(self.learning_rate > 0 and math.isfinite(self.learning_rate),
                "learning_rate", self.learning_rate, "a finite number > 0")  # fmt: skip
        for name in ("buffer_size", "batch_size", "train_freq", "policy_delay", "n_envs"):
            require_int(name, getattr(self, name), 1)
        require_int("learning_starts", self.learning_starts, 0)
        if self.gradient_steps != -1:
            require_int("gradient_steps", self.gradient_steps, 1, "an integer >= 1, or -1")
        require(0 < self.tau <= 1, "tau", self.tau, "in (0, 1]")
        require(0 < self.gamma <= 1, "gamma", self.gamma, "in (0, 1]")
        for name in ("action_noise", "target_policy_noise", "target_noise_clip"):
            value = getattr(self, name)
            require(value >= 0 and math.isfinite(value), name, value, "a finite number >= 0")
        require(len(self.net_arch) >= 1 and all(w >= 1 for w in self.net_arch),
                "net_arch", self.net_arch, "one or more positive widths")  # fmt: skip
        require(self.activation in ACTIVATIONS, "activation", self.activation,
                f"one of {sorted(ACTIVATIONS)}")  # fmt: skip


PRESETS: dict[str, dict[str, Any]] = {
    # SB3's own defaults: the dataclass defaults themselves.
    "sb3": {},
    # rl-zoo3's TD3 settings for continuous control (hyperparams/td3.yml: Pendulum-v1 and the
    # PyBullet envs): Gaussian exploration noise of 0.1, the rest SB3's.
    "zoo": {"action_noise": 0.1},
    # The batched env, as SAC's batched presets (SB3's semantics: gradient_steps per vector
    # step): SAC's batched-64 with 256-256 networks and its temperature replaced by exploration
    # noise of 0.1. Picked from two sweeps (docs/agents.md, "TD3"): action_noise 0.05 / 0.1 /
    # 0.2 x policy_delay 1 / 2 on seeds 0-2, then policy_delay x learning_rate 1e-3 / 3e-3 on
    # seeds 0-7, where an undelayed actor learned sooner but one seed in eight never learned.
    "batched-64": {
        "n_envs": 64, "batch_size": 256, "gradient_steps": 4, "learning_rate": 3e-3,
        "learning_starts": 1000, "tau": 0.02, "gamma": 0.9, "action_noise": 0.1,
        "net_arch": (256, 256),
    },
}  # fmt: skip


# The batched space (``hpo.run --algo td3``'s default): SAC's batched space's shared fields and
# ranges, with TD3's exploration noise, smoothing and delay in place of the temperature.
SEARCH_SPACE: tuple[Param, ...] = (
    Param("n_envs", choices=(16, 32, 64, 128)),
    Param("batch_size", 64, 4096, log=True, integer=True),
    Param("gradient_steps", 1, 16, integer=True),
    Param("buffer_size", 1_000, 1_000_000, log=True, integer=True),
    Param("learning_starts", 100, 10_000, log=True, integer=True),
    Param("tau", 0.001, 0.1, log=True),
    Param("gamma", 0.9, 0.999),
    Param("learning_rate", 1e-5, 1e-1, log=True),
    Param("action_noise", 0.0, 0.5),
    Param("target_policy_noise", 0.0, 0.5),
    Param("policy_delay", 1, 4, integer=True),
)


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


# --- the loss terms ---------------------------------------------------------------------------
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
            self._losses.append(losses)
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


def td3_config(preset: str = "sb3", **overrides: Any) -> TD3Config:
    """A preset with field overrides: ``td3_config("batched-64", seed=0)``."""
    return config_from_preset(TD3Config, PRESETS, preset, overrides)


# --- the peer ---------------------------------------------------------------------------------
def sb3_td3(config: TD3Config, env_id: str = kin_panda.ENV_ID) -> Any:
    """SB3's TD3 with the same hyperparameters (the fields both libraries have), on ``env_id``."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.noise import NormalActionNoise

    from algos.sb3 import SB3_ACTIVATIONS

    env = make_vec_env(env_id, n_envs=config.n_envs, seed=config.seed)
    dim = env.action_space.shape[0]
    noise = None
    if config.action_noise > 0:
        noise = NormalActionNoise(np.zeros(dim), np.full(dim, config.action_noise))
    return sb3.TD3(
        "MlpPolicy",
        env,
        learning_rate=config.learning_rate,
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        tau=config.tau,
        gamma=config.gamma,
        train_freq=config.train_freq,
        gradient_steps=config.gradient_steps,
        action_noise=noise,
        policy_delay=config.policy_delay,
        target_policy_noise=config.target_policy_noise,
        target_noise_clip=config.target_noise_clip,
        policy_kwargs={
            "net_arch": list(config.net_arch),
            "activation_fn": SB3_ACTIVATIONS[config.activation],
        },
        seed=config.seed,
        device="cpu",
    )


def copy_td3_into_sb3(agent: TD3, model: Any) -> None:
    """Our TD3's whole training state into SB3's TD3 of the same config: weights, targets,
    every Adam moment and step count, the replay buffer, and the update count the policy delay
    reads. One env only (n_envs=1)."""
    from algos.sb3 import copy_into_sb3, critic_pairs, mlp_pairs

    def actor_pairs(ours: Actor, theirs: Any) -> list[Any]:
        named = dict(theirs.named_parameters())
        return mlp_pairs(ours.mu.weights, ours.mu.biases, 0, named, "mu")

    groups = {
        "actor": actor_pairs(agent.actor, model.actor),
        "actor_target": actor_pairs(agent.actor_target, model.actor_target),
        "critic": critic_pairs(agent.critic, model.critic),
        "critic_target": critic_pairs(agent.critic_target, model.critic_target),
    }
    ours = {"actor": agent.actor_optimizer, "critic": agent.critic_optimizer}
    theirs = {"actor": model.actor.optimizer, "critic": model.critic.optimizer}
    copy_into_sb3(agent, model, groups, ours, theirs)
    model._n_updates = agent.num_gradient_steps
