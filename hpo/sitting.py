"""One sitting of a study: what it is asked to do (:class:`StudyRequest`, what ``python -m
hpo.run``'s command line parses into), this process as worker 0 (with the progress bar) and
``--workers - 1`` spawned ones, each on its own storage connection, and the sitting's record in
the study (its wall time, against which the time budget counts)."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import multiprocessing
import os
import platform
import signal
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import optuna
import torch
from tqdm import tqdm

from algos.core.provenance import cpu_model
from algos.core.threads import DEFAULT_THREADS, thread_settings
from algos.parsing import at_least, folder_name
from algos.registry import algorithm, stacking_algos
from hpo.errors import StudyError
from hpo.storage import STORAGE_ENV, HeartbeatOptions, open_storage
from hpo.study import StudySettings, make_pruner, make_sampler
from hpo.workers import SITTING_KEY, run_worker
from kin_panda import ENV_ID

OPTIONS = {
    "timesteps": "--timesteps", "space": "--space", "base": "--base", "enqueue": "--enqueue",
    "n_startup_trials": "--n-startup-trials", "pruner": "--pruner",
    "n_evaluations": "--n-evaluations", "score_last": "--score-last", "metric": "--metric",
    "eval_targets": "--eval-targets", "seeds": "--seeds", "sampler_seed": "--sampler-seed",
    "multivariate": "--multivariate", "constant_liar": "--constant-liar", "env": "--env",
    "env_packages": "--env-package", "eval_episodes": "--eval-episodes",
}  # fmt: skip
""":class:`StudySettings`' fields by their ``hpo.run`` option (``eval_seed`` has none)."""


@dataclasses.dataclass(frozen=True)
class StudyRequest:
    """A sitting of a study, as data: what ``python -m hpo.run``'s command line parses into,
    and what ``hpo.report --run-study`` builds its study from. :meth:`for_algo` fills what is
    not given from the algorithm's default study (``algos.registry``); :meth:`command` gives
    the ``hpo.run`` arguments that ask for it."""

    settings: StudySettings
    n_trials: int
    time_budget_h: float | None
    """Wall time of the whole study, over every sitting; None: no budget."""
    resume_every: int
    """Env steps between a trial's resume points (0: none)."""
    workers: int = 2
    storage: str | None = None
    """RDB URL or journal path; None: ``$KIN_PANDA_STORAGE``, else the study folder's journal."""
    study_name: str | None = None
    """None: ``kin-panda-ALGO`` (``kin-panda-ALGO-ENV`` on an env other than the reach task)."""
    heartbeat: HeartbeatOptions = dataclasses.field(default_factory=HeartbeatOptions)
    stack_seeds: int = 1
    out: Path = Path("runs/hpo")
    validate: int = 0
    """Then train the this many best trials again to 100K steps on unseen seeds (0: none)."""
    quiet: bool = False

    def __post_init__(self) -> None:
        at_least("--n-trials", self.n_trials)
        at_least("--workers", self.workers)
        at_least("--validate", self.validate, 0)
        at_least("--resume-every", self.resume_every, 0)
        stacks = algorithm(self.settings.algo).stack is not None
        if self.stack_seeds < 1 or (self.stack_seeds > 1 and not stacks):
            stacking = " or ".join(a.upper() for a in stacking_algos())
            raise ValueError(f"--stack-seeds={self.stack_seeds}: >= 1, and above 1 for "
                             f"{stacking} only (our {stacking} is the agent that trains "
                             "stacked)")  # fmt: skip
        folder_name(self.name, "--study-name")

    @classmethod
    def for_algo(cls, settings: StudySettings, **fields: Any) -> StudyRequest:
        """A sitting of a study of ``settings``: its algorithm's default study for the space
        (trials, budget, resume points), then ``fields``."""
        study = algorithm(settings.algo).study(settings.space)
        defaults = {"n_trials": study.n_trials, "time_budget_h": study.time_budget_h,
                    "resume_every": study.resume_every}  # fmt: skip
        return cls(settings=settings, **{**defaults, **fields})

    @property
    def name(self) -> str:
        if self.study_name is not None:
            return self.study_name
        env = self.settings.env
        return f"kin-panda-{self.settings.algo}" + ("" if env == ENV_ID else f"-{env}")

    @property
    def folder(self) -> Path:
        return self.out / self.name

    @property
    def storage_used(self) -> str | None:
        """The storage the sitting opens: ``storage``, else ``$KIN_PANDA_STORAGE``, else None
        (the study folder's journal)."""
        return self.storage or os.environ.get(STORAGE_ENV) or None

    def command(self) -> list[str]:
        """The ``hpo.run`` arguments that ask for this sitting (its fields that are not their
        defaults), as the study records its command."""
        settings = self.settings
        base = StudySettings.for_algo(settings.algo, space=settings.space)
        default = StudyRequest.for_algo(base)
        if settings.eval_seed != base.eval_seed:
            raise ValueError(f"eval_seed={settings.eval_seed}: hpo.run has no option for it")
        argv = ["--algo", settings.algo]
        for field, flag in OPTIONS.items():
            value = getattr(settings, field)
            if field != "space" and value == getattr(base, field):
                continue
            if field == "space" and value == algorithm(settings.algo).default_space:
                continue
            if isinstance(value, bool):
                argv += [flag]
            elif field == "enqueue":
                argv += [flag, *value]
            elif field == "env_packages":
                argv += [part for package in value for part in (flag, package)]
            else:
                argv += [
                    flag,
                    ",".join(map(str, value)) if isinstance(value, tuple) else str(value),
                ]
        options = {
            "--n-trials": (self.n_trials, default.n_trials),
            "--time-budget": (hours_text(self.time_budget_h), hours_text(default.time_budget_h)),
            "--resume-every": (self.resume_every, default.resume_every),
            "--workers": (self.workers, default.workers),
            "--storage": (self.storage, None),
            "--study-name": (self.study_name, None),
            "--heartbeat-interval": (self.heartbeat.interval, default.heartbeat.interval),
            "--grace-period": (self.heartbeat.grace, default.heartbeat.grace),
            "--retry-stale": (self.heartbeat.retry, default.heartbeat.retry),
            "--stack-seeds": (self.stack_seeds, default.stack_seeds),
            "--out": (self.out, default.out),
            "--validate": (self.validate, default.validate),
        }  # fmt: skip
        for flag, (value, unset) in options.items():
            if value != unset:
                argv += [flag, str(value)]
        return argv + (["--quiet"] if self.quiet else [])


