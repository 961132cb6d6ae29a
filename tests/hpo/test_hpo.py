"""The tuner: search spaces, the study's bookkeeping, the command end to end, workers, faults."""

import dataclasses
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import pytest
from optuna.trial import FixedTrial, TrialState

from algos.agent import NonFiniteError
from algos.config import (
    Param,
    check_space,
    config_from_dict,
    config_to_dict,
    load_config,
    save_config,
)
from algos.ppo import PPO, PPOConfig, fit_sampled
from algos.ppo import PRESETS as PPO_PRESETS
from algos.provenance import cpu_model
from algos.registry import algorithm, resolve_config
from algos.runs.run import OursRun
from algos.sac import SAC, sac_config
from algos.train import main as train_main
from hpo.journal import SEAL, complete_length
from hpo.outputs import summary_table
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
    sampler_seed,
    scored_steps,
    search_space,
    settings_match,
    trial_config,
)
from hpo.trial import objective, trial_folder
from hpo.workers import OUT_OF_TIME, TooManyFailures, TrialSlots, counted_trials, run_worker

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
TINY = ["--timesteps", "1024", "--n-evaluations", "2", "--eval-targets", "200",
        "--n-startup-trials", "2", "--seeds", "0"]  # fmt: skip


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
    steps per vector step and n_envs; every point is a valid config within the replay cap,
    which lowers gradient_steps (and the batch where one step of it is over the cap), and the
    default SAC study searches it."""
    from algos.sac import MAX_REPLAY, replay_per_env_step

    space = algorithm("sac").space("batched")
    described = {p.name: (p.choices if p.choices else (p.low, p.high)) for p in space}
    paper = dict(PAPER_SPACES["sac"])
    assert described == paper | {"batch_size": (64, 4096), "gradient_steps": (1, 16),
                                 "n_envs": (16, 32, 64, 128)}  # fmt: skip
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


def run(tmp_path, *extra):
    return main(["--out", str(tmp_path), *TINY, *extra])


def load(tmp_path, name="kin-panda-ppo"):
    storage, _ = open_storage(None, tmp_path / name)
    return optuna.load_study(study_name=name, storage=storage)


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


def test_a_journal_is_read_up_to_its_last_complete_record():
    records = b'{"op": 1}\n{"op": 2}\n'
    assert complete_length(records) == len(records)
    assert complete_length(records + b'{"op": 3, "tr') == len(records)  # cut mid-write
    assert complete_length(records + b'{"op": 3, "tr\n') == len(records)  # invalid, then \n
    assert complete_length(records + b"\x00\x00\x00") == len(records)  # a full disk's zeros
    assert complete_length(b'{"op": 1') == 0 and complete_length(b"") == 0


def test_a_torn_journal_is_repaired_and_the_rerun_completes_the_study(tmp_path, capsys):
    # The study's first sitting in a process of its own, which is gone by the rerun, as after
    # a crash (this process's own trials would look alive to the rerun).
    command = [sys.executable, "-m", "hpo.run", "--out", str(tmp_path), *TINY, "--n-trials", "3"]
    subprocess.run([*command, "--workers", "1"], check=True, capture_output=True)
    journal = tmp_path / "kin-panda-ppo" / "journal.log"
    whole = journal.read_bytes()
    journal.write_bytes(whole[:-25])  # the last record cut short, as a crash mid-write leaves it
    capsys.readouterr()
    assert run(tmp_path, "--n-trials", "3", "--workers", "1") == 0
    err = capsys.readouterr().err
    assert "last record was incomplete" in err and "torn file kept as journal.log.torn-" in err
    (torn,) = journal.parent.glob("journal.log.torn-*")
    assert torn.read_bytes() == whole[:-25]  # the torn file, as it was
    trials = load(tmp_path).get_trials()
    counted = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(counted) == 3  # exactly the study's trial count
    assert all(t.state != TrialState.RUNNING for t in trials)
    assert run(tmp_path, "--n-trials", "3", "--workers", "1") == 0  # readable from then on
    assert "incomplete" not in capsys.readouterr().err
    assert len(list(journal.parent.glob("journal.log.torn-*"))) == 1


def test_a_record_torn_while_workers_live_is_sealed_skipped_and_the_study_goes_on(tmp_path, capsys):
    """Issue 37.3: a third writer dies mid-append under the lock. The live workers' next
    appends start on a new line (the torn one sealed), their reads skip it saying so once, and
    every later opening reads the whole study."""
    path = tmp_path / "journal.log"
    workers = [open_storage(str(path), tmp_path)[0] for _ in range(2)]
    studies = [optuna.create_study(study_name="s", storage=workers[0])]
    studies.append(optuna.load_study(study_name="s", storage=workers[1]))
    studies[0].optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=2)
    record = path.read_bytes().splitlines(keepends=True)[-1]
    torn = len(path.read_bytes().splitlines()) + 1  # the torn line's number
    with path.open("ab") as handle:  # a writer killed 40 bytes into its record
        handle.write(record[:40])
    capsys.readouterr()
    for study in studies * 2:  # both live workers go on, in turn
        study.optimize(lambda t: t.suggest_float("x", 0, 1), n_trials=1)
    err = capsys.readouterr().err
    said = f"journal.log line {torn}: a record torn by a writer that died mid-append; skipped"
    assert err.count(said) == 2, err  # once by each worker
    lines = path.read_bytes().splitlines()
    assert lines[torn - 1] == record[:40] + SEAL  # sealed on its own line, the next apart
    assert all(json.loads(line) for i, line in enumerate(lines) if i != torn - 1)
    fresh = optuna.load_study(study_name="s", storage=open_storage(str(path), tmp_path)[0])
    values = [t.value for t in fresh.get_trials()]
    assert len(values) == 6 and all(v is not None for v in values)
    assert values == [t.value for t in studies[0].get_trials()]


def test_a_damaged_middle_record_is_refused_by_line_and_cut_keeps_the_trials_before(
    tmp_path, capsys
):
    """Issue 37.3: a record damaged in a finished journal is one line naming journal.log and
    its line, nothing changed; ``python -m hpo.storage cut`` keeps every trial before it and
    the rerun completes the study."""
    # The first sitting in a process of its own, gone by the rerun: the trial the cut leaves
    # running is then a dead worker's (this process's own would look alive).
    command = [sys.executable, "-m", "hpo.run", "--out", str(tmp_path), *TINY, "--n-trials", "3"]
    subprocess.run([*command, "--workers", "1"], check=True, capture_output=True)
    journal = tmp_path / "kin-panda-ppo" / "journal.log"
    lines = journal.read_bytes().splitlines(keepends=True)
    before = [(t.number, t.value) for t in load(tmp_path).get_trials()]
    finished = [i for i, line in enumerate(lines) if b'"state":1' in line]  # trials complete
    damaged = finished[1] + 1  # the second trial's end: its state record, 1-based
    lines[damaged - 1] = lines[damaged - 1].replace(b'"state":1', b'"state"!1')
    journal.write_bytes(b"".join(lines))
    damaged_bytes = journal.read_bytes()
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        run(tmp_path, "--n-trials", "3", "--workers", "1")
    assert exit_info.value.code == 2
    (err,) = [line for line in capsys.readouterr().err.splitlines() if "error:" in line]
    assert f"journal.log line {damaged:,} is not a journal record" in err
    assert "python -m hpo.storage cut" in err
    assert journal.read_bytes() == damaged_bytes  # nothing changed
    # The command the error names, as a user runs it (until 2026-12-21 it stopped with a
    # NameError run this way: its main ran before the functions below it were defined).
    cut = subprocess.run([sys.executable, "-m", "hpo.storage", "cut", str(journal)],
                         capture_output=True, text=True)  # fmt: skip
    assert cut.returncode == 0, cut.stderr
    assert f"cut to its {damaged - 1:,} records before the damage" in cut.stdout
    (copy,) = journal.parent.glob("journal.log.damaged-*")
    assert copy.read_bytes() == damaged_bytes
    assert run(tmp_path, "--n-trials", "3", "--workers", "1") == 0
    trials = load(tmp_path).get_trials()
    assert [(t.number, t.value) for t in trials[:1]] == before[:1]  # the trial before, kept
    counted = [t for t in trials if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(counted) == 3


def test_a_sigint_in_the_held_block_is_raised_once_the_block_ends():
    """What a stopped trial's record is written under: a SIGINT that arrives (or whose handler
    runs) inside ``sigint_held`` does not cut the block short; it is raised after it."""
    import os
    import signal

    from hpo.workers import sigint_held

    written = []
    with pytest.raises(KeyboardInterrupt), sigint_held():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)  # Python runs the handler here, between bytecodes
        written.append("FAIL")
        written.append("requeued")
    assert written == ["FAIL", "requeued"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_ctrl_c_of_two_workers_loses_no_trial(tmp_path):
    """Issue 37.9: Ctrl-C (SIGINT to the whole process group, as a terminal sends it) while
    two workers run trials. Every stopped trial ends FAIL with its reason, its config is
    enqueued again and runs first in the rerun, which completes the study's count."""
    import os
    import signal

    command = [sys.executable, "-m", "hpo.run", "--out", str(tmp_path), "--timesteps", "8192",
               "--n-evaluations", "2", "--eval-targets", "200", "--n-startup-trials", "2",
               "--seeds", "0", "--n-trials", "6", "--workers", "2"]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               start_new_session=True)  # fmt: skip
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.5)
        try:
            running = load(tmp_path).get_trials(states=(TrialState.RUNNING,))
        except KeyError:  # the study is not made yet
            continue
        if len(running) == 2:
            break
    time.sleep(1.0)
    os.killpg(process.pid, signal.SIGINT)
    assert process.wait(timeout=300) == 130
    trials = load(tmp_path).get_trials()
    stopped = [t for t in trials if t.state in (TrialState.FAIL, TrialState.RUNNING)]
    assert len(stopped) == 2, [(t.number, t.state) for t in trials]
    # A worker stopped mid-trial records it (FAIL, the reason, its config enqueued); one
    # stopped before it could (as it created the trial) leaves it running, to be reaped.
    rerun = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    after = {t.number: t for t in load(tmp_path).get_trials()}
    for t in stopped:
        assert after[t.number].state == TrialState.FAIL
        assert after[t.number].user_attrs.get("fail_reason"), t.number
    counted = [t for t in after.values() if t.state in (TrialState.COMPLETE, TrialState.PRUNED)]
    assert len(counted) == 6
    ran_again = {t.user_attrs.get("requeued_from") for t in counted}
    assert {t.number for t in stopped} <= ran_again  # each stopped config ran to the end


