"""The algorithms by name: their agent class, config dataclass and presets, in one table.

The training command, the tuner and the report look algorithms up here, so a new algorithm is
one entry, not one branch per command.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import kin_panda
from algos import ppo, sac, td3
from algos.core.agent import Agent
from algos.core.config import config_from_dict, load_config
from algos.core.tuning import Param
from algos.peers import sb3


@dataclass(frozen=True)
class StudyDefaults:
    """What ``python -m hpo.run --algo ALGO [--space SPACE]`` runs when not told otherwise."""

    settings: dict[str, Any] = field(default_factory=dict)
    """``hpo.study.StudySettings`` fields that differ from the dataclass's defaults."""
    n_trials: int = 150
    """``--n-trials``: total trials of the study."""
    time_budget_h: float | None = None
    """``--time-budget``: hours of wall time over every sitting (None: no budget)."""
    resume_every: int = 0
    """``--resume-every``: env steps between a trial's resume points (0: none)."""


@dataclass(frozen=True)
class PaperResults:
    """The paper's published figures for an algorithm (``../shared/PROTOCOL.md``)."""

    default: tuple[float, float, float]
    """Table 5, default config: success % at 20K, 50K and 100K steps (one run, PyBullet)."""
    tpe: tuple[float, float, float]
    """Table 5, TPE's pick, at the same steps."""
    sooner: float
    """How much sooner the tuned config reached 95% of its maximum reward than the default."""
    default_note: str = ""
    """Why the default column falls short on this env, where both libraries' agents agree."""


@dataclass(frozen=True)
class Algorithm:
    agent_class: type[Agent]
    presets: dict[str, dict[str, Any]]
    spaces: dict[str, tuple[Param, ...]]
    """Search spaces by name; ``"paper"`` is the paper's (tables 3 and 4) or the first."""
    fit_sampled: Callable[[Any, dict[str, Any]], dict[str, Any]]
    """Maps a sampled point the config would reject onto a valid one (documented per algo)."""
    studies: dict[str, StudyDefaults]
    """The default study per search space; the first is ``hpo.run --algo ALGO``'s."""
    sb3_builder: Callable[..., Any] | None = None
    """``builder(config, env_id=...)``: Stable-Baselines3's model of the same hyperparameters
    (the peer our agent is checked against; ``algos.train --library sb3``)."""
    sb3_class: str | None = None
    """The class's name in ``stable_baselines3`` (to load a saved model)."""
    stack: Callable[[list[Any]], Any] | None = None
    """Builds the group that trains several seeds' agents in one process (None: no stacking)."""
    recommended: str = "sb3"
    """The preset a command given only ``--algo`` trains: the fast path a first try should take
    (``sb3``, SB3's own defaults, stays one ``--config`` away)."""
    stack_refusal: Callable[[Any], str | None] | None = None
    """Why a config cannot train stacked (None: it can), asked before anything is written."""
    paper: PaperResults | None = None
    """The paper's figures, for the report's paper columns (None: the paper has no such run)."""
    save_every: int = 10_000
    """Env steps between a validation run's resume points (``hpo.validate --save-every``)."""

    @property
    def replay_buffer(self) -> bool:
        """Whether the agent learns from a replay buffer, which its resume points must hold."""
        return bool(self.agent_class.resume_options.get("include_buffer"))

    @property
    def default_space(self) -> str:
        return next(iter(self.studies))

    def study(self, space: str | None = None) -> StudyDefaults:
        """The default study in ``space`` (None: the default space's; a space with none of its
        own: the default space's, searching ``space``)."""
        space = self.default_space if space is None else space
        self.space(space)  # an unknown space: named
        return self.studies.get(space) or self.studies[self.default_space]

    def space(self, name: str = "paper") -> tuple[Param, ...]:
        """The search space ``name``; a clear error naming the spaces for another name."""
        if name not in self.spaces:
            raise ValueError(f"unknown search space {name!r}; spaces: {sorted(self.spaces)}")
        return self.spaces[name]

    def searched_fields(self) -> list[str]:
        """Every field some space searches, the paper's first, each once."""
        names = [p.name for p in self.spaces.get("paper", ())]
        return list(dict.fromkeys(names + [p.name for sp in self.spaces.values() for p in sp]))


def batched_study(**settings: Any) -> StudyDefaults:
    """The default study of a batched search space (SAC's and TD3's), ``settings`` on top.

    From the ``batched-64`` preset, where a 20K-step trial takes about a minute on one core: one
    training seed, successive halving (most trials stop at the first rung, 5K steps), the score
    the mean of the 15K and 20K evaluations (docs/tuning.md); 100 trials or an hour, and a
    resume point every 2,000 steps, as an off-policy trial can be stopped by the end of a
    sitting."""
    base = {"space": "batched", "base": "batched-64", "seeds": (0,), "pruner": "halving",
            "score_last": 2, "n_startup_trials": 10}  # fmt: skip
    return StudyDefaults({**base, **settings}, n_trials=100, time_budget_h=1.0, resume_every=2_000)


def _stacked_sac(agents: list[Any]) -> Any:
    from algos.sac.stacked import StackedSAC  # the group's module imports SAC's

    return StackedSAC(agents)


