"""SAC's hyperparameters (SB3's names and defaults), its presets and its search spaces."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from algos.core.config import (
    OMIT_AT_DEFAULT,
    OURS_ONLY,
    check_field_types,
    config_from_preset,
    require,
    require_int,
)
from algos.core.networks import ACTIVATIONS, COMPUTE_DTYPES
from algos.core.schedules import check_schedules
from algos.core.tuning import Param, fit_replay_cap

ENGINES = ("torch", "numpy")
"""``SACConfig.engine``: autograd (the default), or the gradients written out in NumPy."""


@dataclass(frozen=True)
class SACConfig:
    """SAC hyperparameters; field names and defaults are SB3's (``stable_baselines3.SAC``).

    SB3's ``ent_coef="auto"`` (learned from 1.0) is ``learn_ent_coef=True, ent_coef=1.0``; its
    ``"auto_0.1"`` is ``learn_ent_coef=True, ent_coef=0.1``; a fixed float is
    ``learn_ent_coef=False``. SB3's ``target_entropy="auto"`` is ``target_entropy=None``.
    """

    learning_rate: float = 3e-4
    """Adam step size of the actor, the critics and the temperature."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity, in transitions."""
    learning_starts: int = 100
    """Env steps of uniform random actions before the first update."""
    batch_size: int = 256
    """Minibatch size of each gradient step."""
    tau: float = 0.005
    """Polyak coefficient of the target critics (1: hard copy)."""
    gamma: float = 0.99
    """Discount factor."""
    train_freq: int = 1
    """Update every this many steps of the vector env (each step is n_envs transitions)."""
    gradient_steps: int = 1
    """Gradient steps per update (-1: as many as transitions collected since the last)."""
    ent_coef: float = 1.0
    """The temperature alpha: its initial value if learned, else its fixed value."""
    learn_ent_coef: bool = True
    """Learn log alpha against ``target_entropy`` (SB3's ``ent_coef="auto"``)."""
    target_update_interval: int = 1
    """Update the target critics every this many gradient steps."""
    target_entropy: float | None = None
    """Entropy the temperature aims at (None: -dim(A), SB3's "auto")."""
    use_sde: bool = False
    """Generalised state-dependent exploration instead of independent Gaussian noise."""
    sde_sample_freq: int = -1
    """Resample gSDE's noise every this many env steps (-1: at every update window)."""
    use_sde_at_warmup: bool = False
    """Explore with gSDE instead of uniform actions before learning_starts."""
    target_update_per_call: bool = True
    """SB3's counting: ``target_update_interval`` counts the gradient steps of one update call
    (``gradient_step % interval == 0`` with the index restarting at 0 each call; see
    DLR-RM/stable-baselines3#2158), so with gradient_steps=1 the targets move every step.
    False counts every gradient step since the start, what the docs describe."""
    n_envs: int = 1
    """Parallel sub-envs of the batched env."""
    net_arch: tuple[int, ...] = (256, 256)
    """Hidden sizes of the actor and of each critic."""
    activation: str = "relu"
    """Hidden activation: relu (SB3's SAC default), tanh or elu."""
    log_std_init: float = -3.0
    """Initial log std of gSDE's sigma (SB3's SAC default; unused without gSDE)."""
    clip_mean: float = 2.0
    """With gSDE, the action mean is clipped to [-clip_mean, clip_mean] before tanh (SB3)."""
    seed: int | None = None
    """Seed of the networks, the sampling, the buffer and the env (None: random)."""
    device: str = "cpu"
    """Torch device."""
    compute_dtype: str = field(default="float32", metadata={OMIT_AT_DEFAULT: True, OURS_ONLY: True})
    """What the actor's trunk and the critics multiply in: float32 (SB3's), or bfloat16, ours
    only and opt-in, on CPUs with bf16 units (AVX512-BF16, AMX): the weights, losses and Adam
    stay float32. Its learning against float32's is in docs/performance.md ("bf16")."""
    engine: str = field(default="torch", metadata={OMIT_AT_DEFAULT: True, OURS_ONLY: True})
    """How a gradient step's gradients are computed: torch (autograd, SB3's maths op for op),
    or numpy, ours only and opt-in: the same update with its gradients written out in NumPy
    (:mod:`algos.sac.numpy_engine`), equal to float tolerance, faster on CPU; no gSDE or bf16."""
    learning_rate_schedule: str = field(default="constant", metadata={OMIT_AT_DEFAULT: True})
    """How learning_rate changes over training: constant, or linear (SB3's and rl-zoo3's
    ``lin_X``: from learning_rate at step 0 down to 0 at schedule_timesteps,
    :mod:`algos.core.schedules`)."""
    schedule_timesteps: int | None = field(default=None, metadata={OMIT_AT_DEFAULT: True})
    """The env steps at which a linear schedule reaches 0 (SB3: the ``learn`` call's total;
    rl-zoo3: the entry's ``n_timesteps``); None without one."""

    def __post_init__(self) -> None:
        if isinstance(self.ent_coef, str) and self.ent_coef.startswith("auto"):
            raise ValueError(
                f"ent_coef={self.ent_coef!r}: SB3's 'auto' (a learned temperature) is "
                "learn_ent_coef=true here, with ent_coef its start (SB3's 'auto': 1.0, "
                "'auto_0.1': 0.1)"
            )
        check_field_types(self)
        check_schedules(self, {"learning_rate": "learning_rate_schedule"})
        require(self.learning_rate > 0 and math.isfinite(self.learning_rate),
                "learning_rate", self.learning_rate, "a finite number > 0")  # fmt: skip
        for name in ("buffer_size", "batch_size", "train_freq", "target_update_interval",
                     "n_envs"):  # fmt: skip
            require_int(name, getattr(self, name), 1)
        require_int("learning_starts", self.learning_starts, 0)
        if self.gradient_steps != -1:
            require_int("gradient_steps", self.gradient_steps, 1, "an integer >= 1, or -1")
        require(0 < self.tau <= 1, "tau", self.tau, "in (0, 1]")
        require(0 < self.gamma <= 1, "gamma", self.gamma, "in (0, 1]")
        if self.learn_ent_coef:
            require(self.ent_coef > 0 and math.isfinite(self.ent_coef), "ent_coef",
                    self.ent_coef, "> 0 when learned (its log is the parameter)")  # fmt: skip
        else:
            require(self.ent_coef >= 0 and math.isfinite(self.ent_coef), "ent_coef",
                    self.ent_coef, "a finite number >= 0")  # fmt: skip
        require(self.target_entropy is None or math.isfinite(self.target_entropy),
                "target_entropy", self.target_entropy, "None or finite")  # fmt: skip
        require(self.sde_sample_freq == -1 or self.sde_sample_freq >= 1,
                "sde_sample_freq", self.sde_sample_freq, "-1 or an integer >= 1")  # fmt: skip
        require(len(self.net_arch) >= 1 and all(w >= 1 for w in self.net_arch),
                "net_arch", self.net_arch, "one or more positive widths")  # fmt: skip
        require(self.activation in ACTIVATIONS, "activation", self.activation,
                f"one of {sorted(ACTIVATIONS)}")  # fmt: skip
        require(math.isfinite(self.log_std_init), "log_std_init", self.log_std_init, "finite")
        require(self.clip_mean > 0, "clip_mean", self.clip_mean, "> 0")
        require(self.compute_dtype in COMPUTE_DTYPES, "compute_dtype", self.compute_dtype,
                f"one of {sorted(COMPUTE_DTYPES)}")  # fmt: skip
        require(self.engine in ENGINES, "engine", self.engine, f"one of {list(ENGINES)}")
        if self.engine == "numpy":
            require(not self.use_sde, "use_sde", self.use_sde, "False with engine='numpy'")
            require(self.compute_dtype == "float32", "compute_dtype", self.compute_dtype,
                    "float32 with engine='numpy'")  # fmt: skip


