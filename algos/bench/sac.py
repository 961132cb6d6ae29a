"""``python -m algos.bench --algo sac``'s measurements: SAC's throughput at SB3's defaults against
SB3's and SBX's, its gradient step taken apart (the matrix products, the passes, Adam, stacked
seeds), the subnormals' cost, one product's time in fp32, bf16 and JAX, and the replay buffer's
memory. :mod:`algos.bench` prints them."""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from torch import nn

import kin_panda
from algos.core.agent import denormals_as_zero
from algos.core.buffers import ReplayBuffer
from algos.core.networks import StackedMLP, TwinCritics
from algos.core.optim import Adam, FlatParameters
from algos.sac.agent import SAC
from algos.sac.config import SACConfig, sac_config
from algos.sac.sb3 import copy_sac_into_sb3, sb3_sac, sbx_sac


def sac_rate(model, warmup: int, steps: int, sb3_model: bool) -> float:
    """Env steps/s of ``learn(steps)`` once ``warmup`` steps (past learning_starts) are done."""
    model.learn(warmup)
    start = time.perf_counter()
    if sb3_model:
        model.learn(steps, reset_num_timesteps=False)
    else:
        model.learn(steps)
    return steps / (time.perf_counter() - start)


def stacked_rate(configs: list[SACConfig], warmup: int, steps: int) -> float:
    """Env steps/s per seed of :class:`algos.sac.stacked.StackedSAC` over ``configs`` (one seed
    each): every seed warmed up alone, then ``learn(steps)`` of the group timed."""
    from algos.sac.stacked import StackedSAC

    agents = [SAC(config, env=kin_panda.ENV_ID) for config in configs]
    for agent in agents:
        agent.learn(warmup)
    group = StackedSAC(agents)
    start = time.perf_counter()
    group.learn(steps)
    return steps / (time.perf_counter() - start)


def stacked_row(n: int) -> str:
    return f"ours, {n} seeds stacked (algos.sac.stacked), per seed"


def sac_speed_table(
    steps: int, repeats: int, with_sb3: bool, stack: int = 3, with_sbx: bool = False
) -> list[tuple[str, float]]:
    """(row, median env steps/s after learning_starts) at SB3's defaults, n_envs=1: ours, ours
    with ``stack`` seeds stacked (per seed), SB3's, and SBX's (JIT-compiled during the warm-up,
    which is not timed)."""
    config = sac_config("sb3", seed=0)
    warmup = config.learning_starts + 50
    ours, stacked, theirs, theirs_flushed, jax_port = [], [], [], [], []
    seeds = [sac_config("sb3", seed=s) for s in range(stack)]
    for _ in range(repeats):
        ours.append(sac_rate(SAC(config, env=kin_panda.ENV_ID), warmup, steps, False))
        if stack > 1:
            stacked.append(stacked_rate(seeds, warmup, steps))
        if with_sb3:
            theirs.append(sac_rate(sb3_sac(config), warmup, steps, True))
            with denormals_as_zero():
                theirs_flushed.append(sac_rate(sb3_sac(config), warmup, steps, True))
        if with_sbx:
            jax_port.append(sac_rate(sbx_sac(config), warmup, steps, True))
    rows = [("ours, sb3 preset, n_envs=1", statistics.median(ours))]
    if stack > 1:
        rows.append((stacked_row(stack), statistics.median(stacked)))
    if with_sb3:
        rows.append(("SB3, the same hyperparameters", statistics.median(theirs)))
        rows.append((SB3_FLUSHED_ROW, statistics.median(theirs_flushed)))
    if with_sbx:
        rows.append((SBX_ROW, statistics.median(jax_port)))
    return rows


SB3_FLUSHED_ROW = "SB3, the same, subnormals flushed as ours (denormals_as_zero)"


SBX_ROW = "SBX (sbx-rl, SB3 on JAX), the same hyperparameters"