def test_a_dead_workers_trial_is_failed_with_its_reason_and_its_config_runs_again(tmp_path):
    """A trial left running by a worker that died before it could say so (SIGKILL, or Ctrl-C
    while it was being created) is failed with the reason on its own record and requeued."""
    from hpo.workers import reap_dead_workers

    study = optuna.create_study(storage=open_storage(None, tmp_path)[0], study_name="s")
    trial = study.ask({"x": optuna.distributions.FloatDistribution(0, 1)})
    trial.set_user_attr("worker", f"{socket.gethostname()}:{2**22 + 12345}")  # no such pid
    assert reap_dead_workers(study) == [trial.number]
    (failed,) = study.get_trials(states=(TrialState.FAIL,))
    assert "died" in failed.user_attrs["fail_reason"]
    (waiting,) = study.get_trials(states=(TrialState.WAITING,))
    assert waiting.user_attrs["requeued_from"] == trial.number
    assert waiting.system_attrs["fixed_params"] == failed.params


def test_rerun_resumes_to_the_new_total_and_same_seed_same_study(tmp_path):
    RANDOM = ["--n-startup-trials", "10"]  # every trial drawn by the seeded random sampler
    run(tmp_path / "a", "--n-trials", "3", "--workers", "1", *RANDOM)
    first = [(t.params, t.value) for t in load(tmp_path / "a").get_trials()]
    run(tmp_path / "a", "--n-trials", "5", "--workers", "1", *RANDOM)
    sittings = load(tmp_path / "a").user_attrs["sittings"]  # each command's wall time
    assert len(sittings) == 2 and all(s["wall_s"] > 0 and not s["interrupted"] for s in sittings)
    assert "over 2 sitting(s)" in (tmp_path / "a" / "kin-panda-ppo" / "summary.md").read_text()
    after = load(tmp_path / "a").get_trials()
    assert len(after) == 5 and [(t.params, t.value) for t in after[:3]] == first
    # the second sitting's sampler is seeded apart from the first's: no config drawn twice
    assert len({json.dumps(t.params, sort_keys=True) for t in after}) == 5
    run(tmp_path / "b", "--n-trials", "3", "--workers", "1", *RANDOM)
    assert [(t.params, t.value) for t in load(tmp_path / "b").get_trials()] == first


