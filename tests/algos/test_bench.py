"""The benchmark command runs and prints every table it documents (timings are not tested)."""

from __future__ import annotations

import re

import pytest

from algos.bench import cli as bench
from algos.bench import sac as bench_sac
from algos.bench import threshold as bench_threshold
from algos.core.provenance import native_bf16
from algos.peers.sb3 import sbx_available
from algos.sac import sac_config, sbx_sac


def table(text: str, header: str) -> dict[str, str]:
    """The rows of the first Markdown table from ``header`` on: first cell -> second cell."""
    lines = text[text.index(header) :].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    rows = {}
    for line in lines[start + 1 :]:  # the table's own head is skipped
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        if not set(cells[0]) <= {"-"}:
            rows[cells[0]] = cells[1]
    return rows


@pytest.mark.slow
def test_quick_bench_prints_every_table(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("stable_baselines3")
    bench.main(["--quick"])
    out = capsys.readouterr().out

    ppo = table(out, "# PPO training throughput")
    ours = {"ours, sb3 preset, n_envs=1", "ours, batched-8 preset, n_envs=8",
            "ours, batched-64 preset, n_envs=64"}  # fmt: skip
    assert set(ppo) == {*ours, *(f"{row}, engine=numpy" for row in ours),
                        "SB3, the same hyperparameters"}  # fmt: skip
    sac = table(out, "# SAC training throughput")
    peers = {"SB3, the same hyperparameters", bench_sac.SB3_FLUSHED_ROW}
    if sbx_available():  # the dev extra installs it: CI times SBX too
        peers.add(bench_sac.SBX_ROW)
        assert re.search(r"ours over SBX: [0-9.]+x", out)
    assert set(sac) == {"ours, sb3 preset, n_envs=1", bench_sac.stacked_row(3), *peers}
    assert re.search(r"3 seeds stacked train [0-9,]+ env steps/s in all: [0-9.]+x one seed", out)
    for rate in [*ppo.values(), *sac.values()]:
        assert float(rate.replace(",", "")) > 0

    assert re.search(r"bf16 matrix units on this CPU: avx512_bf16 (yes|no), amx_bf16 (yes|no)", out)
    products = table(out, "| matrix product")
    assert all(float(ms) > 0 for ms in products.values())
    assert (
        len(products) == 2 + sbx_available()
        and (bench_sac.JAX_PRODUCT_ROW in products) == sbx_available()
    )

    step = table(out, "| SAC gradient step")
    whole = float(step["one gradient step (temperature, critics, actor, targets)"])
    matmul = float(step["its matrix products alone (time in mm/bmm kernels, torch.profiler)"])
    # Both are timed, in separate windows (the kernels under torch.profiler, whose overhead
    # varies): how they compare is the benchmark's figure, not a test's. Under the suite's
    # load the profiled kernels came out at 1.04x and 1.8x the whole step.
    assert matmul > 0 and whole > 0
    assert float(step["the same passes under bf16 autocast"]) > 0
    assert float(step[bench_sac.ADAM_ROW]) > 0
    assert float(step["torch.optim.Adam over the same parameters as SB3 lays them out"]) > 0
    assert float(step[bench_sac.STACKED_MATMUL_ROW]) > 0
    assert float(step[bench_sac.STACKED_STEP_ROW]) > 0
    assert float(step[bench_sac.SB3_STEP_ROW]) > 0
    if sbx_available():
        assert float(step[bench_sac.SBX_STEP_ROW]) > 0
    by_batch = table(out, "# SAC gradient step by batch size")
    assert list(by_batch) == ["256"] and float(by_batch["256"]) > 0  # --quick: batch 256 only
    bound = re.search(r"at most ([0-9.]+)x over SB3 at fp32", out)
    assert bound is not None and float(bound.group(1)) > 0

    assert re.search(r"ours over SB3 in the same floating-point mode: [0-9.]+x", out)
    subnormal = table(out, "| paper-best SAC after 20 env steps")
    share = float(subnormal["critics' Adam moments that are subnormal (%)"])
    assert 0 <= share <= 100 and float(subnormal["speed-up from flushing (x)"]) > 0
    assert float(subnormal["ours over SB3 from this state (x)"]) > 0

    memory = table(out, "| replay buffer at buffer_size=1,000,000")
    assert float(memory["ours"]) == pytest.approx(1_000_000 * 35 * 4 / 1e6, rel=0.01)
    assert "naive loop" in out


@pytest.mark.slow
def test_the_threshold_race_prints_both_tables_and_gives_the_cpus_back(capsys) -> None:
    """``--algo threshold --quick``: SAC (ours, SB3, SBX where installed) and PPO (ours, SB3's
    defaults) raced, the CPU's flags printed; the process is pinned while it runs, not after."""
    pytest.importorskip("stable_baselines3")
    import os

    before = os.sched_getaffinity(0)
    bench.main(["--algo", "threshold", "--quick"])
    assert os.sched_getaffinity(0) == before
    out = capsys.readouterr().out
    assert re.search(r"CPU: .*; flags: .*avx.*; absent: ", out)
    assert "pinned to CPU" in out
    sac = table(out, "SAC, seeds [0]")
    names = {"ours, batched-64", "ours, batched-64, engine=numpy", "SB3, batched-64"} | (
        {"SBX, batched-64"} if sbx_available() else set()
    )
    if native_bf16():  # the opt-in bf16 products race where the CPU has the units
        names.add("ours, batched-64, compute_dtype=bfloat16")
    assert set(sac) == names
    ppo = table(out, "PPO, seeds [0]")
    assert set(ppo) == {"ours, batched-64", "SB3, its defaults (sb3)"}
    assert all(cell == "0/1" for cell in [*sac.values(), *ppo.values()])  # 512 steps: too few


def test_subnormal_timing_from_a_checkpoint(tmp_path) -> None:
    from algos.sac import SAC, SACConfig

    agent = SAC(
        SACConfig(learning_starts=20, batch_size=8, net_arch=(8,), seed=0), "KinPandaReach-v0"
    )
    agent.learn(40)
    agent.save(tmp_path / "with.pt", include_buffer=True)
    agent.save(tmp_path / "without.pt")
    rows = dict(bench_sac.subnormal_costs(1, 0, tmp_path / "with.pt", steps=2))
    assert rows["speed-up from flushing (x)"] > 0 and rows[bench_sac.SB3_SAME_STATE_ROW] > 0
    with pytest.raises(ValueError, match="no replay buffer"):
        bench_sac.subnormal_costs(1, 0, tmp_path / "without.pt", steps=2)


def test_sbx_peer_refuses_what_sbx_cannot_do() -> None:
    """SBX's SAC has no gSDE and updates its targets every step: such configs are refused."""
    with pytest.raises(ValueError, match="gSDE"):
        sbx_sac(sac_config("paper-best"))
    with pytest.raises(ValueError, match="target_update_interval=40"):
        sbx_sac(sac_config("paper-best", use_sde=False))


@pytest.mark.slow
def test_sbx_peer_gets_our_hyperparameters() -> None:
    pytest.importorskip("sbx")
    config = sac_config("sb3", seed=0, batch_size=64, gamma=0.9, net_arch=(32, 16))
    model = sbx_sac(config)
    assert (model.batch_size, model.gamma, model.tau) == (64, 0.9, config.tau)
    assert (model.buffer_size, model.learning_starts) == (config.buffer_size, 100)
    assert model.ent_coef_init == "auto" and model.policy.net_arch_qf == [32, 16]
    assert model.seed == 0 and model.gradient_steps == config.gradient_steps


def test_the_flops_of_a_sac_step_count_every_product() -> None:
    """At the batched presets' 256-256 networks, batch 256: 577 MFLOP (counted by hand from the
    layer shapes in algos.bench.step's docstring); linear in the batch."""
    from algos.bench.step import sac_step_flops

    config = sac_config("batched-64")
    actor = 13 * 256 + 256 * 256 + 256 * 14
    critics = 2 * (20 * 256 + 256 * 256 + 256)
    macs = 4 * actor - 13 * 256 + 6 * critics - 2 * 20 * 256
    assert sac_step_flops(config) == 2 * macs * 256 == pytest.approx(577.11e6, rel=1e-6)
    assert sac_step_flops(sac_config("batched-64", batch_size=512)) == 2 * sac_step_flops(config)


@pytest.mark.parametrize("units", [False, True])
def test_the_sac_race_adds_our_opt_in_modes_bf16_where_the_cpu_has_bf16_units(units, monkeypatch):
    monkeypatch.setattr(bench_threshold, "native_bf16", lambda: units)
    names = [c.name for c in bench_threshold.sac_contenders("batched-64", True, False)]
    assert names == ["ours, batched-64", "ours, batched-64, engine=numpy"] + (
        ["ours, batched-64, compute_dtype=bfloat16"] if units else []
    ) + ["SB3, batched-64"]  # fmt: skip
    contenders = bench_threshold.sac_contenders("batched-64", False, False)
    assert contenders[1].build(0).config.engine == "numpy"
    if units:
        assert contenders[2].build(0).config.compute_dtype == "bfloat16"


def test_sac_variants_race_ours_alone_on_overrides_of_the_preset() -> None:
    parse = bench_threshold.parse_variant
    variants = [parse("n_envs=16,gradient_steps=1"), parse("tau=0.05")]
    assert variants[0] == {"n_envs": 16, "gradient_steps": 1}
    contenders = bench_threshold.sac_contenders("batched-64", True, True, variants)
    assert [c.name for c in contenders] == [
        "ours, batched-64",
        "ours, batched-64, n_envs=16, gradient_steps=1",
        "ours, batched-64, tau=0.05",
    ]
    assert contenders[1].build(3).config.n_envs == 16 and contenders[1].build(3).config.seed == 3
    with pytest.raises(ValueError, match=r"tau=5\.0: must be in"):
        bench_threshold.parse_variant("tau=5")
    with pytest.raises(ValueError, match="expected field=value"):
        bench_threshold.parse_variant("n_envs")
    ppo = bench_threshold.ppo_contenders("batched-64", True, [parse("n_epochs=5", "ppo")])
    assert [c.name for c in ppo] == ["ours, batched-64", "ours, batched-64, n_epochs=5"]
    assert ppo[1].build(0).config.n_epochs == 5
    with pytest.raises(ValueError, match="batch_size"):  # checked on the preset's rollout
        bench_threshold.parse_variant("batch_size=4096", "ppo", "batched-8")
