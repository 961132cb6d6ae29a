"""Exact resume: a run stopped at a checkpoint or resume point and continued gives, bit for bit,
the metrics, weights and evaluations of the run that was never stopped (same machine)."""

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from algos.ppo import PPO
from algos.registry import resolve_config
from algos.runs import read_metrics, training_wall_s
from algos.sac import SAC
from kin_panda.vector import KinPandaReachVectorEnv

ROOT = Path(__file__).resolve().parents[1]
TIMING = {"steps_per_s", "wall_s", "gradient_steps_per_s"}  # what a machine's speed changes
SMALL_SAC = {
    "learning_starts": 64,
    "batch_size": 32,
    "net_arch": [32, 32],
    "buffer_size": 5_000,
    "seed": 3,
}
CASES = {
    # 8 sub-envs x 64 steps a rollout, 50-step time limit: every checkpoint falls mid-episode.
    "ppo batched": ("ppo", "sb3", {"n_steps": 64, "n_envs": 8, "batch_size": 64, "seed": 3}),
    "ppo gsde": ("ppo", "sb3", {"n_steps": 64, "n_envs": 8, "batch_size": 64, "seed": 3,
                                "use_sde": True, "sde_sample_freq": 16}),
    "sac": ("sac", "sb3", SMALL_SAC),
    "sac gsde, 2 gradient steps": ("sac", "paper-best", {**SMALL_SAC, "gradient_steps": 2}),
    "sac 4 envs": ("sac", "sb3", {**SMALL_SAC, "n_envs": 4}),
}  # fmt: skip
CLASSES = {"ppo": PPO, "sac": SAC}


def learn_rows(agent, steps):
    rows = []
    options = {"log_interval": 128} if isinstance(agent, SAC) else {}  # callback points
    agent.learn(steps, callback=lambda a, m: rows.append({k: m[k] for k in m if k not in TIMING}),
                **options)  # fmt: skip
    return rows


def weights(agent):
    modules = [agent.policy] if isinstance(agent, PPO) else [agent.actor, agent.critic]
    return torch.cat([p.detach().flatten() for m in modules for p in m.parameters()])


def same(a, b):
    def equal(x, y):
        return x == y or (math.isnan(x) and math.isnan(y))

    return len(a) == len(b) and all(
        x.keys() == y.keys() and all(equal(x[k], y[k]) for k in x)
        for x, y in zip(a, b, strict=True)
    )


@pytest.mark.parametrize("case", list(CASES))
def test_a_resumed_agent_continues_the_uninterrupted_run_bit_for_bit(case, tmp_path):
    algo, preset, overrides = CASES[case]
    cls, config = CLASSES[algo], resolve_config(algo, preset, overrides)
    first, second = (1024, 1024) if algo == "ppo" else (384, 256)  # at callback points
    whole = cls(config, env="KinPandaReach-v0")
    uninterrupted = learn_rows(whole, first + second)

    stopped = cls(config, env="KinPandaReach-v0")
    before = learn_rows(stopped, first)
    assert (stopped.env.unwrapped.get_state()["elapsed"] % 50 != 0).any()  # mid-episode
    stopped.save(tmp_path / "resume.pt", **stopped.resume_options)
    resumed = cls.load(tmp_path / "resume.pt", env="KinPandaReach-v0")
    assert resumed.run_state_restored
    after = learn_rows(resumed, second)
    assert same(before + after, uninterrupted)
    assert torch.equal(weights(resumed), weights(whole))

    # Without the run's state (as checkpoints were before), the episodes restart and the run
    # takes another path: the test above can fail.
    stopped.save(tmp_path / "weights_only.pt", **{**stopped.resume_options,
                                                  "include_run_state": False})  # fmt: skip
    restarted = cls.load(tmp_path / "weights_only.pt", env="KinPandaReach-v0")
    assert not restarted.run_state_restored
    assert not same(before + learn_rows(restarted, second), uninterrupted)


def test_the_batched_env_state_round_trips_mid_episode():
    env = KinPandaReachVectorEnv(num_envs=5)
    env.reset(seed=7)
    rng = np.random.default_rng(0)
    for _ in range(70):  # past a time limit: some goal streams have moved on
        env.step(rng.uniform(-1, 1, (5, 7)).astype(np.float32))
    copy = KinPandaReachVectorEnv(num_envs=5)
    copy.set_state(env.get_state())
    for _ in range(120):
        action = rng.uniform(-1, 1, (5, 7)).astype(np.float32)
        for x, y in zip(env.step(action)[:4], copy.step(action)[:4], strict=True):
            np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="a state of 5 sub-envs, not 3"):
        KinPandaReachVectorEnv(num_envs=3).set_state(env.get_state())


@pytest.fixture
def batched_config(tmp_path):
    path = tmp_path / "batched.yaml"
    path.write_text("preset: sb3\nn_envs: 4\nn_steps: 128\nbatch_size: 128\nn_epochs: 2\n")
    return str(path)


def train_command(config, out, name):
    return [sys.executable, "-m", "algos.train", "--algo", "ppo", "--config", config,
            "--timesteps", "12288", "--checkpoints", "6144,12288", "--save-every", "1024",
            "--eval-targets", "500", "--out", str(out), "--name", name,
            "--no-tensorboard"]  # fmt: skip


