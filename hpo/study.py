"""The study: sampler, pruner, the objective and the worker loop (its storage: hpo.storage).

A study tunes one algorithm's config: the fields of its search space
(``algos.ppo.SEARCH_SPACE`` / ``algos.sac.SEARCH_SPACE``, the paper's tables 3 and 4) are sampled
on top of a base config, and each trial trains for a budget of env steps and is scored by the
paper's 5-step test on a fixed target set. Everything a trial depends on is in
:class:`StudySettings`, which is recorded in the study; a rerun with other settings is refused.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import shutil
import signal
import socket
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from optuna.storages.journal import JournalFileOpenLock
from optuna.trial import TrialState

import kin_panda
from algos.agent import NonFiniteError
from algos.config import check_space, config_from_dict, config_to_dict, write_json
from algos.evaluate import evaluate
from algos.registry import DEFAULT_ALGO, algorithm, resolve_config
from hpo.storage import StudyError

PRUNERS = ("median", "none", "halving")
METRICS = ("success", "reward")


@dataclasses.dataclass(frozen=True)
class StudySettings:
    """What every trial of a study shares. Stored in the study; a rerun must match it."""

    algo: str = DEFAULT_ALGO
    base: str = "paper-default"
    """The config the sampled fields go on top of (a preset or a config file)."""
    timesteps: int = 20_000
    """Env steps per trial (20K: the paper's first checkpoint, where the defaults are weakest)."""
    n_evaluations: int = 4
    """Evaluations per trial, evenly spaced; all but the last are intermediate (pruning)."""
    eval_targets: int = 10_000
    eval_seed: int = 2_024_121
    seeds: tuple[int, ...] = (0, 1)
    """Training seeds of every trial; the score is their mean."""
    metric: str = "success"
    """``success``: 5-step success rate; ``reward``: training ep_rew_mean at the end."""
    n_startup_trials: int = 10
    """TPE's warm-up: random trials before TPE (the paper's warm-up phase)."""
    sampler_seed: int = 0
    multivariate: bool = False
    constant_liar: bool = False
    pruner: str = "median"
    score_last: int = 1
    """The score is the mean of the last this many evaluations (over every seed): above 1, a
    config must have held its level, not reached it at the last step only."""
    enqueue: tuple[str, ...] = ()
    """Presets or config files run as known trials after the baseline (a warm start)."""
    space: str = "paper"
    """The search space (``algos.registry``): the paper's, or SAC's ``batched``."""

    def __post_init__(self) -> None:
        algorithm(self.algo).space(self.space)  # unknown algorithm or space: a clear error
        checks = [
            (self.timesteps >= 1, "timesteps", ">= 1"),
            (1 <= self.n_evaluations <= self.timesteps, "n_evaluations", "in 1..timesteps"),
            (self.eval_targets >= 1, "eval_targets", ">= 1"),
            (self.eval_seed >= 0, "eval_seed", ">= 0"),
            (len(self.seeds) >= 1 and min(self.seeds) >= 0, "seeds", "one or more seeds >= 0"),
            (self.metric in METRICS, "metric", f"one of {METRICS}"),
            (self.n_startup_trials >= 0, "n_startup_trials", ">= 0"),
            (self.pruner in PRUNERS, "pruner", f"one of {PRUNERS}"),
            (1 <= self.score_last <= self.n_evaluations, "score_last", "in 1..n_evaluations"),
            (self.sampler_seed >= 0, "sampler_seed", ">= 0"),
        ]
        for ok, name, rule in checks:
            if not ok:
                raise ValueError(f"{name}={getattr(self, name)!r}: must be {rule}")

    @property
    def evaluation_steps(self) -> list[int]:
        """Env steps at which a trial is evaluated (the last is its score)."""
        n = self.n_evaluations
        return [round(self.timesteps * (i + 1) / n) for i in range(n)]

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def for_algo(cls, algo: str, **fields: Any) -> StudySettings:
        """The study ``python -m hpo.run --algo ALGO [--space S]`` runs: the algorithm's
        default study for its space (``algos.registry``) on top of the dataclass defaults,
        then ``fields``."""
        entry = algorithm(algo)
        space = fields.get("space") or entry.default_space
        defaults = entry.study(space).settings
        return cls(**{"algo": algo, **defaults, "space": space, **fields})


def search_space(settings: StudySettings | dict[str, Any]) -> tuple[Any, ...]:
    """The fields a study of ``settings`` (or its stored dict) searches; a stored study that
    predates ``space`` searched the paper's."""
    if isinstance(settings, dict):
        return algorithm(settings["algo"]).space(settings.get("space", "paper"))
    return algorithm(settings.algo).space(settings.space)


def check_settings(settings: StudySettings) -> Any:
    """What a study of ``settings`` reads besides its storage, checked before anything is
    written: the base config (returned), the search space against the config dataclass, and
    every enqueued config (a bad file or a point outside the space). ``ValueError`` or
    :class:`StudyError` names the first at fault."""
    algo = algorithm(settings.algo)
    base = resolve_config(settings.algo, settings.base)
    check_space(algo.agent_class.config_class, search_space(settings), base, algo.fit_sampled)
    for source in settings.enqueue:
        known_params(settings, source)
    return base


def settings_match(old: dict[str, Any], new: StudySettings) -> list[str]:
    """The settings that differ between a stored study's and ``new``; a setting the stored
    study predates counts as its dataclass default (so older studies still resume)."""
    defaults = StudySettings(algo=new.algo).to_dict()
    fresh = new.to_dict()
    return sorted(k for k in fresh if old.get(k, defaults[k]) != fresh[k])


def sampler_seed(settings: StudySettings, worker: int = 0, stored: int = 0) -> int:
    """The seed of worker ``worker``'s sampler in a sitting that found ``stored`` trials in the
    study. A new study's workers take ``sampler_seed + worker``, so parallel workers do not draw
    the same random trials. A resumed sitting's seed also depends on ``stored``: with the new
    study's seed again, its random startup trials would repeat the first sitting's draws (the
    SAC study's second sitting re-ran trials 2 and 4's configs, both already pruned)."""
    if stored == 0:
        return settings.sampler_seed + worker
    sequence = np.random.SeedSequence([settings.sampler_seed, worker, stored])
    return int(sequence.generate_state(1)[0])


def make_sampler(
    settings: StudySettings, worker: int = 0, stored: int = 0
) -> optuna.samplers.TPESampler:
    """Optuna's TPE with every non-deprecated argument given (Optuna 5 changed several defaults:
    multivariate and constant_liar are on there; here they follow ``settings``, off by default
    as in the Optuna the paper used). The arguments Optuna 4.9 deprecated (consider_prior,
    prior_weight, consider_magic_clip, consider_endpoints, gamma, weights) keep their defaults
    and are recorded by :func:`sampler_record`. Seeded by :func:`sampler_seed`."""
    return optuna.samplers.TPESampler(
        n_startup_trials=settings.n_startup_trials,
        n_ei_candidates=24,
        seed=sampler_seed(settings, worker, stored),
        multivariate=settings.multivariate,
        group=False,
        constant_liar=settings.constant_liar,
    )


def sampler_record(settings: StudySettings) -> dict[str, Any]:
    return {
        "class": "TPESampler",
        "n_startup_trials": settings.n_startup_trials,
        "n_ei_candidates": 24,
        "seed": f"{settings.sampler_seed} + worker index; in a resumed sitting "
        f"SeedSequence([{settings.sampler_seed}, worker index, trials stored])",
        "multivariate": settings.multivariate,
        "group": False,
        "constant_liar": settings.constant_liar,
        "defaults kept (deprecated in Optuna 4.9)": {
            "consider_prior": True,
            "prior_weight": 1.0,
            "consider_magic_clip": True,
            "consider_endpoints": False,
            "gamma": "default_gamma: min(ceil(0.1 * n), 25)",
            "weights": "default_weights",
        },
    }


def make_pruner(settings: StudySettings) -> optuna.pruners.BasePruner:
    """The pruner, every argument given. Steps are env steps, so ``n_warmup_steps=0`` lets the
    first intermediate evaluation prune."""
    if settings.pruner == "median":
        return optuna.pruners.MedianPruner(
            n_startup_trials=5, n_warmup_steps=0, interval_steps=1, n_min_trials=1
        )
    if settings.pruner == "halving":
        return optuna.pruners.SuccessiveHalvingPruner(
            min_resource=settings.evaluation_steps[0],
            reduction_factor=3,
            min_early_stopping_rate=0,
            bootstrap_count=0,
        )
    return optuna.pruners.NopPruner()


def pruner_record(settings: StudySettings) -> dict[str, Any]:
    if settings.pruner == "median":
        return {"class": "MedianPruner", "n_startup_trials": 5, "n_warmup_steps": 0,
                "interval_steps": 1, "n_min_trials": 1}  # fmt: skip
    if settings.pruner == "halving":
        return {"class": "SuccessiveHalvingPruner", "reduction_factor": 3,
                "min_resource": settings.evaluation_steps[0], "min_early_stopping_rate": 0,
                "bootstrap_count": 0}  # fmt: skip
    return {"class": "NopPruner"}


# --- storage ----------------------------------------------------------------------------------
def open_study(
    storage: optuna.storages.BaseStorage, name: str, settings: StudySettings, record: dict
) -> optuna.Study:
    """Create the study, or load it and check it was made with the same settings.

    ``record`` (command, versions, ...) is stored once, at creation. Before anything is written,
    the search space is checked against the config dataclass.
    """
    base = check_settings(settings)
    existing = {s.study_name: s for s in optuna.get_all_study_summaries(storage)}
    if name in existing:
        attrs = _settled_attrs(storage, name, existing[name].user_attrs)
        old = attrs.get("settings")
        if old is None:
            raise StudyError(f"study {name!r} exists but was not made by hpo.run; pick a new name")
        if old.get("algo") != settings.algo:
            raise StudyError(
                f"study {name!r} tunes {old.get('algo')}, not {settings.algo}: pick another "
                "--study-name"
            )
        differ = settings_match(old, settings)
        if differ:
            raise StudyError(
                f"study {name!r} was made with other settings ({', '.join(differ)} differ: "
                f"{', '.join(f'{k}={old.get(k)!r}' for k in differ)}); rerun with those or "
                "pick another --study-name"
            )
        if attrs.get("base_config") != config_to_dict(base):
            raise StudyError(f"study {name!r}: the base config {settings.base!r} has changed")
    study = optuna.create_study(
        storage=storage,
        study_name=name,
        direction="maximize",
        sampler=make_sampler(settings),
        pruner=make_pruner(settings),
        load_if_exists=True,
    )
    if "settings" not in study.user_attrs:
        # Several workers may create the study at the same moment (create_study is safe for
        # that): each writes the same metadata, "settings" last, which marks it complete.
        study.set_user_attr("base_config", config_to_dict(base))
        study.set_user_attr("sampler", sampler_record(settings))
        study.set_user_attr("pruner", pruner_record(settings))
        study.set_user_attr("search_space", {p.name: p.describe() for p in search_space(settings)})
        for key, value in record.items():
            study.set_user_attr(key, value)
        study.set_user_attr("settings", settings.to_dict())
    return study


def _settled_attrs(
    storage: optuna.storages.BaseStorage, name: str, attrs: dict[str, Any], wait_s: float = 5.0
) -> dict[str, Any]:
    """The study's user attrs once its creator (maybe another worker, just now) has written
    them: "settings" is written last."""
    deadline = time.monotonic() + wait_s
    while "settings" not in attrs and time.monotonic() < deadline:
        time.sleep(0.1)
        attrs = optuna.load_study(study_name=name, storage=storage).user_attrs
    return attrs


# --- one trial --------------------------------------------------------------------------------
def baseline_params(settings: StudySettings) -> dict[str, Any]:
    """The base config's values of the searched fields: the study's first, known trial."""
    base = resolve_config(settings.algo, settings.base)
    return {p.name: getattr(base, p.name) for p in search_space(settings)}


def trial_config(settings: StudySettings, trial: optuna.Trial | optuna.trial.FixedTrial) -> Any:
    """The config a trial trains: the base with the sampled fields (mapped if need be)."""
    algo = algorithm(settings.algo)
    base = resolve_config(settings.algo, settings.base)
    params = {p.name: p.suggest(trial) for p in search_space(settings)}
    fitted = algo.fit_sampled(base, params)
    return config_from_dict(algo.agent_class.config_class, fitted, base)


def scored_steps(settings: StudySettings, config: Any) -> list[int]:
    """The evaluation steps a trial of ``config`` is evaluated at: every step in the score's
    window (the last ``score_last``), and before it only those past ``learning_starts`` (SAC):
    a policy that has not had a gradient step yet scores its random init, and the old SAC study
    pruned four such trials at 2,500 steps on that (``results/hpo-sac``, trials 10, 12, 13, 15)."""
    steps = settings.evaluation_steps
    window = steps[-settings.score_last :]
    starts = getattr(config, "learning_starts", 0)
    return [s for s in steps[: -settings.score_last] if s > starts] + window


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


# --- workers ----------------------------------------------------------------------------------
COUNTED = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING)
"""States that hold a slot of the total (a diverged trial is pruned). A failed trial (crashed,
interrupted, out of time, or its worker killed) holds none: its slot is run again, with its own
config if it was stopped from outside (:func:`requeue`), else a new sample. An enqueued
(WAITING) trial takes a slot when it starts."""


