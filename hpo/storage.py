"""Where a study lives: the journal file (the embedded default), SQLite or PostgreSQL.

:func:`open_storage` opens any of them and hands back a URL safe to print (passwords masked,
:func:`printable_url`); the storage URL may come from ``$KIN_PANDA_STORAGE`` instead of the
command line (:data:`STORAGE_ENV`). Optuna's journal writes each operation as one JSON line,
appended under a lock file; a crash mid-write or a full disk (a SAC checkpoint with its replay
buffer is 100+ MB, so a long study can fill a disk) leaves the last line cut short. Optuna reads
past such a last line, but the next append lands right after it, and from then on the journal
cannot be read at all (``JSONDecodeError`` on every open; Optuna issue #5138). Three guards,
all in :class:`SealedJournalBackend` and :func:`open_journal`:

- :func:`repair_journal` cuts a torn end back to the last complete record when the study is
  opened, keeping a copy of the torn file;
- a writer that finds the file not ending in a newline under the journal's lock (a writer
  killed mid-append while the study's workers are alive, a disk that filled and freed again)
  seals the torn line with :data:`SEAL` and starts its own records on a new line, so appends
  never merge with a torn predecessor; readers skip a sealed line, saying so once;
- any other line that is not a record (a journal damaged in the middle) is refused with
  :class:`JournalDamaged`, naming the file and the line, and ``python -m hpo.storage cut``
  keeps every record before it (docs: Tuning, "A damaged journal").
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
import warnings
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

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


PUBLIC_QUERY_KEYS = frozenset({
    "sslmode", "connect_timeout", "application_name", "target_session_attrs", "charset",
    "driver", "gssencmode", "channel_binding", "keepalives", "keepalives_idle", "options",
})  # fmt: skip
"""Query parameters of a database URL shown as they are: settings, not credentials. Every
other parameter's value is masked, whatever its name (libpq and psycopg take ``password=``,
``sslpassword=`` and more in the query string, and a driver may add its own)."""


def url_secrets(storage: str) -> list[str]:
    """The credentials a storage URL carries, longest first: the password of ``user:password@``
    and the value of every query parameter not in :data:`PUBLIC_QUERY_KEYS`; none for a path."""
    from urllib.parse import parse_qsl, unquote, urlsplit

    if "://" not in storage:
        return []
    try:
        parts = urlsplit(storage)
        found = [] if parts.password is None else [parts.password, unquote(parts.password)]
    except ValueError:  # a port that is not a number, say: mask everything after the scheme
        return [storage.split("://", 1)[1]]
    found += [v for k, v in parse_qsl(parts.query, keep_blank_values=True)
              if k.lower() not in PUBLIC_QUERY_KEYS and v]  # fmt: skip
    found += [raw.partition("=")[2] for raw in parts.query.split("&")
              if raw.partition("=")[0].lower() not in PUBLIC_QUERY_KEYS and "=" in raw]  # fmt: skip
    if parts.fragment:
        found.append(parts.fragment)
    return sorted({f for f in found if f}, key=len, reverse=True)


def mask_secrets(text: str, storage: str) -> str:
    """``text`` (an error message, a command line) with every credential of ``storage``
    (:func:`url_secrets`) replaced by ``***``."""
    for secret in url_secrets(storage):
        text = text.replace(secret, "***")
    return text


def printable_url(storage: str) -> str:
    """``storage`` safe to print or record: every credential a database URL carries masked as
    ``***`` (:func:`mask_secrets`: the password of ``user:password@`` and every query value
    that is not a known setting); a journal path as it is."""
    from urllib.parse import urlsplit

    if "://" not in storage:
        return storage
    try:
        parts = urlsplit(storage)
        password = parts.password
    except ValueError:
        return "<an unreadable storage URL>"
    netloc = parts.netloc
    if password is not None:
        user, _, host = netloc.rpartition("@")
        netloc = f"{user.partition(':')[0]}:***@{host}"
    query = "&".join(
        raw if "=" not in raw or raw.partition("=")[0].lower() in PUBLIC_QUERY_KEYS
        else f"{raw.partition('=')[0]}=***"
        for raw in parts.query.split("&")
    ) if parts.query else ""  # fmt: skip
    shown = f"{parts.scheme}://{netloc}{parts.path}" + (f"?{query}" if query else "")
    return shown + ("#***" if parts.fragment else "")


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
        reason = mask_secrets(str(error), storage)
        raise StudyError(f"storage {shown!r} needs a database driver: {reason}") from None
    except Exception as error:  # sqlalchemy raises many kinds for a bad or unreachable URL
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error)
        reason = mask_secrets(str(reason).replace(storage, shown), storage)
        raise StudyError(f"storage {shown!r} cannot be opened: {reason}") from None


SEAL = b"\t<a torn record, sealed by the next writer>"
"""What a writer appends to a torn last line before its own records (then a newline)."""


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
                number += 1
                self._starts[number] = (offset, line_number)
                if number > log_number_from:
                    yield record

    def append_logs(self, logs: list[dict[str, Any]]) -> None:
        text = "".join(json.dumps(log, separators=(",", ":")) + "\n" for log in logs)
        self._lock.acquire()  # the lock Optuna's own writer appends under
        try:
            self._append(text)
        finally:
            self._lock.release()

    def _append(self, text: str) -> None:
        with open(self._file_path, "a+b") as handle:
            handle.seek(0, os.SEEK_END)
            if handle.tell() > 0:
                handle.seek(-1, os.SEEK_END)
                if handle.read(1) != b"\n":  # a torn predecessor: seal it, then a new line
                    handle.seek(0, os.SEEK_END)
                    last = _last_line(handle)
                    handle.write(b"\n" if _is_record(last) else SEAL + b"\n")
            handle.write(text.encode("utf-8"))
            handle.flush()
            os.fsync(handle.fileno())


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
    backend = SealedJournalBackend(str(path), lock_obj=JournalFileOpenLock(str(path)))
    return JournalStorage(backend)


def cut_journal(path: Path) -> tuple[int, Path] | None:
    """Cut the journal at ``path`` before its first damaged line (:class:`JournalDamaged`),
    keeping the whole file as ``journal.log.damaged-<UTC time>`` beside it; returns (the
    records kept, the copy), or None when nothing is damaged. Trials the cut leaves running
    are failed and their configs run again by the next ``hpo.run``, as after a kill."""
    backend = SealedJournalBackend(str(path), lock_obj=JournalFileOpenLock(str(path)))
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


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hpo.storage cut JOURNAL``: :func:`cut_journal`, said in one line."""
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m hpo.storage",
        description="Cut a damaged study journal before its first damaged line, keeping a copy "
        "of the whole file and every record before the damage.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    cut = sub.add_parser("cut", help="cut JOURNAL before its first damaged line")
    cut.add_argument("journal", type=Path, help="the study's journal.log")
    args = parser.parse_args(argv)
    if not args.journal.is_file():
        parser.error(f"{args.journal}: no such journal file")
    done = cut_journal(args.journal)
    if done is None:
        print(f"{args.journal}: every line is a record (or a sealed torn one); nothing to cut")
        return 0
    kept, backup = done
    print(f"{args.journal}: cut to its {kept:,} records before the damage; the whole file kept "
          f"as {backup.name}. Rerun the study's hpo.run command to go on.")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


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
    lock = JournalFileOpenLock(str(path))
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
        return isinstance(json.loads(line), dict)
    except ValueError:  # JSONDecodeError, or bytes that are not UTF-8
        return False
