"""PPO: the loss on hand numbers, the update's machinery, rollouts, files, guards, learning."""

import copy
import math
import os

import numpy as np
import pytest
import torch
from torch import nn

from algos.core.agent import (
    AgentFileError,
    NonFiniteError,
    check_parameters_finite,
    flushing_denormals,
)
from algos.core.distributions import diag_gaussian_entropy, diag_gaussian_log_prob
from algos.core.envs import EnvOutputError, EpisodeStats
from algos.core.networks import numpy_layers, numpy_mlp
from algos.core.optim import Adam, FlatParameters
from algos.evaluate import evaluate
from algos.ppo import (
    PPO,
    PPOConfig,
    normalize_advantages,
    normalize_per_minibatch,
    ppo_config,
    ppo_loss,
)
from algos.registry import resolve_config
from kin_panda.vector import KinPandaReachVectorEnv
from tests.helpers import NaNRewards, RecordFinalObs

SMALL = {"n_steps": 128, "batch_size": 32, "n_epochs": 2, "seed": 0}


def small_agent(**overrides) -> PPO:
    return PPO(PPOConfig(**{**SMALL, **overrides}), env="KinPandaReach-v0")


# --- the loss ------------------------------------------------------------------------------
def test_clipped_surrogate_value_and_entropy_terms_on_hand_numbers():
    ratio = torch.tensor([1.5, 0.5, 1.1, 0.5])
    log_prob = torch.log(ratio).requires_grad_()
    advantages = torch.tensor([1.0, 1.0, -2.0, -1.0])
    values = torch.tensor([1.0, 2.0, 3.0, 4.0])
    returns, old_values = torch.ones(4), torch.zeros(4)
    entropy = torch.tensor(2.0)
    config = PPOConfig(clip_range=0.2, ent_coef=0.01, vf_coef=0.5)
    terms = ppo_loss(log_prob, torch.zeros(4), advantages, values, old_values, returns, entropy,
                     config)  # fmt: skip
    # min(rA, clip(r, 0.8, 1.2)A) = [1.2, 0.5, -2.2, -0.8]; the loss is minus their mean.
    assert terms.policy.item() == pytest.approx(0.325)
    assert terms.value.item() == pytest.approx(3.5)  # (0 + 1 + 4 + 9) / 4
    assert terms.entropy.item() == pytest.approx(-2.0)
    assert terms.total.item() == pytest.approx(0.325 - 0.01 * 2.0 + 0.5 * 3.5)
    terms.policy.backward()
    # Clipped samples get no gradient; the others -A r / 4.
    np.testing.assert_allclose(log_prob.grad.numpy(), [0.0, -0.125, 0.55, 0.0], atol=1e-6)

    clipped_vf = PPOConfig(clip_range_vf=0.5)
    terms = ppo_loss(log_prob, torch.zeros(4), advantages, values, old_values, returns, entropy,
                     clipped_vf)  # fmt: skip
    assert terms.value.item() == pytest.approx(0.25)  # values clipped to 0 + 0.5


def test_advantage_normalisation_is_sb3s():
    advantages = torch.tensor([1.0, 2.0, 3.0, 10.0])
    expected = (advantages.numpy() - 4.0) / (np.std(advantages.numpy(), ddof=1) + 1e-8)
    np.testing.assert_allclose(normalize_advantages(advantages).numpy(), expected, rtol=1e-6)


def test_per_minibatch_normalisation_equals_a_loop():
    advantages = torch.randn(70, generator=torch.Generator().manual_seed(0)) * 3 + 1
    for batch_size, rest in ((10, 70), (16, 70), (23, 70), (23, 70 - 23 * 3 + 1)):
        data = advantages[: 23 * 3 + 1] if rest == 70 - 23 * 3 + 1 else advantages
        expected = torch.cat(
            [normalize_advantages(b) if len(b) > 1 else b for b in data.split(batch_size)]
        )
        torch.testing.assert_close(normalize_per_minibatch(data, batch_size), expected)


def test_diag_gaussian_matches_torch_distributions():
    torch.manual_seed(0)
    mean, log_std, x = torch.randn(5, 7), torch.randn(7), torch.randn(5, 7)
    reference = torch.distributions.Normal(mean, log_std.exp())
    expected = reference.log_prob(x).sum(-1)
    torch.testing.assert_close(diag_gaussian_log_prob(x, mean, log_std), expected)
    torch.testing.assert_close(diag_gaussian_entropy(log_std), reference.entropy().sum(-1)[0])


