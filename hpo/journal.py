"""The study's default storage, Optuna's journal file, and its repair after a torn write.

Optuna's journal writes each storage operation as one JSON line, appended under a lock file. A
crash mid-write or a full disk (a SAC checkpoint with its replay buffer is 100+ MB, so a long
study can fill a disk) leaves the last line cut short. Optuna reads past such a last line, but
the next append lands right after it, and from then on the journal cannot be read at all
(``JSONDecodeError`` on every open; Optuna issue #5138). :func:`repair_journal` cuts the file
back to its last complete record before anything is appended, keeping a copy of the torn file.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from datetime import UTC, datetime
from pathlib import Path

from optuna.storages import JournalStorage
from optuna.storages.journal import JournalFileBackend, JournalFileOpenLock


def open_journal(path: Path) -> JournalStorage:
    """The journal file at ``path`` as an Optuna storage, repaired first if its end is torn."""
    path.parent.mkdir(parents=True, exist_ok=True)
    repair_journal(path)
    backend = JournalFileBackend(str(path), lock_obj=JournalFileOpenLock(str(path)))
    return JournalStorage(backend)


def repair_journal(path: Path) -> Path | None:
    """Cut ``path`` back to its last complete record if its end is torn; returns the copy of
    the torn file kept beside it (``journal.log.torn-<UTC time>``), or None if it was whole.

    Done under the journal's own lock, the one Optuna's writers hold while they append, so no
    record being written is mistaken for a torn one. The lost record is at most the one
    operation that was being written: a trial it belonged to is left running by a dead worker,
    and is failed and run again as after a kill (:func:`hpo.study.reap_dead_workers`).
    """
    if not path.is_file() or path.stat().st_size == 0:
        return None
    lock = JournalFileOpenLock(str(path))
    lock.acquire()
    try:
        data = path.read_bytes()
        keep = complete_length(data)
        if keep == len(data):
            return None
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
        backup = path.with_name(f"{path.name}.torn-{stamp}")
        shutil.copyfile(path, backup)
        with path.open("r+b") as handle:
            handle.truncate(keep)
            handle.flush()
            os.fsync(handle.fileno())
    finally:
        lock.release()
    print(
        f"{path}: its last record was incomplete ({len(data) - keep:,} bytes, from a crash or a "
        f"full disk mid-write); cut back to the last complete one, the torn file kept as "
        f"{backup.name}",
        file=sys.stderr,
    )
    return backup


def complete_length(data: bytes) -> int:
    """The length of ``data`` up to the end of its last complete record: a newline-terminated
    line holding a JSON object. Lines are checked from the end until one is complete."""
    keep = len(data)
    while keep > 0:
        start = data.rfind(b"\n", 0, keep - 1) + 1  # the first byte of the line ending at keep
        line = data[start:keep]
        if line.endswith(b"\n") and _is_record(line):
            return keep
        keep = start
    return 0


def _is_record(line: bytes) -> bool:
    try:
        return isinstance(json.loads(line), dict)
    except ValueError:  # JSONDecodeError, or bytes that are not UTF-8
        return False
