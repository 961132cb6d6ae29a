"""TD3's hyperparameters (SB3's names and defaults), its presets and its search space."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from algos.core.config import (
    OMIT_AT_DEFAULT,
    check_field_types,
    config_from_preset,
    require,
    require_int,
)
from algos.core.networks import ACTIVATIONS
from algos.core.schedules import check_schedules
from algos.core.tuning import Param, fit_replay_cap


@dataclass(frozen=True)
class TD3Config:
    """TD3 hyperparameters; field names and defaults are SB3's (``stable_baselines3.TD3``).

    SB3's ``action_noise`` is an object; here it is the standard deviation of SB3's
    ``NormalActionNoise(0, sigma)`` on every action dimension, in the [-1, 1] action scale, and
    0.0 is SB3's ``None`` (no exploration noise: the default).
    """

    learning_rate: float = 1e-3
    """Adam step size of the actor and the critics."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity, in transitions."""
    learning_starts: int = 100
    """Env steps of uniform random actions before the first update."""
    batch_size: int = 256
    """Minibatch size of each gradient step."""
    tau: float = 0.005
    """Polyak coefficient of the target networks (1: hard copy)."""
    gamma: float = 0.99
    """Discount factor."""
    train_freq: int = 1
    """Update every this many steps of the vector env (each step is n_envs transitions)."""
    gradient_steps: int = 1
    """Gradient steps per update (-1: as many as transitions collected since the last)."""
    action_noise: float = 0.0
    """Exploration: std of the Gaussian added to the actor's action, then clipped to [-1, 1]."""
    policy_delay: int = 2
    """The actor and the targets are updated every this many critic updates."""
    target_policy_noise: float = 0.2
    """Std of the Gaussian added to the target policy's action (target policy smoothing)."""
    target_noise_clip: float = 0.5
    """That noise is clipped to [-target_noise_clip, target_noise_clip]."""
    n_envs: int = 1
    """Parallel sub-envs of the batched env."""
    net_arch: tuple[int, ...] = (400, 300)
    """Hidden sizes of the actor and of each critic (SB3's TD3 default, the paper's)."""
    activation: str = "relu"
    """Hidden activation: relu (SB3's default), tanh or elu."""
    seed: int | None = None
    """Seed of the networks, the sampling, the buffer and the env (None: random)."""
    device: str = "cpu"
    """Torch device."""
    learning_rate_schedule: str = field(default="constant", metadata={OMIT_AT_DEFAULT: True})
    """How learning_rate changes over training: constant, or linear (SB3's and rl-zoo3's
    ``lin_X``: from learning_rate at step 0 down to 0 at schedule_timesteps,
    :mod:`algos.core.schedules`)."""
    schedule_timesteps: int | None = field(default=None, metadata={OMIT_AT_DEFAULT: True})
    """The env steps at which a linear schedule reaches 0 (SB3: the ``learn`` call's total;
    rl-zoo3: the entry's ``n_timesteps``); None without one."""

    def __post_init__(self) -> None:
        check_field_types(self)
        check_schedules(self, {"learning_rate": "learning_rate_schedule"})
        require(self.learning_rate > 0 and math.isfinite(self.learning_rate),
                "learning_rate", self.learning_rate, "a finite number > 0")  # fmt: skip
        for name in ("buffer_size", "batch_size", "train_freq", "policy_delay", "n_envs"):
            require_int(name, getattr(self, name), 1)
        require_int("learning_starts", self.learning_starts, 0)
        if self.gradient_steps != -1:
            require_int("gradient_steps", self.gradient_steps, 1, "an integer >= 1, or -1")
        require(0 < self.tau <= 1, "tau", self.tau, "in (0, 1]")
        require(0 < self.gamma <= 1, "gamma", self.gamma, "in (0, 1]")
        for name in ("action_noise", "target_policy_noise", "target_noise_clip"):
            value = getattr(self, name)
            require(value >= 0 and math.isfinite(value), name, value, "a finite number >= 0")
        require(len(self.net_arch) >= 1 and all(w >= 1 for w in self.net_arch),
                "net_arch", self.net_arch, "one or more positive widths")  # fmt: skip
        require(self.activation in ACTIVATIONS, "activation", self.activation,
                f"one of {sorted(ACTIVATIONS)}")  # fmt: skip


PRESETS: dict[str, dict[str, Any]] = {
    # SB3's own defaults: the dataclass defaults themselves.
    "sb3": {},
    # rl-zoo3's TD3 settings for continuous control (hyperparams/td3.yml: Pendulum-v1 and the
    # PyBullet envs): Gaussian exploration noise of 0.1, the rest SB3's.
    "zoo": {"action_noise": 0.1},
    # The batched env, as SAC's batched presets (SB3's semantics: gradient_steps per vector
    # step): SAC's batched-64 with 256-256 networks and its temperature replaced by exploration
    # noise of 0.1. Picked from two sweeps (docs/agents.md, "TD3"): action_noise 0.05 / 0.1 /
    # 0.2 x policy_delay 1 / 2 on seeds 0-2, then policy_delay x learning_rate 1e-3 / 3e-3 on
    # seeds 0-7, where an undelayed actor learned sooner but one seed in eight never learned.
    "batched-64": {
        "n_envs": 64, "batch_size": 256, "gradient_steps": 4, "learning_rate": 3e-3,
        "learning_starts": 1000, "tau": 0.02, "gamma": 0.9, "action_noise": 0.1,
        "net_arch": (256, 256),
    },
}  # fmt: skip


# The batched space (``hpo.run --algo td3``'s default): SAC's batched space's shared fields and
# ranges, with TD3's exploration noise, smoothing and delay in place of the temperature.
SEARCH_SPACE: tuple[Param, ...] = (
    Param("n_envs", choices=(16, 32, 64, 128)),
    Param("batch_size", 64, 4096, log=True, integer=True),
    Param("gradient_steps", 1, 16, integer=True),
    Param("buffer_size", 1_000, 1_000_000, log=True, integer=True),
    Param("learning_starts", 100, 10_000, log=True, integer=True),
    Param("tau", 0.001, 0.1, log=True),
    Param("gamma", 0.9, 0.999),
    Param("learning_rate", 1e-5, 1e-1, log=True),
    Param("action_noise", 0.0, 0.5),
    Param("target_policy_noise", 0.0, 0.5),
    Param("policy_delay", 1, 4, integer=True),
)


def td3_config(preset: str = "sb3", **overrides: Any) -> TD3Config:
    """A preset with field overrides: ``td3_config("batched-64", seed=0)``."""
    return config_from_preset(TD3Config, PRESETS, preset, overrides)


fit_sampled = fit_replay_cap
"""The batched space's rule for a sampled point: the replay cap of
:func:`algos.core.tuning.fit_replay_cap`."""
