"""Stable-Baselines3's agents as peers: built, saved, loaded and trained as ``algos.train`` needs.

Each algorithm's file builds SB3's model of it from our config (``sb3_ppo``, ``sb3_sac``,
``sb3_td3``: every field both libraries have, SB3's names being ours, so an SB3 model and our
agent built from one config do the same work; ``algos.registry`` names the builder).
:func:`learn_sb3` trains such a model with the hooks ``algos.train`` needs (a metrics row per
rollout, or per 1,000 steps off-policy as ours logs, and a function called at each checkpoint);
the benchmark and the report use both. SB3 is an
optional dependency (``pip install stable-baselines3``, in the ``dev`` and ``bench`` extras).
"""

from __future__ import annotations

import importlib
import io
import math
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

import kin_panda
from algos.core.io import atomic_write_bytes
from algos.core.off_policy import LOG_INTERVAL

OFF_POLICY_METRICS_EVERY = LOG_INTERVAL
"""Env steps between two metrics rows of an off-policy SB3 run: our off-policy agents' default
``log_interval``."""


def _importable(module: str) -> bool:
    """Whether ``module`` imports (not only installed: a broken install counts as absent)."""
    try:
        importlib.import_module(module)
    except ImportError:
        return False
    return True


def sb3_available() -> bool:
    """Whether stable-baselines3 can be imported."""
    return _importable("stable_baselines3")


def require_sb3() -> None:
    """Raise ``ValueError`` with the install command when stable-baselines3 is absent."""
    if not sb3_available():
        raise ValueError(
            "stable-baselines3 is not installed: pip install stable-baselines3 "
            "(or pip install -e '.[bench]')"
        )


SB3_ACTIVATIONS = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU, "elu": torch.nn.ELU}


def sbx_available() -> bool:
    """Whether SBX (``sbx-rl``, SB3's JAX port) can be imported."""
    return _importable("sbx")


Pair = tuple[Any, Any, Callable]
"""(our parameter, SB3's parameter, our layout -> SB3's)."""


def mlp_pairs(weights: Sequence[Any], biases: Sequence[Any], member: int, named: dict[str, Any],
              prefix: str) -> list[Pair]:  # fmt: skip
    """Member ``member`` of a ``StackedMLP``'s layers against SB3's ``nn.Sequential`` of Linear
    and activation layers named ``prefix.0``, ``prefix.2``, ...: (n, in, out) weights as
    ``nn.Linear``'s (out, in), (n, 1, out) biases as (out,)."""
    pairs: list[Pair] = []
    for layer, (w, b) in enumerate(zip(weights, biases, strict=True)):
        name = f"{prefix}.{2 * layer}"
        pairs += [(w, named[f"{name}.weight"], lambda t, i=member: t[i].T),
                  (b, named[f"{name}.bias"], lambda t, i=member: t[i, 0])]  # fmt: skip
    return pairs


def critic_pairs(ours: Any, theirs: Any) -> list[Pair]:
    """Our twin critics (``algos.sac.TwinCritics``) against SB3's ``ContinuousCritic``."""
    named = dict(theirs.named_parameters())
    return [pair for i in range(2) for pair in mlp_pairs(ours.q.weights, ours.q.biases, i, named,
                                                         f"qf{i}")]  # fmt: skip


