"""Our agents and Stable-Baselines3's on Gymnasium's Pendulum-v1, on rl-zoo3's tuned settings.

    python -m algos.pendulum                 # PPO (100K env steps) and SAC (20K), seeds 0-2
    python -m algos.pendulum --algo sac --seeds 0

Pendulum-v1 is the first env a learner tries, and its actions are in [-2, 2], not [-1, 1]: it
is taken by its id, as SB3 takes it (``algos.core.envs.make_vector_env``; SAC maps its squashed
actions onto the bounds as SB3's ``unscale_action`` does, PPO clips to them as SB3's PPO does).
Each seed trains ours and then SB3's on the same hyperparameters (:data:`ZOO`: rl-zoo3's
``hyperparams/ppo.yml`` and ``sac.yml`` entries for Pendulum-v1, the rest each library's
defaults, which are the same), then plays :data:`EPISODES` deterministic episodes, reset with
seeds 0-9. The table gives each seed's mean return, the median over seeds and the training
seconds (one torch thread). A check that our agents learn what SB3's learn on an env that is not
ours, not a benchmark of record.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from algos.core.provenance import cpu_model
from algos.parsing import command_parser, parse_int_list
from algos.peers.sb3 import require_sb3
from algos.registry import algorithm, resolve_config

ENV_ID = "Pendulum-v1"
EPISODES = 10
ZOO: dict[str, tuple[int, dict[str, Any]]] = {
    "ppo": (100_000, {"n_envs": 4, "n_steps": 1024, "gae_lambda": 0.95, "gamma": 0.9,
                      "n_epochs": 10, "ent_coef": 0.0, "learning_rate": 1e-3,
                      "clip_range": 0.2, "use_sde": True, "sde_sample_freq": 4}),
    "sac": (20_000, {"learning_rate": 1e-3}),
}  # fmt: skip
"""Per algorithm: (env steps, the fields rl-zoo3 sets for Pendulum-v1 on SB3's defaults)."""


def mean_return(policy: Callable[[np.ndarray], np.ndarray], episodes: int = EPISODES) -> float:
    """Mean return of ``episodes`` episodes of Pendulum-v1, reset with seeds 0.., each action
    ``policy(obs)`` (in the env's bounds)."""
    env = gym.make(ENV_ID)
    returns = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=episode)
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    env.close()
    return float(np.mean(returns))


Result = dict[str, tuple[float, float]]
"""``{"ours": (mean return, training s), "SB3": (...)}``: one seed of one algorithm."""


def train_both(algo: str, seed: int, timesteps: int | None = None) -> Result:
    """Ours, then SB3's, on one seed of rl-zoo3's settings for ``algo``."""
    steps, fields = ZOO[algo]
    steps = steps if timesteps is None else timesteps
    entry = algorithm(algo)
    config = resolve_config(algo, "sb3", {"seed": seed, **fields})
    agent = entry.agent_class(config, env=ENV_ID)
    ours_s = timed_learn(agent, steps)
    ours = (mean_return(agent.predict), ours_s)
    assert entry.sb3_builder is not None  # ZOO holds algorithms with an SB3 peer
    model = entry.sb3_builder(config, env_id=ENV_ID)  # seeds globally
    theirs_s = timed_learn(model, steps)
    return {"ours": ours,
            "SB3": (mean_return(lambda obs: model.predict(obs, deterministic=True)[0]),
                    theirs_s)}  # fmt: skip


def timed_learn(learner: Any, steps: int) -> float:
    """Seconds of ``learner.learn(steps)``: training alone, the evaluation episodes after it."""
    start = time.perf_counter()
    learner.learn(steps)
    return time.perf_counter() - start


def table(algo: str, runs: Sequence[Result], steps: int) -> str:
    """One Markdown row per implementation: returns per seed, their median, median seconds."""
    lines = [f"| {algo.upper()}, {steps:,} env steps | mean return per seed | median | "
             "median training s |", "|---|---|---|---|"]  # fmt: skip
    for name in ("ours", "SB3"):
        returns = [run[name][0] for run in runs]
        seconds = statistics.median(run[name][1] for run in runs)
        lines.append(f"| {name} | {', '.join(f'{r:.0f}' for r in returns)} | "
                     f"{statistics.median(returns):.0f} | {seconds:.1f} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    parser = command_parser(
        "python -m algos.pendulum",
        f'{__doc__.splitlines()[0]} Needs Stable-Baselines3: pip install -e ".[bench]".',
    )
    parser.add_argument("--algo", nargs="+", choices=sorted(ZOO), default=sorted(ZOO),
                        help="which agents")  # fmt: skip
    parser.add_argument("--seeds", default="0-2", help="training seeds, for example 0-2")
    parser.add_argument(
        "--timesteps",
        type=int,
        default=None,
        help="env steps per run (default: rl-zoo3's: PPO 100K, SAC 20K)",
    )
    args = parser.parse_args(argv)
    seeds = parse_int_list(args.seeds, "--seeds")
    if args.timesteps is not None and args.timesteps < 1:
        parser.error(f"--timesteps={args.timesteps}: must be >= 1")
    try:
        require_sb3()
    except ValueError as error:
        parser.error(str(error))
    torch.set_num_threads(1)
    print(f"# {ENV_ID}: ours and SB3 on rl-zoo3's settings, {EPISODES} deterministic episodes")
    print(f"CPU: {cpu_model()}; torch {torch.__version__}, 1 thread; seeds {seeds}")
    for algo in args.algo:
        steps = ZOO[algo][0] if args.timesteps is None else args.timesteps
        runs = [train_both(algo, seed, args.timesteps) for seed in seeds]
        print(f"\n{table(algo, runs, steps)}", flush=True)


if __name__ == "__main__":
    main()