def _sac_stacking_refusal(config: Any) -> str | None:
    from algos.sac.stacked import stacking_refusal

    return stacking_refusal(config)


ALGOS: dict[str, Algorithm] = {
    "ppo": Algorithm(
        ppo.PPO,
        ppo.PRESETS,
        {"paper": ppo.SEARCH_SPACE},
        ppo.fit_sampled,
        # PPO's 150 trials take minutes: no budget, and no resume points (a trial takes
        # seconds, less than writing its points would save).
        studies={"paper": StudyDefaults(n_trials=150)},
        sb3_builder=ppo.sb3_ppo,
        sb3_class="PPO",
        recommended="batched-64",
        paper=PaperResults(default=(8.72, 49.65, 87.29), tpe=(71.69, 83.93, 89.41), sooner=0.7632),
    ),
    "sac": Algorithm(
        sac.SAC,
        sac.PRESETS,
        {"paper": sac.SEARCH_SPACE, "batched": sac.BATCHED_SPACE},
        sac.fit_sampled,
        studies={
            # The batched study, with batched-16 tried second.
            "batched": batched_study(enqueue=("batched-16",)),
            # The paper's space (`--space paper`, results/hpo-default-sac): trials cost up to 20
            # gradient steps per env step, so the same pruning and score, the paper's published
            # pick second, and a time budget (docs/performance.md, "The figures behind the
            # code").
            "paper": StudyDefaults(
                settings={
                    "space": "paper",
                    "seeds": (0,),
                    "pruner": "halving",
                    "score_last": 2,
                    "n_startup_trials": 8,
                    "enqueue": ("paper-best",),
                },
                n_trials=40,
                time_budget_h=4.0,
                resume_every=2_000,
            ),
        },
        sb3_builder=sac.sb3_sac,
        sb3_class="SAC",
        recommended="batched-64",
        stack=_stacked_sac,
        stack_refusal=_sac_stacking_refusal,
        paper=PaperResults(
            default=(3.22, 74.64, 86.59),
            tpe=(79.69, 85.12, 89.75),
            sooner=0.8039,
            default_note=(
                " (a fixed temperature of 0.2, table 4's default column, outweighs rewards of "
                "minus a distance of about 0.1-0.3 m a step; SB3's own default learns the "
                "temperature instead: the `sb3` preset)"
            ),
        ),
        # A tuned SAC config can take 17 gradient steps per env step: resume points every
        # 2,000 steps keep what a stop loses short (docs/performance.md).
        save_every=2_000,
    ),
    "td3": Algorithm(
        td3.TD3,
        td3.PRESETS,
        {"batched": td3.SEARCH_SPACE},
        td3.fit_sampled,
        studies={"batched": batched_study()},
        sb3_builder=td3.sb3_td3,
        sb3_class="TD3",
        recommended="batched-64",
        save_every=2_000,
    ),
}


DEFAULT_ALGO = "ppo"
"""What ``python -m hpo.run`` tunes when not told: PPO, the paper's first algorithm."""


def algorithm(algo: str) -> Algorithm:
    """The table entry of ``algo``; a clear error for an unknown name."""
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; algorithms: {sorted(ALGOS)}")
    return ALGOS[algo]


def stacking_algos() -> list[str]:
    """The algorithms whose seeds can train stacked in one process (``--stack-seeds``)."""
    return [algo for algo, entry in ALGOS.items() if entry.stack is not None]


def agent_class(algo: str) -> type[Agent]:
    """The agent class of ``algo`` (``PPO``, ``SAC``); a clear error for an unknown name."""
    return algorithm(algo).agent_class


def presets(algo: str) -> dict[str, dict[str, Any]]:
    return algorithm(algo).presets


def resolve_config(
    algo: str, source: str | os.PathLike[str], overrides: dict[str, Any] | None = None
) -> Any:
    """The algorithm's config from a preset name or a file, with field ``overrides`` on top.

    Raises ``ValueError`` naming the preset, file, field or value at fault.
    """
    cls = agent_class(algo).config_class
    config = load_config(cls, source, presets(algo), algo)
    return config_from_dict(cls, overrides, config) if overrides else config


def make_sb3(algo: str, config: Any, env_id: str = kin_panda.ENV_ID) -> Any:
    """SB3's model of ``algo`` with ``config``'s hyperparameters (the entry's ``sb3_builder``),
    on ``env_id``."""
    builder = algorithm(algo).sb3_builder
    if builder is None:
        peers = sorted(a for a, entry in ALGOS.items() if entry.sb3_builder is not None)
        raise ValueError(f"no SB3 peer for algorithm {algo!r}; peers: {peers}")
    sb3.require_sb3()
    return builder(config, env_id=env_id)


def load_sb3(
    algo: str, config: Any, path: Any, include_buffer: bool = False, env_id: str = kin_panda.ENV_ID
) -> Any:
    """SB3's model of ``algo`` saved at ``path`` (:func:`algos.peers.sb3.load_model`), on
    ``env_id``, ready to train on; ``include_buffer`` refills an off-policy model's replay
    buffer."""
    sb3.require_sb3()
    return sb3.load_model(str(algorithm(algo).sb3_class), config, path, include_buffer, env_id)
