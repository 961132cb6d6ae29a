"""One training run: a job, its checkpoints, evaluations and resume.

A run is one (config, seed) pair trained into its own folder (``algos.train``'s docstring shows
the layout; :mod:`algos.runs.folder` reads it). :func:`train_run` trains ours, or
Stable-Baselines3's agent on the same config (:mod:`algos.runs.sb3_run`), and resumes an
interrupted run from the later of its last checkpoint and its resume point; :mod:`algos.runs.pool`
trains many, stacked in one process or over worker processes.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch

from algos.core.agent import Agent, NonFiniteError
from algos.core.config import config_from_dict, save_config
from algos.core.envs import import_env_packages
from algos.core.provenance import exact_resume, record_resume
from algos.core.threads import thread_settings
from algos.evaluate import score_for
from algos.registry import agent_class
from algos.runs.folder import (
    MetricsLog,
    checkpoint_path,
    read_result,
    resume_path,
    run_record,
    write_result,
)
from algos.runs.job import PAUSED, RunJob, check_deadline, progress_line
from algos.runs.points import Point, evaluation_of, run_points
from algos.runs.processes import FolderLock
from algos.runs.sb3_run import train_sb3_run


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
    import_env_packages(job.env_packages)  # in this process too: they register job.env
    folder = Path(job.folder)
    cls = agent_class(job.algo)
    config = config_from_dict(cls.config_class, job.config)
    folder.mkdir(parents=True, exist_ok=True)
    save_config(config, folder / "config.json", algo=job.algo, label=job.label, seed=job.seed)
    if job.library == "sb3":
        if job.stop_at is not None:
            raise ValueError("stop_at: SB3's runs train to their budget in one call")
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
    return run_points(job, lambda path: cls.load(path, env=job.env),
                      lambda c: checkpoint_path(folder, c), resume_path(folder))  # fmt: skip


class OursRun:
    """One run of our agent in its folder: resumed (or made) on construction, then trained by
    whoever calls ``agent.learn`` with :meth:`callback` (alone, or as a member of a
    :class:`algos.sac.stacked.StackedSAC`), and closed by :meth:`finish`. The callback writes the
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
            agent = cls(config, env=job.env)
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
            field = score_for(self.job.env).field
            self.log.scalar(f"eval/{field}", self.evals[c][field], agent.num_timesteps)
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
        """The threads this sitting held (:func:`algos.core.threads.thread_settings`), and
        ``stacked_with``: the seeds the run trained stacked with, in this or an earlier sitting
        (our SAC agents keep it in their saved state)."""
        stacked = getattr(self.agent, "stacked_with", None)
        record: dict[str, Any] = {"threads": thread_settings(self.job.torch_threads)}
        return record if stacked is None else {**record, "stacked_with": list(stacked)}
