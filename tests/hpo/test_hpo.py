"""The study and its command: search spaces, settings, the record, hpo.run end to end, bad input."""

import dataclasses
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import optuna
import pytest
from optuna.trial import FixedTrial, TrialState

from algos.core.config import config_from_dict, config_to_dict, load_config
from algos.core.provenance import cpu_model
from algos.core.tuning import Param, check_space
from algos.ppo import PRESETS as PPO_PRESETS
from algos.ppo import PPOConfig, fit_sampled
from algos.registry import algorithm, resolve_config
from algos.train import main as train_main
from hpo.run import build_parser, main, parse_hours, request_from
from hpo.sitting import StudyRequest
from hpo.storage import (
    StudyError,
    open_storage,
    printable_url,
    redact_argv,
)
from hpo.study import (
    StudySettings,
    baseline_params,
    ensure_baseline,
    known_params,
    open_study,
    search_space,
    settings_match,
    trial_config,
)
from hpo.study_files import summary_table
from hpo.workers import sittings
from tests.hpo.studies import TINY, load, run

ROOT = Path(__file__).resolve().parents[2]

# PROTOCOL.md tables 3 and 4: (low, high) of every searched field.
PAPER_SPACES = {
    "ppo": {"learning_rate": (1e-5, 1e-1), "n_steps": (64, 4096), "batch_size": (16, 256),
            "gamma": (0.95, 0.999), "ent_coef": (0.0, 0.1), "vf_coef": (0.2, 1.0),
            "max_grad_norm": (0.1, 10.0), "gae_lambda": (0.8, 0.99), "clip_range": (0.1, 0.4)},
    "sac": {"buffer_size": (1_000, 1_000_000), "learning_starts": (100, 10_000),
            "batch_size": (16, 256), "tau": (0.001, 0.1), "gamma": (0.9, 0.999),
            "learning_rate": (1e-5, 1e-1), "ent_coef": (0.0, 0.2),
            "target_update_interval": (1, 100), "gradient_steps": (1, 20),
            "use_sde": (False, True)},
}  # fmt: skip


def random_point(space, rng):
    point = {}
    for p in space:
        if p.choices:
            point[p.name] = p.choices[rng.integers(len(p.choices))]
            continue
        edge = rng.random()
        if edge < 0.15:
            value = p.low
        elif edge < 0.3:
            value = p.high
        elif p.log:
            value = float(np.exp(rng.uniform(np.log(p.low), np.log(p.high))))
        else:
            value = float(rng.uniform(p.low, p.high))
        point[p.name] = round(value) if p.integer else value
    return point


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_spaces_are_the_papers_and_every_point_is_a_valid_config(algo):
    space = algorithm(algo).space("paper")
    described = {p.name: (p.choices if p.choices else (p.low, p.high)) for p in space}
    assert described == {k: tuple(v) for k, v in PAPER_SPACES[algo].items()}
    settings = StudySettings(algo=algo)
    rng = np.random.default_rng(0)
    for _ in range(300):
        point = random_point(space, rng)
        config = trial_config(settings, FixedTrial(point))
        for name, value in point.items():
            if not (algo == "ppo" and name == "batch_size"):
                assert getattr(config, name) == value
    assert {p.name for p in space if p.log} >= {"learning_rate"}  # decades: log scale


