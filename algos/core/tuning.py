"""Search spaces as data: the :class:`Param` fields an Optuna trial samples, checked against a
config, and the off-policy spaces' cap on replayed transitions.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, TypeVar

from algos.core.config import config_from_dict, require

C = TypeVar("C")


@dataclasses.dataclass(frozen=True)
class Param:
    """One searchable config field: a float or integer range, or a set of choices.

    Each algorithm declares its search space as a tuple of these beside its config; the tuner
    asks an Optuna trial for each (``suggest``), so the space lives in one place, not in the
    objective. ``log=True`` samples uniformly in log space (ranges that span decades).
    """

    name: str
    low: float | None = None
    high: float | None = None
    log: bool = False
    integer: bool = False
    choices: tuple[Any, ...] = ()

    def __post_init__(self) -> None:
        if self.choices:
            require(self.low is None and self.high is None, self.name, self.choices,
                    "either choices or a range, not both")  # fmt: skip
            return
        require(self.low is not None and self.high is not None and self.low < self.high,
                self.name, (self.low, self.high), "a range with low < high")  # fmt: skip
        require(not self.log or self.low > 0, self.name, self.low, "> 0 on a log scale")

    @property
    def extremes(self) -> tuple[Any, ...]:
        """The values at the edges of the space: both bounds, or every choice."""
        if self.choices:
            return self.choices
        if self.integer:
            return (int(self.low), int(self.high))  # type: ignore[arg-type]
        return (self.low, self.high)

    def suggest(self, trial: Any) -> Any:
        """The value an Optuna trial samples for this field."""
        if self.choices:
            return trial.suggest_categorical(self.name, list(self.choices))
        if self.integer:
            return trial.suggest_int(self.name, int(self.low), int(self.high), log=self.log)  # type: ignore[arg-type]
        return trial.suggest_float(self.name, self.low, self.high, log=self.log)

    def describe(self) -> str:
        if self.choices:
            return " / ".join(str(c) for c in self.choices)
        scale = " (log)" if self.log else ""
        return f"{self.low:g} .. {self.high:g}{scale}"


def check_space(
    cls: type[C],
    space: tuple[Param, ...],
    base: C,
    fit: Callable[[C, dict[str, Any]], dict[str, Any]] | None = None,
) -> None:
    """Raise ``ValueError`` naming a field whose search bounds ``cls`` would reject on ``base``
    (after ``fit``, the algorithm's documented mapping of sampled points, when given)."""
    fields = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    for param in space:
        if param.name not in fields:
            raise ValueError(f"search space: {cls.__name__} has no field {param.name!r}")
        for value in param.extremes:
            try:
                point = {param.name: value}
                config_from_dict(cls, fit(base, point) if fit else point, base)
            except ValueError as error:
                raise ValueError(
                    f"search space: {param.name} bound {value!r} is outside what "
                    f"{cls.__name__} accepts ({error})"
                ) from None


MAX_REPLAY = 64
"""The batched space's cap on transitions replayed per env step (``gradient_steps *
batch_size / (n_envs * train_freq)``; the batched presets replay 16, SB3's defaults 256): it
bounds what a trial and its pick cost: at 256, a study's leading trials (batches of
3,000-4,000) made each validation seed of the pick several times slower
(docs/performance.md, "The figures behind the code")."""


def replay_per_env_step(config: Any) -> float:
    """Transitions sampled for gradient steps per env step collected."""
    return config.gradient_steps * config.batch_size / (config.n_envs * config.train_freq)


def fit_replay_cap(base: Any, params: dict[str, Any]) -> dict[str, Any]:
    """The paper's space: every point is a valid config (buffer_size >= 1,000 > any batch_size).

    The batched space (points that sample ``n_envs``): ``gradient_steps`` is lowered to the most
    that keeps :func:`replay_per_env_step` within :data:`MAX_REPLAY`, at least 1; where one
    gradient step of the sampled batch is still above it (a batch over 64 per sub-env), the
    batch is lowered to the cap. The trial records the values it trained.
    """
    if "n_envs" not in params:
        return params
    per_step = MAX_REPLAY * params["n_envs"] * base.train_freq
    batch_size = min(params.get("batch_size", base.batch_size), per_step)
    steps = params.get("gradient_steps", base.gradient_steps)
    fitted = {"gradient_steps": max(1, min(steps, per_step // batch_size))}
    if "batch_size" in params:
        fitted["batch_size"] = batch_size
    return {**params, **fitted}
