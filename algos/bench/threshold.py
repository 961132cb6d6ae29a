"""``python -m algos.bench --algo threshold``'s contenders: ours, SB3's and SBX's SAC on one
batched preset (and ours on ``engine="numpy"``, and in bf16 where the CPU has bf16 units), our
PPO against SB3's defaults, or a sweep of field overrides of a preset; raced by
:func:`algos.bench.race.race`."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import kin_panda
from algos.bench.race import Contender, race, summarise, table
from algos.core.provenance import native_bf16
from algos.parsing import parse_value, split_top_level
from algos.ppo.agent import PPO
from algos.ppo.config import ppo_config
from algos.ppo.sb3 import sb3_ppo
from algos.sac.agent import SAC
from algos.sac.config import sac_config
from algos.sac.sb3 import sb3_sac, sbx_sac

SAC_THRESHOLD, PPO_THRESHOLD = 0.88, 0.90
"""Success on 10,000 test targets that ``--algo threshold`` times SAC and PPO to."""


BF16 = "bfloat16"
"""``compute_dtype`` of the bf16 rows."""


def variant_contender(
    agent_class: type, config_of: Callable[..., Any], preset: str, overrides: dict[str, Any]
) -> Contender:
    """Ours on ``preset`` with field ``overrides``, named by them; warmed up one rollout (PPO)
    or past ``learning_starts`` (SAC: updates run)."""
    config = config_of(preset, **overrides)
    if hasattr(config, "learning_starts"):
        warmup = config.learning_starts + 4 * config.n_envs
    else:
        warmup = config.n_steps * config.n_envs
    name = ", ".join([f"ours, {preset}"] + [f"{k}={v}" for k, v in overrides.items()])
    return Contender(
        name,
        lambda s: agent_class(config_of(preset, **overrides, seed=s), env=kin_panda.ENV_ID),
        warmup_steps=warmup,
    )


def sac_contenders(
    preset: str, with_sb3: bool, with_sbx: bool, variants: Sequence[dict[str, Any]] = ()
) -> list[Contender]:
    """Ours, SB3's and SBX's SAC on the preset ``preset`` (SB3's semantics on a vector env);
    with ``variants`` (field overrides of the preset), ours on the preset and on each instead:
    the sweep the batched presets were picked from."""
    contenders = [variant_contender(SAC, sac_config, preset, dict(v)) for v in [{}, *variants]]
    if variants:
        return contenders
    # The opt-in modes: the gradients written out in NumPy, and bf16 products where this CPU
    # has the units.
    contenders.append(variant_contender(SAC, sac_config, preset, {"engine": "numpy"}))
    if native_bf16():
        contenders.append(variant_contender(SAC, sac_config, preset, {"compute_dtype": BF16}))
    warmup = contenders[0].warmup_steps
    peers = {"SB3": (with_sb3, sb3_sac), "SBX": (with_sbx, sbx_sac)}
    for name, (wanted, build) in peers.items():
        if wanted:
            contenders.append(
                Contender(
                    f"{name}, {preset}",
                    lambda s, build=build: build(sac_config(preset, seed=s)),
                    True,
                    warmup,
                )
            )
    return contenders


def parse_variant(text: str, algo: str = "sac", preset: str = "sb3") -> dict[str, Any]:
    """``"n_envs=16,gradient_steps=1"`` -> field overrides, checked on top of ``preset``."""
    overrides = {}
    for item in split_top_level(text):
        field, equals, value = item.partition("=")
        if not equals or not field.strip():
            raise ValueError(f"--{algo}-variants {text!r}: expected field=value[,field=value...]")
        overrides[field.strip()] = parse_value(value)
    (sac_config if algo == "sac" else ppo_config)(preset, **overrides)  # a bad one: named now
    return overrides


def ppo_contenders(
    preset: str, with_sb3: bool, variants: Sequence[dict[str, Any]] = ()
) -> list[Contender]:
    """Our PPO on ``preset`` and SB3's PPO on SB3's defaults (its own n_envs=1 rollouts); with
    ``variants`` (field overrides of the preset), ours on the preset and on each instead."""
    contenders = [variant_contender(PPO, ppo_config, preset, dict(v)) for v in [{}, *variants]]
    if with_sb3 and not variants:
        sb3_defaults = ppo_config("sb3")
        contenders.append(
            Contender(
                "SB3, its defaults (sb3)",
                lambda s: sb3_ppo(ppo_config("sb3", seed=s)),
                True,
                sb3_defaults.n_steps * sb3_defaults.n_envs,
            )
        )
    return contenders


def threshold_tables(
    seeds: list[int], sac_preset: str, ppo_preset: str, with_sb3: bool, with_sbx: bool,
    chunk: int = 2048, sac_max: int = 60_000, ppo_max: int = 200_000, n_targets: int = 10_000,
    variants: Sequence[dict[str, Any]] = (), ppo_variants: Sequence[dict[str, Any]] = (),
) -> list[str]:  # fmt: skip
    """The two Markdown tables of ``--algo threshold``: SAC to 88%, PPO to 90% (with SAC
    ``variants`` or ``ppo_variants``, that algorithm's sweep alone)."""

    def progress(result: Any) -> None:
        reached = "not reached" if result.steps is None else f"{result.steps:,} steps"
        print(f"  {result.name}, seed {result.seed}: {reached}, {result.seconds:.1f} s", flush=True)

    out = []
    races = []
    if variants or not ppo_variants:
        races.append(("SAC", sac_contenders(sac_preset, with_sb3, with_sbx, variants),
                      SAC_THRESHOLD, sac_max))  # fmt: skip
    if ppo_variants or not variants:
        races.append(("PPO", ppo_contenders(ppo_preset, with_sb3, ppo_variants), PPO_THRESHOLD,
                      ppo_max))  # fmt: skip
    for title, contenders, threshold, most in races:
        results = race(contenders, seeds, threshold, chunk, most, n_targets, on_result=progress)
        out.append(f"{title}, seeds {seeds}, chunks of {chunk:,} env steps, at most {most:,}\n"
                   + table(summarise(results), threshold, most))  # fmt: skip
        print(out[-1] + "\n", flush=True)
    return out