def test_the_batched_sac_space_is_the_papers_fields_plus_the_batched_env():
    """SAC's batched space: the paper's fields and ranges but batches up to 4,096, gradient
    steps per vector step, n_envs and a log-scale temperature from 1e-4; every point is a
    valid config within the replay cap, which lowers gradient_steps (and the batch where one
    step of it is over the cap), and the default SAC study searches it."""
    from algos.core.tuning import MAX_REPLAY, replay_per_env_step

    space = algorithm("sac").space("batched")
    described = {p.name: (p.choices if p.choices else (p.low, p.high)) for p in space}
    paper = dict(PAPER_SPACES["sac"])
    assert described == paper | {"batch_size": (64, 4096), "gradient_steps": (1, 16),
                                 "n_envs": (16, 32, 64, 128), "ent_coef": (1e-4, 0.2)}  # fmt: skip
    assert {p.name for p in space if p.log} >= {"batch_size", "ent_coef"}
    settings = StudySettings.for_algo("sac")
    assert settings.space == "batched" and search_space(settings) == space
    rng = np.random.default_rng(0)
    lowered = 0
    for _ in range(300):
        point = random_point(space, rng)
        config = trial_config(settings, FixedTrial(point))
        assert replay_per_env_step(config) <= MAX_REPLAY
        for name, value in point.items():
            if name not in ("gradient_steps", "batch_size"):
                assert getattr(config, name) == value
        assert 1 <= config.gradient_steps <= point["gradient_steps"]
        assert config.batch_size == min(point["batch_size"], MAX_REPLAY * config.n_envs)
        lowered += config.gradient_steps < point["gradient_steps"]
    assert lowered > 0  # the cap binds somewhere in the space
    assert search_space({"algo": "sac"}) == algorithm("sac").space("paper")  # older studies
    with pytest.raises(ValueError, match=r"unknown search space 'wide'; spaces: \['batched'"):
        StudySettings(algo="sac", space="wide")
    with pytest.raises(ValueError, match="unknown search space 'batched'"):
        StudySettings(algo="ppo", space="batched")


def test_a_minibatch_larger_than_the_rollout_is_cut_to_it():
    base = PPOConfig()
    assert fit_sampled(base, {"n_steps": 64, "batch_size": 256})["batch_size"] == 64
    assert fit_sampled(base, {"n_steps": 512, "batch_size": 256})["batch_size"] == 256
    point = {p.name: p.low for p in algorithm("ppo").space()} | {"batch_size": 200}
    assert trial_config(StudySettings(), FixedTrial(point)).batch_size == 64


def test_a_bound_the_dataclass_rejects_is_named():
    with pytest.raises(ValueError, match=r"gamma bound 1.5 is outside what PPOConfig accepts"):
        check_space(PPOConfig, (Param("gamma", 0.9, 1.5),), PPOConfig())
    with pytest.raises(ValueError, match="no field 'gama'"):
        check_space(PPOConfig, (Param("gama", 0.9, 0.99),), PPOConfig())


def test_the_baseline_is_the_base_config():
    assert baseline_params(StudySettings(algo="sac"))["ent_coef"] == 0.2
    base = resolve_config("ppo", "paper-default")
    config = trial_config(StudySettings(), FixedTrial(baseline_params(StudySettings())))
    assert config == base


def test_settings_are_validated():
    with pytest.raises(ValueError, match="unknown algorithm 'dqn'"):
        StudySettings(algo="dqn")
    with pytest.raises(ValueError, match="pruner='hyperband'"):
        StudySettings(pruner="hyperband")
    with pytest.raises(ValueError, match="n_evaluations=0"):
        StudySettings(n_evaluations=0)
    assert StudySettings(timesteps=1000, n_evaluations=4).evaluation_steps == [250, 500, 750, 1000]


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


def test_storage_urls_are_shown_and_recorded_without_their_password():
    url = "postgresql://kin:s3cret@db.example:5432/studies"
    assert printable_url(url) == "postgresql://kin:***@db.example:5432/studies"
    assert printable_url("postgresql://kin@db/studies") == "postgresql://kin@db/studies"
    assert printable_url("runs/hpo/x/journal.log") == "runs/hpo/x/journal.log"
    assert redact_argv(["--algo", "sac", "--storage", url, "--n-trials", "3"]) == [
        "--algo", "sac", "--storage", "postgresql://kin:***@db.example:5432/studies",
        "--n-trials", "3"]  # fmt: skip
    assert redact_argv([f"--storage={url}"]) == [
        "--storage=postgresql://kin:***@db.example:5432/studies"
    ]
    with pytest.raises(StudyError) as error:  # no driver or no server: masked in the message
        open_storage("postgresql+nodriver://kin:s3cret@127.0.0.1:1/x", Path("."))
    assert "s3cret" not in str(error.value) and "***" in str(error.value)


