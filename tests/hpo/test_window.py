"""hpo.score_window: a finished study rescored with every score window, against validated runs."""

import json

import optuna
import pytest
from optuna.trial import TrialState, create_trial

from hpo.score_window import analyse, main, validated_trials, window_scores
from hpo.storage import open_storage

STEPS = (5000, 10000, 15000, 20000)
CURVES = {
    0: (0.80, 0.85, 0.88, 0.88),  # steady
    1: (0.30, 0.50, 0.70, 0.90),  # touches its best once, at the last evaluation
    2: (0.20, 0.90, 0.85, 0.60),  # learns early, then falls
}


def cell(mean, low, high):
    return {"n": 3, "mean": mean, "ci_low": low, "ci_high": high}


@pytest.fixture
def study_folder(tmp_path):
    folder = tmp_path / "toy"
    storage, _ = open_storage(None, folder)
    study = optuna.create_study(study_name="toy", storage=storage, direction="maximize")
    settings = {"algo": "ppo", "timesteps": 20000, "n_evaluations": 4, "eval_targets": 10000,
                "seeds": [0], "score_last": 1}  # fmt: skip
    study.set_user_attr("settings", settings)
    for number, curve in CURVES.items():
        values = dict(zip(STEPS, curve, strict=True))
        config = {"learning_rate": number, "seed": None}
        study.add_trial(create_trial(value=curve[-1], intermediate_values=values,
                                     user_attrs={"config": config}))  # fmt: skip
    study.add_trial(
        create_trial(state=TrialState.PRUNED, intermediate_values={5000: 0.99}, value=None)
    )
    return folder, study


def experiment(folder, seed, variants, configs=None):
    folder.mkdir(parents=True)
    evaluation = {"n_targets": 100000, "seed": seed, "max_steps": 5}
    request = {"request": {"evaluation": evaluation, "configs": configs or {}}}
    (folder / "experiment.json").write_text(json.dumps(request))
    (folder / "summary.json").write_text(json.dumps({"checkpoints": [], "variants": variants}))
    return folder


def test_every_window_rescores_and_the_moves_past_the_noise_are_counted(study_folder):
    _, study = study_folder
    trial = study.trials[1]
    assert window_scores(trial, STEPS) == pytest.approx({1: 0.9, 2: 0.8, 3: 0.7, 4: 0.6})
    validated = {1: {"20000": cell(0.9, 0.70, 1.0), "100000": cell(0.5, 0.40, 0.6)}}
    result = analyse(study, validated, top=1)
    assert result["complete"] == 3  # the pruned trial has no score at the budget
    first, second = result["windows"][:2]
    # the last alone puts the one-time touch on top; the mean of the last two, the steady trial
    assert first["top"] == [{"trial": 1, "score": 0.9, "worst_lower_bound": 0.40}]
    assert [p["trial"] for p in second["top"]] == [0] and second["shared"] == 0
    assert second["top"][0]["worst_lower_bound"] is None  # not validated
    assert [r["trial"] for r in result["fell"]] == [2]
    assert [r["trial"] for r in result["rose"]] == [1]
    # a move within the test's noise (two standard errors on 10,000 targets: 0.6 points) is none
    steady = {5000: 0.5, 10000: 0.504, 15000: 0.497, 20000: 0.5}
    study.add_trial(create_trial(value=0.5, intermediate_values=steady))
    result = analyse(study, {}, top=1)
    assert [r["trial"] for r in result["fell"]] == [2]
    assert [r["trial"] for r in result["rose"]] == [1]


def test_validated_runs_are_read_by_label_and_must_share_one_test(tmp_path):
    success = {"20000": cell(0.9, 0.8, 1.0)}
    first = experiment(tmp_path / "a", 7, {"trial_4": {"success": success}, "sb3": {"success": {}}})
    assert validated_trials([first]) == {4: success}
    other = experiment(tmp_path / "b", 8, {"trial_5": {"success": success}})
    with pytest.raises(ValueError, match="different tests"):
        validated_trials([first, other])
    with pytest.raises(ValueError, match=r"no finished algos\.train experiment"):
        validated_trials([tmp_path / "missing"])


def test_the_command_prints_every_window_with_the_validated_bounds(study_folder, tmp_path, capsys):
    folder, _ = study_folder
    variants = {"trial_1": {"success": {"20000": cell(0.9, 0.42, 1)}}}
    runs = experiment(tmp_path / "runs", 7, variants, {"trial_1": {"learning_rate": 1}})
    assert main([str(folder), "--validated", str(runs), "--top", "2"]) == 0
    out = capsys.readouterr().out
    assert "| 1 (20K) | 1: 90.00 (42.00), 0: 88.00 | 2 |" in out
    assert "| 2 (15K, 20K) | 0: 88.00, 1: 80.00 (42.00) | 2 |" in out
    assert "1 of 3 complete trials ended below their best" in out
    # another study's experiment: the same label, another config
    other = experiment(tmp_path / "other", 7, variants, {"trial_1": {"learning_rate": 5}})
    with pytest.raises(SystemExit):
        main([str(folder), "--validated", str(other)])
    assert "trial_1 is not the config of trial 1 of study 'toy'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        main([str(tmp_path / "nothing")])
    assert exit_info.value.code == 2
    assert "nothing does not exist" in capsys.readouterr().err
