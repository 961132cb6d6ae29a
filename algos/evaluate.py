"""The paper's evaluation protocol: many random targets, K steps each, deterministic actions.

All targets are stepped at once on the batched env (autoreset disabled): each target is one
episode from q0, a success is a termination (distance < 5 cm) within ``max_steps``, and the
steps needed are the step of that first termination. The policy may be one of our agents, an SB3
model (anything with ``predict(obs, deterministic=True)``) or a plain function obs -> action.

On any other env (``--env``) there is no target and no success: :func:`evaluate_returns` scores
the mean return of deterministic episodes reset with fixed seeds, and :class:`Score` says which
of the two figures a run's evaluations hold, and how it is shown.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode

from algos.core.threads import DEFAULT_THREADS, check_threads, held_threads
from kin_panda import ENV_ID, EVAL_MAX_EPISODE_STEPS
from kin_panda.reach import GOAL_HIGH_M, GOAL_LOW_M
from kin_panda.vector import KinPandaReachVectorEnv

EVAL_SEED = 2_024_121
"""Default seed of the evaluation targets: a fixed set, apart from any training seed."""
N_TARGETS = 100_000
"""The paper's evaluation size."""
N_EPISODES = 10
"""Episodes of an evaluation on an env other than the reach task (rl-zoo3 evaluates 5-10)."""


@dataclass(frozen=True)
class Score:
    """The figure a run's evaluations are scored by: the reach task's success rate, or the mean
    episode return on any other env. One place for its key in a summary, its field in an
    evaluation record, and how a table shows it."""

    key: str
    """Its key in a summary's variants (``summary.json``) and a validation's rows."""
    field: str
    """Its field in an evaluation record (``eval/step_<c>.json``)."""
    scale: float
    """Shown as ``scale * value`` (success in %)."""
    bounds: tuple[float, float] | None
    """Where its values lie, for intervals (:func:`algos.stats.aggregate`)."""

    def text(self, value: float) -> str:
        return f"{self.scale * value:.2f}"

    @property
    def unit(self) -> str:
        """The table heading's unit: ``" (%)"`` or nothing."""
        return " (%)" if self.scale == 100.0 else ""


SUCCESS = Score("success", "success_rate", 100.0, (0.0, 1.0))
RETURN = Score("return", "mean_return", 1.0, None)
SCORES = {score.key: score for score in (SUCCESS, RETURN)}
"""Each :class:`Score` by its key (a summary's or a validation record's ``score_key``)."""


def score_for(env_id: str) -> Score:
    """:data:`SUCCESS` on the reach task, :data:`RETURN` on any other env."""
    return SUCCESS if env_id == ENV_ID else RETURN


def score_of(record: dict[str, Any]) -> float:
    """The score an evaluation record holds (:class:`Score`)."""
    field = SUCCESS.field if SUCCESS.field in record else RETURN.field
    return float(record[field])


PolicyFn = Callable[[np.ndarray], np.ndarray]


def as_policy_fn(policy: Any) -> PolicyFn:
    """(B, obs_dim) -> (B, 7) deterministic actions from an agent, an SB3 model or a function."""
    predict = getattr(policy, "predict", None)
    if predict is not None:

        def act(obs: np.ndarray) -> np.ndarray:
            out = predict(obs, deterministic=True)
            return out[0] if isinstance(out, tuple) else out  # SB3 returns (actions, state)

        return act
    if callable(policy):
        return policy
    raise TypeError(f"policy must have predict() or be callable, got {type(policy)}")


def evaluation_targets(n_targets: int = N_TARGETS, seed: int = EVAL_SEED) -> np.ndarray:
    """(n_targets, 3) uniform goals in the goal box, reproducible from ``seed``."""
    if n_targets < 1:
        raise ValueError(f"n_targets must be >= 1, got {n_targets}")
    return np.random.default_rng(seed).uniform(GOAL_LOW_M, GOAL_HIGH_M, (n_targets, 3))


