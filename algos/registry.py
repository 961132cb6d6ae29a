"""The algorithms by name: their agent class, config dataclass and presets, in one table.

The training command, the tuner and the report look algorithms up here, so a new algorithm is
one entry, not one branch per command.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from algos import ppo, sac
from algos.agent import Agent
from algos.config import Param, config_from_dict, load_config


@dataclass(frozen=True)
class Algorithm:
    agent_class: type[Agent]
    presets: dict[str, dict[str, Any]]
    spaces: dict[str, tuple[Param, ...]]
    """Search spaces by name; ``"paper"`` is the paper's (tables 3 and 4)."""
    fit_sampled: Callable[[Any, dict[str, Any]], dict[str, Any]]
    """Maps a sampled point the config would reject onto a valid one (documented per algo)."""

    def space(self, name: str = "paper") -> tuple[Param, ...]:
        """The search space ``name``; a clear error naming the spaces for another name."""
        if name not in self.spaces:
            raise ValueError(f"unknown search space {name!r}; spaces: {sorted(self.spaces)}")
        return self.spaces[name]

    def searched_fields(self) -> list[str]:
        """Every field some space searches, the paper's first, each once."""
        names = [p.name for p in self.spaces["paper"]]
        return list(dict.fromkeys(names + [p.name for sp in self.spaces.values() for p in sp]))


ALGOS: dict[str, Algorithm] = {
    "ppo": Algorithm(ppo.PPO, ppo.PRESETS, {"paper": ppo.SEARCH_SPACE}, ppo.fit_sampled),
    "sac": Algorithm(
        sac.SAC,
        sac.PRESETS,
        {"paper": sac.SEARCH_SPACE, "batched": sac.BATCHED_SPACE},
        sac.fit_sampled,
    ),
}


def algorithm(algo: str) -> Algorithm:
    """The table entry of ``algo``; a clear error for an unknown name."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; algorithms: {sorted(ALGOS)}")
    return ALGOS[algo]


def agent_class(algo: str) -> type[Agent]:
    """``PPO`` or ``SAC`` from its name; a clear error for any other name."""
    return algorithm(algo).agent_class


def presets(algo: str) -> dict[str, dict[str, Any]]:
    return algorithm(algo).presets


def resolve_config(
    algo: str, source: str | os.PathLike[str], overrides: dict[str, Any] | None = None
) -> Any:
    """The algorithm's config from a preset name or a file, with field ``overrides`` on top.

    Raises ``ValueError`` naming the preset, file, field or value at fault.
    """
    cls = agent_class(algo).config_class
    config = load_config(cls, source, presets(algo), algo)
    return config_from_dict(cls, overrides, config) if overrides else config
