"""PPO (:mod:`algos.ppo.agent`), its config and spaces (:mod:`algos.ppo.config`), and SB3's PPO
built from the same config (:mod:`algos.ppo.sb3`).

``from algos.ppo import X`` reads every public name of those modules."""

from __future__ import annotations

from algos.ppo.agent import (
    PPO,
    ActorCritic,
    PPOLoss,
    approx_kl_divergence,
    normalize_advantages,
    normalize_per_minibatch,
    ppo_loss,
)
from algos.ppo.config import PRESETS, SEARCH_SPACE, PPOConfig, fit_sampled, ppo_config
from algos.ppo.sb3 import sb3_ppo

__all__ = [
    "PPO",
    "PRESETS",
    "SEARCH_SPACE",
    "ActorCritic",
    "PPOConfig",
    "PPOLoss",
    "approx_kl_divergence",
    "fit_sampled",
    "normalize_advantages",
    "normalize_per_minibatch",
    "ppo_config",
    "ppo_loss",
    "sb3_ppo",
]