# --- flat parameters and clipping ------------------------------------------------------------
def test_flat_parameters_keep_autograd_and_clip_as_torch():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2))
    reference = copy.deepcopy(net)
    flat = FlatParameters(list(net.parameters()))
    x = torch.randn(16, 4)
    for _ in range(2):  # the second pass checks in-place accumulation after zero_grad
        flat.zero_grad()
        reference.zero_grad()
        (net(x) ** 2).sum().backward()
        (reference(x) ** 2).sum().backward()
        expected = torch.cat([p.grad.reshape(-1) for p in reference.parameters()])
        torch.testing.assert_close(flat.grad, expected)
        torch.testing.assert_close(torch.cat([p.grad.reshape(-1) for p in net.parameters()]),
                                   flat.grad)  # fmt: skip
    norm = flat.clip_grad_norm_(0.1)
    expected_norm = nn.utils.clip_grad_norm_(reference.parameters(), 0.1)
    torch.testing.assert_close(norm, expected_norm)
    clipped = torch.cat([p.grad.reshape(-1) for p in reference.parameters()])
    torch.testing.assert_close(flat.grad, clipped)
    assert torch.linalg.vector_norm(flat.grad).item() == pytest.approx(0.1, rel=1e-4)
    # The optimiser steps the flat tensor and the modules see it.
    optimizer = torch.optim.SGD([flat.param], lr=1.0)
    before = net[0].weight.detach().clone()
    optimizer.step()
    torch.testing.assert_close(net[0].weight.detach(), before - net[0].weight.grad)


def test_flat_adam_is_torchs_adam():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(4, 8), nn.Tanh(), nn.Linear(8, 2))
    reference = copy.deepcopy(net)
    ours = Adam(FlatParameters(list(net.parameters())), lr=1e-2, eps=1e-5)
    theirs = torch.optim.Adam(reference.parameters(), lr=1e-2, eps=1e-5)
    for step in range(50):
        x = torch.randn(16, 4, generator=torch.Generator().manual_seed(step))
        ours.flat.zero_grad()
        theirs.zero_grad()
        (net(x) ** 2).mean().backward()
        (reference(x) ** 2).mean().backward()
        ours.step()
        theirs.step()
    for mine, reference_param in zip(net.parameters(), reference.parameters(), strict=True):
        torch.testing.assert_close(mine, reference_param, rtol=1e-5, atol=1e-6)
    assert ours.steps == 50
    state = ours.state_dict()
    other = Adam(FlatParameters(list(copy.deepcopy(net).parameters())), lr=1.0)
    other.load_state_dict(state)
    assert other.lr == 1e-2 and other.eps == 1e-5 and other.steps == 50
    torch.testing.assert_close(other.exp_avg_sq, ours.exp_avg_sq)
    with pytest.raises(RuntimeError, match="optimiser state of"):
        Adam(FlatParameters([nn.Parameter(torch.zeros(3))]), lr=1.0).load_state_dict(state)


def test_each_update_clips_the_global_gradient_norm(monkeypatch):
    agent = small_agent(max_grad_norm=0.05, learning_rate=1e-3)
    norms = []
    original = agent.optimizer.step

    def step(*args, **kwargs):
        norms.append(torch.linalg.vector_norm(agent.flat.grad).item())
        return original(*args, **kwargs)

    monkeypatch.setattr(agent.optimizer, "step", step)
    agent.learn(128)
    assert len(norms) == 2 * 128 // 32
    assert max(norms) <= 0.05 * (1 + 1e-4)


def test_numpy_actor_matches_the_torch_actor():
    agent = small_agent(net_arch=(32, 16), activation="elu")
    obs = np.random.default_rng(0).normal(size=(9, 13)).astype(np.float32)
    mean, _ = numpy_mlp(agent.policy.actor_layers(), obs, "elu", 2)
    with torch.no_grad():
        torch_mean, _, _ = agent.policy(torch.from_numpy(obs))
    np.testing.assert_allclose(mean, torch_mean.numpy(), atol=1e-6)
    weight = torch.ones(2, 3)
    layers = numpy_layers([weight], [torch.zeros(3)])
    assert layers[0][0].dtype == np.float32
    weight.add_(1.0)  # views, not copies: they follow in-place optimiser steps
    assert layers[0][0][0, 0] == 2.0