PRESETS: dict[str, dict[str, Any]] = {
    # SB3's own defaults: the dataclass defaults themselves.
    "sb3": {},
    # The paper's table 4, default column: a fixed temperature of 0.2 and 1,000 warm-up steps
    # (SB3 learns alpha from 1.0 and starts at 100).
    "paper-default": {"learning_starts": 1000, "ent_coef": 0.2, "learn_ent_coef": False},
    # The paper's table 4, best column (TPE's pick).
    "paper-best": {
        "buffer_size": 79_709, "learning_starts": 7_126, "batch_size": 104, "tau": 0.03448,
        "gamma": 0.92097, "learning_rate": 0.000728, "ent_coef": 0.008345,
        "learn_ent_coef": False, "target_update_interval": 40, "gradient_steps": 10,
        "use_sde": True,
    },
    # The batched env (SB3's semantics: gradient_steps per vector step, so each preset replays
    # 16 transitions per env step), picked by time to 88% on 10,000 test targets from a sweep of
    # 20 configs on one core (docs/agents.md, "Batched SAC"; `python -m algos.bench --algo
    # threshold`): a fixed small temperature, a short horizon, a large step size and fast
    # targets; no gSDE, so SBX runs them too.
    "batched-16": {
        "n_envs": 16, "batch_size": 256, "gradient_steps": 1, "learning_rate": 3e-3,
        "learning_starts": 1000, "tau": 0.02, "gamma": 0.9, "ent_coef": 0.003,
        "learn_ent_coef": False,
    },
    "batched-64": {
        "n_envs": 64, "batch_size": 256, "gradient_steps": 4, "learning_rate": 3e-3,
        "learning_starts": 1000, "tau": 0.02, "gamma": 0.9, "ent_coef": 0.003,
        "learn_ent_coef": False,
    },
}  # fmt: skip


