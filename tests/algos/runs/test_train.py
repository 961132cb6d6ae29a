"""The training command: parsing, validation before training, run folders, resume, refusal."""

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

from algos.core.agent import NonFiniteError
from algos.evaluate import evaluate
from algos.parsing import parse_int_list, parse_set
from algos.ppo import PPO
from algos.registry import ALGOS, algorithm
from algos.runs.experiment import build, build_jobs, make_variants, prepare
from algos.runs.folder import read_metrics
from algos.runs.processes import FolderBusy, FolderLock
from algos.runs.spec import ExperimentSpec, parse_spec
from algos.runs.trainer import train_run
from algos.train import main

ROOT = Path(__file__).resolve().parents[3]
TINY = {"preset": "sb3", "n_steps": 256, "batch_size": 64, "n_epochs": 2}
TIMING = {"steps_per_s", "wall_s"}  # the only metrics a machine's speed changes
SB3_PEERS = sorted(algo for algo, entry in ALGOS.items() if entry.sb3_builder is not None)
"""Every algorithm with an SB3 peer: the SB3 contracts run on each, a new one with no edit."""


@pytest.fixture
def tiny_config(tmp_path):
    path = tmp_path / "tiny.yaml"
    path.write_text("\n".join(f"{k}: {v}" for k, v in TINY.items()) + "\n")
    return str(path)


def run_cli(tiny_config, out, *extra):
    args = ["--algo", "ppo", "--config", tiny_config, "--timesteps", "1024",
            "--checkpoints", "512,1024", "--seeds", "0-1", "--eval-targets", "500",
            "--out", str(out), "--name", "exp", *extra]  # fmt: skip
    return main(args)


def test_parsing():
    assert parse_int_list("0-4") == [0, 1, 2, 3, 4]
    assert parse_int_list("20K,50000,100k") == [20_000, 50_000, 100_000]
    assert parse_int_list("0-2,7,1") == [0, 1, 2, 7]
    with pytest.raises(ValueError, match="not an integer"):
        parse_int_list("1.5")
    with pytest.raises(ValueError, match="runs backwards"):
        parse_int_list("4-1")
    assert parse_set("clip_range=0.1,0.2,0.3") == ("clip_range", [0.1, 0.2, 0.3])
    assert parse_set("normalize_advantage=true,false") == ("normalize_advantage", [True, False])
    assert parse_set("net_arch=[64,64],[256, 256]") == ("net_arch", [[64, 64], [256, 256]])
    assert parse_set("target_kl=none,0.01") == ("target_kl", [None, 0.01])
    assert parse_set("learning_rate=1e-3") == ("learning_rate", [0.001])
    with pytest.raises(ValueError, match="expected field=value"):
        parse_set("clip_range")


def test_variants_cross_configs_and_sets():
    variants = make_variants(["sb3", "paper-best"], [("clip_range", [0.1, 0.2]), ("n_epochs", [5])])
    assert [v.label for v in variants] == [
        "sb3,clip_range=0.1,n_epochs=5", "sb3,clip_range=0.2,n_epochs=5",
        "paper-best,clip_range=0.1,n_epochs=5", "paper-best,clip_range=0.2,n_epochs=5",
    ]  # fmt: skip
    assert [v.label for v in make_variants(["sb3"], [])] == ["sb3"]
    with pytest.raises(ValueError, match="field twice"):
        make_variants(["sb3"], [("gamma", [0.9]), ("gamma", [0.99])])


