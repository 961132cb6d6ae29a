"""What every agent shares: the interface, the non-finite guard, subnormals, files (the env
plumbing and episode statistics are :mod:`algos.core.envs`).

An agent is built as ``Agent(config, env=...)`` and exposes ``learn``, ``predict``, ``save`` and
``load``; PPO and SAC differ only in their config, networks and update.
"""

from __future__ import annotations

import contextlib
import io
import os
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, ExitStack
from pathlib import Path
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import VectorEnv

import kin_panda  # noqa: F401  (registers KinPandaReach-v0)
from algos.core.config import config_from_dict, config_to_dict
from algos.core.envs import EpisodeStats, check_spaces, make_vector_env
from algos.core.export import export_policy
from algos.core.io import atomic_write_bytes
from algos.core.machine import check_machine
from algos.core.provenance import numerics
from algos.core.schedules import scheduled
from algos.core.threads import DEFAULT_THREADS, check_threads, held_threads

FILE_FORMAT = "kin-panda-agent"
FILE_VERSION = 1

Callback = Callable[["Agent", dict[str, float]], bool | None]
"""Called after every rollout/update with the metrics; returning ``False`` stops training."""


class NonFiniteError(RuntimeError):
    """Training produced NaN or inf (in a loss, a gradient or a parameter): the run diverged."""

    def __init__(self, what: str, update: int) -> None:
        super().__init__(f"non-finite {what} at update {update}: training diverged")
        self.what = what
        self.update = update


class AgentFileError(ValueError):
    """A file that is not a readable kin-panda checkpoint of the expected algorithm."""


def check_finite(what: str, tensor: torch.Tensor, update: int) -> None:
    """Raise :class:`NonFiniteError` naming ``what`` unless every element is finite."""
    if not bool(torch.isfinite(tensor).all()):
        raise NonFiniteError(what, update)


def check_parameters_finite(module: torch.nn.Module, update: int) -> None:
    """One fused check over all parameters; names the first bad one only when there is one."""
    params = [p.detach() for p in module.parameters()]
    total = torch.stack([p.sum() for p in params]).sum()
    if not bool(torch.isfinite(total)):
        for name, param in module.named_parameters():
            check_finite(f"parameter {name}", param.detach(), update)


SUBNORMAL = 1e-39
"""A float32 below the smallest normal one (1.18e-38): zero when subnormals are flushed."""


def flushing_denormals() -> bool:
    """Whether this thread's CPU now treats subnormal floats as zero."""
    return float(torch.tensor([SUBNORMAL], dtype=torch.float32).mul(1.0)) == 0.0


@contextlib.contextmanager
def denormals_as_zero(enabled: bool = True) -> Iterator[None]:
    """Subnormal floats read and written as zero inside the block (the CPU's flush-to-zero and
    denormals-are-zero modes, ``torch.set_flush_denormal``), then this thread's previous mode.

    Why training needs it: Adam's first moment of a weight whose gradient is exactly zero (a
    dead ReLU unit) shrinks by beta1 every step into the subnormal range and stays there, as
    0.9 times the smallest subnormal rounds back to itself; after 20,000 steps of the paper's
    best SAC 55% of the critics' Adam moments were subnormal, and an x86 CPU handles every
    subnormal operand in microcode. Flushing makes a gradient step from that state faster
    (``python -m algos.bench --algo sac --subnormal-checkpoint``, ``docs/performance.md``). Values
    below 1.18e-38 become 0, nothing else changes: an Adam step they would take is
    ``lr * 1e-38 / eps``, far below a float32 weight's resolution.

    The mode is per thread (PyTorch sets the CPU flag of the calling thread): with more than one
    torch thread the intra-op worker threads keep their own (the fused Adam step, for one,
    splits its buffers across them), so ``algos.train``'s one thread per process gets the whole
    effect. On a CPU without the modes this does nothing.
    """
    before = flushing_denormals()
    changed = enabled != before and torch.set_flush_denormal(enabled)
    try:
        yield
    finally:
        if changed:
            torch.set_flush_denormal(before)


