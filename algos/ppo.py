"""PPO for continuous actions (Schulman et al., 2017), behaving as Stable-Baselines3 2.x's PPO.

Read top to bottom: the config (SB3's names and defaults), the presets, the actor-critic, then
the agent: collect a rollout from the batched env, compute GAE, run ``n_epochs`` of clipped
updates over shuffled minibatches. The shared maths is imported: GAE from ``algos.gae``, the
Gaussian and gSDE from ``algos.distributions``.

SB3 behaviours kept on purpose (``../shared/PROTOCOL.md``): separate 64-64 tanh actor and critic,
orthogonal init (sqrt 2 hidden, 0.01 action head, 1 value head), state-independent log std at 0,
one Adam with eps 1e-5, advantages normalised per minibatch, plain MSE value loss unless
``clip_range_vf``, the unclipped Gaussian action stored and only the env's copy clipped, truncated
steps bootstrapped from V(final observation), KL early stop at 1.5 * target_kl checked before the
optimiser step.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from gymnasium.vector import VectorEnv
from torch import nn
from tqdm.auto import tqdm

import kin_panda
from algos.agent import (
    Agent,
    Callback,
    NonFiniteError,
    check_finite,
    check_parameters_finite,
)
from algos.config import Param, check_field_types, config_from_preset, require, require_int
from algos.distributions import (
    StateDependentNoise,
    diag_gaussian_entropy,
    diag_gaussian_log_prob,
    gaussian_entropy,
    gaussian_log_prob,
)
from algos.envs import EpisodeStats, check_env_output, final_observations
from algos.export import FirstOutput
from algos.gae import compute_gae
from algos.networks import (
    ACTIVATIONS,
    HIDDEN_GAIN,
    StackedMLP,
    numpy_layers,
    numpy_mlp,
    orthogonal_init,
)
from algos.optim import Adam, FlatParameters


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters; field names and defaults are SB3's (``stable_baselines3.PPO``)."""

    learning_rate: float = 3e-4
    """Adam step size (constant; SB3 also accepts a schedule)."""
    n_steps: int = 2048
    """Steps collected per sub-env per rollout; the rollout holds n_steps * n_envs transitions."""
    batch_size: int = 64
    """Minibatch size for the updates."""
    n_epochs: int = 10
    """Passes over the rollout per update."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE's bias-variance trade-off (1: Monte Carlo returns, 0: one-step TD)."""
    clip_range: float = 0.2
    """Policy ratio clipping epsilon."""
    clip_range_vf: float | None = None
    """Value clipping around the old values (None: no value clipping, SB3's default)."""
    normalize_advantage: bool = True
    """Normalise advantages per minibatch to zero mean and unit std."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    max_grad_norm: float = 0.5
    """Global gradient norm clip."""
    use_sde: bool = False
    """Generalised state-dependent exploration instead of independent Gaussian noise."""
    sde_sample_freq: int = -1
    """Resample gSDE's noise matrix every this many steps (-1: once per rollout)."""
    target_kl: float | None = None
    """Stop the update's epochs once approx KL exceeds 1.5 * target_kl (None: never)."""
    n_envs: int = 1
    """Parallel sub-envs of the batched env."""
    net_arch: tuple[int, ...] = (64, 64)
    """Hidden sizes of the actor and of the (separate) critic."""
    activation: str = "tanh"
    """Hidden activation: tanh (SB3's PPO default), relu or elu."""
    log_std_init: float = 0.0
    """Initial log standard deviation of the policy (of gSDE's sigma with use_sde)."""
    ortho_init: bool = True
    """SB3's orthogonal initialisation; False leaves PyTorch's default."""
    seed: int | None = None
    """Seed of the networks, the sampling, the minibatches and the env (None: random)."""
    device: str = "cpu"
    """Torch device."""

    def __post_init__(self) -> None:
        check_field_types(self)
        require(self.learning_rate > 0 and math.isfinite(self.learning_rate),
                "learning_rate", self.learning_rate, "a finite number > 0")  # fmt: skip
        for name in ("n_steps", "batch_size", "n_epochs", "n_envs"):
            require_int(name, getattr(self, name), 1)
        require(0 < self.gamma <= 1, "gamma", self.gamma, "in (0, 1]")
        require(0 <= self.gae_lambda <= 1, "gae_lambda", self.gae_lambda, "in [0, 1]")
        require(self.clip_range > 0, "clip_range", self.clip_range, "> 0")
        require(self.clip_range_vf is None or self.clip_range_vf > 0,
                "clip_range_vf", self.clip_range_vf, "None or > 0")  # fmt: skip
        require(self.ent_coef >= 0, "ent_coef", self.ent_coef, ">= 0")
        require(self.vf_coef >= 0, "vf_coef", self.vf_coef, ">= 0")
        require(self.max_grad_norm > 0, "max_grad_norm", self.max_grad_norm, "> 0")
        require(self.sde_sample_freq == -1 or self.sde_sample_freq >= 1,
                "sde_sample_freq", self.sde_sample_freq, "-1 or an integer >= 1")  # fmt: skip
        require(self.target_kl is None or self.target_kl > 0,
                "target_kl", self.target_kl, "None or > 0")  # fmt: skip
        rollout = self.n_steps * self.n_envs
        require(self.batch_size <= rollout, "batch_size", self.batch_size,
                f"<= n_steps * n_envs = {rollout}")  # fmt: skip
        require(not (self.normalize_advantage and self.batch_size < 2), "batch_size",
                self.batch_size, ">= 2 when normalize_advantage (a std of one sample)")  # fmt: skip
        require(len(self.net_arch) >= 1 and all(w >= 1 for w in self.net_arch),
                "net_arch", self.net_arch, "one or more positive widths")  # fmt: skip
        require(self.activation in ACTIVATIONS, "activation", self.activation,
                f"one of {sorted(ACTIVATIONS)}")  # fmt: skip
        require(math.isfinite(self.log_std_init), "log_std_init", self.log_std_init, "finite")


