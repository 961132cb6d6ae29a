"""TD3: config against SB3, the loss terms on hand numbers, one step against SB3's, files, learning,
and the whole pipeline (train, tune, validate, report, resume) through the registry alone."""

import inspect
import json

import gymnasium as gym
import numpy as np
import pytest
import stable_baselines3 as sb3
import torch
from stable_baselines3.common.logger import configure
from torch import nn

import kin_panda  # noqa: F401
from algos.core.agent import NonFiniteError
from algos.evaluate import evaluate
from algos.td3 import (
    TD3,
    TD3Config,
    actor_loss,
    clipped_double_q_target,
    copy_td3_into_sb3,
    critic_loss,
    smoothed_target_actions,
    td3_config,
)
from tests.helpers import same_minibatch

SMALL = {"learning_starts": 50, "batch_size": 32, "net_arch": (32, 32), "seed": 0}
SB3_ONLY = {"self", "policy", "env", "replay_buffer_class", "replay_buffer_kwargs"}
SB3_ONLY |= {"optimize_memory_usage", "stats_window_size", "tensorboard_log", "policy_kwargs"}
SB3_ONLY |= {"verbose", "seed", "device", "_init_setup_model"}


# --- the config ------------------------------------------------------------------------------
def test_every_sb3_td3_argument_is_a_field_with_sb3s_default():
    ours = TD3Config()
    for name, parameter in inspect.signature(sb3.TD3.__init__).parameters.items():
        if name in SB3_ONLY:
            continue
        if name == "action_noise":
            assert parameter.default is None and ours.action_noise == 0.0  # no noise
        elif name == "n_steps":
            assert parameter.default == 1  # SB3's n-step returns: off by default; ours 1-step
        else:
            assert getattr(ours, name) == parameter.default, name


def test_policy_defaults_match_sb3s_td3_policy():
    model = sb3.TD3("MlpPolicy", gym.make("KinPandaReach-v0"), device="cpu")
    ours = TD3(TD3Config(), env="KinPandaReach-v0")
    assert list(model.policy.net_arch) == list(TD3Config().net_arch)
    linear = [m for m in model.actor.mu if isinstance(m, nn.Linear)]
    assert [m.weight.shape[0] for m in linear] == [400, 300, 7]
    assert isinstance(model.actor.mu[-1], nn.Tanh) and model.critic.n_critics == 2
    assert model.policy.activation_fn is nn.ReLU
    ours_sizes = sorted(p.numel() for p in ours.actor.parameters())
    assert ours_sizes == sorted(p.numel() for p in model.actor.parameters())
    assert sum(p.numel() for p in ours.critic.parameters()) == sum(
        p.numel() for p in model.critic.parameters()
    )


@pytest.mark.parametrize(
    ("field", "value"),
    [("policy_delay", 0), ("target_policy_noise", -0.1), ("action_noise", float("nan")),
     ("tau", 0.0), ("learning_rate", 0.0), ("gradient_steps", 0), ("net_arch", ())],
)  # fmt: skip
def test_impossible_values_raise_naming_field_and_value(field, value):
    with pytest.raises(ValueError, match=field):
        TD3Config(**{field: value})


def test_presets_are_valid_and_sb3_is_sb3s_defaults():
    assert td3_config("sb3") == TD3Config()
    assert td3_config("zoo").action_noise == 0.1
    assert td3_config("batched-64", seed=3).n_envs == 64


# --- the loss terms on hand numbers ----------------------------------------------------------
def test_target_policy_smoothing_clips_the_noise_then_the_action():
    actions = torch.tensor([[0.9, -0.2, 0.0]])
    noise = torch.tensor([[0.4, -0.9, 0.1]])
    out = smoothed_target_actions(actions, noise, clip=0.5)
    torch.testing.assert_close(out, torch.tensor([[1.0, -0.7, 0.1]]))