# --- rollouts --------------------------------------------------------------------------------
def test_rollout_bootstraps_truncation_from_the_true_final_observation():
    env = RecordFinalObs(KinPandaReachVectorEnv(num_envs=2, max_episode_steps=7))
    agent = PPO(PPOConfig(n_steps=32, batch_size=32, n_envs=2, gae_lambda=0.0, seed=1), env=env)
    with torch.no_grad():  # a critic with a spread of values, so that the states can be told apart
        agent.policy.value_head.weight.mul_(100.0)
    rollout = agent._collect_rollout().reshape(32, 2, -1)
    _, _, _, values, _, returns = agent._split(rollout.reshape(64, -1))
    values, returns = values.reshape(32, 2), returns.reshape(32, 2)
    ends = [(t, i) for t in range(32) for i in range(2) if (t + 1) % 7 == 0]
    assert len(env.finals) == 4 and sum(len(f) for f in env.finals) == len(ends)
    final_obs = torch.from_numpy(np.concatenate(env.finals).astype(np.float32))
    with torch.no_grad():
        final_values = agent.policy.value(final_obs)
    obs = rollout[..., : agent.obs_dim]
    for k, (t, i) in enumerate(ends):
        # lambda = 0: the target is r + gamma V(final obs), so r is recovered from it.
        reward = (returns[t, i] - 0.99 * final_values[k]).item()
        distance = np.linalg.norm(final_obs[k, 7:10] - final_obs[k, 10:13])
        assert reward == pytest.approx(-distance, abs=1e-5)
        # ... and the test can tell it from V(the next episode's first observation).
        with torch.no_grad():
            wrong = agent.policy.value(obs[t + 1, i][None]).item() if t + 1 < 32 else 0.0
        assert abs(final_values[k].item() - wrong) > 1e-2


def test_rollout_log_probs_are_the_policys_density_of_the_stored_actions():
    for use_sde in (False, True):
        agent = small_agent(use_sde=use_sde, sde_sample_freq=8, n_envs=4)
        rollout = agent._collect_rollout()
        obs, actions, log_probs, values, _, _ = agent._split(rollout)
        with torch.no_grad():
            again, _, values_again = agent.policy.evaluate(obs, actions)
            mean, latent, _ = agent.policy(obs)
        torch.testing.assert_close(again, log_probs)
        torch.testing.assert_close(values_again, values)
        z = (actions - mean) / agent.policy.std(latent)
        assert abs(z.mean().item()) < 0.05 and z.std().item() == pytest.approx(1.0, abs=0.05)
        assert actions.abs().max() > 1.0 or use_sde  # unclipped samples are stored


def test_episode_stats_over_a_rollout_match_step_by_step():
    rng = np.random.default_rng(0)
    T, N = 30, 3
    rewards = rng.normal(size=(T, N))
    terminated = rng.random((T, N)) < 0.1
    truncated = rng.random((T, N)) < 0.1
    success = terminated.copy()
    batched, stepwise = EpisodeStats(N), EpisodeStats(N)
    batched.update_rollout(rewards[:12], terminated[:12], truncated[:12], success[:12])
    batched.update_rollout(rewards[12:], terminated[12:], truncated[12:], success[12:])
    returns, lengths, episodes = np.zeros(N), np.zeros(N, int), []
    for t in range(T):
        stepwise.update(rewards[t], terminated[t], truncated[t], {"is_success": success[t]})
        returns += rewards[t]
        lengths += 1
        for i in np.flatnonzero(terminated[t] | truncated[t]):
            episodes.append((returns[i], lengths[i], success[t, i]))
            returns[i], lengths[i] = 0, 0
    for stats in (batched, stepwise):
        np.testing.assert_allclose(list(stats.recent_returns), [e[0] for e in episodes])
        assert list(stats.recent_lengths) == [e[1] for e in episodes]
        assert list(stats.recent_success) == [e[2] for e in episodes]
        np.testing.assert_allclose(stats.returns, returns)
        np.testing.assert_array_equal(stats.lengths, lengths)


def test_episode_means_wait_until_every_sub_env_has_finished_an_episode():
    # Two sub-envs: the first ends a quick success at t=2, the second runs on. Until the second
    # ends an episode the window holds only the survivor: no mean is reported.
    stats = EpisodeStats(2)
    rewards, none = -np.ones((3, 2)), np.zeros((3, 2), dtype=bool)
    quick = none.copy()
    quick[2, 0] = True
    stats.update_rollout(rewards, quick, none, quick)
    early = stats.summary()
    assert early["episodes"] == 1.0
    assert all(np.isnan(early[k]) for k in ("ep_rew_mean", "ep_len_mean", "success_rate"))
    limit = none.copy()
    limit[1, 1] = True  # the second sub-env's time limit, 5 steps in (the first's took 3)
    stats.update_rollout(rewards, none, limit, none)
    assert stats.summary() == {"episodes": 2.0, "ep_rew_mean": -4.0, "ep_len_mean": 4.0,
                               "success_rate": 0.5}  # fmt: skip


