"""Hyperparameter dataclasses: validation, presets, files. Shared by every algorithm.

Each algorithm declares one frozen dataclass (SB3's field names and defaults) and a dict of
presets, which are data: a preset is a set of field overrides applied to the defaults. A config
is loaded from a preset name or a JSON / YAML file; unknown fields and rejected values fail
before anything runs, naming the field.
"""

from __future__ import annotations

import dataclasses
import json
import numbers
import os
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

from algos.core.io import atomic_write_bytes, strict
from algos.core.zoo import zoo_entry, zoo_fields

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
    not a tuple of widths. A bool is not accepted where a number is due. A ``seed`` must be
    a non-negative integer (numpy's and Gymnasium's seeding refuse a negative one mid-run).
    """
    hints = typing.get_type_hints(type(config))
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        annotation = hints[field.name]
        if not _holds(annotation, value):
            raise ValueError(f"{field.name}={value!r}: must be {_describe(annotation)}")
    seed = getattr(config, "seed", None)
    if isinstance(seed, int) and seed < 0:
        raise ValueError(f"seed={seed}: must be >= 0")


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
    """A config from a preset name (``presets``), a ``.json`` / ``.yaml`` / ``.yml`` file, or
    an entry of an rl-zoo3 hyperparameter file, ``FILE.yml:ENTRY`` (:mod:`algos.core.zoo`).

    A file may hold the fields at its top level, or under ``"config"`` (what the training and
    tuning commands write, beside their metadata), optionally with a ``"preset"`` to start from.
    A file that records another algorithm (``"algo"``, as the commands write it) than ``algo``
    is refused as that algorithm's config, not field by field.
    """
    text = str(source)
    if text in presets:
        return config_from_dict(cls, presets[text])
    if zoo_entry(text) is not None:  # an rl-zoo3 entry: on SB3's defaults, as rl-zoo3 sets them
        base = config_from_dict(cls, presets["sb3"]) if "sb3" in presets else None
        return config_from_dict(cls, zoo_fields(text, cls), base)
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


def save_config(config: Any, path: str | os.PathLike[str], **metadata: Any) -> None:
    """Write ``{"config": ..., **metadata}`` as JSON, atomically; :func:`load_config` reads it."""
    payload = {"config": config_to_dict(config), **metadata}
    text = json.dumps(strict(payload), indent=2, allow_nan=False)
    atomic_write_bytes(path, (text + "\n").encode())
