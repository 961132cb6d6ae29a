"""The journal file (the embedded default storage), guarded against torn and damaged records.

Optuna's journal writes each operation as one JSON line, appended under a lock file; a crash
mid-write or a full disk (a SAC checkpoint with its replay buffer is 100+ MB, so a long study can
fill a disk) leaves the last line cut short. Optuna reads past such a last line, but the next
append lands right after it, and from then on the journal cannot be read at all
(``JSONDecodeError`` on every open; Optuna issue #5138, which Optuna 5.1 still has). Three
guards, all in :class:`SealedJournalBackend` and :func:`open_journal`:

- :func:`repair_journal` cuts a torn end back to the last complete record when the study is
  opened, keeping a copy of the torn file;
- a writer that finds the file not ending in a newline under the journal's lock (a writer
  killed mid-append while the study's workers are alive, a disk that filled and freed again)
  cuts the torn line off, keeping its bytes beside the journal, before it appends, so appends
  never merge with a torn predecessor and the file stays one stock Optuna reads (an older
  journal may hold a line sealed with :data:`SEAL`, which readers skip);
- any other line that is not a record (a journal damaged in the middle) is refused with
  :class:`JournalDamaged`, naming the file and the line, and ``python -m hpo.storage cut``
  (:func:`cut_journal`) keeps every record before it (docs: Tuning, "A damaged journal").
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import sys
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from optuna.storages import JournalStorage
from optuna.storages.journal import JournalFileBackend, JournalFileOpenLock

from algos.runs.processes import process_alive, sigint_held
from hpo.errors import StudyError

SEAL = b"\t<a torn record, sealed by the next writer>"
"""What a writer appends to a torn last line before its own records (then a newline)."""

RECORD_FIELDS: dict[int, tuple[str, ...]] = {
    0: ("study_name", "directions"),  # CREATE_STUDY
    1: ("study_id",),  # DELETE_STUDY
    2: ("study_id", "user_attr"),  # SET_STUDY_USER_ATTR
    3: ("study_id", "system_attr"),  # SET_STUDY_SYSTEM_ATTR
    4: ("study_id",),  # CREATE_TRIAL
    5: ("trial_id", "param_name", "param_value_internal", "distribution"),  # SET_TRIAL_PARAM
    6: ("trial_id", "state", "values"),  # SET_TRIAL_STATE_VALUES
    7: ("trial_id", "step", "intermediate_value"),  # SET_TRIAL_INTERMEDIATE_VALUE
    8: ("trial_id", "user_attr"),  # SET_TRIAL_USER_ATTR
    9: ("trial_id", "system_attr"),  # SET_TRIAL_SYSTEM_ATTR
    10: (),  # DISCARD_TRIALS (written by Rustuna; Optuna skips it)
}
"""Optuna 5's journal operations (``optuna.storages.journal._storage.JournalOperation``) and the
fields its reader takes from each without a default: a line that lacks one is not a record it
can apply (a KeyError or an AssertionError deep in Optuna otherwise)."""


def record_fault(record: Any) -> str | None:
    """Why a parsed journal line is not a record Optuna writes (None: it is one): an object with
    a ``worker_id``, a known ``op_code`` and that operation's fields; an attribute record sets
    exactly one attribute."""
    if not isinstance(record, dict):
        return f"a JSON {type(record).__name__}, not an object"
    op = record.get("op_code")
    if isinstance(op, bool) or not isinstance(op, int) or op not in RECORD_FIELDS:
        return f"op_code {op!r} is no operation Optuna writes"
    if not isinstance(record.get("worker_id"), str):
        return "no worker_id"
    missing = [name for name in RECORD_FIELDS[op] if name not in record]
    if missing:
        return f"op_code {op} without {', '.join(missing)}"
    for name in ("user_attr", "system_attr"):
        if name in record and not (isinstance(record[name], dict) and len(record[name]) == 1):
            return f"{name} must set one attribute"
    return None


class OwnedJournalLock(JournalFileOpenLock):
    """Optuna's lock file (created with ``O_EXCL``), with its owner written in it: this
    machine's name and the process's id. A lock whose owner is a dead process of this machine
    (a writer SIGKILLed between its acquire and its release) is released at once, where
    Optuna's own lock waits out a 30 s grace period with a warning every 10 s (issue 50 item
    11). A lock of a live process, of another machine, or not yet signed is left to Optuna's
    rule."""

    def acquire(self) -> bool:
        self.release_if_dead()
        acquired = super().acquire()
        with contextlib.suppress(OSError):  # unsigned: only Optuna's grace period applies
            Path(self._lock_file).write_text(f"{socket.gethostname()}:{os.getpid()}")
        return acquired

    def release_if_dead(self) -> bool:
        """Remove the lock file if its owner is a dead process of this machine; True if it did.
        The file removed is the one read (its inode checked), not a live owner's new one."""
        try:
            with open(self._lock_file, "rb") as handle:
                owner, inode = handle.read().decode(errors="replace"), os.fstat(handle.fileno())
        except OSError:
            return False
        host, _, pid = owner.rpartition(":")
        if host != socket.gethostname() or not pid.isdigit() or process_alive(int(pid)):
            return False
        with contextlib.suppress(OSError):
            if os.stat(self._lock_file).st_ino == inode.st_ino:
                os.unlink(self._lock_file)
                return True
        return False


