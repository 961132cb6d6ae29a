"""The vector env an agent trains on, and its episode statistics.

Any env id, single env or vector env becomes a vector env with same-step autoreset (SB3's
``VecEnv`` semantics: the final observation of an episode is in ``infos``, and the next
observation is the reset one), which :class:`algos.core.agent.Agent` and its subclasses step.
"""

from __future__ import annotations

import collections
import importlib
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv, VectorEnv, VectorWrapper

import kin_panda

REACH = kin_panda.ENV_ID
"""The reach task's id: the env every command trains and evaluates on unless given ``--env``."""


def check_spaces(obs_space: gym.Space, act_space: gym.Space) -> tuple[int, int]:
    """(obs_dim, action_dim) of spaces the agents take: flat Box observations and a flat,
    bounded Box of actions whose range float32 holds; anything else is refused by name."""
    if not isinstance(obs_space, gym.spaces.Box) or len(obs_space.shape) != 1:
        raise ValueError(f"observations must be a flat Box, got {obs_space}")
    if not isinstance(act_space, gym.spaces.Box) or len(act_space.shape) != 1:
        raise ValueError(f"actions must be a flat Box, got {act_space}")
    if not (np.isfinite(act_space.low).all() and np.isfinite(act_space.high).all()):
        raise ValueError(f"actions must be a bounded Box (finite low and high), got {act_space}")
    with np.errstate(over="ignore"):
        span = act_space.high.astype(np.float32) - act_space.low.astype(np.float32)
    if not np.isfinite(span).all():
        raise ValueError(
            f"the action range of {act_space} (high - low) overflows float32, the agents' "
            "precision: rescale the env's actions (gymnasium.wrappers.RescaleAction)"
        )
    return obs_space.shape[0], act_space.shape[0]


def import_env_packages(packages: Sequence[str]) -> None:
    """Import each module that registers envs (``--env-package``, as rl-zoo3's
    ``--gym-packages``); one that cannot be imported is named."""
    for name in packages:
        try:
            importlib.import_module(name)
        except ImportError as error:
            raise ValueError(f"--env-package {name}: cannot be imported ({error})") from None


def check_env(env_id: str, packages: Sequence[str] = ()) -> None:
    """Refuse, in one line and before anything is written, an ``--env`` the agents cannot train
    on: an id Gymnasium has not registered (after importing ``packages``), an env that cannot be
    made, or spaces :func:`check_spaces` refuses (a Discrete action space, an unbounded Box)."""
    import_env_packages(packages)
    hint = "; --env-package MODULE imports a package that registers it first"
    try:
        gym.spec(env_id)
    except gym.error.Error as error:
        message = f"--env {env_id}: not a registered Gymnasium env ({error}){hint}"
        raise ValueError(message) from None
    if env_id == REACH:
        return
    try:
        env = gym.make(env_id)
    except Exception as error:  # an env's constructor may raise anything
        raise ValueError(f"--env {env_id}: gymnasium.make failed ({error})") from None
    try:
        check_spaces(env.observation_space, env.action_space)
    except ValueError as error:
        raise ValueError(f"--env {env_id}: {error}") from None
    finally:
        env.close()


def check_observations(obs: Any, obs_dim: int) -> np.ndarray:
    """``predict``'s input as float32: one observation (``obs_dim``,) or a batch (B,
    ``obs_dim``). Another shape, or a value that is NaN or infinite, is refused by name (a
    policy would turn it into NaN actions, or actions from garbage, without a word)."""
    array = np.asarray(obs, dtype=np.float32)
    if array.ndim not in (1, 2) or array.shape[-1] != obs_dim:
        raise ValueError(f"predict: observations of shape {array.shape}, where this agent takes "
                         f"({obs_dim},) or (B, {obs_dim})")  # fmt: skip
    finite = np.isfinite(array)
    if not finite.all():
        where = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(f"predict: observation value {array[where]} at index {where} is not "
                         "finite")  # fmt: skip
    return array


