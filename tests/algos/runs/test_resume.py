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
from algos.runs.folder import read_metrics, training_wall_s
from algos.sac import SAC
from kin_panda.vector import KinPandaReachVectorEnv

ROOT = Path(__file__).resolve().parents[3]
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
    "sac bf16": ("sac", "sb3", {**SMALL_SAC, "n_envs": 4, "compute_dtype": "bfloat16"}),
    "sac numpy engine": ("sac", "sb3", {**SMALL_SAC, "n_envs": 4, "engine": "numpy"}),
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
@pytest.mark.slow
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


def thread_env(threads: str | None) -> dict[str, str]:
    """The environment with the thread variables at ``threads`` (None: unset)."""
    names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    env = {k: v for k, v in os.environ.items() if k not in names}
    return {**env, "PYTHONPATH": str(ROOT), **dict.fromkeys(names if threads else (), threads)}


@pytest.mark.slow
def test_a_run_killed_between_resume_points_resumes_bit_identical(batched_config, tmp_path):
    """Killed under one set of thread variables, resumed under none, against a run under
    another (issue 50 item 1): the agent holds its own threads, so all three agree and the
    resume is exact."""
    reference = subprocess.run(train_command(batched_config, tmp_path, "whole"),
                               env=thread_env("2"), capture_output=True, text=True,
                               timeout=600)  # fmt: skip
    assert reference.returncode == 0, reference.stderr

    command = train_command(batched_config, tmp_path, "killed")
    process = subprocess.Popen(command, env=thread_env("1"), stdout=subprocess.DEVNULL,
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
    rerun = subprocess.run(command, env=thread_env(None), capture_output=True, text=True,
                           timeout=600)  # fmt: skip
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
@pytest.mark.slow
def test_a_run_paused_at_a_checkpoint_goes_on_to_the_uninterrupted_runs_numbers(stack, tmp_path):
    """``stop_at`` (hpo.validate's first stage): paused, not finished, then resumed exactly;
    stacked SAC seeds too."""
    from algos.core.config import save_config
    from algos.runs.experiment import prepare
    from algos.runs.job import PAUSED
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


# --- the kill/resume matrix: damaged files, and stacked members killed at every checkpoint ---


class Killed(BaseException):
    """What a kill leaves: the files written so far, nothing else run (a test's SIGKILL)."""


def run_job(tmp_path, name, algo="ppo", seed=0, n_envs=None, **fields):
    from algos.core.config import config_to_dict
    from algos.runs.job import RunJob

    config = {"ppo": {"n_steps": 64, "n_envs": 8, "batch_size": 64},
              "sac": {k: v for k, v in SMALL_SAC.items() if k != "seed"}}[algo]  # fmt: skip
    config = {**config, "seed": seed, **({} if n_envs is None else {"n_envs": n_envs})}
    config = config_to_dict(resolve_config(algo, "sb3", config))
    base = {"algo": algo, "label": "a", "seed": seed, "config": config, "n_targets": 300,
            "eval_seed": 7, "folder": str(tmp_path / name / f"seed_{seed}"),
            "tensorboard": False, "progress_bar": False, "torch_threads": 1}  # fmt: skip
    return RunJob(**{**base, **fields})


def run_files(folder: Path) -> dict[str, object]:
    """What a run's numbers are: its evaluations, metrics (timing aside), checkpoint weights."""
    files: dict[str, object] = {}
    for path in sorted((folder / "eval").glob("*.json")):
        files[path.name] = path.read_text()
    rows = [
        {k: v for k, v in r.items() if k not in TIMING}
        for r in read_metrics(folder / "metrics.csv")
    ]
    files["metrics"] = rows
    for path in sorted((folder / "checkpoints").glob("step_*.pt")):
        files[path.name] = weights(
            CLASSES[json.loads((folder / "config.json").read_text())["algo"]].load(path)
        )
    return files


def assert_same_files(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], torch.Tensor):
            assert torch.equal(a[key], b[key]), key
        else:
            assert a[key] == b[key], key


def kill_when(monkeypatch, method: str, when) -> None:
    """Raise :class:`Killed` in ``OursRun.<method>`` the first time ``when(run, *args)`` holds,
    after the method has run (what it wrote is on disk, as at a kill just after it)."""
    from algos.runs.trainer import OursRun

    original = getattr(OursRun, method)
    fired = []

    def patched(self, *args):
        out = original(self, *args)
        if not fired and when(self, *args):
            fired.append(True)
            raise Killed
        return out

    monkeypatch.setattr(OursRun, method, patched)


