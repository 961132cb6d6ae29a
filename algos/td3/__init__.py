"""TD3 (:mod:`algos.td3.agent`), its config and space (:mod:`algos.td3.config`), and SB3's TD3 built
from the same config (:mod:`algos.td3.sb3`).

``from algos.td3 import X`` reads every public name of those modules."""

from __future__ import annotations

from algos.td3.agent import (
    TD3,
    Actor,
    actor_loss,
    clipped_double_q_target,
    critic_loss,
    smoothed_target_actions,
)
from algos.td3.config import PRESETS, SEARCH_SPACE, TD3Config, fit_sampled, td3_config
from algos.td3.sb3 import copy_td3_into_sb3, sb3_td3

__all__ = [
    "PRESETS",
    "SEARCH_SPACE",
    "TD3",
    "Actor",
    "TD3Config",
    "actor_loss",
    "clipped_double_q_target",
    "copy_td3_into_sb3",
    "critic_loss",
    "fit_sampled",
    "sb3_td3",
    "smoothed_target_actions",
    "td3_config",
]