def test_clipped_double_q_target_and_losses_on_hand_numbers():
    next_q = torch.tensor([[1.0, 5.0], [2.0, 3.0]])  # (2 critics, B=2)
    target = clipped_double_q_target(
        torch.tensor([0.5, -1.0]), torch.tensor([0.0, 1.0]), next_q, gamma=0.9
    )
    torch.testing.assert_close(target, torch.tensor([0.5 + 0.9 * 1.0, -1.0]))
    q = torch.tensor([[1.0, 0.0], [2.0, 0.0]])
    # sum over critics of the mean squared errors: ((1-1)^2 + 1^2)/2 + ((2-1)^2 + 1^2)/2
    torch.testing.assert_close(critic_loss(q, torch.tensor([1.0, -1.0])), torch.tensor(0.5 + 1.0))
    torch.testing.assert_close(actor_loss(torch.tensor([1.0, 3.0])), torch.tensor(-2.0))


# --- against SB3 -----------------------------------------------------------------------------
@pytest.mark.parametrize("trained", [False, True])
def test_two_gradient_steps_equal_sb3s(trained):
    """The same state, minibatch and smoothing noise through two gradient steps of ours and of
    SB3's TD3.train: the first updates the critics only, the second (policy_delay=2) also the
    actor and both targets. That pins the target, the smoothing, the losses, the delay and the
    Polyak updates; from a trained agent the Adam moments and the update count carry over."""
    config = TD3Config(net_arch=(32, 32), batch_size=16, tau=0.1, seed=0, learning_starts=50)
    agent = TD3(config, env="KinPandaReach-v0")
    if trained:
        agent.learn(201)
        assert agent.num_gradient_steps == 151 and agent.actor_optimizer.steps == 75

    def sb3_model():
        model = sb3.TD3("MlpPolicy", gym.make("KinPandaReach-v0"), batch_size=16, tau=0.1,
                        learning_starts=50, policy_kwargs={"net_arch": [32, 32]}, device="cpu",
                        seed=0)  # fmt: skip
        model.set_logger(configure(None, []))
        return model

    model = sb3_model()
    copy_td3_into_sb3(agent, model)
    same_minibatch(agent, model)  # the same 16 rows for both, in order
    steps = 2 if agent.num_gradient_steps % 2 == 0 else 3  # end on an actor update
    agent.generator.manual_seed(123)
    torch.manual_seed(123)  # SB3 draws its smoothing noise from the global generator
    model.train(gradient_steps=steps, batch_size=16)
    before = [p.detach().clone() for p in agent.actor.parameters()]
    agent._train(steps)
    assert any((p != q).any() for p, q in zip(agent.actor.parameters(), before, strict=True))

    after = sb3_model()
    copy_td3_into_sb3(agent, after)  # ours after the steps, in SB3's layout
    for ours, theirs in (
        (after.actor, model.actor),
        (after.actor_target, model.actor_target),
        (after.critic, model.critic),
        (after.critic_target, model.critic_target),
    ):
        for (name, p), q in zip(ours.named_parameters(), theirs.parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=name)
    assert after._n_updates == model._n_updates


def test_exploration_noise_is_sb3s_gaussian_clipped_to_the_box():
    agent = TD3(td3_config("sb3", **SMALL, action_noise=0.3, n_envs=4), env="KinPandaReach-v0")
    layers = agent.actor.numpy_layers()
    obs = np.zeros((4, 13), np.float32)
    clean = agent.predict(obs)
    draws = np.stack([agent._explore(obs, layers) for _ in range(2000)])
    assert np.abs(draws).max() <= 1.0
    inside = np.abs(clean) < 0.2  # away from the clip, the noise is N(0, 0.3)
    np.testing.assert_allclose((draws - clean)[:, inside].std(), 0.3, rtol=0.05)
    quiet = TD3(td3_config("sb3", **SMALL, n_envs=4), env="KinPandaReach-v0")  # SB3: no noise
    np.testing.assert_allclose(quiet._explore(obs, quiet.actor.numpy_layers()),
                               quiet.predict(obs), rtol=1e-5, atol=1e-7)  # fmt: skip


