"""Validation of a study's best trials at the horizon: the pick, the outputs, resume, kills."""

import functools
import json
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import optuna
import pytest

from algos.core.config import load_config
from algos.ppo import PRESETS as PPO_PRESETS
from algos.ppo import PPOConfig
from algos.runs.folder import training_wall_s
from hpo import validate as validation
from hpo.run import main as run_main
from hpo.storage import open_storage
from hpo.validate import main
from hpo.validated_pick import RULE, choose, falls, top_trials, validation_table, worst_lower_bound

TINY_STUDY = ["--timesteps", "1024", "--n-evaluations", "2", "--eval-targets", "200",
              "--n-startup-trials", "2", "--seeds", "0", "--workers", "1"]  # fmt: skip
TINY_VALIDATION = ["--top-k", "2", "--seeds", "5,6", "--timesteps", "1024",
                   "--checkpoints", "512,1024", "--eval-targets", "200", "--jobs", "1"]  # fmt: skip


def cell(mean, low, high, n=3):
    return {"n": n, "mean": mean, "ci_low": low, "ci_high": high}


def test_the_pick_is_the_best_worst_checkpoint_not_the_best_study_score():
    peaks_then_falls = {"trial": 3, "score": 0.91, "success": {
        "20000": cell(0.90, 0.88, 0.92), "50000": cell(0.60, 0.40, 0.80),
        "100000": cell(0.40, 0.20, 0.60)}}  # fmt: skip
    steady = {"trial": 7, "score": 0.86, "success": {
        "20000": cell(0.85, 0.83, 0.87), "50000": cell(0.86, 0.84, 0.88),
        "100000": cell(0.87, 0.86, 0.88)}}  # fmt: skip
    unsteady = {"trial": 9, "score": 0.88, "success": {
        "20000": cell(0.88, 0.50, 1.00), "50000": cell(0.89, 0.60, 1.00),
        "100000": cell(0.90, 0.70, 1.00)}}  # fmt: skip
    assert choose([peaks_then_falls, steady, unsteady])["trial"] == 7
    assert falls(peaks_then_falls["success"]) and not falls(steady["success"])
    # a dip within the seeds' spread is not a fall (the committed PPO study's trial 140)
    dip = {"20000": cell(0.9029, 0.8999, 0.9058), "100000": cell(0.8920, 0.8736, 0.9104)}
    assert not falls(dip)
    assert worst_lower_bound(steady["success"]) == 0.83
    # one seed: no interval, the means decide; a tie goes to the study's score
    one = {"20000": cell(0.5, 0.5, 0.5, n=1)}
    assert worst_lower_bound(one) == 0.5
    tied = [{"trial": 1, "score": 0.2, "success": one}, {"trial": 2, "score": 0.3, "success": one}]
    assert choose(tied)["trial"] == 2


def test_one_seed_makes_no_interval_and_no_claim_that_a_trial_falls():
    """Issue 50 item 9: one seed printed "5.60 [5.60, 5.60]" and "falls later: yes"."""
    one_seed = {"1500": cell(0.06, 0.06, 0.06, n=1), "3000": cell(0.02, 0.02, 0.02, n=1)}
    assert falls(one_seed) is None
    record = {"checkpoints": [1500, 3000], "seeds": [100], "timesteps": 3000,
              "eval_targets": 500, "study_budget": 3000, "chosen": 4, "study_best": 4,
              "rule": RULE, "rows": [{"trial": 4, "known": None, "score": 0.05,
                                      "success": one_seed, "worst_lower_bound": 0.02,
                                      "falls": falls(one_seed)}]}  # fmt: skip
    table = validation_table(record)
    (row,) = [line for line in table.splitlines() if line.startswith("| **4")]
    assert "| 6.00 | 2.00 |" in row and "[" not in row and row.endswith("| needs 2 seeds |")
    assert "One seed: no interval" in table


def load(folder):
    storage, _ = open_storage(None, folder)
    return optuna.load_study(study_name=folder.name, storage=storage)


