"""PPO's ``engine="numpy"``: one update's losses and weights against autograd's, the configs it
refuses, exact resume, and that it learns as the default engine does (Welch intervals over
seeds)."""

import dataclasses

import numpy as np
import pytest
import torch

import kin_panda
from algos.evaluate import evaluate
from algos.ppo import PPO, PPOConfig, ppo_config
from algos.stats import mean_difference

SMALL = {"n_steps": 64, "n_envs": 4, "batch_size": 64, "n_epochs": 2, "seed": 3}


def one_update(config: PPOConfig) -> tuple[PPO, dict[str, float]]:
    agent = PPO(config, env=kin_panda.ENV_ID)
    rows: list[dict[str, float]] = []
    agent.learn(config.n_steps * config.n_envs, callback=lambda a, m: rows.append(m))
    assert agent.num_updates == 1
    return agent, rows[-1]


@pytest.mark.parametrize(
    "fields",
    [
        {},
        {"ent_coef": 0.01, "vf_coef": 0.8},
        {"clip_range_vf": 0.2, "clip_range": 0.05},
        {"activation": "relu", "net_arch": (32, 16, 8), "log_std_init": -0.5},
        {"activation": "elu", "normalize_advantage": False, "ortho_init": False},
        {"target_kl": 0.001, "n_epochs": 5},
        {"learning_rate_schedule": "linear", "clip_range_schedule": "linear",
         "schedule_timesteps": 1000},
    ],
    ids=["sb3", "entropy bonus", "clipped values", "relu, 3 layers", "elu, raw advantages",
         "target_kl stops", "schedules"],
)  # fmt: skip
def test_one_update_leaves_autograds_weights_and_losses(fields):
    """A whole update (epochs of minibatches, each clipped to the global norm and stepped by
    Adam) on both engines from one state: the same weights and loss terms to float tolerance,
    and the generator at the same draw (the same minibatches)."""
    config = PPOConfig(**{**SMALL, **fields})
    torch_agent, torch_row = one_update(config)
    numpy_agent, numpy_row = one_update(dataclasses.replace(config, engine="numpy"))
    start = PPO(config, env=kin_panda.ENV_ID).flat.param
    assert (torch_agent.flat.param - start).abs().max() > 1e-6  # the update moved the weights
    torch.testing.assert_close(numpy_agent.flat.param, torch_agent.flat.param, rtol=1e-4,
                               atol=1e-6)  # fmt: skip
    for name in ("policy_loss", "value_loss", "entropy_loss", "approx_kl", "clip_fraction",
                 "loss", "epochs"):  # fmt: skip
        assert numpy_row[name] == pytest.approx(torch_row[name], rel=1e-4, abs=1e-6), name
    assert torch.equal(torch_agent.generator.get_state(), numpy_agent.generator.get_state())


def test_the_numpy_engine_refuses_gsde_by_name():
    with pytest.raises(ValueError, match="use_sde=True: must be False with engine='numpy'"):
        PPOConfig(use_sde=True, engine="numpy")
    with pytest.raises(ValueError, match="engine='jax'"):
        PPOConfig(engine="jax")


def test_a_resumed_numpy_engine_run_is_the_uninterrupted_one(tmp_path):
    config = PPOConfig(**SMALL, engine="numpy")
    whole = PPO(config, env=kin_panda.ENV_ID)
    whole.learn(512)
    stopped = PPO(config, env=kin_panda.ENV_ID)
    stopped.learn(256)
    stopped.save(tmp_path / "resume.pt", **PPO.resume_options)
    resumed = PPO.load(tmp_path / "resume.pt", env=kin_panda.ENV_ID)
    assert resumed.config.engine == "numpy"
    resumed.learn(256)
    assert torch.equal(whole.flat.param, resumed.flat.param)


@pytest.mark.slow
def test_the_numpy_engine_learns_as_autograd_does_over_seeds():
    """``batched-64`` at 30K env steps on seeds 0-2, each engine: success on 2,000 targets; the
    95% Welch interval of the difference of the means holds 0, and both learn."""
    success: dict[str, list[float]] = {"torch": [], "numpy": []}
    for seed in range(3):
        for engine in success:
            agent = PPO(ppo_config("batched-64", seed=seed, engine=engine), env=kin_panda.ENV_ID)
            agent.learn(30_000)
            success[engine].append(evaluate(agent, n_targets=2_000).success_rate)
    _, low, high = mean_difference(success["numpy"], success["torch"])
    assert low <= 0 <= high, success
    assert min(np.mean(v) for v in success.values()) > 0.3, success