def training_args(folder: Path, every: int, stack: int = 1) -> dict[str, Any]:
    """``run_worker``'s training arguments: trials' resume points under ``folder/resume/`` (or
    none), and the SAC seeds trained together."""
    return {"resume_folder": folder / "resume" if every else None, "save_every": every,
            "stack": stack}  # fmt: skip


def worker_process(
    storage: str | None,
    heartbeat: HeartbeatOptions,
    folder: str,
    name: str,
    settings: StudySettings,
    n_trials: int,
    index: int,
    stored: int,
    deadline: float | None,
    resume_every: int,
    stack: int = 1,
) -> None:
    """A spawned worker: its own storage connection, a sampler seeded apart from the others
    (and from earlier sittings': ``stored`` trials were in the study when this one began)."""
    torch.set_num_threads(1)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    backend, _ = open_storage(storage, Path(folder), heartbeat)
    study = optuna.load_study(
        study_name=name,
        storage=backend,
        sampler=make_sampler(settings, worker=index, stored=stored),
        pruner=make_pruner(settings),
    )
    try:
        run_worker(study, settings, n_trials, Path(folder) / "slots.lock", deadline=deadline,
                   **training_args(Path(folder), resume_every, stack))  # fmt: skip
    except KeyboardInterrupt:  # the trial is recorded as interrupted
        pass
    except StudyError as error:  # the storage went bad under it (a damaged line): one line
        print(f"worker {index}: {error}", file=sys.stderr, flush=True)
        sys.exit(1)


ETA_AFTER = 5
"""Trials finished in a sitting before its progress bar shows a time to go."""
NO_ETA_FORMAT = "{desc}: {n_fmt}/{total_fmt} [{elapsed}, time to go after 5 trials]{postfix}"