class JournalDamaged(StudyError):
    """A line in the middle of a journal that is not a record: the study cannot be read past
    it, and nothing was changed."""

    def __init__(self, path: Path, line: int, reason: str) -> None:
        self.path, self.line = path, line
        super().__init__(
            f"{path} line {line:,} is not a journal record ({reason}); nothing was changed. "
            f"To go on with the {line - 1:,} lines before it: python -m hpo.storage cut {path}"
        )


class SealedJournalBackend(JournalFileBackend):
    """Optuna's journal file whose appends cannot merge with a torn predecessor and whose
    reader skips a sealed torn line (see the module's text) instead of failing on it.

    ``read_logs`` numbers the records it yields, not the lines, so a skipped line does not
    shift the log numbers ``JournalStorage`` asks for."""

    def __init__(self, file_path: str, lock_obj: JournalFileOpenLock | None = None) -> None:
        super().__init__(file_path, lock_obj)
        self._starts: dict[int, tuple[int, int]] = {0: (0, 0)}  # record -> (byte, line) offset
        self._told: set[int] = set()

    def read_logs(self, log_number_from: int) -> Any:
        path = Path(self._file_path)
        start = max(n for n in self._starts if n <= log_number_from)
        offset, line_number = self._starts[start]
        number = start
        with path.open("rb") as handle:
            size = os.fstat(handle.fileno()).st_size  # what another writer adds later waits
            handle.seek(offset)
            while offset < size:
                line = handle.readline()
                if not line.endswith(b"\n") or offset + len(line) > size:
                    break  # being written now, or a torn end (repaired at the next open)
                offset, line_number = offset + len(line), line_number + 1
                body = line.rstrip(b"\r\n")
                if body.endswith(SEAL):
                    if line_number not in self._told:
                        self._told.add(line_number)
                        print(f"{path} line {line_number:,}: a record torn by a writer that "
                              "died mid-append; skipped", file=sys.stderr, flush=True)  # fmt: skip
                    continue
                try:
                    record = json.loads(body)
                except ValueError as error:  # JSONDecodeError, or bytes that are not UTF-8
                    raise JournalDamaged(path, line_number, str(error)) from None
                fault = record_fault(record)
                if fault is not None:
                    raise JournalDamaged(path, line_number, fault)
                number += 1
                self._starts[number] = (offset, line_number)
                if number > log_number_from:
                    yield record

    def append_logs(self, logs: list[dict[str, Any]]) -> None:
        text = "".join(json.dumps(log, separators=(",", ":")) + "\n" for log in logs)
        # SIGINT held back: Optuna's lock release, interrupted between its rename and its
        # unlink, unlinks again and raises FileNotFoundError in place of the KeyboardInterrupt
        # (a Ctrl-C then exits 1, not 130, and can leave the lock file behind).
        with sigint_held():
            self._lock.acquire()  # the lock Optuna's own writer appends under
            try:
                self._append(text)
            finally:
                self._lock.release()

    def _append(self, text: str) -> None:
        with open(self._file_path, "r+b" if os.path.exists(self._file_path) else "w+b") as handle:
            handle.seek(0, os.SEEK_END)
            if handle.tell() > 0:
                handle.seek(-1, os.SEEK_END)
                if handle.read(1) != b"\n":  # a torn predecessor
                    handle.seek(0, os.SEEK_END)
                    last = _last_line(handle)
                    if _is_record(last):  # whole, but for its newline
                        handle.write(b"\n")
                    else:  # cut, a copy kept: the file stays one any Optuna reads
                        self._cut_torn(handle, last)
            handle.write(text.encode("utf-8"))
            handle.flush()
            os.fsync(handle.fileno())

    def _cut_torn(self, handle: Any, torn: bytes) -> None:
        """Cut the torn last line off (under the journal's lock), keeping its bytes beside the
        journal as ``journal.log.torn-<UTC time>``: no reader has read past the line's start
        (a line without its newline is one they wait at), so their offsets stay right, and
        stock Optuna and optuna-dashboard read the file as it is then (issue 50 of
        optuna-dashboard's users, issue 52 item 5 here). The line was once sealed (:data:`SEAL`)
        instead, which only this reader skips."""
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
        path = Path(self._file_path)
        path.with_name(f"{path.name}.torn-{stamp}").write_bytes(torn)
        end = handle.tell()
        handle.truncate(end - len(torn))
        handle.seek(0, os.SEEK_END)
        print(f"{path}: its last record was torn by a writer that died mid-append ({len(torn):,} "
              f"bytes); cut, the bytes kept as {path.name}.torn-{stamp}",
              file=sys.stderr, flush=True)  # fmt: skip


