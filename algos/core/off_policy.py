"""What the off-policy agents share (SAC, TD3): SB3's ``OffPolicyAlgorithm`` loop, from scratch.

Act in the batched env (uniform random actions before ``learning_starts``), store every
transition in the replay buffer (a truncated step with its true final observation, so a time
limit is bootstrapped), and every ``train_freq`` steps of the vector env take
``gradient_steps`` updates (``-1``: as many as transitions collected). SB3's counting is kept:
``train_freq`` and ``gradient_steps`` count vector steps, so one vector step of N sub-envs is N
transitions. A subclass defines its networks, how it explores (:meth:`_explore`), its update
(:meth:`_train`) and what of it a checkpoint holds (:meth:`_learner_state`).
"""

from __future__ import annotations

import time
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import VectorEnv
from tqdm.auto import tqdm

from algos.core.agent import Agent, Callback, NonFiniteError, check_parameters_finite
from algos.core.buffers import ReplayBuffer
from algos.core.config import require
from algos.core.envs import EpisodeStats, check_env_output, check_observations, final_observations

LOG_INTERVAL = 1000
"""Env steps between two calls of ``learn``'s callback (and metrics rows), by default."""


class Window:
    """Speed over the env steps since the last metrics row: env steps per second of wall time,
    and gradient steps per second of the time spent in updates."""

    def __init__(self, timesteps: int) -> None:
        self.restart(timesteps, time.perf_counter())

    def restart(self, timesteps: int, now: float) -> None:
        self.start, self.timesteps, self.grads, self.grads_time = now, timesteps, 0, 0.0

    def trained(self, steps: int, seconds: float) -> None:
        self.grads += steps
        self.grads_time += seconds

    def steps_per_s(self, timesteps: int, now: float) -> float:
        return (timesteps - self.timesteps) / max(now - self.start, 1e-9)

    def gradient_steps_per_s(self) -> float:
        return self.grads / self.grads_time if self.grads_time > 0 else float("nan")