PRESETS: dict[str, dict[str, Any]] = {
    # SB3's own defaults: the dataclass defaults themselves.
    "sb3": {},
    # The paper's table 3, default column: identical to SB3's defaults for PPO.
    "paper-default": {
        "learning_rate": 3e-4, "n_steps": 2048, "batch_size": 64, "gamma": 0.99,
        "ent_coef": 0.0, "vf_coef": 0.5, "max_grad_norm": 0.5, "gae_lambda": 0.95,
        "clip_range": 0.2,
    },
    # The paper's table 3, best column (TPE's pick).
    "paper-best": {
        "learning_rate": 0.0153, "n_steps": 559, "batch_size": 193, "gamma": 0.9657,
        "ent_coef": 0.0548, "vf_coef": 0.3999, "max_grad_norm": 9.4229, "gae_lambda": 0.8543,
        "clip_range": 0.2865,
    },
    # Batched collection with the same 2,048-step rollout spread over sub-envs, larger
    # minibatches and a larger step size: as good per env step as `sb3` on KinPandaReach-v0
    # (BENCHMARKS.md, `python -m algos.bench`), several times faster per env step.
    "batched-8": {"n_envs": 8, "n_steps": 256, "batch_size": 256, "learning_rate": 1e-3},
    "batched-64": {"n_envs": 64, "n_steps": 32, "batch_size": 512, "learning_rate": 1e-3},
}  # fmt: skip


# The paper's table 3 search space; log scales where a range spans decades. The tuner samples these
# fields on top of a base config (the `paper-default` preset unless told otherwise).
SEARCH_SPACE: tuple[Param, ...] = (
    Param("learning_rate", 1e-5, 1e-1, log=True),
    Param("n_steps", 64, 4096, log=True, integer=True),
    Param("batch_size", 16, 256, log=True, integer=True),
    Param("gamma", 0.95, 0.999),
    Param("ent_coef", 0.0, 0.1),
    Param("vf_coef", 0.2, 1.0),
    Param("max_grad_norm", 0.1, 10.0, log=True),
    Param("gae_lambda", 0.8, 0.99),
    Param("clip_range", 0.1, 0.4),
)