def make_vector_env(env: str | gym.Env | VectorEnv, n_envs: int) -> VectorEnv:
    """A vector env with same-step autoreset from an env id, a single env, or a vector env
    (one in another autoreset mode is wrapped in :class:`SameStepAutoreset`).

    An id with a native batched implementation (``KinPandaReach-v0``) gets it; other ids get a
    ``SyncVectorEnv``. Algorithms bootstrap truncated steps from ``infos["final_obs"]``.
    """
    if isinstance(env, str):
        spec = gym.spec(env)
        if spec.vector_entry_point is not None:
            return gym.make_vec(env, num_envs=n_envs, vectorization_mode="vector_entry_point")
        return gym.make_vec(
            env,
            num_envs=n_envs,
            vectorization_mode="sync",
            vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP},
        )
    if isinstance(env, VectorEnv):
        if env.num_envs != n_envs:
            raise ValueError(f"n_envs={n_envs} but the vector env has {env.num_envs} sub-envs")
        mode = env.metadata.get("autoreset_mode")
        if mode in (AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED):
            return SameStepAutoreset(env)
        if mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"the vector env's metadata['autoreset_mode'] is {mode!r}, not a Gymnasium "
                "AutoresetMode: pass the env id, or build it with gymnasium.make_vec"
            )
        return env
    if isinstance(env, gym.Env):
        if n_envs != 1:
            raise ValueError(f"n_envs={n_envs} needs an env id or a vector env, not one env")
        return SyncVectorEnv([lambda: env], autoreset_mode=AutoresetMode.SAME_STEP)
    raise TypeError(f"env must be an id, a gymnasium.Env or a VectorEnv, got {type(env)}")