class OffPolicyAgent(Agent):
    """An agent that learns from a replay buffer: the env loop, the buffer and the metrics."""

    resume_options: ClassVar[dict[str, Any]] = {"include_buffer": True, "include_run_state": True}
    loss_names: ClassVar[tuple[str, ...]]
    """The metrics' names of the losses :meth:`_train` records (:meth:`record_losses`), in order."""

    def __init__(
        self,
        config: Any,
        env: str | gym.Env | VectorEnv | None = None,
        spaces: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(config, env, spaces)
        self.buffer = ReplayBuffer(config.buffer_size, self.obs_dim, self.action_dim)
        self.stats = EpisodeStats(config.n_envs)
        self.num_gradient_steps = 0
        self._rng = np.random.default_rng(self.seed)  # warm-up actions, rollout noise
        self._losses: list[torch.Tensor] = []  # per gradient step, since the last metrics
        self._window_steps = 0  # env steps since the last update (for gradient_steps=-1)

    # --- what a subclass defines ----------------------------------------------------------------
    def _policy(self, obs: torch.Tensor, deterministic: bool) -> torch.Tensor:
        """(B, A) actions in [-1, 1] for (B, obs_dim) observations."""
        raise NotImplementedError

    def _explore(self, obs: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]]):
        """(N, A) exploration actions in [-1, 1] after the warm-up, from the NumPy actor."""
        raise NotImplementedError

    def _actor_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The actor as NumPy views (they follow every optimiser step), for acting."""
        raise NotImplementedError

    def _train(self, gradient_steps: int) -> None:
        raise NotImplementedError

    def _checked_modules(self) -> tuple[torch.nn.Module, ...]:
        """The networks whose weights each metrics row checks are finite."""
        raise NotImplementedError

    def _learner_state(self) -> dict[str, Any]:
        """Networks, optimisers and the algorithm's own parameters, for a checkpoint."""
        raise NotImplementedError

    def _load_learner_state(self, state: dict[str, Any]) -> None:
        raise NotImplementedError

    def _extra_metrics(self) -> dict[str, float]:
        return {}

    def _random_warmup(self) -> bool:
        """Whether this env step takes uniform random actions (before ``learning_starts``)."""
        return self.num_timesteps < self.config.learning_starts

    def _start_learning(self) -> None:
        """Called at the start of every ``learn`` (SAC: refused for a member of a stack)."""

    def reset_exploration(self) -> None:
        """Called at the start of every ``learn``, and by a loop that drives this agent's steps
        (:class:`~algos.sac.stacked.StackedSAC`): exploration state drawn afresh (SAC's gSDE
        matrices); none by default."""

    @property
    def window_steps(self) -> int:
        """Vector steps collected since the last update (the window ``train_freq`` closes)."""
        return self._window_steps

    def record_losses(self, losses: torch.Tensor) -> None:
        """Keep one gradient step's losses (in :attr:`loss_names` order) for the next metrics
        row (:meth:`metrics_row`)."""
        self._losses.append(losses)

    # --- inference ------------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Actions for one (obs_dim,) or a batch (B, obs_dim) of observations: the policy's
        (-1, 1) mapped onto the env's Box (:meth:`to_env_actions`, as SB3 does)."""
        obs_t = torch.as_tensor(check_observations(obs, self.obs_dim), device=self.device)
        single = obs_t.ndim == 1
        obs_t = obs_t.unsqueeze(0) if single else obs_t
        action = self.to_env_actions(self._policy(obs_t, deterministic).cpu().numpy())
        return action[0] if single else action

    # --- training -------------------------------------------------------------------------------
    def learn(
        self,
        total_timesteps: int,
        callback: Callback | None = None,
        progress_bar: bool = False,
        log_interval: int = LOG_INTERVAL,
    ) -> OffPolicyAgent:
        """Train for at least ``total_timesteps`` more env steps.

        ``callback(agent, metrics)`` runs every ``log_interval`` env steps (and at the end) with
        the metrics of the steps since the last call; returning ``False`` stops.
        """
        require(log_interval >= 1, "log_interval", log_interval, ">= 1")
        self._start_learning()
        self.reset_exploration()
        target = self.learning_target(total_timesteps)
        obs = self.reset_env()
        layers = self._actor_layers()
        window = Window(self.num_timesteps)
        next_log = self.num_timesteps + log_interval
        bar = tqdm(total=total_timesteps, disable=not progress_bar, unit="step")
        with self.computing(), bar:
            while self.num_timesteps < target:
                obs = self.collect_step(obs, layers)
                bar.update(self.config.n_envs)
                steps = self.due_gradient_steps()
                if steps:
                    start = time.perf_counter()
                    self._train(steps)
                    window.trained(steps, time.perf_counter() - start)
                if self.num_timesteps >= next_log or self.num_timesteps >= target:
                    next_log = self.num_timesteps + log_interval
                    if callback is not None and callback(self, self.metrics_row(window)) is False:
                        break
        return self

    def collect_step(self, obs: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]]):
        """Act in every sub-env, store the transitions and count them; the new observations."""
        actions = self._act(obs, layers)  # in [-1, 1], as the buffer keeps them (SB3)
        new_obs, rewards, terminated, truncated, infos = self.env.step(self.to_env_actions(actions))
        ended = terminated | truncated
        step = self.num_timesteps + self.config.n_envs
        check_env_output(self.env, step, observation=new_obs, reward=rewards)
        next_obs = new_obs
        if ended.any():  # only the ended rows differ from new_obs: only they are checked again
            finals = final_observations(infos, ended)
            check_env_output(self.env, step, final_observation=finals)
            next_obs = new_obs.copy()
            next_obs[ended] = finals
        self.buffer.add(obs, actions, rewards, next_obs, terminated)
        self.stats.update(rewards, terminated, truncated, infos)
        self._obs = new_obs
        self.num_timesteps += self.config.n_envs
        self._window_steps += 1
        return new_obs

    def _act(self, obs: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        """(N, A) actions for the env: uniform during the warm-up, else :meth:`_explore`'s."""
        if self._random_warmup():
            actions = self._rng.uniform(-1.0, 1.0, (self.config.n_envs, self.action_dim))
            return actions.astype(np.float32)
        actions = self._explore(obs, layers)
        if not np.isfinite(actions).all():
            raise NonFiniteError("action", self.num_gradient_steps)
        return actions

    def due_gradient_steps(self) -> int:
        """The gradient steps due after this env step (0 if none), closing the collection
        window every ``train_freq`` env steps (updates start after ``learning_starts``)."""
        cfg = self.config
        if self._window_steps < cfg.train_freq:
            return 0
        collected = self._window_steps * cfg.n_envs
        self._window_steps = 0
        if self.num_timesteps <= cfg.learning_starts:
            return 0
        return cfg.gradient_steps if cfg.gradient_steps > 0 else collected

    def metrics_row(self, window: Window) -> dict[str, float]:
        """The metrics row of the steps since the last one (checks the weights are finite)."""
        for module in self._checked_modules():
            check_parameters_finite(module, self.num_gradient_steps)
        now = time.perf_counter()
        metrics = {
            "timesteps": float(self.num_timesteps),
            "gradient_steps": float(self.num_gradient_steps),
            **self.stats.summary(),
            **self._loss_summary(),
            **self._extra_metrics(),
            "steps_per_s": window.steps_per_s(self.num_timesteps, now),
            "gradient_steps_per_s": window.gradient_steps_per_s(),
            "wall_s": now - self._start_time,
        }
        window.restart(self.num_timesteps, now)
        return metrics

    def _loss_summary(self) -> dict[str, float]:
        """Each loss's mean over the gradient steps since the last row; a loss a step did not
        compute is NaN there and left out of its mean (TD3's delayed actor loss)."""
        if not self._losses:
            return dict.fromkeys(self.loss_names, float("nan"))
        mean = torch.stack(self._losses).nanmean(dim=0).tolist()
        self._losses.clear()
        return dict(zip(self.loss_names, mean, strict=True))

    def _check_losses(self, losses: torch.Tensor, names: tuple[str, ...]) -> None:
        """Raise :class:`NonFiniteError` naming the first of ``losses`` that is not finite."""
        if not bool(torch.isfinite(losses).all()):
            bad = names[int(torch.nonzero(~torch.isfinite(losses))[0, 0])]
            raise NonFiniteError(bad, self.num_gradient_steps)

    # --- files ----------------------------------------------------------------------------------
    def _state(self, include_buffer: bool = False) -> dict[str, Any]:
        state = {**self._learner_state(), "num_gradient_steps": self.num_gradient_steps}
        if include_buffer:
            state["buffer"] = self.buffer.state_dict()
        return state

    def _load_state(self, state: dict[str, Any]) -> None:
        self._load_learner_state(state)
        self.num_gradient_steps = int(state["num_gradient_steps"])
        if "buffer" in state:
            self.buffer.load_state_dict(state["buffer"])

    def _extra_run_state(self) -> dict[str, Any]:
        # The NumPy generator of warm-up actions and rollout noise, and the collection window.
        return {"rng": self._rng.bit_generator.state, "window_steps": self._window_steps}

    def _load_extra_run_state(self, state: dict[str, Any]) -> None:
        self._rng.bit_generator.state = state["rng"]
        self._window_steps = int(state["window_steps"])