class Agent:
    """Base of the agents: config, env, generator, save / load. Subclasses define the rest."""

    algo: ClassVar[str]
    config_class: ClassVar[type]
    resume_options: ClassVar[dict[str, Any]] = {"include_run_state": True}
    """The :meth:`save` options of a checkpoint that training continues from: the run's state
    (the env mid-episode, the last observation, the episode statistics; SAC adds its replay
    buffer and its NumPy generator), so the continued run is the uninterrupted one, bit for
    bit."""
    flush_denormals: bool = True
    """``learn`` runs under :func:`denormals_as_zero`; set ``agent.flush_denormals = False`` to
    train with subnormal arithmetic, as PyTorch (and SB3) do by default."""

    threads: int = DEFAULT_THREADS
    """Threads everything the agent computes runs on: torch's and NumPy's BLAS, held there by
    ``learn`` and :func:`algos.evaluate.evaluate` (:func:`algos.core.threads.held_threads`), so the
    same seed gives the same numbers whatever ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS`` or
    the core count; a checkpoint keeps it. ``agent.threads = 2`` to train on two."""
    saved_numerics: dict[str, Any] | None = None
    """:func:`numerics` as the loaded checkpoint recorded it (None: built, not loaded, or a file
    from before it was recorded)."""

    stats: EpisodeStats
    """The training episodes' running statistics (each algorithm makes its own)."""
    run_state_restored: bool = False
    """Whether :meth:`load` restored the run's state (the env mid-episode, every generator), so
    training goes on exactly as the saved run would have."""

    def __init__(
        self,
        config: Any,
        env: str | gym.Env | VectorEnv | None,
        spaces: dict[str, Any] | None = None,
    ) -> None:
        shapes = (spaces["obs_dim"], spaces["action_dim"]) if spaces else (13, 7)
        check_machine(config, *map(int, shapes))  # before the env's sub-envs are made
        self.config = config
        self.device = torch.device(config.device)
        random_seed = int(np.random.SeedSequence().entropy % 2**31)
        self.seed = config.seed if config.seed is not None else random_seed
        torch.manual_seed(self.seed)  # network initialisation
        self.generator = torch.Generator().manual_seed(self.seed)  # sampling, minibatches
        self.num_timesteps = 0
        self.num_updates = 0
        self.env: VectorEnv | None = None
        if env is not None:
            self.env = make_vector_env(env, config.n_envs)
        # Without an env (a checkpoint loaded to predict) the spaces are the file's (``spaces``),
        # else KinPandaReach-v0's.
        if self.env is not None:
            self.obs_dim, self.action_dim = self._dims(self.env)
            check_machine(config, self.obs_dim, self.action_dim)
            box = self.env.single_action_space
            low, high = box.low.astype(np.float32), box.high.astype(np.float32)
        elif spaces is not None:
            self.obs_dim, self.action_dim = int(spaces["obs_dim"]), int(spaces["action_dim"])
            low = np.asarray(spaces["action_low"], dtype=np.float32)
            high = np.asarray(spaces["action_high"], dtype=np.float32)
        else:
            self.obs_dim, self.action_dim = 13, 7
            low, high = -np.ones(7, np.float32), np.ones(7, np.float32)
        self.action_low, self.action_high = low, high
        self.unit_actions = bool(np.all(low == -1.0) and np.all(high == 1.0))
        """Actions in [-1, 1] already (KinPandaReach-v0): no rescaling anywhere."""
        self._obs: np.ndarray | None = None
        self._start_time = time.perf_counter()

    # --- spaces -------------------------------------------------------------------------------
    @staticmethod
    def _dims(env: VectorEnv) -> tuple[int, int]:
        return check_spaces(env.single_observation_space, env.single_action_space)

    def to_env_actions(self, actions: np.ndarray) -> np.ndarray:
        """Actions in [-1, 1] mapped onto the env's Box, as SB3's ``unscale_action`` maps a
        squashed policy's (``low + (a + 1) / 2 * (high - low)``); unchanged for [-1, 1]."""
        if self.unit_actions:
            return actions
        span = self.action_high - self.action_low
        return (self.action_low + 0.5 * (actions + 1.0) * span).astype(np.float32)

    def spaces_record(self) -> dict[str, Any]:
        """The spaces a checkpoint records, so an agent loaded without an env predicts in them."""
        return {"obs_dim": self.obs_dim, "action_dim": self.action_dim,
                "action_low": self.action_low.tolist(),
                "action_high": self.action_high.tolist()}  # fmt: skip

    def schedule_learning_rate(self, *optimizers: Any) -> None:
        """Set each optimiser's step size to ``learning_rate`` as its schedule has it after this
        agent's env steps, at the start of an update, as SB3's ``_update_learning_rate`` does
        (:mod:`algos.core.schedules`); nothing for a constant one, whose step size the
        optimisers already hold."""
        cfg = self.config
        if cfg.learning_rate_schedule == "constant":
            return
        lr = scheduled(cfg.learning_rate, cfg.learning_rate_schedule, self.num_timesteps,
                       cfg.schedule_timesteps)  # fmt: skip
        for optimizer in optimizers:
            optimizer.lr = lr

    def reset_env(self) -> np.ndarray:
        """The observations training goes on from: the first reset (seeded), or the last learn's."""
        assert self.env is not None
        if self._obs is None:
            self._obs, _ = self.env.reset(seed=self.seed)
            self.env.action_space.seed(self.seed)
        return self._obs

    def learning_target(self, total_timesteps: int) -> int:
        """The step count ``learn`` trains up to; checks there is an env to train in."""
        if self.env is None:
            name = type(self).__name__
            raise ValueError(f"this agent has no env: pass env= to {name}(...) or {name}.load(...)")
        if total_timesteps < 1:
            raise ValueError(f"total_timesteps={total_timesteps!r}: must be >= 1")
        return self.num_timesteps + total_timesteps

    def computing(self) -> AbstractContextManager:
        """What ``learn`` holds for its whole length: subnormals flushed (:attr:`flush_denormals`)
        and the threads held at :attr:`threads`."""
        stack = ExitStack()
        stack.enter_context(held_threads(check_threads(self.threads, "agent.threads")))
        stack.enter_context(denormals_as_zero(self.flush_denormals))
        return stack

    # --- what every agent implements ------------------------------------------------------------
    def learn(
        self, total_timesteps: int, callback: Callback | None = None, progress_bar: bool = False
    ) -> Agent:
        """Train for at least ``total_timesteps`` more env steps, calling ``callback``."""
        raise NotImplementedError

    def predict(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Actions in [-1, 1] for one observation or a batch of them."""
        raise NotImplementedError

    # --- export ---------------------------------------------------------------------------------
    clips_actions: ClassVar[bool] = False
    """Whether ``predict`` clips the policy's actions to the env's Box (PPO, as SB3's PPO) rather
    than rescaling them from [-1, 1] (SAC, TD3)."""

    def _deterministic_actor(self) -> torch.nn.Module:
        """Observations (B, obs_dim) -> the deterministic action before it is mapped onto the
        env's Box (what ``predict(obs, deterministic=True)`` computes first)."""
        raise NotImplementedError

    def export(self, path: str | os.PathLike[str]) -> Path:
        """Write the deterministic policy, observations in and actions in the env's units out, to
        ``path``: ONNX for ``.onnx`` (opset 18, a dynamic batch axis; needs ``pip install -e
        ".[export]"``), TorchScript for ``.pt`` or ``.ts`` (``torch.jit.load``). It runs
        without this package; docs: The agents, "Export"."""
        return export_policy(self, path)

    # --- files --------------------------------------------------------------------------------
    def _state(self, **options: Any) -> dict[str, Any]:
        raise NotImplementedError

    def _load_state(self, state: dict[str, Any]) -> None:
        raise NotImplementedError

    def save(self, path: str | os.PathLike[str], **options: Any) -> None:
        """Config, weights, optimiser state and counters in one file, written atomically.

        ``include_run_state=True`` adds what else training's future depends on
        (:meth:`_run_state`); the other ``options`` go to the algorithm (SAC:
        ``include_buffer=True`` adds the replay buffer).
        """
        run_state = self._run_state() if options.pop("include_run_state", False) else None
        payload = {
            "format": FILE_FORMAT,
            "version": FILE_VERSION,
            "algo": self.algo,
            "config": config_to_dict(self.config),
            "num_timesteps": self.num_timesteps,
            "num_updates": self.num_updates,
            "seed": self.seed,
            "generator": self.generator.get_state(),
            "state": self._state(**options),
            "run_state": run_state,
            "spaces": self.spaces_record(),
            "numerics": numerics(self.threads),
        }
        buffer = io.BytesIO()
        torch.save(payload, buffer)
        atomic_write_bytes(path, buffer.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike[str], env: str | gym.Env | VectorEnv | None = None):
        """An agent from :meth:`save`'s file; ``env`` to continue training (else predict only).

        A missing, truncated, foreign or other-algorithm file raises :class:`AgentFileError`.
        """
        path = Path(path)
        if not path.is_file():
            raise AgentFileError(f"{path}: no such checkpoint file")
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as error:  # torch raises many kinds for a bad file
            reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error)
            message = f"{path}: not a readable kin-panda checkpoint ({reason})"
            raise AgentFileError(message) from None
        if not isinstance(payload, dict) or payload.get("format") != FILE_FORMAT:
            raise AgentFileError(f"{path}: not a kin-panda checkpoint")
        if payload.get("algo") != cls.algo:
            raise AgentFileError(f"{path}: a {payload.get('algo')} checkpoint, not {cls.algo}")
        if payload.get("version") != FILE_VERSION:
            raise AgentFileError(f"{path}: checkpoint version {payload.get('version')} unknown")
        config = config_from_dict(cls.config_class, payload["config"])
        agent = cls(config, env=env, spaces=payload.get("spaces"))
        agent.num_timesteps = int(payload["num_timesteps"])
        agent.num_updates = int(payload["num_updates"])
        agent.seed = int(payload["seed"])
        agent.generator.set_state(payload["generator"])
        agent.saved_numerics = payload.get("numerics")
        if agent.saved_numerics is not None:
            agent.threads = int(agent.saved_numerics["threads"])
        try:
            agent._load_state(payload["state"])
        except (KeyError, RuntimeError) as error:
            raise AgentFileError(f"{path}: weights do not fit the config ({error})") from None
        if payload.get("run_state") is not None and agent.env is not None:
            try:
                agent.run_state_restored = agent._load_run_state(payload["run_state"])
            except (KeyError, ValueError) as error:
                raise AgentFileError(f"{path}: its run state does not fit ({error})") from None
        return agent

    # --- the run's state, for an exact resume --------------------------------------------------
    def _run_state(self) -> dict[str, Any] | None:
        """What training's future depends on besides weights, optimisers, counters and the
        torch generator: the env's state mid-episode (each sub-env's joints, goal, step count
        and goal stream), the last observation and the episode statistics, plus the
        algorithm's own (:meth:`_extra_run_state`). None before the first step, or for an env
        that cannot report its state (an env other than ``KinPandaReach-v0``'s batched one: a
        run in it resumes with its episodes restarted)."""
        env = None if self.env is None else self.env.unwrapped
        if self._obs is None or not hasattr(env, "get_state"):
            return None
        return {
            "env": _as_tensors(env.get_state()),
            "obs": torch.from_numpy(self._obs.copy()),
            "stats": self.stats.state_dict(),
            **self._extra_run_state(),
        }

    def _load_run_state(self, state: dict[str, Any]) -> bool:
        """Restore :meth:`_run_state`'s record; False where the env cannot take it."""
        assert self.env is not None
        env = self.env.unwrapped
        if not hasattr(env, "set_state"):
            return False  # saved from the batched env, loaded into another: episodes restart
        env.set_state(_as_arrays(state["env"]))
        self._obs = state["obs"].numpy().copy()
        self.stats.load_state_dict(state["stats"])
        self._load_extra_run_state(state)
        return True

    def _extra_run_state(self) -> dict[str, Any]:
        return {}

    def _load_extra_run_state(self, state: dict[str, Any]) -> None:
        pass

    # --- metrics ------------------------------------------------------------------------------
    def _timing(self, steps_this_update: int, update_start: float) -> dict[str, float]:
        now = time.perf_counter()
        return {
            "steps_per_s": steps_this_update / max(now - update_start, 1e-9),
            "wall_s": now - self._start_time,
        }


def _as_tensors(data: Any) -> Any:
    """NumPy arrays in nested dicts and lists as tensors (``torch.load(weights_only=True)``
    reads tensors, not arrays)."""
    if isinstance(data, np.ndarray):
        return torch.from_numpy(data.copy())
    if isinstance(data, dict):
        return {k: _as_tensors(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_as_tensors(v) for v in data]
    return data


def _as_arrays(data: Any) -> Any:
    """:func:`_as_tensors` undone."""
    if isinstance(data, torch.Tensor):
        return data.numpy().copy()
    if isinstance(data, dict):
        return {k: _as_arrays(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_as_arrays(v) for v in data]
    return data
