"""An agent's deterministic policy out of Python: ONNX or TorchScript, observations in and
actions in the env's units out (:meth:`algos.core.agent.Agent.export`; docs: The agents,
"Export")."""

from __future__ import annotations

import copy
import io
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from algos.core.io import atomic_write_bytes
from algos.core.threads import held_threads


class FirstOutput(torch.nn.Module):
    """A module's first output (a policy that returns (mean, ...)), then ``squash`` if any."""

    def __init__(self, module: torch.nn.Module, squash: bool = False) -> None:
        super().__init__()
        self.module, self.squash = module, squash

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        out = self.module(obs)[0]
        return torch.tanh(out) if self.squash else out


class ExportedPolicy(torch.nn.Module):
    """An agent's deterministic policy as one module: (B, obs_dim) float32 observations in,
    (B, A) actions in the env's units out, mapped as the agent's ``predict`` maps them (clipped
    to the Box, PPO, as SB3's PPO clips; or rescaled from [-1, 1], SAC and TD3, as SB3's
    ``unscale_action``)."""

    def __init__(
        self, actor: torch.nn.Module, low: np.ndarray, high: np.ndarray, clip: bool
    ) -> None:
        super().__init__()
        self.actor, self.clip = actor, clip
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        action = self.actor(obs)
        if self.clip:
            return torch.minimum(torch.maximum(action, self.low), self.high)
        return self.low + 0.5 * (action + 1.0) * (self.high - self.low)


EXPORT_FORMATS = {".onnx": "ONNX", ".pt": "TorchScript", ".ts": "TorchScript"}
"""What :meth:`Agent.export` writes, by the file's suffix."""


def export_policy(agent: Any, path: str | os.PathLike[str]) -> Path:
    """:meth:`~algos.core.agent.Agent.export`: ``agent``'s deterministic policy written to
    ``path``."""
    path = Path(path)
    if path.suffix not in EXPORT_FORMATS:
        raise ValueError(f"{path}: export writes {', '.join(EXPORT_FORMATS)} files")
    actor = copy.deepcopy(agent._deterministic_actor()).cpu().eval().requires_grad_(False)
    policy = ExportedPolicy(actor, agent.action_low, agent.action_high, agent.clips_actions)
    example = torch.zeros(2, agent.obs_dim)
    buffer = io.BytesIO()
    with torch.no_grad(), held_threads(1):
        if path.suffix == ".onnx":
            batch = {"obs": {0: "batch"}, "action": {0: "batch"}}
            torch.onnx.export(policy, (example,), buffer, input_names=["obs"],
                              output_names=["action"], opset_version=18, dynamo=False,
                              dynamic_axes=batch)  # fmt: skip
        else:
            torch.jit.save(torch.jit.trace(policy, example), buffer)
    atomic_write_bytes(path, buffer.getvalue())
    return path
