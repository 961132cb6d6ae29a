"""SAC for continuous actions (Haarnoja et al., 2018), behaving as Stable-Baselines3 2.x's SAC.

Read top to bottom: the config (SB3's names and defaults), the presets, the actor and the twin
critics, the loss terms as pure functions, then the agent. Its loop is the off-policy agents'
(:mod:`algos.off_policy`, SB3's ``OffPolicyAlgorithm``): act in the batched env (uniform random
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
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from gymnasium.vector import VectorEnv
from torch import nn

import kin_panda
from algos.config import (
    OMIT_AT_DEFAULT,
    OURS_ONLY,
    Param,
    check_field_types,
    config_from_preset,
    require,
    require_int,
)
from algos.distributions import StateDependentNoise, squashed_gaussian_log_prob
from algos.export import FirstOutput
from algos.networks import ACTIVATIONS, COMPUTE_DTYPES, StackedMLP, numpy_layers, numpy_mlp
from algos.off_policy import OffPolicyAgent
from algos.optim import Adam, FlatParameters, polyak_update
from algos.provenance import BF16_FLAGS, native_bf16

LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
"""SB3's clamp of the actor's log std (without gSDE)."""

ENGINES = ("torch", "numpy")
"""``SACConfig.engine``: autograd (the default), or the gradients written out in NumPy."""


@dataclass(frozen=True)
class SACConfig:
    """SAC hyperparameters; field names and defaults are SB3's (``stable_baselines3.SAC``).

    SB3's ``ent_coef="auto"`` (learned from 1.0) is ``learn_ent_coef=True, ent_coef=1.0``; its
    ``"auto_0.1"`` is ``learn_ent_coef=True, ent_coef=0.1``; a fixed float is
    ``learn_ent_coef=False``. SB3's ``target_entropy="auto"`` is ``target_entropy=None``.
    """

    learning_rate: float = 3e-4
    """Adam step size of the actor, the critics and the temperature."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity, in transitions."""
    learning_starts: int = 100
    """Env steps of uniform random actions before the first update."""
    batch_size: int = 256
    """Minibatch size of each gradient step."""
    tau: float = 0.005
    """Polyak coefficient of the target critics (1: hard copy)."""
    gamma: float = 0.99
    """Discount factor."""
    train_freq: int = 1
    """Update every this many steps of the vector env (each step is n_envs transitions)."""
    gradient_steps: int = 1
    """Gradient steps per update (-1: as many as transitions collected since the last)."""
    ent_coef: float = 1.0
    """The temperature alpha: its initial value if learned, else its fixed value."""
    learn_ent_coef: bool = True
    """Learn log alpha against ``target_entropy`` (SB3's ``ent_coef="auto"``)."""
    target_update_interval: int = 1
    """Update the target critics every this many gradient steps."""
    target_entropy: float | None = None
    """Entropy the temperature aims at (None: -dim(A), SB3's "auto")."""
    use_sde: bool = False
    """Generalised state-dependent exploration instead of independent Gaussian noise."""
    sde_sample_freq: int = -1
    """Resample gSDE's noise every this many env steps (-1: at every update window)."""
    use_sde_at_warmup: bool = False
    """Explore with gSDE instead of uniform actions before learning_starts."""
    target_update_per_call: bool = True
    """SB3's counting: ``target_update_interval`` counts the gradient steps of one update call
    (``gradient_step % interval == 0`` with the index restarting at 0 each call; see
    DLR-RM/stable-baselines3#2158), so with gradient_steps=1 the targets move every step.
    False counts every gradient step since the start, what the docs describe."""
    n_envs: int = 1
    """Parallel sub-envs of the batched env."""
    net_arch: tuple[int, ...] = (256, 256)
    """Hidden sizes of the actor and of each critic."""
    activation: str = "relu"
    """Hidden activation: relu (SB3's SAC default), tanh or elu."""
    log_std_init: float = -3.0
    """Initial log std of gSDE's sigma (SB3's SAC default; unused without gSDE)."""
    clip_mean: float = 2.0
    """With gSDE, the action mean is clipped to [-clip_mean, clip_mean] before tanh (SB3)."""
    seed: int | None = None
    """Seed of the networks, the sampling, the buffer and the env (None: random)."""
    device: str = "cpu"
    """Torch device."""
    compute_dtype: str = field(default="float32", metadata={OMIT_AT_DEFAULT: True, OURS_ONLY: True})
    """What the actor's trunk and the critics multiply in: float32 (SB3's), or bfloat16, ours
    only and opt-in, on CPUs with bf16 units (AVX512-BF16, AMX): the weights, losses and Adam
    stay float32. Its learning against float32's is in docs/performance.md ("bf16")."""
    engine: str = field(default="torch", metadata={OMIT_AT_DEFAULT: True, OURS_ONLY: True})
    """How a gradient step's gradients are computed: torch (autograd, SB3's maths op for op),
    or numpy, ours only and opt-in: the same update with its gradients written out in NumPy
    (:mod:`algos.sac_numpy`), equal to float tolerance, faster on CPU; no gSDE or bf16."""

    def __post_init__(self) -> None:
        if isinstance(self.ent_coef, str) and self.ent_coef.startswith("auto"):
            raise ValueError(
                f"ent_coef={self.ent_coef!r}: SB3's 'auto' (a learned temperature) is "
                "learn_ent_coef=true here, with ent_coef its start (SB3's 'auto': 1.0, "
                "'auto_0.1': 0.1)"
            )
        check_field_types(self)
        require(self.learning_rate > 0 and math.isfinite(self.learning_rate),
                "learning_rate", self.learning_rate, "a finite number > 0")  # fmt: skip
        for name in ("buffer_size", "batch_size", "train_freq", "target_update_interval",
                     "n_envs"):  # fmt: skip
            require_int(name, getattr(self, name), 1)
        require_int("learning_starts", self.learning_starts, 0)
        if self.gradient_steps != -1:
            require_int("gradient_steps", self.gradient_steps, 1, "an integer >= 1, or -1")
        require(0 < self.tau <= 1, "tau", self.tau, "in (0, 1]")
        require(0 < self.gamma <= 1, "gamma", self.gamma, "in (0, 1]")
        if self.learn_ent_coef:
            require(self.ent_coef > 0 and math.isfinite(self.ent_coef), "ent_coef",
                    self.ent_coef, "> 0 when learned (its log is the parameter)")  # fmt: skip
        else:
            require(self.ent_coef >= 0 and math.isfinite(self.ent_coef), "ent_coef",
                    self.ent_coef, "a finite number >= 0")  # fmt: skip
        require(self.target_entropy is None or math.isfinite(self.target_entropy),
                "target_entropy", self.target_entropy, "None or finite")  # fmt: skip
        require(self.sde_sample_freq == -1 or self.sde_sample_freq >= 1,
                "sde_sample_freq", self.sde_sample_freq, "-1 or an integer >= 1")  # fmt: skip
        require(len(self.net_arch) >= 1 and all(w >= 1 for w in self.net_arch),
                "net_arch", self.net_arch, "one or more positive widths")  # fmt: skip
        require(self.activation in ACTIVATIONS, "activation", self.activation,
                f"one of {sorted(ACTIVATIONS)}")  # fmt: skip
        require(math.isfinite(self.log_std_init), "log_std_init", self.log_std_init, "finite")
        require(self.clip_mean > 0, "clip_mean", self.clip_mean, "> 0")
        require(self.compute_dtype in COMPUTE_DTYPES, "compute_dtype", self.compute_dtype,
                f"one of {sorted(COMPUTE_DTYPES)}")  # fmt: skip
        require(self.engine in ENGINES, "engine", self.engine, f"one of {list(ENGINES)}")
        if self.engine == "numpy":
            require(not self.use_sde, "use_sde", self.use_sde, "False with engine='numpy'")
            require(self.compute_dtype == "float32", "compute_dtype", self.compute_dtype,
                    "float32 with engine='numpy'")  # fmt: skip


