"""One training run: a job, its checkpoints, evaluations and resume.

A run is one (config, seed) pair trained into its own folder (``algos.train``'s docstring shows
the layout; :mod:`algos.runs.folder` reads it). :func:`train_run` trains ours, or
Stable-Baselines3's agent on the same config (:mod:`algos.runs.sb3_run`), and resumes an
interrupted run from the later of its last checkpoint and its resume point; :mod:`algos.runs.many`
trains many, stacked in one process or over worker processes.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

import kin_panda
from algos.agent import Agent, NonFiniteError
from algos.config import config_from_dict, save_config, write_json
from algos.evaluate import evaluate
from algos.provenance import exact_resume, record_resume
from algos.registry import agent_class
from algos.runs.folder import (
    MetricsLog,
    checkpoint_path,
    evaluation_path,
    read_evaluation,
    read_result,
    resume_path,
    run_record,
    sb3_checkpoint_path,
    write_result,
)
from algos.runs.processes import FolderLock
from algos.threads import thread_settings

LIBRARIES = ("ours", "sb3")
"""Whose agent trains: ours (algos/) or Stable-Baselines3's with the same config."""


class OutOfTime(BaseException):
    """A run's ``deadline`` passed while it trained (raised from its training callback, so at
    the next rollout or 1,000 off-policy env steps, in any thread; a BaseException, as
    KeyboardInterrupt, so no ``except Exception`` on the way out of training swallows it). The
    run stops as a Ctrl-C stops it: its folder keeps the points it reached, and it resumes."""


def check_deadline(deadline: float | None) -> None:
    """Raise :class:`OutOfTime` once the clock (``time.time()``) is past ``deadline``."""
    if deadline is not None and time.time() >= deadline:
        raise OutOfTime()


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
    deadline: float | None = None
    """Stop training with :class:`OutOfTime` once ``time.time()`` passes this (a study's time
    budget; our agents only), at the next callback; not part of the request."""

    @property
    def target(self) -> int:
        """The env step this call trains to."""
        return self.timesteps if self.stop_at is None else min(self.stop_at, self.timesteps)


PAUSED = "paused"
"""The status of a run stopped at its job's ``stop_at``: resumable, no ``result.json``."""


def train_run(job: RunJob) -> dict[str, Any]:
    """Train, checkpoint and evaluate one run (resuming it if it was interrupted).

    Returns the run's result (what ``result.json`` holds). A diverging run (NaN) ends with
    ``status="diverged"`` and the checkpoints it reached; the experiment carries on. The run's
    folder is owned by this process while it trains (:class:`algos.runs.processes.FolderLock`): a
    run another live process is training raises :class:`algos.runs.processes.FolderBusy`.
    """
    folder = Path(job.folder)
    result = read_result(folder)
    if result is not None:
        return result
    with FolderLock(folder):
        result = read_result(folder)  # finished by its owner while this process waited
        return result if result is not None else _train_owned_run(job)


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
        from algos.runs.sb3_run import train_sb3_run  # SB3 is an optional extra; it imports us

        return train_sb3_run(job, config)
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
            agent.threads = job.torch_threads
            self.resumed_from: int | None = None
        else:
            agent = point.agent
            self.resumed_from = agent.num_timesteps
            saved = agent.saved_numerics
            agent.threads = job.torch_threads
            same_mode = getattr(agent, "saved_in_group", None) == group
            done = agent.num_timesteps >= job.target  # nothing left to train in this sitting
            exact = exact_resume(agent.run_state_restored, saved, job.torch_threads)
            exact = exact and (same_mode or done)
            record_resume(folder, agent.num_timesteps, exact=exact,
                          threads=thread_settings(job.torch_threads))  # fmt: skip
        self.agent: Agent = agent
        step = agent.num_timesteps
        due = [c for c in job.checkpoints if c <= step]
        self.evals = {c: records[c] if c in records else evaluation_of(folder, c, job) for c in due}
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
            self.evals[c] = evaluation_of(self.folder, c, self.job, agent)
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
        check_deadline(self.job.deadline)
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
        return write_result(self.job, run_record(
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
        return run_record(self.job, PAUSED, None, self.agent.num_timesteps, self.evals, elapsed,
                           self.start_steps, self.resumed_from,
                           {**self._provenance(), **(extra or {})})  # fmt: skip

    def _provenance(self) -> dict[str, Any]:
        """The threads this sitting held (:func:`algos.threads.thread_settings`), and
        ``stacked_with``: the seeds the run trained stacked with, in this or an earlier sitting
        (our SAC agents keep it in their saved state)."""
        stacked = getattr(self.agent, "stacked_with", None)
        record: dict[str, Any] = {"threads": thread_settings(self.job.torch_threads)}
        return record if stacked is None else {**record, "stacked_with": list(stacked)}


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


def evaluation_of(folder: Path, c: int, job: RunJob, agent: Agent | None = None) -> dict[str, Any]:
    """The paper's test of checkpoint ``c``, run on ``agent`` (at its step) or on the
    checkpoint's file, and written to eval/ (:func:`read_evaluation` reads it back)."""
    path = evaluation_path(folder, c)
    if agent is None and job.library == "sb3":  # a checkpoint saved just before a kill
        from algos import sb3

        config = config_from_dict(agent_class(job.algo).config_class, job.config)
        agent = sb3.load_sb3(job.algo, config, sb3_checkpoint_path(folder, c))
    elif agent is None:
        agent = agent_class(job.algo).load(checkpoint_path(folder, c))
    result = evaluate(agent, n_targets=job.n_targets, seed=job.eval_seed, threads=job.torch_threads)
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
    return run_record(job, PAUSED, None, job.target, evals, 0.0, job.target, None)
