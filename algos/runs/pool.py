"""Many runs: seeds of one config trained together in one process (:func:`train_stacked`), and
an experiment's jobs over worker processes (:func:`run_jobs`), each run trained by one process
at a time (:class:`algos.runs.processes.FolderLock`).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from algos.core.config import config_from_dict, save_config, without_seed
from algos.registry import agent_class, algorithm
from algos.runs.folder import read_result
from algos.runs.job import RunJob
from algos.runs.points import paused_on_record
from algos.runs.processes import FolderBusy, FolderLock, map_in_processes
from algos.runs.trainer import OursRun, ours_points, train_run


def train_stacked(jobs: Sequence[RunJob]) -> dict[str, dict[str, Any] | None]:
    """Train runs of one config (seeds apart) together, as one group of the algorithm's
    ``stack`` (``algos.registry``; SAC's :class:`algos.sac.stacked.StackedSAC`): each run keeps its
    own folder, metrics, checkpoints, evaluations and resume points, in a solo run's format (a
    stacked run resumes alone or stacked). ``result.json`` records the seeds it was stacked with.

    Returns each folder's result, or None for a run another live process is training. Runs
    already complete are read back; the others go on together from the latest step they all
    have a usable point at (:class:`OursRun`)."""
    results: dict[str, dict[str, Any] | None] = {}
    locks: list[FolderLock] = []
    try:
        owned = []
        for job in jobs:
            result = read_result(Path(job.folder))
            if result is not None:
                results[job.folder] = result
                continue
            lock = FolderLock(Path(job.folder))
            try:
                lock.acquire()
            except FolderBusy:
                results[job.folder] = None
                continue
            locks.append(lock)
            result = read_result(Path(job.folder))  # finished by its owner while we waited
            if result is not None:
                results[job.folder] = result
            else:
                owned.append(job)
        if not owned:
            return results
        torch.set_num_threads(owned[0].torch_threads)
        cls = agent_class(owned[0].algo)
        seeds = tuple(job.seed for job in owned)
        found = [ours_points(job) for job in owned]
        # The members go on from the latest step at which every one of them has a usable
        # point, so that they train in step (a kill between two members' saves leaves them
        # apart); a member with a later point goes back to it and trains the same steps again.
        common = set.intersection(*({p.step for p in points} for points, _ in found))
        at = max(common, default=0)
        for job, (points, _) in zip(owned, found, strict=True):
            if points and points[0].step > at:
                print(f"{job.label} seed {job.seed} goes on from {at:,} env steps, not from "
                      f"its {points[0].step:,}, to train in step with seeds {list(seeds)}",
                      file=sys.stderr, flush=True)  # fmt: skip
        runs = []
        for job, points in zip(owned, found, strict=True):
            config = config_from_dict(cls.config_class, job.config)
            Path(job.folder).mkdir(parents=True, exist_ok=True)
            save_config(config, Path(job.folder) / "config.json", algo=job.algo, label=job.label,
                        seed=job.seed)  # fmt: skip
            runs.append(OursRun(job, config, points, at_most=at, group=seeds))
        del found, points  # every point read, with its agent: only the ones going on are kept
        by_agent = {id(run.agent): run for run in runs}
        todo = owned[0].target - runs[0].agent.num_timesteps
        group = None
        try:
            if todo > 0:
                stack = algorithm(owned[0].algo).stack
                assert stack is not None  # stack_jobs groups only what stacks
                group = stack([run.agent for run in runs])
                # Every member's checkpoints and resume point are saved before any is
                # evaluated, so a kill during the evaluations leaves the members in step.
                group.learn(
                    todo,
                    callback=lambda a, m: by_agent[id(a)].record(a, m),
                    progress_bar=owned[0].progress_bar,
                    after_callbacks=lambda: [run.evaluate_saved() for run in runs],
                )
                # Checkpoints the budget reached between callbacks, saved while the members are
                # still in the group, so their saved state records the group they trained in.
                for k in group.active():
                    group.sync(k)
                    runs[k].save_remaining()
                group.release()  # each agent solo again, as it finished
            else:
                for run in runs:
                    run.save_remaining()
        except BaseException:
            for run in runs:
                run.log.close()
            raise
        for k, (job, run) in enumerate(zip(owned, runs, strict=True)):
            error = None if group is None else group.errors.get(k)
            if error is not None:
                results[job.folder] = run.finish("diverged", str(error))
            else:
                results[job.folder] = run.finish("complete", None)
        return results
    finally:
        for lock in locks:
            lock.release()


def try_train_stacked(jobs: Sequence[RunJob]) -> list[tuple[str, dict[str, Any] | None]]:
    """:func:`train_stacked` as the worker pool's task: (folder, result or None) per run."""
    return list(train_stacked(jobs).items())


