"""One training run: a job, its metrics log, checkpoints, evaluations and resume.

A run is one (config, seed) pair trained into its own folder (``algos.train``'s docstring shows
the layout). :func:`train_run` trains ours, or Stable-Baselines3's agent on the same config, and
resumes an interrupted run from the later of its last checkpoint and its resume point.
"""

from __future__ import annotations

import bisect
import csv
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

import kin_panda
from algos.agent import Agent, NonFiniteError
from algos.config import (
    CorruptFile,
    config_from_dict,
    read_json,
    save_config,
    without_seed,
    write_json,
)
from algos.evaluate import evaluate
from algos.processes import FolderBusy, FolderLock, map_in_processes
from algos.provenance import record_resume
from algos.registry import agent_class, algorithm
from algos.stats import steps_to_converge

LIBRARIES = ("ours", "sb3")
"""Whose agent trains: ours (algos/) or Stable-Baselines3's with the same config."""
CURVE_METRIC = "ep_rew_mean"
"""The training curve: SB3's rollout/ep_rew_mean (mean return of the last 100 episodes)."""


DEFAULT_SAVE_EVERY = 10_000
"""Env steps between a run's resume points: a kill loses at most this much training (a SAC
run of the paper's best config trains about 20 env steps/s here, so 10,000 steps is ~8 min)."""


@dataclasses.dataclass(frozen=True)
class RunJob:
    """One (variant, seed) training run: everything a worker process needs."""

    algo: str
    label: str
    seed: int
    config: dict[str, Any]
    timesteps: int
    checkpoints: tuple[int, ...]
    n_targets: int
    eval_seed: int
    folder: str
    tensorboard: bool
    progress_bar: bool
    torch_threads: int
    library: str = "ours"
    """"ours" (algos/) or "sb3" (Stable-Baselines3's agent with the same config)."""
    save_every: int = DEFAULT_SAVE_EVERY
    """Env steps between resume points (``checkpoints/resume.pt``); 0: checkpoints only."""
    stop_at: int | None = None
    """Train no further than this env step in this call (our agents only): a run stopped there
    short of ``timesteps`` is paused, not finished (no ``result.json``; its checkpoints are
    written and a later call resumes it). Not part of the request, like ``save_every``."""
    quiet: bool = False
    """No progress lines on stderr (``--quiet``); not part of the request."""

    @property
    def target(self) -> int:
        """The env step this call trains to."""
        return self.timesteps if self.stop_at is None else min(self.stop_at, self.timesteps)


PAUSED = "paused"
"""The status of a run stopped at its job's ``stop_at``: resumable, no ``result.json``."""


class MetricsLog:
    """metrics.csv, one row per callback, flushed as written; TensorBoard beside it if asked."""

    def __init__(self, folder: Path, keep_until: int | None, tensorboard: bool) -> None:
        self.path = folder / "metrics.csv"
        rows = read_metrics(self.path) if keep_until is not None else []
        rows = [r for r in rows if r["timesteps"] <= (keep_until or 0)]
        self.fields: list[str] | None = list(rows[0]) if rows else None
        self.handle = self.path.open("w", newline="")
        self.writer: csv.DictWriter | None = None
        for row in rows:  # rows past the checkpoint resumed from are dropped
            self.write(row, to_tensorboard=False)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is optional
                pass
            else:
                self.tb = SummaryWriter(str(folder / "tensorboard"), purge_step=keep_until)

    def write(self, row: dict[str, float], to_tensorboard: bool = True) -> None:
        if self.writer is None:
            self.fields = self.fields or list(row)
            self.writer = csv.DictWriter(self.handle, self.fields, extrasaction="ignore")
            self.writer.writeheader()
        self.writer.writerow(row)
        self.handle.flush()
        if to_tensorboard and self.tb is not None:
            step = int(row["timesteps"])
            for key, value in row.items():
                if key != "timesteps":
                    self.tb.add_scalar(f"train/{key}", value, step)

    def scalar(self, tag: str, value: float, step: int) -> None:
        if self.tb is not None:
            self.tb.add_scalar(tag, value, step)

    def close(self) -> None:
        self.handle.close()
        if self.tb is not None:
            self.tb.close()