@pytest.mark.parametrize(
    "url",
    [
        "postgresql://kin@127.0.0.1:1/x?password=s3cret",  # libpq's and psycopg's own
        "postgresql://kin@127.0.0.1:1/x?sslmode=disable&sslpassword=s3cret",
        "postgresql+psycopg://kin@127.0.0.1:1/x?connect_timeout=1&any_future_token=s3cret",
        "postgresql://kin:s3cret@127.0.0.1:1/x?password=s3cret#s3cret",
    ],
)
def test_every_credential_a_url_carries_is_masked_everywhere(url, tmp_path, capsys, monkeypatch):
    """Issue 37.8: a password in the query string (or any parameter that is not a known
    setting) is masked on the console, in errors, and in the stored command."""
    shown = printable_url(url)
    assert "s3cret" not in shown and "***" in shown
    assert "sslmode=disable" in printable_url(url) or "sslmode" not in url  # settings shown
    assert "s3cret" not in " ".join(redact_argv(["--storage", url, f"--storage={url}"]))
    with pytest.raises(StudyError) as error:  # no server on port 1: the error names it masked
        open_storage(url, tmp_path)
    assert "s3cret" not in str(error.value)
    for argv, env in ((["--storage", url], None), ([], url)):  # the command line, or the env
        if env is None:
            monkeypatch.delenv("KIN_PANDA_STORAGE", raising=False)
        else:
            monkeypatch.setenv("KIN_PANDA_STORAGE", env)
        with pytest.raises(SystemExit):
            run(tmp_path, "--n-trials", "1", *argv)
        captured = capsys.readouterr()
        assert "s3cret" not in captured.out + captured.err


def test_a_sqlite_storage_gets_its_folder_and_a_refused_base_writes_nothing(tmp_path, capsys):
    db = tmp_path / "not" / "yet" / "studies.db"
    _, shown = open_storage(f"sqlite:///{db}", tmp_path)
    assert db.parent.is_dir() and shown == f"sqlite:///{db}"
    with pytest.raises(SystemExit) as exit_info:
        main(["--out", str(tmp_path / "runs"), "--base", "nope", *TINY, "--n-trials", "1"])
    assert exit_info.value.code == 2 and "unknown preset 'nope'" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()  # no journal file left behind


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


def test_open_study_refuses_a_foreign_study(tmp_path):
    storage, _ = open_storage(None, tmp_path)
    optuna.create_study(storage=storage, study_name="other")
    with pytest.raises(StudyError, match=r"not made by hpo\.run"):
        open_study(storage, "other", StudySettings(), {})


def test_the_sac_study_defaults_and_older_studies_still_resume():
    sac = StudySettings.for_algo("sac")
    assert (sac.space, sac.base, sac.seeds, sac.pruner, sac.score_last, sac.enqueue) == (
        "batched", "batched-64", (0,), "halving", 2, ("batched-16",))  # fmt: skip
    paper = StudySettings.for_algo("sac", space="paper")  # the study committed before 2026-12-18
    assert (paper.base, paper.enqueue, paper.n_startup_trials) == ("paper-default",
                                                                   ("paper-best",), 8)  # fmt: skip
    best = Path(__file__).resolve().parents[2] / "results" / "hpo-default-sac" / "best_config.json"
    committed = json.loads(best.read_text())
    assert settings_match(committed["settings"], paper) == []  # it resumes with --space paper
    assert StudySettings.for_algo("ppo") == StudySettings()  # PPO's default study is unchanged
    stored = StudySettings().to_dict()
    for newer in ("score_last", "enqueue"):  # a study made before these settings existed
        del stored[newer]
    assert settings_match(stored, StudySettings()) == []
    assert settings_match(stored, StudySettings(score_last=2)) == ["score_last"]
    with pytest.raises(ValueError, match="score_last=5"):
        StudySettings(score_last=5)


