"""Where a study lives: the journal file (the embedded default), SQLite or PostgreSQL.

:func:`open_storage` opens any of them and hands back a URL safe to print (passwords masked,
:func:`printable_url`); the storage URL may come from ``$KIN_PANDA_STORAGE`` instead of the
command line (:data:`STORAGE_ENV`). The journal file's guards against torn and damaged records
(what Optuna 5.1 lacks: its issue #5138) are :mod:`hpo.journal`; ``python -m hpo.storage cut
JOURNAL`` keeps every record before a damaged line.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Sequence
from pathlib import Path

import optuna
from optuna.storages import RDBStorage

from hpo.errors import StudyError
from hpo.journal import cut_journal, open_journal
from hpo.study import StaleTrialRequeue


@dataclasses.dataclass(frozen=True)
class HeartbeatOptions:
    """How a database storage finds workers that died on another machine (Optuna's heartbeat).

    Every ``interval`` s a running trial's worker records a heartbeat; a trial with none for
    ``grace`` s is failed by the next worker that asks for a trial, with why on the study's
    record, and with ``retry`` > 0 its config is enqueued again (up to ``retry`` times in a
    row; :class:`hpo.study.StaleTrialRequeue`). The journal file has no heartbeat:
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

            retry = StaleTrialRequeue(max_retry=beat.retry)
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


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m hpo.storage cut JOURNAL``: :func:`hpo.journal.cut_journal`, said in one
    line."""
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
        print(f"{args.journal}: every line is a record (or an old sealed torn one); nothing to cut")
        return 0
    kept, backup = done
    print(f"{args.journal}: cut to its {kept:,} records before the damage; the whole file kept "
          f"as {backup.name}. Rerun the study's hpo.run command to go on.")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


def load_study_folder(folder: Path, storage: str | None, name: str | None) -> optuna.Study:
    """The study of ``folder`` (its journal by default; a study folder copied elsewhere, such as
    ``results/hpo-default-ppo``, keeps its one study), or ``name`` in ``storage``."""
    if storage is None and not folder.is_dir():
        raise ValueError(f"{folder} does not exist: give the folder hpo.run wrote the study to "
                         "(runs/hpo/kin-panda-ALGO by default)")  # fmt: skip
    if storage is None and not (folder / "journal.log").is_file():
        raise ValueError(
            f"{folder} is not a study folder (it holds no journal.log, which hpo.run writes); "
            f"for a study in a database, give --storage (or ${STORAGE_ENV})"
        )
    backend, _ = open_storage(storage, folder)
    study_name = name or folder.name
    if name is None and storage is None:  # a copied folder: its journal holds one study
        names = [s.study_name for s in optuna.get_all_study_summaries(backend)]
        study_name = names[0] if len(names) == 1 else study_name
    try:
        return optuna.load_study(study_name=study_name, storage=backend)
    except KeyError:
        raise ValueError(f"no study {study_name!r} in {folder}: give --study-name") from None