@pytest.fixture(scope="module")
def tiny_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("hpo")
    assert run_main(["--out", str(out), *TINY_STUDY, "--n-trials", "4"]) == 0
    return out / "kin-panda-ppo"


@pytest.mark.slow
def test_validation_end_to_end_outputs_and_resume(tiny_study, tmp_path, capsys):
    folder = tmp_path / "kin-panda-ppo"
    subprocess.run(["cp", "-r", str(tiny_study), str(folder)], check=True)
    study = load(folder)
    assert main([str(folder), *TINY_VALIDATION]) == 0
    out = capsys.readouterr().out
    record = json.loads((folder / "validation.json").read_text())
    validated = [t.number for t in top_trials(study, 2)]
    assert [r["trial"] for r in record["rows"]] == validated
    assert record["study_best"] == study.best_trial.number and record["seeds"] == [5, 6]
    chosen = next(r for r in record["rows"] if r["trial"] == record["chosen"])
    assert chosen == choose(record["rows"])
    # best_config.json is the validated pick and loads in algos.train; the study's own best kept
    best = json.loads((folder / "best_config.json").read_text())
    assert best["trial"] == record["chosen"] and best["validation"]["seeds"] == [5, 6]
    loaded = load_config(PPOConfig, folder / "best_config.json", PPO_PRESETS)
    assert loaded.n_steps == study.trials[record["chosen"]].params["n_steps"]
    own = json.loads((folder / "study_best_config.json").read_text())
    assert own["trial"] == study.best_trial.number
    summary = (folder / "summary.md").read_text()
    assert "## Validation at the horizon" in summary and "| trial | study score (%) |" in summary
    assert (
        record["training_s"] > 0
        and "the runs' wall times summed, each over all its sittings" in summary
    )
    assert "## Validation at the horizon" in out
    runs = sorted(folder.glob("validation/trial_*/seed_*/result.json"))
    assert len(runs) == 4  # 2 trials x 2 seeds
    for result in runs:
        evaluations = json.loads(result.read_text())["evaluations"]
        assert [e["checkpoint"] for e in evaluations] == [512, 1024]
    stamps = [r.stat().st_mtime_ns for r in runs]
    # a rerun trains nothing and writes the same pick
    assert main([str(folder), *TINY_VALIDATION]) == 0
    assert "4 of 4 runs complete" in capsys.readouterr().out
    assert [r.stat().st_mtime_ns for r in runs] == stamps
    assert json.loads((folder / "validation.json").read_text()) == record
    # the study's outputs, rewritten by a rerun of hpo.run, keep the validated pick and table
    assert run_main(["--out", str(tmp_path), *TINY_STUDY, "--n-trials", "4"]) == 0
    assert json.loads((folder / "best_config.json").read_text())["trial"] == record["chosen"]
    assert "## Validation at the horizon" in (folder / "summary.md").read_text()


def test_a_moved_study_folder_resumes_its_validation(tiny_study, tmp_path, capsys):
    folder = tmp_path / "kin-panda-ppo"
    subprocess.run(["cp", "-r", str(tiny_study), str(folder)], check=True)
    assert main([str(folder), *TINY_VALIDATION]) == 0
    moved = tmp_path / "elsewhere" / "kin-panda-ppo"  # its config files now at another path
    moved.parent.mkdir()
    folder.rename(moved)
    capsys.readouterr()
    assert main([str(moved), *TINY_VALIDATION]) == 0
    assert "4 of 4 runs complete" in capsys.readouterr().out  # read back, nothing retrained