PRESETS: dict[str, dict[str, Any]] = {
    # SB3's own defaults: the dataclass defaults themselves.
    "sb3": {},
    # The paper's table 4, default column: a fixed temperature of 0.2 and 1,000 warm-up steps
    # (SB3 learns alpha from 1.0 and starts at 100).
    "paper-default": {"learning_starts": 1000, "ent_coef": 0.2, "learn_ent_coef": False},
    # The paper's table 4, best column (TPE's pick).
    "paper-best": {
        "buffer_size": 79_709, "learning_starts": 7_126, "batch_size": 104, "tau": 0.03448,
        "gamma": 0.92097, "learning_rate": 0.000728, "ent_coef": 0.008345,
        "learn_ent_coef": False, "target_update_interval": 40, "gradient_steps": 10,
        "use_sde": True,
    },
    # The batched env (SB3's semantics: gradient_steps per vector step, so each preset replays
    # 16 transitions per env step), picked by time to 88% on 10,000 test targets from a sweep of
    # 20 configs on one core (docs/agents.md, "Batched SAC"; `python -m algos.bench --algo
    # threshold`): a fixed small temperature, a short horizon, a large step size and fast
    # targets; no gSDE, so SBX runs them too.
    "batched-16": {
        "n_envs": 16, "batch_size": 256, "gradient_steps": 1, "learning_rate": 3e-3,
        "learning_starts": 1000, "tau": 0.02, "gamma": 0.9, "ent_coef": 0.003,
        "learn_ent_coef": False,
    },
    "batched-64": {
        "n_envs": 64, "batch_size": 256, "gradient_steps": 4, "learning_rate": 3e-3,
        "learning_starts": 1000, "tau": 0.02, "gamma": 0.9, "ent_coef": 0.003,
        "learn_ent_coef": False,
    },
}  # fmt: skip


