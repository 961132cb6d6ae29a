"""``--env ID`` (issue 52 item 2): ``algos.train``, ``hpo.run``, ``hpo.validate`` and
``algos.compare`` on any registered Gymnasium env with Box spaces, Pendulum-v1 the case. There
the evaluation is the mean return of fixed-seed deterministic episodes; what resumes, refuses
and records on the reach task does the same there; and a bad id, a Discrete action space, an
unbounded Box or a module that is not there is one line before anything is written."""

import csv
import json
import sys

import gymnasium as gym
import numpy as np
import pytest

from algos.compare import compare
from algos.compare import main as compare_main
from algos.evaluate import EVAL_SEED, evaluate_returns
from algos.pendulum import mean_return
from algos.play import main as play_main
from algos.train import main as train_main
from hpo.run import main as hpo_main
from hpo.validate import main as validate_main

PENDULUM = "Pendulum-v1"
SMALL = ["--algo", "sac", "--env", PENDULUM, "--config", "sb3", "--set", "net_arch=[32,32]",
         "--set", "learning_starts=100", "--quiet", "--no-tensorboard"]  # fmt: skip


class UnboundedActions(gym.Env):
    observation_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(3, np.float32), {}

    def step(self, action):
        return np.zeros(3, np.float32), 0.0, False, False, {}


gym.register("KinPandaTestUnbounded-v0", entry_point=UnboundedActions, max_episode_steps=10)


