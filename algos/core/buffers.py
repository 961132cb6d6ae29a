"""The replay buffer: transitions as rows of one preallocated float32 matrix.

A row is ``[obs, action, reward, next_obs, terminated]`` (2 * obs_dim + action_dim + 2 floats,
140 bytes for KinPandaReach-v0: 140 MB at SB3's default buffer_size of 1,000,000, allocated
once and touched page by page as it fills). ``next_obs`` is the observation the transition
really reached: the true final observation where the episode ended (the vector env's
``infos["final_obs"]``), so a truncated transition bootstraps from it; ``terminated`` is 1 only
for true terminals, never for time limits (SB3's ``handle_timeout_termination``). A minibatch is
one gather of random rows; no Python loop runs per transition.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch


class Batch(NamedTuple):
    obs: torch.Tensor
    actions: torch.Tensor
    rewards: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor


class ReplayBuffer:
    """A ring buffer of ``capacity`` transitions, sampled uniformly with replacement (as SB3)."""

    def __init__(self, capacity: int, obs_dim: int, action_dim: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity={capacity}: must be >= 1")
        self.capacity, self.obs_dim, self.action_dim = capacity, obs_dim, action_dim
        self.width = 2 * obs_dim + action_dim + 2
        self.rows = torch.empty((capacity, self.width), dtype=torch.float32)
        self.pos = 0  # next row to write
        self.size = 0  # rows holding data

    @property
    def nbytes(self) -> int:
        """Bytes of the preallocated storage."""
        return self.rows.numel() * self.rows.element_size()

    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_obs: np.ndarray,
        terminated: np.ndarray,
    ) -> None:
        """Store one step of every sub-env: (N, obs_dim), (N, A), (N,), (N, obs_dim), (N,)."""
        block = np.concatenate(
            [obs, actions, rewards[:, None], next_obs, terminated[:, None]],
            axis=1,
            dtype=np.float32,
        )
        n = len(block)
        if n > self.capacity:  # only the newest fit
            block, n = block[-self.capacity :], self.capacity
        first = min(n, self.capacity - self.pos)
        self.rows[self.pos : self.pos + first] = torch.from_numpy(block[:first])
        if first < n:  # wrap around
            self.rows[: n - first] = torch.from_numpy(block[first:])
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch_size: int, generator: torch.Generator) -> Batch:
        """``batch_size`` rows drawn uniformly with replacement."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        index = torch.randint(0, self.size, (batch_size,), generator=generator)
        return self.split(self.rows[index])

    def split(self, rows: torch.Tensor) -> Batch:
        """Views of the columns of ``rows`` (..., width): (..., obs_dim), (..., A), (...), ..."""
        o, a = self.obs_dim, self.action_dim
        return Batch(
            rows[..., :o],
            rows[..., o : o + a],
            rows[..., o + a],
            rows[..., o + a + 1 : 2 * o + a + 1],
            rows[..., -1],
        )

    def state_dict(self) -> dict[str, torch.Tensor | int]:
        return {"rows": self.rows[: self.size].clone(), "pos": self.pos, "size": self.size}

    def load_state_dict(self, state: dict) -> None:
        rows = state["rows"]
        if rows.shape[1] != self.width or rows.shape[0] > self.capacity:
            raise RuntimeError(f"replay buffer of shape {tuple(rows.shape)} does not fit")
        self.rows[: len(rows)] = rows
        self.pos, self.size = int(state["pos"]), int(state["size"])
