"""Our agents against Stable-Baselines3's, trained with identical hyperparameters in one run.

    python -m algos.bench                 # PPO: ours vs SB3 at n_envs=1, then ours batched
    python -m algos.bench --curves        # also success at 20K/50K/100K steps over seeds
    python -m algos.bench --quick         # a smoke run

Speed: env steps per second of ``learn`` (whole rollouts, the same number for both libraries),
the median of ``--repeats`` runs, the runs of ours and SB3's interleaved so that machine noise
falls on both; ratios are taken between medians of the same run. Each process uses one torch
thread (``--torch-threads``), which is fastest for these small networks on CPU.

Learning: ``--curves`` trains each config on ``--seeds`` seeds and evaluates the checkpoints
at the first rollout boundary past 20K, 50K and 100K steps on the paper's test (100,000 targets,
5 steps, deterministic policy), printing the mean and the min-max over seeds.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from collections.abc import Callable, Sequence

import numpy as np
import torch

import kin_panda
from algos.agent import Agent
from algos.evaluate import evaluate
from algos.ppo import PPO, PPOConfig, ppo_config

CHECKPOINTS = (20_000, 50_000, 100_000)


def sb3_ppo(config: PPOConfig):
    """SB3's PPO with the same hyperparameters (the fields both libraries have)."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.env_util import make_vec_env

    net = list(config.net_arch)
    activation = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU, "elu": torch.nn.ELU}
    return sb3.PPO(
        "MlpPolicy",
        make_vec_env(kin_panda.ENV_ID, n_envs=config.n_envs, seed=config.seed),
        learning_rate=config.learning_rate,
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        clip_range=config.clip_range,
        clip_range_vf=config.clip_range_vf,
        normalize_advantage=config.normalize_advantage,
        ent_coef=config.ent_coef,
        vf_coef=config.vf_coef,
        max_grad_norm=config.max_grad_norm,
        use_sde=config.use_sde,
        sde_sample_freq=config.sde_sample_freq,
        target_kl=config.target_kl,
        policy_kwargs={
            "net_arch": {"pi": net, "vf": net},
            "activation_fn": activation[config.activation],
            "log_std_init": config.log_std_init,
            "ortho_init": config.ortho_init,
        },
        seed=config.seed,
        device="cpu",
    )


def training_rate(make: Callable[[], object], steps: int) -> float:
    """Env steps/s of ``learn(steps)`` on a fresh model (built outside the timing)."""
    model = make()
    start = time.perf_counter()
    model.learn(steps)  # type: ignore[attr-defined]
    return steps / (time.perf_counter() - start)


def speed_table(steps: int, repeats: int, with_sb3: bool) -> list[tuple[str, float]]:
    """(row, median steps/s): the sb3 preset (ours, SB3's), then ours batched."""
    config = ppo_config("sb3", seed=0)
    ours: list[float] = []
    theirs: list[float] = []
    for _ in range(repeats):
        ours.append(training_rate(lambda: PPO(config, env=kin_panda.ENV_ID), steps))
        if with_sb3:
            theirs.append(training_rate(lambda: sb3_ppo(config), steps))
    rows = [("ours, sb3 preset, n_envs=1", statistics.median(ours))]
    if with_sb3:
        rows.append(("SB3, the same hyperparameters", statistics.median(theirs)))
    for preset in ("batched-8", "batched-64"):
        batched = ppo_config(preset, seed=0)
        rates = [
            training_rate(lambda c=batched: PPO(c, env=kin_panda.ENV_ID), steps)
            for _ in range(repeats)
        ]
        rows.append((f"ours, {preset} preset, n_envs={batched.n_envs}", statistics.median(rates)))
    return rows


def learning_curve(agent: Agent, checkpoints: Sequence[int], n_targets: int) -> list[float]:
    """Success rates on the paper's test at the first rollout boundary past each checkpoint."""
    pending, rates = list(checkpoints), []

    def callback(agent: Agent, metrics: dict[str, float]) -> bool:
        while pending and agent.num_timesteps >= pending[0]:
            rates.append(evaluate(agent, n_targets=n_targets).success_rate)
            pending.pop(0)
        return bool(pending)

    agent.learn(max(checkpoints) * 2, callback=callback)  # type: ignore[attr-defined]
    return rates


def curves_table(presets: Sequence[str], seeds: Sequence[int], n_targets: int) -> None:
    header = " | ".join(f"{c // 1000}K" for c in CHECKPOINTS)
    print(f"\n## Success on the 5-step test ({n_targets:,} targets), seeds {list(seeds)}")
    print(f"| config | {header} | per seed at {CHECKPOINTS[-1] // 1000}K |")
    print("|---" * (len(CHECKPOINTS) + 2) + "|")
    for preset in presets:
        agents = [PPO(ppo_config(preset, seed=s), env=kin_panda.ENV_ID) for s in seeds]
        per_seed = np.array([learning_curve(a, CHECKPOINTS, n_targets) for a in agents])
        cells = [
            f"{100 * col.mean():.2f} [{100 * col.min():.2f}, {100 * col.max():.2f}]"
            for col in per_seed.T
        ]
        last = ", ".join(f"{100 * v:.2f}" for v in per_seed[:, -1])
        print(f"| PPO {preset} | {' | '.join(cells)} | {last} |", flush=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per figure")
    parser.add_argument("--steps", type=int, default=3 * 2048, help="env steps per timed run")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--no-sb3", action="store_true", help="skip the SB3 rows")
    parser.add_argument("--curves", action="store_true", help="also the learning curves")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--presets", nargs="+", default=["sb3", "batched-8", "batched-64"])
    parser.add_argument("--eval-targets", type=int, default=100_000)
    args = parser.parse_args(argv)
    if args.quick:
        args.repeats, args.steps, args.eval_targets = 1, 2048, 2_000
    torch.set_num_threads(args.torch_threads)
    with_sb3 = not args.no_sb3
    if with_sb3:
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            print("stable-baselines3 is not installed (pip install -e '.[bench]'): no SB3 rows")
            with_sb3 = False
    print(f"# PPO training throughput on {kin_panda.ENV_ID}")
    print(f"{platform.node()}: {platform.processor() or platform.machine()}, torch "
          f"{torch.__version__} with {torch.get_num_threads()} thread(s); "
          f"median of {args.repeats} runs of {args.steps:,} env steps")  # fmt: skip
    rows = speed_table(args.steps, args.repeats, with_sb3)
    peer = dict(rows).get("SB3, the same hyperparameters")
    print("| run | env steps/s | vs SB3 |\n|---|---|---|")
    for name, rate in rows:
        ratio = f"{rate / peer:.2f}x" if peer else "-"
        print(f"| {name} | {rate:,.0f} | {ratio} |", flush=True)
    if args.curves:
        curves_table(args.presets, args.seeds, args.eval_targets)


if __name__ == "__main__":
    main()