class SameStepAutoreset(VectorWrapper):
    """A vector env that autoresets in ``NEXT_STEP`` mode (Gymnasium's default) or not at all
    (``DISABLED``), seen as ``SAME_STEP``: the sub-envs whose episode ends are reset in the same
    step, through ``reset(options={"reset_mask": ended})``, and their final observations are in
    ``infos["final_obs"]``. So the agents never step an env into a reset, and every step they
    store is a real transition (in ``NEXT_STEP`` mode the step after an end is a reset whose
    action is ignored). Gymnasium's vector envs and ours take ``reset_mask``; the episodes are
    the same as with ``SAME_STEP`` autoreset, which resets with no seed too."""

    def __init__(self, env: VectorEnv) -> None:
        super().__init__(env)
        self.metadata = {**env.metadata, "autoreset_mode": AutoresetMode.SAME_STEP}

    def step(self, actions: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        obs, rewards, terminated, truncated, infos = self.env.step(actions)
        ended = np.logical_or(terminated, truncated)
        if ended.any():
            final = np.array(obs, copy=True)  # the reset may write into the env's own buffer
            obs, _ = self.env.reset(options={"reset_mask": ended})
            infos = {**infos, "final_obs": final, "_final_obs": ended}
        return obs, rewards, terminated, truncated, infos


class EnvOutputError(ValueError):
    """The env returned NaN or inf: the env's fault, named where it enters training (the
    rollout, the replay buffer), not a divergence found later in a loss."""


def env_name(env: Any) -> str:
    """An env's id where it (or the first sub-env of a vector env) has a spec, else its class's
    name."""
    inner = getattr(env, "unwrapped", env)
    for candidate in (env, inner, *getattr(inner, "envs", ())[:1]):
        spec = getattr(candidate, "spec", None)
        if spec is not None:
            return spec.id
    return type(inner).__name__


def check_env_output(
    env: Any, step: int, steps_axis: int | None = None, **fields: np.ndarray
) -> None:
    """Raise :class:`EnvOutputError` naming the env, the env step and the field (``obs``,
    ``reward``) whose value is not finite; nothing when all are (one pass per field).
    ``steps_axis``: the fields are a rollout, (T, N, ...) from env step ``step`` on, N env steps
    a vector step, and the step named is the bad row's."""
    for name, value in fields.items():
        if not np.isfinite(value).all():
            where = tuple(int(i) for i in np.argwhere(~np.isfinite(value))[0])
            if steps_axis is not None and value.ndim >= 2:
                step += (where[0] + 1) * steps_axis
            raise EnvOutputError(
                f"the env {env_name(env)} returned a non-finite {name} ({value[where]} at index "
                f"{where}) by env step {step:,}: its output is checked as it enters training, "
                "so this is the env's, not a divergence"
            )


def final_observations(infos: dict[str, Any], mask: np.ndarray) -> np.ndarray:
    """(M, obs_dim) true final observations of the sub-envs in ``mask`` (SAME_STEP autoreset).

    The native env returns a dense (N, obs_dim) array; ``SyncVectorEnv`` an object array.
    """
    final = infos["final_obs"][mask]
    if final.dtype == object:
        final = np.stack(final)
    return final.astype(np.float32)


class EpisodeStats:
    """Running returns and lengths per sub-env; windows of the last ``window`` episodes.

    The window's means stand only once every sub-env has finished an episode. Before that they
    are nan: the episodes that have ended are the quick ones, successes, so their mean is a
    survivor's average (64 sub-envs after one 32-step rollout: 10 episodes, all successes, a
    mean return of -1.37 against -10.15 one rollout later). SB3's ``ep_rew_mean`` reports from
    the first episode on; with one env and 2,048-step rollouts, the paper's setting, the two
    agree from the first rollout.
    """

    def __init__(self, n_envs: int, window: int = 100) -> None:
        self.returns = np.zeros(n_envs)
        self.lengths = np.zeros(n_envs, dtype=np.int64)
        self.finished = np.zeros(n_envs, dtype=bool)  # has each sub-env ended an episode yet
        self.recent_returns: collections.deque[float] = collections.deque(maxlen=window)
        self.recent_lengths: collections.deque[int] = collections.deque(maxlen=window)
        self.recent_success: collections.deque[bool] = collections.deque(maxlen=window)
        self.episodes = 0

    def update(
        self, rewards: np.ndarray, terminated: np.ndarray, truncated: np.ndarray, infos: dict
    ) -> None:
        """Record one step of every sub-env ((N,) arrays; success from ``infos["is_success"]``)."""
        success = infos.get("is_success", terminated)
        self.update_rollout(rewards[None], terminated[None], truncated[None], success[None])

    def update_rollout(
        self,
        rewards: np.ndarray,
        terminated: np.ndarray,
        truncated: np.ndarray,
        success: np.ndarray,
    ) -> None:
        """Record T steps of every sub-env at once, from (T, N) arrays.

        Episodes are appended in the order they ended; an episode that started in an earlier
        call carries its return and length over.
        """
        T = rewards.shape[0]
        done = terminated | truncated
        cumulative = np.cumsum(rewards, axis=0, dtype=np.float64)  # (T, N)
        before = np.zeros(self.returns.shape)  # cumulative reward when the episode began
        began = np.full(self.lengths.shape, -1)  # step before the episode's first in this call
        for t, i in zip(*np.nonzero(done), strict=True):  # row-major: in time order
            self.recent_returns.append(float(self.returns[i] + cumulative[t, i] - before[i]))
            self.recent_lengths.append(int(self.lengths[i] + t - began[i]))
            self.recent_success.append(bool(success[t, i]))
            self.returns[i], self.lengths[i] = 0.0, 0
            before[i], began[i] = cumulative[t, i], t
            self.episodes += 1
        self.finished |= done.any(axis=0)
        self.returns += cumulative[-1] - before
        self.lengths += T - 1 - began

    def state_dict(self) -> dict[str, Any]:
        """The running episodes and the window, for an exact resume."""
        return {
            "returns": self.returns.tolist(),
            "lengths": self.lengths.tolist(),
            "finished": self.finished.tolist(),
            "recent_returns": list(self.recent_returns),
            "recent_lengths": list(self.recent_lengths),
            "recent_success": list(self.recent_success),
            "episodes": self.episodes,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if len(state["returns"]) != self.returns.shape[0]:
            raise ValueError(f"episode statistics of {len(state['returns'])} sub-envs")
        self.returns = np.array(state["returns"], dtype=float)
        self.lengths = np.array(state["lengths"], dtype=np.int64)
        self.finished = np.array(state["finished"], dtype=bool)
        for name in ("recent_returns", "recent_lengths", "recent_success"):
            window = getattr(self, name)
            window.clear()
            window.extend(state[name])
        self.episodes = int(state["episodes"])

    def summary(self) -> dict[str, float]:
        """SB3's rollout/ep_rew_mean, ep_len_mean and success_rate over the window (nan until
        every sub-env has finished an episode)."""

        def mean(values: collections.deque) -> float:
            return float(np.mean(values)) if values and self.finished.all() else float("nan")

        return {
            "episodes": float(self.episodes),
            "ep_rew_mean": mean(self.recent_returns),
            "ep_len_mean": mean(self.recent_lengths),
            "success_rate": mean(self.recent_success),
        }
