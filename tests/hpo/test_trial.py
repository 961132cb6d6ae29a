"""One trial: its evaluations, its metric, and its runs paused, resumed and gone on from."""

import dataclasses
from pathlib import Path
from typing import Any

import optuna
import pytest
from optuna.trial import FixedTrial, TrialState

from algos.core.config import save_config
from algos.ppo import PPO
from algos.registry import resolve_config
from algos.runs.trainer import OursRun
from algos.sac import SAC, sac_config
from hpo.storage import (
    open_storage,
)
from hpo.study import (
    StudySettings,
    baseline_params,
    open_study,
    scored_steps,
    trial_config,
)
from hpo.study_files import summary_table
from hpo.trial import objective, trial_folder
from hpo.workers import run_worker
from tests.hpo.studies import run

ROOT = Path(__file__).resolve().parents[2]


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


@pytest.mark.slow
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


@pytest.mark.slow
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


@pytest.mark.slow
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