def counted_trials(study: optuna.Study) -> int:
    """Completed, pruned and running trials: what the requested total counts."""
    return len(study.get_trials(deepcopy=False, states=COUNTED))


def worker_id() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"


def reap_dead_workers(study: optuna.Study) -> list[int]:
    """Fail the running trials of workers on this machine whose process is gone (a kill);
    returns their numbers. (Workers on other machines are found by the database storage's
    heartbeat instead: :func:`fail_stale`.)"""
    host = socket.gethostname()
    reaped = []
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        owner = t.user_attrs.get("worker", "")
        owner_host, _, pid = owner.rpartition(":")
        if owner_host != host or not pid.isdigit() or _alive(int(pid)):
            continue
        reason = f"worker {owner} died"
        reasons = dict(study.user_attrs.get("dead_worker_trials", {}))
        reasons[str(t.number)] = reason
        study.set_user_attr("dead_worker_trials", reasons)
        # The trial's own record says why, and its config runs again, as a trial stopped from
        # outside does (a worker killed, or stopped by Ctrl-C before it could say so itself).
        study._storage.set_trial_user_attr(t._trial_id, "fail_reason", reason)
        study.tell(t.number, state=TrialState.FAIL, skip_if_finished=True)
        requeue(study, t)
        reaped.append(t.number)
    return reaped


