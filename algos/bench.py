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

Our agents train with subnormal floats flushed to zero (``algos.agent.denormals_as_zero``);
SB3 does not, so the SAC table also times SB3 in our mode, and a paper-best SAC's gradient step
with and without flushing (``--subnormal-steps`` of training first, or
``--subnormal-checkpoint`` a checkpoint such as ``algos.train``'s ``step_20000.pt``).

``--algo threshold`` races ours, SB3's and SBX's SAC on one batched preset to 88% success on
10,000 test targets, and our PPO's ``batched-64`` against SB3's defaults to 90%: training seconds
(evaluation excluded) and env steps, medians over seeds 0-2, interleaved (``algos.threshold``).

With one torch thread the process is pinned to one CPU (``os.sched_setaffinity``): XLA keeps a
second thread busy whatever ``XLA_FLAGS`` say, and on a 2-core machine SBX's "one thread" figures
were otherwise two cores'. Each table is headed by the CPU's model and vector flags (``lscpu``),
because machines of this project's kind differ there (AVX-512, AVX512-BF16, AMX).

Learning curves and success over seeds are ``python -m algos.train`` (checkpoints, the paper's
test, bootstrap intervals).
"""

from __future__ import annotations

import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from torch import nn

import kin_panda
from algos.agent import denormals_as_zero
from algos.bench_step import BATCHES, STEPS_PER_CALL, step_by_batch, step_table
from algos.buffers import ReplayBuffer
from algos.evaluate import N_TARGETS, evaluate, evaluation_targets
from algos.networks import StackedMLP
from algos.optim import Adam, FlatParameters
from algos.parsing import command_parser, parse_int_list, parse_value, split_top_level
from algos.ppo import PPO, ppo_config, sb3_ppo
from algos.ppo import PRESETS as PRESETS_PPO
from algos.provenance import cpu_info
from algos.sac import PRESETS as PRESETS_SAC
from algos.sac import SAC, SACConfig, TwinCritics, copy_sac_into_sb3, sac_config, sb3_sac, sbx_sac
from algos.sb3 import sb3_available, sbx_available
from algos.threshold import Contender, race, summarise, table
from kin_panda import EVAL_MAX_EPISODE_STEPS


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
    """Env steps/s per seed of :class:`algos.stacked.StackedSAC` over ``configs`` (one seed
    each): every seed warmed up alone, then ``learn(steps)`` of the group timed."""
    from algos.stacked import StackedSAC

    agents = [SAC(config, env=kin_panda.ENV_ID) for config in configs]
    for agent in agents:
        agent.learn(warmup)
    group = StackedSAC(agents)
    start = time.perf_counter()
    group.learn(steps)
    return steps / (time.perf_counter() - start)


def stacked_row(n: int) -> str:
    return f"ours, {n} seeds stacked (algos.stacked), per seed"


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
SBX_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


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
    repeats: int, steps: int = 50, with_sb3: bool = False, with_sbx: bool = False
) -> list[tuple[str, float]]:
    """(row, median ms): one full SAC gradient step at SB3's defaults against the matrix
    products and the bare forward and backward passes it contains, those passes under bf16
    autocast (this CPU may have AMX), the twin critics as one stacked module against two, and
    our Adam step over the critics against ``torch.optim.Adam`` as SB3 builds it; then SB3's
    and SBX's own gradient step (``train(1, 256)``; SBX's one compiled update, waited for) on
    their buffers after the same warm-up."""
    agent = SAC(sac_config("sb3", seed=0), env=kin_panda.ENV_ID)
    agent.learn(agent.config.learning_starts + 200)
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

    from algos.stacked import StackedSAC

    members = [SAC(sac_config("sb3", seed=s), env=kin_panda.ENV_ID) for s in range(3)]
    for member in members:
        member.learn(member.config.learning_starts + 200)
    group = StackedSAC(members)

    def stacked_step() -> None:
        group._train(1)

    ours_adam, theirs_adam = adam_steps()
    peers = []
    builders = {SB3_STEP_ROW: (with_sb3, sb3_sac), SBX_STEP_ROW: (with_sbx, sbx_sac)}
    for name, (wanted, build) in builders.items():
        if wanted:
            peer = build(agent.config)
            peer.learn(agent.config.learning_starts + 200)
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


def cpu_matrix_units() -> str:
    """Whether this CPU multiplies bf16 in hardware (AVX512-BF16, AMX), from /proc/cpuinfo:
    without either, torch emulates bf16 products and they are slower than fp32."""
    info = cpu_info()
    if info is None:
        return "unknown (no /proc/cpuinfo)"
    units = {"AVX512-BF16": "avx512_bf16" in info[1], "AMX-BF16": "amx_bf16" in info[1]}
    return ", ".join(f"{name} {'yes' if has else 'no'}" for name, has in units.items())


VECTOR_FLAGS = ("avx", "avx2", "fma", "avx512f", "avx512_vnni", "avx512_bf16", "amx_tile",
                "amx_bf16", "amx_int8")  # fmt: skip
"""The ``lscpu`` flags that decide how fast these products run (and whether bf16 is native)."""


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


SAC_THRESHOLD, PPO_THRESHOLD = 0.88, 0.90
"""Success on 10,000 test targets that ``--algo threshold`` times SAC and PPO to."""


def variant_contender(
    agent_class: type, config_of: Callable[..., Any], preset: str, overrides: dict[str, Any]
) -> Contender:
    """Ours on ``preset`` with field ``overrides``, named by them; warmed up one rollout (PPO)
    or past ``learning_starts`` (SAC: updates run)."""
    config = config_of(preset, **overrides)
    if hasattr(config, "learning_starts"):
        warmup = config.learning_starts + 4 * config.n_envs
    else:
        warmup = config.n_steps * config.n_envs
    name = ", ".join([f"ours, {preset}"] + [f"{k}={v}" for k, v in overrides.items()])
    return Contender(
        name,
        lambda s: agent_class(config_of(preset, **overrides, seed=s), env=kin_panda.ENV_ID),
        warmup_steps=warmup,
    )


def sac_contenders(
    preset: str, with_sb3: bool, with_sbx: bool, variants: Sequence[dict[str, Any]] = ()
) -> list[Contender]:
    """Ours, SB3's and SBX's SAC on the preset ``preset`` (SB3's semantics on a vector env);
    with ``variants`` (field overrides of the preset), ours on the preset and on each instead:
    the sweep the batched presets were picked from."""
    contenders = [variant_contender(SAC, sac_config, preset, dict(v)) for v in [{}, *variants]]
    if variants:
        return contenders
    warmup = contenders[0].warmup_steps
    peers = {"SB3": (with_sb3, sb3_sac), "SBX": (with_sbx, sbx_sac)}
    for name, (wanted, build) in peers.items():
        if wanted:
            contenders.append(
                Contender(
                    f"{name}, {preset}",
                    lambda s, build=build: build(sac_config(preset, seed=s)),
                    True,
                    warmup,
                )
            )
    return contenders


def parse_variant(text: str, algo: str = "sac", preset: str = "sb3") -> dict[str, Any]:
    """``"n_envs=16,gradient_steps=1"`` -> field overrides, checked on top of ``preset``."""
    overrides = {}
    for item in split_top_level(text):
        field, equals, value = item.partition("=")
        if not equals or not field.strip():
            raise ValueError(f"--{algo}-variants {text!r}: expected field=value[,field=value...]")
        overrides[field.strip()] = parse_value(value)
    (sac_config if algo == "sac" else ppo_config)(preset, **overrides)  # a bad one: named now
    return overrides


def ppo_contenders(
    preset: str, with_sb3: bool, variants: Sequence[dict[str, Any]] = ()
) -> list[Contender]:
    """Our PPO on ``preset`` and SB3's PPO on SB3's defaults (its own n_envs=1 rollouts); with
    ``variants`` (field overrides of the preset), ours on the preset and on each instead."""
    contenders = [variant_contender(PPO, ppo_config, preset, dict(v)) for v in [{}, *variants]]
    if with_sb3 and not variants:
        sb3_defaults = ppo_config("sb3")
        contenders.append(
            Contender(
                "SB3, its defaults (sb3)",
                lambda s: sb3_ppo(ppo_config("sb3", seed=s)),
                True,
                sb3_defaults.n_steps * sb3_defaults.n_envs,
            )
        )
    return contenders


def threshold_tables(
    seeds: list[int], sac_preset: str, ppo_preset: str, with_sb3: bool, with_sbx: bool,
    chunk: int = 2048, sac_max: int = 60_000, ppo_max: int = 200_000, n_targets: int = 10_000,
    variants: Sequence[dict[str, Any]] = (), ppo_variants: Sequence[dict[str, Any]] = (),
) -> list[str]:  # fmt: skip
    """The two Markdown tables of ``--algo threshold``: SAC to 88%, PPO to 90% (with SAC
    ``variants`` or ``ppo_variants``, that algorithm's sweep alone)."""

    def progress(result: Any) -> None:
        reached = "not reached" if result.steps is None else f"{result.steps:,} steps"
        print(f"  {result.name}, seed {result.seed}: {reached}, {result.seconds:.1f} s", flush=True)

    out = []
    races = []
    if variants or not ppo_variants:
        races.append(("SAC", sac_contenders(sac_preset, with_sb3, with_sbx, variants),
                      SAC_THRESHOLD, sac_max))  # fmt: skip
    if ppo_variants or not variants:
        races.append(("PPO", ppo_contenders(ppo_preset, with_sb3, ppo_variants), PPO_THRESHOLD,
                      ppo_max))  # fmt: skip
    for title, contenders, threshold, most in races:
        results = race(contenders, seeds, threshold, chunk, most, n_targets, on_result=progress)
        out.append(f"{title}, seeds {seeds}, chunks of {chunk:,} env steps, at most {most:,}\n"
                   + table(summarise(results), threshold, most))  # fmt: skip
        print(out[-1] + "\n", flush=True)
    return out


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


def training_rate(make: Callable[[], Any], steps: int) -> float:
    """Env steps/s of ``learn(steps)`` on a fresh model (built outside the timing)."""
    model = make()
    start = time.perf_counter()
    model.learn(steps)
    return steps / (time.perf_counter() - start)


def ppo_speed_table(steps: int, repeats: int, with_sb3: bool) -> list[tuple[str, float]]:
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
        costs = dict(sac_step_costs(args.repeats, with_sb3=with_sb3, with_sbx=with_sbx))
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


if __name__ == "__main__":
    main()