def test_known_configs_are_enqueued_once_and_a_config_outside_the_space_is_refused(tmp_path):
    settings = StudySettings.for_algo("sac", space="paper", timesteps=300, n_evaluations=2,
                                      eval_targets=100)  # fmt: skip
    storage, _ = open_storage(None, tmp_path)
    study = open_study(storage, "s", settings, {})
    ensure_baseline(study, settings)
    ensure_baseline(study, settings)  # a rerun enqueues nothing more
    waiting = study.get_trials(states=(TrialState.WAITING,))
    assert [t.user_attrs.get("known") for t in waiting] == [None, "paper-best"]
    fixed = waiting[1].system_attrs["fixed_params"]  # what the trial will run
    assert fixed == known_params(settings, "paper-best")
    assert fixed["learning_starts"] == 7_126
    outside = tmp_path / "outside.json"
    paper_best = config_to_dict(resolve_config("sac", "paper-best"))
    outside.write_text(json.dumps({"config": {**paper_best, "gradient_steps": 64}}))
    with pytest.raises(StudyError, match="gradient_steps=64 is outside the search space"):
        open_study(storage, "t", dataclasses.replace(settings, enqueue=(str(outside),)), {})
    assert "t" not in {s.study_name for s in optuna.get_all_study_summaries(storage)}


def test_the_summary_says_how_many_env_steps_the_pruner_saved():
    from hpo.study_files import trained_steps

    study = optuna.create_study(direction="maximize")
    study.set_user_attr("settings", {"timesteps": 20000, "seeds": [0, 1]})
    create = optuna.trial.create_trial
    study.add_trial(create(value=0.9, intermediate_values={10000: 0.5, 20000: 0.9}))
    study.add_trial(create(state=TrialState.PRUNED, value=None, intermediate_values={10000: 0.1}))
    study.add_trial(create(state=TrialState.PRUNED, value=None))  # diverged before evaluating
    study.add_trial(create(state=TrialState.FAIL, value=None, intermediate_values={10000: 0.3}))
    steps = trained_steps(study)  # the failed trial was not the pruner's doing: left out
    assert steps == {"trained": 2 * (20000 + 10000), "unpruned": 2 * 3 * 20000,
                     "pruned_at": {0: 1, 10000: 1}}  # fmt: skip
    text = summary_table(study, "ppo")
    assert "trained 60,000 env steps over their seeds, 50% of what they would have unpruned" in text
    assert "(pruned: 1 before their first evaluation, 1 at 10,000)" in text


def test_trials_csv_and_the_summary_give_the_values_a_trial_trained_with(tmp_path):
    """A point the replay cap lowered (sampled 16 gradient steps, trained 4) is recorded as it
    trained: what the trial's config says, not what TPE drew."""
    from hpo.study_files import write_trials_csv

    study = optuna.create_study(direction="maximize")
    study.set_user_attr("settings", StudySettings.for_algo("sac").to_dict())
    space = search_space(StudySettings.for_algo("sac"))
    params = {p.name: p.extremes[0] for p in space} | {"n_envs": 16, "batch_size": 256,
                                                         "gradient_steps": 16}  # fmt: skip
    distributions = {
        p.name: optuna.distributions.CategoricalDistribution(list(p.choices)) if p.choices
        else optuna.distributions.FloatDistribution(p.low, p.high, log=p.log) if not p.integer
        else optuna.distributions.IntDistribution(int(p.low), int(p.high), log=p.log)
        for p in space
    }  # fmt: skip
    config = config_to_dict(trial_config(StudySettings.for_algo("sac"), FixedTrial(params)))
    assert (config["gradient_steps"], params["gradient_steps"]) == (4, 16)
    trial = optuna.trial.create_trial(params=params, distributions=distributions, value=0.5,
                                      user_attrs={"config": config, "baseline": True})  # fmt: skip
    study.add_trial(trial)
    rows = (write_trials_csv(study, "sac", tmp_path / "trials.csv")).read_text().splitlines()
    header, row = rows[0].split(","), rows[1].split(",")
    assert row[header.index("gradient_steps")] == "4"
    assert "| gradient_steps | 4 | 4 |" in summary_table(study, "sac")