def subnormal_costs(
    repeats: int,
    train_steps: int,
    checkpoint: Path | None = None,
    steps: int = 50,
    with_sb3: bool = True,
) -> list[tuple[str, float]]:
    """(row, value): the paper's best SAC (batch 104, 10 gradient steps per env step) trained
    ``train_steps`` env steps past learning_starts with subnormal arithmetic (PyTorch's default),
    or a SAC ``checkpoint`` saved with its replay buffer; then the share of its critics' Adam
    moments that are subnormal and the median ms of a gradient step from that state with and
    without :func:`denormals_as_zero` (two copies, interleaved), and SB3's SAC given the same
    state (``algos.sac.copy_sac_into_sb3``: weights, Adam moments, buffer) in its own
    arithmetic, interleaved with them: the two libraries' steps mid-run, not at the start."""
    if checkpoint is not None:
        agent = SAC.load(checkpoint, env=kin_panda.ENV_ID)
        if agent.buffer.size == 0:
            raise ValueError(f"{checkpoint} holds no replay buffer: nothing to train from")
    else:
        agent = SAC(sac_config("paper-best", seed=0), env=kin_panda.ENV_ID)
        agent.flush_denormals = False
        agent.learn(agent.config.learning_starts + train_steps)
    moments = [agent.critic_optimizer.exp_avg, agent.critic_optimizer.exp_avg_sq]
    tiny = torch.finfo(torch.float32).tiny
    subnormal = sum(int(((m != 0) & (m.abs() < tiny)).sum()) for m in moments)
    share = 100.0 * subnormal / sum(m.numel() for m in moments)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "sac.pt"
        agent.save(path, include_buffer=True)
        copies = {flush: SAC.load(path, env=kin_panda.ENV_ID) for flush in (False, True)}
    sb3_model = None
    if with_sb3:
        from stable_baselines3.common.logger import configure

        sb3_model = sb3_sac(copies[False].config)
        copy_sac_into_sb3(copies[False], sb3_model)
        sb3_model.set_logger(configure(None, []))
    times: dict[bool, list[float]] = {False: [], True: []}
    theirs: list[float] = []
    for _ in range(repeats):
        for flush, copy in copies.items():
            with denormals_as_zero(flush):
                start = time.perf_counter()
                copy._train(steps)
                times[flush].append((time.perf_counter() - start) / steps * 1e3)
        if sb3_model is not None:
            start = time.perf_counter()
            sb3_model.train(gradient_steps=steps, batch_size=sb3_model.batch_size)
            theirs.append((time.perf_counter() - start) / steps * 1e3)
    plain, flushed = statistics.median(times[False]), statistics.median(times[True])
    rows = [
        ("critics' Adam moments that are subnormal (%)", share),
        ("one gradient step, subnormal arithmetic (ms)", plain),
        ("one gradient step, subnormals as zero: ours (ms)", flushed),
        ("speed-up from flushing (x)", plain / flushed),
    ]
    if theirs:
        sb3_ms = statistics.median(theirs)
        rows += [
            (SB3_SAME_STATE_ROW, sb3_ms),
            ("ours over SB3 from this state (x)", sb3_ms / flushed),
        ]
    return rows


SB3_SAME_STATE_ROW = "SB3's gradient step from the same state, its own arithmetic (ms)"