@pytest.mark.parametrize(
    ("sets", "message"),
    [
        ([("no_such_field", [1])], r"unknown PPOConfig field\(s\) \['no_such_field'\]"),
        ([("clip_range", [0.2, -1.0])], "clip_range=-1.0: must be > 0"),
        ([("batch_size", [4096])], "batch_size"),
        ([("seed", [1])], "give seeds with --seeds"),
    ],
)
def test_every_variant_is_validated_before_anything_runs(tmp_path, sets, message):
    with pytest.raises(ValueError, match=message):
        build_jobs("ppo", make_variants(["sb3"], sets), [0], 1000, [1000], 10, 0, tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_cli_bad_input_is_one_clear_line(tmp_path, capsys):
    for args, message in [
        (["--set", "gamma=2"], "gamma=2.0: must be in (0, 1]"),
        (["--config", "nope"], "unknown preset 'nope'"),
        (["--config", str(tmp_path / "missing.json")], "does not exist"),
        (["--checkpoints", "200000"], "each must be in 1..100000"),
        (["--seeds", "a"], "seed 'a' is not an integer"),
        (["--nope"], "unrecognized arguments: --nope"),
        (["--jobs", "0"], "--jobs=0: must be >= 1"),
        (["--save-every", "-1"], "--save-every=-1: must be >= 0"),
        (["--set", "normalize_advantage=yes"], "normalize_advantage='yes': must be true or false"),
        (["--set", "clip_range=abc"], "clip_range='abc': must be a number"),
        (["--set", "net_arch=64,64"], "net_arch=64: must be a list of integers such as [64, 64]"),
        # issue 37.4-6: read and checked before experiment.json or any run is written
        (["--torch-threads", "0"], "--torch-threads=0: must be >= 1"),
        (["--eval-seed", "-1"], "--eval-seed=-1: must be >= 0"),
        (["--timesteps", "inf"], "--timesteps 'inf' is not an integer"),
        (["--seeds", "0-100000000"], "holds 100,000,001 values; at most 100,000"),
        (["--name", "../../x"], "--name '../../x': a name is one folder under --out"),
        (["--name", ""], "--name '': a name is one folder under --out"),
        (["--name", "a/b"], "no '/'"),
        # issue 38.7: another algorithm's config file is named as such, not field by field
        (
            ["--config", str(ROOT / "results" / "hpo-default-sac" / "best_config.json")],
            "is a SAC config (its \"algo\" is 'sac'), not PPO's: give --algo sac",
        ),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            main(["--algo", "ppo", "--out", str(tmp_path / "runs"), *args])
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()  # nothing was created
    assert not (tmp_path / "x").exists()


def test_a_corrupt_result_is_named_set_aside_and_the_run_finished_again(
    tiny_config, tmp_path, capsys
):
    """Issue 37.7: a result.json that cannot be read is one line naming it; the command goes
    on, finishing the run again from its checkpoints, to the same numbers."""
    run_cli(tiny_config, tmp_path)
    run = tmp_path / "exp" / "tiny" / "seed_0"
    before = json.loads((run / "result.json").read_text())
    (run / "result.json").write_text('{"algo": "ppo", "evalu')
    capsys.readouterr()
    assert run_cli(tiny_config, tmp_path) == 0
    err = capsys.readouterr().err
    assert "seed_0/result.json: not readable JSON" in err and "finished again" in err
    after = json.loads((run / "result.json").read_text())
    assert after["evaluations"] == before["evaluations"]
    assert (run / "result.json.damaged").read_text() == '{"algo": "ppo", "evalu'


def test_a_small_first_try_does_not_block_the_real_command(tiny_config, tmp_path, capsys):
    """Issue 38.5: without --name, the same recipe at another budget or on other seeds goes to
    a folder of its own, said in one line; with --name, a clash is still refused."""
    base = ["--algo", "ppo", "--config", tiny_config, "--eval-targets", "100",
            "--out", str(tmp_path)]  # fmt: skip
    assert main([*base, "--timesteps", "512", "--seeds", "0"]) == 0
    capsys.readouterr()
    assert main([*base, "--timesteps", "1024", "--seeds", "0-1"]) == 0
    err = capsys.readouterr().err
    assert "holds a different experiment" in err and "tiny-1024-seeds0-1" in err
    assert (tmp_path / "ppo-tiny-1024-seeds0-1" / "summary.json").is_file()
    assert main([*base, "--timesteps", "1024", "--seeds", "0-1"]) == 0  # resumed there
    with pytest.raises(SystemExit):
        main([*base, "--timesteps", "1024", "--seeds", "0-2", "--name", "ppo-tiny"])
    assert "refusing to mix runs" in capsys.readouterr().err


def test_a_tiny_experiment_end_to_end(tiny_config, tmp_path, capsys):
    assert run_cli(tiny_config, tmp_path) == 0
    root = tmp_path / "exp"
    assert "success on the 5-step test" in capsys.readouterr().out
    experiment = json.loads((root / "experiment.json").read_text())
    assert experiment["request"]["seeds"] == [0, 1]
    assert {"torch", "numpy", "python"} <= set(experiment["versions"])
    assert "algos.train" in experiment["command"]
    for seed in (0, 1):
        run = root / "tiny" / f"seed_{seed}"
        config = json.loads((run / "config.json").read_text())
        assert config["config"]["n_steps"] == 256 and config["config"]["seed"] == seed
        rows = read_metrics(run / "metrics.csv")
        assert [r["timesteps"] for r in rows] == [256.0, 512.0, 768.0, 1024.0]
        assert {"ep_rew_mean", "policy_loss", "value_loss"} <= set(rows[0])
        result = json.loads((run / "result.json").read_text())
        assert result["status"] == "complete"
        assert [e["checkpoint"] for e in result["evaluations"]] == [512, 1024]
        # a checkpoint evaluated after reload gives the recorded numbers
        agent = PPO.load(run / "checkpoints" / "step_1024.pt")
        again = evaluate(agent, n_targets=500)
        recorded = json.loads((run / "eval" / "step_1024.json").read_text())
        assert again.success_rate == recorded["success_rate"]
        assert list(again.steps_histogram) == recorded["steps_histogram"]
        assert (run / "tensorboard").is_dir() == _has_tensorboard()
    summary = json.loads((root / "summary.json").read_text())
    cell = summary["variants"]["tiny"]["success"]["1024"]
    assert cell["n"] == 2 and cell["ci_low"] <= cell["mean"] <= cell["ci_high"]
    assert (root / "curves.png").stat().st_size > 10_000
    assert "tiny" in (root / "table.csv").read_text()


@pytest.mark.slow
def test_quiet_prints_no_progress_from_the_workers(tiny_config, tmp_path, capfd):
    """``--quiet`` (a notebook's page, issue 38): nothing on stderr, from this process or the
    spawned workers, where ``--jobs 2`` prints a progress bar and a line per evaluation."""
    assert run_cli(tiny_config, tmp_path / "loud", "--jobs", "2") == 0
    loud = capfd.readouterr()
    assert "env steps" in loud.err and "runs:" in loud.err
    assert run_cli(tiny_config, tmp_path / "quiet", "--jobs", "2", "--quiet") == 0
    quiet = capfd.readouterr()
    assert quiet.err == ""
    assert "success on the 5-step test" in quiet.out


def test_same_seed_same_numbers(tiny_config, tmp_path):
    run_cli(tiny_config, tmp_path / "a")
    run_cli(tiny_config, tmp_path / "b")
    for seed in (0, 1):
        a, b = (read_metrics(tmp_path / x / "exp" / "tiny" / f"seed_{seed}" / "metrics.csv")
                for x in ("a", "b"))  # fmt: skip
        assert [{k: v for k, v in r.items() if k not in TIMING} for r in a] == [
            {k: v for k, v in r.items() if k not in TIMING} for r in b
        ]
        evals = [json.loads((tmp_path / x / "exp" / "tiny" / f"seed_{seed}" / "eval" /
                             "step_1024.json").read_text()) for x in ("a", "b")]  # fmt: skip
        assert evals[0] == evals[1]


def test_rerun_resumes_and_a_different_request_is_refused(tiny_config, tmp_path, capsys):
    run_cli(tiny_config, tmp_path)
    run = tmp_path / "exp" / "tiny" / "seed_1"
    before = read_metrics(run / "metrics.csv")
    # Undo the second half of seed 1, as a kill after its first checkpoint would leave it,
    # with a metrics row cut short.
    for path in (run / "result.json", run / "checkpoints" / "step_1024.pt",
                 run / "eval" / "step_1024.json"):  # fmt: skip
        path.unlink()
    with (run / "metrics.csv").open("a") as handle:
        handle.write("1280.0,5.0,12")
    untouched = (tmp_path / "exp" / "tiny" / "seed_0" / "result.json").stat().st_mtime_ns
    capsys.readouterr()
    assert run_cli(tiny_config, tmp_path) == 0
    assert "resuming" in capsys.readouterr().out
    result = json.loads((run / "result.json").read_text())
    assert result["resumed_from"] == 512 and result["timesteps"] == 1024
    assert [e["checkpoint"] for e in result["evaluations"]] == [512, 1024]
    after = read_metrics(run / "metrics.csv")
    assert [r["timesteps"] for r in after] == [256.0, 512.0, 768.0, 1024.0]
    assert after[:2] == before[:2]  # rows up to the checkpoint kept as they were
    assert (tmp_path / "exp" / "tiny" / "seed_0" / "result.json").stat().st_mtime_ns == untouched

    experiment = (tmp_path / "exp" / "experiment.json").read_text()
    with pytest.raises(SystemExit):
        run_cli(tiny_config, tmp_path, "--set", "gamma=0.9")
    assert "holds a different experiment" in capsys.readouterr().err
    assert (tmp_path / "exp" / "experiment.json").read_text() == experiment


def test_a_diverging_run_is_recorded_and_the_experiment_goes_on(tmp_path, monkeypatch):
    class Diverging(PPO):
        def learn(self, total_timesteps, callback=None, progress_bar=False):
            super().learn(256, callback=callback)
            raise NonFiniteError("policy loss", self.num_updates)

    monkeypatch.setattr("algos.runs.trainer.agent_class", lambda algo: Diverging)
    variants = make_variants(["sb3"], [("n_steps", [256]), ("batch_size", [64])])
    (job,) = build_jobs("ppo", variants, [0], 1024, [256, 1024], 100, 0, tmp_path)
    result = train_run(job)
    assert result["status"] == "diverged" and "policy loss" in result["error"]
    assert [e["checkpoint"] for e in result["evaluations"]] == [256]


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "kill"])
@pytest.mark.slow
def test_ctrl_c_keeps_checkpoints_and_the_rerun_finishes(tiny_config, tmp_path, stop):
    command = [sys.executable, "-m", "algos.train", "--algo", "ppo", "--config", tiny_config,
               "--timesteps", "20000", "--checkpoints", "512,20000", "--eval-targets", "200",
               "--out", str(tmp_path), "--name", "exp", "--no-tensorboard"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    process = subprocess.Popen(command, stderr=subprocess.PIPE, text=True, env=env)
    first = tmp_path / "exp" / "tiny" / "seed_0" / "checkpoints" / "step_512.pt"
    deadline = time.monotonic() + 120
    while not first.exists() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.05)
    assert first.exists(), "the first checkpoint never appeared"
    process.send_signal(stop)
    _, err = process.communicate(timeout=60)
    assert process.returncode == 130, err
    assert "rerun the same command to resume" in err
    assert not (tmp_path / "exp" / "tiny" / "seed_0" / "result.json").exists()
    rows = read_metrics(tmp_path / "exp" / "tiny" / "seed_0" / "metrics.csv")
    assert rows and rows[-1]["timesteps"] < 20000
    # the same command again continues from the checkpoint rather than starting over
    rerun = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    result = json.loads((tmp_path / "exp" / "tiny" / "seed_0" / "result.json").read_text())
    assert result["resumed_from"] == 512 and result["status"] == "complete"


