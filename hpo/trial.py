"""One trial: its config's runs on every seed, trained a rung at a time, reported, pruned, scored.

The objective of a study (:mod:`hpo.study`), run by its workers (:mod:`hpo.workers`). A trial is its
seeds' runs (:mod:`algos.runs.trainer`, the one thing that trains, checkpoints and resumes), each
with the trial's scored steps (the rungs) as its checkpoints: it trains them to a rung and pauses
(``RunJob.stop_at``), reports the rung's mean score to the pruner, and goes on or stops. The runs'
folder, keyed by the trial's config, is its resume point: a trial stopped from outside (Ctrl-C, the
time budget, the end of a sitting) has its config enqueued again, and when that config runs its runs
go on from their last point, their evaluations on record are reported again, and the trial scores
what the uninterrupted one would have.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import optuna

from algos.core.agent import NonFiniteError
from algos.core.config import config_to_dict
from algos.core.threads import DEFAULT_THREADS
from algos.evaluate import score_of
from algos.registry import algorithm
from algos.runs.folder import read_metrics
from algos.runs.job import OutOfTime, RunJob, check_deadline
from algos.runs.points import paused_on_record
from algos.runs.pool import train_stacked
from algos.runs.trainer import train_run
from hpo.study import StudySettings, scored_steps, trial_config

__all__ = ["OutOfTime", "RunDiverged", "check_deadline", "objective", "stack_groups",
           "trial_folder"]  # fmt: skip


class RunDiverged(NonFiniteError):
    """One of a trial's runs diverged (its result's ``error`` says where)."""

    def __init__(self, message: str) -> None:
        RuntimeError.__init__(self, message)


def trial_folder(resume_folder: Path, config: Any) -> Path:
    """The folder of a trial's runs under ``resume_folder``: keyed by a hash of its config, so a
    requeued trial (its stopped one's config) finds the stopped one's runs."""
    text = json.dumps(config_to_dict(config), sort_keys=True)
    return Path(resume_folder) / hashlib.sha256(text.encode()).hexdigest()[:16]


def objective(
    trial: optuna.Trial,
    settings: StudySettings,
    resume_folder: Path | None = None,
    save_every: int = 0,
    stack: int = 1,
    deadline: float | None = None,
) -> float:
    """Train the trial's config on every seed, evaluate at each scored step, report, score.

    With ``resume_folder``, the trial's runs live in ``resume_folder/<key>/seed_<s>/``
    (:func:`trial_folder`) with resume points every ``save_every`` env steps (0: at the rungs
    only), and go on from there when the trial's config runs again; without, in a temporary
    folder. Either is removed once the trial ends by itself (complete, pruned, failed). With
    ``stack`` > 1, a trial's seeds of an algorithm that stacks train together, up to ``stack``
    at a time (:func:`algos.runs.pool.train_stacked`); the trial's ``stacked`` user attribute
    then gives the seed groups that did train together. Past ``deadline`` (``time.time()``,
    the study's time budget) training stops at the runs' next callback with
    :class:`OutOfTime`: cooperatively, in whatever thread runs the trial."""
    config = trial_config(settings, trial)
    trial.set_user_attr("config", config_to_dict(config))
    groups = stack_groups(settings, stack)
    if resume_folder is not None:
        folder = trial_folder(resume_folder, config)
    else:
        folder = Path(tempfile.mkdtemp(prefix="kin-panda-trial-"))
    steps = scored_steps(settings, config)
    jobs = [
        RunJob(algo=settings.algo, label="trial", seed=seed,
               config=config_to_dict(dataclasses.replace(config, seed=seed)),
               timesteps=steps[-1], checkpoints=tuple(steps), n_targets=settings.eval_targets,
               eval_seed=settings.eval_seed, folder=str(folder / f"seed_{seed}"),
               env=settings.env, env_packages=settings.env_packages,
               eval_episodes=settings.eval_episodes,
               tensorboard=False, progress_bar=False, torch_threads=DEFAULT_THREADS,
               save_every=save_every, quiet=True, deadline=deadline)
        for seed in settings.seeds
    ]  # fmt: skip
    try:
        value = _train_and_score(trial, settings, jobs, steps, groups)
    except (OutOfTime, KeyboardInterrupt):  # stopped from outside: its config runs again
        if resume_folder is None:
            shutil.rmtree(folder, ignore_errors=True)
        raise
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    shutil.rmtree(folder, ignore_errors=True)
    return value


def stack_groups(settings: StudySettings, stack: int) -> list[list[int]]:
    """The trial's seeds (their indices) in groups trained together: an algorithm that stacks
    seeds (``algos.registry``: our SAC) up to ``stack`` at a time, any other (or ``stack`` 1)
    one by one."""
    if stack < 1:
        raise ValueError(f"--stack-seeds={stack}: must be >= 1")
    n = len(settings.seeds)
    size = stack if algorithm(settings.algo).stack is not None else 1
    return [list(range(i, min(i + size, n))) for i in range(0, n, size)]


def _train_and_score(
    trial: optuna.Trial,
    settings: StudySettings,
    jobs: list[RunJob],
    steps: list[int],
    groups: list[list[int]],
) -> float:
    window = set(settings.evaluation_steps[-settings.score_last :])
    in_window: list[float] = []
    resumed: dict[str, int] = {}
    trained: set[int] = set()  # seeds (indices) this call has trained: later rungs go on
    stacked_seeds: list[list[int]] = []  # the seed groups that trained together, once each
    for step in steps:
        at_rung = [dataclasses.replace(job, stop_at=step) for job in jobs]
        results = [paused_on_record(job) for job in at_rung]  # evaluated before a stop
        if any(r is None for r in results):
            check_deadline(at_rung[0].deadline)
        for group in groups:
            todo = [i for i in group if results[i] is None]
            if len(todo) > 1:
                stacked = train_stacked([at_rung[i] for i in todo])
                for i in todo:
                    results[i] = stacked[at_rung[i].folder]
                together = [settings.seeds[i] for i in todo]  # what trained stacked, as it did
                if together not in stacked_seeds:
                    stacked_seeds.append(together)
                    trial.set_user_attr("stacked", stacked_seeds)
            elif todo:
                results[todo[0]] = train_run(at_rung[todo[0]])
            for i in todo:
                result = results[i]
                assert result is not None  # the trial's own folder: no other process trains it
                if i not in trained and result["resumed_from"]:
                    resumed[str(settings.seeds[i])] = result["resumed_from"]
                trained.add(i)
        if resumed:
            trial.set_user_attr("resumed", resumed)
        value = _score(settings, jobs, results, step)
        trial.report(value, step)
        if step in window:
            in_window.append(value)
        if step != steps[-1] and trial.should_prune():
            raise optuna.TrialPruned(f"pruned at {step} env steps with {value:.4f}")
    return float(np.mean(in_window))


def _score(settings: StudySettings, jobs: list[RunJob], results: list[Any], step: int) -> float:
    """The trial's value at ``step``: the mean over its seeds' runs of the 5-step success on
    the study's targets (the rung's evaluation; on another env, its episodes' mean return), or
    of the training episodes' mean reward there (SB3's ep_rew_mean: the run's ``metrics.csv``
    row at the rung's checkpoint)."""
    scores = []
    for job, result in zip(jobs, results, strict=True):
        if result["status"] == "diverged":
            raise RunDiverged(result["error"])
        (evaluation,) = [e for e in result["evaluations"] if e["checkpoint"] == step]
        if settings.metric != "reward":
            scores.append(score_of(evaluation))
            continue
        rows = read_metrics(Path(job.folder) / "metrics.csv")
        rows = [r for r in rows if r["timesteps"] <= evaluation["timesteps"]]
        scores.append(rows[-1]["ep_rew_mean"] if rows else float("nan"))
    value = float(np.mean(scores))
    if not math.isfinite(value):
        raise NonFiniteError(f"score ({settings.metric})", step)
    return value