def sac_step_costs(
    repeats: int,
    steps: int = 50,
    with_sb3: bool = False,
    with_sbx: bool = False,
    warmup: int = 200,
) -> list[tuple[str, float]]:
    """(row, median ms): one full SAC gradient step at SB3's defaults against the matrix
    products and the bare forward and backward passes it contains, those passes under bf16
    autocast (this CPU may have AMX), the twin critics as one stacked module against two, and
    our Adam step over the critics against ``torch.optim.Adam`` as SB3 builds it; then SB3's
    and SBX's own gradient step (``train(1, 256)``; SBX's one compiled update, waited for) on
    their buffers after the same warm-up (``warmup`` gradient steps past learning_starts)."""
    agent = SAC(sac_config("sb3", seed=0), env=kin_panda.ENV_ID)
    agent.learn(agent.config.learning_starts + warmup)
    batch = agent.buffer.sample(agent.config.batch_size, agent.generator)
    critic_pair = [TwinCritics(13, 7, SACConfig(net_arch=agent.config.net_arch)) for _ in "ab"]
    for critic in critic_pair:  # two single-member stacks: the unfused layout
        critic.q = StackedMLP(1, 20, agent.config.net_arch, "relu", 1)

    def full() -> None:
        agent._train(1)

    def passes() -> None:
        actions, log_prob = agent.actor.sample(batch.obs, agent.generator)
        with torch.no_grad():
            next_actions, _ = agent.actor.sample(batch.next_obs, agent.generator)
            agent.critic_target(batch.next_obs, next_actions)
        agent.critic(batch.obs, batch.actions).sum().backward()
        (agent.critic(batch.obs, actions, frozen=True).sum() + log_prob.sum()).backward()

    def stacked() -> None:
        agent.critic(batch.obs, batch.actions).sum().backward()

    def separate() -> None:
        for critic in critic_pair:
            critic(batch.obs, batch.actions).sum().backward()

    def median_ms(run: Callable[[], None]) -> float:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            for _ in range(steps):
                run()
            times.append((time.perf_counter() - start) / steps * 1e3)
        return statistics.median(times)

    def bf16_passes() -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            passes()

    def adam_steps() -> tuple[float, float]:
        """Median ms of an Adam step over the twin critics' parameters: ours (one flat buffer,
        the fused kernel) and ``torch.optim.Adam`` over SB3's layout (two separate critics, one
        tensor at a time, its CPU default), on the same gradients, interleaved."""
        tensors = [p for critic in critic_pair for p in critic.parameters()]
        theirs_params = [nn.Parameter(p.detach().clone()) for p in tensors]
        flat = FlatParameters([nn.Parameter(p.detach().clone()) for p in tensors])
        generator = torch.Generator().manual_seed(0)
        for p in theirs_params:
            p.grad = torch.randn(p.shape, generator=generator) * 1e-3
        flat.grad.copy_(torch.cat([p.grad.reshape(-1) for p in theirs_params]))
        lr = agent.config.learning_rate
        optimisers = {"ours": Adam(flat, lr=lr), "theirs": torch.optim.Adam(theirs_params, lr=lr)}
        times: dict[str, list[float]] = {name: [] for name in optimisers}
        for _ in range(repeats):
            for name, optimiser in optimisers.items():
                start = time.perf_counter()
                for _ in range(steps):
                    optimiser.step()
                times[name].append((time.perf_counter() - start) / steps * 1e3)
        return statistics.median(times["ours"]), statistics.median(times["theirs"])

    from algos.sac.stacked import StackedSAC

    members = [SAC(sac_config("sb3", seed=s), env=kin_panda.ENV_ID) for s in range(3)]
    for member in members:
        member.learn(member.config.learning_starts + warmup)
    group = StackedSAC(members)

    def stacked_step() -> None:
        group._train(1)

    ours_adam, theirs_adam = adam_steps()
    peers = []
    builders = {SB3_STEP_ROW: (with_sb3, sb3_sac), SBX_STEP_ROW: (with_sbx, sbx_sac)}
    for name, (wanted, build) in builders.items():
        if wanted:
            peer = build(agent.config)
            peer.learn(agent.config.learning_starts + warmup)
            peers.append((name, median_ms(lambda peer=peer: peer_step(peer))))
    return [
        ("one gradient step (temperature, critics, actor, targets)", median_ms(full)),
        (MATMUL_ROW, matmul_ms(full, steps)),
        ("its forward and backward passes alone", median_ms(passes)),
        ("the same passes under bf16 autocast", median_ms(bf16_passes)),
        ("twin critics forward + backward, one stacked module", median_ms(stacked)),
        ("twin critics forward + backward, two modules", median_ms(separate)),
        (ADAM_ROW, ours_adam),
        ("torch.optim.Adam over the same parameters as SB3 lays them out", theirs_adam),
        (STACKED_STEP_ROW, median_ms(stacked_step)),
        (STACKED_MATMUL_ROW, matmul_ms(stacked_step, steps)),
        *peers,
    ]  # fmt: skip


def peer_step(model: Any, gradient_steps: int = 1) -> None:
    """``gradient_steps`` of an SB3 or SBX SAC model in one ``train`` call, finished (JAX
    dispatches asynchronously)."""
    model.train(gradient_steps=gradient_steps, batch_size=model.batch_size)
    state = getattr(model.policy, "actor_state", None)  # SBX's; SB3's policy has none
    if state is not None:
        import jax

        jax.block_until_ready(state.params)


