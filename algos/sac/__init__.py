"""SAC (:mod:`algos.sac.agent`), its config and spaces (:mod:`algos.sac.config`), SB3's and
SBX's SAC built from the same config (:mod:`algos.sac.sb3`), the gradients written out in NumPy
(:mod:`algos.sac.numpy_engine`), and seeds trained stacked in one network
(:mod:`algos.sac.stacked`).

``from algos.sac import X`` reads every public name of those modules."""

from __future__ import annotations

from algos.sac.agent import (
    SAC,
    Actor,
    Critics,
    Sample,
    actor_loss,
    critic_loss,
    sac_update,
    soft_target,
    temperature_loss,
)
from algos.sac.config import (
    BATCHED_SPACE,
    ENGINES,
    PRESETS,
    SEARCH_SPACE,
    SACConfig,
    fit_sampled,
    sac_config,
)
from algos.sac.sb3 import copy_sac_into_sb3, sac_arguments, sb3_sac, sbx_sac
from algos.sac.stacked import StackedSAC, stacking_refusal

__all__ = [
    "BATCHED_SPACE",
    "ENGINES",
    "PRESETS",
    "SAC",
    "SEARCH_SPACE",
    "Actor",
    "Critics",
    "SACConfig",
    "Sample",
    "StackedSAC",
    "actor_loss",
    "copy_sac_into_sb3",
    "critic_loss",
    "fit_sampled",
    "sac_arguments",
    "sac_config",
    "sac_update",
    "sb3_sac",
    "sbx_sac",
    "soft_target",
    "stacking_refusal",
    "temperature_loss",
]