def test_time_budgets_are_parsed_with_their_unit_and_bad_ones_named():
    assert parse_hours("4") == parse_hours("4h") == parse_hours("240m") == 4.0
    assert parse_hours("none") is None and parse_hours("0") is None
    for bad in ("-1", "nan", "4d", "", "inf"):
        with pytest.raises(ValueError, match="--time-budget"):
            parse_hours(bad)


def test_the_time_budget_stops_the_study_and_a_larger_one_resumes_it(tmp_path, capsys):
    # two workers (the spawned one has its own timer), trials far longer than a 3.6-second
    # budget (about 15 s each): stopped at the budget, not run to their end
    long = ["--timesteps", "60000", "--n-trials", "3", "--workers", "2"]
    start = time.perf_counter()
    assert run(tmp_path, *long, "--time-budget", "0.001h") == 0
    assert time.perf_counter() - start < 60
    study = load(tmp_path)
    stopped = [t for t in study.trials if t.user_attrs.get("fail_reason") == OUT_OF_TIME]
    assert 1 <= len(stopped) <= 2 and all(t.state == TrialState.FAIL for t in stopped)
    queued = [t for t in study.trials if t.state == TrialState.WAITING]
    assert len(study.trials) == len(stopped) + len(queued)  # no other trial started
    # every stopped config is queued again, the baseline keeping its mark (so the next
    # sitting's ensure_baseline finds it waiting and queues no second copy); in the order the
    # two workers stopped, which under load need not be the trials' own
    queued.sort(key=lambda t: t.user_attrs["requeued_from"])
    assert [t.system_attrs["fixed_params"] for t in queued] == [t.params for t in stopped]
    assert [t.user_attrs["requeued_from"] for t in queued] == [t.number for t in stopped]
    baselines = [t.user_attrs.get("baseline", False) for t in stopped]
    assert [t.user_attrs.get("baseline", False) for t in queued] == baselines
    (sitting,) = study.user_attrs["sittings"]
    assert sitting["out_of_time"] and sitting["wall_s"] < 60
    assert "time budget (3.6 s over every sitting) is spent" in capsys.readouterr().err
    summary = (tmp_path / "kin-panda-ppo" / "summary.md").read_text()
    assert "Time budget 3.6 s: spent, the study stopped there." in summary
    assert f"{len(stopped)} of the failed were stopped by Ctrl-C or the time budget" in summary
    # spent: a rerun trains nothing and says so
    assert run(tmp_path, *long, "--time-budget", "0.001h") == 0
    trials = load(tmp_path).trials
    ran = [t for t in trials if t.state != TrialState.WAITING]
    assert len(ran) == len(stopped)
    queue = [t for t in trials if t.state == TrialState.WAITING]  # with the baseline now
    assert any(t.user_attrs.get("baseline") for t in queue)
    assert "of its 3.6 s budget spent" in capsys.readouterr().out
    # a larger budget (8 s more than the first sitting took: its wall time includes the spawned
    # worker's start, which can outlast the budget): the queued configs run first, stopped at
    # the new budget; those do not count towards the failure limit (3)
    more = (sitting["wall_s"] + 8) / 3600
    assert run(tmp_path, *long, "--time-budget", f"{more}h") == 0
    trials = load(tmp_path).trials
    again = [t for t in trials if t.number >= len(stopped) and t.state != TrialState.WAITING]
    assert again and again[0].number == queue[0].number  # the queue's head ran first
    assert all(t.user_attrs.get("fail_reason") == OUT_OF_TIME for t in again)
    assert len(load(tmp_path).user_attrs["sittings"]) == 2


