"""PPO's hyperparameters (SB3's names and defaults), its presets and its search space."""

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
from algos.core.networks import ACTIVATIONS
from algos.core.schedules import check_schedules
from algos.core.tuning import Param

ENGINES = ("torch", "numpy")
"""``PPOConfig.engine``: autograd (the default), or the gradients written out in NumPy."""


@dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters; field names and defaults are SB3's (``stable_baselines3.PPO``)."""

    learning_rate: float = 3e-4
    """Adam step size (its start, under a linear ``learning_rate_schedule``)."""
    n_steps: int = 2048
    """Steps collected per sub-env per rollout; the rollout holds n_steps * n_envs transitions."""
    batch_size: int = 64
    """Minibatch size for the updates."""
    n_epochs: int = 10
    """Passes over the rollout per update."""
    gamma: float = 0.99
    """Discount factor."""
    gae_lambda: float = 0.95
    """GAE's bias-variance trade-off (1: Monte Carlo returns, 0: one-step TD)."""
    clip_range: float = 0.2
    """Policy ratio clipping epsilon."""
    clip_range_vf: float | None = None
    """Value clipping around the old values (None: no value clipping, SB3's default)."""
    normalize_advantage: bool = True
    """Normalise advantages per minibatch to zero mean and unit std."""
    ent_coef: float = 0.0
    """Weight of the entropy bonus."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    max_grad_norm: float = 0.5
    """Global gradient norm clip."""
    use_sde: bool = False
    """Generalised state-dependent exploration instead of independent Gaussian noise."""
    sde_sample_freq: int = -1
    """Resample gSDE's noise matrix every this many steps (-1: once per rollout)."""
    target_kl: float | None = None
    """Stop the update's epochs once approx KL exceeds 1.5 * target_kl (None: never)."""
    n_envs: int = 1
    """Parallel sub-envs of the batched env."""
    net_arch: tuple[int, ...] = (64, 64)
    """Hidden sizes of the actor and of the (separate) critic."""
    activation: str = "tanh"
    """Hidden activation: tanh (SB3's PPO default), relu or elu."""
    log_std_init: float = 0.0
    """Initial log standard deviation of the policy (of gSDE's sigma with use_sde)."""
    ortho_init: bool = True
    """SB3's orthogonal initialisation; False leaves PyTorch's default."""
    seed: int | None = None
    """Seed of the networks, the sampling, the minibatches and the env (None: random)."""
    device: str = "cpu"
    """Torch device."""
    engine: str = field(default="torch", metadata={OMIT_AT_DEFAULT: True, OURS_ONLY: True})
    """How a minibatch's gradients are computed: torch (autograd, SB3's maths op for op), or
    numpy, ours only and opt-in: the same loss with its gradients written out in NumPy
    (:mod:`algos.ppo.numpy_engine`), equal to float tolerance, faster on CPU; no gSDE."""
    learning_rate_schedule: str = field(default="constant", metadata={OMIT_AT_DEFAULT: True})
    """How learning_rate changes over training: constant, or linear (SB3's and rl-zoo3's
    ``lin_X``: from learning_rate at step 0 down to 0 at schedule_timesteps,
    :mod:`algos.core.schedules`)."""
    clip_range_schedule: str = field(default="constant", metadata={OMIT_AT_DEFAULT: True})
    """How clip_range changes over training: constant, or linear (rl-zoo3's ``lin_0.2``)."""
    schedule_timesteps: int | None = field(default=None, metadata={OMIT_AT_DEFAULT: True})
    """The env steps at which a linear schedule reaches 0 (SB3: the ``learn`` call's total;
    rl-zoo3: the entry's ``n_timesteps``); None without one."""

    def __post_init__(self) -> None:
        check_field_types(self)
        check_schedules(self, {"learning_rate": "learning_rate_schedule",
                               "clip_range": "clip_range_schedule"})  # fmt: skip
        require(self.learning_rate > 0 and math.isfinite(self.learning_rate),
                "learning_rate", self.learning_rate, "a finite number > 0")  # fmt: skip
        for name in ("n_steps", "batch_size", "n_epochs", "n_envs"):
            require_int(name, getattr(self, name), 1)
        require(0 < self.gamma <= 1, "gamma", self.gamma, "in (0, 1]")
        require(0 <= self.gae_lambda <= 1, "gae_lambda", self.gae_lambda, "in [0, 1]")
        require(self.clip_range > 0, "clip_range", self.clip_range, "> 0")
        require(self.clip_range_vf is None or self.clip_range_vf > 0,
                "clip_range_vf", self.clip_range_vf, "None or > 0")  # fmt: skip
        require(self.ent_coef >= 0, "ent_coef", self.ent_coef, ">= 0")
        require(self.vf_coef >= 0, "vf_coef", self.vf_coef, ">= 0")
        require(self.max_grad_norm > 0, "max_grad_norm", self.max_grad_norm, "> 0")
        require(self.sde_sample_freq == -1 or self.sde_sample_freq >= 1,
                "sde_sample_freq", self.sde_sample_freq, "-1 or an integer >= 1")  # fmt: skip
        require(self.target_kl is None or self.target_kl > 0,
                "target_kl", self.target_kl, "None or > 0")  # fmt: skip
        rollout = self.n_steps * self.n_envs
        require(self.batch_size <= rollout, "batch_size", self.batch_size,
                f"<= n_steps * n_envs = {rollout}")  # fmt: skip
        require(not (self.normalize_advantage and self.batch_size < 2), "batch_size",
                self.batch_size, ">= 2 when normalize_advantage (a std of one sample)")  # fmt: skip
        require(len(self.net_arch) >= 1 and all(w >= 1 for w in self.net_arch),
                "net_arch", self.net_arch, "one or more positive widths")  # fmt: skip
        require(self.activation in ACTIVATIONS, "activation", self.activation,
                f"one of {sorted(ACTIVATIONS)}")  # fmt: skip
        require(math.isfinite(self.log_std_init), "log_std_init", self.log_std_init, "finite")
        require(self.engine in ENGINES, "engine", self.engine, f"one of {list(ENGINES)}")
        if self.engine == "numpy":
            require(not self.use_sde, "use_sde", self.use_sde, "False with engine='numpy'")


