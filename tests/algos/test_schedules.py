"""Linear schedules (SB3's and rl-zoo3's ``lin_X``): the values are SB3's, and a run trained in
several ``learn`` calls follows the schedule of one, so resume stays exact."""

import dataclasses

import numpy as np
import pytest

import kin_panda
from algos.core.optim import Adam
from algos.core.schedules import LinearSchedule, sb3_schedule, scheduled
from algos.ppo import PPO, PPOConfig
from algos.registry import ALGOS, agent_class, resolve_config
from tests.algos.test_contracts import STEPS, observations, small_config


def test_a_linear_schedule_falls_from_its_value_to_zero_at_the_horizon():
    assert scheduled(3e-4, "constant", 500, None) == 3e-4
    assert scheduled(1e-3, "linear", 0, 1000) == 1e-3
    assert scheduled(1e-3, "linear", 250, 1000) == pytest.approx(7.5e-4)
    assert scheduled(1e-3, "linear", 1000, 1000) == 0.0
    assert scheduled(1e-3, "linear", 1200, 1000) == 0.0  # held past the horizon
    assert LinearSchedule(0.2)(0.25) == pytest.approx(0.05)  # SB3's progress_remaining form
    assert sb3_schedule(0.2, "constant") == 0.2


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_a_config_refuses_a_linear_schedule_without_its_horizon(algo):
    with pytest.raises(ValueError, match="schedule_timesteps=None"):
        resolve_config(algo, "sb3", {"learning_rate_schedule": "linear"})
    with pytest.raises(ValueError, match="learning_rate_schedule='cosine'"):
        resolve_config(algo, "sb3", {"learning_rate_schedule": "cosine"})


def scheduled_agent(algo, horizon):
    config = dataclasses.replace(small_config(algo), learning_rate_schedule="linear",
                                 schedule_timesteps=horizon)  # fmt: skip
    return agent_class(algo)(config, env=kin_panda.ENV_ID), config


def step_sizes(agent) -> list[float]:
    return [o.lr for o in vars(agent).values() if isinstance(o, Adam)]


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_a_scheduled_run_in_two_calls_with_a_resume_between_is_the_run_in_one(algo, tmp_path):
    """The schedule is a function of the env steps taken and the config's horizon, not of a
    call's total (SB3's), so two ``learn`` calls with a save and a load between (a checkpoint,
    a rung, a resume) train what one does, bit for bit; and the step size has fallen as the
    schedule has it."""
    horizon = 4 * STEPS
    whole, config = scheduled_agent(algo, horizon)
    whole.learn(2 * STEPS)
    stopped, _ = scheduled_agent(algo, horizon)
    stopped.learn(STEPS)
    stopped.save(tmp_path / "resume.pt", **type(stopped).resume_options)
    resumed = agent_class(algo).load(tmp_path / "resume.pt", env=kin_panda.ENV_ID)
    resumed.learn(whole.num_timesteps - stopped.num_timesteps)
    assert resumed.num_timesteps == whole.num_timesteps
    obs = observations(whole)
    np.testing.assert_array_equal(whole.predict(obs), resumed.predict(obs))
    sizes = step_sizes(whole)
    assert sizes and len(set(sizes)) == 1 and step_sizes(resumed) == sizes
    lowest = scheduled(config.learning_rate, "linear", whole.num_timesteps, horizon)
    assert lowest <= sizes[0] < scheduled(config.learning_rate, "linear", STEPS, horizon)


def test_ppos_step_size_and_clip_range_follow_sb3s_at_every_update():
    """SB3's PPO on the same config, its schedules over a ``learn`` call of the same total:
    the step size and clip range of each update are ours."""
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.callbacks import BaseCallback

    from algos.ppo.sb3 import sb3_ppo

    total = 4 * 64 * 2
    config = PPOConfig(n_steps=64, n_envs=2, batch_size=64, n_epochs=1, seed=0,
                       learning_rate_schedule="linear", clip_range_schedule="linear",
                       schedule_timesteps=total)  # fmt: skip
    ours: list[tuple[float, float]] = []
    agent = PPO(config, env="KinPandaReach-v0")
    agent.learn(total, callback=lambda a, m: ours.append((a.optimizer.lr, a.clip_range_now)))

    theirs: list[tuple[float, float]] = []

    class Record(BaseCallback):
        def _on_rollout_start(self) -> None:
            if self.model.num_timesteps > 0:  # the update after the previous rollout
                model = self.model
                lr = model.policy.optimizer.param_groups[0]["lr"]
                theirs.append((lr, model.clip_range(model._current_progress_remaining)))

        def _on_step(self) -> bool:
            return True

    model = sb3_ppo(config)
    assert isinstance(model, sb3.PPO)
    model.learn(total, callback=Record())
    lr = model.policy.optimizer.param_groups[0]["lr"]
    theirs.append((lr, model.clip_range(model._current_progress_remaining)))
    assert np.allclose(ours, theirs, rtol=1e-12, atol=0), (ours, theirs)
    assert ours[0][0] == pytest.approx(3e-4 * 3 / 4) and ours[-1] == (0.0, 0.0)