def test_the_time_budget_stops_a_trial_run_outside_the_main_thread(tmp_path):
    """The budget stops a trial cooperatively, at the agents' next callback, so a worker in a
    thread (where no signal is delivered) stops at the deadline too, its config queued again."""
    settings = StudySettings(timesteps=200_000, n_evaluations=1, eval_targets=100)
    storage, _ = open_storage(None, tmp_path)
    study = open_study(storage, "s", settings, {})
    ran: list[int] = []
    start = time.perf_counter()
    deadline = time.time() + 2

    def work() -> None:
        ran.append(run_worker(study, settings, 2, tmp_path / "lock", deadline=deadline))

    worker = threading.Thread(target=work)
    worker.start()
    worker.join(timeout=120)
    assert not worker.is_alive() and ran == [0]  # stopped, not counted as run
    assert time.perf_counter() - start < 30  # 200K PPO steps take over a minute here
    (stopped, queued) = study.get_trials()
    assert stopped.state == TrialState.FAIL and stopped.user_attrs["fail_reason"] == OUT_OF_TIME
    assert queued.state == TrialState.WAITING and queued.user_attrs["requeued_from"] == 0


def test_a_resumed_sittings_samplers_are_seeded_apart_from_every_earlier_one():
    settings = StudySettings(sampler_seed=7)
    assert [sampler_seed(settings, w) for w in (0, 1)] == [7, 8]  # a new study: as before
    resumed = {sampler_seed(settings, w, stored) for w in (0, 1) for stored in (6, 8, 40)}
    assert len(resumed) == 6 and not resumed & {7, 8}
    assert sampler_seed(settings, 1, 6) == sampler_seed(StudySettings(sampler_seed=7), 1, 6)