@pytest.mark.slow
def test_two_copies_of_one_command_share_the_runs_and_each_run_trains_once(tiny_config, tmp_path):
    # Issue 21: two copies started 0.3 s apart both trained both runs into the same files.
    command = [sys.executable, "-m", "algos.train", "--algo", "ppo", "--config", tiny_config,
               "--timesteps", "8192", "--checkpoints", "4096,8192", "--seeds", "0-2",
               "--eval-targets", "200", "--out", str(tmp_path), "--name", "exp",
               "--no-tensorboard"]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                             text=True)  # fmt: skip
    time.sleep(0.3)
    second = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                              text=True)  # fmt: skip
    for process in (first, second):
        _, err = process.communicate(timeout=600)
        assert process.returncode == 0, err
    owners = set()
    for seed in range(3):
        run = tmp_path / "exp" / "tiny" / f"seed_{seed}"
        steps = [r["timesteps"] for r in read_metrics(run / "metrics.csv")]
        assert steps == sorted(set(steps)) and steps[-1] == 8192  # one writer, start to end
        assert not (run / "resumes.json").exists()  # nobody took over a half-trained run
        assert json.loads((run / "result.json").read_text())["status"] == "complete"
        owners.add(json.loads((run / "owner.lock").read_text())["pid"])
    assert owners <= {first.pid, second.pid}
    assert (tmp_path / "exp" / "summary.json").is_file()


