"""Gaussian policies as pure functions, the tanh-squashed Gaussian, and gSDE noise.

Written out instead of ``torch.distributions`` so each formula is visible, and because building
a distribution object per forward pass cost more than the small MLPs here.
"""

from __future__ import annotations

import math

import torch
from torch import nn

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
SQUASH_EPS = 1e-6
"""SB3's ``eps`` inside ``log(1 - tanh(u)^2 + eps)`` (:func:`squashed_gaussian_log_prob`)."""


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """log N(x; mean, diag(std^2)) summed over the last (action) axis: (..., A) -> (...)."""
    z = (x - mean) / std
    return (-0.5 * z * z - torch.log(std) - LOG_SQRT_2PI).sum(-1)


def gaussian_entropy(std: torch.Tensor) -> torch.Tensor:
    """Entropy of a diagonal Gaussian, summed over the last axis: (..., A) -> (...)."""
    return (0.5 + LOG_SQRT_2PI + torch.log(std)).sum(-1)


def squashed_gaussian_log_prob(
    pre_tanh: torch.Tensor, mean: torch.Tensor, std: torch.Tensor, eps: float = SQUASH_EPS
) -> torch.Tensor:
    """log p(a) of ``a = tanh(u)``, ``u ~ N(mean, std^2)``, at ``u = pre_tanh``: (..., A) -> (...).

    Change of variables: ``log p(a) = log N(u) - sum_i log(1 - tanh(u_i)^2)``; SB3 and the SAC
    paper (appendix C) add ``eps`` inside the log so that |a| -> 1 stays finite.
    """
    correction = torch.log(1.0 - torch.tanh(pre_tanh) ** 2 + eps).sum(-1)
    return gaussian_log_prob(pre_tanh, mean, std) - correction


class StateDependentNoise(nn.Module):
    """gSDE (Raffin et al., arXiv:2005.05719): exploration noise ``eps(s) = z(s) @ Theta``.

    ``z(s)`` is the actor's last hidden layer (latent_dim,), ``Theta ~ N(0, sigma^2)`` a
    (latent_dim, action_dim) matrix per env, resampled by the algorithm on SB3's schedule, and
    ``sigma = exp(log_std)`` a learned (latent_dim, action_dim) parameter (SB3's ``full_std``).
    The action's distribution given s is Gaussian with variance ``sum_i z_i^2 sigma_ij^2``;
    z is detached there, as in SB3 (``learn_features=False``). ``Theta = sigma * N(0, 1)`` is a
    reparametrised draw, as SB3's ``rsample``: SAC's actor loss reaches sigma through it.
    """

    def __init__(self, latent_dim: int, action_dim: int, log_std_init: float) -> None:
        super().__init__()
        self.log_std = nn.Parameter(torch.full((latent_dim, action_dim), float(log_std_init)))
        self.unit_draws = torch.zeros(1, latent_dim, action_dim)  # (n, latent, A) N(0, 1)

    def resample(self, n: int, generator: torch.Generator | None = None) -> None:
        """Draw ``n`` fresh matrices Theta (one per env), as SB3's ``reset_noise(n)``."""
        shape = (n, *self.log_std.shape)
        self.unit_draws = torch.randn(shape, generator=generator, dtype=self.log_std.dtype)

    def exploration(self) -> torch.Tensor:
        """(n, latent, A) the current matrices Theta (differentiable in log_std)."""
        return self.unit_draws * self.log_std.exp()

    def noise(self, latent: torch.Tensor) -> torch.Tensor:
        """(B, A) ``z(s) @ Theta`` with env b's own Theta (or one shared when there is one)."""
        latent, theta = latent.detach(), self.exploration()
        if theta.shape[0] == 1:
            return latent @ theta[0]
        return torch.bmm(latent.unsqueeze(1), theta).squeeze(1)

    def action_std(self, latent: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
        """(B, A) standard deviation ``sqrt(z^2 @ sigma^2 + eps)`` of the action given s."""
        variance = latent.detach() ** 2 @ self.log_std.exp() ** 2
        return torch.sqrt(variance + eps)


def diag_gaussian_log_prob(
    x: torch.Tensor, mean: torch.Tensor, log_std: torch.Tensor
) -> torch.Tensor:
    """:func:`gaussian_log_prob` from a log std (one per action, state-independent), in fewer
    ops: ``-0.5 * |(x - mean) / std|^2 - sum(log_std) - A log sqrt(2 pi)``."""
    z = (x - mean) * torch.exp(-log_std)
    return -0.5 * (z * z).sum(-1) - (log_std.sum() + x.shape[-1] * LOG_SQRT_2PI)


def diag_gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Entropy of a diagonal Gaussian from its (A,) log std: a scalar, the same for every state."""
    return log_std.sum() + log_std.shape[-1] * (0.5 + LOG_SQRT_2PI)


LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0
"""SB3's clamp of the actor's log std (without gSDE)."""
