"""What this machine can hold, checked from a config's fields before anything is allocated: a
device torch can reach, and the memory the config needs (issue 50 item 7: a huge batch, buffer
or network ended in an allocator's traceback; ten million sub-envs ran for minutes silently)."""

from __future__ import annotations

import contextlib
from itertools import pairwise
from pathlib import Path
from typing import Any

import torch

BYTES_PER_SUB_ENV = 4096
"""Memory of one sub-env of the batched reach env, rounded up (tracemalloc: about 2.8 KB at
20,000 sub-envs); other envs are counted the same, as a lower bound."""


def memory_needed(config: Any, obs_dim: int, action_dim: int) -> dict[str, int]:
    """Bytes a config will allocate, by the field that sizes each part (an estimate from the
    fields alone, before anything is allocated): the replay buffer (one float32 row of
    ``2 * obs + action + 2`` a transition), PPO's rollout, the networks (up to five of one
    shape, SAC's actor, twin critics and targets, each with its gradients and Adam's two
    moments), a minibatch's activations (forward and backward, twin critics, on s and s') and
    the env's sub-envs."""
    widths = [obs_dim + action_dim, *config.net_arch, 2 * action_dim]
    params = sum((a + 1) * b for a, b in pairwise(widths))
    rollout = getattr(config, "n_steps", 0) * config.n_envs * (obs_dim + action_dim + 6)
    return {
        "buffer_size": 4 * getattr(config, "buffer_size", 0) * (2 * obs_dim + action_dim + 2),
        "n_steps x n_envs": 4 * rollout,
        "net_arch": 4 * params * 5 * 4,
        "batch_size": 4 * config.batch_size * sum(widths) * 2 * 2 * 2,
        "n_envs": BYTES_PER_SUB_ENV * config.n_envs,
    }


def available_memory() -> int | None:
    """Bytes this machine can still allocate (``MemAvailable``; None where it cannot tell)."""
    with contextlib.suppress(OSError, ValueError, StopIteration):
        lines = Path("/proc/meminfo").read_text().splitlines()
        kib = next(line for line in lines if line.startswith("MemAvailable:")).split()[1]
        return int(kib) * 1024
    return None


def check_machine(config: Any, obs_dim: int = 13, action_dim: int = 7) -> None:
    """``ValueError`` naming the device or the size that this machine cannot hold, before
    anything is allocated: a device torch cannot reach (``device="cuda"`` on a CPU build), or a
    config whose :func:`memory_needed` is past the memory available (issue 50 item 7)."""
    try:
        device = torch.device(config.device)
    except RuntimeError as error:
        raise ValueError(f"device={config.device!r}: {error}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device={config.device!r}: this torch ({torch.__version__}) reaches no "
                         "CUDA device here; use device='cpu'")  # fmt: skip
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device={config.device!r}: the agents run on 'cpu' or 'cuda'")
    parts, free = memory_needed(config, obs_dim, action_dim), available_memory()
    if free is not None and sum(parts.values()) > free:
        field = max(parts, key=parts.__getitem__)
        raise ValueError(
            f"this config needs about {sum(parts.values()) / 2**30:,.1f} GiB, most of it for "
            f"{field} ({parts[field] / 2**30:,.1f} GiB), and this machine has "
            f"{free / 2**30:,.1f} GiB available: make {field} smaller"
        )
