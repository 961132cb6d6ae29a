"""Our agents against Stable-Baselines3's, trained with identical hyperparameters in one run.

    python -m algos.bench                 # PPO and SAC: ours vs SB3, then our PPO batched
    python -m algos.bench --algo sac      # one of them (ppo, sac, eval: the paper's test)
    python -m algos.bench --quick         # a smoke run
    python -m algos.bench --algo threshold  # time to 88% (SAC) and 90% (PPO): the figure users feel
    python -m algos.bench --algo sac-step   # SAC's gradient step at batch 256-2048, SB3, SBX

Speed: env steps per second of ``learn`` (PPO: whole rollouts, the same number for both
libraries; SAC: after ``learning_starts``, one gradient step per env step at SB3's defaults, so
env steps/s is also gradient steps/s), the median of ``--repeats`` runs, the runs of ours and
SB3's interleaved so that machine noise falls on both; ratios are taken between medians of the
same run. Each process uses one torch
thread (``--torch-threads``), which is fastest for these small networks on CPU.

The SAC table has a second peer where SBX is installed (``sbx-rl``, SB3's JAX port: ``pip
install -e '.[sbx]'``), timed in the same loop after its JIT compilation in the warm-up; with
one torch thread, XLA gets one too (``XLA_FLAGS``, unless already set).

Our agents train with subnormal floats flushed to zero (``algos.core.agent.denormals_as_zero``);
SB3 does not, so the SAC table also times SB3 in our mode, and a paper-best SAC's gradient step
with and without flushing (``--subnormal-steps`` of training first, or
``--subnormal-checkpoint`` a checkpoint such as ``algos.train``'s ``step_20000.pt``).

``--algo threshold`` races ours, SB3's and SBX's SAC on one batched preset to 88% success on
10,000 test targets, and our PPO's ``batched-64`` against SB3's defaults to 90%: training seconds
(evaluation excluded) and env steps, medians over seeds 0-2, interleaved (``algos.bench.race``).

With one torch thread the process is pinned to one CPU (``os.sched_setaffinity``): XLA keeps a
second thread busy whatever ``XLA_FLAGS`` say, and on a 2-core machine SBX's "one thread" figures
were otherwise two cores'. Each table is headed by the CPU's model and vector flags (``lscpu``),
because machines of this project's kind differ there (AVX-512, AVX512-BF16, AMX).

Learning curves and success over seeds are ``python -m algos.train`` (checkpoints, the paper's
test, bootstrap intervals).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch

import kin_panda
from algos.bench.sac import (
    MATMUL_ROW,
    SB3_FLUSHED_ROW,
    SBX_ROW,
    buffer_memory,
    product_costs,
    sac_speed_table,
    sac_step_costs,
    stacked_row,
    subnormal_costs,
)
from algos.bench.step import BATCHES, STEPS_PER_CALL, step_by_batch, step_table
from algos.bench.threshold import parse_variant, threshold_tables
from algos.core.provenance import BF16_FLAGS, VECTOR_FLAGS, cpu_info
from algos.evaluate import N_TARGETS, evaluate, evaluation_targets
from algos.parsing import command_parser, parse_int_list
from algos.peers.sb3 import sb3_available, sbx_available
from algos.ppo.agent import PPO
from algos.ppo.config import PRESETS as PRESETS_PPO
from algos.ppo.config import ppo_config
from algos.ppo.sb3 import sb3_ppo
from algos.sac.config import PRESETS as PRESETS_SAC
from kin_panda import EVAL_MAX_EPISODE_STEPS

SBX_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def cpu_matrix_units() -> str:
    """Whether this CPU multiplies bf16 in hardware (AVX512-BF16, AMX), from /proc/cpuinfo:
    without either, torch emulates bf16 products and they are slower than fp32."""
    info = cpu_info()
    if info is None:
        return "unknown (no /proc/cpuinfo)"
    return ", ".join(f"{flag} {'yes' if flag in info[1] else 'no'}" for flag in BF16_FLAGS)


def cpu_flags_line() -> str:
    """``CPU: <model>; flags: avx avx2 ...; absent: ...``, printed with every speed figure:
    figures compare only within one such line."""
    info = cpu_info()
    if info is None:
        return f"CPU: {platform.processor() or platform.machine()} (no /proc/cpuinfo)"
    model, flags = info
    has = [f for f in VECTOR_FLAGS if f in flags]
    lacks = [f for f in VECTOR_FLAGS if f not in flags]
    return f"CPU: {model}; flags: {' '.join(has) or '-'}; absent: {' '.join(lacks) or '-'}"


def pin_to_one_cpu() -> int | None:
    """Pin this process to the first CPU it may run on (Linux); the CPU, or None if it cannot.
    :func:`main` gives the process its CPUs back when it returns."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return cpu