def test_a_batched_runs_first_curve_point_is_not_a_survivors_average():
    # batched-64 (64 sub-envs x 32 steps, 50-step limit): after the first rollout only quick
    # episodes have ended (issue 21: 10 episodes, all successes, ep_rew_mean -1.37); after the
    # second every sub-env has met its time limit or the goal.
    config = resolve_config("ppo", "batched-64", {"seed": 0})
    seen = []
    PPO(config, env="KinPandaReach-v0").learn(3 * 2048, callback=lambda a, m: seen.append(m))
    first, second = seen[0], seen[1]
    assert 0 < first["episodes"] < 64 and np.isnan(first["ep_rew_mean"])
    assert np.isnan(first["success_rate"])
    assert second["episodes"] >= 64 and np.isfinite(second["ep_rew_mean"])
    assert second["success_rate"] < 1.0


# --- training --------------------------------------------------------------------------------
METRICS = {"timesteps", "updates", "episodes", "ep_rew_mean", "ep_len_mean", "success_rate"}
METRICS |= {"policy_loss", "value_loss", "entropy_loss", "approx_kl", "clip_fraction", "loss"}
METRICS |= {"explained_variance", "std", "epochs", "steps_per_s", "wall_s"}


def test_smoke_two_updates_give_finite_metrics():
    seen = []
    agent = small_agent(n_envs=2, n_steps=64)
    agent.learn(256, callback=lambda a, m: seen.append(m))
    assert [m["updates"] for m in seen] == [1.0, 2.0]
    assert seen[-1]["timesteps"] == 256 == agent.num_timesteps
    assert set(seen[-1]) == METRICS
    assert all(math.isfinite(v) for m in seen for v in m.values() if v == v)
    assert seen[-1]["episodes"] >= 4 and seen[-1]["ep_len_mean"] <= 50
    assert 0 <= seen[-1]["clip_fraction"] < 1 and seen[-1]["approx_kl"] > 0


def test_learn_treats_subnormals_as_zero_unless_told_not_to():
    modes = []
    for flush in (True, False):
        agent = small_agent(n_steps=64)
        agent.flush_denormals = flush
        agent.learn(64, callback=lambda a, m: modes.append(flushing_denormals()))
    assert modes == [True, False] and not flushing_denormals()


def test_flushing_subnormals_leaves_a_small_ppo_bit_identical():
    params = []
    for flush in (True, False):
        agent = small_agent(n_steps=64)
        agent.flush_denormals = flush
        agent.learn(128)
        params.append(agent.flat.param.detach().clone())
    assert torch.equal(*params)


def test_gsde_trains():
    seen = []
    agent = small_agent(use_sde=True, sde_sample_freq=4, n_envs=2, n_steps=64, log_std_init=-1)
    agent.learn(256, callback=lambda a, m: seen.append(m))
    assert len(seen) == 2 and all(math.isfinite(seen[-1][k]) for k in ("loss", "std"))
    assert agent.policy.sde.log_std.grad is not None and not agent.policy.log_std.requires_grad


def test_callback_false_stops_and_target_kl_stops_epochs():
    seen = []
    agent = small_agent(target_kl=1e-9, n_epochs=10)
    agent.learn(10_000, callback=lambda a, m: seen.append(m) or False)
    assert len(seen) == 1 and agent.num_timesteps == 128
    assert seen[0]["epochs"] == 1.0  # KL > 1.5 target after the first step: stop the epochs


def test_same_seed_same_numbers():
    def run():
        seen = []
        small_agent(n_envs=3, use_sde=False).learn(384, callback=lambda a, m: seen.append(m))
        return [{k: v for k, v in m.items() if k not in ("steps_per_s", "wall_s")} for m in seen]

    first, second = run(), run()
    assert first == second
    third = []
    PPO(PPOConfig(**{**SMALL, "seed": 1, "n_envs": 3}), env="KinPandaReach-v0").learn(
        384, callback=lambda a, m: third.append(m["loss"])
    )
    assert third != [m["loss"] for m in first]


def test_predict_single_and_batched():
    agent = small_agent()
    obs = np.random.default_rng(0).normal(size=(6, 13)).astype(np.float32)
    batch = agent.predict(obs)
    assert batch.shape == (6, 7) and np.abs(batch).max() <= 1.0
    np.testing.assert_allclose(agent.predict(obs[2]), batch[2], atol=1e-7)
    stochastic = agent.predict(obs, deterministic=False)
    assert stochastic.shape == (6, 7) and not np.array_equal(stochastic, batch)


