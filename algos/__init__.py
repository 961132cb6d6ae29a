"""PPO, SAC and TD3 written from scratch in PyTorch, behaving as Stable-Baselines3's.

The front door: ``from algos import SAC, sac_config, evaluate``::

    from algos import SAC, evaluate, sac_config

    agent = SAC(sac_config("batched-64", seed=0), env="KinPandaReach-v0")
    agent.learn(20_000)
    print(evaluate(agent).success_rate)

The names load on first use (PEP 562), so ``python -m algos.compare`` or ``import algos.core.io``
does not import torch and every algorithm first. The layout (docs/layout.md): ``algos.core``
holds what every algorithm shares; ``algos.ppo``, ``algos.sac`` and ``algos.td3`` one algorithm
each; ``algos.registry`` the table of them; ``algos.peers`` Stable-Baselines3 and SBX;
``algos.runs`` the runner; ``algos.bench`` the benches.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "PPO": "algos.ppo",
    "PPOConfig": "algos.ppo",
    "ppo_config": "algos.ppo",
    "SAC": "algos.sac",
    "SACConfig": "algos.sac",
    "sac_config": "algos.sac",
    "StackedSAC": "algos.sac",
    "TD3": "algos.td3",
    "TD3Config": "algos.td3",
    "td3_config": "algos.td3",
    "Agent": "algos.core.agent",
    "evaluate": "algos.evaluate",
    "EvalResult": "algos.evaluate",
    "ALGOS": "algos.registry",
    "algorithm": "algos.registry",
    "agent_class": "algos.registry",
    "resolve_config": "algos.registry",
}
"""Each name of the front door and the module that defines it."""

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'algos' has no attribute {name!r}")
    value = getattr(importlib.import_module(_EXPORTS[name]), name)
    globals()[name] = value  # once loaded, an ordinary attribute
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})