# The committed default studies, and the CPU generation each was made on (a study's float
# results are bit-reproducible on one): a study records it as ``cpu_model()`` gives it, model
# and vector flags; records from before the flags say "AMD EPYC" alone, which an AMD EPYC with
# AVX-512 also is (2026-12-21), and the PPO study's is BENCHMARKS.md's machine of 2026-12-18.
COMMITTED = {"ppo": ("hpo-default-ppo", 2), "sac": ("hpo-batched-sac", 1)}
MADE_ON = {"AMD EPYC": "AMD EPYC (avx avx2 fma)"}


@pytest.mark.slow
@pytest.mark.parametrize("algo", sorted(COMMITTED))
def test_the_first_trials_of_the_default_study_are_the_committed_studys(algo, tmp_path):
    """What the README cites is what ``python -m hpo.run`` reproduces (issue 38): the first
    trials of a fresh default study, each found in the committed study by its parameters (two
    workers take trials in either order), with the same evaluations and score on the CPU the
    study was made on, with as many cores; elsewhere the parameters alone (TPE's seeded
    draws)."""
    folder, n_trials = COMMITTED[algo]
    shutil.copytree(ROOT / "results" / folder, tmp_path / "committed",
                    ignore=shutil.ignore_patterns("validation*"))  # fmt: skip
    storage, _ = open_storage(None, tmp_path / "committed")
    committed = optuna.load_study(study_name=f"kin-panda-{algo}", storage=storage)
    settings = StudySettings.for_algo(algo)
    assert settings_match(committed.user_attrs["settings"], settings) == []
    # As the README runs it: no thread variables, so NumPy's OpenBLAS takes a thread per core
    # (this suite sets OMP_NUM_THREADS=1, and batched SAC's numbers differ with the count of
    # OpenBLAS threads: docs/runner.md, "Same seed, same numbers").
    env = {k: v for k, v in os.environ.items()
           if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}  # fmt: skip
    command = [sys.executable, "-m", "hpo.run", "--algo", algo, "--n-trials", str(n_trials),
               "--workers", "1", "--out", str(tmp_path / "fresh"), "--quiet"]  # fmt: skip
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    done_states = (TrialState.COMPLETE, TrialState.PRUNED)  # SAC's enqueued second waits
    fresh = load(tmp_path / "fresh", f"kin-panda-{algo}").get_trials(states=done_states)
    assert len(fresh) == n_trials and fresh[0].user_attrs["baseline"]
    cores = re.search(r"(\d+) cores", committed.user_attrs["machine"])
    made_on = committed.user_attrs.get("cpu", "AMD EPYC")
    made_on = MADE_ON.get(made_on, made_on)
    assert "(" in made_on, f"{folder} names no CPU generation: {made_on!r}"
    same_cpu = cpu_model() == made_on and (
        cores is not None and int(cores.group(1)) == os.cpu_count()
    )  # the same CPU generation and as many cores (OpenBLAS's threads)
    # A study made before the agents held their threads (issue 49: no "threads" on record) has
    # floats from OpenBLAS at one thread per core, which today's code never runs: its
    # parameters still hold, its values only once it is made again (issue 49 item 5).
    held = "threads" in committed.user_attrs
    finished = committed.get_trials(states=done_states)
    for trial in fresh:
        (twin,) = [t for t in finished if t.params == trial.params]
        if same_cpu and held:
            assert trial.intermediate_values == twin.intermediate_values, trial.number
            assert trial.value == twin.value, trial.number
