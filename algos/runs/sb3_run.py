"""A run of Stable-Baselines3's agent (``algos.train --library sb3``) in a run folder of ours:
the same metrics, checkpoints, evaluations and resume points as our agents' runs, so the
report puts SB3's agent beside ours on one config.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from algos.core.provenance import record_resume
from algos.core.threads import held_threads
from algos.evaluate import score_for
from algos.peers import sb3
from algos.registry import algorithm, load_sb3, make_sb3
from algos.runs.folder import (
    MetricsLog,
    run_record,
    sb3_checkpoint_path,
    sb3_resume_path,
    write_result,
)
from algos.runs.job import RunJob, progress_line
from algos.runs.points import evaluation_of, run_points


def train_sb3_run(job: RunJob, config: Any) -> dict[str, Any]:
    """:func:`train_run` for Stable-Baselines3's agent: same folder, metrics, evaluations,
    checkpoints and resume points (an off-policy agent's with its replay buffer,
    ``algos.peers.sb3.save_sb3``)."""
    folder = Path(job.folder)
    score = score_for(job.env)
    include_buffer = algorithm(job.algo).replay_buffer
    points, records = run_points(
        job,
        lambda path: load_sb3(job.algo, config, path, include_buffer, env_id=job.env),
        lambda c: sb3_checkpoint_path(folder, c),
        sb3_resume_path(folder),
        companions=lambda path: [sb3.buffer_path(path)],
    )
    if points:
        model = points[0].agent
        resumed_from: int | None = int(model.num_timesteps)
        record_resume(folder, model.num_timesteps, exact=False)  # SB3 does not save its env
    else:
        model, resumed_from = make_sb3(job.algo, config, env_id=job.env), None
    due = [c for c in job.checkpoints if c <= model.num_timesteps]
    evals = {c: records[c] if c in records else evaluation_of(folder, c, job) for c in due}
    log = MetricsLog(folder, model.num_timesteps if resumed_from else None, job.tensorboard)
    start, start_steps = time.perf_counter(), model.num_timesteps
    next_save = model.num_timesteps + job.save_every

    def on_checkpoint(model: Any, c: int) -> None:
        nonlocal next_save
        sb3.save_sb3(model, sb3_checkpoint_path(folder, c), include_buffer)
        next_save = model.num_timesteps + job.save_every  # a checkpoint is a resume point too
        evals[c] = evaluation_of(folder, c, job, model)
        log.scalar(f"eval/{score.field}", evals[c][score.field], model.num_timesteps)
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
            with held_threads(job.torch_threads):  # as our agents hold theirs
                sb3.learn_sb3(model, job.timesteps - model.num_timesteps, pending,
                              on_checkpoint, on_metrics, on_point)  # fmt: skip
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
    return write_result(job, run_record(job, status, error, model.num_timesteps, evals, elapsed,
                                          start_steps, resumed_from))  # fmt: skip