def fail_stale(study: optuna.Study) -> None:
    """With a heartbeat storage (RDB), fail the running trials whose worker stopped beating."""
    if not _heartbeat_enabled(study._storage):
        return
    with warnings.catch_warnings():  # "experimental" in Optuna's terms
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)


def _heartbeat_enabled(storage: Any) -> bool:
    """RDB storages made with a heartbeat interval (Optuna's BaseHeartbeat is not public)."""
    interval = getattr(storage, "get_heartbeat_interval", None)
    return callable(interval) and interval() is not None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def ensure_baseline(study: optuna.Study, settings: StudySettings) -> None:
    """Enqueue the base config as a trial, then each ``settings.enqueue`` config, unless one
    holds a slot or is waiting (one that failed, say interrupted, is enqueued again)."""
    held = set()
    for t in study.get_trials(deepcopy=False, states=(*COUNTED, TrialState.WAITING)):
        if t.user_attrs.get("baseline"):
            held.add("baseline")
        if "known" in t.user_attrs:
            held.add(t.user_attrs["known"])
    if "baseline" not in held:
        study.enqueue_trial(baseline_params(settings), user_attrs={"baseline": True})
    for source in settings.enqueue:
        if source not in held:
            study.enqueue_trial(known_params(settings, source), user_attrs={"known": source})