def read_metrics(path: Path) -> list[dict[str, float]]:
    """The rows of a metrics.csv as floats; a row cut short by a kill is dropped."""
    if not path.is_file():
        return []
    rows = []
    with path.open(newline="") as handle:
        for raw in csv.DictReader(handle):
            if None in raw or None in raw.values():  # too many or too few fields
                continue
            try:
                rows.append({k: float(v) for k, v in raw.items()})
            except ValueError:
                continue
    return rows


def checkpoint_path(folder: Path, checkpoint: int) -> Path:
    return folder / "checkpoints" / f"step_{checkpoint}.pt"


def evaluation_path(folder: Path, checkpoint: int) -> Path:
    """The paper's test of checkpoint ``checkpoint``, as :func:`_evaluation` writes it."""
    return folder / "eval" / f"step_{checkpoint}.json"


def resume_path(folder: Path) -> Path:
    """The run's latest resume point between checkpoints (overwritten; removed when done)."""
    return folder / "checkpoints" / "resume.pt"


def train_run(job: RunJob) -> dict[str, Any]:
    """Train, checkpoint and evaluate one run (resuming it if it was interrupted).

    Returns the run's result (what ``result.json`` holds). A diverging run (NaN) ends with
    ``status="diverged"`` and the checkpoints it reached; the experiment carries on. The run's
    folder is owned by this process while it trains (:class:`algos.processes.FolderLock`): a
    run another live process is training raises :class:`algos.processes.FolderBusy`.
    """
    folder = Path(job.folder)
    result = read_result(folder)
    if result is not None:
        return result
    with FolderLock(folder):
        result = read_result(folder)  # finished by its owner while this process waited
        return result if result is not None else _train_owned_run(job)