def eval_speed_table(repeats: int, naive_targets: int) -> list[tuple[str, float]]:
    """(row, seconds): the paper's test (100,000 targets, 5 steps) for a 64-64 PPO policy,
    batched, against the protocol run naively (one env, one target at a time), measured on
    ``naive_targets`` targets and scaled to 100,000."""
    agent = PPO(ppo_config("sb3", seed=0))
    goals = evaluation_targets(N_TARGETS)
    batched = []
    for _ in range(repeats):
        start = time.perf_counter()
        evaluate(agent, goals=goals)
        batched.append(time.perf_counter() - start)
    env = gym.make(kin_panda.ENV_ID, max_episode_steps=EVAL_MAX_EPISODE_STEPS)
    naive = []
    for _ in range(repeats):
        start = time.perf_counter()
        for goal in goals[:naive_targets]:
            obs, _ = env.reset(options={"goal": goal})
            terminated = truncated = False
            while not (terminated or truncated):
                obs, _, terminated, truncated, _ = env.step(agent.predict(obs))
        naive.append((time.perf_counter() - start) * N_TARGETS / naive_targets)
    return [
        ("batched evaluator, 100,000 targets x 5 steps", statistics.median(batched)),
        (f"naive loop, one target at a time (timed on {naive_targets:,}, scaled)",
         statistics.median(naive)),
    ]  # fmt: skip


def training_rate(make: Callable[[], Any], steps: int) -> float:
    """Env steps/s of ``learn(steps)`` on a fresh model (built outside the timing)."""
    model = make()
    start = time.perf_counter()
    model.learn(steps)
    return steps / (time.perf_counter() - start)


def ppo_speed_table(steps: int, repeats: int, with_sb3: bool) -> list[tuple[str, float]]:
    """(row, median steps/s): the sb3 preset (ours, ours on ``engine="numpy"``, SB3's), then
    ours batched on each engine; every contender once per repeat, interleaved."""
    contenders: dict[str, Callable[[], Any]] = {}
    for preset in ("sb3", "batched-8", "batched-64"):
        config = ppo_config(preset, seed=0)
        where = (
            "sb3 preset, n_envs=1"
            if preset == "sb3"
            else f"{preset} preset, n_envs={config.n_envs}"
        )
        contenders[f"ours, {where}"] = lambda c=config: PPO(c, env=kin_panda.ENV_ID)
        numpy_config = dataclasses.replace(config, engine="numpy")
        contenders[f"ours, {where}, engine=numpy"] = lambda c=numpy_config: PPO(
            c, env=kin_panda.ENV_ID
        )
        if preset == "sb3" and with_sb3:
            contenders["SB3, the same hyperparameters"] = lambda c=config: sb3_ppo(c)
    rates: dict[str, list[float]] = {name: [] for name in contenders}
    for _ in range(repeats):
        for name, make in contenders.items():
            rates[name].append(training_rate(make, steps))
    return [(name, statistics.median(values)) for name, values in rates.items()]


def print_rates(rows: list[tuple[str, float]]) -> None:
    peer = dict(rows).get("SB3, the same hyperparameters")
    print("| run | env steps/s | vs SB3 |\n|---|---|---|")
    for name, rate in rows:
        ratio = f"{rate / peer:.2f}x" if peer else "-"
        print(f"| {name} | {rate:,.0f} | {ratio} |", flush=True)


def main(argv: list[str] | None = None) -> None:
    cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    try:
        _main(argv)
    finally:  # a caller (the tests) keeps its CPUs
        if cpus is not None:
            os.sched_setaffinity(0, cpus)