def stack_jobs(jobs: Sequence[RunJob], stack: int) -> list[tuple[RunJob, ...]]:
    """The jobs in tasks of at most ``stack`` seeds of one config (our agents of an algorithm
    that stacks, ``algos.registry``; others and ``stack`` 1: one job per task), in order."""
    if stack < 1:
        raise ValueError(f"--stack-seeds={stack}: must be >= 1")
    groups: dict[Any, list[RunJob]] = {}
    for job in jobs:
        if stack > 1 and algorithm(job.algo).stack is not None and job.library == "ours":
            key: Any = (job.label, json.dumps(without_seed(job.config), sort_keys=True))
        else:
            key = job.folder
        groups.setdefault(key, []).append(job)
    return [tuple(g[i : i + stack]) for g in groups.values() for i in range(0, len(g), stack)]


def try_train_run(job: RunJob) -> tuple[str, dict[str, Any] | None]:
    """(the run's folder, :func:`train_run`'s result), or None for a run that another live
    process is training: the worker pool's task."""
    try:
        return job.folder, train_run(job)
    except FolderBusy:
        return job.folder, None


def _task(jobs: tuple[RunJob, ...]) -> list[tuple[str, dict[str, Any] | None]]:
    """One worker task: a run alone, or several stacked (:func:`stack_jobs`)."""
    if len(jobs) == 1:
        return [try_train_run(jobs[0])]
    return try_train_stacked(jobs)


def run_jobs(
    jobs: Sequence[RunJob], workers: int, poll_s: float = 2.0, stack: int = 1
) -> list[dict[str, Any]]:
    """Run every job, ``workers`` processes at a time, with a progress bar over tasks (none
    when the jobs are ``quiet``); with
    ``stack`` > 1, up to that many seeds of one SAC config train together in one process
    (:func:`train_stacked`).

    Runs another process is training (a second copy of the same command) are left to it and
    waited for: taken up here only if their owner dies first, so every run is trained by one
    process at a time and the two commands share the runs between them.
    """
    results: dict[str, dict[str, Any]] = {}
    todo = []
    for job in jobs:
        paused = paused_on_record(job)
        if paused is None:
            todo.append(job)
        else:
            results[job.folder] = paused
    progress = not all(job.quiet for job in jobs)
    while todo:
        tasks = stack_jobs(todo, stack)
        unit = "run" if stack == 1 else "task"
        outcomes = {
            folder: result
            for task in map_in_processes(
                _task, tasks, workers, unit=unit, desc="runs", progress=progress
            )
            for folder, result in task
        }
        results.update({folder: r for folder, r in outcomes.items() if r is not None})
        busy = [job for job in todo if outcomes[job.folder] is None]
        if busy:
            print(f"{len(busy)} run(s) are being trained by another process; waiting for them",
                  file=sys.stderr, flush=True)  # fmt: skip
        todo = []
        while busy and not todo:
            time.sleep(poll_s)
            for job in busy:
                result = read_result(Path(job.folder))
                if result is not None:
                    results[job.folder] = result
                elif not FolderLock.is_held(Path(job.folder)):  # its owner died: ours now
                    todo.append(job)
            busy = [j for j in busy if j.folder not in results and j not in todo]
    return [results[job.folder] for job in jobs]
