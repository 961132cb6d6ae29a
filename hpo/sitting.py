"""One sitting of a study: this process as worker 0 (with the progress bar) and ``--workers -
1`` spawned ones, each on its own storage connection, and the sitting's record in the study
(its wall time, against which the time budget counts)."""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing
import os
import platform
import signal
import time
from pathlib import Path
from typing import Any

import optuna
import torch
from tqdm import tqdm

from algos.provenance import cpu_model
from hpo.storage import HeartbeatOptions, open_storage
from hpo.study import StudySettings, make_pruner, make_sampler
from hpo.workers import run_worker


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
    with contextlib.suppress(KeyboardInterrupt):  # the trial is recorded as interrupted
        run_worker(study, settings, n_trials, Path(folder) / "slots.lock", deadline=deadline,
                   **training_args(Path(folder), resume_every, stack))  # fmt: skip


def run_workers(
    study: optuna.Study,
    settings: StudySettings,
    args: argparse.Namespace,
    folder: Path,
    name: str,
    stored: int,
    deadline: float | None,
) -> bool:
    """This process is worker 0 (with the progress bar); ``--workers - 1`` more are spawned.
    Returns True when interrupted."""
    context = multiprocessing.get_context("spawn")
    children = [
        context.Process(
            target=worker_process,
            args=(
                args.storage,
                args.heartbeat,
                str(folder),
                name,
                settings,
                args.n_trials,
                index,
                stored,
                deadline,
                args.resume_every,
                args.stack_seeds,
            ),
        )
        for index in range(1, args.workers)
    ]
    for child in children:
        child.start()
    bar = tqdm(total=args.n_trials, initial=finished_trials(study), unit="trial", desc="trials",
               disable=args.quiet)  # fmt: skip

    def on_trial(_: optuna.trial.FrozenTrial) -> None:
        bar.n = finished_trials(study)
        best = [t.value for t in study.get_trials(deepcopy=False) if t.value is not None]
        if best:
            bar.set_postfix(best=f"{max(best):.4f}", refresh=False)
        bar.refresh()

    interrupted = False
    try:
        run_worker(study, settings, args.n_trials, folder / "slots.lock", on_trial=on_trial,
                   deadline=deadline,
                   **training_args(folder, args.resume_every, args.stack_seeds))  # fmt: skip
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


def record_sitting(
    study: optuna.Study,
    started: str,
    wall_s: float,
    interrupted: bool,
    workers: int,
    out_of_time: bool = False,
    time_budget_h: float | None = None,
) -> None:
    """Append this command's wall time to the study's ``sittings``, so a study spread over
    several sittings has its whole wall time (a sitting killed outright, SIGKILL, is missing),
    which its time budget is counted against."""
    sittings = list(study.user_attrs.get("sittings", []))
    sittings.append({"started": started, "wall_s": round(wall_s, 1), "workers": workers,
                     "interrupted": interrupted, "out_of_time": out_of_time,
                     "time_budget_h": time_budget_h, "host": platform.node(),
                     "cpu": cpu_model()})  # fmt: skip
    study.set_user_attr("sittings", sittings)


def finished_trials(study: optuna.Study) -> int:
    """Trials towards the total that have finished (complete or pruned)."""
    done = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED)
    return len(study.get_trials(deepcopy=False, states=done))