# The paper's table 4 search space; log scales where a range spans decades. ent_coef is a fixed
# temperature here (learn_ent_coef=False in the base, as in the paper's default and best columns).
SEARCH_SPACE: tuple[Param, ...] = (
    Param("buffer_size", 1_000, 1_000_000, log=True, integer=True),
    Param("learning_starts", 100, 10_000, log=True, integer=True),
    Param("batch_size", 16, 256, log=True, integer=True),
    Param("tau", 0.001, 0.1, log=True),
    Param("gamma", 0.9, 0.999),
    Param("learning_rate", 1e-5, 1e-1, log=True),
    Param("ent_coef", 0.0, 0.2),
    Param("target_update_interval", 1, 100, log=True, integer=True),
    Param("gradient_steps", 1, 20, integer=True),
    Param("use_sde", choices=(False, True)),
)


# The batched space (``hpo.run --algo sac``'s default since 2026-12-18): the paper's fields and
# ranges, with batches up to 4,096, the batched env's width and gradient steps counted per
# vector step (SB3's semantics: each vector step is n_envs transitions), and the fixed
# temperature on a log scale from 1e-4 (since 2026-12-23). The squashed policy pays in entropy
# for an action near +-1, and 1.7 of the test's 91.9 reachable points need one within 5% of it:
# ``batched-64`` at 0.003 stays at 90.0% by 50K and 100K, at 0.001 it reaches 90.7 / 91.1%
# (seeds 0-2; docs/agents.md, "The temperature and the squash"). Uniform on [0, 0.2], as the
# paper samples it, a draw falls under 0.002 one time in a hundred.
BATCHED_SPACE: tuple[Param, ...] = (
    Param("n_envs", choices=(16, 32, 64, 128)),
    Param("batch_size", 64, 4096, log=True, integer=True),
    Param("gradient_steps", 1, 16, integer=True),
    *(
        Param("ent_coef", 1e-4, 0.2, log=True) if p.name == "ent_coef" else p
        for p in SEARCH_SPACE
        if p.name not in ("batch_size", "gradient_steps")
    ),
)

MAX_REPLAY = 64
"""The batched space's cap on transitions replayed per env step (``gradient_steps *
batch_size / (n_envs * train_freq)``; the batched presets replay 16, SB3's defaults 256): it
bounds what a trial and its pick cost. A 20K-step trial stays under about 90 s of gradient
steps on one core here, and the pick's 100K-step validation run under about 8 minutes; at 256,
the first study run's leading trials (batches of 3,000-4,000 at the cap) would have taken half
an hour per validation seed."""


def replay_per_env_step(config: Any) -> float:
    """Transitions sampled for gradient steps per env step collected."""
    return config.gradient_steps * config.batch_size / (config.n_envs * config.train_freq)


