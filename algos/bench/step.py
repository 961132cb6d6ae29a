"""SAC's gradient step by batch size: ours, SB3's and SBX's, and where ours spends its time.

``python -m algos.bench --algo sac`` prints this table: for each batch size, one gradient step of
the ``batched-64`` preset (its networks and 4 gradient steps per update call, as the preset runs
them) in ours, SB3 and SBX, on their own buffers after the same warm-up, interleaved in one
process; then ours split into its matrix products (``torch.profiler``) and the rest, the step's
fp32 FLOPs (:func:`sac_step_flops`) and the rate its products reach, against one ``torch.mm`` of
the step's main shape, the most these products could run at on this CPU. Where the CPU has bf16
units (AVX512-BF16, AMX), ours in bf16 (``compute_dtype="bfloat16"``) too; and ours on
``engine="numpy"`` (the gradients written out, products through NumPy's BLAS), with one
``np.matmul``'s rate beside ``torch.mm``'s: the BLAS that engine multiplies with.
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from collections.abc import Callable, Sequence
from itertools import pairwise
from typing import Any

import numpy as np
import torch

import kin_panda
from algos.core.provenance import native_bf16
from algos.core.threads import held_threads
from algos.sac.agent import SAC
from algos.sac.config import SACConfig, sac_config

BATCHES = (256, 512, 1024, 2048)
STEPS_PER_CALL = 4
"""Gradient steps per timed update call: ``batched-64``'s ``gradient_steps``."""


def sac_step_flops(config: SACConfig, obs_dim: int = 13, action_dim: int = 7) -> float:
    """The fp32 FLOPs of the matrix products of one SAC gradient step (2 per multiply-add).

    Per transition of the batch: the actor forward on s (with its backward: weight gradients,
    and input gradients below the first layer) and on s' (no gradient); the twin target
    critics on (s', a'); the twin critics on (s, a) with their backward (weight gradients and
    input gradients below the first layer); the twin critics on (s, a~pi) with input gradients
    only (the critics are constants there) down to the action. Without gSDE.
    """
    actor = [obs_dim, *config.net_arch, 2 * action_dim]
    critic = [obs_dim + action_dim, *config.net_arch, 1]
    a = sum(i * o for i, o in pairwise(actor))
    c = 2 * sum(i * o for i, o in pairwise(critic))  # both critics
    c_below_first = c - 2 * critic[0] * critic[1]
    a_below_first = a - actor[0] * actor[1]
    macs = (
        (a + a + a_below_first)  # actor on s: forward, weight grads, input grads
        + a  # actor on s'
        + c  # target critics
        + (c + c + c_below_first)  # critics on (s, a): forward and backward
        + (c + c)  # critics on (s, a~pi): forward, input grads (the first layer's included)
    )
    return 2.0 * macs * config.batch_size