def known_params(settings: StudySettings, source: str) -> dict[str, Any]:
    """The searched fields of a preset or config file, checked to lie in the search space."""
    config = resolve_config(settings.algo, source)
    params = {}
    for p in search_space(settings):
        value = getattr(config, p.name)
        if not (value in p.choices if p.choices else p.low <= value <= p.high):
            raise StudyError(f"enqueued config {source!r}: {p.name}={value!r} is outside the "
                             "search space")  # fmt: skip
        params[p.name] = value
    return params


class TooManyFailures(RuntimeError):
    """More trials failed than the study allows: something other than a config is wrong."""


class OutOfTime(BaseException):
    """The study's time budget ran out while a trial was running (raised from the agents'
    training callback, :func:`check_deadline`; a BaseException, as KeyboardInterrupt, so no
    ``except Exception`` on the way out of training swallows it)."""


OUT_OF_TIME = (
    "out of time: the study's time budget ran out (a rerun with a larger budget runs it again)"
)
"""The fail reason of a trial stopped by the time budget."""


def check_deadline(deadline: float | None) -> None:
    """Raise :class:`OutOfTime` once the clock (``time.time()``) is past ``deadline``.

    The trial's training calls it at every agent callback, so the budget stops a trial at the
    next rollout or 1,000 off-policy env steps, in any thread: the SIGALRM timer this replaced
    (2026-12-18) stopped trials in a process's main thread only."""
    if deadline is not None and time.time() >= deadline:
        raise OutOfTime()


