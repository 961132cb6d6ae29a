"""PPO for continuous actions (Schulman et al., 2017), behaving as Stable-Baselines3 2.x's PPO.

Read top to bottom: the config (SB3's names and defaults), the presets, the actor-critic, then
the agent: collect a rollout from the batched env, compute GAE, run ``n_epochs`` of clipped
updates over shuffled minibatches. The shared maths is imported: GAE from ``algos.core.gae``, the
Gaussian and gSDE from ``algos.core.distributions``.

SB3 behaviours kept on purpose (``../shared/PROTOCOL.md``): separate 64-64 tanh actor and critic,
orthogonal init (sqrt 2 hidden, 0.01 action head, 1 value head), state-independent log std at 0,
one Adam with eps 1e-5, advantages normalised per minibatch, plain MSE value loss unless
``clip_range_vf``, the unclipped Gaussian action stored and only the env's copy clipped, truncated
steps bootstrapped from V(final observation), KL early stop at 1.5 * target_kl checked before the
optimiser step.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar, NamedTuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from gymnasium.vector import VectorEnv
from torch import nn
from tqdm.auto import tqdm

from algos.core.agent import Agent, Callback, NonFiniteError, check_finite, check_parameters_finite
from algos.core.distributions import (
    StateDependentNoise,
    diag_gaussian_entropy,
    diag_gaussian_log_prob,
    gaussian_entropy,
    gaussian_log_prob,
)
from algos.core.envs import EpisodeStats, check_env_output, check_observations, final_observations
from algos.core.export import FirstOutput
from algos.core.gae import compute_gae
from algos.core.networks import HIDDEN_GAIN, StackedMLP, numpy_layers, numpy_mlp, orthogonal_init
from algos.core.optim import Adam, FlatParameters
from algos.core.schedules import scheduled
from algos.ppo.config import PPOConfig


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
    clip_range: float | None = None,
) -> PPOLoss:
    """SB3's PPO loss: clipped surrogate + vf_coef * value MSE - ent_coef * entropy.

    ``policy = -mean(min(r A, clip(r, 1 - eps, 1 + eps) A))`` with ``r = exp(log_prob -
    old_log_prob)``; with ``clip_range_vf`` the new values are first clipped to within it of the
    old ones (SB3 then takes the MSE of the clipped values only, not the max of both).
    ``clip_range``: eps where a schedule moves it (default: the config's).
    """
    log_ratio = log_prob - old_log_prob
    ratio = torch.exp(log_ratio)
    eps = config.clip_range if clip_range is None else clip_range
    clipped = torch.clamp(ratio, 1 - eps, 1 + eps)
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
        self._numpy_loss: Any = None  # engine="numpy": its views of the parameters, built once
        if config.engine == "numpy":
            from algos.ppo.numpy_engine import NumpyPPOLoss

            self._numpy_loss = NumpyPPOLoss(self)
        self.stats = EpisodeStats(config.n_envs)
        self.clip_range_now = config.clip_range
        """The clip range of the last update (its schedule's value there)."""

    # --- inference ------------------------------------------------------------------------------
    clips_actions: ClassVar[bool] = True

    def _deterministic_actor(self) -> nn.Module:
        return FirstOutput(self.policy)

    @torch.no_grad()
    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Actions for one (obs_dim,) or a batch (B, obs_dim) of observations, clipped to the
        env's Box as SB3's PPO clips them ([-1, 1] here)."""
        obs_t = torch.as_tensor(check_observations(obs, self.obs_dim), device=self.device)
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
        target = self.learning_target(total_timesteps)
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
        obs = self.reset_env()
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
        """n_epochs of clipped-surrogate updates over shuffled minibatches (SB3's ``train``),
        at the step size and clip range their schedules give after the rollout."""
        cfg, policy = self.config, self.policy
        self.schedule_learning_rate(self.optimizer)
        clip = scheduled(cfg.clip_range, cfg.clip_range_schedule, self.num_timesteps,
                         cfg.schedule_timesteps)  # fmt: skip
        self.clip_range_now = clip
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
                if self._numpy_loss is not None:  # the gradients written out, and written
                    terms = PPOLoss(*self._numpy_loss(batch, clip))
                else:
                    log_prob, entropy, value = policy.evaluate(obs, actions)
                    terms = ppo_loss(log_prob, old_log_prob, advantages, value, old_values,
                                     returns, entropy, cfg, clip)  # fmt: skip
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
                if self._numpy_loss is None:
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
            clip_fraction = ((all_ratios - 1).abs() > clip).float().mean()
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
