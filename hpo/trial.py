"""One trial: its config trained on every seed, evaluated at each rung, reported, pruned, scored.

The objective of a study (:mod:`hpo.study`), run by its workers (:mod:`hpo.workers`): a trial
trains its sampled config on the study's seeds one rung at a time (the evaluation steps),
reports each rung's score to the pruner, resumes from its last point when its config runs
again (:class:`TrialResume`), and stops at the study's time budget (:func:`check_deadline`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import optuna

import kin_panda
from algos.agent import NonFiniteError
from algos.config import config_to_dict, write_json
from algos.evaluate import evaluate
from algos.registry import algorithm
from hpo.study import StudySettings, scored_steps, trial_config


class OutOfTime(BaseException):
    """The study's time budget ran out while a trial was running (raised from the agents'
    training callback, :func:`check_deadline`; a BaseException, as KeyboardInterrupt, so no
    ``except Exception`` on the way out of training swallows it)."""


def check_deadline(deadline: float | None) -> None:
    """Raise :class:`OutOfTime` once the clock (``time.time()``) is past ``deadline``.

    The trial's training calls it at every agent callback, so the budget stops a trial at the
    next rollout or 1,000 off-policy env steps, in any thread: the SIGALRM timer this replaced
    (2026-12-18) stopped trials in a process's main thread only."""
    if deadline is not None and time.time() >= deadline:
        raise OutOfTime()


class TrialResume:
    """Resume points of one trial's training, so a trial stopped from outside (Ctrl-C, the time
    budget, the end of a sitting) goes on where it stopped when its config runs again.

    A stopped trial's config is enqueued again (:func:`requeue`, :func:`ensure_baseline`), and
    the next sitting runs it as a new trial. With resume points, that trial loads each seed's
    agent from its last point (``save_every`` env steps apart, and at every evaluation) and
    takes the evaluations already made from ``values.json`` (reported again, so the pruner
    decides on them with the study as it stands now) instead of training from step 0. Agents
    resume bit for bit (``Agent.resume_options``), so the trial scores what the uninterrupted
    one would have. The points live in ``folder/<key>/``, the key a hash of the trial's config
    (a requeued trial has its stopped one's config), and are removed once the trial ends by
    itself. The 2026-12-15 SAC study lost the training of 10 trials to stops between sittings,
    up to an hour each; a 20K-step SAC trial's point is a few MB.
    """

    def __init__(self, folder: Path, config: Any, seeds: tuple[int, ...], save_every: int) -> None:
        text = json.dumps(config_to_dict(config), sort_keys=True)
        self.folder = Path(folder) / hashlib.sha256(text.encode()).hexdigest()[:16]
        self.seeds, self.save_every = seeds, save_every
        self.next_save = [save_every] * len(seeds)

    def _agent_path(self, i: int) -> Path:
        return self.folder / f"seed_{self.seeds[i]}.pt"

    def load(self, cls: Any, config: Any, steps: list[int]) -> tuple[list[Any], dict[int, float]]:
        """Each seed's agent, from its point or new, and the evaluations made so far.

        A point must lie at or before the first of ``steps`` with no stored value (the order
        :func:`objective` writes them in guarantees it): training is the same whatever steps it
        pauses at, so such an agent goes on as the uninterrupted trial's would. Points that
        cannot be read, or are not this trial's, are ignored with a message: the trial starts
        from step 0."""

        def new(seed: int) -> Any:
            return cls(dataclasses.replace(config, seed=seed), env=kin_panda.ENV_ID)

        if not self.folder.is_dir():
            return [new(seed) for seed in self.seeds], {}
        values_path = self.folder / "values.json"
        try:
            stored = json.loads(values_path.read_text()) if values_path.is_file() else {}
            values = {int(step): float(v) for step, v in stored.get("values", {}).items()}
            agents = [
                cls.load(self._agent_path(i), env=kin_panda.ENV_ID)
                if self._agent_path(i).is_file()
                else new(seed)
                for i, seed in enumerate(self.seeds)
            ]
        except (OSError, ValueError) as error:
            print(f"trial resume point in {self.folder} ignored: {error}", flush=True)
            return [new(seed) for seed in self.seeds], {}
        first_open = next((s for s in steps if s not in values), steps[-1])
        expected = [config_to_dict(dataclasses.replace(config, seed=s)) for s in self.seeds]
        if [config_to_dict(a.config) for a in agents] != expected or any(
            a.num_timesteps > first_open for a in agents
        ):
            print(f"trial resume point in {self.folder} ignored: not this trial's", flush=True)
            return [new(seed) for seed in self.seeds], {}
        for i, agent in enumerate(agents):
            self.next_save[i] = agent.num_timesteps + self.save_every
        return agents, values

    def save_agent(self, i: int, agent: Any) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        agent.save(self._agent_path(i), **agent.resume_options)
        self.next_save[i] = agent.num_timesteps + self.save_every

    def due(self, i: int, agent: Any) -> bool:
        return self.save_every > 0 and agent.num_timesteps >= self.next_save[i]

    def save_values(self, values: dict[int, float]) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        write_json(self.folder / "values.json", {"values": {str(k): v for k, v in values.items()}})

    def remove(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)


