"""Threads held by the agents (issue 49 item 1): the same seed gives the same floats whatever the
machine's thread variables or core count; a resume under another held count is not exact."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from threadpoolctl import threadpool_info, threadpool_limits

import kin_panda  # noqa: F401
from algos.core.config import save_config
from algos.core.provenance import exact_resume
from algos.core.threads import held_threads, thread_settings
from algos.evaluate import evaluate
from algos.ppo import PPO, ppo_config
from algos.runs.experiment import prepare
from algos.sac import SAC, SACConfig, sac_config

ROOT = Path(__file__).resolve().parents[2]
TINY_SAC = {"learning_starts": 64, "batch_size": 48, "n_envs": 4}


def blas_threads() -> set[int]:
    return {pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"}


def test_held_threads_holds_torch_and_blas_and_restores_them():
    np.ones((2, 2)) @ np.ones((2, 2))  # NumPy's BLAS is loaded
    before = torch.get_num_threads()
    with threadpool_limits(limits=2, user_api="blas"):
        torch.set_num_threads(2)
        try:
            with held_threads(1):
                assert torch.get_num_threads() == 1 and blas_threads() == {1}
                with held_threads(2):  # nests
                    assert torch.get_num_threads() == 2 and blas_threads() == {2}
                assert torch.get_num_threads() == 1 and blas_threads() == {1}
            assert torch.get_num_threads() == 2 and blas_threads() == {2}
        finally:
            torch.set_num_threads(before)
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="threads"):
            held_threads(bad).__enter__()


@pytest.mark.parametrize("engine", ["torch", "numpy"])
def test_learn_and_evaluate_compute_on_the_agents_threads_in_every_engine(engine):
    seen = []
    agent = SAC(SACConfig(**TINY_SAC, engine=engine), env="KinPandaReach-v0")
    before = torch.get_num_threads()
    with threadpool_limits(limits=2, user_api="blas"):
        torch.set_num_threads(2)  # as a machine of two cores leaves them
        try:
            agent.learn(96, callback=lambda a, m: seen.append(
                (torch.get_num_threads(), blas_threads())), log_interval=32)  # fmt: skip
            assert seen and set(s[0] for s in seen) == {1} and all(s[1] == {1} for s in seen)
            agent.threads = 2
            seen.clear()
            agent.learn(32, callback=lambda a, m: seen.append(blas_threads()), log_interval=32)
            assert seen == [{2}]
            assert torch.get_num_threads() == 2 and blas_threads() == {2}  # given back

            def policy(obs):
                seen.append((torch.get_num_threads(), blas_threads()))
                return np.zeros((len(obs), 7), np.float32)

            seen.clear()
            evaluate(policy, n_targets=10)
            assert seen[0] == (1, {1})
        finally:
            torch.set_num_threads(before)


def test_a_checkpoint_keeps_the_agents_threads(tmp_path):
    agent = PPO(ppo_config("sb3", n_steps=64, n_envs=2, batch_size=64), env="KinPandaReach-v0")
    agent.threads = 2
    agent.learn(128)
    agent.save(tmp_path / "a.pt", **agent.resume_options)
    loaded = PPO.load(tmp_path / "a.pt", env="KinPandaReach-v0")
    assert loaded.threads == 2 and loaded.saved_numerics["threads"] == 2
    assert exact_resume(True, loaded.saved_numerics, 2)
    assert not exact_resume(True, loaded.saved_numerics, 1)
    assert not exact_resume(True, None, 2)  # a file from before the record: not exact
    assert not exact_resume(False, loaded.saved_numerics, 2)


SCRIPT = """
import hashlib, json, sys
import torch
from algos.evaluate import evaluate
from algos.ppo import PPO, ppo_config
from algos.sac import SAC, sac_config

torch.set_num_threads(int(sys.argv[1]))  # what a user's process may have
out = {}
for name, agent in (("sac", SAC(sac_config("batched-16", seed=3), env="KinPandaReach-v0")),
                    ("ppo", PPO(ppo_config("batched-8", seed=3), env="KinPandaReach-v0"))):
    agent.learn(int(sys.argv[2]))
    state = agent.actor if name == "sac" else agent.policy
    weights = torch.cat([p.detach().flatten() for p in state.parameters()]).numpy()
    out[name] = [hashlib.sha1(weights.tobytes()).hexdigest(),
                 evaluate(agent, n_targets=2000).success_rate]
print(json.dumps(out))
"""


@pytest.mark.slow
def test_the_same_seed_gives_the_same_floats_under_one_or_two_blas_threads():
    """Issue 49's case (batched-16, seed 3): 11.8% under ``OPENBLAS_NUM_THREADS=1`` and 13.5%
    under 2 before the agents held their threads; PPO's first weights differed too (orthogonal
    init's QR). Each process as a user's would be: its variables and torch's count set."""
    found = []
    for threads in ("1", "2"):
        env = {**os.environ, "OMP_NUM_THREADS": threads, "OPENBLAS_NUM_THREADS": threads,
               "MKL_NUM_THREADS": threads, "PYTHONPATH": str(ROOT)}  # fmt: skip
        done = subprocess.run([sys.executable, "-c", SCRIPT, threads, "1536"], env=env,
                              capture_output=True, text=True, timeout=600, cwd=ROOT)  # fmt: skip
        assert done.returncode == 0, done.stderr[-2000:]
        found.append(json.loads(done.stdout.splitlines()[-1]))
    assert found[0] == found[1]


def test_a_resume_under_another_held_thread_count_is_recorded_not_exact(tmp_path):
    """Issue 50 item 1: the rule is that what decides the numbers (here the held count) is
    unchanged; the environment's thread variables are recorded beside it."""
    small = tmp_path / "small.json"
    save_config(sac_config("sb3", **TINY_SAC), small)

    def experiment(threads: int):
        return prepare(["--algo", "sac", "--config", str(small), "--seeds", "0",
                        "--timesteps", "256", "--checkpoints", "128,256", "--eval-targets", "50",
                        "--out", str(tmp_path), "--name", "run", "--no-tensorboard",
                        "--torch-threads", str(threads), "--quiet"])  # fmt: skip

    first = experiment(1)
    first.open()
    label = first.jobs[0].label
    first.run(stop_at={label: 128})
    run = tmp_path / "run" / label / "seed_0"
    again = experiment(2)
    again.open()  # the thread count is not part of the request
    again.run()
    (resume,) = json.loads((run / "resumes.json").read_text())
    assert resume["exact"] is False and resume["threads"]["threads"] == 2
    assert set(resume["threads"]) == set(thread_settings(2))
    result = json.loads((run / "result.json").read_text())
    assert result["threads"]["threads"] == 2
    assert json.loads((tmp_path / "run" / "experiment.json").read_text())["threads"]["threads"] == 1
