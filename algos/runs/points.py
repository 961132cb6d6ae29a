"""The saved states a run can go on from (its checkpoints and resume point, :func:`run_points`),
and its evaluations: made from an agent or a checkpoint's file, read back from ``eval/``.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from algos.clips import record_clip
from algos.core.agent import Agent
from algos.core.config import config_from_dict
from algos.core.io import write_json
from algos.evaluate import evaluate, evaluate_returns, score_for
from algos.registry import agent_class, load_sb3
from algos.runs.folder import (
    checkpoint_path,
    evaluation_path,
    read_evaluation,
    run_record,
    sb3_checkpoint_path,
)
from algos.runs.job import PAUSED, RunJob
from kin_panda import ENV_ID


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
    field = score_for(job.env).field
    records = {c: read_evaluation(folder, c, field) for c in job.checkpoints}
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
    """The paper's test of checkpoint ``c`` (on an env other than the reach task, the mean
    return of ``job.eval_episodes`` episodes), run on ``agent`` (at its step) or on the
    checkpoint's file, and written to eval/ (:func:`read_evaluation` reads it back). With
    ``job.video``, its clip first (``clips/step_<steps>.gif``): a run killed between the two
    evaluates the checkpoint again and records the clip again, so every evaluation has one."""
    path = evaluation_path(folder, c)
    if agent is None and job.library == "sb3":  # a checkpoint saved just before a kill
        config = config_from_dict(agent_class(job.algo).config_class, job.config)
        agent = load_sb3(job.algo, config, sb3_checkpoint_path(folder, c), env_id=job.env)
    elif agent is None:
        agent = agent_class(job.algo).load(checkpoint_path(folder, c))
    if job.video:
        record_clip(agent, Path(folder) / "clips" / f"step_{c}.gif", job.video)
    if job.env != ENV_ID:
        result: Any = evaluate_returns(agent, job.env, job.eval_episodes, job.eval_seed,
                                       threads=job.torch_threads)  # fmt: skip
    else:
        result = evaluate(agent, n_targets=job.n_targets, seed=job.eval_seed,
                          threads=job.torch_threads)  # fmt: skip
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
    evals = {c: read_evaluation(folder, c, score_for(job.env).field) for c in due}
    if job.target not in due or any(e is None for e in evals.values()):
        return None
    return run_record(job, PAUSED, None, job.target, evals, 0.0, job.target, None)