def copy_into_sb3(
    agent: Any,
    model: Any,
    groups: dict[str, list[Pair]],
    ours_optimisers: dict[str, Any],
    theirs_optimisers: dict[str, Any],
) -> None:
    """An off-policy agent's training state into SB3's model of the same config: per group,
    each (our parameter, SB3's parameter, our layout -> SB3's), with the Adam moments and step
    count of the group's optimiser where it has one; then the replay buffer and the step count.
    One env only (n_envs=1)."""
    import torch

    rb, buffer = model.replay_buffer, agent.buffer
    if rb.buffer_size != buffer.capacity or rb.n_envs != 1:
        raise ValueError(f"buffer sizes differ (or n_envs > 1): SB3 {rb.buffer_size} x "
                         f"{rb.n_envs} envs, ours {buffer.capacity}")  # fmt: skip
    with torch.no_grad():
        for group, pairs in groups.items():
            optimiser = ours_optimisers.get(group)
            moments = {}
            if optimiser is not None:  # our moments, as views shaped like each parameter
                flat = optimiser.flat
                means, squares = flat.views(optimiser.exp_avg), flat.views(optimiser.exp_avg_sq)
                moments = {
                    id(p): (m, v) for p, m, v in zip(flat.params, means, squares, strict=True)
                }
            for ours, theirs, layout in pairs:
                theirs.copy_(layout(ours.detach()).reshape(theirs.shape))
                if optimiser is None:
                    continue
                exp_avg, exp_avg_sq = moments[id(ours)]
                theirs_optimisers[group].state[theirs] = {  # in SB3's memory layout
                    "step": torch.tensor(float(optimiser.steps)),
                    "exp_avg": torch.empty_like(theirs).copy_(
                        layout(exp_avg).reshape(theirs.shape)
                    ),
                    "exp_avg_sq": torch.empty_like(theirs).copy_(
                        layout(exp_avg_sq).reshape(theirs.shape)
                    ),
                }
    part = buffer.split(buffer.rows[: buffer.size])
    size = buffer.size
    rb.observations[:size, 0] = part.obs.numpy()
    rb.actions[:size, 0] = part.actions.numpy()
    rb.rewards[:size, 0] = part.rewards.numpy()
    rb.next_observations[:size, 0] = part.next_obs.numpy()
    rb.dones[:size, 0] = part.terminated.numpy()  # ours stores true terminals only
    rb.timeouts[:size, 0] = 0.0
    rb.pos, rb.full = buffer.pos, buffer.size == buffer.capacity
    model.num_timesteps = agent.num_timesteps


BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
"""The arrays of SB3's ``ReplayBuffer`` (``optimize_memory_usage=False``) a resumed run needs."""


def buffer_path(path: Path) -> Path:
    """Where :func:`save_sb3` puts the replay buffer of the model saved at ``path``."""
    return path.with_name(f"{path.stem}.buffer.npz")