def test_a_run_killed_between_resume_points_resumes_bit_identical(batched_config, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    reference = subprocess.run(train_command(batched_config, tmp_path, "whole"), env=env,
                               capture_output=True, text=True, timeout=600)  # fmt: skip
    assert reference.returncode == 0, reference.stderr

    command = train_command(batched_config, tmp_path, "killed")
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)  # fmt: skip
    run = tmp_path / "killed" / "batched" / "seed_0"
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and process.poll() is None:  # past the second resume point
        rows = read_metrics(run / "metrics.csv")
        if (run / "checkpoints" / "resume.pt").is_file() and rows and rows[-1]["timesteps"] > 2560:
            break
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)  # no handler runs: what a power cut or OOM kill does
    process.wait()
    assert not (run / "result.json").exists(), "the run finished before it could be killed"
    rerun = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr

    whole = tmp_path / "whole" / "batched" / "seed_0"
    (resume,) = json.loads((run / "resumes.json").read_text())
    assert resume["exact"] and resume["from"] % 512 == 0  # from a rollout boundary
    result = json.loads((run / "result.json").read_text())  # the killed sitting's time counts
    assert result["training_wall_s"] > result["wall_s"] > 0
    strip = [
        {k: v for k, v in r.items() if k not in TIMING} for r in read_metrics(run / "metrics.csv")
    ]
    reference_rows = [{k: v for k, v in r.items() if k not in TIMING}
                      for r in read_metrics(whole / "metrics.csv")]  # fmt: skip
    assert strip == reference_rows
    for c in (6144, 12288):
        assert (run / "eval" / f"step_{c}.json").read_text() == (
            whole / "eval" / f"step_{c}.json"
        ).read_text()
        a = PPO.load(run / "checkpoints" / f"step_{c}.pt")
        b = PPO.load(whole / "checkpoints" / f"step_{c}.pt")
        assert torch.equal(weights(a), weights(b))


def test_training_wall_time_sums_the_sittings_a_log_holds(tmp_path):
    """metrics.csv's wall_s restarts at each resume; the rows a kill lost are gone from it."""
    rows = [(1000, 10.0), (2000, 20.0), (3000, 5.0), (4000, 7.0), (5000, 14.0)]
    lines = ["timesteps,ep_rew_mean,wall_s", *(f"{s},-1.0,{w}" for s, w in rows)]
    (tmp_path / "metrics.csv").write_text("\n".join(lines) + "\n")
    assert training_wall_s(tmp_path) == 14.0  # one sitting, no resumes.json
    (tmp_path / "resumes.json").write_text(json.dumps([{"from": 2000}, {"from": 3000}]))
    assert training_wall_s(tmp_path) == 20.0 + 5.0 + 14.0
    assert training_wall_s(tmp_path, this_sitting=16.0) == 20.0 + 5.0 + 16.0
    resumes = [{"from": 2000}, {"from": 3000}, {"from": 5000}]  # killed after the last row
    (tmp_path / "resumes.json").write_text(json.dumps(resumes))
    assert training_wall_s(tmp_path, this_sitting=2.0) == 20.0 + 5.0 + 14.0 + 2.0
    (tmp_path / "metrics.csv").write_text("timesteps,ep_rew_mean\n1000,-1.0\n")  # SB3's log
    assert training_wall_s(tmp_path, this_sitting=3.0) == 3.0
    assert training_wall_s(tmp_path) is None


@pytest.mark.parametrize("stack", [1, 2])
def test_a_run_paused_at_a_checkpoint_goes_on_to_the_uninterrupted_runs_numbers(stack, tmp_path):
    """``stop_at`` (hpo.validate's first stage): paused, not finished, then resumed exactly;
    stacked SAC seeds too."""
    from algos.config import save_config
    from algos.experiment import prepare
    from algos.runs import PAUSED
    from algos.sac import sac_config

    small = tmp_path / "small.json"
    save_config(sac_config("sb3", **{k: v for k, v in SMALL_SAC.items() if k != "seed"}), small)

    def experiment(name: str):
        return prepare(["--algo", "sac", "--config", str(small), "--seeds", "0,1",
                        "--timesteps", "600", "--checkpoints", "300,600", "--eval-targets", "200",
                        "--out", str(tmp_path), "--name", name, "--no-tensorboard",
                        "--stack-seeds", str(stack)])  # fmt: skip

    whole = experiment("whole")
    whole.open()
    _, reference = whole.run()
    paused = experiment("paused")
    paused.open()
    label = paused.jobs[0].label
    results, summary = paused.run(stop_at={label: 300})
    assert {r["status"] for r in results} == {PAUSED}
    assert summary["variants"][label]["paused"] == [0, 1]
    assert paused.complete_runs() == 0  # no result.json: not finished
    assert summary["variants"][label]["success"]["600"]["n"] == 0
    again, _ = paused.run(stop_at={label: 300})  # paused again: nothing trained
    assert [r["timesteps"] for r in again] == [300, 300]
    runs = [tmp_path / "paused" / label / f"seed_{seed}" for seed in (0, 1)]
    for run in runs:  # as a committed folder comes: evaluations kept, checkpoints not
        shutil.rmtree(run / "checkpoints")
    again, summary = paused.run(stop_at={label: 300})  # decided from the record: no training
    assert [r["status"] for r in again] == [PAUSED, PAUSED]
    assert not any((run / "checkpoints").exists() for run in runs)
    assert summary["variants"][label]["success"]["300"]["n"] == 2
    results, summary = paused.run()  # the weights are rebuilt by the same training
    assert {r["status"] for r in results} == {"complete"} and paused.complete_runs() == 2
    same = [json.dumps(s["variants"][label]["success"]) for s in (summary, reference)]
    assert same[0] == same[1]  # as text: an IQM of two seeds is nan, and nan != nan
    for seed in (0, 1):
        ours, theirs = (tmp_path / n / label / f"seed_{seed}" for n in ("paused", "whole"))
        assert (ours / "eval" / "step_600.json").read_text() == (
            theirs / "eval" / "step_600.json"
        ).read_text()