# --- files -----------------------------------------------------------------------------------
def test_save_load_round_trip(tmp_path):
    agent = small_agent()
    agent.learn(128)
    path = tmp_path / "ppo.pt"
    agent.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["ppo.pt"]  # no temporary left behind
    loaded = PPO.load(path)
    assert loaded.config == agent.config and loaded.num_timesteps == 128
    obs = np.random.default_rng(1).normal(size=(5, 13)).astype(np.float32)
    np.testing.assert_array_equal(loaded.predict(obs), agent.predict(obs))
    torch.testing.assert_close(loaded.optimizer.state_dict(), agent.optimizer.state_dict())
    resumed = PPO.load(path, env="KinPandaReach-v0")
    resumed.learn(128)
    assert resumed.num_timesteps == 256 and resumed.num_updates == 2
    with pytest.raises(ValueError, match="no env"):
        loaded.learn(128)


def test_save_is_atomic(tmp_path, monkeypatch):
    agent = small_agent()
    path = tmp_path / "ppo.pt"
    agent.save(path)
    before = path.read_bytes()

    def crash(*args):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", crash)
    agent.learn(128)
    with pytest.raises(OSError, match="disk full"):
        agent.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["ppo.pt"]


def test_loading_foreign_or_corrupt_files_fails_clearly(tmp_path):
    with pytest.raises(AgentFileError, match="no such checkpoint"):
        PPO.load(tmp_path / "missing.pt")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(os.urandom(300))
    with pytest.raises(AgentFileError, match="not a readable kin-panda checkpoint"):
        PPO.load(garbage)
    agent = small_agent()
    good = tmp_path / "good.pt"
    agent.save(good)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:-200])
    with pytest.raises(AgentFileError, match="not a readable"):
        PPO.load(truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(AgentFileError, match="not a kin-panda checkpoint"):
        PPO.load(foreign)

    class Other(PPO):
        algo = "other"

    with pytest.raises(AgentFileError, match="a ppo checkpoint, not other"):
        Other.load(good)
    wide = small_agent(net_arch=(32, 32))
    wide_path = tmp_path / "wide.pt"
    wide.save(wide_path)
    payload = torch.load(wide_path, weights_only=True)
    payload["config"]["net_arch"] = [64, 64]
    torch.save(payload, wide_path)
    with pytest.raises(AgentFileError, match="weights do not fit"):
        PPO.load(wide_path)


# --- the non-finite guard --------------------------------------------------------------------
def test_non_finite_weights_loss_or_parameters_stop_training_with_a_clear_error():
    agent = small_agent()
    with torch.no_grad():
        agent.policy.mean_head.weight[0, 0] = float("nan")
    with pytest.raises(NonFiniteError, match="non-finite actor weights at update 0"):
        agent.learn(128)

    env = NaNRewards(KinPandaReachVectorEnv(num_envs=1))  # the env's, not a divergence
    agent = PPO(PPOConfig(**SMALL), env=env)
    with pytest.raises(EnvOutputError, match=r"non-finite reward .* by env step 1:"):
        agent.learn(128)

    net = nn.Linear(2, 2)
    with torch.no_grad():
        net.bias[1] = float("inf")
    with pytest.raises(NonFiniteError, match="parameter bias at update 5"):
        check_parameters_finite(net, 5)


# --- learning --------------------------------------------------------------------------------
@pytest.mark.slow
def test_batched_preset_learns_to_reach_in_100k_steps():
    agent = PPO(ppo_config("batched-64", seed=0), env="KinPandaReach-v0")
    agent.learn(100_000)
    assert evaluate(agent).success_rate >= 0.80


@pytest.mark.slow
def test_sb3_preset_learns_to_reach_in_100k_steps():
    """The issue's learning test: SB3's defaults, one env, seed 0, >= 80% 5-step success on
    the paper's 100,000-target test after 100,000 env steps (about 40 s on 2 cores)."""
    agent = PPO(ppo_config("sb3", seed=0), env="KinPandaReach-v0")
    agent.learn(100_000)
    result = evaluate(agent)
    assert result.n_targets == 100_000 and result.max_steps == 5
    assert result.success_rate >= 0.80
    # A trained policy stays under the oracle's ceiling for the same targets (a subset: the
    # ceiling costs about 1.3 s per 1,000 targets).
    subset = evaluate(agent, n_targets=2_000, with_ceiling=True)
    assert subset.ceiling is not None and subset.success_rate <= subset.ceiling