DAMAGE = [
    "truncated checkpoint",
    "deleted checkpoint",
    "checkpoint and evaluation deleted",
    "corrupt evaluation",
    "evaluation of another checkpoint",
    "truncated resume point",
]


@pytest.mark.parametrize("damage", DAMAGE)
def test_a_damaged_or_missing_file_never_lets_a_later_agent_write_a_checkpoint(
    damage, tmp_path, monkeypatch, capsys
):
    """Issue 37.1: a checkpoint or evaluation is only ever made from the agent at its step,
    one on record is never overwritten by a later agent, and a damaged file is passed over for
    the run's next valid point with one line naming it. Whatever was damaged, the rerun ends
    with the uninterrupted run's numbers."""
    from algos.runs.folder import checkpoint_path, evaluation_path, resume_path
    from algos.runs.trainer import train_run

    shape = {"timesteps": 3072, "checkpoints": (1024, 3072), "save_every": 512}
    whole = run_job(tmp_path, "whole", **shape)
    train_run(whole)
    job = run_job(tmp_path, "killed", **shape)
    folder = Path(job.folder)
    with monkeypatch.context() as m:  # killed past the first checkpoint and two resume points
        kill_when(m, "record", lambda run, agent, metrics: agent.num_timesteps >= 2048)
        with pytest.raises(Killed):
            train_run(job)
    assert resume_path(folder).is_file() and PPO.load(resume_path(folder)).num_timesteps == 2048
    record = evaluation_path(folder, 1024).read_text()
    if damage == "truncated checkpoint":
        path = checkpoint_path(folder, 1024)
        path.write_bytes(path.read_bytes()[:1000])
    elif damage == "deleted checkpoint":
        checkpoint_path(folder, 1024).unlink()
    elif damage == "checkpoint and evaluation deleted":
        checkpoint_path(folder, 1024).unlink()
        evaluation_path(folder, 1024).unlink()
    elif damage == "corrupt evaluation":
        evaluation_path(folder, 1024).write_text('{"checkpoint": 1024, "succ')
    elif damage == "evaluation of another checkpoint":
        evaluation_path(folder, 1024).write_text(json.dumps({"checkpoint": 3072}))
    elif damage == "truncated resume point":
        resume_path(folder).write_bytes(resume_path(folder).read_bytes()[:500])
    capsys.readouterr()
    result = train_run(job)
    err = capsys.readouterr().err
    assert result["status"] == "complete"
    ours, reference = run_files(folder), run_files(Path(whole.folder))
    if damage in ("deleted checkpoint", "truncated checkpoint"):
        # Resumed from the later resume point: step 1024's file cannot be made again from the
        # agent at its step, so it stays missing, and its evaluation stays as recorded.
        assert evaluation_path(folder, 1024).read_text() == record
        assert not checkpoint_path(folder, 1024).exists()
        reference.pop("step_1024.pt")
        assert json.loads((folder / "resumes.json").read_text())[-1]["from"] == 2048
    assert_same_files(ours, reference)
    messages = {
        "truncated checkpoint": "step_1024.pt: not a readable kin-panda checkpoint",
        "checkpoint and evaluation deleted": "which has neither its file nor its evaluation",
        "corrupt evaluation": "step_1024.json: not readable JSON",
        "evaluation of another checkpoint": "step_1024.json: not an evaluation of this checkpoint",
        "truncated resume point": "resume.pt: not a readable kin-panda checkpoint",
    }
    if damage in messages:
        assert messages[damage] in err
        said = [line for line in err.splitlines() if line.strip() and not line.startswith("a seed")]
        assert len(said) == 1, err
    if damage.startswith("truncated"):
        assert "set aside as" in err and list((folder / "checkpoints").glob("*.damaged"))


STACK_JOB = {"algo": "sac", "timesteps": 3000, "checkpoints": (1000, 2000, 3000),
             "save_every": 1000, "n_envs": 4}  # fmt: skip


