"""The journal file: a torn last record repaired or sealed, a damaged one refused by line."""

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
from optuna.storages import JournalStorage
from optuna.storages.journal import JournalFileBackend
from optuna.trial import TrialState

from hpo.journal import SEAL, JournalDamaged, OwnedJournalLock, complete_length, cut_journal
from hpo.storage import (
    open_storage,
)
from tests.hpo.studies import TINY, load, run

ROOT = Path(__file__).resolve().parents[2]


RECORD = b'{"op_code":1,"worker_id":"w","study_id":0}'


def test_a_journal_is_read_up_to_its_last_complete_record():
    records = RECORD + b"\n" + RECORD + b"\n"
    assert complete_length(records) == len(records)
    assert complete_length(records + RECORD[:20]) == len(records)  # cut mid-write
    assert complete_length(records + RECORD[:20] + b"\n") == len(records)  # invalid, then \n
    assert complete_length(records + b"\x00\x00\x00") == len(records)  # a full disk's zeros
    assert complete_length(records + b"{}\n") == len(records)  # JSON, but no record
    assert complete_length(RECORD[:20]) == 0 and complete_length(b"") == 0


@pytest.mark.parametrize(
    ("line", "reason"),
    [(b"42", "a JSON int, not an object"), (b"{}", "op_code None is no operation"),
     (b'{"op_code": 99}', "op_code 99 is no operation"),
     (b'{"op_code": 8, "worker_id": "w"}', "op_code 8 without trial_id, user_attr"),
     (b'{"op_code": 2, "worker_id": "w", "study_id": 0, "user_attr": {}}', "one attribute")],
)  # fmt: skip
def test_a_middle_line_that_is_json_but_no_record_is_named_and_can_be_cut(line, reason, tmp_path):
    """Issue 50 item 5: ``42``, ``{}`` and ``{"op_code": 99}`` in a journal's middle were a
    TypeError, KeyError or AssertionError in Optuna, and ``cut`` found nothing to cut."""
    path = tmp_path / "journal.log"
    study = optuna.create_study(study_name="s", storage=open_storage(str(path), tmp_path)[0])
    study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=3)
    lines = path.read_bytes().splitlines(keepends=True)
    damaged = len(lines) // 2 + 1  # 1-based
    lines[damaged - 1] = line + b"\n"
    path.write_bytes(b"".join(lines))
    with pytest.raises(JournalDamaged, match=f"line {damaged} is not a journal record") as error:
        optuna.load_study(study_name="s", storage=open_storage(str(path), tmp_path)[0])
    assert reason in str(error.value) and "python -m hpo.storage cut" in str(error.value)
    kept, _ = cut_journal(path)
    assert kept == damaged - 1
    optuna.load_study(study_name="s", storage=open_storage(str(path), tmp_path)[0])


@pytest.mark.slow
def test_a_torn_journal_is_repaired_and_the_rerun_completes_the_study(tmp_path, capsys):
    # The study's first sitting in a process of its own, which is gone by the rerun, as after
    # a crash (this process's own trials would look alive to the rerun).
    command = [sys.executable, "-m", "hpo.run", "--out", str(tmp_path), *TINY, "--n-trials", "3"]
    subprocess.run([*command, "--workers", "1"], check=True, capture_output=True)
    journal = tmp_path / "kin-panda-ppo" / "journal.log"
    whole = journal.read_bytes()
    journal.write_bytes(whole[:-25])  # the last record cut short, as a crash mid-write leaves it
    capsys.readouterr()
    assert run(tmp_path, "--n-trials", "3", "--workers", "1") == 0
    err = capsys.readouterr().err
    assert "last record was incomplete" in err and "torn file kept as journal.log.torn-" in err
    (torn,) = journal.parent.glob("journal.log.torn-*")
    assert torn.read_bytes() == whole[:-25]  # the torn file, as it was
    trials = load(tmp_path).get_trials()
    counted = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(counted) == 3  # exactly the study's trial count
    assert all(t.state != TrialState.RUNNING for t in trials)
    assert run(tmp_path, "--n-trials", "3", "--workers", "1") == 0  # readable from then on
    assert "incomplete" not in capsys.readouterr().err
    assert len(list(journal.parent.glob("journal.log.torn-*"))) == 1


def test_a_record_torn_while_workers_live_is_cut_and_stock_optuna_reads_the_journal(
    tmp_path, capsys
):
    """Issue 37.3: a third writer dies mid-append under the lock; the live workers' next append
    cuts the torn line (its bytes kept beside the journal) and every later opening reads the
    whole study. Issue 52 item 5: stock Optuna's JournalStorage, and so optuna-dashboard, open
    it too (a sealed line made them raise JSONDecodeError)."""
    path = tmp_path / "journal.log"
    workers = [open_storage(str(path), tmp_path)[0] for _ in range(2)]
    studies = [optuna.create_study(study_name="s", storage=workers[0])]
    studies.append(optuna.load_study(study_name="s", storage=workers[1]))
    studies[0].optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=2)
    record = path.read_bytes().splitlines(keepends=True)[-1]
    with path.open("ab") as handle:  # a writer killed 40 bytes into its record
        handle.write(record[:40])
    capsys.readouterr()
    for study in studies * 2:  # both live workers go on, in turn
        study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=1)
    assert "cut, the bytes kept as journal.log.torn-" in capsys.readouterr().err
    (kept,) = tmp_path.glob("journal.log.torn-*")
    assert kept.read_bytes() == record[:40]
    assert all(json.loads(line) for line in path.read_bytes().splitlines())
    fresh = optuna.load_study(study_name="s", storage=open_storage(str(path), tmp_path)[0])
    values = [t.value for t in fresh.get_trials()]
    assert len(values) == 6 and all(v is not None for v in values)
    assert values == [t.value for t in studies[0].get_trials()]
    stock = JournalStorage(JournalFileBackend(str(path)))
    assert [t.value for t in optuna.load_study(study_name="s", storage=stock).trials] == values


