"""Time to threshold: how long each implementation trains before its agent is good enough.

``python -m algos.bench --algo threshold`` races implementations of one config (ours, SB3's and,
where installed, SBX's) in one process: each trains ``chunk`` env steps in turn, timed, then its
deterministic policy is scored on the paper's test over ``n_targets`` targets, untimed, until
success first reaches the threshold or the run has trained ``max_steps``. The figure is the
training time to that point (evaluation excluded) and its env steps, the median over seeds: the
speed a user feels, which counts both the cost of an env step and how many are needed.

Every contender is warmed up first on a throwaway model of its config (SBX compiles its update
there, so JIT compilation is not counted), and chunks are interleaved across contenders so that
machine noise falls on all of them.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from algos.evaluate import evaluate, evaluation_targets

WARMUP_SEED = 10_000
"""Seed of each contender's throwaway warm-up model (apart from any raced seed)."""


@dataclass(frozen=True)
class Contender:
    """One implementation of the config: ``build(seed)`` makes a fresh model."""

    name: str
    build: Callable[[int], Any]
    sb3_api: bool = False
    """An SB3-style model (SB3, SBX): ``learn(n, reset_num_timesteps=...)`` goes on counting."""
    warmup_steps: int = 0
    """Env steps its warm-up model trains (past learning_starts, so an update runs)."""


@dataclass
class Result:
    """One contender on one seed."""

    name: str
    seed: int
    steps: int | None = None
    """Env steps at the first evaluation at or above the threshold (None: not reached)."""
    seconds: float = 0.0
    """Training time to that evaluation (or to ``max_steps``), evaluation excluded."""
    success: list[float] = field(default_factory=list)
    """Success rate after each chunk."""
    trained: int = 0
    """Env steps trained in all."""


def train_more(model: Any, steps: int, sb3_api: bool) -> None:
    """``steps`` more env steps of training (an SB3 model counts on from its own steps)."""
    if sb3_api:
        model.learn(steps, reset_num_timesteps=model.num_timesteps == 0)
    else:
        model.learn(steps)


def warm_up(contenders: Sequence[Contender]) -> None:
    """Train each contender's throwaway model a little: imports, caches and JIT happen here."""
    for contender in contenders:
        if contender.warmup_steps > 0:
            model = contender.build(WARMUP_SEED)
            train_more(model, contender.warmup_steps, contender.sb3_api)


def race(
    contenders: Sequence[Contender],
    seeds: Sequence[int],
    threshold: float,
    chunk: int,
    max_steps: int,
    n_targets: int = 10_000,
    on_result: Callable[[Result], None] | None = None,
) -> list[Result]:
    """Every contender on every seed until success reaches ``threshold`` (a fraction) or
    ``max_steps`` env steps; chunks of ``chunk`` steps interleaved across contenders."""
    if not 0.0 < threshold <= 1.0:
        raise ValueError(f"threshold={threshold!r}: must be a fraction in (0, 1]")
    if chunk < 1 or max_steps < chunk:
        raise ValueError(f"chunk={chunk}, max_steps={max_steps}: need 1 <= chunk <= max_steps")
    goals = evaluation_targets(n_targets)
    warm_up(contenders)
    results: list[Result] = []
    for seed in seeds:
        models = {c.name: c.build(seed) for c in contenders}
        running = {c.name: Result(c.name, seed) for c in contenders}
        while running:
            for contender in contenders:
                result = running.get(contender.name)
                if result is None:
                    continue
                model = models[contender.name]
                start = time.perf_counter()
                train_more(model, chunk, contender.sb3_api)
                result.seconds += time.perf_counter() - start
                result.trained = int(model.num_timesteps)
                result.success.append(evaluate(model, goals=goals).success_rate)
                if result.success[-1] >= threshold:
                    result.steps = result.trained
                if result.steps is not None or result.trained >= max_steps:
                    del running[contender.name]
                    results.append(result)
                    if on_result is not None:
                        on_result(result)
    return results


@dataclass(frozen=True)
class Summary:
    """A contender's results over the seeds."""

    name: str
    reached: int
    """Seeds on which the threshold was reached."""
    seeds: int
    median_steps: float | None
    """Median env steps to the threshold over the seeds that reached it."""
    median_seconds: float | None
    seconds: tuple[float | None, ...]
    """Training seconds to the threshold per seed (None: not reached)."""


def summarise(results: Sequence[Result]) -> list[Summary]:
    """Per contender, in the order first seen: medians over the seeds that reached the
    threshold. A contender that missed on some seed has its median over the others, and the
    count says so; one that never reached it has no median."""
    names = list(dict.fromkeys(r.name for r in results))
    rows = []
    for name in names:
        mine = [r for r in results if r.name == name]
        hit = [r for r in mine if r.steps is not None]
        rows.append(
            Summary(
                name=name,
                reached=len(hit),
                seeds=len(mine),
                median_steps=statistics.median(r.steps for r in hit) if hit else None,  # type: ignore[misc]
                median_seconds=statistics.median(r.seconds for r in hit) if hit else None,
                seconds=tuple(r.seconds if r.steps is not None else None for r in mine),
            )
        )
    return rows


def table(rows: Sequence[Summary], threshold: float, max_steps: int) -> str:
    """The Markdown table of :func:`summarise`'s rows; ratios against the first row."""
    pct = f"{100 * threshold:g}%"
    lines = [
        f"| implementation | seeds reaching {pct} | env steps to {pct} (median) | "
        f"training s to {pct} (median) | per seed (s) | first row's speed-up |",
        "|---|---|---|---|---|---|",
    ]
    first = rows[0].median_seconds if rows else None
    for row in rows:
        per_seed = ", ".join("-" if s is None else f"{s:.1f}" for s in row.seconds)
        if row.median_seconds is None:
            steps, seconds, ratio = f"not by {max_steps:,}", "-", "-"
        else:
            steps, seconds = f"{row.median_steps:,.0f}", f"{row.median_seconds:.1f}"
            ratio = f"{row.median_seconds / first:.2f}x" if first else "-"
        lines.append(
            f"| {row.name} | {row.reached}/{row.seeds} | {steps} | {seconds} | {per_seed} "
            f"| {ratio} |"
        )
    return "\n".join(lines)
