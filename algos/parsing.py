"""Values from the command line: integer lists (``0-4``, ``20k``), field overrides (``--set``).

Shared by the training command (``algos.train``), the tuner (``hpo.run``) and the report.
"""

from __future__ import annotations

import argparse
import math
import textwrap
from collections.abc import Sequence
from typing import Any, NoReturn

import yaml

MAX_RANGE = 100_000
"""The most values one ``a-b`` range may hold: a typo such as ``0-100000000`` is refused at once
rather than hanging while it builds a hundred million seeds."""


def parse_int_list(text: str, what: str = "value") -> list[int]:
    """``"0-4"``, ``"0,2,5"``, ``"0-2,7"`` -> sorted unique ints; ``K`` means thousand."""

    def number(part: str) -> int:
        part = part.strip()
        scale = 1000 if part[-1:] in ("k", "K") else 1
        try:
            value = float(part[:-1] if scale > 1 else part) * scale
        except ValueError:
            raise ValueError(f"{what} {part!r} is not an integer") from None
        if not math.isfinite(value) or value != int(value):
            raise ValueError(f"{what} {part!r} is not an integer")
        return int(value)

    values: set[int] = set()
    for part in text.split(","):
        if not part.strip():
            raise ValueError(f"empty {what} in {text!r}")
        low, dash, high = part.strip().partition("-")
        if dash and low:
            a, b = number(low), number(high)
            if b < a:
                raise ValueError(f"{what} range {part!r} runs backwards")
            if b - a >= MAX_RANGE:
                raise ValueError(f"{what} range {part!r} holds {b - a + 1:,} values; at most "
                                 f"{MAX_RANGE:,}")  # fmt: skip
            values.update(range(a, b + 1))
        else:
            values.add(number(part))
    return sorted(values)


def folder_name(text: str, flag: str) -> str:
    """``text`` as the name of one folder under ``--out``: a single path component (no ``/``,
    not ``.`` or ``..``, not empty), so that a name never writes outside the output folder."""
    if not text.strip() or text in (".", "..") or "/" in text or "\\" in text or "\0" in text:
        raise ValueError(
            f"{flag} {text!r}: a name is one folder under --out (no '/', not '.' or '..', not "
            "empty); to write elsewhere, give --out"
        )
    return text


def parse_value(text: str) -> Any:
    """One override value from the command line: bool, None, int, float, a list, or a string."""
    text = text.strip()
    lowered = text.lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    if text[:1] in "[(":
        try:
            return yaml.safe_load("[" + text[1:-1] + "]")
        except yaml.YAMLError:
            raise ValueError(f"cannot read {text!r} as a list") from None
    return text


def split_top_level(text: str) -> list[str]:
    """Split on commas outside brackets: ``"[64,64],[256,256]"`` -> two items."""
    parts, depth, current = [], 0, []
    for char in text:
        depth += char in "[("
        depth -= char in "])"
        if char == "," and depth == 0:
            parts.append("".join(current))
            current = []
        else:
            current.append(char)
    parts.append("".join(current))
    return parts


def at_least(option: str, value: int, minimum: int = 1, why: str = "") -> None:
    """``ValueError("--jobs=0: must be >= 1")`` for an option's value below ``minimum``
    (``why``, if given, follows in brackets)."""
    if value < minimum:
        raise ValueError(f"{option}={value}: must be >= {minimum}" + (f" ({why})" if why else ""))


def parse_set(text: str) -> tuple[str, list[Any]]:
    """``"clip_range=0.1,0.2"`` -> ``("clip_range", [0.1, 0.2])``."""
    field, equals, values = text.partition("=")
    field = field.strip()
    if not equals or not field or not values.strip():
        raise ValueError(f"--set {text!r}: expected field=value[,value...]")
    return field, [parse_value(v) for v in split_top_level(values)]


class CommandParser(argparse.ArgumentParser):
    """argparse's parser whose errors are one line on stderr and exit status 2: the message
    that names the problem and a pointer to ``--help``, not the usage block before it."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """argparse's formatter with every default shown, whose help lines never break inside a
    hyphenated name (``sb3-agent-paper-default`` is copied from ``--help`` whole)."""

    def _split_lines(self, text: str, width: int) -> list[str]:
        text = " ".join(text.split())
        return textwrap.wrap(text, width, break_on_hyphens=False, break_long_words=False)


def command_parser(prog: str, doc: str | None) -> argparse.ArgumentParser:
    """The argument parser of one of the project's commands: named as it is run
    (``python -m hpo.run``), described by the first paragraph of its module docstring (reST's
    double backquotes dropped), every option's default shown in ``--help``, errors one line."""
    description = (doc or "").split("\n\n")[0].replace("``", "")
    return CommandParser(prog=prog, description=description, formatter_class=HelpFormatter)


def parse_overrides(texts: Sequence[str]) -> dict[str, Any]:
    """``--set FIELD=VALUE`` flags as a dict, one value each, for a command that trains one
    config per source (``hpo.validate``; ``algos.train --set`` crosses several values)."""
    overrides: dict[str, Any] = {}
    for text in texts:
        name, values = parse_set(text)
        if len(values) != 1:
            raise ValueError(f"--set {text!r}: one value (this command trains each config once)")
        if name in overrides:
            raise ValueError(f"--set names {name!r} twice")
        overrides[name] = values[0]
    return overrides


def steps_label(steps: int) -> str:
    """``20000`` -> ``20K``; other counts written out (``2,048``)."""
    return f"{steps // 1000}K" if steps % 1000 == 0 else f"{steps:,}"