def test_two_workers_reach_the_total_with_no_trial_lost_or_run_twice(tmp_path, capfd):
    # trials long enough that the spawned worker is up before the first one has taken them all
    assert run(tmp_path, "--n-trials", "6", "--workers", "2", "--pruner", "none",
               "--timesteps", "4096", "--quiet") == 0  # fmt: skip
    printed = capfd.readouterr()  # --quiet: no progress bar, in either worker (a notebook's page)
    assert printed.err == "" and "| **score (success)** |" in printed.out
    trials = load(tmp_path).get_trials()
    assert len(trials) == 6
    assert all(t.state == TrialState.COMPLETE for t in trials)
    assert sorted(t.number for t in trials) == list(range(6))
    assert len({json.dumps(t.params, sort_keys=True) for t in trials}) == 6
    assert len({t.user_attrs["worker"] for t in trials}) == 2  # both workers took trials


def test_a_diverging_trial_is_pruned_with_its_reason_and_the_study_completes(tmp_path, monkeypatch):
    settings = StudySettings(timesteps=512, n_evaluations=1, eval_targets=100)
    storage, _ = open_storage(None, tmp_path)
    study = open_study(storage, "s", settings, {})
    real = __import__("hpo.trial", fromlist=["objective"]).objective

    def objective(trial, settings, *resume):
        if trial.number == 1:
            raise NonFiniteError("policy loss", 3)
        return real(trial, settings, *resume)

    monkeypatch.setattr("hpo.workers.objective", objective)
    assert run_worker(study, settings, 3, tmp_path / "lock") == 3  # it holds its slot
    states = [t.state for t in study.get_trials()]
    assert states == [TrialState.COMPLETE, TrialState.PRUNED, TrialState.COMPLETE]
    reason = study.trials[1].user_attrs["pruned_reason"]
    assert reason.startswith("diverged: ") and "non-finite policy loss" in reason


def test_a_study_whose_every_trial_fails_stops(tmp_path, monkeypatch):
    settings = StudySettings(timesteps=512, n_evaluations=1, eval_targets=100)
    storage, _ = open_storage(None, tmp_path)
    study = open_study(storage, "s", settings, {})

    def objective(trial, settings, *resume):
        raise RuntimeError("a bug, not a config")

    monkeypatch.setattr("hpo.workers.objective", objective)
    with pytest.raises(TooManyFailures, match="3 trials failed"):
        run_worker(study, settings, 3, tmp_path / "lock")
    assert len(study.trials) == 3 and "a bug" in study.trials[0].user_attrs["fail_reason"]