@pytest.mark.slow
def test_a_damaged_middle_record_is_refused_by_line_and_cut_keeps_the_trials_before(
    tmp_path, capsys
):
    """Issue 37.3: a record damaged in a finished journal is one line naming journal.log and
    its line, nothing changed; ``python -m hpo.storage cut`` keeps every trial before it and
    the rerun completes the study."""
    # The first sitting in a process of its own, gone by the rerun: the trial the cut leaves
    # running is then a dead worker's (this process's own would look alive).
    command = [sys.executable, "-m", "hpo.run", "--out", str(tmp_path), *TINY, "--n-trials", "3"]
    subprocess.run([*command, "--workers", "1"], check=True, capture_output=True)
    journal = tmp_path / "kin-panda-ppo" / "journal.log"
    lines = journal.read_bytes().splitlines(keepends=True)
    before = [(t.number, t.value) for t in load(tmp_path).get_trials()]
    finished = [i for i, line in enumerate(lines) if b'"state":1' in line]  # trials complete
    damaged = finished[1] + 1  # the second trial's end: its state record, 1-based
    lines[damaged - 1] = lines[damaged - 1].replace(b'"state":1', b'"state"!1')
    journal.write_bytes(b"".join(lines))
    damaged_bytes = journal.read_bytes()
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        run(tmp_path, "--n-trials", "3", "--workers", "1")
    assert exit_info.value.code == 2
    (err,) = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert f"journal.log line {damaged:,} is not a journal record" in err
    assert "python -m hpo.storage cut" in err
    assert journal.read_bytes() == damaged_bytes  # nothing changed
    # The command the error names, as a user runs it (until 2026-12-21 it stopped with a
    # NameError run this way: its main ran before the functions below it were defined).
    cut = subprocess.run([sys.executable, "-m", "hpo.storage", "cut", str(journal)],
                         capture_output=True, text=True)  # fmt: skip
    assert cut.returncode == 0, cut.stderr
    assert f"cut to its {damaged - 1:,} records before the damage" in cut.stdout
    (copy,) = journal.parent.glob("journal.log.damaged-*")
    assert copy.read_bytes() == damaged_bytes
    assert run(tmp_path, "--n-trials", "3", "--workers", "1") == 0
    trials = load(tmp_path).get_trials()
    assert [(t.number, t.value) for t in trials[:1]] == before[:1]  # the trial before, kept
    counted = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(counted) == 3


def test_a_lock_whose_owner_died_is_released_at_once(tmp_path, caplog):
    """Issue 50 item 11: after a SIGKILL a rerun waited out Optuna's 30 s grace period, with
    warnings, before it could write the journal."""
    path = tmp_path / "journal.log"
    lock = OwnedJournalLock(str(path))
    dead = subprocess.Popen(["true"])
    dead.wait()
    lock_file = Path(lock._lock_file)
    lock_file.write_text(f"{socket.gethostname()}:{dead.pid}")  # its owner killed mid-hold
    start = time.monotonic()
    assert lock.acquire()
    assert time.monotonic() - start < 1.0 and "taking longer" not in caplog.text
    assert lock_file.read_text() == f"{socket.gethostname()}:{os.getpid()}"  # signed
    assert not OwnedJournalLock(str(path)).release_if_dead()  # a live owner's is kept
    lock.release()
    assert not lock_file.exists()
    lock_file.write_text(f"another-machine:{dead.pid}")  # not ours to judge: Optuna's rule
    assert not OwnedJournalLock(str(path)).release_if_dead() and lock_file.exists()


def test_a_journal_sealed_before_2026_12_23_is_still_read(tmp_path, capsys):
    path = tmp_path / "journal.log"
    study = optuna.create_study(study_name="s", storage=open_storage(str(path), tmp_path)[0])
    study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=2)
    values = [t.value for t in study.trials]
    lines = path.read_bytes().splitlines(keepends=True)
    lines.insert(len(lines) - 1, lines[-1][:30] + SEAL + b"\n")  # as the old writer sealed one
    path.write_bytes(b"".join(lines))
    again = optuna.load_study(study_name="s", storage=open_storage(str(path), tmp_path)[0])
    assert [t.value for t in again.trials] == values
    assert "a record torn by a writer that died mid-append; skipped" in capsys.readouterr().err