SB3_STEP_ROW = "SB3's gradient step, the same hyperparameters"


SBX_STEP_ROW = "SBX's gradient step, the same hyperparameters (one compiled update)"


STACKED_STEP_ROW = "3 seeds stacked: one gradient step of all three"


STACKED_MATMUL_ROW = "its matrix products alone (3 seeds stacked)"


ADAM_ROW = "Adam step over the twin critics: ours (fused, one flat buffer)"


def product_costs(
    repeats: int, steps: int = 200, with_jax: bool = False
) -> list[tuple[str, float]]:
    """(row, median ms) of one 256x256x256 matrix product, the unit of SAC's step (sixteen of
    them at SB3's defaults), as the twin critics run it (``baddbmm`` over two members): fp32,
    bf16 weights and activations with no autocast, and (``with_jax``) the same fp32 product
    jitted in JAX, as SBX runs it, interleaved."""
    generator = torch.Generator().manual_seed(0)
    tensors = [torch.randn(shape, generator=generator) for shape in
               ((2, 1, 256), (2, 256, 256), (2, 256, 256))]  # fmt: skip
    modes: dict[str, Callable[[], Any]] = {}
    for name, (bias, x, weight) in {
        "fp32": tensors,
        "bf16": [t.to(torch.bfloat16) for t in tensors],
    }.items():
        modes[name] = lambda bias=bias, x=x, weight=weight: torch.baddbmm(bias, x, weight)
    if with_jax:
        import jax
        import jax.numpy as jnp

        arrays = [jnp.asarray(t.numpy()) for t in tensors]
        product = jax.jit(lambda bias, x, weight: bias + x @ weight)
        modes["jax"] = lambda: product(*arrays).block_until_ready()
    times: dict[str, list[float]] = {name: [] for name in modes}
    for _ in range(repeats):
        for name, run in modes.items():
            run()  # JAX compiles here, outside the timing
            start = time.perf_counter()
            for _ in range(steps):
                run()
            times[name].append((time.perf_counter() - start) / steps / 2 * 1e3)
    rows = [
        ("one 256x256x256 product, fp32", statistics.median(times["fp32"])),
        (
            "the same product in bf16 (bf16 weights and activations)",
            statistics.median(times["bf16"]),
        ),
    ]
    if with_jax:
        rows.append((JAX_PRODUCT_ROW, statistics.median(times["jax"])))
    return rows


JAX_PRODUCT_ROW = "the same fp32 product jitted in JAX (SBX's kernels)"


MATMUL_OPS = frozenset({"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm"})


MATMUL_ROW = "its matrix products alone (time in mm/bmm kernels, torch.profiler)"


def matmul_ms(run: Callable[[], None], steps: int) -> float:
    """Milliseconds per ``run()`` spent inside matrix-product kernels (self CPU time of the
    mm/addmm/bmm/baddbmm ops under ``torch.profiler``): what any implementation of the same
    fp32 arithmetic pays, the floor under everything else (elementwise ops, Adam, Python)."""
    from torch.profiler import ProfilerActivity, profile

    run()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            run()
    micros = sum(e.self_cpu_time_total for e in prof.key_averages() if e.key in MATMUL_OPS)
    return micros / steps / 1e3


def buffer_memory(with_sb3: bool) -> list[tuple[str, float]]:
    """(row, MB) of the replay buffer at SB3's default buffer_size for this task."""
    config = SACConfig()
    rows = [("ours", ReplayBuffer(config.buffer_size, 13, 7).nbytes / 1e6)]
    if with_sb3:
        from stable_baselines3.common.buffers import ReplayBuffer as SB3ReplayBuffer

        env = gym.make(kin_panda.ENV_ID)
        theirs = SB3ReplayBuffer(config.buffer_size, env.observation_space, env.action_space)
        arrays = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
        rows.append(("SB3", sum(getattr(theirs, name).nbytes for name in arrays) / 1e6))
    return rows