INTERRUPTED = "interrupted (Ctrl-C)"
"""The fail reason of a trial stopped by Ctrl-C (or SIGTERM)."""


def spent_wall_s(study: optuna.Study) -> float:
    """The study's wall time so far: the sum of its recorded sittings (``hpo.run``)."""
    return sum(s["wall_s"] for s in study.user_attrs.get("sittings", []))


def stopped(trial: optuna.trial.FrozenTrial) -> bool:
    """Whether a failed trial was stopped from outside (Ctrl-C, the time budget) rather than
    failing by itself: those do not count towards a study's failure limit."""
    return trial.user_attrs.get("fail_reason") in (INTERRUPTED, OUT_OF_TIME)


class TrialSlots:
    """Hands out trials until the study holds ``n_trials`` counted ones, across processes.

    Counting and asking happen under a file lock in the study's folder, so two workers on one
    machine never both take the last slot. Workers on several machines (a database storage)
    each hold their own lock: two of them can then take the last slot at the same moment, and
    the study ends one trial over the total at most per extra machine.
    """

    def __init__(
        self,
        study: optuna.Study,
        n_trials: int,
        lock_path: Path,
        max_failed: int | None = None,
        deadline: float | None = None,
    ) -> None:
        self.study = study
        self.n_trials = n_trials
        self.max_failed = n_trials if max_failed is None else max_failed
        self.lock = JournalFileOpenLock(str(lock_path))
        self.deadline = deadline

    def next(self) -> optuna.Trial | None:
        if self.deadline is not None and time.time() >= self.deadline:
            return None  # the time budget is spent: no trial starts
        while not self.lock.acquire():
            time.sleep(0.01)
        try:
            reap_dead_workers(self.study)
            fail_stale(self.study)
            trials = self.study.get_trials(deepcopy=False)  # one read
            if sum(t.state in COUNTED for t in trials) >= self.n_trials:
                return None
            failed = sum(t.state == TrialState.FAIL and not stopped(t) for t in trials)
            if failed >= self.max_failed:
                raise TooManyFailures(
                    f"{failed} trials failed (the limit is {self.max_failed}); "
                    "see fail_reason in trials.csv"
                )
            with warnings.catch_warnings():  # heartbeats are beaten by Heartbeat, below
                warnings.filterwarnings("ignore", "Heartbeat of storage", UserWarning)
                trial = self.study.ask()
            trial.set_user_attr("worker", worker_id())
            return trial
        finally:
            self.lock.release()


class Heartbeat:
    """Records a running trial's heartbeat in a database storage from a background thread, as
    ``Study.optimize`` does (ask/tell does not)."""

    def __init__(self, study: optuna.Study, trial: optuna.Trial) -> None:
        storage = study._storage
        self.thread: threading.Thread | None = None
        if not _heartbeat_enabled(storage):
            return
        interval = storage.get_heartbeat_interval()
        self.stop = threading.Event()

        def beat() -> None:
            while True:
                storage.record_heartbeat(trial._trial_id)
                if self.stop.wait(interval):
                    return

        self.thread = threading.Thread(target=beat, daemon=True)
        self.thread.start()

    def close(self) -> None:
        if self.thread is not None:
            self.stop.set()
            self.thread.join()