def objective(
    trial: optuna.Trial,
    settings: StudySettings,
    resume_folder: Path | None = None,
    save_every: int = 0,
    stack: int = 1,
    deadline: float | None = None,
) -> float:
    """Train the trial's config on every seed, evaluate at each scored step, report, score.

    With ``resume_folder``, the training is resumable (:class:`TrialResume`), from points
    every ``save_every`` env steps (0: at the evaluations only) and at each evaluation. With
    ``stack`` > 1, a SAC trial's seeds train together, up to ``stack`` at a time
    (:class:`algos.stacked.StackedSAC`: each as alone up to float rounding); the trial's
    ``stacked`` user attribute then gives the seed groups. Past ``deadline`` (``time.time()``,
    the study's time budget) training stops at the agents' next callback with
    :class:`OutOfTime`: cooperatively, in whatever thread runs the trial."""
    config = trial_config(settings, trial)
    trial.set_user_attr("config", config_to_dict(config))
    groups = stack_groups(settings, stack)
    if any(len(g) > 1 for g in groups):
        trial.set_user_attr("stacked", [[settings.seeds[i] for i in g] for g in groups])
    cls = algorithm(settings.algo).agent_class
    resume = (
        TrialResume(resume_folder, config, settings.seeds, save_every)
        if resume_folder is not None
        else None
    )
    steps = scored_steps(settings, config)
    if resume is not None:
        agents, values = resume.load(cls, config, steps)
        if any(a.num_timesteps for a in agents):
            resumed = zip(settings.seeds, agents, strict=True)
            trial.set_user_attr("resumed", {str(seed): a.num_timesteps for seed, a in resumed})
    else:
        agents = [cls(dataclasses.replace(config, seed=s), env=kin_panda.ENV_ID)
                  for s in settings.seeds]  # fmt: skip
        values = {}
    try:
        value = _train_and_score(trial, settings, agents, steps, values, resume, groups,
                                 deadline)  # fmt: skip
    except (OutOfTime, KeyboardInterrupt):  # stopped from outside: its config runs again
        raise
    except BaseException:
        if resume is not None:
            resume.remove()
        raise
    if resume is not None:
        resume.remove()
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


def _learn_to(
    step: int,
    agents: list[Any],
    groups: list[list[int]],
    resume: TrialResume | None,
    deadline: float | None = None,
) -> None:
    """Train every agent to ``step`` env steps: a group of several agents at the same step
    together (their algorithm's stacked group; a diverged one's ``NonFiniteError`` raised once
    they stop), any other alone. At each callback (a rollout, or 1,000 env steps off-policy)
    the agent's resume point is saved when due, then ``deadline`` is checked."""
    position = {id(agent): i for i, agent in enumerate(agents)}

    def keep(agent: Any, metrics: dict[str, float]) -> None:
        i = position[id(agent)]
        if resume is not None and resume.due(i, agent):
            resume.save_agent(i, agent)
        check_deadline(deadline)

    for group in groups:
        todo = [i for i in group if step > agents[i].num_timesteps]
        if len(todo) > 1 and len({agents[i].num_timesteps for i in todo}) == 1:
            stack = algorithm(agents[todo[0]].algo).stack
            assert stack is not None  # stack_groups groups only what stacks
            stacked = stack([agents[i] for i in todo])
            stacked.learn(step - agents[todo[0]].num_timesteps, callback=keep)
            stacked.release()
            if stacked.errors:
                raise stacked.errors[min(stacked.errors)]
            continue
        for i in todo:  # alone, or members resumed at different steps
            agents[i].learn(step - agents[i].num_timesteps, callback=keep)


def _train_and_score(
    trial: optuna.Trial,
    settings: StudySettings,
    agents: list[Any],
    steps: list[int],
    values: dict[int, float],
    resume: TrialResume | None,
    groups: list[list[int]],
    deadline: float | None = None,
) -> float:
    window = set(settings.evaluation_steps[-settings.score_last :])
    in_window: list[float] = []
    for step in steps:
        stored = step in values  # evaluated before the trial was stopped: the same value again
        if not stored:
            check_deadline(deadline)
            _learn_to(step, agents, groups, resume, deadline)
            values[step] = _score(settings, agents, step)
        trial.report(values[step], step)
        if step in window:
            in_window.append(values[step])
        if step != steps[-1] and trial.should_prune():
            raise optuna.TrialPruned(f"pruned at {step} env steps with {values[step]:.4f}")
        if resume is not None and not stored and step != steps[-1]:
            for i, agent in enumerate(agents):  # the agents first, so that no agent is ever
                resume.save_agent(i, agent)  # past the first step with no stored value
            resume.save_values(values)
    return float(np.mean(in_window))


def _score(settings: StudySettings, agents: list[Any], step: int) -> float:
    """The trial's value at ``step``: the mean over its seeds' agents of the 5-step success on
    the study's targets, or of the training episodes' mean reward (SB3's ep_rew_mean, from the
    agent's running statistics, which a resume point restores)."""
    if settings.metric == "success":
        scores = [
            evaluate(a, n_targets=settings.eval_targets, seed=settings.eval_seed).success_rate
            for a in agents
        ]
    else:
        scores = [a.stats.summary()["ep_rew_mean"] for a in agents]
    value = float(np.mean(scores))
    if not math.isfinite(value):
        raise NonFiniteError(f"score ({settings.metric})", step)
    return value