def test_a_run_owned_by_a_live_process_is_refused_and_a_dead_owners_is_taken(tmp_path):
    folder = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from algos.runs.processes import FolderLock; "
         "lock = FolderLock(sys.argv[1]); lock.acquire(); print('held', flush=True); "
         "time.sleep(60)", str(folder)],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)},
    )  # fmt: skip
    assert holder.stdout.readline().strip() == "held"
    assert FolderLock.is_held(folder)
    with pytest.raises(FolderBusy, match=f'"pid": {holder.pid}'):
        FolderLock(folder).acquire()
    holder.kill()  # SIGKILL: no chance to clean up; the kernel drops the lock
    holder.wait()
    assert not FolderLock.is_held(folder)
    with FolderLock(folder):
        assert json.loads((folder / "owner.lock").read_text())["pid"] == os.getpid()


def _has_tensorboard():
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


def test_summary_numbers_match_the_runs(tiny_config, tmp_path):
    run_cli(tiny_config, tmp_path)
    summary = json.loads((tmp_path / "exp" / "summary.json").read_text())
    rates = [
        json.loads(
            (tmp_path / "exp" / "tiny" / f"seed_{s}" / "eval" / "step_512.json").read_text()
        )["success_rate"]
        for s in (0, 1)
    ]
    assert summary["variants"]["tiny"]["success"]["512"]["mean"] == pytest.approx(np.mean(rates))