@dataclass(frozen=True)
class EvalResult:
    """What one evaluation measured."""

    success_rate: float
    """Fraction of targets reached (distance < threshold) within max_steps."""
    n_targets: int
    max_steps: int
    steps_histogram: tuple[int, ...]
    """Successes that took 1, 2, ..., max_steps steps."""
    mean_steps_on_success: float
    """Mean steps needed, over successes (nan if none)."""
    final_distance_mean_m: float
    final_distance_median_m: float
    final_distance_p90_m: float
    """Distance at episode end (at success, or after max_steps), metres."""
    ceiling: float | None = None
    """Fraction of the same targets reachable at all in max_steps (kin_panda.oracle), if asked."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def evaluate(
    policy: Any,
    n_targets: int = N_TARGETS,
    max_steps: int = EVAL_MAX_EPISODE_STEPS,
    seed: int = EVAL_SEED,
    goals: np.ndarray | None = None,
    with_ceiling: bool = False,
    chunk_size: int = 100_000,
    threads: int | None = None,
) -> EvalResult:
    """Success rate and steps of ``policy`` on ``n_targets`` targets (or ``goals``), K steps each.

    The default is the paper's test: 100,000 targets from ``EVAL_SEED``, 5 steps, deterministic.
    It computes on ``threads`` (default: the agent's own ``threads``, else 1), held as
    ``learn`` holds them (:func:`algos.core.threads.held_threads`), so its figure does not depend on
    the machine's core count or thread variables.
    """
    act = as_policy_fn(policy)
    threads = getattr(policy, "threads", DEFAULT_THREADS) if threads is None else threads
    with held_threads(check_threads(threads)):
        return _evaluate(act, n_targets, max_steps, seed, goals, with_ceiling, chunk_size)


def _evaluate(
    act: PolicyFn,
    n_targets: int,
    max_steps: int,
    seed: int,
    goals: np.ndarray | None,
    with_ceiling: bool,
    chunk_size: int,
) -> EvalResult:
    goals = evaluation_targets(n_targets, seed) if goals is None else np.asarray(goals, float)
    success = np.zeros(len(goals), dtype=bool)
    steps_needed = np.zeros(len(goals), dtype=np.int64)
    final_distance = np.zeros(len(goals))
    for start in range(0, len(goals), chunk_size):
        part = slice(start, start + chunk_size)
        success[part], steps_needed[part], final_distance[part] = _run_chunk(
            act, goals[part], max_steps
        )
    ceiling = None
    if with_ceiling:
        from kin_panda.oracle import success_ceiling

        ceiling = success_ceiling(goals=goals, max_steps=max_steps)
    histogram = np.bincount(steps_needed[success], minlength=max_steps + 1)[1:]
    return EvalResult(
        success_rate=float(success.mean()),
        n_targets=len(goals),
        max_steps=max_steps,
        steps_histogram=tuple(int(c) for c in histogram),
        mean_steps_on_success=float(steps_needed[success].mean()) if success.any() else np.nan,
        final_distance_mean_m=float(final_distance.mean()),
        final_distance_median_m=float(np.median(final_distance)),
        final_distance_p90_m=float(np.quantile(final_distance, 0.9)),
        ceiling=ceiling,
    )


def _run_chunk(
    act: PolicyFn, goals: np.ndarray, max_steps: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    env = KinPandaReachVectorEnv(
        num_envs=len(goals), max_episode_steps=max_steps, autoreset_mode=AutoresetMode.DISABLED
    )
    obs, info = env.reset(options={"goal": goals})
    success = np.zeros(len(goals), dtype=bool)
    steps_needed = np.zeros(len(goals), dtype=np.int64)
    final_distance = info["distance"].copy()
    for step in range(1, max_steps + 1):
        actions = np.asarray(act(obs), dtype=np.float32)
        obs, _, terminated, _, info = env.step(actions)
        newly = terminated & ~success
        steps_needed[newly] = step
        running = ~success  # episodes still going record their distance
        final_distance[running] = info["distance"][running]
        success |= newly
    return success, steps_needed, final_distance


@dataclass(frozen=True)
class ReturnResult:
    """What an evaluation on an env other than the reach task measured."""

    mean_return: float
    std_return: float
    n_episodes: int
    returns: tuple[float, ...]
    """Each episode's return, episode ``i`` reset with seed ``seed + i``."""
    mean_length: float
    seed: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def evaluate_returns(
    policy: Any,
    env_id: str,
    n_episodes: int = N_EPISODES,
    seed: int = EVAL_SEED,
    threads: int | None = None,
) -> ReturnResult:
    """Mean return of ``n_episodes`` deterministic episodes of ``env_id`` (episode ``i`` reset
    with seed ``seed + i``, so every checkpoint and every run meets the same episodes), the
    policy's actions in the env's units; on ``threads`` as :func:`evaluate` holds them."""
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    act = as_policy_fn(policy)
    threads = getattr(policy, "threads", DEFAULT_THREADS) if threads is None else threads
    env = gym.make(env_id)
    returns, lengths = [], []
    try:
        with held_threads(check_threads(threads)):
            for episode in range(n_episodes):
                obs, _ = env.reset(seed=seed + episode)
                total, length, done = 0.0, 0, False
                while not done:
                    action = np.asarray(act(np.asarray(obs, np.float32)[None]))[0]
                    obs, reward, terminated, truncated, _ = env.step(action)
                    total, length = total + float(reward), length + 1
                    done = bool(terminated or truncated)
                returns.append(total)
                lengths.append(length)
    finally:
        env.close()
    return ReturnResult(
        mean_return=float(np.mean(returns)),
        std_return=float(np.std(returns)),
        n_episodes=n_episodes,
        returns=tuple(returns),
        mean_length=float(np.mean(lengths)),
        seed=seed,
    )
