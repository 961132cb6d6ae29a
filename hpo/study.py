"""The study: its settings, sampler, pruner and storage record, its baseline and known configs.

A study tunes one algorithm's config: the fields of one of its search spaces (``algos.registry``;
the paper's tables 3 and 4, or SAC's and TD3's batched spaces) are sampled on top of a base
config, and each trial trains for a budget of env steps and is scored by the
paper's 5-step test on a fixed target set. Everything a trial depends on is in
:class:`StudySettings`, which is recorded in the study; a rerun with other settings is refused.
A trial is :mod:`hpo.trial`'s objective; :mod:`hpo.workers` runs trials; :mod:`hpo.storage`
holds the study.
"""

from __future__ import annotations

import dataclasses
import json
import time
from typing import Any

import numpy as np
import optuna
from optuna.trial import TrialState

from algos.core.config import config_from_dict, config_to_dict
from algos.core.envs import check_env
from algos.core.tuning import check_space
from algos.evaluate import N_EPISODES
from algos.registry import DEFAULT_ALGO, algorithm, resolve_config
from hpo.errors import StudyError
from kin_panda import ENV_ID

PRUNERS = ("median", "none", "halving")
METRICS = ("success", "return", "reward")
"""The reach task's 5-step success, another env's mean evaluation return, or the training
episodes' mean reward (SB3's ep_rew_mean) on either."""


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
    env: str = ENV_ID
    """The env trials train and are evaluated on (``--env``; any but the reach task is scored by
    its mean return over ``eval_episodes`` episodes)."""
    env_packages: tuple[str, ...] = ()
    """Modules imported first, which register ``env``."""
    eval_episodes: int = N_EPISODES
    """Episodes of each evaluation on an env other than the reach task."""
    seeds: tuple[int, ...] = (0, 1)
    """Training seeds of every trial; the score is their mean."""
    metric: str = "success"
    """``success``: 5-step success rate (the reach task); ``return``: the mean return of the
    evaluation's episodes (any other env); ``reward``: training ep_rew_mean at the end."""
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
            (
                self.metric != ("return" if self.env == ENV_ID else "success"),
                "metric",
                "success or reward on the reach task, return or reward on any other env",
            ),
            (self.eval_episodes >= 1, "eval_episodes", ">= 1"),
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
    check_env(settings.env, settings.env_packages)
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


COUNTED = (TrialState.COMPLETE, TrialState.PRUNED, TrialState.RUNNING)
"""States that hold a slot of the total (a diverged trial is pruned). A failed trial (crashed,
interrupted, out of time, or its worker killed) holds none: its slot is run again, with its own
config if it was stopped from outside (:func:`requeue`), else a new sample. An enqueued
(WAITING) trial takes a slot when it starts."""


# --- trials run again -----------------------------------------------------------------------
def requeue(
    study: optuna.Study, trial: optuna.Trial | optuna.trial.FrozenTrial, **marks: Any
) -> None:
    """Enqueue the config of a trial stopped from outside, so the next trial runs it instead of
    a new sample: a sampled config is not lost with its trial (the SAC study's best-looking
    trial was still running when its sittings ended). The one way a study runs a trial again,
    whatever stopped it: Ctrl-C, the time budget (``hpo.workers.run_worker``), a dead worker on
    this machine (``hpo.workers.reap_dead_workers``), a silent one on another
    (:class:`StaleTrialRequeue`). The new trial's ``requeued_from`` names the stopped one, and
    its runs go on from the stopped one's (``hpo.trial``), so its evaluations are reported
    again rather than copied. The baseline and known configs keep their marks, so
    :func:`ensure_baseline` finds them waiting and enqueues no second copy; ``marks`` are more
    user attrs for the new trial."""
    attrs = trial.user_attrs
    keep = {k: attrs[k] for k in ("baseline", "known") if k in attrs}  # still what they are
    study.enqueue_trial(trial.params, user_attrs={**keep, "requeued_from": trial.number, **marks})


class StaleTrialRequeue:
    """A database storage's stale-trial callback (``RDBStorage(heartbeat_stale_trial_callback=
    ...)``): a trial whose worker stopped beating, failed by Optuna's heartbeat, has why on the
    study's record (``dead_worker_trials``, as a dead local worker's) and its config enqueued
    again by :func:`requeue`, up to ``max_retry`` times in a row (``--retry-stale``).

    In place of Optuna's ``RetryHeartbeatStaleTrialCallback``, so that one mechanism re-runs
    stopped trials: Optuna's copies every user attr of the stopped trial into the new one (its
    worker, fail reason and wall time among them) and links the two in system attrs, which
    left a study recording its re-runs two ways (issue 36)."""

    def __init__(self, max_retry: int) -> None:
        self.max_retry = max_retry

    def __call__(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        reasons = dict(study.user_attrs.get("dead_worker_trials", {}))
        worker = trial.user_attrs.get("worker", "unknown")
        reasons[str(trial.number)] = f"worker {worker} stopped beating (stale heartbeat)"
        study.set_user_attr("dead_worker_trials", reasons)
        retries = int(trial.user_attrs.get("stale_retries", 0))
        if retries < self.max_retry:
            requeue(study, trial, stale_retries=retries + 1)


# --- the baseline and the known configs ----------------------------------------------------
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
