"""Hyperparameter dataclasses: validation, presets, files. Shared by every algorithm.

Each algorithm declares one frozen dataclass (SB3's field names and defaults) and a dict of
presets, which are data: a preset is a set of field overrides applied to the defaults. A config
is loaded from a preset name or a JSON / YAML file; unknown fields and rejected values fail
before anything runs, naming the field.
"""

from __future__ import annotations

import dataclasses
import errno
import io
import json
import math
import numbers
import os
import tempfile
import types
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

C = TypeVar("C")


def require(condition: bool, field: str, value: Any, rule: str) -> None:
    """Raise ``ValueError("field=value: must be rule")`` unless ``condition``."""
    if not condition:
        raise ValueError(f"{field}={value!r}: must be {rule}")


def require_int(field: str, value: Any, minimum: int, rule: str | None = None) -> None:
    """Raise unless ``value`` is an int (not a bool) >= ``minimum``."""
    ok = isinstance(value, int) and not isinstance(value, bool) and value >= minimum
    require(ok, field, value, rule or f"an integer >= {minimum}")


def config_from_preset(
    cls: type[C], presets: Mapping[str, Mapping[str, Any]], preset: str, overrides: Mapping
) -> C:
    """``cls`` from the named preset with field ``overrides`` on top."""
    if preset not in presets:
        raise ValueError(f"unknown preset {preset!r}; presets: {sorted(presets)}")
    return config_from_dict(cls, {**presets[preset], **overrides})


def check_field_types(config: Any) -> None:
    """Raise ``ValueError("field=value: must be ...")`` for the first field of a config
    dataclass whose value is not of its annotated type.

    Every config's ``__post_init__`` calls it first, so a value of the wrong kind from any
    source (a file, ``--set``, a keyword) is refused by name before a comparison can fail on
    it: the string ``"false"`` is not a bool (it would be true), ``"abc"`` not a number, ``64``
    not a tuple of widths. A bool is not accepted where a number is due.
    """
    hints = typing.get_type_hints(type(config))
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        annotation = hints[field.name]
        if not _holds(annotation, value):
            raise ValueError(f"{field.name}={value!r}: must be {_describe(annotation)}")


def _holds(annotation: Any, value: Any) -> bool:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        return any(_holds(option, value) for option in typing.get_args(annotation))
    if annotation is type(None):
        return value is None
    if annotation is bool:
        return isinstance(value, bool)
    if isinstance(value, bool):
        return False
    if annotation is int:
        return isinstance(value, numbers.Integral)
    if annotation is float:
        return isinstance(value, numbers.Real)
    if annotation is str:
        return isinstance(value, str)
    if origin is tuple:
        (item, *_) = typing.get_args(annotation)
        return isinstance(value, tuple) and all(_holds(item, v) for v in value)
    return True


def _describe(annotation: Any) -> str:
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(annotation) if a is not type(None)]
        return " or ".join(_describe(a) for a in options) + " or null"
    if origin is tuple:
        return "a list of integers such as [64, 64]"
    names = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    return names.get(annotation, str(annotation))


OMIT_AT_DEFAULT = "omit_at_default"
"""Field metadata key: a field added after results were committed (``compute_dtype``) is
written only when it differs from its default, so every earlier config's data, its files and
the hashes and comparisons made of them stay exactly what they were."""


OURS_ONLY = "ours_only"
"""Field metadata key: a field only our agent has (``engine``, ``compute_dtype``), which a peer
library's agent would ignore: set, it is refused for ``--library sb3`` (:func:`ours_only_set`)."""


def ours_only_set(config: Any) -> list[str]:
    """``field=value`` of each :data:`OURS_ONLY` field set away from its default."""
    fields = dataclasses.fields(config)
    return [f"{f.name}={getattr(config, f.name)!r}" for f in fields
            if f.metadata.get(OURS_ONLY) and getattr(config, f.name) != f.default]  # fmt: skip


def config_to_dict(config: Any) -> dict[str, Any]:
    """The config as plain JSON-able data (tuples become lists); fields marked
    :data:`OMIT_AT_DEFAULT` only when set."""
    data = json.loads(json.dumps(dataclasses.asdict(config)))
    for field in dataclasses.fields(config):
        if field.metadata.get(OMIT_AT_DEFAULT) and getattr(config, field.name) == field.default:
            del data[field.name]
    return data


def without_seed(config: Any) -> dict[str, Any]:
    """A config (dataclass or its dict) as plain data without its ``seed``: what runs of one
    config on several seeds share (an experiment's record, a stacked group's check)."""
    data = config if isinstance(config, Mapping) else config_to_dict(config)
    return {k: v for k, v in data.items() if k != "seed"}