def test_a_stale_trial_is_run_again_by_requeue_up_to_its_retries():
    """The database heartbeat's stale-trial callback is the study's one re-run mechanism
    (``requeue``): the reason on the study's record, the config enqueued again with a link to
    the stopped trial and none of its attributes, up to ``--retry-stale`` times in a row."""
    from hpo.study import StaleTrialRequeue

    study = optuna.create_study()
    first = study.ask({"gamma": optuna.distributions.FloatDistribution(0.9, 0.999)})
    first.set_user_attr("worker", "elsewhere:1")
    study.tell(first, state=TrialState.FAIL)
    retry = StaleTrialRequeue(max_retry=1)
    retry(study, study.trials[0])
    waiting = study.get_trials(states=(TrialState.WAITING,))
    assert len(waiting) == 1
    assert waiting[0].user_attrs == {"requeued_from": 0, "stale_retries": 1}
    assert waiting[0].system_attrs["fixed_params"] == study.trials[0].params
    again = study.ask()
    assert again.suggest_float("gamma", 0.9, 0.999) == study.trials[0].params["gamma"]
    study.tell(again, state=TrialState.FAIL)
    retry(study, study.trials[again.number])  # stale again: its one retry is spent
    assert not study.get_trials(states=(TrialState.WAITING,))
    assert sorted(study.user_attrs["dead_worker_trials"]) == ["0", str(again.number)]
    StaleTrialRequeue(max_retry=0)(study, study.trials[0])
    assert not study.get_trials(states=(TrialState.WAITING,))


def test_a_dead_workers_trial_is_failed_and_its_slot_run_again(tmp_path):
    settings = StudySettings(timesteps=512, n_evaluations=1, eval_targets=100)
    storage, _ = open_storage(None, tmp_path)
    study = open_study(storage, "s", settings, {})
    dead = subprocess.Popen(["true"])
    dead.wait()
    orphan = study.ask()
    orphan.set_user_attr("worker", f"{socket.gethostname()}:{dead.pid}")
    assert counted_trials(study) == 1
    slots = TrialSlots(study, 2, tmp_path / "lock")
    trial = slots.next()
    assert study.trials[0].state == TrialState.FAIL
    assert "died" in study.user_attrs["dead_worker_trials"]["0"]
    assert trial is not None and counted_trials(study) == 1  # the orphan no longer counts


def test_messages_point_the_right_way(tmp_path, capsys):
    """Issue 38.7: a study past --n-trials, a sub-hour budget, a run past its target, and
    --help without a doubled default or a measurement date."""
    from algos.runs.run import RunJob, progress_line
    from hpo.outputs import budget_text
    from hpo.run import build_parser

    assert run(tmp_path, "--n-trials", "2", "--workers", "1") == 0
    capsys.readouterr()
    assert run(tmp_path, "--n-trials", "1", "--workers", "1") == 0
    out = capsys.readouterr().out
    assert "2 trials done, 1 asked for: nothing to run" in out and "2 of 1" not in out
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


def test_a_trial_is_not_evaluated_before_it_has_learned_and_scores_its_last_evaluations():
    settings = StudySettings.for_algo("sac", timesteps=20_000)  # evaluations at 5K ... 20K
    late = resolve_config("sac", "paper-best")  # learning_starts 7,126
    assert scored_steps(settings, late) == [10_000, 15_000, 20_000]
    assert scored_steps(settings, resolve_config("sac", "sb3")) == [5_000, 10_000, 15_000, 20_000]
    # the score window is evaluated whatever learning_starts is
    assert scored_steps(settings, dataclasses.replace(late, learning_starts=19_000)) == [
        15_000, 20_000]  # fmt: skip
    ppo = StudySettings(timesteps=2048, n_evaluations=4, eval_targets=200, seeds=(0,),
                        score_last=2, pruner="none")  # fmt: skip
    study = optuna.create_study(direction="maximize")
    study.enqueue_trial(baseline_params(ppo))
    trial = study.ask()
    value = objective(trial, ppo)
    steps = study.trials[0].intermediate_values
    assert sorted(steps) == [512, 1024, 1536, 2048]
    assert value == pytest.approx((steps[1536] + steps[2048]) / 2)