def test_bad_validation_requests_are_refused_before_anything_is_written(tiny_study, capsys):
    before = sorted(p.name for p in tiny_study.iterdir())
    for args, message in [
        (["--seeds", "0,5"], "--seeds [0]: the study trains on them"),
        (["--top-k", "0"], "--top-k=0"),
        (["--timesteps", "1e3,2e3"], "one number"),
        # issue 37.4: refused before validation_configs/ is written
        (["--jobs", "0"], "--jobs=0: must be >= 1"),
        (["--eval-targets", "0"], "--eval-targets"),
        (["--checkpoints", "200000"], "each must be in 1..100000"),
        (["--save-every", "-1"], "--save-every=-1: must be >= 0"),
        (["--stack-seeds", "0"], "--stack-seeds=0"),
        (["--seeds", "7-100000000"], "at most 100,000"),
        (["--set", "learn_ent_coef=true"], "--set: unknown PPOConfig field(s) ['learn_ent_coef']"),
        (["--set", "n_envs=2,4"], "--set 'n_envs=2,4': one value"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            main([str(tiny_study), *args])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err, args
    with pytest.raises(SystemExit):  # issue 38.7: say what the folder is, or that it is not
        main([str(tiny_study.parent / "nowhere")])
    assert "nowhere does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([str(tiny_study.parent)])
    assert "is not a study folder (it holds no journal.log" in capsys.readouterr().err
    assert sorted(p.name for p in tiny_study.iterdir()) == before


def test_corrupt_validation_records_are_named(tiny_study, tmp_path, capsys):
    """Issue 37.7: a corrupt validation/experiment.json or validation.json is one line naming
    the file and what to do; nothing else is changed."""
    folder = tmp_path / "kin-panda-ppo"
    subprocess.run(["cp", "-r", str(tiny_study), str(folder)], check=True)
    assert main([str(folder), *TINY_VALIDATION]) == 0
    (folder / "validation" / "experiment.json").write_text("{not json")
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        main([str(folder), *TINY_VALIDATION])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2
    assert "validation/experiment.json: not readable JSON" in err and "move" in err
    from hpo.study_files import write_outputs

    (folder / "validation.json").write_text("{not json")
    write_outputs(load(folder), "ppo", folder)  # the study's outputs: written without it
    err = capsys.readouterr().err
    assert "validation.json: not readable JSON" in err and "rerun hpo.validate" in err


def test_a_validation_of_another_top_k_is_refused(tiny_study, tmp_path, capsys):
    folder = tmp_path / "kin-panda-ppo"
    subprocess.run(["cp", "-r", str(tiny_study), str(folder)], check=True)
    small = ["--seeds", "5", "--timesteps", "512", "--checkpoints", "512", "--eval-targets",
             "100", "--jobs", "1"]  # fmt: skip
    assert main([str(folder), "--top-k", "1", *small]) == 0
    with pytest.raises(SystemExit) as exit_info:
        main([str(folder), "--top-k", "2", *small])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "validated trial_" in err and "validate again" in err


def test_hpo_run_validates_after_the_study(tmp_path, monkeypatch, capsys):
    tiny = functools.partial(validation.plan, seeds=(7,), timesteps=512, checkpoints=(512,),
                             eval_targets=100, jobs=1)  # fmt: skip
    monkeypatch.setattr("hpo.run.validate_plan", tiny)
    assert (
        run_main(["--out", str(tmp_path), *TINY_STUDY, "--n-trials", "3", "--validate", "2"]) == 0
    )
    record = json.loads((tmp_path / "kin-panda-ppo" / "validation.json").read_text())
    assert len(record["rows"]) == 2 and record["seeds"] == [7]
    assert "validating trials" in capsys.readouterr().out


@pytest.mark.slow
def test_a_validation_killed_mid_run_resumes_to_exactly_its_runs(tiny_study, tmp_path):
    folder = tmp_path / "kin-panda-ppo"
    subprocess.run(["cp", "-r", str(tiny_study), str(folder)], check=True)
    args = [str(folder), "--top-k", "2", "--seeds", "5,6", "--timesteps", "4096",
            "--checkpoints", "2048,4096", "--eval-targets", "200", "--jobs", "1"]  # fmt: skip
    command = [sys.executable, "-m", "hpo.validate", *args]
    victim = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while not list(folder.glob("validation/*/seed_*/eval/step_2048.json")):
        assert victim.poll() is None, "the validation ended before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.05)
    victim.send_signal(signal.SIGKILL)  # mid-run: no handler runs
    victim.wait()
    assert not (folder / "validation.json").exists()
    rerun = [*command, "--save-every", "1024"]  # resume points are not part of the request
    assert subprocess.run(rerun, capture_output=True).returncode == 0
    runs = sorted(folder.glob("validation/trial_*/seed_*/result.json"))
    assert len(runs) == 4
    resumed = [json.loads(p.read_text()) for p in folder.glob("validation/*/seed_*/resumes.json")]
    assert resumed, "the killed run was resumed, not restarted"
    record = json.loads((folder / "validation.json").read_text())
    assert len(record["rows"]) == 2


class Killed(BaseException):
    """A kill in the middle of the validation's second stage (what it wrote is on disk)."""


@pytest.mark.slow
def test_a_validation_killed_in_its_second_stage_resumes_to_the_same_record(
    tiny_study, tmp_path, monkeypatch
):
    """Issue 37: the kill/resume matrix's validation row. Killed while the second stage trains
    a trial past its first checkpoint, the rerun gives the uninterrupted validation's record."""
    from algos.runs.trainer import OursRun

    args = ["--top-k", "2", "--seeds", "5,6", "--timesteps", "2048", "--checkpoints",
            "1024,2048", "--eval-targets", "200", "--jobs", "1", "--save-every", "256"]  # fmt: skip
    copies = {}
    for name in ("whole", "killed"):
        copies[name] = tmp_path / name / "kin-panda-ppo"
        copies[name].parent.mkdir()
        subprocess.run(["cp", "-r", str(tiny_study), str(copies[name])], check=True)
    assert main([str(copies["whole"]), *args]) == 0
    whole = json.loads((copies["whole"] / "validation.json").read_text())
    lead = f"trial_{whole['study_best']}"
    assert any(r["stopped_at"] is None for r in whole["rows"][1:]), "no second stage to kill"
    original = OursRun.record

    def record(self, agent, metrics):
        out = original(self, agent, metrics)
        if self.job.label != lead and agent.num_timesteps > 1536:  # past the first checkpoint
            raise Killed
        return out

    with monkeypatch.context() as m:
        m.setattr(OursRun, "record", record)
        with pytest.raises(Killed):
            main([str(copies["killed"]), *args])
    assert not (copies["killed"] / "validation.json").exists()
    assert main([str(copies["killed"]), *args]) == 0
    killed = json.loads((copies["killed"] / "validation.json").read_text())
    for record_ in (whole, killed):
        record_.pop("training_s")
    assert killed == whole
    for path in (copies["whole"] / "validation").glob("trial_*/seed_*/eval/*.json"):
        twin = copies["killed"] / path.relative_to(copies["whole"])
        assert twin.read_text() == path.read_text(), path


def test_the_sac_pipeline_study_validation_report_row(tmp_path, capsys):
    """What CI runs of the SAC pipeline, on tiny budgets: the default SAC study's design (the
    batched space from batched-64, batched-16 enqueued, successive halving, the mean of the
    last two evaluations), its validation on unseen seeds, and the report's tuned-batched row
    made of the validated runs."""
    from hpo.report.cli import main as report_main

    budget = ["--timesteps", "1500", "--eval-targets", "200"]
    assert run_main(["--algo", "sac", "--out", str(tmp_path), *budget, "--n-trials", "2",
                     "--workers", "1"]) == 0  # fmt: skip
    folder = tmp_path / "kin-panda-sac"
    study = load(folder)
    assert study.user_attrs["pruner"]["class"] == "SuccessiveHalvingPruner"
    assert study.user_attrs["settings"]["space"] == "batched"
    assert [t.user_attrs.get("known") for t in study.trials] == [None, "batched-16"]
    assert study.trials[0].user_attrs["config"]["n_envs"] == 64  # the base: batched-64
    assert study.trials[1].user_attrs["config"]["n_envs"] == 16
    first = study.trials[0]  # learning_starts 1,000: only the score window is evaluated
    assert sorted(first.intermediate_values) == [1125, 1500]
    assert first.value == pytest.approx(np.mean(list(first.intermediate_values.values())))
    assert set(study.trials[1].intermediate_values) <= {1125, 1500}  # the same, maybe pruned
    # SAC's validation runs keep resume points every 2,000 steps unless told (PPO's 10,000)
    experiment, _ = validation.plan(study, folder, top_k=2, seeds=[5], timesteps=1500,
                                    checkpoints=[1500], eval_targets=200, jobs=1)  # fmt: skip
    assert {job.save_every for job in experiment.jobs} == {2000}
    assert main([str(folder), "--top-k", "2", "--seeds", "5", *budget, "--checkpoints", "1500",
                 "--jobs", "1"]) == 0  # fmt: skip
    record = json.loads((folder / "validation.json").read_text())
    chosen = next(r for r in record["rows"] if r["trial"] == record["chosen"])
    capsys.readouterr()
    report = tmp_path / "report"
    assert report_main(["--algo", "sac", "--configs", "tuned-batched", "--tuned",
                        f"sac.batched={folder}", "--seeds", "0-1", *budget, "--checkpoints",
                        "1500", "--jobs", "1", "--out", str(report)]) == 0  # fmt: skip
    assert "the tuned-batched row is the validation's runs" in capsys.readouterr().out
    summary = json.loads((report / "sac" / "tuned-batched" / "summary.json").read_text())
    row = summary["variants"]["tuned-batched"]
    assert row["seeds"] == [5]  # the validation's seeds, not the report's 0-1: nothing retrained
    assert row["success"]["1500"]["values"] == chosen["success"]["1500"]["values"]
    text = (report / "report.md").read_text()
    assert "| tuned-batched | 1 |" in text and "### The study of the tuned-batched row" in text

    # --set engine=numpy: refused over a validation written for the trials' own engine, and a
    # fresh one trains on it while best_config.json stays the trial's own config.
    again = [str(folder), "--top-k", "2", "--seeds", "5", *budget, "--checkpoints", "1500",
             "--jobs", "1", "--set", "engine=numpy"]  # fmt: skip
    with pytest.raises(SystemExit):
        main(again)
    assert "holds another config (another --set?)" in capsys.readouterr().err
    shutil.rmtree(folder / "validation")
    shutil.rmtree(folder / "validation_configs")
    assert main(again) == 0
    configs = [json.loads(p.read_text())["config"]
               for p in (folder / "validation_configs").glob("*.json")]  # fmt: skip
    assert len(configs) == len(record["rows"]) and all(c["engine"] == "numpy" for c in configs)
    assert "engine" not in json.loads((folder / "best_config.json").read_text())["config"]


def test_sac_seeds_stacked_in_a_trial_its_validation_and_the_report_say_so(
    tmp_path, capsys, monkeypatch
):
    """--stack-seeds through the pipeline: a SAC trial's two seeds train together, so do the
    validation's, and the study's summary, the validation's and the report's provenance name
    the groups (that stacked seeds train as alone is tests/algos/test_stacked.py's)."""
    from algos.sac.stacked import StackedSAC
    from hpo.report.cli import main as report_main

    groups = []  # the seeds of each StackedSAC this process trains (the trial's: --workers 1)
    learn = StackedSAC.learn
    monkeypatch.setattr(StackedSAC, "learn", lambda self, *a, **k: groups.append(
        [m.seed for m in self.members]) or learn(self, *a, **k))  # fmt: skip

    # paper-default, the baseline: 1,000 steps of warm-up, then 300 updates per seed
    budget = ["--timesteps", "1300", "--eval-targets", "100"]
    with pytest.raises(SystemExit):  # PPO has no stacked agent
        run_main(["--out", str(tmp_path), "--stack-seeds", "2", *TINY_STUDY, "--n-trials", "1"])
    assert "--stack-seeds=2: >= 1, and above 1 for SAC only" in capsys.readouterr().err
    assert run_main(["--algo", "sac", *budget, "--n-trials", "1", "--workers", "1", "--seeds",
                     "0,1", "--n-evaluations", "1", "--score-last", "1", "--stack-seeds", "2",
                     "--out", str(tmp_path)]) == 0  # fmt: skip
    folder = tmp_path / "kin-panda-sac"
    trial = load(folder).trials[0]
    assert trial.user_attrs["stacked"] == [[0, 1]]
    assert trial.state == optuna.trial.TrialState.COMPLETE
    assert groups == [[0, 1]]  # one evaluation: one stacked stretch of training
    assert "1 trial(s) trained their seeds stacked" in (folder / "summary.md").read_text()
    assert main([str(folder), "--top-k", "1", "--seeds", "5,6", *budget, "--checkpoints", "1300",
                 "--jobs", "1", "--stack-seeds", "2"]) == 0  # fmt: skip
    record = json.loads((folder / "validation.json").read_text())
    assert record["rows"][0]["stacked_with"] == [[5, 6]]
    assert "Trained stacked" in (folder / "summary.md").read_text()
    runs = [folder / "validation" / f"trial_{record['chosen']}" / f"seed_{s}" for s in (5, 6)]
    walls = [training_wall_s(run) for run in runs]
    assert record["training_s"] == max(walls) > 0  # one process for both seeds: counted once
    report = tmp_path / "report"
    assert report_main(["--algo", "sac", "--configs", "tuned", "--tuned", f"sac={folder}",
                        *budget, "--checkpoints", "1300", "--jobs", "1", "--out",
                        str(report)]) == 0  # fmt: skip
    text = (report / "report.md").read_text()
    assert "trained stacked (`--stack-seeds`" in text and "seeds 5, 6" in text


class StagedExperiment:
    """An experiment whose runs give set success cells: what :func:`validate`'s two stages ask
    of it, without training."""

    def __init__(self, cells: dict[str, dict[str, dict]]) -> None:
        self.cells = cells
        self.request = {"seeds": [5, 6, 7], "timesteps": 3000, "checkpoints": [1000, 3000],
                        "evaluation": {"n_targets": 200}}  # fmt: skip
        self.calls: list[dict[str, int]] = []
        self.jobs: list = []  # no run folders: nothing trained

    def open(self) -> bool:
        return False

    def run(self, stop_at=None):
        self.calls.append(dict(stop_at or {}))
        empty = cell(float("nan"), float("nan"), float("nan"), n=0)
        stop_at = stop_at or {}
        variants = {
            name: {"diverged": [], "paused": [5, 6, 7] if name in stop_at else [],
                   "success": {c: v if name not in stop_at or c == "1000" else empty
                               for c, v in by_step.items()}}
            for name, by_step in self.cells.items()
        }  # fmt: skip
        return [], {"variants": variants}


def test_a_trial_that_cannot_be_the_pick_stops_at_the_first_checkpoint(tiny_study, tmp_path):
    folder = tmp_path / "kin-panda-ppo"
    subprocess.run(["cp", "-r", str(tiny_study), str(folder)], check=True)
    study = load(folder)
    lead, level, low = top_trials(study, 3)
    experiment = StagedExperiment({
        f"trial_{lead.number}": {"1000": cell(0.90, 0.89, 0.91), "3000": cell(0.90, 0.88, 0.92)},
        # its lower bound at 1K (0.89) is not below the lead's worst (0.88): it may still win
        f"trial_{level.number}": {"1000": cell(0.90, 0.89, 0.91), "3000": cell(0.91, 0.90, 0.92)},
        # 0.70 < 0.88: its worst lower bound can only be lower; stopped at 1K
        f"trial_{low.number}": {"1000": cell(0.75, 0.70, 0.80), "3000": cell(0.99, 0.98, 1.0)},
    })  # fmt: skip
    record = validation.validate(study, folder, experiment, [lead, level, low])
    first = dict.fromkeys([f"trial_{level.number}", f"trial_{low.number}"], 1000)
    assert experiment.calls == [first, {f"trial_{low.number}": 1000}]
    rows = {r["trial"]: r for r in record["rows"]}
    assert rows[low.number]["stopped_at"] == 1000 and rows[level.number]["stopped_at"] is None
    assert rows[low.number]["worst_lower_bound"] == 0.70  # from the checkpoint it reached
    assert record["chosen"] == level.number  # its worst lower bound, 0.89, beats the lead's 0.88
    summary = (folder / "summary.md").read_text()
    assert "not trained" in summary and f"trials {low.number} (70.00)" in summary