@contextlib.contextmanager
def sigint_held() -> Iterator[None]:
    """SIGINT blocked inside (in the main thread; elsewhere a no-op); one that arrives is
    delivered, as KeyboardInterrupt, when the block ends."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def requeue(study: optuna.Study, trial: optuna.Trial | optuna.trial.FrozenTrial) -> None:
    """Enqueue the config of a trial stopped from outside (Ctrl-C, the time budget), so the
    next sitting runs it first instead of a new sample: a sampled config is not lost with its
    trial (the SAC study's best-looking trial was still running when its sittings ended). The
    baseline and known configs keep their marks, so :func:`ensure_baseline` finds them waiting
    and enqueues no second copy."""
    attrs = trial.user_attrs
    keep = {k: attrs[k] for k in ("baseline", "known") if k in attrs}  # still what they are
    study.enqueue_trial(trial.params, user_attrs={**keep, "requeued_from": trial.number})


def run_worker(
    study: optuna.Study,
    settings: StudySettings,
    n_trials: int,
    lock_path: Path,
    on_trial: Callable[[optuna.trial.FrozenTrial], None] | None = None,
    max_failed: int | None = None,
    deadline: float | None = None,
    resume_folder: Path | None = None,
    save_every: int = 0,
    stack: int = 1,
) -> int:
    """Run trials until the study holds ``n_trials`` completed, pruned or running ones, or the
    clock passes ``deadline`` (``time.time()``: the study's time budget); returns how many this
    worker ran.

    A trial that diverges (``NonFiniteError``) ends PRUNED, reason "diverged: ..." in
    ``user_attrs["pruned_reason"]``, so the sampler learns from it. One that raises any other
    error ends FAIL with its reason in ``user_attrs["fail_reason"]`` and the worker goes on (its
    slot is run again) until ``max_failed`` trials (default ``n_trials``) have failed by
    themselves. Ctrl-C ends the running trial FAIL (:data:`INTERRUPTED`) and re-raises. At the
    deadline the running trial ends FAIL (:data:`OUT_OF_TIME`) and no other starts. Either way
    its config is enqueued again (:func:`requeue`), and with ``resume_folder`` its training
    goes on from its last resume point (:class:`TrialResume`, every ``save_every`` env steps)
    when that config runs. ``stack``: SAC seeds of a trial trained together (:func:`objective`).
    """
    slots = TrialSlots(study, n_trials, lock_path, max_failed, deadline)
    ran = 0
    while (trial := slots.next()) is not None:
        start = time.perf_counter()
        value, state = None, TrialState.COMPLETE
        heartbeat = None
        try:
            heartbeat = Heartbeat(study, trial)
            value = objective(trial, settings, resume_folder, save_every, stack, deadline)
        except (OutOfTime, KeyboardInterrupt) as stop:  # stopped from outside
            # Recorded with SIGINT held back: a second Ctrl-C (the terminal signals every
            # worker, and the first worker passes one on) must not cut the record short and
            # leave the trial running with no reason and its config not enqueued again.
            with sigint_held():
                if heartbeat is not None:
                    heartbeat.close()
                trial.set_user_attr(
                    "fail_reason", OUT_OF_TIME if isinstance(stop, OutOfTime) else INTERRUPTED
                )
                trial.set_user_attr("wall_s", time.perf_counter() - start)
                study.tell(trial, state=TrialState.FAIL)
                requeue(study, trial)
            if isinstance(stop, KeyboardInterrupt):
                raise
            break
        except optuna.TrialPruned as pruned:
            trial.set_user_attr("pruned_reason", str(pruned))
            state = TrialState.PRUNED
        except NonFiniteError as error:
            # The config's fault, and TPE must learn from it: it ignores failed trials, and the
            # SAC study's TPE drew 16 diverging configs in a row from the region they came from
            # (learning rate 0.03-0.09, gamma 0.90). Pruned, as rl-zoo3 prunes a NaN trial: TPE
            # ranks a pruned trial with no evaluation below every other.
            trial.set_user_attr("pruned_reason", f"diverged: {error}")
            state = TrialState.PRUNED
        except Exception as error:  # the study survives a crashed trial, with the reason
            trial.set_user_attr("fail_reason", f"{type(error).__name__}: {error}")
            state = TrialState.FAIL
        if heartbeat is not None:
            heartbeat.close()
        trial.set_user_attr("wall_s", time.perf_counter() - start)
        frozen = study.tell(trial, value, state=state)
        ran += 1
        if on_trial is not None:
            on_trial(frozen)
    return ran