def test_the_reward_metric_scores_the_training_episodes_mean_reward():
    ppo = StudySettings(timesteps=1024, n_evaluations=2, eval_targets=200, seeds=(0,),
                        pruner="none", metric="reward")  # fmt: skip
    study = optuna.create_study(direction="maximize")
    study.enqueue_trial(baseline_params(ppo))
    value = objective(study.ask(), ppo)
    config = trial_config(ppo, FixedTrial(baseline_params(ppo)))
    alone = PPO(dataclasses.replace(config, seed=0), env="KinPandaReach-v0")
    rows = []
    alone.learn(1024, callback=lambda agent, metrics: rows.append(metrics["ep_rew_mean"]))
    assert value == rows[-1] and value < 0  # SB3's ep_rew_mean at the end: a negative distance


def _sac_trial(tmp_path: Path) -> tuple[StudySettings, dict]:
    """A small SAC study's settings (4,000 steps, evaluated at 2K and 4K) and one point."""
    save_config(sac_config("paper-default", net_arch=(32, 32)), tmp_path / "base.json")
    base = str(tmp_path / "base.json")
    settings = StudySettings(algo="sac", base=base, timesteps=4000, n_evaluations=2,
                             eval_targets=100, seeds=(0,), pruner="none")  # fmt: skip
    point = {"buffer_size": 1000, "learning_starts": 100, "batch_size": 16, "tau": 0.005,
             "gamma": 0.99, "learning_rate": 3e-4, "ent_coef": 0.1,
             "target_update_interval": 1, "gradient_steps": 1, "use_sde": False}  # fmt: skip
    return settings, point


def _one_trial(settings: StudySettings, point: dict, *resume: Any) -> tuple[float, dict, Any]:
    study = optuna.create_study(direction="maximize")
    study.enqueue_trial(point)
    trial = study.ask()
    value = objective(trial, settings, *resume)
    return value, study.trials[0].intermediate_values, study.trials[0].user_attrs


def test_a_trial_stopped_mid_training_goes_on_from_its_resume_point_to_the_same_score(
    tmp_path, monkeypatch
):
    settings, point = _sac_trial(tmp_path)
    value, steps, _ = _one_trial(settings, point)  # uninterrupted, no resume points
    folder = tmp_path / "resume"
    real = OursRun.record

    def stop_at_3000(self, agent, metrics):  # a Ctrl-C just after the point between 2K and 4K
        real(self, agent, metrics)
        if agent.num_timesteps == 3000:
            raise KeyboardInterrupt

    monkeypatch.setattr(OursRun, "record", stop_at_3000)
    with pytest.raises(KeyboardInterrupt):
        _one_trial(settings, point, folder, 1000)
    (kept,) = folder.iterdir()  # the trial's runs, keyed by its config
    run = kept / "seed_0"
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["resume.pt", "step_2000.pt"]
    assert sorted(p.name for p in (run / "eval").iterdir()) == ["step_2000.json"]
    monkeypatch.setattr(OursRun, "record", real)
    learned = []
    monkeypatch.setattr("algos.sac.SAC._train", _counting(learned, SAC._train))
    again, again_steps, attrs = _one_trial(settings, point, folder, 1000)
    assert attrs["resumed"] == {"0": 3000}
    assert sum(learned) == 1000  # only 3K -> 4K trained again
    assert again == value and again_steps == steps  # bit for bit the uninterrupted trial
    assert not folder.exists() or not any(folder.iterdir())  # removed once the trial ended


