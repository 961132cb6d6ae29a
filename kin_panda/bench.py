"""Throughput of the env, single and batched, against panda-gym measured in the same run.

    python -m kin_panda.bench            # all figures; panda-gym rows when it is installed
    python -m kin_panda.bench --quick    # fewer steps, for a smoke run

Every figure is the median of ``--repeats`` timed runs; ratios are taken between medians of the
same run, so they hold on a shared, noisy machine where absolute figures drift.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pinocchio as pin
import torch

import kin_panda
from kin_panda.oracle import success_ceiling
from kin_panda.robot import load_panda
from kin_panda.vector import KinPandaReachVectorEnv

BATCH_SIZES = (1, 64, 1024, 16384)


def _median_rate(run: Callable[[], int], repeats: int) -> float:
    """Median over ``repeats`` of (items processed / seconds) for ``run`` returning its count."""
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        count = run()
        rates.append(count / (time.perf_counter() - start))
    return statistics.median(rates)


def single_env_rate(env: gym.Env, steps: int, repeats: int) -> float:
    """Env steps/s with pre-drawn random actions, resetting at episode end."""
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 7)).astype(np.float32)
    env.reset(seed=0)

    def run() -> int:
        for action in actions:
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        return steps

    return _median_rate(run, repeats)


def unwrapped_rate(steps: int, repeats: int) -> float:
    """Steps/s of the bare env; the time limit is kept by a counter, as TimeLimit would."""
    env = gym.make(kin_panda.ENV_ID).unwrapped
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 7)).astype(np.float32)
    env.reset(seed=0)

    def run() -> int:
        elapsed = 0
        for action in actions:
            _, _, terminated, _, _ = env.step(action)
            elapsed += 1
            if terminated or elapsed == kin_panda.TRAIN_MAX_EPISODE_STEPS:
                env.reset()
                elapsed = 0
        return steps

    return _median_rate(run, repeats)


def batched_rate(num_envs: int, env_steps: int, repeats: int) -> float:
    """Env-steps/s (sub-env transitions per second) of the batched env with autoreset."""
    env = KinPandaReachVectorEnv(num_envs=num_envs)
    env.reset(seed=0)
    iterations = max(10, min(20_000, env_steps // num_envs))
    actions = np.random.default_rng(0).uniform(-1, 1, (16, num_envs, 7)).astype(np.float32)

    def run() -> int:
        for i in range(iterations):
            env.step(actions[i % 16])
        return iterations * num_envs

    return _median_rate(run, repeats)


def pinocchio_fk_rate(calls: int, repeats: int) -> float:
    """Raw Pinocchio calls/s: forwardKinematics + updateFramePlacement of the tool frame."""
    robot = load_panda()
    model, data = robot.model, robot.model.createData()
    qs = np.random.default_rng(0).uniform(robot.lower, robot.upper, (calls, 7))

    def run() -> int:
        for q in qs:
            pin.forwardKinematics(model, data, q)
            pin.updateFramePlacement(model, data, robot.ee_frame_id)
        return calls

    return _median_rate(run, repeats)


def panda_gym_env() -> gym.Env | None:
    """panda-gym's ``PandaReachJointsDense-v3`` (PyBullet, DIRECT mode), or None if absent."""
    try:
        import panda_gym  # noqa: F401
    except ImportError:
        return None
    return gym.make("PandaReachJointsDense-v3")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(  # kin_panda imports nothing of algos: its own parser
        prog="python -m kin_panda.bench",
        description=(__doc__ or "").split("\n\n")[0].replace("``", ""),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    parser.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per figure")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--oracle-targets", type=int, default=10_000,
                        help="targets of the timed success_ceiling")  # fmt: skip
    args = parser.parse_args(argv)
    torch.set_num_threads(args.torch_threads)
    scale = 0.1 if args.quick else 1.0
    steps = int(20_000 * scale)

    print(f"# kin_panda.bench  {time.strftime('%Y-%m-%d')}  {platform.processor() or ''}")
    print(f"python {platform.python_version()}, numpy {np.__version__}, pin {pin.__version__}, "
          f"torch {torch.__version__} ({torch.get_num_threads()} thread(s)), "
          f"median of {args.repeats}")  # fmt: skip
    rows: list[tuple[str, float]] = []
    single = single_env_rate(gym.make(kin_panda.ENV_ID), steps, args.repeats)
    rows.append(("single env, gymnasium.make (steps/s)", single))
    rows.append(("single env, unwrapped (steps/s)", unwrapped_rate(steps, args.repeats)))
    for n in BATCH_SIZES:
        rate = batched_rate(n, int(2_000_000 * scale), args.repeats)
        rows.append((f"batched env, N={n} (env-steps/s)", rate))
    rows.append(("raw Pinocchio FK (calls/s)", pinocchio_fk_rate(steps, args.repeats)))
    peer = panda_gym_env()
    peer_rate = None
    if peer is not None:
        peer_rate = single_env_rate(peer, max(200, steps // 20), args.repeats)
        rows.append(("panda-gym PandaReachJointsDense-v3 (steps/s)", peer_rate))
    for name, rate in rows:
        print(f"{name:<48} {rate:>14,.0f}")
    if peer_rate is not None:
        print(f"{'ratio: single env (make) / panda-gym':<48} {single / peer_rate:>14,.1f}x")
        batched_16k = rows[2 + len(BATCH_SIZES) - 1][1]
        print(f"{'ratio: batched N=16384 / panda-gym':<48} {batched_16k / peer_rate:>14,.0f}x")
    else:
        print("panda-gym is not installed (pip install -e '.[bench]'): no ratios")
    n_targets = max(100, int(args.oracle_targets * scale))
    start = time.perf_counter()
    ceiling = success_ceiling(n_targets, max_steps=5, seed=0)
    elapsed = time.perf_counter() - start
    print(f"success_ceiling({n_targets:_}, max_steps=5, seed=0) = {ceiling:.4f} in {elapsed:.1f} s")


if __name__ == "__main__":
    main()
