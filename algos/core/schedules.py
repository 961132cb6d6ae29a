"""SB3's linear schedules, as rl-zoo3's files write them (``learning_rate: lin_7.3e-4``).

SB3 computes a schedule from ``progress_remaining = 1 - num_timesteps / total_timesteps``, the
total of the current ``learn`` call. Ours takes its horizon from the config instead
(``schedule_timesteps``), so a run that trains in several calls (checkpoints, rungs, a resume)
follows the same schedule as one call: the value depends on the env steps taken and the config,
nothing else, which is what exact resume needs. With ``schedule_timesteps`` equal to SB3's
total, the values are SB3's (rl-zoo3 sets that total from its entry's ``n_timesteps``).
"""

from __future__ import annotations

from typing import Any

from algos.core.config import require

SCHEDULES = ("constant", "linear")
"""``constant``; or ``linear``: from the field's value at step 0 down to 0 at the horizon."""


def scheduled(value: float, kind: str, num_timesteps: int, horizon: int | None) -> float:
    """The scheduled value of a field after ``num_timesteps`` env steps: ``value``, or
    ``value * (1 - num_timesteps / horizon)``, SB3's ``progress_remaining * value`` (held at 0
    past the horizon, where SB3 never trains within one call)."""
    if kind == "constant":
        return value
    if kind != "linear" or horizon is None:
        raise ValueError(f"schedule {kind!r} with horizon {horizon!r}")
    return value * max(0.0, 1.0 - num_timesteps / horizon)


def check_schedules(config: Any, fields: dict[str, str]) -> None:
    """Each ``{field: its schedule field}`` names a schedule of :data:`SCHEDULES`, and one that
    is linear has ``schedule_timesteps`` (the env steps at which it reaches 0) set, >= 1."""
    horizon = config.schedule_timesteps
    for field, schedule in fields.items():
        kind = getattr(config, schedule)
        require(kind in SCHEDULES, schedule, kind, f"one of {list(SCHEDULES)}")
        if kind == "linear":
            require(horizon is not None and horizon >= 1, "schedule_timesteps", horizon,
                    f"an integer >= 1 with {schedule}='linear' (the env steps at which {field} "
                    "reaches 0)")  # fmt: skip
    if horizon is not None:
        require(horizon >= 1, "schedule_timesteps", horizon, "None or an integer >= 1")


class LinearSchedule:
    """SB3's (and rl-zoo3's ``linear_schedule``) form of a linear schedule, for SB3's agent on
    the same config: ``progress_remaining * value``, a callable SB3 saves with its model. Its
    horizon is SB3's ``learn`` total, so it equals ours where ``schedule_timesteps`` is that
    total (``algos.train --library sb3`` requires it)."""

    def __init__(self, value: float) -> None:
        self.value = value

    def __call__(self, progress_remaining: float) -> float:
        return progress_remaining * self.value


def sb3_schedule(value: float, kind: str) -> float | LinearSchedule:
    """What SB3 takes for a field of ``value`` on schedule ``kind``: the number, or
    :class:`LinearSchedule`."""
    return value if kind == "constant" else LinearSchedule(value)
