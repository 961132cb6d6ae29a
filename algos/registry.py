"""The algorithms by name: their agent class, config dataclass and presets, in one table.

The training command, the tuner and the report look algorithms up here, so a new algorithm is
one entry, not one branch per command.
"""

from __future__ import annotations

import os
from typing import Any

from algos.agent import Agent
from algos.config import config_from_dict, load_config
from algos.ppo import PPO
from algos.ppo import PRESETS as PPO_PRESETS
from algos.sac import PRESETS as SAC_PRESETS
from algos.sac import SAC

ALGOS: dict[str, tuple[type[Agent], dict[str, dict[str, Any]]]] = {
    "ppo": (PPO, PPO_PRESETS),
    "sac": (SAC, SAC_PRESETS),
}


def agent_class(algo: str) -> type[Agent]:
    """``PPO`` or ``SAC`` from its name; a clear error for any other name."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; algorithms: {sorted(ALGOS)}")
    return ALGOS[algo][0]


def presets(algo: str) -> dict[str, dict[str, Any]]:
    agent_class(algo)
    return ALGOS[algo][1]


def resolve_config(
    algo: str, source: str | os.PathLike[str], overrides: dict[str, Any] | None = None
) -> Any:
    """The algorithm's config from a preset name or a file, with field ``overrides`` on top.

    Raises ``ValueError`` naming the preset, file, field or value at fault.
    """
    cls = agent_class(algo).config_class
    config = load_config(cls, source, presets(algo))
    return config_from_dict(cls, overrides, config) if overrides else config