def fit_sampled(base: SACConfig, params: dict[str, Any]) -> dict[str, Any]:
    """The paper's space: every point is a valid config (buffer_size >= 1,000 > any batch_size).

    The batched space (points that sample ``n_envs``): ``gradient_steps`` is lowered to the most
    that keeps :func:`replay_per_env_step` within :data:`MAX_REPLAY`, at least 1; where one
    gradient step of the sampled batch is still above it (a batch over 64 per sub-env), the
    batch is lowered to the cap. The trial records the values it trained.
    """
    if "n_envs" not in params:
        return params
    per_step = MAX_REPLAY * params["n_envs"] * base.train_freq
    batch_size = min(params.get("batch_size", base.batch_size), per_step)
    steps = params.get("gradient_steps", base.gradient_steps)
    fitted = {"gradient_steps": max(1, min(steps, per_step // batch_size))}
    if "batch_size" in params:
        fitted["batch_size"] = batch_size
    return {**params, **fitted}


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


class TwinCritics(nn.Module):
    """Two Q(s, a) MLPs evaluated as one ``StackedMLP``: (B, obs), (B, A) -> (2, B); the
    config's ``net_arch`` and ``activation`` (SAC's or TD3's), products in ``compute_dtype``."""

    def __init__(
        self, obs_dim: int, action_dim: int, config: Any, compute_dtype: str = "float32"
    ) -> None:
        super().__init__()
        self.q = StackedMLP(
            2, obs_dim + action_dim, config.net_arch, config.activation, 1, compute_dtype
        )

    def forward(self, obs: torch.Tensor, actions: torch.Tensor, frozen: bool = False):
        return self.q(torch.cat([obs, actions], dim=-1), frozen=frozen).squeeze(-1)


# --- the loss terms ---------------------------------------------------------------------------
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
    (:class:`algos.stacked.StackedSAC`) passes through every loss term here.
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
    (:class:`algos.stacked.StackedSAC`): with a leading axis of seeds, every loss term is reduced
    per seed and summed only for the backward pass, where each seed's gradient is its own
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
            from algos.sac_numpy import NumpySACStep  # it reads this module's constants

            self._numpy_step = NumpySACStep(self)
        self.group: Any = None  # the StackedSAC this agent trains in, if any
        # Provenance, kept in the run state: the seeds of the group the saved state was trained
        # in (None: alone), and of the last group it ever trained in (``algos.runs.run`` records an
        # exact resume only where the training mode goes on as it was).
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
            self._losses.append(losses)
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
        group, stacked = state.get("group"), state.get("stacked_with")  # absent before 2026-12-18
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


def sac_config(preset: str = "sb3", **overrides: Any) -> SACConfig:
    """A preset with field overrides: ``sac_config("paper-best", n_envs=8, seed=0)``."""
    return config_from_preset(SACConfig, PRESETS, preset, overrides)


# --- the peers: Stable-Baselines3's SAC and SBX's, built from the same config -------------------
def sac_arguments(config: SACConfig, env_id: str = kin_panda.ENV_ID) -> dict[str, Any]:
    """The SAC arguments SB3 and SBX share, from our config (SB3's names are ours)."""
    from stable_baselines3.common.env_util import make_vec_env

    if config.compute_dtype != "float32":
        raise ValueError(
            f"compute_dtype={config.compute_dtype!r} is ours only: SB3's and SBX's SAC multiply "
            "in float32 (compare them with our float32 config)"
        )
    ent_coef: float | str = config.ent_coef
    if config.learn_ent_coef:
        ent_coef = "auto" if config.ent_coef == 1.0 else f"auto_{config.ent_coef}"
    return {
        "env": make_vec_env(env_id, n_envs=config.n_envs, seed=config.seed),
        "learning_rate": config.learning_rate,
        "buffer_size": config.buffer_size,
        "learning_starts": config.learning_starts,
        "batch_size": config.batch_size,
        "tau": config.tau,
        "gamma": config.gamma,
        "train_freq": config.train_freq,
        "gradient_steps": config.gradient_steps,
        "ent_coef": ent_coef,
        "target_entropy": "auto" if config.target_entropy is None else config.target_entropy,
        "seed": config.seed,
        "device": "cpu",
    }


def sb3_sac(config: SACConfig, env_id: str = kin_panda.ENV_ID):
    """SB3's SAC with the same hyperparameters (the fields both libraries have), on ``env_id``."""
    import stable_baselines3 as sb3

    from algos.sb3 import SB3_ACTIVATIONS

    return sb3.SAC(
        "MlpPolicy",
        **sac_arguments(config, env_id),
        target_update_interval=config.target_update_interval,
        use_sde=config.use_sde,
        sde_sample_freq=config.sde_sample_freq,
        use_sde_at_warmup=config.use_sde_at_warmup,
        policy_kwargs={
            "net_arch": list(config.net_arch),
            "activation_fn": SB3_ACTIVATIONS[config.activation],
            "log_std_init": config.log_std_init,
            "clip_mean": config.clip_mean,
        },
    )


def sbx_sac(config: SACConfig):
    """SBX's SAC (``sbx-rl``: SB3's API on JAX) with the same hyperparameters: a second peer for
    speed. SBX updates the targets after every gradient step and has no gSDE in SAC (its
    ``use_sde`` keeps one noise sample), so a config that needs either is refused, not
    approximated."""
    if config.use_sde:
        raise ValueError("sbx_sac: SBX's SAC has no gSDE (use_sde=True is not comparable)")
    if config.target_update_interval != 1:
        raise ValueError(
            f"sbx_sac: target_update_interval={config.target_update_interval}: SBX updates the "
            "targets after every gradient step (1)"
        )
    import flax.linen
    import sbx

    activation = {"tanh": flax.linen.tanh, "relu": flax.linen.relu, "elu": flax.linen.elu}
    return sbx.SAC(
        "MlpPolicy",
        **sac_arguments(config),
        policy_kwargs={
            "net_arch": list(config.net_arch),
            "activation_fn": activation[config.activation],
        },
    )


def _sb3_pairs(agent: SAC, model: Any) -> dict[str, list[Any]]:
    """Per optimiser: (our parameter, SB3's parameter, our layout -> SB3's) for every tensor."""
    from algos.sb3 import critic_pairs, mlp_pairs

    def rows(lo: int, hi: int) -> Callable:
        return lambda t: t[lo:hi]

    same: Callable = lambda t: t  # noqa: E731
    A = agent.action_dim
    actor = dict(model.actor.named_parameters())
    trunk = agent.actor.trunk
    pairs = mlp_pairs(trunk.weights, trunk.biases, 0, actor, "latent_pi")
    head = agent.actor.head
    if agent.actor.sde is not None:
        pairs += [(head.weight, actor["mu.0.weight"], same), (head.bias, actor["mu.0.bias"], same),
                  (agent.actor.sde.log_std, actor["log_std"], same)]  # fmt: skip
    else:
        pairs += [(head.weight, actor["mu.weight"], rows(0, A)),
                  (head.bias, actor["mu.bias"], rows(0, A)),
                  (head.weight, actor["log_std.weight"], rows(A, 2 * A)),
                  (head.bias, actor["log_std.bias"], rows(A, 2 * A))]  # fmt: skip
    groups = {"actor": pairs, "critic": critic_pairs(agent.critic, model.critic)}
    groups["critic_target"] = critic_pairs(agent.critic_target, model.critic_target)
    if model.ent_coef_optimizer is not None:
        groups["ent_coef"] = [(agent.log_ent_coef, model.log_ent_coef, same)]
    return groups


def copy_sac_into_sb3(agent: SAC, model: Any) -> None:
    """Our SAC's whole training state into SB3's SAC of the same config: weights, target
    critics, temperature, every Adam moment and step count, and the replay buffer. SB3's next
    gradient step then starts from where ours is (so the two can be timed from one state, and
    ``tests/algos/test_sac.py`` checks that one step of each agrees). One env only (n_envs=1)."""
    from algos.sb3 import copy_into_sb3

    ours_optimisers = {"actor": agent.actor_optimizer, "critic": agent.critic_optimizer,
                       "ent_coef": agent.ent_coef_optimizer}  # fmt: skip
    theirs_optimisers = {"actor": model.actor.optimizer, "critic": model.critic.optimizer,
                         "ent_coef": model.ent_coef_optimizer}  # fmt: skip
    copy_into_sb3(agent, model, _sb3_pairs(agent, model), ours_optimisers, theirs_optimisers)