def _coerce(annotation: Any, value: Any) -> Any:
    """Convert file/CLI data to the field's type: lists to tuples, ints to floats."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(annotation)
        if value is None and type(None) in options:
            return None
        for option in options:
            if option is type(None):
                continue
            try:
                return _coerce(option, value)
            except (TypeError, ValueError):
                continue
        return value
    if origin is tuple and isinstance(value, list | tuple):
        return tuple(value)
    if annotation is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if annotation is float and isinstance(value, str):  # YAML 1.1 reads 3e-4 as a string
        try:
            return float(value)
        except ValueError:
            return value
    return value


def config_from_dict(cls: type[C], data: Mapping[str, Any], base: C | None = None) -> C:
    """``cls`` from a mapping of field values (on top of ``base`` or the defaults)."""
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(
            f"unknown {cls.__name__} field(s) {unknown}; known fields: {sorted(fields)}"
        )
    hints = typing.get_type_hints(cls)
    values = {name: _coerce(hints[name], value) for name, value in data.items()}
    if base is None:
        return cls(**values)
    return dataclasses.replace(base, **values)  # type: ignore[type-var]


def load_config(
    cls: type[C],
    source: str | os.PathLike[str],
    presets: Mapping[str, Any],
    algo: str | None = None,
) -> C:
    """A config from a preset name (``presets``) or a ``.json`` / ``.yaml`` / ``.yml`` file.

    A file may hold the fields at its top level, or under ``"config"`` (what the training and
    tuning commands write, beside their metadata), optionally with a ``"preset"`` to start from.
    A file that records another algorithm (``"algo"``, as the commands write it) than ``algo``
    is refused as that algorithm's config, not field by field.
    """
    text = str(source)
    if text in presets:
        return config_from_dict(cls, presets[text])
    path = Path(text)
    if not path.suffix:
        raise ValueError(f"unknown preset {text!r}; presets: {sorted(presets)} (or a config file)")
    if not path.is_file():
        raise ValueError(f"config file {text!r} does not exist")
    try:
        raw = path.read_text()
        data = yaml.safe_load(raw) if path.suffix in (".yaml", ".yml") else json.loads(raw)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, yaml.YAMLError) as error:
        raise ValueError(f"config file {text!r} cannot be read: {error}") from None
    if not isinstance(data, dict):
        raise ValueError(f"config file {text!r} must hold a mapping of fields")
    recorded = data.get("algo")
    if algo is not None and isinstance(recorded, str) and recorded != algo:
        raise ValueError(
            f'config file {text!r} is a {recorded.upper()} config (its "algo" is '
            f"{recorded!r}), not {algo.upper()}'s: give --algo {recorded}"
        )
    if "config" in data and isinstance(data["config"], dict):
        data = data["config"]
    data = dict(data)
    preset = data.pop("preset", None)
    if preset is not None and preset not in presets:
        raise ValueError(f"config file {text!r} names unknown preset {preset!r}")
    base = config_from_dict(cls, presets[preset]) if preset is not None else None
    return config_from_dict(cls, data, base)


def disk_full(error: BaseException) -> bool:
    """Whether ``error`` is the disk (or the user's quota) running out of space: a stop from
    outside, like Ctrl-C, after which a rerun with space goes on (nothing written is lost: every
    file is written atomically)."""
    return isinstance(error, OSError) and error.errno in (errno.ENOSPC, errno.EDQUOT)


def disk_full_text(error: OSError) -> str:
    """``the disk is full (No space left on device: PATH)``, the path where the error has one."""
    where = f": {error.filename}" if error.filename else ""
    return f"the disk is full ({error.strerror}{where})"


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees the old file or the new one, never half.

    The bytes go to a temporary file in the same folder, are flushed to disk, then renamed over
    ``path`` (``os.replace`` is atomic on POSIX and Windows).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; give what open() would
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class CorruptFile(ValueError):
    """A file of the project's own (a result, an evaluation, an experiment's record) that
    cannot be read: the message names it and says whether the command can go on without it."""


NAN_FIELDS = frozenset({
    "iqm", "mean", "std", "median", "ci_low", "ci_high", "mean_steps_on_success", "delta",
    "worst_lower_bound", "final_distance_mean_m", "final_distance_median_m",
    "final_distance_p90_m",
})  # fmt: skip
"""Float fields whose ``null`` in a file is NaN (an interval of one seed, an IQM of fewer than
four, no success to count steps on): strict JSON has no NaN (issue 52 item 6), so
:func:`write_json` writes ``null`` and :func:`loads` reads these back as NaN."""


def strict(data: Any) -> Any:
    """``data`` with every NaN or infinite float as None: what strict JSON can hold."""
    if isinstance(data, float) and not math.isfinite(data):
        return None
    if isinstance(data, dict):
        return {k: strict(v) for k, v in data.items()}
    if isinstance(data, list | tuple):
        return [strict(v) for v in data]
    return data


def loads(text: str) -> Any:
    """JSON as this project writes it: :data:`NAN_FIELDS` read back as NaN where ``null``
    (files from before 2026-12-23 hold a bare ``NaN``, which this reads too)."""

    def hook(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        return {k: math.nan if v is None and k in NAN_FIELDS else v for k, v in pairs}

    return json.loads(text, object_pairs_hook=hook)


def read_json(path: str | os.PathLike[str], then: str) -> Any:
    """The JSON in ``path`` (:func:`loads`); one that cannot be read raises :class:`CorruptFile`
    naming the file, followed by ``then``: what the command does about it or what to do."""
    try:
        return loads(Path(path).read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise CorruptFile(f"{path}: not readable JSON ({error}); {then}") from None


def write_json(path: str | os.PathLike[str], data: Any) -> None:
    """``data`` as indented strict JSON (NaN and infinities as ``null``: ``jq``, JavaScript and
    most readers refuse a bare NaN) with :func:`atomic_write_bytes`."""
    text = json.dumps(strict(data), indent=2, allow_nan=False)
    atomic_write_bytes(path, (text + "\n").encode())


def atomic_write_png(figure: Any, path: str | os.PathLike[str], dpi: float | None = None) -> Path:
    """Save a matplotlib figure as PNG with :func:`atomic_write_bytes`: processes finishing
    together never see each other's half-written file."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi)
    atomic_write_bytes(path, buffer.getvalue())
    return Path(path)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def save_config(config: Any, path: str | os.PathLike[str], **metadata: Any) -> None:
    """Write ``{"config": ..., **metadata}`` as JSON, atomically; :func:`load_config` reads it."""
    payload = {"config": config_to_dict(config), **metadata}
    text = json.dumps(strict(payload), indent=2, allow_nan=False)
    atomic_write_bytes(path, (text + "\n").encode())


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