def test_sb3_library_runs_through_the_same_pipeline(tiny_config, tmp_path, monkeypatch):
    """--library sb3: SB3's PPO on the same config, logged, checkpointed and evaluated alike;
    the same seed gives the same numbers; nothing is written outside --out (SB3's default
    logger made an empty /tmp/SB3-<time>/ per run: issue 50)."""
    pytest.importorskip("stable_baselines3")
    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    outs = [tmp_path / "a", tmp_path / "b"]
    for out in outs:
        assert run_cli(tiny_config, out, "--library", "sb3", "--seeds", "0") == 0
    assert list(temp.glob("SB3-*")) == []
    run = outs[0] / "exp" / "tiny" / "seed_0"
    assert {p.name for p in (run / "checkpoints").iterdir()} == {"step_512.zip", "step_1024.zip"}
    result = json.loads((run / "result.json").read_text())
    assert result["library"] == "sb3" and result["status"] == "complete"
    assert [e["checkpoint"] for e in result["evaluations"]] == [512, 1024]
    assert [e["timesteps"] for e in result["evaluations"]] == [512, 1024]  # after 2 and 4 updates
    rows = read_metrics(run / "metrics.csv")
    assert [r["timesteps"] for r in rows] == [256, 512, 768, 1024]  # one row per rollout
    request = json.loads((outs[0] / "exp" / "experiment.json").read_text())["request"]
    assert request["library"] == "sb3"
    assert "Stable-Baselines3" in (outs[0] / "exp" / "report.md").read_text()
    other = json.loads((outs[1] / "exp" / "tiny" / "seed_0" / "result.json").read_text())
    assert other["evaluations"] == result["evaluations"]
    # The same request for our agent is another experiment: refused under the same name.
    with pytest.raises(SystemExit):
        run_cli(tiny_config, outs[0], "--seeds", "0")


def test_sb3_library_needs_stable_baselines3(tiny_config, tmp_path, monkeypatch, capsys):
    import algos.peers.sb3

    monkeypatch.setattr(algos.peers.sb3, "sb3_available", lambda: False)
    with pytest.raises(SystemExit):
        run_cli(tiny_config, tmp_path, "--library", "sb3")
    assert "pip install stable-baselines3" in capsys.readouterr().err
    assert not (tmp_path / "exp").exists()


@pytest.mark.slow
def test_a_resumed_sac_run_learns_on_with_its_replay_buffer(tmp_path, monkeypatch):
    # SAC's checkpoints and resume points (at its callback, every 1,000 steps) carry the
    # buffer: without it a resumed run would sample its updates from the few transitions
    # collected since the restart.
    from algos.sac import SAC

    class Killed(SAC):  # a kill at 2,000 steps, between the checkpoints at 1,000 and 3,000
        def learn(self, total_timesteps, callback=None, progress_bar=False):
            super().learn(2000 - self.num_timesteps, callback=callback)
            raise KeyboardInterrupt

    variants = make_variants(["sb3"], [("learning_starts", [50]), ("batch_size", [16]),
                                       ("net_arch", [[16]])])  # fmt: skip
    (job,) = build_jobs("sac", variants, [0], 3000, [1000, 3000], 100, 0, tmp_path,
                        tensorboard=False, save_every=1000)  # fmt: skip
    monkeypatch.setattr("algos.runs.trainer.agent_class", lambda algo: Killed)
    with pytest.raises(KeyboardInterrupt):
        train_run(job)
    checkpoints = Path(job.folder) / "checkpoints"
    first = SAC.load(checkpoints / "step_1000.pt", env="KinPandaReach-v0")
    assert first.num_timesteps == 1000 and first.buffer.size == 1000
    latest = SAC.load(checkpoints / "resume.pt", env="KinPandaReach-v0")
    assert latest.num_timesteps == 2000 and latest.buffer.size == 2000
    np.testing.assert_array_equal(latest.buffer.rows[:1000], first.buffer.rows[:1000])

    monkeypatch.undo()
    result = train_run(job)  # the rerun goes on from the resume point, not the checkpoint
    assert result["resumed_from"] == 2000 and result["status"] == "complete"
    assert [r["from"] for r in result["resumes"]] == [2000] and "git" in result["resumes"][0]
    assert not (checkpoints / "resume.pt").exists()  # served: removed once the run is done
    last = SAC.load(checkpoints / "step_3000.pt", env="KinPandaReach-v0")
    assert last.buffer.size == 3000
    np.testing.assert_array_equal(last.buffer.rows[:2000], latest.buffer.rows[:2000])
    rows = read_metrics(Path(job.folder) / "metrics.csv")
    assert [r["timesteps"] for r in rows] == [1000.0, 2000.0, 3000.0]