def run_workers(
    study: optuna.Study, request: StudyRequest, stored: int, deadline: float | None
) -> bool:
    """This process is worker 0 (with the progress bar); ``--workers - 1`` more are spawned.
    Returns True when interrupted."""
    settings, folder, name = request.settings, request.folder, request.name
    context = multiprocessing.get_context("spawn")
    children = [
        context.Process(
            target=worker_process,
            args=(
                request.storage_used,
                request.heartbeat,
                str(folder),
                name,
                settings,
                request.n_trials,
                index,
                stored,
                deadline,
                request.resume_every,
                request.stack_seeds,
            ),
        )
        for index in range(1, request.workers)
    ]
    for child in children:
        child.start()
    initial = finished_trials(study)
    # smoothing=0: the ETA from the mean time per trial of this sitting, shown only once
    # ETA_AFTER trials have finished in it (a pruned trial ends in seconds, a full one takes
    # minutes, so the first trial's time alone was wrong by up to 10x)
    bar = tqdm(total=request.n_trials, initial=initial, unit="trial", desc="trials done",
               smoothing=0, disable=request.quiet, bar_format=NO_ETA_FORMAT)  # fmt: skip

    def on_trial(_: optuna.trial.FrozenTrial) -> None:
        bar.n = finished_trials(study)
        if bar.n - initial >= ETA_AFTER:
            bar.bar_format = None  # tqdm's own, with the time to go
        best = [t.value for t in study.get_trials(deepcopy=False) if t.value is not None]
        if best:
            bar.set_postfix(best=f"{max(best):.4f}", refresh=False)
        bar.refresh()

    interrupted = False
    try:
        run_worker(study, settings, request.n_trials, folder / "slots.lock", on_trial=on_trial,
                   deadline=deadline,
                   **training_args(folder, request.resume_every, request.stack_seeds))  # fmt: skip
        while any(child.is_alive() for child in children):
            time.sleep(1.0)
            on_trial(None)  # type: ignore[arg-type]
    except KeyboardInterrupt:
        interrupted = True
        for child in children:
            if child.is_alive():
                os.kill(child.pid, signal.SIGINT)  # type: ignore[arg-type]
    finally:
        for child in children:
            child.join(timeout=120)
        on_trial(None)  # type: ignore[arg-type]
        bar.close()
    return interrupted


class SittingRecord:
    """This sitting's record in the study (its own attribute, :data:`hpo.workers.SITTING_KEY`):
    written when it begins, again every :data:`HEARTBEAT_S` while it runs (from a thread of its
    own) and when it ends. A sitting killed outright (SIGKILL) keeps its time up to its last
    heartbeat, so the study's time budget, over every sitting, counts it."""

    def __init__(self, study: optuna.Study, workers: int, time_budget_h: float | None) -> None:
        self.study, self.start = study, time.time()
        started = datetime.fromtimestamp(self.start, UTC).isoformat(timespec="milliseconds")
        self.key = f"{SITTING_KEY}{started}:{platform.node()}:{os.getpid()}"
        self.record: dict[str, Any] = {
            "started": started, "wall_s": 0.0, "workers": workers, "interrupted": False,
            "out_of_time": False, "ended": False, "time_budget_h": time_budget_h,
            "host": platform.node(), "cpu": cpu_model(),
            "threads": thread_settings(DEFAULT_THREADS),
        }  # fmt: skip
        self._lock = threading.Lock()
        self._write()
        self._stop = threading.Event()
        self._beat = threading.Thread(target=self._heartbeat, daemon=True, name="sitting")
        self._beat.start()

    def _write(self, **final: Any) -> None:
        with self._lock:
            self.record.update(wall_s=round(time.time() - self.start, 1), **final)
            self.study.set_user_attr(self.key, dict(self.record))

    def _heartbeat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            with contextlib.suppress(Exception):  # a storage hiccup: the next beat, or close
                self._write()

    def close(self, interrupted: bool, out_of_time: bool) -> None:
        """The sitting's last record: its whole wall time and how it ended."""
        self._stop.set()
        self._beat.join()
        self._write(interrupted=interrupted, out_of_time=out_of_time, ended=True)


HEARTBEAT_S = 10.0
"""Seconds between a sitting's records while it runs: a kill loses at most this much of its
time from the study's budget."""


def finished_trials(study: optuna.Study) -> int:
    """Trials towards the total that have finished (complete or pruned)."""
    done = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    return len(study.get_trials(deepcopy=False, states=done))


def hours_text(hours: float | None) -> str:
    """A time budget as ``--time-budget`` reads it back: ``1.5h``, or ``none``."""
    return "none" if hours is None else f"{hours:g}h"


MAX_BUDGET_H = 10_000.0
"""The longest ``--time-budget``, in hours (over a year): the budget's timer cannot take one
past the platform's time range (``--time-budget 1e9`` failed every trial)."""


def parse_hours(text: str) -> float | None:
    """``--time-budget``: hours (``4``, ``4h``, ``1.5``), minutes (``90m``), or ``none`` or any
    zero (``0``, ``0.0``, ``0m``) for no budget; at most :data:`MAX_BUDGET_H`."""
    value = text.strip().lower()
    if value == "none":
        return None
    scale = 1.0
    if value.endswith(("h", "m")):
        value, scale = value[:-1], 1.0 if value.endswith("h") else 1 / 60
    try:
        hours = float(value) * scale
    except ValueError:
        hours = math.nan
    if hours == 0:
        return None
    if not (math.isfinite(hours) and 0 < hours <= MAX_BUDGET_H):
        raise ValueError(
            f"--time-budget {text!r}: hours (4, 4h) or minutes (90m), at most "
            f"{MAX_BUDGET_H:,.0f} h, or none (or 0) for no budget"
        )
    return hours