def train_stacked(jobs: Sequence[RunJob]) -> dict[str, dict[str, Any] | None]:
    """Train runs of one config (seeds apart) together, as one group of the algorithm's
    ``stack`` (``algos.registry``; SAC's :class:`algos.stacked.StackedSAC`): each run keeps its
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


def stacked_groups(results: Iterable[dict[str, Any]]) -> list[tuple[int, ...]]:
    """The seed groups that trained together in one process (``stacked_with`` in each run's
    ``result.json``), in seed order; none for runs that trained alone."""
    groups = {tuple(r["stacked_with"]) for r in results if len(r.get("stacked_with") or []) > 1}
    return sorted(groups)


def process_wall_s(results: Iterable[dict[str, Any]]) -> float:
    """The training wall time of the processes behind ``results`` (each run's
    ``training_wall_s``, over all its sittings), summed: seeds stacked in one process
    (``stacked_with``) share its time, which counts once."""
    groups: dict[tuple[Any, ...], float] = {}
    for r in results:
        key = (r.get("label"), *(r.get("stacked_with") or [r["seed"]]))
        groups[key] = max(groups.get(key, 0.0), r.get("training_wall_s") or 0.0)
    return sum(groups.values())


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


def _train_owned_run(job: RunJob) -> dict[str, Any]:
    torch.set_num_threads(job.torch_threads)
    folder = Path(job.folder)
    cls = agent_class(job.algo)
    config = config_from_dict(cls.config_class, job.config)
    folder.mkdir(parents=True, exist_ok=True)
    save_config(config, folder / "config.json", algo=job.algo, label=job.label, seed=job.seed)
    if job.library == "sb3":
        if job.stop_at is not None:
            raise ValueError("stop_at: SB3's runs train to their budget in one call")
        return _train_sb3_run(job, config)
    return _learn_alone(OursRun(job, config))


def _learn_alone(run: OursRun) -> dict[str, Any]:
    """Train one :class:`OursRun` to its budget by itself and finish it."""
    status, error = "complete", None
    try:
        if run.job.target > run.agent.num_timesteps:
            run.agent.learn(
                run.job.target - run.agent.num_timesteps,
                callback=run.callback,
                progress_bar=run.job.progress_bar,
            )
    except NonFiniteError as diverged:
        status, error = "diverged", str(diverged)
    except BaseException:  # Ctrl-C, a stop: the rows so far are flushed, the run resumes
        run.log.close()
        raise
    return run.finish(status, error)


def ours_points(job: RunJob) -> tuple[list[Point], dict[int, dict[str, Any]]]:
    """:func:`run_points` for a run of our agent."""
    cls, folder = agent_class(job.algo), Path(job.folder)
    return run_points(job, lambda path: cls.load(path, env=kin_panda.ENV_ID),
                      lambda c: checkpoint_path(folder, c), resume_path(folder))  # fmt: skip


class OursRun:
    """One run of our agent in its folder: resumed (or made) on construction, then trained by
    whoever calls ``agent.learn`` with :meth:`callback` (alone, or as a member of a
    :class:`algos.stacked.StackedSAC`), and closed by :meth:`finish`. The callback writes the
    metrics rows, the checkpoints with their evaluations, and the resume points.

    The run goes on from its latest usable point (:func:`run_points`; ``found`` when the caller
    has read them) at or before ``at_most`` env steps. Checkpoints and evaluations at or before
    that point are kept as they are on record; every one past it is written again, when the
    training reaches it, from the agent at its step: never one from a later agent. ``group``
    names the seeds this sitting trains stacked with (None: alone): a resume is recorded exact
    only where the saved state was trained the same way, since stacking rounds differently."""

    def __init__(
        self,
        job: RunJob,
        config: Any,
        found: tuple[list[Point], dict[int, dict[str, Any]]] | None = None,
        at_most: int | None = None,
        group: tuple[int, ...] | None = None,
    ) -> None:
        self.job, folder = job, Path(job.folder)
        self.folder = folder
        cls = agent_class(job.algo)
        points, records = found if found is not None else ours_points(job)
        point = next((p for p in points if at_most is None or p.step <= at_most), None)
        if point is None:
            agent = cls(config, env=kin_panda.ENV_ID)
            self.resumed_from: int | None = None
        else:
            agent = point.agent
            self.resumed_from = agent.num_timesteps
            same_mode = getattr(agent, "saved_in_group", None) == group
            done = agent.num_timesteps >= job.target  # nothing left to train in this sitting
            exact = agent.run_state_restored and (same_mode or done)
            record_resume(folder, agent.num_timesteps, exact=exact)
        self.agent: Agent = agent
        step = agent.num_timesteps
        due = [c for c in job.checkpoints if c <= step]
        self.evals = {c: records[c] if c in records else _evaluation(folder, c, job) for c in due}
        self.pending = [c for c in job.checkpoints if c > step]
        self.unevaluated: list[int] = []  # saved, their evaluations to come
        self.log = MetricsLog(folder, step if self.resumed_from else None, job.tensorboard)
        self.start, self.start_steps = time.perf_counter(), step
        self.next_save = step + job.save_every

    def save_checkpoint(self, agent: Agent, c: int) -> None:
        """Checkpoint ``c``'s file from ``agent`` (at its step); its evaluation is
        :meth:`evaluate_saved`'s."""
        agent.save(checkpoint_path(self.folder, c), **agent.resume_options)
        self.next_save = agent.num_timesteps + self.job.save_every  # a resume point too
        self.unevaluated.append(c)

    def evaluate_saved(self) -> None:
        """The paper's test of the checkpoints saved since the last call (the agent has not
        trained since: a stacked group saves every member before it evaluates any)."""
        agent = self.agent
        while self.unevaluated:
            c = self.unevaluated.pop(0)
            self.evals[c] = _evaluation(self.folder, c, self.job, agent)
            self.log.scalar("eval/success_rate", self.evals[c]["success_rate"], agent.num_timesteps)
            progress_line(self.job, agent.num_timesteps, self.start_steps, self.start,
                          self.evals[c])  # fmt: skip

    def record(self, agent: Agent, metrics: dict[str, float]) -> bool:
        """The callback's first half: the metrics row, the checkpoints due and the resume
        point, saved; nothing evaluated."""
        self.log.write({"timesteps": float(agent.num_timesteps), **metrics})
        while self.pending and agent.num_timesteps >= self.pending[0]:
            self.save_checkpoint(agent, self.pending.pop(0))
        if self.job.save_every and agent.num_timesteps >= self.next_save and self.pending:
            agent.save(resume_path(self.folder), **agent.resume_options)
            self.next_save = agent.num_timesteps + self.job.save_every
            progress_line(self.job, agent.num_timesteps, self.start_steps, self.start)
        return True

    def callback(self, agent: Agent, metrics: dict[str, float]) -> bool:
        """The agent's callback for a run trained alone: :meth:`record`, then the evaluations."""
        self.record(agent, metrics)
        self.evaluate_saved()
        return True

    def save_remaining(self) -> None:
        """The checkpoints the agent has reached that are still to save (a budget or a
        ``stop_at`` reached between callbacks), saved from the agent as it ended; evaluated by
        :meth:`finish` or :meth:`pause`."""
        while self.pending and self.agent.num_timesteps >= self.pending[0]:
            self.save_checkpoint(self.agent, self.pending.pop(0))

    def finish(
        self, status: str, error: str | None, extra: dict[str, Any] | None = None
    ) -> dict[str, Any]:
        """Checkpoints still due (a budget reached between callbacks), then ``result.json``; a
        complete run stopped short of its budget (``job.stop_at``) is :meth:`pause` d instead."""
        stopped = self.job.stop_at is not None and self.agent.num_timesteps < self.job.timesteps
        if status == "complete" and stopped:
            return self.pause(extra)
        try:
            if status == "complete":
                self.save_remaining()
            self.evaluate_saved()
        finally:
            self.log.close()
        if not self.pending:  # every checkpoint written: the resume point has served
            resume_path(self.folder).unlink(missing_ok=True)
        elapsed = time.perf_counter() - self.start
        extra = {**self._provenance(), **(extra or {})}
        return _write_result(self.job, _run_record(
            self.job, status, error, self.agent.num_timesteps, self.evals, elapsed,
            self.start_steps, self.resumed_from, extra))  # fmt: skip

    def pause(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        """Stopped at ``job.stop_at``: the checkpoints due so far written (each one a resume
        point), no ``result.json``; returns what the run has, with status :data:`PAUSED`."""
        try:
            self.save_remaining()
            self.evaluate_saved()
        finally:
            self.log.close()
        elapsed = time.perf_counter() - self.start
        return _run_record(self.job, PAUSED, None, self.agent.num_timesteps, self.evals, elapsed,
                           self.start_steps, self.resumed_from,
                           {**self._provenance(), **(extra or {})})  # fmt: skip

    def _provenance(self) -> dict[str, Any]:
        """``stacked_with``: the seeds the run trained stacked with, in this or an earlier
        sitting (our SAC agents keep it in their saved state)."""
        stacked = getattr(self.agent, "stacked_with", None)
        return {} if stacked is None else {"stacked_with": list(stacked)}


def progress_line(
    job: RunJob,
    steps: int,
    start_steps: int,
    start: float,
    evaluation: dict[str, Any] | None = None,
) -> None:
    """A run's progress as one line on stderr, at its resume points and evaluations, when it
    has no progress bar of its own (``--jobs`` > 1: the parent's bar counts finished runs only,
    and a SAC run can take hours): its steps, speed and time to go, and the success measured."""
    if job.progress_bar or job.quiet:
        return
    elapsed = time.perf_counter() - start
    rate = (steps - start_steps) / elapsed if elapsed > 0 else 0.0
    if steps > job.target:  # a rollout or vector step can end past the target: done
        line = f"{job.label} seed {job.seed}: {steps:,} env steps, done ({rate:.1f}/s)"
    else:
        left = f", {tqdm.format_interval((job.target - steps) / rate)} to go" if rate > 0 else ""
        line = f"{job.label} seed {job.seed}: {steps:,} of {job.target:,} env steps"
        line += f" ({rate:.1f}/s{left})"
    if evaluation is not None:
        line += f"; success {evaluation['success_rate']:.2%} on {evaluation['n_targets']:,} targets"
    print(line, file=sys.stderr, flush=True)


@dataclasses.dataclass(frozen=True)
class Point:
    """A saved state a run can go on from: a checkpoint's file or the resume point."""

    step: int
    """The env steps the saved agent has taken."""
    path: Path
    checkpoint: int | None
    """The checkpoint this file is (None: the resume point between checkpoints)."""
    agent: Any = dataclasses.field(default=None, compare=False, repr=False)
    """The agent as :func:`run_points` read it (with its env): the run goes on from this one
    instead of reading the file a second time."""


def run_points(
    job: RunJob,
    load: Callable[[Path], Any],
    checkpoint: Callable[[int], Path],
    resume: Path,
    companions: Callable[[Path], Sequence[Path]] = lambda path: (),
) -> tuple[list[Point], dict[int, dict[str, Any]]]:
    """The run's points it can go on from, latest first, and its evaluations on record (by
    checkpoint, :func:`read_evaluation`). The points are each read with ``load`` (checkpoint
    ``c``'s file at ``checkpoint(c)``, the resume point at ``resume``), and usable: every
    checkpoint the point is past has its evaluation on record or a readable file to make it
    from. A point past a checkpoint that has neither would leave it to a later agent, so it is
    passed over, with one line, for an earlier one (or a fresh start).

    A file that cannot be read (truncated, foreign) is set aside as ``<name>.damaged`` (with
    its ``companions``, such as SB3's replay buffer), with one line on stderr naming it, and the
    run goes on from the next valid point."""
    folder = Path(job.folder)
    files = [(c, checkpoint(c)) for c in job.checkpoints if checkpoint(c).is_file()]
    if resume.is_file():
        files.append((None, resume))
    points = []
    for c, path in files:
        try:
            agent = load(path)
        except ValueError as error:  # AgentFileError, or SB3's unreadable model or buffer
            for damaged in (path, *companions(path)):
                if damaged.is_file():
                    damaged.replace(damaged.with_name(f"{damaged.name}.damaged"))
            print(f"skipped: {error} (set aside as {path.name}.damaged); going on from the "
                  "run's next valid point", file=sys.stderr, flush=True)  # fmt: skip
            continue
        points.append(Point(int(agent.num_timesteps), path, c, agent))
    points.sort(key=lambda p: (p.step, p.checkpoint is not None), reverse=True)
    records = {c: read_evaluation(folder, c) for c in job.checkpoints}
    recorded = {c: r for c, r in records.items() if r is not None}
    files_ok = {p.checkpoint for p in points if p.checkpoint is not None}
    usable = []
    for point in points:
        missing = [c for c in job.checkpoints
                   if c <= point.step and c not in recorded and c not in files_ok]  # fmt: skip
        if missing:
            print(f"{folder / 'checkpoints' / point.path.name} ({point.step:,} env steps) is past "
                  f"checkpoint {missing[0]:,}, which has neither its file nor its evaluation: "
                  "going on from an earlier point", file=sys.stderr, flush=True)  # fmt: skip
        else:
            usable.append(point)
    return usable, recorded


def read_result(folder: Path) -> dict[str, Any] | None:
    """The run's ``result.json``, or None for a run not finished. One that cannot be read is
    set aside as ``result.json.damaged``, said in one line, and the run is finished again from
    its checkpoints and evaluations (nothing is lost: they are its record)."""
    path = folder / "result.json"
    if not path.is_file():
        return None
    try:
        return read_json(path, "set aside as result.json.damaged; the run is finished again")
    except CorruptFile as error:
        path.replace(path.with_name("result.json.damaged"))
        print(f"{error} from its checkpoints", file=sys.stderr, flush=True)
        return None


def read_evaluation(folder: Path, c: int) -> dict[str, Any] | None:
    """Checkpoint ``c``'s evaluation on record in ``eval/``, or None: none, or one that cannot
    be read (said in one line naming the file: the run makes it again from its checkpoint, or
    trains to it again)."""
    path = evaluation_path(folder, c)
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        record, reason = None, f"not readable JSON ({error})"
    else:
        reason = "not an evaluation of this checkpoint"
        fits = isinstance(record, dict) and record.get("checkpoint") == c
        if not fits or not isinstance(record.get("success_rate"), int | float):
            record = None
    if record is None:
        print(f"{path}: {reason}; ignored, the run evaluates checkpoint {c:,} again",
              file=sys.stderr, flush=True)  # fmt: skip
    return record


def _write_result(job: RunJob, result: dict[str, Any]) -> dict[str, Any]:
    """Write ``result.json`` (a :func:`_run_record`) and return it."""
    write_json(Path(job.folder) / "result.json", result)
    return result


def _run_record(
    job: RunJob,
    status: str,
    error: str | None,
    timesteps: int,
    evals: dict[int, dict[str, Any]],
    elapsed: float,
    start_steps: int,
    resumed_from: int | None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The run's evaluations, convergence and speed (and ``extra``, such as the seeds a stacked
    run trained with): what ``result.json`` holds."""
    folder = Path(job.folder)
    resumes = folder / "resumes.json"
    convergence = curve_convergence(read_curve(folder))
    result = {
        "algo": job.algo,
        "library": job.library,
        "label": job.label,
        "seed": job.seed,
        "status": status,
        "error": error,
        "timesteps": timesteps,
        "evaluations": [evals[c] for c in sorted(evals)],
        "convergence_steps": convergence,
        "wall_s": elapsed,  # this sitting's, as the rate below
        "env_steps_per_s": (timesteps - start_steps) / max(elapsed, 1e-9),
        "training_wall_s": training_wall_s(folder, elapsed),
        "resumed_from": resumed_from,
        "resumes": json.loads(resumes.read_text()) if resumes.is_file() else [],
        **(extra or {}),
    }
    return result


def training_wall_s(folder: Path, this_sitting: float | None = None) -> float | None:
    """The run's training wall time over all its sittings, in seconds.

    ``metrics.csv``'s ``wall_s`` restarts at each resume (``resumes.json`` gives the step each
    sitting went on from, and the rows past it were dropped), so this is the last value of each
    sitting's rows, summed; ``this_sitting``, when given, stands for the last sitting's. Work a
    kill lost past the point the next sitting resumed from is not counted. ``None`` when the log
    has no ``wall_s`` (Stable-Baselines3's runs)."""
    rows = [r for r in read_metrics(folder / "metrics.csv") if "wall_s" in r]
    if not rows:
        return this_sitting
    resumes = folder / "resumes.json"
    starts = [int(e["from"]) for e in json.loads(resumes.read_text())] if resumes.is_file() else []
    steps = [r["timesteps"] for r in rows]
    ends = {bisect.bisect_right(steps, start) - 1 for start in starts}  # steps only grow
    earlier = sum(rows[i]["wall_s"] for i in ends if 0 <= i < len(rows) - 1)
    if len(rows) - 1 in ends:  # the last sitting went on past every row and wrote none
        return float(earlier + rows[-1]["wall_s"] + (this_sitting or 0.0))
    return float(earlier + (rows[-1]["wall_s"] if this_sitting is None else this_sitting))


def read_curve(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """The run's training curve from ``metrics.csv``: (steps, values) where the value stands."""
    rows = [r for r in read_metrics(folder / "metrics.csv") if CURVE_METRIC in r]
    steps = np.array([r["timesteps"] for r in rows])
    values = np.array([r[CURVE_METRIC] for r in rows])
    keep = np.isfinite(values)
    return steps[keep], values[keep]


def curve_convergence(curve: tuple[np.ndarray, np.ndarray]) -> float:
    """Steps until a :func:`read_curve` curve converges (:func:`algos.stats.steps_to_converge`);
    nan for an empty one."""
    steps, values = curve
    return steps_to_converge(steps, values) if steps.size else math.nan


def sb3_checkpoint_path(folder: Path, checkpoint: int) -> Path:
    return folder / "checkpoints" / f"step_{checkpoint}.zip"


def sb3_resume_path(folder: Path) -> Path:
    """An SB3 run's latest resume point (with its buffer beside it, off-policy)."""
    return folder / "checkpoints" / "resume.zip"


def _train_sb3_run(job: RunJob, config: Any) -> dict[str, Any]:
    """:func:`train_run` for Stable-Baselines3's agent: same folder, metrics, evaluations,
    checkpoints and resume points (an off-policy agent's with its replay buffer,
    ``algos.sb3.save_sb3``)."""
    from algos import sb3

    folder = Path(job.folder)
    include_buffer = algorithm(job.algo).replay_buffer
    points, records = run_points(
        job,
        lambda path: sb3.load_sb3(job.algo, config, path, include_buffer),
        lambda c: sb3_checkpoint_path(folder, c),
        sb3_resume_path(folder),
        companions=lambda path: [sb3.buffer_path(path)],
    )
    if points:
        model = points[0].agent
        resumed_from: int | None = int(model.num_timesteps)
        record_resume(folder, model.num_timesteps, exact=False)  # SB3 does not save its env
    else:
        model, resumed_from = sb3.make_sb3(job.algo, config), None
    due = [c for c in job.checkpoints if c <= model.num_timesteps]
    evals = {c: records[c] if c in records else _evaluation(folder, c, job) for c in due}
    log = MetricsLog(folder, model.num_timesteps if resumed_from else None, job.tensorboard)
    start, start_steps = time.perf_counter(), model.num_timesteps
    next_save = model.num_timesteps + job.save_every

    def on_checkpoint(model: Any, c: int) -> None:
        nonlocal next_save
        sb3.save_sb3(model, sb3_checkpoint_path(folder, c), include_buffer)
        next_save = model.num_timesteps + job.save_every  # a checkpoint is a resume point too
        evals[c] = _evaluation(folder, c, job, model)
        log.scalar("eval/success_rate", evals[c]["success_rate"], model.num_timesteps)
        progress_line(job, model.num_timesteps, start_steps, start, evals[c])

    def on_point(model: Any) -> None:
        nonlocal next_save
        pending = any(c not in evals for c in job.checkpoints)
        if job.save_every and model.num_timesteps >= next_save and pending:
            sb3.save_sb3(model, sb3_resume_path(folder), include_buffer)
            next_save = model.num_timesteps + job.save_every
            progress_line(job, model.num_timesteps, start_steps, start)

    def on_metrics(model: Any, row: dict[str, float]) -> None:
        log.write({"timesteps": float(model.num_timesteps), **row})

    pending = [c for c in job.checkpoints if c > model.num_timesteps]  # the rest are on record
    status, error = "complete", None
    try:
        if pending:
            sb3.learn_sb3(model, job.timesteps - model.num_timesteps, pending, on_checkpoint,
                          on_metrics, on_point)  # fmt: skip
    except ValueError as diverged:  # torch.distributions rejects NaN parameters
        if "invalid values" not in str(diverged):
            raise
        status, error = "diverged", str(diverged).splitlines()[0]
    finally:
        log.close()
    if all(c in evals for c in job.checkpoints):  # the resume point has served
        for path in (sb3_resume_path(folder), sb3.buffer_path(sb3_resume_path(folder))):
            path.unlink(missing_ok=True)
    elapsed = time.perf_counter() - start
    return _write_result(job, _run_record(job, status, error, model.num_timesteps, evals, elapsed,
                                          start_steps, resumed_from))  # fmt: skip


def _evaluation(folder: Path, c: int, job: RunJob, agent: Agent | None = None) -> dict[str, Any]:
    """The paper's test of checkpoint ``c``, run on ``agent`` (at its step) or on the
    checkpoint's file, and written to eval/ (:func:`read_evaluation` reads it back)."""
    path = evaluation_path(folder, c)
    if agent is None and job.library == "sb3":  # a checkpoint saved just before a kill
        from algos import sb3

        config = config_from_dict(agent_class(job.algo).config_class, job.config)
        agent = sb3.load_sb3(job.algo, config, sb3_checkpoint_path(folder, c))
    elif agent is None:
        agent = agent_class(job.algo).load(checkpoint_path(folder, c))
    result = evaluate(agent, n_targets=job.n_targets, seed=job.eval_seed)
    record = {"checkpoint": c, "timesteps": agent.num_timesteps, **result.to_dict()}
    write_json(path, record)
    return record


def paused_on_record(job: RunJob) -> dict[str, Any] | None:
    """A run asked to stop short of its budget (``job.stop_at``) whose evaluations up to there
    are all on record: its :data:`PAUSED` result, read from ``eval/`` with nothing loaded or
    trained; None for any other run. A decision at ``stop_at`` needs the evaluations, not the
    weights, so a committed folder (evaluations kept, checkpoints not) is decided again as it
    was; the weights are rebuilt, by the same deterministic training, only if the run goes on."""
    folder = Path(job.folder)
    if job.stop_at is None or job.target >= job.timesteps or (folder / "result.json").is_file():
        return None
    due = [c for c in job.checkpoints if c <= job.target]
    evals = {c: read_evaluation(folder, c) for c in due}
    if job.target not in due or any(e is None for e in evals.values()):
        return None
    return _run_record(job, PAUSED, None, job.target, evals, 0.0, job.target, None)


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