def _last_line(handle: Any) -> bytes:
    """The bytes after the file's last newline (the handle left at the end)."""
    end = handle.tell()
    chunk = 1 << 16
    position, tail = end, b""
    while position > 0 and b"\n" not in tail:
        step = min(chunk, position)
        position -= step
        handle.seek(position)
        tail = handle.read(step) + tail
    handle.seek(end)
    return tail[tail.rfind(b"\n") + 1 :]


def open_journal(path: Path) -> JournalStorage:
    """The journal file at ``path`` as an Optuna storage (:class:`SealedJournalBackend`),
    repaired first if its end is torn. A line in its middle that is not a record raises
    :class:`JournalDamaged`."""
    path.parent.mkdir(parents=True, exist_ok=True)
    repair_journal(path)
    backend = SealedJournalBackend(str(path), lock_obj=OwnedJournalLock(str(path)))
    return JournalStorage(backend)


def cut_journal(path: Path) -> tuple[int, Path] | None:
    """Cut the journal at ``path`` before its first damaged line (:class:`JournalDamaged`),
    keeping the whole file as ``journal.log.damaged-<UTC time>`` beside it; returns (the
    records kept, the copy), or None when nothing is damaged. Trials the cut leaves running
    are failed and their configs run again by the next ``hpo.run``, as after a kill."""
    backend = SealedJournalBackend(str(path), lock_obj=OwnedJournalLock(str(path)))
    try:
        kept = sum(1 for _ in backend.read_logs(0))
    except JournalDamaged as damaged:
        line = damaged.line
    else:
        return None

    def before_line(data: bytes) -> int:
        keep = 0
        for _ in range(line - 1):
            keep = data.index(b"\n", keep) + 1
        return keep

    _, backup = _cut(path, before_line, "damaged")
    assert backup is not None
    kept = sum(1 for _ in SealedJournalBackend(str(path)).read_logs(0))
    return kept, backup


def repair_journal(path: Path) -> Path | None:
    """Cut ``path`` back to its last complete record if its end is torn; returns the copy of
    the torn file kept beside it (``journal.log.torn-<UTC time>``), or None if it was whole.

    Done under the journal's own lock, the one Optuna's writers hold while they append, so no
    record being written is mistaken for a torn one. The lost record is at most the one
    operation that was being written: a trial it belonged to is left running by a dead worker,
    and is failed and run again as after a kill (:func:`hpo.workers.reap_dead_workers`).
    """
    if not path.is_file() or path.stat().st_size == 0:
        return None
    data, backup = _cut(path, complete_length, "torn")
    if backup is None:
        return None
    keep = complete_length(data)
    print(
        f"{path}: its last record was incomplete ({len(data) - keep:,} bytes, from a crash or a "
        f"full disk mid-write); cut back to the last complete one, the torn file kept as "
        f"{backup.name}",
        file=sys.stderr,
    )
    return backup


def _cut(path: Path, keep: Callable[[bytes], int], name: str) -> tuple[bytes, Path | None]:
    """Under the journal's lock: cut ``path`` to its first ``keep(data)`` bytes, keeping the
    whole file as ``<file name>.<name>-<UTC time>`` first; returns (the data as it was, the copy),
    the copy None when nothing was to cut."""
    lock = OwnedJournalLock(str(path))
    lock.acquire()
    try:
        data = path.read_bytes()
        length = keep(data)
        if length == len(data):
            return data, None
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
        backup = path.with_name(f"{path.name}.{name}-{stamp}")
        shutil.copyfile(path, backup)
        with path.open("r+b") as handle:
            handle.truncate(length)
            handle.flush()
            os.fsync(handle.fileno())
    finally:
        lock.release()
    return data, backup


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
        return record_fault(json.loads(line)) is None
    except ValueError:  # JSONDecodeError, or bytes that are not UTF-8
        return False