def _median_ms(run: Callable[[], None], repeats: int, calls: int) -> float:
    """Median over ``repeats`` of the ms per gradient step of ``calls`` calls of ``run``."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            run()
        times.append((time.perf_counter() - start) / calls / STEPS_PER_CALL * 1e3)
    return statistics.median(times)


def _product_gflops(multiply: Callable[[], Any], batch: int, width: int, repeats: int) -> float:
    """GFLOP/s of ``multiply()``, a (batch, width) by (width, width) product, median of
    ``repeats``."""
    calls = max(20, 20_000 // batch)
    multiply()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            multiply()
        times.append((time.perf_counter() - start) / calls)
    return 2.0 * batch * width * width / statistics.median(times) / 1e9


def mm_gflops(batch: int, width: int = 256, repeats: int = 5) -> float:
    """GFLOP/s of one fp32 ``torch.mm`` of (batch, width) by (width, width) here."""
    x, w = torch.randn(batch, width), torch.randn(width, width)
    return _product_gflops(lambda: torch.mm(x, w), batch, width, repeats)


def np_matmul_gflops(batch: int, width: int = 256, repeats: int = 5) -> float:
    """GFLOP/s of the same product in float32 ``np.matmul``, NumPy's BLAS held to torch's
    threads (as an agent holds it)."""
    x, w = (t.numpy() for t in (torch.randn(batch, width), torch.randn(width, width)))
    with held_threads(torch.get_num_threads()):
        return _product_gflops(lambda: np.matmul(x, w), batch, width, repeats)


def step_by_batch(
    repeats: int,
    batches: Sequence[int] = BATCHES,
    with_sb3: bool = True,
    with_sbx: bool = False,
    warmup: int = 8,
    with_bf16: bool | None = None,
) -> list[dict[str, Any]]:
    """One row per batch size: ms per gradient step of ours, ours on ``engine="numpy"``, ours in
    bf16 (``with_bf16``; None: where this CPU has bf16 units), SB3's and SBX's (None where not
    run), our fp32 products' ms, FLOPs, their GFLOP/s, one ``torch.mm``'s and one
    ``np.matmul``'s."""
    if with_bf16 is None:
        with_bf16 = bool(native_bf16())
    from algos.bench.sac import matmul_ms, peer_step
    from algos.sac.sb3 import sb3_sac, sbx_sac

    rows = []
    for batch in batches:
        config = sac_config("batched-64", seed=0, batch_size=batch)
        steps = config.learning_starts + warmup * config.n_envs
        agents = {"ours": SAC(config, env=kin_panda.ENV_ID)}
        agents["ours_numpy"] = SAC(dataclasses.replace(config, engine="numpy"), kin_panda.ENV_ID)
        if with_bf16:
            bf16 = dataclasses.replace(config, compute_dtype="bfloat16")
            agents["ours_bf16"] = SAC(bf16, env=kin_panda.ENV_ID)
        runs: dict[str, Callable[[], None]] = {}
        for name, agent in agents.items():
            agent.learn(steps)

            def train(agent: SAC = agent) -> None:
                with agent.computing():  # as learn holds it
                    agent._train(STEPS_PER_CALL)

            runs[name] = train
        ours = runs["ours"]
        builders = {"sb3": (with_sb3, sb3_sac), "sbx": (with_sbx, sbx_sac)}
        for name, (wanted, build) in builders.items():
            if wanted:
                peer = build(config)
                peer.learn(steps)
                runs[name] = lambda peer=peer: peer_step(peer, STEPS_PER_CALL)
        for run in runs.values():  # JAX compiles here, outside the timing
            run()
        calls = max(2, 4096 // batch)
        times: dict[str, list[float]] = {name: [] for name in runs}
        for _ in range(repeats):  # interleaved: the machine's noise falls on all of them
            for name, run in runs.items():
                times[name].append(_median_ms(run, 1, calls))
        flops = sac_step_flops(config)
        products = matmul_ms(ours, calls) / STEPS_PER_CALL
        rows.append(
            {
                "batch": batch,
                **{
                    name: statistics.median(times[name]) if name in times else None
                    for name in ("ours", "ours_numpy", "ours_bf16", "sb3", "sbx")
                },
                "products_ms": products,
                "gflop": flops / 1e9,
                "products_gflops": flops / products / 1e6,
                "mm_gflops": mm_gflops(batch),
                "np_matmul_gflops": np_matmul_gflops(batch),
            }
        )
    return rows


def step_table(rows: Sequence[dict[str, Any]]) -> str:
    """The Markdown of :func:`step_by_batch`'s rows."""

    def ms(value: float | None) -> str:
        return "-" if value is None else f"{value:.2f}"

    lines = [
        "| batch | ours (ms) | ours numpy (ms) | ours bf16 (ms) | SB3 (ms) | SBX (ms) | SBX / "
        "ours | SBX / ours numpy | SBX / ours bf16 | ours' products (ms) | rest (ms) | GFLOP a "
        "step | products' GFLOP/s | one torch.mm's GFLOP/s | one np.matmul's GFLOP/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def over(peer: float | None, us: float | None) -> str:
        return "-" if peer is None or us is None else f"{peer / us:.2f}x"

    for row in rows:
        lines.append(
            f"| {row['batch']} | {ms(row['ours'])} | {ms(row['ours_numpy'])} | "
            f"{ms(row['ours_bf16'])} | {ms(row['sb3'])} | {ms(row['sbx'])} | "
            f"{over(row['sbx'], row['ours'])} | {over(row['sbx'], row['ours_numpy'])} | "
            f"{over(row['sbx'], row['ours_bf16'])} | "
            f"{row['products_ms']:.2f} | {row['ours'] - row['products_ms']:.2f} | "
            f"{row['gflop']:.2f} | {row['products_gflops']:.0f} | {row['mm_gflops']:.0f} | "
            f"{row['np_matmul_gflops']:.0f} |"
        )
    return "\n".join(lines)
