"""The study: its settings, its record, the baseline and known configs, older studies resumed."""

import dataclasses
import json
from pathlib import Path

import optuna
import pytest
from optuna.trial import FixedTrial, TrialState

from algos.core.config import config_to_dict
from algos.registry import resolve_config
from hpo.storage import (
    StudyError,
    open_storage,
)
from hpo.study import (
    StudySettings,
    baseline_params,
    ensure_baseline,
    known_params,
    open_study,
    settings_match,
    trial_config,
)

ROOT = Path(__file__).resolve().parents[2]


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
