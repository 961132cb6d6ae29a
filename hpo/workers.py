"""The worker loop: trials handed out up to the study's total, run, recorded, re-run when stopped.

Several workers (processes on one machine, or machines sharing a database storage) run one
study: :class:`TrialSlots` hands out trials under a lock until the study holds its total, dead
workers' trials are failed and run again (:func:`reap_dead_workers`; a database storage's
heartbeat, :class:`Heartbeat`, finds them across machines), and :func:`run_worker` records each
trial's outcome: complete, pruned (a diverged one too), failed with its reason, or stopped by
Ctrl-C or the time budget and queued again (:func:`requeue`).
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import threading
import time
import warnings
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

from algos.core.agent import NonFiniteError
from algos.core.io import disk_full, disk_full_text
from algos.runs.processes import process_alive, sigint_held
from hpo.errors import StudyError
from hpo.journal import OwnedJournalLock
from hpo.study import COUNTED, StudySettings, requeue
from hpo.trial import OutOfTime, objective


def counted_trials(study: optuna.Study) -> int:
    """Completed, pruned and running trials: what the requested total counts."""
    return len(study.get_trials(deepcopy=False, states=COUNTED))


def worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def reap_dead_workers(study: optuna.Study) -> list[int]:
    """Fail the running trials of workers on this machine whose process is gone (a kill);
    returns their numbers. (Workers on other machines are found by the database storage's
    heartbeat instead: :func:`fail_stale`.)"""
    host = socket.gethostname()
    reaped = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        owner = t.user_attrs.get("worker", "")
        owner_host, _, pid = owner.rpartition(":")
        if owner_host != host or not pid.isdigit() or process_alive(int(pid)):
            continue
        reason = f"worker {owner} died"
        reasons = dict(study.user_attrs.get("dead_worker_trials", {}))
        reasons[str(t.number)] = reason
        study.set_user_attr("dead_worker_trials", reasons)
        # The trial's own record says why, and its config runs again, as a trial stopped from
        # outside does (a worker killed, or stopped by Ctrl-C before it could say so itself).
        study._storage.set_trial_user_attr(t._trial_id, "fail_reason", reason)
        study.tell(t.number, state=TrialState.FAIL, skip_if_finished=True)
        requeue(study, t)
        reaped.append(t.number)
    return reaped


def fail_stale(study: optuna.Study) -> None:
    """With a heartbeat storage (RDB), fail the running trials whose worker stopped beating
    (the storage's stale-trial callback, :class:`hpo.study.StaleTrialRequeue`, records why and
    queues their configs again)."""
    if not _heartbeat_enabled(study._storage):
        return
    with warnings.catch_warnings():  # "experimental" in Optuna's terms
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)


def _heartbeat_enabled(storage: Any) -> bool:
    """RDB storages made with a heartbeat interval (Optuna's BaseHeartbeat is not public)."""
    interval = getattr(storage, "get_heartbeat_interval", None)
    return callable(interval) and interval() is not None


class TooManyFailures(StudyError):
    """More trials failed than the study allows: something other than a config is wrong."""


class DiskFull(StudyError):
    """The disk filled while a trial trained: the trial was stopped as Ctrl-C stops one (failed
    with :data:`DISK_FULL`, its config queued to run again first), and the worker stops."""


DISK_FULL = "stopped: the disk is full (a rerun once there is space runs it again)"
"""The fail reason of a trial stopped by a full disk."""


OUT_OF_TIME = (
    "out of time: the study's time budget ran out (a rerun with a larger budget runs it again)"
)
"""The fail reason of a trial stopped by the time budget."""


INTERRUPTED = "interrupted (Ctrl-C)"
"""The fail reason of a trial stopped by Ctrl-C (or SIGTERM)."""


SITTING_KEY = "sitting:"
"""The prefix of a sitting's own study attribute (:class:`hpo.sitting.SittingRecord`): one key
per sitting, so two sittings at once never write over each other's record."""


def sittings(study: optuna.Study) -> list[dict[str, Any]]:
    """Every sitting of ``hpo.run`` on record, in the order they began: those kept in the list
    ``sittings`` (older studies) and each sitting's own attribute, including one
    killed outright, whose record holds its time up to its last heartbeat."""
    attrs = study.user_attrs
    found = [
        *attrs.get("sittings", []),
        *(v for k, v in attrs.items() if k.startswith(SITTING_KEY)),
    ]
    return sorted(found, key=lambda s: s["started"])


def spent_wall_s(study: optuna.Study) -> float:
    """The study's wall time so far: the union of its sittings' spans (two sittings at once
    count their overlap once), so a time budget and the summary's "Wall time" are real time."""
    spans = sorted(
        (start, start + s["wall_s"])
        for s in sittings(study)
        for start in [datetime.fromisoformat(s["started"]).timestamp()]
    )
    total, end = 0.0, -math.inf
    for start, stop in spans:
        if stop > end:
            total += stop - max(start, end)
            end = stop
    return total


def stopped(trial: optuna.trial.FrozenTrial) -> bool:
    """Whether a failed trial was stopped from outside (Ctrl-C, the time budget) rather than
    failing by itself: those do not count towards a study's failure limit."""
    return trial.user_attrs.get("fail_reason") in (INTERRUPTED, OUT_OF_TIME, DISK_FULL)


class TrialSlots:
    """Hands out trials until the study holds ``n_trials`` counted ones, across processes.

    Counting and asking happen under a file lock in the study's folder, so two workers on one
    machine never both take the last slot. Workers on several machines (a database storage)
    each hold their own lock: two of them can then take the last slot at the same moment, and
    the study ends one trial over the total at most per extra machine.
    """

    def __init__(
        self,
        study: optuna.Study,
        n_trials: int,
        lock_path: Path,
        max_failed: int | None = None,
        deadline: float | None = None,
    ) -> None:
        self.study = study
        self.n_trials = n_trials
        self.max_failed = n_trials if max_failed is None else max_failed
        self.lock = OwnedJournalLock(str(lock_path))
        self.deadline = deadline

    def next(self) -> optuna.Trial | None:
        if self.deadline is not None and time.time() >= self.deadline:
            return None  # the time budget is spent: no trial starts
        while not self.lock.acquire():
            time.sleep(0.01)
        try:
            reap_dead_workers(self.study)
            fail_stale(self.study)
            trials = self.study.get_trials(deepcopy=False)  # one read
            if sum(t.state in COUNTED for t in trials) >= self.n_trials:
                return None
            failed = sum(t.state == TrialState.FAIL and not stopped(t) for t in trials)
            if failed >= self.max_failed:
                raise TooManyFailures(
                    f"{failed} trials failed (the limit is {self.max_failed}); "
                    "see fail_reason in trials.csv"
                )
            with warnings.catch_warnings():  # heartbeats are beaten by Heartbeat, below
                warnings.filterwarnings("ignore", "Heartbeat of storage", UserWarning)
                trial = self._stopped_first(trials) or self.study.ask()
            trial.set_user_attr("worker", worker_id())
            return trial
        finally:
            self.lock.release()

    def _stopped_first(self, trials: list[optuna.trial.FrozenTrial]) -> optuna.Trial | None:
        """A waiting trial that runs a stopped one again (:func:`hpo.study.requeue`), claimed
        before any other: Optuna's ``ask`` takes the oldest waiting trial, which put a baseline
        stopped by Ctrl-C behind the configs enqueued after it, where the pruner judged it
        against them (issue 50 item 4). None: no such trial, ``ask`` as usual."""
        again = sorted((t for t in trials if t.state == TrialState.WAITING
                        and "requeued_from" in t.user_attrs),
                       key=lambda t: t.user_attrs["requeued_from"])  # fmt: skip
        storage = self.study._storage  # Optuna's own claim (ask's _pop_waiting_trial_id)
        for waiting in again:
            with contextlib.suppress(optuna.exceptions.UpdateFinishedTrialError):
                if storage.set_trial_state_values(waiting._trial_id, state=TrialState.RUNNING):
                    return optuna.Trial(self.study, waiting._trial_id)
        return None


class Heartbeat:
    """Records a running trial's heartbeat in a database storage from a background thread, as
    ``Study.optimize`` does (ask/tell does not)."""

    def __init__(self, study: optuna.Study, trial: optuna.Trial) -> None:
        storage = study._storage
        self.thread: threading.Thread | None = None
        if not _heartbeat_enabled(storage):
            return
        interval = storage.get_heartbeat_interval()
        self.stop = threading.Event()

        def beat() -> None:
            while True:
                storage.record_heartbeat(trial._trial_id)
                if self.stop.wait(interval):
                    return

        self.thread = threading.Thread(target=beat, daemon=True)
        self.thread.start()

    def close(self) -> None:
        if self.thread is not None:
            self.stop.set()
            self.thread.join()


def run_worker(
    study: optuna.Study,
    settings: StudySettings,
    n_trials: int,
    lock_path: Path,
    on_trial: Callable[[optuna.trial.FrozenTrial], None] | None = None,
    max_failed: int | None = None,
    deadline: float | None = None,
    resume_folder: Path | None = None,
    save_every: int = 0,
    stack: int = 1,
) -> int:
    """Run trials until the study holds ``n_trials`` completed, pruned or running ones, or the
    clock passes ``deadline`` (``time.time()``: the study's time budget); returns how many this
    worker ran.

    A trial that diverges (``NonFiniteError``) ends PRUNED, reason "diverged: ..." in
    ``user_attrs["pruned_reason"]``, so the sampler learns from it. One that raises any other
    error ends FAIL with its reason in ``user_attrs["fail_reason"]`` and the worker goes on (its
    slot is run again) until ``max_failed`` trials (default ``n_trials``) have failed by
    themselves. Ctrl-C ends the running trial FAIL (:data:`INTERRUPTED`) and re-raises. At the
    deadline the running trial ends FAIL (:data:`OUT_OF_TIME`) and no other starts. Either way
    its config is enqueued again (:func:`requeue`), and with ``resume_folder`` its runs go on
    from their last points (:func:`hpo.trial.objective`, every ``save_every`` env steps) when
    that config runs. ``stack``: SAC seeds of a trial trained together (:func:`objective`).
    """
    slots = TrialSlots(study, n_trials, lock_path, max_failed, deadline)
    ran = 0
    while True:
        start = time.perf_counter()
        trial = None
        try:
            # Asked with SIGINT held back: a Ctrl-C inside Optuna's lock release raised
            # FileNotFoundError (exit 1, not 130), and one between the ask and the return
            # left a running trial no worker recorded. Held, it lands once the trial is ours.
            with sigint_held():
                trial = slots.next()
        except KeyboardInterrupt:
            if trial is not None:
                _record_stopped(study, trial, INTERRUPTED, None, start)
            raise
        if trial is None:
            break
        value, state = None, TrialState.COMPLETE
        heartbeat = None
        try:
            heartbeat = Heartbeat(study, trial)
            value = objective(trial, settings, resume_folder, save_every, stack, deadline)
        except (OutOfTime, KeyboardInterrupt) as stop:  # stopped from outside
            reason = OUT_OF_TIME if isinstance(stop, OutOfTime) else INTERRUPTED
            _record_stopped(study, trial, reason, heartbeat, start)
            if isinstance(stop, KeyboardInterrupt):
                raise
            break
        except optuna.TrialPruned as pruned:
            trial.set_user_attr("pruned_reason", str(pruned))
            state = TrialState.PRUNED
        except NonFiniteError as error:
            # The config's fault, and TPE must learn from it: it ignores failed trials, and the
            # SAC study's TPE drew 16 diverging configs in a row from the region they came from
            # (learning rate 0.03-0.09, gamma 0.90). Pruned, as rl-zoo3 prunes a NaN trial: TPE
            # ranks a pruned trial with no evaluation below every other.
            trial.set_user_attr("pruned_reason", f"diverged: {error}")
            state = TrialState.PRUNED
        except Exception as error:  # the study survives a crashed trial, with the reason
            if disk_full(error):  # a stop from outside, as Ctrl-C: not the config's fault
                with sigint_held(), contextlib.suppress(OSError):  # the journal may be full too
                    if heartbeat is not None:
                        heartbeat.close()
                    trial.set_user_attr("fail_reason", DISK_FULL)
                    study.tell(trial, state=TrialState.FAIL)
                    requeue(study, trial)
                raise DiskFull(f"{disk_full_text(error)}; trial {trial.number} stopped and "
                               "queued to run again first: free some space and rerun the same "
                               "command") from None  # fmt: skip
            trial.set_user_attr("fail_reason", f"{type(error).__name__}: {error}")
            state = TrialState.FAIL
        with sigint_held():  # a Ctrl-C here lands once the outcome is on record
            if heartbeat is not None:
                heartbeat.close()
            trial.set_user_attr("wall_s", time.perf_counter() - start)
            frozen = study.tell(trial, value, state=state)
        ran += 1
        if on_trial is not None:
            on_trial(frozen)
    return ran


def _record_stopped(
    study: optuna.Study,
    trial: optuna.Trial,
    reason: str,
    heartbeat: Heartbeat | None,
    start: float,
) -> None:
    """A trial stopped from outside ended FAIL with ``reason`` and its config enqueued again,
    with SIGINT held back: a second Ctrl-C (the terminal signals every worker, and the first
    worker passes one on) must not cut the record short and leave the trial running with no
    reason and its config not enqueued again."""
    with sigint_held():
        if heartbeat is not None:
            heartbeat.close()
        trial.set_user_attr("fail_reason", reason)
        trial.set_user_attr("wall_s", time.perf_counter() - start)
        study.tell(trial, state=TrialState.FAIL)
        requeue(study, trial)
