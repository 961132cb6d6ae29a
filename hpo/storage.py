"""Where a study lives: the journal file (the embedded default), SQLite or PostgreSQL.

:func:`open_storage` opens any of them and hands back a URL safe to print (passwords masked,
:func:`printable_url`); the storage URL may come from ``$KIN_PANDA_STORAGE`` instead of the
command line (:data:`STORAGE_ENV`). Optuna's journal writes each operation as one JSON line,
appended under a lock file; a crash mid-write or a full disk (a SAC checkpoint with its replay
buffer is 100+ MB, so a long study can fill a disk) leaves the last line cut short. Optuna reads
past such a last line, but the next append lands right after it, and from then on the journal
cannot be read at all (``JSONDecodeError`` on every open; Optuna issue #5138).
:func:`repair_journal` cuts the file back to its last complete record before anything is
appended, keeping a copy of the torn file.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import warnings
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

import optuna
from optuna.storages import JournalStorage, RDBStorage
from optuna.storages.journal import JournalFileBackend, JournalFileOpenLock


class StudyError(ValueError):
    """A study that cannot be opened or does not match the request: nothing was changed."""


@dataclasses.dataclass(frozen=True)
class HeartbeatOptions:
    """How a database storage finds workers that died on another machine (Optuna's heartbeat).

    Every ``interval`` s a running trial's worker records a heartbeat; a trial with none for
    ``grace`` s is failed by the next worker that asks for a trial, and with ``retry`` > 0 its
    parameters are enqueued again (up to ``retry`` times). The journal file has no heartbeat:
    on one machine, a trial whose worker process is gone is failed at once instead.
    """

    interval: int = 60
    grace: int = 120
    retry: int = 0

    def __post_init__(self) -> None:
        if self.interval < 1 or self.grace <= self.interval or self.retry < 0:
            raise ValueError(
                f"heartbeat interval={self.interval}, grace={self.grace}, retry={self.retry}: "
                "need interval >= 1, grace > interval, retry >= 0"
            )


STORAGE_ENV = "KIN_PANDA_STORAGE"
"""The environment variable ``hpo.run`` reads the storage URL from when ``--storage`` is not
given: a URL with a password stays out of the process's arguments, which every user of the
machine can read (``ps``), and out of shell history."""


def printable_url(storage: str) -> str:
    """``storage`` safe to print or record: a database URL's password masked as ``***``
    (SQLAlchemy's ``make_url(...).render_as_string(hide_password=True)``); a journal path as
    it is."""
    if "://" not in storage:
        return storage
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        return make_url(storage).render_as_string(hide_password=True)
    except (ArgumentError, ValueError):
        return "<an unreadable storage URL>"


def redact_argv(argv: Sequence[str]) -> list[str]:
    """A command line with the password of any ``--storage`` URL masked (:func:`printable_url`),
    for the study's stored ``command`` and everything that copies it."""
    out, masking = [], False
    for arg in argv:
        if masking:
            out.append(printable_url(arg))
            masking = False
        elif arg == "--storage":
            out.append(arg)
            masking = True
        elif arg.startswith("--storage="):
            out.append("--storage=" + printable_url(arg.removeprefix("--storage=")))
        else:
            out.append(arg)
    return out


def open_storage(
    storage: str | None, folder: Path, heartbeat: HeartbeatOptions | None = None
) -> tuple[optuna.storages.BaseStorage, str]:
    """The storage object and a printable URL (its password masked: :func:`printable_url`).

    ``None``: the embedded default, Optuna's journal file ``folder/journal.log`` (no server;
    safe for several processes on one machine). Otherwise an RDB URL (``sqlite:///...``,
    ``postgresql://...``) or a path ending in ``.log`` (a journal file). A SQLite file's folder
    is created. A storage that cannot be opened raises :class:`StudyError` naming it, with its
    password masked.
    """
    if storage is None or (storage.endswith(".log") and "://" not in storage):
        path = folder / "journal.log" if storage is None else Path(storage)
        try:
            return open_journal(path), str(path)
        except OSError as error:
            raise StudyError(f"journal file {path} cannot be opened: {error}") from None
    if "://" not in storage:
        raise StudyError(
            f"storage {storage!r} is neither a URL (sqlite:///..., postgresql://...) "
            "nor a journal file path ending in .log"
        )
    shown = printable_url(storage)
    if storage.startswith("sqlite:///") and storage != "sqlite:///:memory:":
        folder_of_db = Path(storage.removeprefix("sqlite:///")).parent
        try:
            folder_of_db.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise StudyError(f"storage {shown!r} cannot be opened: {error}") from None
    try:
        with warnings.catch_warnings():  # heartbeats are "experimental" in Optuna's terms
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            beat = heartbeat or HeartbeatOptions()
            retry = (
                optuna.storages.RetryHeartbeatStaleTrialCallback(max_retry=beat.retry)
                if beat.retry > 0
                else None
            )
            rdb = RDBStorage(
                storage,
                engine_kwargs={"pool_pre_ping": True},
                heartbeat_interval=beat.interval,
                grace_period=beat.grace,
                heartbeat_stale_trial_callback=retry,
            )
            return rdb, shown
    except ImportError as error:
        raise StudyError(f"storage {shown!r} needs a database driver: {error}") from None
    except Exception as error:  # sqlalchemy raises many kinds for a bad or unreachable URL
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error)
        reason = reason.replace(storage, shown)
        raise StudyError(f"storage {shown!r} cannot be opened: {reason}") from None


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