def fit_sampled(base: PPOConfig, params: dict[str, Any]) -> dict[str, Any]:
    """Map a sampled point the config would reject onto the nearest valid one.

    A minibatch cannot be larger than the rollout (n_steps x n_envs): such a ``batch_size`` is
    cut to the rollout, so the point trains with whole-rollout minibatches, as SB3 would after its
    warning. Nothing else in the space can be invalid.
    """
    rollout = params.get("n_steps", base.n_steps) * base.n_envs
    if params.get("batch_size", base.batch_size) > rollout:
        return {**params, "batch_size": rollout}
    return params


class PPOLoss(NamedTuple):
    """The terms of one minibatch's loss; ``total`` is what is differentiated."""

    total: torch.Tensor
    policy: torch.Tensor
    value: torch.Tensor
    entropy: torch.Tensor
    ratio: torch.Tensor
    log_ratio: torch.Tensor


def normalize_advantages(advantages: torch.Tensor) -> torch.Tensor:
    """Zero mean, unit (unbiased) std, with SB3's 1e-8 in the denominator."""
    std, mean = torch.std_mean(advantages)
    return (advantages - mean) / (std + 1e-8)


def normalize_per_minibatch(advantages: torch.Tensor, batch_size: int) -> torch.Tensor:
    """:func:`normalize_advantages` on each consecutive ``batch_size`` slice, as SB3 does per
    minibatch (a last slice of one sample is left as it is), in one op for the full slices."""
    full = len(advantages) // batch_size * batch_size
    head = advantages[:full].reshape(-1, batch_size)
    std, mean = torch.std_mean(head, dim=1, keepdim=True)
    parts = [((head - mean) / (std + 1e-8)).reshape(-1)]
    tail = advantages[full:]
    if len(tail) > 0:
        parts.append(normalize_advantages(tail) if len(tail) > 1 else tail)
    return torch.cat(parts)


def ppo_loss(
    log_prob: torch.Tensor,
    old_log_prob: torch.Tensor,
    advantages: torch.Tensor,
    values: torch.Tensor,
    old_values: torch.Tensor,
    returns: torch.Tensor,
    entropy: torch.Tensor,
    config: PPOConfig,
) -> PPOLoss:
    """SB3's PPO loss: clipped surrogate + vf_coef * value MSE - ent_coef * entropy.

    ``policy = -mean(min(r A, clip(r, 1 - eps, 1 + eps) A))`` with ``r = exp(log_prob -
    old_log_prob)``; with ``clip_range_vf`` the new values are first clipped to within it of the
    old ones (SB3 then takes the MSE of the clipped values only, not the max of both).
    """
    log_ratio = log_prob - old_log_prob
    ratio = torch.exp(log_ratio)
    clipped = torch.clamp(ratio, 1 - config.clip_range, 1 + config.clip_range)
    policy_loss = -torch.min(advantages * ratio, advantages * clipped).mean()
    if config.clip_range_vf is not None:
        bound = config.clip_range_vf
        values = old_values + torch.clamp(values - old_values, -bound, bound)
    value_loss = F.mse_loss(values, returns)
    entropy_loss = -entropy.mean()
    total = policy_loss + config.vf_coef * value_loss
    if config.ent_coef != 0:  # SB3's default is 0: then the term only costs graph nodes
        total = total + config.ent_coef * entropy_loss
    return PPOLoss(total, policy_loss, value_loss, entropy_loss, ratio, log_ratio)


def approx_kl_divergence(ratio: torch.Tensor, log_ratio: torch.Tensor) -> torch.Tensor:
    """SB3's estimate of KL(old || new): ``mean((r - 1) - log r)`` (Schulman's k3, >= 0)."""
    return ((ratio - 1) - log_ratio).mean()