def test_the_evaluation_is_the_mean_return_of_episodes_reset_with_fixed_seeds():
    """The reference: ``algos.pendulum.mean_return``'s plain loop over episodes reset with seeds
    0-9; and episode i of an evaluation is reset with ``seed + i``, so another seed meets other
    episodes."""

    def policy(obs):
        return np.clip(-2.0 * np.asarray(obs)[..., 2:3], -2.0, 2.0)

    result = evaluate_returns(policy, PENDULUM, n_episodes=10, seed=0)
    assert result.mean_return == pytest.approx(mean_return(policy, 10), rel=1e-6)
    assert len(result.returns) == 10 and result.mean_length == 200.0
    assert result.std_return == pytest.approx(np.std(result.returns))
    assert evaluate_returns(policy, PENDULUM, 10, seed=1).returns[:9] == result.returns[1:]
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate_returns(policy, PENDULUM, 0)


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["--env", "NoSuchEnv-v0"], "--env NoSuchEnv-v0: not a registered Gymnasium env"),
        (["--env", "CartPole-v1"], "--env CartPole-v1: actions must be a flat Box, got Discrete"),
        (["--env", "KinPandaTestUnbounded-v0"], "must be a bounded Box"),
        (["--env", PENDULUM, "--env-package", "no_such_module"],
         "--env-package no_such_module: cannot be imported"),
        (["--env", PENDULUM, "--video", "2"], "--video draws the arm"),
        (["--env", PENDULUM, "--ceiling"], "--ceiling is the oracle's"),
        (["--env", PENDULUM, "--eval-episodes", "0"], "--eval-episodes"),
    ],
)  # fmt: skip
def test_an_env_the_agents_cannot_take_is_one_line_before_anything_is_written(
    tmp_path, capsys, argv, says
):
    with pytest.raises(SystemExit) as stop:
        train_main(["--algo", "sac", "--timesteps", "200", "--out", str(tmp_path), *argv])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert says in err and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_hpo_run_refuses_such_an_env_before_any_file(tmp_path, capsys):
    for env in ("CartPole-v1", "NoSuchEnv-v0"):
        with pytest.raises(SystemExit) as stop:
            hpo_main(["--algo", "sac", "--env", env, "--out", str(tmp_path), "--quiet"])
        assert stop.value.code == 2 and f"--env {env}" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        hpo_main(["--algo", "sac", "--env", PENDULUM, "--metric", "success", "--out",
                  str(tmp_path)])  # fmt: skip
    assert "return or reward on any other env" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_a_pendulum_experiment_trains_evaluates_resumes_and_records_its_env(tmp_path, capsys):
    argv = [*SMALL, "--timesteps", "400", "--checkpoints", "200,400", "--seeds", "0-1",
            "--eval-episodes", "3", "--out", str(tmp_path)]  # fmt: skip
    assert train_main(argv) == 0
    (root,) = tmp_path.iterdir()
    assert root.name == "sac-Pendulum-v1-sb3-set-net_arch+learning_starts"
    request = json.loads((root / "experiment.json").read_text())["request"]
    assert request["env"] == PENDULUM
    assert request["evaluation"] == {"episodes": 3, "seed": EVAL_SEED}
    (path,) = root.glob("*/seed_1/eval/step_400.json")
    record = json.loads(path.read_text())
    assert record["n_episodes"] == 3 and len(record["returns"]) == 3
    assert record["mean_return"] == pytest.approx(np.mean(record["returns"]))
    assert "success_rate" not in record
    summary = json.loads((root / "summary.json").read_text())
    assert summary["env"] == PENDULUM and summary["score"] == "return"
    (variant,) = summary["variants"].values()
    assert variant["return"]["400"]["n"] == 2 and "success" not in variant
    report = (root / "report.md").read_text()
    assert "SAC on Pendulum-v1: mean return" in report and "3 deterministic episodes" in report
    results = sorted(root.glob("*/seed_*/result.json"))
    stamps = [p.stat().st_mtime_ns for p in results]
    capsys.readouterr()

    assert train_main(argv) == 0  # the rerun trains nothing
    assert [p.stat().st_mtime_ns for p in results] == stamps
    with pytest.raises(SystemExit):  # it draws the arm: another env's agent is named, not run
        play_main([str(results[0].parent)])
    assert "algos.play scores and draws the reach task only" in capsys.readouterr().err
    reach = [a for a in argv if a not in ("--env", PENDULUM)]
    with pytest.raises(SystemExit):  # the reach task under the same name: another experiment
        train_main([*reach, "--name", root.name])
    assert "different experiment (env, evaluation differ)" in capsys.readouterr().err

    twin = [*argv[:-1], str(tmp_path / "twin")]  # the same command in another folder
    assert train_main(twin) == 0
    assert compare_main([str(root), str(tmp_path / "twin" / root.name)]) == 0
    out = capsys.readouterr().out
    assert "| net_arch=[32,32],learning_starts=100 | 200 | " in out  # returns, not in %
    first, last = compare(root, tmp_path / "twin" / root.name)
    with pytest.raises(SystemExit):  # --env, as rl-zoo3 users write it, is checked
        compare_main([str(root), str(tmp_path / "twin" / root.name), "--env", "Hopper-v4"])
    assert f"{root} trained on {PENDULUM}" in capsys.readouterr().err
    assert compare_main([str(root), str(tmp_path / "twin" / root.name), "--env", PENDULUM]) == 0
    assert first["delta"] == last["delta"] == 0.0 and first["scale"] == 1.0  # same seed, same


def test_compare_refuses_a_pendulum_and_a_reach_experiment(tmp_path, capsys):
    common = ["--algo", "sac", "--config", "sb3", "--set", "net_arch=[16,16]", "--timesteps",
              "150", "--eval-targets", "50", "--eval-episodes", "2", "--quiet",
              "--no-tensorboard", "--name", "x"]  # fmt: skip
    assert train_main([*common, "--out", str(tmp_path / "reach")]) == 0
    assert train_main([*common, "--out", str(tmp_path / "pend"), "--env", PENDULUM]) == 0
    with pytest.raises(ValueError, match="different targets"):
        compare(tmp_path / "reach" / "x", tmp_path / "pend" / "x")