@pytest.fixture(scope="module")
def stacked_reference(tmp_path_factory):
    """Seeds 0 and 1 of a small SAC config trained stacked, uninterrupted."""
    from algos.runs.pool import train_stacked

    root = tmp_path_factory.mktemp("stacked")
    train_stacked([run_job(root, "whole", **STACK_JOB, seed=s) for s in (0, 1)])
    return root / "whole"


STACK_KILLS = [(c, when) for c in (1000, 2000, 3000) for when in ("between saves", "evaluating")]


@pytest.mark.parametrize(
    ("checkpoint", "when"), STACK_KILLS, ids=[f"{c}-{w}" for c, w in STACK_KILLS]
)
@pytest.mark.slow
def test_stacked_seeds_killed_at_any_checkpoint_resume_in_step_and_exactly(
    checkpoint, when, stacked_reference, tmp_path, monkeypatch, capsys
):
    """Issue 37.2: stacked members killed at a checkpoint, between two members' saves or
    during the evaluations, go on stacked and in step: every member ends bit for bit as the
    uninterrupted group, its resumes recorded exact and its ``stacked_with`` kept."""
    from algos.runs.pool import train_stacked

    whole = stacked_reference
    jobs = [run_job(tmp_path, "killed", **STACK_JOB, seed=s) for s in (0, 1)]
    with monkeypatch.context() as m:
        if when == "between saves":  # seed 0 saved its checkpoint, seed 1 not yet
            kill_when(
                m, "save_checkpoint", lambda run, agent, c: c == checkpoint and run.job.seed == 0
            )
        else:  # both saved, seed 0's evaluation written, seed 1's not
            kill_when(
                m, "evaluate_saved", lambda run: checkpoint in run.evals and run.job.seed == 0
            )
        with pytest.raises(Killed):
            train_stacked(jobs)
    capsys.readouterr()
    results = train_stacked(jobs)
    err = capsys.readouterr().err
    if when == "between saves" and checkpoint > 1000:
        assert (
            f"seed 0 goes on from {checkpoint - 1000:,} env steps, not from its {checkpoint:,}"
            in err
        )
    for seed in (0, 1):
        killed = tmp_path / "killed" / f"seed_{seed}"
        assert_same_files(run_files(killed), run_files(whole / f"seed_{seed}"))
        result = results[str(killed)]
        assert result["status"] == "complete" and result["stacked_with"] == [0, 1]
        resumes = (
            json.loads((killed / "resumes.json").read_text())
            if (killed / "resumes.json").is_file()
            else []
        )
        assert all(r["exact"] for r in resumes), resumes


@pytest.mark.slow
def test_the_issues_stacked_reproduction_sigkilled_resumes_exactly(tmp_path):
    """Issue 37.2 as reported: ``algos.train --stack-seeds 2`` SIGKILLed just after seed 0's
    step_2000.pt appears; the rerun ends bit for bit as the uninterrupted command."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def command(name):
        return [sys.executable, "-m", "algos.train", "--algo", "sac", "--config", "sb3",
                "--set", "learning_starts=64", "--set", "batch_size=32", "--set",
                "net_arch=[32,32]", "--set", "n_envs=4", "--stack-seeds", "2", "--seeds", "0-1",
                "--timesteps", "3000", "--checkpoints", "1000,2000,3000", "--save-every", "1000",
                "--eval-targets", "2000", "--out", str(tmp_path), "--name", name,
                "--no-tensorboard"]  # fmt: skip

    whole = subprocess.run(command("whole"), env=env, capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr[-2000:]
    process = subprocess.Popen(command("killed"), env=env, stdout=subprocess.DEVNULL,
                               stderr=subprocess.DEVNULL)  # fmt: skip
    (variant,) = [p.name for p in (tmp_path / "whole").iterdir() if p.is_dir()]
    trigger = tmp_path / "killed" / variant / "seed_0" / "checkpoints" / "step_2000.pt"
    deadline = time.monotonic() + 300
    while not trigger.exists() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.005)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert trigger.exists(), "the run ended before it could be killed"
    rerun = subprocess.run(command("killed"), env=env, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    for seed in (0, 1):
        ours = tmp_path / "killed" / variant / f"seed_{seed}"
        assert_same_files(run_files(ours), run_files(tmp_path / "whole" / variant / f"seed_{seed}"))
        result = json.loads((ours / "result.json").read_text())
        assert result["stacked_with"] == [0, 1]
        assert all(r["exact"] for r in result["resumes"]), result["resumes"]
