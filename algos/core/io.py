"""Files written so that a reader sees the old one or the new one, never half; strict JSON;
a full disk told apart from other errors.
"""

from __future__ import annotations

import errno
import io
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any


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
    (older files hold a bare ``NaN``, which this reads too)."""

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