@pytest.mark.parametrize("algo", SB3_PEERS)
@pytest.mark.slow
def test_an_interrupted_sb3_run_resumes_from_its_resume_point(algo, tmp_path, monkeypatch, capsys):
    """SB3's runs resume as ours do: from the later of the last checkpoint and the resume
    point, an off-policy one with its replay buffer (the rows collected before the kill kept):
    every algorithm with an SB3 peer."""
    pytest.importorskip("stable_baselines3")
    import algos.peers.sb3

    if algorithm(algo).replay_buffer:
        sets = [("learning_starts", [50]), ("batch_size", [16]), ("net_arch", [[16]])]
        steps, checkpoints, kill_at = 3000, [1000, 3000], 2000
    else:
        sets = [("n_steps", [256]), ("batch_size", [64]), ("n_epochs", [1])]
        steps, checkpoints, kill_at = 1536, [512, 1536], 1024
    (job,) = build_jobs(algo, make_variants(["sb3"], sets), [0], steps, checkpoints, 100, 0,
                        tmp_path, tensorboard=False, library="sb3", save_every=256)  # fmt: skip
    save = algos.peers.sb3.save_sb3

    def killed(model, path, include_buffer=False):
        save(model, path, include_buffer)
        if model.num_timesteps >= kill_at:
            raise KeyboardInterrupt

    monkeypatch.setattr(algos.peers.sb3, "save_sb3", killed)
    with pytest.raises(KeyboardInterrupt):
        train_run(job)
    monkeypatch.undo()
    folder = Path(job.folder)
    config = job_config(job)
    resume = algos.registry.load_sb3(algo, config, folder / "checkpoints" / "resume.zip", True)
    assert resume.num_timesteps == kill_at
    if algorithm(algo).replay_buffer:
        first = algos.registry.load_sb3(
            algo, config, folder / "checkpoints" / "step_1000.zip", True
        )
        assert first.replay_buffer.pos == 1000 and resume.replay_buffer.pos == kill_at
        np.testing.assert_array_equal(resume.replay_buffer.observations[:1000],
                                      first.replay_buffer.observations[:1000])  # fmt: skip

    result = train_run(job)
    assert result["resumed_from"] == kill_at and result["status"] == "complete"
    assert [e["checkpoint"] for e in result["evaluations"]] == checkpoints
    assert not (folder / "checkpoints" / "resume.zip").exists()
    rows = read_metrics(folder / "metrics.csv")
    assert [r["timesteps"] for r in rows] == sorted({r["timesteps"] for r in rows})  # no repeats
    assert rows[-1]["timesteps"] == steps
    # A checkpoint saved but not evaluated (a kill in between) is evaluated from its file.
    (folder / "result.json").unlink()
    (folder / "eval" / f"step_{steps}.json").unlink()
    again = train_run(job)
    assert again["evaluations"] == result["evaluations"]
    assert [r["from"] for r in again["resumes"]] == [kill_at, steps]  # both resumes kept
    if algorithm(algo).replay_buffer:
        last = algos.registry.load_sb3(algo, config, folder / "checkpoints" / "step_3000.zip", True)
        assert last.replay_buffer.pos == 3000
        np.testing.assert_array_equal(last.replay_buffer.observations[:kill_at],
                                      resume.replay_buffer.observations[:kill_at])  # fmt: skip
        # A buffer from another step than its model is refused, not silently mixed in.
        other = folder / "checkpoints" / "step_1000.buffer.npz"
        other.replace(folder / "checkpoints" / "step_3000.buffer.npz")
        with pytest.raises(ValueError, match="holds the buffer of step 1000"):
            algos.registry.load_sb3(algo, config, folder / "checkpoints" / "step_3000.zip", True)