class ActorCritic(nn.Module):
    """Separate actor and critic MLPs; Gaussian policy with state-independent log std or gSDE.

    The two hidden trunks are independent networks evaluated as one ``StackedMLP`` (member 0
    the actor's, member 1 the critic's): the same maths as two ``nn.Sequential``s, half the ops.
    """

    def __init__(self, obs_dim: int, action_dim: int, config: PPOConfig) -> None:
        super().__init__()
        self.trunks = StackedMLP(2, obs_dim, config.net_arch, config.activation)
        width = self.trunks.out_width
        self.mean_head = nn.Linear(width, action_dim)
        self.value_head = nn.Linear(width, 1)
        self.sde = (
            StateDependentNoise(width, action_dim, config.log_std_init) if config.use_sde else None
        )
        self.log_std = nn.Parameter(
            torch.full((action_dim,), config.log_std_init), requires_grad=not config.use_sde
        )  # with gSDE, sigma (in self.sde) replaces it
        if config.ortho_init:
            self.trunks.orthogonal_([HIDDEN_GAIN] * len(config.net_arch))
            orthogonal_init(self.mean_head, 0.01)
            orthogonal_init(self.value_head, 1.0)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B, A) action mean, (B, latent) actor features and (B,) value of ``obs``."""
        latent = self.trunks(obs)  # (2, B, width): actor, critic
        actor, critic = latent[0], latent[1]
        # F.linear on the heads' parameters: the same as calling them, without the module call.
        mean = F.linear(actor, self.mean_head.weight, self.mean_head.bias)
        value = F.linear(critic, self.value_head.weight, self.value_head.bias).squeeze(-1)
        return mean, actor, value

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """(B,) V(obs)."""
        return self.forward(obs)[2]

    def std(self, latent: torch.Tensor) -> torch.Tensor:
        """(A,) state-independent std, or (B, A) gSDE std of the action given the features."""
        return self.sde.action_std(latent) if self.sde is not None else self.log_std.exp()

    def evaluate(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(B,) log-prob of ``actions``, entropy ((B,), or a scalar without gSDE), (B,) values."""
        mean, latent, value = self.forward(obs)
        if self.sde is None:
            log_prob = diag_gaussian_log_prob(actions, mean, self.log_std)
            return log_prob, diag_gaussian_entropy(self.log_std), value
        std = self.sde.action_std(latent)
        return gaussian_log_prob(actions, mean, std), gaussian_entropy(std), value

    def actor_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The actor (trunk member 0, then the mean head) as NumPy layers for rollouts."""
        trunk = self.trunks
        weights = [w[0] for w in trunk.weights] + [self.mean_head.weight.T]
        biases = [b[0, 0] for b in trunk.biases] + [self.mean_head.bias]
        return numpy_layers(weights, biases)


class PPO(Agent):
    """PPO agent: ``PPO(config, env="KinPandaReach-v0").learn(100_000)``."""

    algo = "ppo"
    config_class = PPOConfig

    def __init__(
        self,
        config: PPOConfig | None = None,
        env: str | gym.Env | VectorEnv | None = None,
        spaces: dict[str, Any] | None = None,
    ) -> None:
        config = config or PPOConfig()
        super().__init__(config, env, spaces)
        self.policy = ActorCritic(self.obs_dim, self.action_dim, config).to(self.device)
        # One contiguous buffer for all trained parameters: one Adam tensor, one norm.
        self.flat = FlatParameters([p for p in self.policy.parameters() if p.requires_grad])
        self.optimizer = Adam(self.flat, lr=config.learning_rate, eps=1e-5)  # SB3's PPO eps
        self.stats = EpisodeStats(config.n_envs)

    # --- inference ------------------------------------------------------------------------------
    clips_actions: ClassVar[bool] = True

    def _deterministic_actor(self) -> nn.Module:
        return FirstOutput(self.policy)

    @torch.no_grad()
    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Actions for one (obs_dim,) or a batch (B, obs_dim) of observations, clipped to the
        env's Box as SB3's PPO clips them ([-1, 1] here)."""
        obs_t = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=self.device)
        single = obs_t.ndim == 1
        obs_t = obs_t.unsqueeze(0) if single else obs_t
        mean, latent, _ = self.policy(obs_t)
        if deterministic:
            action = mean
        elif self.policy.sde is not None:
            action = mean + self.policy.sde.noise(latent)
        else:
            noise = torch.randn(mean.shape, generator=self.generator)
            action = mean + self.policy.std(latent) * noise
        if self.unit_actions:
            action = action.clamp(-1.0, 1.0).cpu().numpy()
        else:
            action = np.clip(action.cpu().numpy(), self.action_low, self.action_high)
        return action[0] if single else action

    # --- training -------------------------------------------------------------------------------
    def learn(
        self,
        total_timesteps: int,
        callback: Callback | None = None,
        progress_bar: bool = False,
    ) -> PPO:
        """Train for at least ``total_timesteps`` more env steps (whole rollouts, as SB3).

        ``callback(agent, metrics)`` runs after every update; returning ``False`` stops.
        """
        target = self._learning_target(total_timesteps)
        bar = tqdm(total=total_timesteps, disable=not progress_bar, unit="step")
        with self.computing(), bar:
            while self.num_timesteps < target:
                start = time.perf_counter()
                rollout = self._collect_rollout()
                losses = self._update(rollout)
                steps = self.config.n_steps * self.config.n_envs
                metrics = {
                    "timesteps": float(self.num_timesteps),
                    "updates": float(self.num_updates),
                    **self.stats.summary(),
                    **losses,
                    **self._timing(steps, start),
                }
                bar.update(steps)
                if callback is not None and callback(self, metrics) is False:
                    break
        return self

    def _collect_rollout(self) -> torch.Tensor:
        """n_steps from every sub-env, as one (T*N, obs_dim + A + 4) matrix: obs, action,
        log-prob, value, advantage, return (see ``_split``).

        The loop acts through a NumPy snapshot of the actor with noise drawn up front, and
        stores observations and actions only; the log-probs and values (also V of the true final
        observations of truncated episodes) come after it from one batched torch pass of the
        same weights, which is also what ``_update`` computes at ratio 1.
        """
        assert self.env is not None
        cfg, policy, sde = self.config, self.policy, self.policy.sde
        T, N, A = cfg.n_steps, cfg.n_envs, self.action_dim
        obs = self._reset_env()
        layers, n_hidden = policy.actor_layers(), len(cfg.net_arch)
        if not all(np.isfinite(w).all() and np.isfinite(b).all() for w, b in layers):
            raise NonFiniteError("actor weights", self.num_updates)
        if sde is None:
            std = policy.log_std.detach().exp()
            noise = (torch.randn((T, N, A), generator=self.generator) * std).numpy()
        else:
            sde.resample(N, self.generator)
            theta = sde.exploration().detach().numpy()  # (N, latent, A)
        obs_buf = np.empty((T, N, self.obs_dim), dtype=np.float32)
        actions = np.empty((T, N, A), dtype=np.float32)
        rewards = np.empty((T, N), dtype=np.float32)
        terminated = np.empty((T, N), dtype=bool)
        truncated = np.empty((T, N), dtype=bool)
        success = np.empty((T, N), dtype=bool)
        finals: list[tuple[int, np.ndarray, np.ndarray]] = []  # (t, mask, final obs)
        low, high = (-1.0, 1.0) if self.unit_actions else (self.action_low, self.action_high)
        for t in range(T):
            if sde is not None and cfg.sde_sample_freq > 0 and t % cfg.sde_sample_freq == 0:
                sde.resample(N, self.generator)
                theta = sde.exploration().detach().numpy()
            obs_buf[t] = obs
            mean, latent = numpy_mlp(layers, obs, cfg.activation, n_hidden)
            if sde is None:
                action = mean + noise[t]
            else:
                action = mean + np.matmul(latent[:, None, :], theta)[:, 0]
            # The stored action is the unclipped sample; only the env's copy is clipped.
            actions[t] = action
            obs, rewards[t], terminated[t], truncated[t], infos = self.env.step(
                np.minimum(np.maximum(action, low), high)
            )
            success[t] = infos.get("is_success", terminated[t])
            bootstrap = truncated[t] & ~terminated[t]
            if bootstrap.any():
                finals.append((t, bootstrap, final_observations(infos, bootstrap)))
        self._obs = obs
        self.num_timesteps += T * N
        start = self.num_timesteps - T * N  # obs_buf[t] came with env step start + t * N,
        check_env_output(self.env, start - N, N, observation=obs_buf)  # rewards[t] with t + 1
        check_env_output(self.env, start, N, reward=rewards)
        finals_obs = np.concatenate([f for *_, f in finals] or [obs])
        check_env_output(self.env, self.num_timesteps, final_observation=finals_obs,
                         last_observation=obs)  # fmt: skip
        self.stats.update_rollout(rewards, terminated, truncated, success)
        if not np.isfinite(actions).all():
            raise NonFiniteError("action in the rollout", self.num_updates)

        obs_t = torch.from_numpy(obs_buf.reshape(T * N, -1))
        actions_t = torch.from_numpy(actions.reshape(T * N, A))
        with torch.no_grad():
            log_probs, _, values = policy.evaluate(obs_t, actions_t)
            values = values.reshape(T, N)
            last_values = policy.value(torch.from_numpy(obs))
            # V(s_{t+1}): the next row, except where the episode was truncated (then V of the
            # true final observation; where it terminated, compute_gae ignores it).
            next_values = torch.cat([values[1:], last_values.unsqueeze(0)])
            if finals:
                steps, masks, final_obs = zip(*finals, strict=True)
                where = np.zeros((T, N), dtype=bool)
                where[list(steps)] = masks  # row-major order = the order of final_obs
                final_obs_t = torch.from_numpy(np.concatenate(final_obs))
                next_values[torch.from_numpy(where)] = policy.value(final_obs_t)
        check_finite("value in the rollout", values, self.num_updates)
        advantages, returns = compute_gae(
            torch.from_numpy(rewards), values, next_values, torch.from_numpy(terminated),
            torch.from_numpy(truncated), cfg.gamma, cfg.gae_lambda,
        )  # fmt: skip
        # One (T*N, obs + A + 4) matrix, so a minibatch is gathered by a single index op.
        columns = [log_probs, values.reshape(-1), advantages.reshape(-1), returns.reshape(-1)]
        return torch.cat([obs_t, actions_t, *(c.unsqueeze(-1) for c in columns)], dim=-1)

    def _split(self, rows: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Columns of rollout rows: obs, actions, log_probs, values, advantages, returns."""
        obs, actions = rows[:, : self.obs_dim], rows[:, self.obs_dim : -4]
        return obs, actions, rows[:, -4], rows[:, -3], rows[:, -2], rows[:, -1]

    def _update(self, rollout: torch.Tensor) -> dict[str, float]:
        """n_epochs of clipped-surrogate updates over shuffled minibatches (SB3's ``train``)."""
        cfg, policy = self.config, self.policy
        size = rollout.shape[0]
        pg_losses, value_losses, entropy_losses = [], [], []
        ratios: list[torch.Tensor] = []  # detached, for approx KL and clip fraction
        epoch_starts: list[int] = []
        epochs_run, stop = 0, False
        for _ in range(cfg.n_epochs):
            epoch_starts.append(len(ratios))
            shuffled = rollout[torch.randperm(size, generator=self.generator)]  # one gather
            if cfg.normalize_advantage:  # per minibatch, all of the epoch's at once
                shuffled[:, -2] = normalize_per_minibatch(shuffled[:, -2], cfg.batch_size)
            for start in range(0, size, cfg.batch_size):
                batch = self._split(shuffled[start : start + cfg.batch_size])
                obs, actions, old_log_prob, old_values, advantages, returns = batch
                log_prob, entropy, value = policy.evaluate(obs, actions)
                terms = ppo_loss(
                    log_prob, old_log_prob, advantages, value, old_values, returns, entropy, cfg
                )
                ratios.append(terms.ratio.detach())
                pg_losses.append(terms.policy.detach())
                value_losses.append(terms.value.detach())
                entropy_losses.append(terms.entropy.detach())
                if cfg.target_kl is not None:
                    with torch.no_grad():
                        approx_kl = approx_kl_divergence(terms.ratio, terms.log_ratio)
                    if approx_kl > 1.5 * cfg.target_kl:
                        stop = True  # SB3 checks before stepping the optimiser
                        break
                loss = terms.total
                self.flat.zero_grad()
                loss.backward()
                grad_norm = self.flat.clip_grad_norm_(cfg.max_grad_norm)
                if not bool(torch.isfinite(grad_norm)):
                    what = "loss" if not bool(torch.isfinite(loss)) else "gradient"
                    raise NonFiniteError(what, self.num_updates)
                self.optimizer.step()
            epochs_run += 1
            if stop:
                break
        self.num_updates += 1
        check_parameters_finite(policy, self.num_updates)
        with torch.no_grad():
            all_ratios = torch.cat(ratios)
            last_epoch = torch.cat(ratios[epoch_starts[-1] :])  # SB3 logs the last epoch's KL
            approx_kl = approx_kl_divergence(last_epoch, torch.log(last_epoch))
            clip_fraction = ((all_ratios - 1).abs() > cfg.clip_range).float().mean()
            _, _, _, values, _, returns = self._split(rollout)
            variance = returns.var()
            explained = 1 - (returns - values).var() / variance if variance > 0 else torch.nan
            sigma = policy.sde.log_std if policy.sde is not None else policy.log_std
            return {
                "policy_loss": float(torch.stack(pg_losses).mean()),
                "value_loss": float(torch.stack(value_losses).mean()),
                "entropy_loss": float(torch.stack(entropy_losses).mean()),
                "approx_kl": float(approx_kl),
                "clip_fraction": float(clip_fraction),
                "loss": float(loss),
                "explained_variance": float(explained),
                "std": float(sigma.exp().mean()),
                "epochs": float(epochs_run),
            }

    # --- files ----------------------------------------------------------------------------------
    def _state(self, **options: Any) -> dict[str, Any]:
        if options:
            raise TypeError(f"PPO.save takes no options, got {sorted(options)}")
        return {"policy": self.policy.state_dict(), "optimizer": self.optimizer.state_dict()}

    def _load_state(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])


def ppo_config(preset: str = "sb3", **overrides: Any) -> PPOConfig:
    """A preset with field overrides: ``ppo_config("paper-best", n_envs=8, seed=0)``."""
    return config_from_preset(PPOConfig, PRESETS, preset, overrides)


# --- the peer: Stable-Baselines3's PPO, built from the same config -----------------------------
def sb3_ppo(config: PPOConfig, env_id: str = kin_panda.ENV_ID):
    """SB3's PPO with the same hyperparameters (the fields both libraries have), on ``env_id``."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.env_util import make_vec_env

    from algos.sb3 import SB3_ACTIVATIONS

    net = list(config.net_arch)
    return sb3.PPO(
        "MlpPolicy",
        make_vec_env(env_id, n_envs=config.n_envs, seed=config.seed),
        learning_rate=config.learning_rate,
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        clip_range=config.clip_range,
        clip_range_vf=config.clip_range_vf,
        normalize_advantage=config.normalize_advantage,
        ent_coef=config.ent_coef,
        vf_coef=config.vf_coef,
        max_grad_norm=config.max_grad_norm,
        use_sde=config.use_sde,
        sde_sample_freq=config.sde_sample_freq,
        target_kl=config.target_kl,
        policy_kwargs={
            "net_arch": {"pi": net, "vf": net},
            "activation_fn": SB3_ACTIVATIONS[config.activation],
            "log_std_init": config.log_std_init,
            "ortho_init": config.ortho_init,
        },
        seed=config.seed,
        device="cpu",
    )