# --- training, files -------------------------------------------------------------------------
def test_same_seed_same_numbers_and_metrics_are_finite():
    config = td3_config("sb3", **SMALL, n_envs=4, action_noise=0.1)
    rows = []
    first = TD3(config, env="KinPandaReach-v0").learn(800, callback=lambda a, m: rows.append(m))
    second = TD3(config, env="KinPandaReach-v0").learn(800)
    for p, q in zip(first.actor.parameters(), second.actor.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    last = rows[-1]
    assert np.isfinite(last["critic_loss"]) and np.isfinite(last["actor_loss"])
    assert last["gradient_steps"] == first.num_gradient_steps > 0


def test_save_load_resumes_bit_for_bit(tmp_path):
    config = td3_config("sb3", **SMALL, n_envs=2, action_noise=0.1)
    straight = TD3(config, env="KinPandaReach-v0").learn(600)
    half = TD3(config, env="KinPandaReach-v0").learn(300)
    half.save(tmp_path / "td3.pt", **TD3.resume_options)
    resumed = TD3.load(tmp_path / "td3.pt", env="KinPandaReach-v0")
    assert resumed.run_state_restored
    resumed.learn(300)
    for p, q in zip(straight.critic.parameters(), resumed.critic.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    assert resumed.num_gradient_steps == straight.num_gradient_steps


def test_a_diverging_run_stops_with_a_clear_error():
    agent = TD3(td3_config("sb3", **SMALL, learning_rate=1e30), env="KinPandaReach-v0")
    with pytest.raises(NonFiniteError, match="non-finite"):
        agent.learn(3000)


@pytest.mark.slow
def test_td3_learns_to_reach_on_the_batched_preset():
    agent = TD3(td3_config("batched-64", seed=0), env="KinPandaReach-v0")
    agent.learn(20_000)
    assert evaluate(agent, n_targets=10_000).success_rate >= 0.80


# --- the pipeline, through the registry alone -----------------------------------------------
@pytest.mark.slow
def test_td3_trains_resumes_tunes_validates_and_reports(tmp_path, capsys):
    """``algos.train`` (ours and SB3's), ``hpo.run --algo td3`` with its validation, and
    ``hpo.report --algo td3``: the commands know TD3 from its registry entry only."""
    from algos.train import main as train
    from hpo.report import cli as report_module
    from hpo.report.cli import main as report
    from hpo.run import main as run
    from hpo.validate import main as validate

    quick = ["--timesteps", "1200", "--checkpoints", "600,1200", "--eval-targets", "200"]
    small = ["--set", "n_envs=4", "--set", "learning_starts=200", "--set", "batch_size=32"]
    for library in ("ours", "sb3"):
        out = tmp_path / library
        args = ["--algo", "td3", "--config", "sb3", *small, "--library", library,
                "--seeds", "0", "--out", str(out), *quick]  # fmt: skip
        assert train(args) == 0
        result = json.loads(next(out.glob("*/*/seed_0/result.json")).read_text())
        assert result["timesteps"] >= 1200
    assert train(args) == 0  # done: read back, nothing trained again

    study = tmp_path / "hpo"
    assert run(["--algo", "td3", "--n-trials", "2", "--timesteps", "600", "--n-evaluations",
                "2", "--eval-targets", "200", "--workers", "1", "--out", str(study),
                "--quiet"]) == 0  # fmt: skip
    folder = study / "kin-panda-td3"
    best = json.loads((folder / "best_config.json").read_text())
    assert best["algo"] == "td3" and best["settings"]["space"] == "batched"
    # validated on the report's --quick budget, so the report's tuned row is these runs
    quick_budget = report_module.QUICK
    assert validate([str(folder), "--top-k", "1", "--seeds", "100", "--timesteps",
                     quick_budget["timesteps"], "--checkpoints", quick_budget["checkpoints"],
                     "--eval-targets", str(quick_budget["eval_targets"]), "--jobs",
                     "1"]) == 0  # fmt: skip
    assert json.loads((folder / "validation.json").read_text())["seeds"] == [100]

    out = tmp_path / "report"
    code = report(["--algo", "td3", "--quick", "--tuned", f"td3.batched={folder}", "--out",
                   str(out), "--seeds", "0", "--configs", "sb3", "tuned-batched",
                   "sb3-agent-sb3"])  # fmt: skip
    assert code == 0
    text = (out / "report.md").read_text()
    assert "## TD3" in text and "| sb3-agent-sb3 |" in text and "| tuned-batched |" in text
    assert "the tuned-batched row is the validation's runs" in capsys.readouterr().out