def job_config(job):
    from algos.core.config import config_from_dict
    from algos.registry import agent_class

    return config_from_dict(agent_class(job.algo).config_class, job.config)


def test_an_unreadable_resume_point_falls_back_to_the_checkpoint(tiny_config, tmp_path, capsys):
    run_cli(tiny_config, tmp_path)
    run = tmp_path / "exp" / "tiny" / "seed_1"
    for path in (run / "result.json", run / "checkpoints" / "step_1024.pt",
                 run / "eval" / "step_1024.json"):  # fmt: skip
        path.unlink()
    (run / "checkpoints" / "resume.pt").write_bytes(b"cut short by a full disk")
    assert run_cli(tiny_config, tmp_path) == 0
    assert "skipped:" in capsys.readouterr().err
    result = json.loads((run / "result.json").read_text())
    assert result["resumed_from"] == 512 and result["status"] == "complete"


@pytest.mark.parametrize("algo", SB3_PEERS)
@pytest.mark.slow
def test_both_libraries_checkpoint_the_same_work(algo, tmp_path):
    """A checkpoint at c is the agent at the first callback point at or past c (on-policy: every
    rollout of 256 steps here, off-policy: every 1,000 steps), after its update, in ours as in
    SB3's: on the grid that is what learn(c) returns, off it the same later step in both."""
    pytest.importorskip("stable_baselines3")
    if not algorithm(algo).replay_buffer:
        sets = [
            "--config",
            "sb3",
            "--set",
            "n_steps=256",
            "--set",
            "batch_size=64",
            "--set",
            "n_epochs=1",
            "--checkpoints",
            "512,600,1024",
            "--timesteps",
            "1024",
        ]
        expected = [512, 768, 1024]
    else:
        sets = [
            "--config",
            "sb3",
            "--set",
            "learning_starts=50",
            "--set",
            "batch_size=16",
            "--set",
            "net_arch=[16]",
            "--checkpoints",
            "1000,1500,2000",
            "--timesteps",
            "2000",
        ]
        expected = [1000, 2000, 2000]
    steps = {}
    for library in ("ours", "sb3"):
        main(["--algo", algo, *sets, "--eval-targets", "100", "--out", str(tmp_path),
              "--name", library, "--library", library, "--no-tensorboard"])  # fmt: skip
        (result,) = [
            json.loads(p.read_text()) for p in (tmp_path / library).glob("*/*/result.json")
        ]
        steps[library] = [e["timesteps"] for e in result["evaluations"]]
    assert steps["ours"] == steps["sb3"] == expected


@pytest.mark.parametrize("library", ["ours", "sb3"])
@pytest.mark.slow
def test_a_run_without_its_own_bar_prints_a_line_at_each_resume_point_and_evaluation(
    tmp_path, capsys, library
):
    # --jobs 2: the parent's bar counts finished runs, so each run says how far it is.
    from algos.runs.experiment import prepare

    if library == "sb3":
        pytest.importorskip("stable_baselines3")
    argv = ["--algo", "ppo", "--config", "sb3", "--timesteps", "6144", "--checkpoints",
            "4096,6144", "--save-every", "2048", "--jobs", "2", "--eval-targets", "50",
            "--no-tensorboard", "--out", str(tmp_path), "--library", library,
            "--name", "x"]  # fmt: skip
    experiment = prepare(argv)
    experiment.open()
    job = experiment.jobs[0]
    assert not job.progress_bar
    train_run(job)
    lines = [x for x in capsys.readouterr().err.splitlines() if x.startswith("sb3 seed 0: ")]
    assert [x.split(" env steps")[0] for x in lines] == [
        f"sb3 seed 0: {steps} of 6,144" for steps in ("2,048", "4,096", "6,144")
    ]
    assert "to go" in lines[0] and "success" not in lines[0]  # a resume point
    success = json.loads((Path(job.folder) / "eval" / "step_4096.json").read_text())
    assert lines[1].endswith(f"; success {success['success_rate']:.2%} on 50 targets")