def test_a_stopped_trials_config_runs_again_from_its_points_and_the_summary_says_so(
    tmp_path, monkeypatch
):
    settings, point = _sac_trial(tmp_path)
    storage, _ = open_storage(None, tmp_path / "study")
    study = open_study(storage, "s", settings, {})
    study.enqueue_trial(point)  # a sampled config, as far as requeue is concerned
    real = OursRun.record

    def ctrl_c_at_3000(self, agent, metrics):
        real(self, agent, metrics)
        if agent.num_timesteps == 3000:
            raise KeyboardInterrupt

    monkeypatch.setattr(OursRun, "record", ctrl_c_at_3000)
    resume = {"resume_folder": tmp_path / "study" / "resume", "save_every": 1000}
    with pytest.raises(KeyboardInterrupt):
        run_worker(study, settings, 1, tmp_path / "lock", **resume)
    monkeypatch.setattr(OursRun, "record", real)
    assert run_worker(study, settings, 1, tmp_path / "lock", **resume) == 1
    stopped, again = study.trials
    assert stopped.state == TrialState.FAIL and again.state == TrialState.COMPLETE
    assert again.params == stopped.params and again.user_attrs["resumed"] == {"0": 3000}
    assert "Trials 1 went on from the resume points" in summary_table(study, "sac")


def _counting(calls: list, train: Any) -> Any:
    def counted(self, gradient_steps):
        calls.append(gradient_steps)
        return train(self, gradient_steps)

    return counted


@pytest.mark.parametrize(
    ("args", "folder", "every"),
    [(["--algo", "sac"], "resume", 2000), (["--algo", "ppo"], None, 0),
     (["--algo", "ppo", "--resume-every", "1k"], "resume", 1000)],
)  # fmt: skip
def test_the_sac_study_keeps_resume_points_by_default(tmp_path, monkeypatch, args, folder, every):
    seen = {}

    def worker(*positional, resume_folder=None, save_every=0, **rest):
        seen.update(resume_folder=resume_folder, save_every=save_every)
        return 0

    monkeypatch.setattr("hpo.sitting.run_worker", worker)
    assert run(tmp_path, *args, "--workers", "1", "--n-trials", "1") == 0
    study = tmp_path / f"kin-panda-{args[1]}"
    assert seen == {"resume_folder": folder and study / folder, "save_every": every}


def test_a_bad_resume_interval_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        run(tmp_path, "--resume-every", "-5")
    assert "--resume-every" in capsys.readouterr().err


def test_a_trial_goes_on_from_its_runs_valid_points_only(tmp_path, capfd):
    """A damaged point is set aside, and a point past a rung with neither its checkpoint nor
    its evaluation is passed over: the trial still scores what a fresh one does."""
    settings, point = _sac_trial(tmp_path)
    value, steps, _ = _one_trial(settings, point)
    config = trial_config(settings, FixedTrial(point))
    run = trial_folder(tmp_path / "resume", config) / "seed_0"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "step_2000.pt").write_bytes(b"not a checkpoint")
    agent = SAC(dataclasses.replace(config, seed=0), env="KinPandaReach-v0")
    agent.learn(3000)
    agent.save(run / "checkpoints" / "resume.pt", **agent.resume_options)  # past 2K, unevaluated
    again, again_steps, attrs = _one_trial(settings, point, tmp_path / "resume", 1000)
    err = capfd.readouterr().err
    assert "step_2000.pt.damaged" in err and "going on from an earlier point" in err
    assert "resumed" not in attrs  # from step 0
    assert again == value and again_steps == steps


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
    from hpo.outputs import summary_table, trained_steps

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
    from hpo.outputs import summary_table, write_trials_csv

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
# results are bit-reproducible on one): their records predate the flags in ``cpu_model()``
# and say "AMD EPYC" alone, which an AMD EPYC with AVX-512 also is (2026-12-21); the flags
# are BENCHMARKS.md's for the machine of 2026-12-18 that made both.
COMMITTED = {"ppo": ("hpo-default-ppo", 2), "sac": ("hpo-batched-sac", 1)}
MADE_ON = "AMD EPYC (avx avx2 fma)"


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
    assert committed.user_attrs.get("cpu", "AMD EPYC") == "AMD EPYC"  # as MADE_ON says
    same_cpu = cpu_model() == MADE_ON and (
        cores is not None and int(cores.group(1)) == os.cpu_count()
    )  # the same CPU generation and as many cores (OpenBLAS's threads)
    finished = committed.get_trials(states=done_states)
    for trial in fresh:
        (twin,) = [t for t in finished if t.params == trial.params]
        if same_cpu:
            assert trial.intermediate_values == twin.intermediate_values, trial.number
            assert trial.value == twin.value, trial.number