def _main(argv: list[str] | None) -> None:
    parser = command_parser("python -m algos.bench", __doc__)
    parser.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per figure")
    parser.add_argument("--steps", type=int, default=3 * 2048, help="env steps per timed run")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--no-sb3", action="store_true", help="skip the SB3 rows")
    parser.add_argument("--no-sbx", action="store_true", help="skip the SBX (JAX) SAC row")
    parser.add_argument("--naive-targets", type=int, default=2_000,
                        help="--algo eval: targets the naive loop is timed on")  # fmt: skip
    parser.add_argument(
        "--algo",
        choices=["ppo", "sac", "sac-step", "eval", "threshold", "all"],
        default="all",
        help="which speed tables (all: every one but threshold; sac-step: SAC's gradient step "
        "by batch size alone, also part of sac)",
    )
    parser.add_argument("--seeds", default="0-2", help="--algo threshold: training seeds")
    parser.add_argument(
        "--sac-preset", default="batched-64", help="--algo threshold: the SAC preset raced"
    )
    parser.add_argument(
        "--sac-variants",
        nargs="+",
        default=[],
        metavar="FIELD=VALUE,...",
        help="--algo threshold: race ours on --sac-preset and on each of these overrides of "
        "it (the SAC table alone): the presets' sweep",
    )
    parser.add_argument(
        "--ppo-variants",
        nargs="+",
        default=[],
        metavar="FIELD=VALUE,...",
        help="--algo threshold: race ours on --ppo-preset and on each of these overrides of "
        "it (the PPO table alone)",
    )
    parser.add_argument(
        "--chunk",
        type=int,
        default=2048,
        help="--algo threshold: env steps trained between two evaluations",
    )
    parser.add_argument(
        "--ppo-preset",
        default="batched-64",
        help="--algo threshold: our PPO preset raced against SB3's defaults",
    )
    parser.add_argument("--targets", type=int, default=10_000,
                        help="--algo threshold: test targets scored after each chunk")  # fmt: skip
    parser.add_argument("--sac-steps", type=int, default=500, help="SAC env steps per run")
    parser.add_argument("--subnormal-steps", type=int, default=1_500,
                        help="paper-best SAC steps to train before timing")  # fmt: skip
    parser.add_argument("--subnormal-checkpoint", type=Path, default=None,
                        help="a SAC checkpoint with its buffer to time that from")  # fmt: skip
    args = parser.parse_args(argv)
    if args.quick:
        args.repeats, args.steps, args.sac_steps = 1, 2048, 50
        args.subnormal_steps = 20
        args.naive_targets = 200
    seeds = parse_int_list(args.seeds, "--seeds")
    if args.sac_preset not in PRESETS_SAC:
        parser.error(f"--sac-preset {args.sac_preset!r}: presets are {sorted(PRESETS_SAC)}")
    if args.ppo_preset not in PRESETS_PPO:
        parser.error(f"--ppo-preset {args.ppo_preset!r}: presets are {sorted(PRESETS_PPO)}")
    if args.targets < 1:
        parser.error(f"--targets {args.targets}: must be >= 1")
    if args.chunk < 1:
        parser.error(f"--chunk {args.chunk}: must be >= 1")
    try:
        variants = [parse_variant(text, "sac", args.sac_preset) for text in args.sac_variants]
        ppo_variants = [parse_variant(t, "ppo", args.ppo_preset) for t in args.ppo_variants]
    except ValueError as error:
        parser.error(str(error))
    torch.set_num_threads(args.torch_threads)
    pinned = pin_to_one_cpu() if args.torch_threads == 1 else None
    with_sb3 = not args.no_sb3
    if with_sb3 and not sb3_available():
        print("stable-baselines3 is not installed (pip install -e '.[bench]'): no SB3 rows")
        with_sb3 = False
    with_sbx = with_sb3 and not args.no_sbx and args.algo in ("sac", "sac-step", "threshold", "all")
    if with_sbx:
        if args.torch_threads == 1:  # XLA's counterpart of one torch thread, set before jax loads
            os.environ.setdefault("XLA_FLAGS", SBX_ONE_THREAD)
        with_sbx = sbx_available()
        if not with_sbx:
            print("sbx-rl is not installed (pip install -e '.[sbx]'): no SBX row")
    machine = (
        f"{platform.node()}: {platform.processor() or platform.machine()}, torch "
        f"{torch.__version__} with {torch.get_num_threads()} thread(s)"
        + ("" if pinned is None else f", pinned to CPU {pinned}")
        + f"\n{cpu_flags_line()}"
    )
    if args.algo == "sac-step":
        print(f"# SAC gradient step by batch size (batched-64, {STEPS_PER_CALL} a call)")
        print(f"{machine}; median of {args.repeats}")
        batches = (256,) if args.quick else BATCHES
        print(step_table(step_by_batch(args.repeats, batches, with_sb3, with_sbx)), flush=True)
        return
    if args.algo == "threshold":
        print(f"# Time to threshold on {kin_panda.ENV_ID}: training s (evaluation excluded)")
        print(f"{machine}; success on {args.targets:,} test targets after each chunk")
        if args.quick:
            threshold_tables([0], args.sac_preset, args.ppo_preset, with_sb3, with_sbx,
                             chunk=256, sac_max=512, ppo_max=4096, n_targets=200,
                             variants=variants, ppo_variants=ppo_variants)  # fmt: skip
        else:
            threshold_tables(seeds, args.sac_preset, args.ppo_preset, with_sb3, with_sbx,
                             chunk=args.chunk, n_targets=args.targets,
                             variants=variants, ppo_variants=ppo_variants)  # fmt: skip
        return
    if args.algo in ("ppo", "all"):
        print(f"# PPO training throughput on {kin_panda.ENV_ID}")
        print(f"{machine}; median of {args.repeats} runs of {args.steps:,} env steps")
        print_rates(ppo_speed_table(args.steps, args.repeats, with_sb3))
    if args.algo in ("eval", "all"):
        print(f"\n# The paper's test ({N_TARGETS:,} targets, 5 steps), a 64-64 PPO policy")
        print(f"{machine}; median of {args.repeats} runs")
        rows = eval_speed_table(args.repeats, args.naive_targets)
        print("| run | seconds | vs batched |\n|---|---|---|")
        for name, seconds in rows:
            print(f"| {name} | {seconds:,.2f} | {seconds / rows[0][1]:,.0f}x |", flush=True)
    if args.algo in ("sac", "all"):
        print(f"\n# SAC training throughput on {kin_panda.ENV_ID} (after learning_starts)")
        print(f"{machine}; median of {args.repeats} runs of {args.sac_steps:,} env steps")
        rates = sac_speed_table(args.sac_steps, args.repeats, with_sb3, with_sbx=with_sbx)
        print_rates(rates)
        if with_sbx:
            over_sbx = dict(rates)["ours, sb3 preset, n_envs=1"] / dict(rates)[SBX_ROW]
            print(f"\nours over SBX: {over_sbx:.2f}x (XLA_FLAGS={os.environ.get('XLA_FLAGS')!r})")
        alone, each = dict(rates)["ours, sb3 preset, n_envs=1"], dict(rates)[stacked_row(3)]
        print(f"\n3 seeds stacked train {3 * each:,.0f} env steps/s in all: {3 * each / alone:.2f}x"
              " one seed alone (the speed-up of training 3 seeds, one process)")  # fmt: skip
        if with_sb3:
            same_mode = dict(rates)["ours, sb3 preset, n_envs=1"] / dict(rates)[SB3_FLUSHED_ROW]
            print(f"\nours over SB3 in the same floating-point mode: {same_mode:.2f}x")
        print(f"\nbf16 matrix units on this CPU: {cpu_matrix_units()}")
        print("| matrix product | ms |\n|---|---|")
        for name, ms in product_costs(args.repeats, with_jax=with_sbx):
            print(f"| {name} | {ms:.3f} |", flush=True)
        print("\n| SAC gradient step, batch 256, 256-256 | ms |\n|---|---|")
        costs = dict(sac_step_costs(args.repeats, 5 if args.quick else 50, with_sb3, with_sbx,
                                    warmup=20 if args.quick else 200))  # fmt: skip
        for name, ms in costs.items():
            print(f"| {name} | {ms:.2f} |", flush=True)
        if with_sb3:
            # env steps/s = gradient steps/s here: SB3's time per env step over our matrix
            # products is the most any fp32 implementation of this step could gain on SB3.
            sb3_ms = 1e3 / dict(rates)["SB3, the same hyperparameters"]
            floor = costs[MATMUL_ROW]
            print(f"\nSB3's {sb3_ms:.2f} ms per env step over our {floor:.2f} ms of matrix "
                  f"products: at most {sb3_ms / floor:.2f}x over SB3 at fp32")  # fmt: skip
        print(f"\n# SAC gradient step by batch size (batched-64, {STEPS_PER_CALL} a call)")
        print(cpu_flags_line())
        batches = (256,) if args.quick else BATCHES
        print(step_table(step_by_batch(args.repeats, batches, with_sb3, with_sbx)), flush=True)
        source = args.subnormal_checkpoint or (
            f"paper-best SAC after {args.subnormal_steps:,} env steps of training"
        )
        print(f"\n| {source} | value |\n|---|---|")
        costs = subnormal_costs(args.repeats, args.subnormal_steps, args.subnormal_checkpoint,
                                with_sb3=with_sb3)  # fmt: skip
        for name, value in costs:
            print(f"| {name} | {value:.2f} |", flush=True)
        print("\n| replay buffer at buffer_size=1,000,000 | MB |\n|---|---|")
        for name, megabytes in buffer_memory(with_sb3):
            print(f"| {name} | {megabytes:,.0f} |")