PRESETS: dict[str, dict[str, Any]] = {
    # SB3's own defaults: the dataclass defaults themselves.
    "sb3": {},
    # The paper's table 3, default column: identical to SB3's defaults for PPO.
    "paper-default": {
        "learning_rate": 3e-4, "n_steps": 2048, "batch_size": 64, "gamma": 0.99,
        "ent_coef": 0.0, "vf_coef": 0.5, "max_grad_norm": 0.5, "gae_lambda": 0.95,
        "clip_range": 0.2,
    },
    # The paper's table 3, best column (TPE's pick).
    "paper-best": {
        "learning_rate": 0.0153, "n_steps": 559, "batch_size": 193, "gamma": 0.9657,
        "ent_coef": 0.0548, "vf_coef": 0.3999, "max_grad_norm": 9.4229, "gae_lambda": 0.8543,
        "clip_range": 0.2865,
    },
    # Batched collection with the same 2,048-step rollout spread over sub-envs, larger
    # minibatches and a larger step size: as good per env step as `sb3` on KinPandaReach-v0
    # (BENCHMARKS.md, `python -m algos.bench`), several times faster per env step.
    "batched-8": {"n_envs": 8, "n_steps": 256, "batch_size": 256, "learning_rate": 1e-3},
    "batched-64": {"n_envs": 64, "n_steps": 32, "batch_size": 512, "learning_rate": 1e-3},
}  # fmt: skip


# The paper's table 3 search space; log scales where a range spans decades. The tuner samples these
# fields on top of a base config (the `paper-default` preset unless told otherwise).
SEARCH_SPACE: tuple[Param, ...] = (
    Param("learning_rate", 1e-5, 1e-1, log=True),
    Param("n_steps", 64, 4096, log=True, integer=True),
    Param("batch_size", 16, 256, log=True, integer=True),
    Param("gamma", 0.95, 0.999),
    Param("ent_coef", 0.0, 0.1),
    Param("vf_coef", 0.2, 1.0),
    Param("max_grad_norm", 0.1, 10.0, log=True),
    Param("gae_lambda", 0.8, 0.99),
    Param("clip_range", 0.1, 0.4),
)


def fit_sampled(base: PPOConfig, params: dict[str, Any]) -> dict[str, Any]:
    """Map a sampled point the config would reject onto the nearest valid one.

    A minibatch cannot be larger than the rollout (n_steps x n_envs): such a ``batch_size`` is
    cut to the rollout, so the point trains with whole-rollout minibatches, as SB3 would after its
    warning. Nothing else in the space can be invalid.
    """
    rollout = params.get("n_steps", base.n_steps) * base.n_envs
    if params.get("batch_size", base.batch_size) > rollout:
        return {**params, "batch_size": rollout}
    return params


def ppo_config(preset: str = "sb3", **overrides: Any) -> PPOConfig:
    """A preset with field overrides: ``ppo_config("paper-best", n_envs=8, seed=0)``."""
    return config_from_preset(PPOConfig, PRESETS, preset, overrides)
