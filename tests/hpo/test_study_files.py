"""What a study leaves: trials.csv and the summary, with the values each trial trained with."""

from pathlib import Path

import optuna
from optuna.trial import FixedTrial, TrialState

from algos.core.config import config_to_dict
from hpo.study import (
    StudySettings,
    search_space,
    trial_config,
)
from hpo.study_files import summary_table

ROOT = Path(__file__).resolve().parents[2]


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