def save_sb3(model: Any, path: Path, include_buffer: bool = False) -> None:
    """``model.save`` to ``path`` (a .zip) atomically: a kill leaves the old file or none.

    ``include_buffer``: also the filled rows of an off-policy model's replay buffer, in
    :func:`buffer_path` (written first, and stamped with the model's step count, so a kill
    between the two files leaves a pair :func:`load_model` refuses to match). SB3's own
    ``save_replay_buffer`` pickles the whole preallocated buffer: 144 MB at 1,000,000 rows,
    however few are filled.
    """
    if include_buffer and getattr(model, "replay_buffer", None) is not None:
        rb = model.replay_buffer
        size = rb.buffer_size if rb.full else rb.pos
        arrays = {name: getattr(rb, name)[:size] for name in BUFFER_ARRAYS}
        handle = io.BytesIO()
        np.savez(handle, **arrays, pos=rb.pos, full=rb.full, num_timesteps=model.num_timesteps)
        atomic_write_bytes(buffer_path(path), handle.getvalue())
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".zip")
    os.close(handle)
    try:
        model.save(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_model(
    sb3_class: str,
    config: Any,
    path: Path,
    include_buffer: bool = False,
    env_id: str = kin_panda.ENV_ID,
) -> Any:
    """A model of SB3's class ``sb3_class`` ("SAC") saved by :func:`save_sb3`, in a fresh env
    built as its builder builds it (:func:`algos.registry.make_sb3`),
    ready to train on (``learn(..., reset_num_timesteps=False)``); ``include_buffer`` refills an
    off-policy model's replay buffer from :func:`buffer_path`.

    A file SB3 cannot read, or a buffer missing or from another step, raises ``ValueError``.
    """
    import stable_baselines3 as sb3
    from stable_baselines3.common.env_util import make_vec_env

    cls = getattr(sb3, sb3_class)
    env = make_vec_env(env_id, n_envs=config.n_envs, seed=config.seed)
    try:
        model = cls.load(path, env=env, device="cpu")
    except Exception as error:  # zipfile, pickle and torch raise many kinds for a bad file
        raise ValueError(f"{path}: not a readable SB3 model ({error})") from None
    if include_buffer and getattr(model, "replay_buffer", None) is not None:
        try:
            with np.load(buffer_path(path)) as saved:
                stored = {key: saved[key] for key in saved.files}
        except (OSError, ValueError) as error:
            raise ValueError(f"{buffer_path(path)}: no readable replay buffer ({error})") from None
        if int(stored["num_timesteps"]) != model.num_timesteps:
            raise ValueError(
                f"{buffer_path(path)} holds the buffer of step {int(stored['num_timesteps'])}, "
                f"the model is at step {model.num_timesteps}"
            )
        rb = model.replay_buffer
        for name in BUFFER_ARRAYS:
            getattr(rb, name)[: len(stored[name])] = stored[name]
        rb.pos, rb.full = int(stored["pos"]), bool(stored["full"])
    return model


def episode_metrics(model: Any) -> dict[str, float]:
    """SB3's rollout/ep_rew_mean and ep_len_mean (the last 100 episodes; NaN before one ends)."""
    infos = list(model.ep_info_buffer or [])
    if not infos:
        return {"ep_rew_mean": math.nan, "ep_len_mean": math.nan}
    return {
        "ep_rew_mean": float(np.mean([info["r"] for info in infos])),
        "ep_len_mean": float(np.mean([info["l"] for info in infos])),
    }


def learn_sb3(
    model: Any,
    total_timesteps: int,
    checkpoints: Sequence[int],
    on_checkpoint: Callable[[Any, int], None],
    on_metrics: Callable[[Any, dict[str, float]], None],
    on_point: Callable[[Any], None] | None = None,
) -> None:
    """Train ``model`` for ``total_timesteps`` more steps, calling ``on_metrics(model, row)``
    once per rollout (PPO) or per 1,000 steps (SAC) and ``on_checkpoint(model, c)`` where our
    agents checkpoint ``c`` in ``algos.train``: at the first of those points at or past ``c``,
    after its update. So both libraries' checkpoint at ``c`` is what ``learn(c)`` returns when
    ``c`` is on that grid (PPO at 20K with 2,048-step rollouts: 20,480 steps and 10 updates), and
    the same work either way when it is not. ``on_point(model)`` runs at every such point (after
    any checkpoint there), where a resume point can be saved. A model with steps already (one
    loaded by :func:`load_model`) goes on counting from them.
    """
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm

    pending = sorted(set(checkpoints))
    per_steps = OFF_POLICY_METRICS_EVERY if isinstance(model, OffPolicyAlgorithm) else None
    grid = per_steps or 1  # off-policy: our callback's steps; on-policy: every rollout

    class Hooks(BaseCallback):
        def _on_rollout_start(self) -> None:
            # Called before each rollout, so after the previous one's update (SAC: after the
            # gradient steps of the env step just taken).
            if self.num_timesteps % grid == 0:
                while pending and self.num_timesteps >= pending[0]:
                    on_checkpoint(self.model, pending.pop(0))
                if on_point is not None:
                    on_point(self.model)

        def _on_step(self) -> bool:
            if per_steps is not None and self.num_timesteps % per_steps == 0:
                on_metrics(self.model, episode_metrics(self.model))
            return True

        def _on_rollout_end(self) -> None:
            if per_steps is None:
                on_metrics(self.model, episode_metrics(self.model))

    if total_timesteps > 0:
        # A logger with no outputs: SB3's default makes an empty /tmp/SB3-<time>/ every learn
        # (issue 50); the metrics reach our folder through on_metrics.
        model.set_logger(Logger(folder=None, output_formats=[]))
        model.learn(total_timesteps, callback=Hooks(), reset_num_timesteps=model.num_timesteps == 0)
    for c in pending:  # the budget's end, after the last update
        on_checkpoint(model, c)
