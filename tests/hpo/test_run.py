"""``python -m hpo.run`` end to end: a tiny study and its outputs, its messages, bad input
refused before any trial."""

import json
import time
from pathlib import Path

import pytest
from optuna.trial import TrialState

from algos.core.config import config_from_dict, load_config
from algos.ppo import PRESETS as PPO_PRESETS
from algos.ppo import PPOConfig
from algos.train import main as train_main
from hpo.run import build_parser, main, request_from
from hpo.sitting import StudyRequest, parse_hours
from hpo.study import (
    StudySettings,
    baseline_params,
)
from hpo.workers import sittings
from tests.hpo.studies import TINY, load, run

ROOT = Path(__file__).resolve().parents[2]


def test_a_tiny_study_end_to_end_and_its_outputs(tmp_path, capsys):
    assert run(tmp_path, "--n-trials", "4", "--workers", "1") == 0
    out = capsys.readouterr().out
    assert "| **score (success)** |" in out and "optuna-dashboard" in out
    study = load(tmp_path)
    trials = study.get_trials()
    assert len(trials) == 4 and trials[0].user_attrs["baseline"]
    assert trials[0].params == baseline_params(StudySettings())
    assert study.user_attrs["sampler"]["class"] == "TPESampler"
    assert study.user_attrs["pruner"]["class"] == "MedianPruner"
    assert "hpo.run" in study.user_attrs["command"] and "torch" in study.user_attrs["versions"]
    folder = tmp_path / "kin-panda-ppo"
    for name in ("trials.csv", "summary.md", "optimization_history.png",
                 "parallel_coordinate.png", "param_importances.png"):  # fmt: skip
        assert (folder / name).stat().st_size > 0, name
    assert len((folder / "trials.csv").read_text().splitlines()) == 5
    # the best config loads in the training command unchanged
    best = max((t for t in trials if t.state == TrialState.COMPLETE), key=lambda t: t.value)
    loaded = load_config(PPOConfig, folder / "best_config.json", PPO_PRESETS)
    assert loaded == config_from_dict(PPOConfig, best.user_attrs["config"])
    assert loaded.n_steps == best.params["n_steps"] and loaded.gamma == best.params["gamma"]
    assert json.loads((folder / "best_config.json").read_text())["trial"] == best.number
    trained = train_main(["--algo", "ppo", "--config", str(folder / "best_config.json"),
                          "--timesteps", "256", "--eval-targets", "100", "--out",
                          str(tmp_path / "runs"), "--no-tensorboard"])  # fmt: skip
    assert trained == 0 and (tmp_path / "runs" / "ppo-best_config" / "report.md").is_file()


def test_messages_point_the_right_way(tmp_path, capsys):
    """Issue 38.7: a study past --n-trials, a sub-hour budget, a run past its target, and
    --help without a doubled default or a measurement date."""
    from algos.runs.job import RunJob, progress_line
    from hpo.run import build_parser
    from hpo.study_files import budget_text

    assert run(tmp_path, "--n-trials", "2", "--workers", "1") == 0
    bar = capsys.readouterr().err.split("\r")[-1]  # the progress bar's last state
    assert "trials done: 2/2 [" in bar and "time to go after 5 trials" in bar and "<" not in bar
    assert run(tmp_path, "--n-trials", "1", "--workers", "2") == 0
    out = capsys.readouterr().out
    assert "2 trials done, 1 asked for: nothing to run" in out and "2 of 1" not in out
    assert len(sittings(load(tmp_path))) == 1  # no sitting, no workers, no bar (issue 53.6)
    assert "2 trials done (complete" in out  # the summary's word is the progress's
    assert budget_text(4 / 60) == "4 min" and budget_text(4) == "4 h"
    assert budget_text(0.001) == "3.6 s" and budget_text(1.5) == "1.5 h"
    job = RunJob(algo="ppo", label="a", seed=0, config={}, timesteps=20_000,
                 checkpoints=(20_000,), n_targets=1, eval_seed=0, folder="x",
                 tensorboard=False, progress_bar=False, torch_threads=1)  # fmt: skip
    progress_line(job, 20_480, 0, time.perf_counter() - 10)
    err = capsys.readouterr().err
    assert "20,480 env steps, done" in err and "-00:00" not in err and "of 20,000" not in err
    text = build_parser().format_help()
    assert "(default: None)" not in text.split("--study-name")[2].split("--")[0]
    assert "measured" not in text and "2026-" not in text