def test_an_env_package_registers_the_env_before_it_is_made(tmp_path, monkeypatch):
    """rl-zoo3's ``--gym-packages``: the module is imported first, in the process that trains."""
    (tmp_path / "kp_test_envs.py").write_text(
        "import gymnasium as gym\n"
        "gym.register('KinPandaTestPendulum-v0', "
        "entry_point='gymnasium.envs.classic_control.pendulum:PendulumEnv', "
        "max_episode_steps=50)\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "kp_test_envs", raising=False)
    argv = ["--algo", "ppo", "--env", "KinPandaTestPendulum-v0", "--config", "sb3", "--set",
            "n_steps=64", "--set", "batch_size=32", "--timesteps", "128", "--eval-episodes", "2",
            "--quiet", "--no-tensorboard", "--out", str(tmp_path / "runs")]  # fmt: skip
    with pytest.raises(SystemExit):
        train_main(argv)  # not registered without its package
    assert train_main([*argv, "--env-package", "kp_test_envs"]) == 0
    (record,) = (tmp_path / "runs").glob("*/*/seed_0/eval/step_128.json")
    assert json.loads(record.read_text())["mean_length"] == 50.0


def test_sb3s_agent_trains_on_the_env_through_the_same_pipeline(tmp_path):
    pytest.importorskip("stable_baselines3")
    argv = [*SMALL, "--library", "sb3", "--timesteps", "300", "--eval-episodes", "2",
            "--out", str(tmp_path)]  # fmt: skip
    assert train_main(argv) == 0
    (record,) = tmp_path.glob("*/*/seed_0/eval/step_300.json")
    assert json.loads(record.read_text())["n_episodes"] == 2


@pytest.mark.slow
def test_pendulum_is_tuned_and_validated_from_the_command_line(tmp_path, capsys):
    out = tmp_path / "hpo"
    argv = ["--algo", "sac", "--env", PENDULUM, "--space", "paper", "--n-trials", "3",
            "--n-startup-trials", "2", "--timesteps", "600", "--n-evaluations", "2", "--seeds",
            "0", "--eval-episodes", "2", "--enqueue", "--workers", "1", "--quiet", "--out",
            str(out)]  # fmt: skip
    assert hpo_main(argv) == 0
    folder = out / "kin-panda-sac-Pendulum-v1"
    summary = (folder / "summary.md").read_text()
    assert "**score (return)**" in summary
    assert f"--env {PENDULUM}" in capsys.readouterr().out  # the "train the best config" line
    with (folder / "trials.csv").open() as handle:
        trials = list(csv.DictReader(handle))
    assert len(trials) == 3 and all(float(t["score"]) < 0 for t in trials)  # returns, not rates
    with pytest.raises(SystemExit):
        validate_main([str(folder), "--env", "KinPandaReach-v0"])
    assert "tuned on Pendulum-v1" in capsys.readouterr().err
    assert validate_main([str(folder), "--top-k", "2", "--seeds", "100,101", "--timesteps",
                          "600", "--checkpoints", "300,600", "--jobs", "1", "--env",
                          PENDULUM]) == 0  # fmt: skip
    record = json.loads((folder / "validation.json").read_text())
    assert record["score_key"] == "return" and record["env"] == PENDULUM
    assert "mean return" in record["rule"] and record["eval_episodes"] == 2
    assert all(row["return"]["300"]["n"] == 2 for row in record["rows"])  # 600: maybe stopped
    assert "episodes of Pendulum-v1" in (folder / "summary.md").read_text()
    best = json.loads((folder / "best_config.json").read_text())
    assert "return" in best["validation"]


@pytest.mark.slow
def test_sac_learns_pendulum_from_the_command_line(tmp_path):
    """SAC on SB3's defaults with rl-zoo3's Pendulum-v1 learning rate (1e-3), trained by
    ``algos.train --env``: better than -400 over the evaluation's 10 deterministic episodes in
    6,000 steps. On 64-64 networks, not SB3's 256-256: the same promise in a third of the time
    (-134 in 54 s against 179 s on the 2-core EPYC, 2026-12-24); ``algos.pendulum`` trains
    256-256 beside SB3's (tests/algos/test_sac.py)."""
    argv = ["--algo", "sac", "--env", PENDULUM, "--config", "sb3", "--set", "learning_rate=1e-3",
            "--set", "net_arch=[64,64]", "--timesteps", "6000", "--quiet", "--no-tensorboard",
            "--out", str(tmp_path)]  # fmt: skip
    assert train_main(argv) == 0
    (path,) = tmp_path.glob("*/*/seed_0/eval/step_6000.json")
    assert json.loads(path.read_text())["mean_return"] > -400