# The paper's table 4 search space; log scales where a range spans decades. ent_coef is a fixed
# temperature here (learn_ent_coef=False in the base, as in the paper's default and best columns).
SEARCH_SPACE: tuple[Param, ...] = (
    Param("buffer_size", 1_000, 1_000_000, log=True, integer=True),
    Param("learning_starts", 100, 10_000, log=True, integer=True),
    Param("batch_size", 16, 256, log=True, integer=True),
    Param("tau", 0.001, 0.1, log=True),
    Param("gamma", 0.9, 0.999),
    Param("learning_rate", 1e-5, 1e-1, log=True),
    Param("ent_coef", 0.0, 0.2),
    Param("target_update_interval", 1, 100, log=True, integer=True),
    Param("gradient_steps", 1, 20, integer=True),
    Param("use_sde", choices=(False, True)),
)


# The batched space (``hpo.run --algo sac``'s default): the paper's fields and ranges, with
# batches up to 4,096, the batched env's width and gradient steps counted per vector step (SB3's
# semantics: each vector step is n_envs transitions), and the fixed temperature on a log scale
# from 1e-4: the squashed policy pays in entropy for an action near +-1, which some of the
# test's targets need, so the best temperatures are small, and uniform on [0, 0.2], as the paper
# samples it, a draw seldom falls there (docs/agents.md, "The temperature and the squash").
BATCHED_SPACE: tuple[Param, ...] = (
    Param("n_envs", choices=(16, 32, 64, 128)),
    Param("batch_size", 64, 4096, log=True, integer=True),
    Param("gradient_steps", 1, 16, integer=True),
    *(
        Param("ent_coef", 1e-4, 0.2, log=True) if p.name == "ent_coef" else p
        for p in SEARCH_SPACE
        if p.name not in ("batch_size", "gradient_steps")
    ),
)


def sac_config(preset: str = "sb3", **overrides: Any) -> SACConfig:
    """A preset with field overrides: ``sac_config("paper-best", n_envs=8, seed=0)``."""
    return config_from_preset(SACConfig, PRESETS, preset, overrides)


fit_sampled = fit_replay_cap
"""The batched space's rule for a sampled point: the replay cap of
:func:`algos.core.tuning.fit_replay_cap`."""
