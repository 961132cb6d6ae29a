"""SAC's ``engine="numpy"``: one update's losses and gradients against autograd's, the configs it
refuses, and that it learns as the default engine does."""

import dataclasses

import pytest
import torch

import kin_panda  # noqa: F401
from algos.core.config import config_to_dict, load_config, save_config
from algos.evaluate import evaluate
from algos.sac import PRESETS, SAC, SACConfig, sac_config
from algos.sac.stacked import StackedSAC

# learning_rate: Adam's first step moves each weight by about the step size whatever its
# gradient's size, so a gradient near 0 whose last bits differ would move it the other way; a
# step of 1e-12 leaves the critics the actor's loss reads where they were.
TINY_STEP = {"learning_starts": 64, "batch_size": 48, "n_envs": 4, "learning_rate": 1e-12}


def one_update(config: SACConfig) -> SAC:
    agent = SAC(config, env="KinPandaReach-v0")
    agent.learn(config.learning_starts)  # uniform actions into the buffer, no update yet
    assert agent.num_gradient_steps == 0
    agent._train(1)
    return agent


def gradients(agent: SAC) -> dict[str, torch.Tensor]:
    return {
        "critics": agent.critic_flat.grad.clone(),
        "actor": agent.actor_flat.grad.clone(),
        "temperature": agent.ent_coef_flat.grad.clone(),
        "losses": agent._losses[-1].clone(),
    }


@pytest.mark.parametrize(
    "fields",
    [
        {},
        {"learn_ent_coef": True, "ent_coef": 0.5},
        {"activation": "tanh", "ent_coef": 0.05, "learn_ent_coef": False},
        {"activation": "elu", "net_arch": (24, 16, 8)},
        {"net_arch": (40,), "target_entropy": -3.0},
    ],
    ids=["sb3", "learned temperature", "tanh, fixed temperature", "elu, 3 layers", "1 layer"],
)
def test_one_update_has_autograds_losses_and_gradients(fields):
    config = SACConfig(**{**TINY_STEP, "seed": 5, "net_arch": (64, 64), **fields})
    torch_agent = one_update(config)
    numpy_agent = one_update(dataclasses.replace(config, engine="numpy"))
    expected, got = gradients(torch_agent), gradients(numpy_agent)
    for name in expected:
        assert expected[name].abs().max() > 0 or name in ("temperature", "losses")
        torch.testing.assert_close(got[name], expected[name], rtol=1e-4, atol=1e-6, msg=name)
    # The same minibatch and noise: both engines leave the generator at the same draw.
    assert torch.equal(torch_agent.generator.get_state(), numpy_agent.generator.get_state())


def test_the_weights_move_as_autograds_over_many_updates():
    config = sac_config("batched-16", seed=2, learning_starts=256)
    agents = [SAC(dataclasses.replace(config, engine=e), env="KinPandaReach-v0")
              for e in ("torch", "numpy")]  # fmt: skip
    for agent in agents:
        agent.learn(1024)  # 48 updates at a step size of 3e-3
    for flat in ("critic_flat", "actor_flat", "target_flat"):
        a, b = (getattr(agent, flat).param for agent in agents)
        assert (a - b).abs().max() < 1e-3 * a.abs().max(), flat


def test_the_engine_refuses_what_it_does_not_compute():
    with pytest.raises(ValueError, match=r"engine='jax': must be one of \['torch', 'numpy'\]"):
        SACConfig(engine="jax")
    with pytest.raises(ValueError, match=r"use_sde=True: must be False with engine='numpy'"):
        SACConfig(engine="numpy", use_sde=True)
    with pytest.raises(ValueError, match=r"compute_dtype='bfloat16': must be float32 with"):
        SACConfig(engine="numpy", compute_dtype="bfloat16")
    members = [SAC(SACConfig(engine="numpy", seed=s), env="KinPandaReach-v0") for s in (0, 1)]
    with pytest.raises(ValueError, match="StackedSAC trains on autograd"):
        StackedSAC(members)


def test_the_engine_is_written_only_when_set(tmp_path):
    assert "engine" not in config_to_dict(sac_config("batched-64", seed=0))
    config = sac_config("batched-64", engine="numpy", seed=0)
    assert config_to_dict(config)["engine"] == "numpy"
    save_config(config, tmp_path / "config.json")
    assert load_config(SACConfig, tmp_path / "config.json", PRESETS) == config


@pytest.mark.slow
def test_sac_learns_to_reach_on_the_numpy_engine():
    agent = SAC(sac_config("batched-16", seed=0, engine="numpy"), env="KinPandaReach-v0")
    agent.learn(12_000)
    assert evaluate(agent, n_targets=2_000).success_rate >= 0.80