def test_a_bad_study_request_writes_nothing(tmp_path, capsys):
    """Issue 37.4-6: every value is read and checked before the study's folder or journal is
    made, and a name is one folder under --out."""
    (tmp_path / "bad.json").write_text('{"learning_rate": "fast"}')
    for args, message in [
        (["--enqueue", "no-such-preset"], "unknown preset 'no-such-preset'"),
        (["--enqueue", str(tmp_path / "bad.json")], "learning_rate='fast'"),
        (["--sampler-seed", "-1"], "sampler_seed=-1: must be >= 0"),
        (["--time-budget", "1e9"], "at most 10,000 h"),
        (["--time-budget", "-1"], "--time-budget '-1'"),
        (["--seeds", "0-100000000"], "at most 100,000"),
        (["--timesteps", "inf"], "is not an integer"),
        (["--study-name", "../../x"], "a name is one folder under --out"),
        (["--study-name", ""], "a name is one folder under --out"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            main(["--out", str(tmp_path / "runs"), *TINY, "--n-trials", "1", *args])
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err, args
    assert not (tmp_path / "runs").exists() and not (tmp_path / "x").exists()
    assert parse_hours("0") is parse_hours("0.0") is parse_hours("0m") is None  # no budget


def test_bad_input_is_refused_before_any_trial(tmp_path, capsys):
    run(tmp_path, "--n-trials", "1", "--workers", "1")
    journal = (tmp_path / "kin-panda-ppo" / "journal.log").read_bytes()
    (tmp_path / "a_file").write_text("not a folder")
    for args, message in [
        (["--algo", "sac", "--study-name", "kin-panda-ppo"], "tunes ppo, not sac"),
        (["--timesteps", "2048"], "timesteps differ"),
        (["--storage", f"sqlite:///{tmp_path}/a_file/x.db"], "cannot be opened"),
        (["--storage", "nonsense"], "neither a URL"),
        (["--base", "no-such-preset"], "unknown preset 'no-such-preset'"),
        (["--n-trials", "0"], "--n-trials=0"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            run(tmp_path, "--n-trials", "2", *args)
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err, args
    assert (tmp_path / "kin-panda-ppo" / "journal.log").read_bytes() == journal
    with pytest.raises(SystemExit):
        main(["--algo", "dqn"])


def test_a_study_request_and_its_command_line_are_one_request(tmp_path):
    """hpo.report runs its study from a StudyRequest, the command from its argv: a request's
    command line parses back to it, options at their defaults left out."""

    def parse(argv: list[str]) -> StudyRequest:
        return request_from(build_parser().parse_args(argv))

    rich = [
        "--algo", "sac", "--space", "paper", "--n-trials", "7", "--time-budget", "90m",
        "--timesteps", "4k", "--base", "sb3", "--enqueue", "paper-best", "batched-16",
        "--n-startup-trials", "3", "--pruner", "none", "--n-evaluations", "2",
        "--score-last", "1", "--metric", "reward", "--eval-targets", "50", "--seeds", "0,3",
        "--sampler-seed", "4", "--multivariate", "--constant-liar", "--workers", "1",
        "--storage", str(tmp_path / "j.log"), "--study-name", "s", "--heartbeat-interval", "5",
        "--grace-period", "9", "--retry-stale", "2", "--resume-every", "1000",
        "--stack-seeds", "2", "--out", str(tmp_path), "--validate", "--quiet",
    ]  # fmt: skip
    for argv in ([], ["--algo", "td3"], rich):
        request = parse(argv)
        assert parse(request.command()) == request, request.command()
    assert parse([]).command() == ["--algo", "ppo"]
    request = parse(rich)
    assert request.folder == tmp_path / "s" and request.time_budget_h == 1.5
    assert request.settings.enqueue == ("paper-best", "batched-16") and request.validate == 3
    with pytest.raises(ValueError, match="--n-trials=0: must be >= 1"):
        StudyRequest.for_algo(StudySettings.for_algo("ppo"), n_trials=0)
    with pytest.raises(ValueError, match="--stack-seeds=2"):
        StudyRequest.for_algo(StudySettings.for_algo("ppo"), stack_seeds=2)