def test_a_spec_and_its_command_line_are_one_request(tmp_path):
    """hpo.validate and hpo.report build experiments from specs, the command from its argv:
    each spec's command line parses back to it, and both give the same runs and request."""
    rich = ExperimentSpec(
        algo="sac", configs=("sb3", "batched-64"),
        sets=(("tau", (0.01, 0.02)), ("net_arch", ([64, 64], [32])), ("use_sde", (True,))),
        timesteps=4000, checkpoints=(2000, 4000), seeds=(0, 3, 7), jobs=2, stack_seeds=2,
        eval_targets=50, eval_seed=5, ceiling=True, out=tmp_path, name="x",
        tensorboard=False, torch_threads=2, save_every=0, quiet=True,
    )  # fmt: skip
    for spec in (ExperimentSpec("ppo"), rich):
        argv = spec.command()
        assert parse_spec(argv) == spec, argv
        by_spec, by_argv = build(spec), prepare(argv)
        assert by_spec.jobs == by_argv.jobs and by_spec.request == by_argv.request
        assert by_spec.argv == by_argv.argv and by_spec.root == by_argv.root
        assert by_spec.argv[: len(argv)] == tuple(argv)  # and the default preset, by name
    assert ExperimentSpec("ppo").command() == ["--algo", "ppo"]
    with pytest.raises(ValueError, match="--jobs=0: must be >= 1"):
        build(ExperimentSpec("ppo", jobs=0))


@pytest.mark.parametrize(
    ("extra", "said"),
    [(["--set", "engine=numpy", "--stack-seeds", "2", "--seeds", "0-1"],
      "--stack-seeds 2, config 'engine=numpy': engine='numpy': StackedSAC trains on autograd"),
     (["--library", "sb3", "--set", "compute_dtype=bfloat16"],
      "compute_dtype='bfloat16' is a field of our agent only, which --library sb3 would ignore"),
     (["--library", "sb3", "--set", "engine=numpy"],
      "engine='numpy' is a field of our agent only")],
)  # fmt: skip
def test_option_combinations_are_refused_before_anything_is_written(extra, said, tmp_path, capsys):
    """Issue 50 item 6: these failed deep in training after experiment.json was written (or, the
    last, trained SB3 on autograd with config.json saying numpy), and the corrected command was
    then refused as "a different experiment"."""
    pytest.importorskip("stable_baselines3")
    args = ["--algo", "sac", "--config", "batched-16", "--timesteps", "256", "--out",
            str(tmp_path), "--name", "exp", *extra]  # fmt: skip
    with pytest.raises(SystemExit) as exit_info:
        main(args)
    assert exit_info.value.code == 2
    assert said in capsys.readouterr().err
    assert not (tmp_path / "exp").exists()


def test_a_command_given_only_the_algo_trains_its_recommended_preset_and_records_it(tmp_path):
    """Issue 53 item 2: ``--algo td3`` alone trained SB3's defaults (one env, 19.6 env steps/s).
    The recorded command names the preset, so it keeps its meaning if the default changes."""
    for algo in sorted(ALGOS):
        experiment = prepare(["--algo", algo, "--timesteps", "256", "--out", str(tmp_path)])
        recommended = algorithm(algo).recommended
        assert recommended != "sb3" and {j.label for j in experiment.jobs} == {recommended}
        assert experiment.argv[-2:] == ("--config", recommended)
        assert experiment.jobs[0].config["n_envs"] > 1
    sb3 = prepare(["--algo", "td3", "--config", "sb3", "--out", str(tmp_path)])
    assert sb3.jobs[0].config["n_envs"] == 1


def test_a_stop_by_sigterm_of_parallel_runs_is_clean(tmp_path):
    """Issue 53 item 6: SIGTERM of ``--jobs 2`` printed the resource tracker's "leaked
    semaphore objects" (tqdm's multiprocessing lock in each terminated worker), which reads
    like a crash."""
    command = [sys.executable, "-m", "algos.train", "--algo", "ppo", "--config", "sb3",
               "--timesteps", "50000", "--seeds", "0-1", "--jobs", "2", "--eval-targets", "100",
               "--out", str(tmp_path), "--name", "x", "--no-tensorboard"]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                               text=True, start_new_session=True)  # fmt: skip
    deadline = time.monotonic() + 120
    rows = [tmp_path / "x" / "sb3" / f"seed_{s}" / "metrics.csv" for s in (0, 1)]
    while time.monotonic() < deadline and not all(r.is_file() for r in rows):
        time.sleep(0.2)
    os.killpg(process.pid, signal.SIGTERM)  # as a service manager stops a job: every process
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err
    assert "interrupted" in err and "leaked" not in err and "Traceback" not in err, err
