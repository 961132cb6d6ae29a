"""SAC: config against SB3, the loss terms on hand numbers, the buffer, gSDE, files, learning."""

import inspect
import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import stable_baselines3 as sb3
import torch
from gymnasium.vector import AutoresetMode
from scipy.stats import norm
from stable_baselines3.common.logger import configure
from torch import nn

import kin_panda  # noqa: F401
from algos.core.agent import AgentFileError, NonFiniteError, denormals_as_zero, flushing_denormals
from algos.core.buffers import ReplayBuffer
from algos.core.config import config_to_dict, load_config, save_config
from algos.core.distributions import StateDependentNoise, squashed_gaussian_log_prob
from algos.core.envs import EnvOutputError
from algos.core.networks import StackedMLP
from algos.core.optim import polyak_update
from algos.evaluate import evaluate
from algos.pendulum import ZOO, mean_return
from algos.pendulum import main as pendulum_main
from algos.ppo import PPO, PPOConfig, ppo_config
from algos.sac import (
    PRESETS,
    SAC,
    SACConfig,
    actor_loss,
    copy_sac_into_sb3,
    critic_loss,
    sac_config,
    sb3_sac,
    soft_target,
    temperature_loss,
)
from kin_panda.vector import KinPandaReachVectorEnv
from tests.helpers import NaNRewards, RecordFinalObs, same_minibatch

SMALL = {"learning_starts": 50, "batch_size": 32, "net_arch": (32, 32), "seed": 0}
SB3_ONLY = {"self", "policy", "env", "action_noise", "replay_buffer_class"}
SB3_ONLY |= {"replay_buffer_kwargs", "optimize_memory_usage", "stats_window_size"}
SB3_ONLY |= {"tensorboard_log", "policy_kwargs", "verbose", "seed", "device", "_init_setup_model"}


# --- the config ------------------------------------------------------------------------------
def test_every_sb3_sac_argument_is_a_field_with_sb3s_default():
    signature = inspect.signature(sb3.SAC.__init__).parameters
    ours = SACConfig()
    for name, parameter in signature.items():
        if name in SB3_ONLY:
            continue
        default = parameter.default
        if name == "ent_coef":
            assert default == "auto" and ours.learn_ent_coef and ours.ent_coef == 1.0
        elif name == "target_entropy":
            assert default == "auto" and ours.target_entropy is None
        elif name == "n_steps":
            assert default == 1  # SB3's n-step returns: off by default; ours are 1-step
        else:
            assert getattr(ours, name) == default, name


def test_policy_defaults_match_sb3s_sac_policy():
    model = sb3.SAC("MlpPolicy", gym.make("KinPandaReach-v0"), device="cpu")
    ours = SACConfig()
    assert model.policy.net_arch == list(ours.net_arch)
    assert model.actor.latent_pi[1].__class__ is nn.ReLU and ours.activation == "relu"
    assert model.policy.actor_kwargs["log_std_init"] == ours.log_std_init == -3
    assert model.policy.actor_kwargs["clip_mean"] == ours.clip_mean == 2.0
    assert model.critic.n_critics == 2
    assert model.actor.optimizer.defaults["eps"] == 1e-8  # PyTorch's default, which we use
    assert model.target_entropy == -7.0 == SAC(ours).target_entropy


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("learning_rate", 0.0),
        ("buffer_size", 0),
        ("learning_starts", -1),
        ("batch_size", 0),
        ("tau", 0.0),
        ("tau", 1.5),
        ("gamma", 0.0),
        ("train_freq", 0),
        ("gradient_steps", 0),
        ("gradient_steps", -2),
        ("ent_coef", -0.1),
        ("target_update_interval", 0),
        ("target_entropy", float("nan")),
        ("sde_sample_freq", 0),
        ("net_arch", ()),
        ("activation", "gelu"),
        ("clip_mean", 0.0),
    ],
)
def test_impossible_values_raise_naming_field_and_value(field, value):
    with pytest.raises(ValueError) as error:
        SACConfig(**{field: value})
    assert str(error.value).startswith(f"{field}={value!r}: must be ")


def test_a_learned_temperature_needs_a_positive_start():
    with pytest.raises(ValueError, match=r"ent_coef=0\.0: must be > 0 when learned"):
        SACConfig(ent_coef=0.0)
    assert SACConfig(ent_coef=0.0, learn_ent_coef=False).ent_coef == 0.0


def test_presets_are_the_protocols_tables():
    assert sac_config("sb3") == SACConfig()
    default = sac_config("paper-default")
    assert (default.learning_starts, default.ent_coef, default.learn_ent_coef) == (1000, 0.2, False)
    best = sac_config("paper-best")
    assert (best.buffer_size, best.learning_starts, best.batch_size) == (79_709, 7_126, 104)
    assert (best.tau, best.gamma, best.learning_rate) == (0.03448, 0.92097, 0.000728)
    assert (best.ent_coef, best.learn_ent_coef) == (0.008345, False)
    assert (best.target_update_interval, best.gradient_steps, best.use_sde) == (40, 10, True)


# --- the maths -------------------------------------------------------------------------------
def test_squashed_gaussian_log_prob_is_the_density_of_tanh_of_a_gaussian():
    """Against the numerical derivative of the CDF P(tanh(u) <= a) = Phi((atanh a - m) / s)."""
    mean, std = np.array([0.3, -1.0, 0.0]), np.array([0.5, 1.2, 2.0])
    u = np.array([0.1, -0.4, 1.5])
    a, h = np.tanh(u), 1e-6
    cdf = lambda x: norm.cdf((np.arctanh(x) - mean) / std)  # noqa: E731
    density = (cdf(a + h) - cdf(a - h)) / (2 * h)
    ours = squashed_gaussian_log_prob(
        torch.tensor(u)[None], torch.tensor(mean)[None], torch.tensor(std)[None], eps=0.0
    )
    assert ours.item() == pytest.approx(np.log(density).sum(), rel=1e-6)
    # SB3's 1e-6 inside the log keeps |a| -> 1 finite.
    extreme = squashed_gaussian_log_prob(
        torch.tensor([[30.0]]), torch.zeros(1, 1), torch.ones(1, 1)
    )
    assert torch.isfinite(extreme).all()


def test_soft_target_on_hand_numbers():
    rewards, terminated = torch.tensor([1.0, 2.0]), torch.tensor([0.0, 1.0])
    next_q = torch.tensor([[3.0, 5.0], [4.0, 1.0]])  # (critic, batch): minimum [3, 1]
    next_log_prob = torch.tensor([-1.0, 0.5])
    target = soft_target(rewards, terminated, next_q, next_log_prob, 0.1, 0.9)
    # [1 + 0.9 * (3 + 0.1), 2 + 0 (terminal: no bootstrap)]
    torch.testing.assert_close(target, torch.tensor([3.79, 2.0]))


def test_critic_and_actor_losses_on_hand_numbers():
    q = torch.tensor([[1.0, 2.0], [3.0, 0.0]])
    assert critic_loss(q, torch.tensor([1.0, 1.0])).item() == pytest.approx(0.5 * (0.5 + 2.5))
    log_prob = torch.tensor([-2.0, 0.0])
    # mean(0.5 * log_prob - min_i q_i) = mean([-1 - 1, 0 - 0]) = -1
    assert actor_loss(q, log_prob, 0.5).item() == pytest.approx(-1.0)


def test_polyak_update_on_hand_numbers():
    target, source = torch.tensor([1.0, 2.0]), torch.tensor([3.0, 4.0])
    polyak_update(target, source, 0.1)
    torch.testing.assert_close(target, torch.tensor([1.2, 2.2]))
    polyak_update(target, source, 1.0)
    torch.testing.assert_close(target, source)


@pytest.mark.parametrize(("log_prob", "direction"), [([1.0, 3.0], -1), ([10.0, 12.0], 1)])
def test_temperature_rises_below_the_target_entropy_and_falls_above(log_prob, direction):
    log_alpha = torch.tensor([math.log(0.5)], requires_grad=True)
    loss = temperature_loss(log_alpha, torch.tensor(log_prob), target_entropy=-7.0)
    loss.backward()
    # d loss / d log alpha = -mean(log_prob + target); a descent step moves by -grad.
    assert log_alpha.grad.item() == pytest.approx(-(np.mean(log_prob) - 7.0))
    assert np.sign(-log_alpha.grad.item()) == direction
    balanced = temperature_loss(log_alpha, torch.tensor([7.0, 7.0]), -7.0)  # entropy -7
    assert balanced.item() == 0.0


def test_gsde_noise_variance_is_its_formula():
    torch.manual_seed(0)
    sde = StateDependentNoise(4, 2, log_std_init=-1.0)
    with torch.no_grad():
        sde.log_std.add_(torch.randn(4, 2) * 0.3)
    latent = torch.tensor([[0.5, -1.0, 2.0, 0.1]])
    sde.resample(200_000, torch.Generator().manual_seed(1))
    noise = sde.noise(latent.expand(200_000, 4)).detach()
    expected = (latent**2 @ sde.log_std.exp() ** 2).squeeze(0)
    torch.testing.assert_close(noise.var(dim=0), expected, rtol=0.02, atol=0)
    torch.testing.assert_close(sde.action_std(latent)[0] ** 2, expected + 1e-6)
    # Theta is a reparametrised draw: a loss on the noise reaches sigma.
    sde.resample(1)
    sde.noise(latent).sum().backward()
    assert sde.log_std.grad is not None and sde.log_std.grad.abs().sum() > 0


# --- the replay buffer -----------------------------------------------------------------------
def test_replay_buffer_wraps_samples_and_round_trips():
    buffer = ReplayBuffer(5, obs_dim=2, action_dim=1)
    assert buffer.nbytes == 5 * (2 * 2 + 1 + 2) * 4
    for step in range(3):  # 3 steps of 2 sub-envs = 6 rows into 5: the oldest is overwritten
        obs = np.full((2, 2), step, dtype=np.float32) + [[0.0], [0.5]]
        buffer.add(obs, obs[:, :1], np.array([step, -step], np.float32), obs + 1,
                   np.array([False, True]))  # fmt: skip
    assert buffer.size == 5 and buffer.pos == 1
    assert sorted(buffer.rows[:, 0].tolist()) == [0.5, 1.0, 1.5, 2.0, 2.5]
    batch = buffer.sample(64, torch.Generator().manual_seed(0))
    assert batch.obs.shape == (64, 2) and batch.actions.shape == (64, 1)
    assert batch.rewards.shape == batch.terminated.shape == (64,)
    torch.testing.assert_close(batch.next_obs, batch.obs + 1)
    assert set(batch.terminated.tolist()) == {0.0, 1.0}
    other = ReplayBuffer(5, 2, 1)
    other.load_state_dict(buffer.state_dict())
    torch.testing.assert_close(other.rows, buffer.rows)
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(3, 2, 1).sample(1, torch.Generator())
    assert ReplayBuffer(1_000_000, 13, 7).nbytes == 140_000_000  # the task at SB3's default


def test_the_buffer_stores_final_observations_and_masks_timeouts():
    env = RecordFinalObs(KinPandaReachVectorEnv(num_envs=2, max_episode_steps=3))
    agent = SAC(SACConfig(**{**SMALL, "learning_starts": 1000, "n_envs": 2}), env=env)
    agent.learn(12)  # 6 vector steps, all random: two time limits per sub-env, no update
    rows = agent.buffer.split(agent.buffer.rows[: agent.buffer.size])
    obs, next_obs = rows.obs.reshape(6, 2, -1), rows.next_obs.reshape(6, 2, -1)
    finals = iter(np.concatenate(env.finals))
    for t in range(6):
        for i in range(2):
            if (t + 1) % 3 == 0:  # truncated: the true final obs, and no terminal flag
                np.testing.assert_array_equal(next_obs[t, i].numpy(), next(finals))
                assert not torch.equal(next_obs[t, i], obs[t + 1, i]) if t < 5 else True
            elif t < 5:
                torch.testing.assert_close(next_obs[t, i], obs[t + 1, i])
    assert rows.terminated.sum() == 0  # random arms rarely reach; time limits never count


# --- training --------------------------------------------------------------------------------
METRICS = {"timesteps", "gradient_steps", "episodes", "ep_rew_mean", "ep_len_mean"}
METRICS |= {"success_rate", "critic_loss", "actor_loss", "ent_coef_loss", "ent_coef"}
METRICS |= {"steps_per_s", "gradient_steps_per_s", "wall_s"}


def test_smoke_updates_give_finite_metrics():
    seen = []
    agent = SAC(SACConfig(**SMALL), env="KinPandaReach-v0")
    agent.learn(300, callback=lambda a, m: seen.append(m), log_interval=100)
    assert [m["timesteps"] for m in seen] == [100.0, 200.0, 300.0]
    assert set(seen[-1]) == METRICS
    assert seen[-1]["gradient_steps"] == 250 == agent.num_gradient_steps
    assert all(math.isfinite(seen[-1][k]) for k in METRICS - {"success_rate"})
    assert seen[-1]["ent_coef"] < 1.0  # alpha has moved from its start


def test_gsde_and_fixed_temperature_train():
    seen = []
    config = SACConfig(**SMALL, use_sde=True, sde_sample_freq=4, learn_ent_coef=False,
                       ent_coef=0.05, gradient_steps=2, target_update_interval=3)  # fmt: skip
    agent = SAC(config, env="KinPandaReach-v0")
    agent.learn(200, callback=lambda a, m: seen.append(m), log_interval=200)
    assert seen[-1]["ent_coef"] == 0.05 and seen[-1]["gradient_steps"] == 300
    assert math.isfinite(seen[-1]["critic_loss"])
    assert agent.actor.sde.log_std.grad is not None


def test_target_update_counting_follows_sb3_or_the_global_count():
    def moves(per_call: bool) -> int:
        config = SACConfig(**SMALL, gradient_steps=1, target_update_interval=4,
                           target_update_per_call=per_call)  # fmt: skip
        agent = SAC(config, env="KinPandaReach-v0")
        agent.learn(51)  # warm-up, then gradient step 0; each further env step runs one
        count = 0
        original = agent.target_flat.param.detach().clone()
        for _ in range(4):
            before = agent.target_flat.param.detach().clone()
            agent.learn(1)
            count += int(not torch.equal(before, agent.target_flat.param))
        assert not torch.equal(original, agent.target_flat.param)
        return count

    # SB3: the index of range(1) is 0 at every call, so the targets move at every step.
    # Global: gradient steps 1, 2, 3, 4 follow step 0, and only the 4th is a multiple of 4.
    assert moves(True) == 4 and moves(False) == 1


@pytest.mark.parametrize("mode", [{}, {"compute_dtype": "bfloat16"}, {"engine": "numpy"}],
                         ids=["float32", "bfloat16", "numpy engine"])  # fmt: skip
@pytest.mark.slow
def test_same_seed_same_numbers(mode):
    def run(seed):
        seen = []
        config = SACConfig(**{**SMALL, "seed": seed}, **mode)
        SAC(config, env="KinPandaReach-v0").learn(
            200, callback=lambda a, m: seen.append(m), log_interval=100
        )
        return [{k: v for k, v in m.items() if "per_s" not in k and k != "wall_s"} for m in seen]

    assert run(0) == run(0)
    assert run(0) != run(1)


def subnormal_count(*tensors: torch.Tensor) -> int:
    tiny = torch.finfo(torch.float32).tiny
    return sum(int(((t != 0) & (t.abs() < tiny)).sum()) for t in tensors)


@pytest.fixture
def one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.slow
def test_learn_treats_subnormals_as_zero_and_restores_the_mode(one_torch_thread):
    """Adam's first moments of dead ReLU units sink into the subnormal floats (slow on x86):
    ``learn`` flushes them unless ``flush_denormals`` is off, and leaves the caller's mode.
    The mode is the calling thread's (``denormals_as_zero``) and the fused Adam kernel splits
    its work over the intra-op threads, so this runs on one thread, as ``algos.train`` does."""
    config = SACConfig(**SMALL, gradient_steps=4, learning_rate=3e-3)
    counts, modes = {}, {}
    for flush in (False, True):
        agent = SAC(config, env="KinPandaReach-v0")
        agent.flush_denormals = flush
        record = lambda a, m, flush=flush: modes.setdefault(flush, flushing_denormals())  # noqa: E731
        agent.learn(400, callback=record, log_interval=400)
        assert not flushing_denormals()
        optimisers = (agent.critic_optimizer, agent.actor_optimizer)
        counts[flush] = subnormal_count(*(o.exp_avg for o in optimisers),
                                        *(o.exp_avg_sq for o in optimisers))  # fmt: skip
    assert modes == {False: False, True: True}
    assert counts[False] > 0 and counts[True] == 0


def test_denormals_as_zero_nests_and_restores():
    assert not flushing_denormals()
    with denormals_as_zero():
        assert flushing_denormals()
        assert float(torch.tensor([1e-39]) * 1.0) == 0.0
        with denormals_as_zero(False):
            assert not flushing_denormals()
        assert flushing_denormals()
    assert not flushing_denormals()
    assert float(torch.tensor([1e-39]) * 1.0) > 0.0


def test_predict_single_and_batched():
    agent = SAC(SACConfig(**SMALL))
    obs = np.random.default_rng(0).normal(size=(4, 13)).astype(np.float32)
    batch = agent.predict(obs)
    assert batch.shape == (4, 7) and np.abs(batch).max() < 1.0
    np.testing.assert_allclose(agent.predict(obs[1]), batch[1], atol=1e-7)


def test_save_load_round_trip_with_and_without_the_buffer(tmp_path):
    agent = SAC(SACConfig(**SMALL), env="KinPandaReach-v0")
    agent.learn(100)
    agent.save(tmp_path / "sac.pt")
    agent.save(tmp_path / "sac_buffer.pt", include_buffer=True)
    assert (tmp_path / "sac_buffer.pt").stat().st_size > (tmp_path / "sac.pt").stat().st_size
    loaded = SAC.load(tmp_path / "sac.pt")
    obs = np.random.default_rng(1).normal(size=(3, 13)).astype(np.float32)
    np.testing.assert_array_equal(loaded.predict(obs), agent.predict(obs))
    assert loaded.num_gradient_steps == agent.num_gradient_steps and loaded.buffer.size == 0
    with_buffer = SAC.load(tmp_path / "sac_buffer.pt", env="KinPandaReach-v0")
    assert with_buffer.buffer.size == 100
    torch.testing.assert_close(with_buffer.buffer.rows[:100], agent.buffer.rows[:100])
    with_buffer.learn(50)
    PPO(PPOConfig(n_steps=64, batch_size=32)).save(tmp_path / "ppo.pt")
    with pytest.raises(AgentFileError, match="a ppo checkpoint, not sac"):
        SAC.load(tmp_path / "ppo.pt")


def test_a_diverging_run_stops_with_a_clear_error():
    agent = SAC(SACConfig(**SMALL), env="KinPandaReach-v0")
    with torch.no_grad():
        agent.critic.parameters().__next__().view(-1)[0] = float("nan")
    with pytest.raises(NonFiniteError, match="non-finite critic loss at update 0"):
        agent.learn(100)
    # NaN rewards are the env's, named where they enter the buffer (issue 50 item 8)
    agent = SAC(SACConfig(**SMALL), env=NaNRewards(KinPandaReachVectorEnv(num_envs=1)))
    with pytest.raises(EnvOutputError, match=r"non-finite reward .* by env step 1:"):
        agent.learn(100)


# --- bf16 products (compute_dtype) ----------------------------------------------------------
def test_bf16_products_keep_float32_weights_outputs_and_gradients():
    """The products run in bf16 (the outputs differ from float32's), within bf16's rounding,
    and what leaves the network (outputs, the weights' and the input's gradients) is float32."""
    torch.manual_seed(0)
    exact = StackedMLP(2, 20, (64, 64), "relu", 1)
    low = StackedMLP(2, 20, (64, 64), "relu", 1, compute_dtype="bfloat16")
    low.load_state_dict(exact.state_dict())
    results = []
    for net in (exact, low):
        x = torch.randn(128, 20, generator=torch.Generator().manual_seed(1), requires_grad=True)
        y = net(x)
        (y.square().mean() + net(x, frozen=True).mean()).backward()
        results.append((y.detach(), x.grad, [p.grad for p in net.parameters()]))
        assert y.dtype == x.grad.dtype == torch.float32
        assert all(p.dtype == p.grad.dtype == torch.float32 for p in net.parameters())
    (y32, x32, g32), (y16, x16, g16) = results
    assert not torch.equal(y16, y32)

    def relative(a: torch.Tensor, b: torch.Tensor) -> float:
        return float((a - b).norm() / b.norm())

    assert relative(y16, y32) < 0.02 and relative(x16, x32) < 0.05
    assert all(relative(a, b) < 0.05 for a, b in zip(g16, g32, strict=True))


def test_compute_dtype_is_written_only_when_set(tmp_path):
    """Earlier configs' data (their files, the trial hashes and the record comparisons made
    of it) stay what they were; a bf16 config round-trips through its file."""
    assert "compute_dtype" not in config_to_dict(sac_config("batched-64", seed=0))
    config = sac_config("batched-64", compute_dtype="bfloat16", seed=0)
    assert config_to_dict(config)["compute_dtype"] == "bfloat16"
    save_config(config, tmp_path / "config.json")
    assert load_config(SACConfig, tmp_path / "config.json", PRESETS) == config
    with pytest.raises(ValueError, match=r"compute_dtype='float16': must be one of"):
        sac_config("sb3", compute_dtype="float16")


def test_bf16_is_ours_only_and_warns_without_bf16_units(monkeypatch):
    config = SACConfig(**SMALL, compute_dtype="bfloat16")
    with pytest.raises(ValueError, match="compute_dtype='bfloat16' is ours only"):
        sb3_sac(config)
    monkeypatch.setattr("algos.sac.agent.native_bf16", lambda: False)
    with pytest.warns(UserWarning, match="without bf16 units .*slower than float32"):
        SAC(config, env="KinPandaReach-v0")
    monkeypatch.setattr("algos.sac.agent.native_bf16", lambda: True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        SAC(config, env="KinPandaReach-v0")


# --- learning --------------------------------------------------------------------------------
LEARNING_CONFIG = {
    "n_envs": 4, "learning_starts": 1000, "net_arch": (64, 64), "gamma": 0.92, "tau": 0.03,
    "ent_coef": 0.01, "learn_ent_coef": False, "seed": 0,
}  # fmt: skip
"""The learning test's config: 4 sub-envs (one gradient step per 4 transitions), 64-64 networks,
1,000 random steps, and the paper's tuned direction (a shorter horizon, a small fixed
temperature, faster targets). 20,000 env steps take about 30 s on 2 cores; SB3's defaults are
still near 5% at 50,000 steps (BENCHMARKS.md)."""


@pytest.mark.slow
def test_sac_learns_to_reach():
    agent = SAC(sac_config("sb3", **LEARNING_CONFIG), env="KinPandaReach-v0")
    agent.learn(20_000)
    assert evaluate(agent).success_rate >= 0.60


# --- against SB3 -----------------------------------------------------------------------------
@pytest.mark.parametrize("trained", [False, True])
def test_one_gradient_step_equals_sb3s(trained):
    """The same state, the same minibatch and the same Gaussian draws through one gradient
    step of ours and of SB3's SAC.train: temperature, critics, actor and targets all agree,
    which pins the update order, the targets, the losses and the squashing correction. From a
    trained agent, ``copy_sac_into_sb3`` also carries the Adam moments and step counts over."""
    config = SACConfig(net_arch=(32, 32), batch_size=16, tau=0.1, seed=0, learning_starts=50)
    agent = SAC(config, env="KinPandaReach-v0")
    if trained:
        agent.learn(200)
        assert agent.critic_optimizer.steps == 150

    def sb3_model():
        model = sb3.SAC("MlpPolicy", gym.make("KinPandaReach-v0"), batch_size=16, tau=0.1,
                        learning_starts=50, policy_kwargs={"net_arch": [32, 32]}, device="cpu",
                        seed=0)  # fmt: skip
        model.set_logger(configure(None, []))
        return model

    model = sb3_model()
    copy_sac_into_sb3(agent, model)
    same_minibatch(agent, model)  # the same 16 rows for both, in order
    agent.generator.manual_seed(123)
    torch.manual_seed(123)  # SB3 draws its Gaussian noise from the global generator
    model.train(gradient_steps=1, batch_size=16)
    agent._train(1)

    torch.testing.assert_close(agent.log_ent_coef.detach(), model.log_ent_coef.detach())
    assert agent.log_ent_coef.item() != 0.0  # it moved
    after = sb3_model()
    copy_sac_into_sb3(agent, after)  # ours after the step, in SB3's layout
    for ours, theirs in (
        (after.actor, model.actor),
        (after.critic, model.critic),
        (after.critic_target, model.critic_target),
    ):
        for (name, p), q in zip(ours.named_parameters(), theirs.parameters(), strict=True):
            torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6, msg=name)


def test_copy_into_sb3_with_gsde_acts_alike():
    config = SACConfig(net_arch=(32, 32), use_sde=True, learn_ent_coef=False, ent_coef=0.01,
                       buffer_size=500, learning_starts=50, seed=0)  # fmt: skip
    agent = SAC(config, env="KinPandaReach-v0")
    agent.learn(100)
    model = sb3_sac(config)
    copy_sac_into_sb3(agent, model)
    obs = np.random.default_rng(0).normal(size=(8, 13)).astype(np.float32)
    np.testing.assert_allclose(model.predict(obs, deterministic=True)[0], agent.predict(obs),
                               atol=1e-6)  # fmt: skip
    assert model.replay_buffer.pos == 100 and not model.replay_buffer.full
    stored = agent.buffer.split(agent.buffer.rows[:100])
    np.testing.assert_array_equal(model.replay_buffer.observations[:100, 0], stored.obs.numpy())
    for optimiser in (model.actor.optimizer, model.critic.optimizer):  # SB3's own layout, so
        for p, state in optimiser.state.items():  # its Adam runs as fast as on its own state
            assert state["exp_avg"].stride() == p.stride() == state["exp_avg_sq"].stride()
    with pytest.raises(ValueError, match="buffer sizes differ"):
        copy_sac_into_sb3(agent, sb3_sac(SACConfig(**{**SMALL, "use_sde": True})))


@pytest.mark.parametrize(
    ("field", "value"),
    [("gamma", 1.0), ("tau", 1.0), ("learning_starts", 0), ("train_freq", 1),
     ("gradient_steps", -1), ("gradient_steps", 1), ("target_update_interval", 1),
     ("sde_sample_freq", -1), ("buffer_size", 1)],
)  # fmt: skip
def test_values_at_the_bounds_are_accepted(field, value):
    assert getattr(SACConfig(**{field: value}), field) == value


# --- any bounded Box action space (issue 38.9) ----------------------------------------------------


def test_actions_are_mapped_onto_any_box_as_sb3_maps_them(tmp_path):
    """Pendulum-v1 (actions in [-2, 2]) by its id, as SB3 and CleanRL take it: SAC maps its
    squashed actions as SB3's ``unscale_action`` does, PPO clips to the bounds as SB3's PPO
    does, and a checkpoint keeps the spaces, so it predicts in them loaded without an env."""
    sac = SAC(sac_config("sb3", seed=0, learning_starts=50, batch_size=32), env="Pendulum-v1")
    sac.learn(200)
    squashed = np.linspace(-1, 1, 9, dtype=np.float32)[:, None]
    theirs = sb3.SAC("MlpPolicy", "Pendulum-v1", device="cpu").policy
    np.testing.assert_allclose(
        sac.to_env_actions(squashed), theirs.unscale_action(squashed), rtol=1e-6
    )
    obs = np.random.default_rng(0).normal(size=(64, 3)).astype(np.float32)
    actions = sac.predict(obs)
    assert actions.shape == (64, 1) and np.abs(actions).max() <= 2.0
    sac.save(tmp_path / "sac.pt")
    alone = SAC.load(tmp_path / "sac.pt")  # no env: the file's spaces
    assert (alone.obs_dim, alone.action_dim) == (3, 1)
    np.testing.assert_array_equal(alone.predict(obs), actions)
    ppo = PPO(PPOConfig(seed=0, n_steps=64, batch_size=32), env="Pendulum-v1")
    ppo.learn(128)
    assert np.abs(ppo.predict(obs, deterministic=False)).max() <= 2.0
    unbounded = gym.make("Pendulum-v1")
    unbounded.action_space = gym.spaces.Box(-np.inf, np.inf, (1,), np.float32)
    with pytest.raises(ValueError, match="bounded Box"):
        SAC(sac_config("sb3"), env=unbounded)


@pytest.mark.slow
def test_the_pendulum_table_trains_ours_and_sb3s_on_the_same_settings(capsys):
    """``python -m algos.pendulum``: both agents on rl-zoo3's Pendulum-v1 settings, one row each
    with its returns per seed (a tiny budget here; the figures in docs/agents.md are its
    defaults)."""
    pendulum_main(["--algo", "sac", "--seeds", "0-1", "--timesteps", "150"])  # 50 updates each
    out = capsys.readouterr().out
    assert "| SAC, 150 env steps |" in out and "CPU: " in out
    rows = {line.split(" | ")[0]: line for line in out.splitlines() if line.startswith("| ")}
    assert set(rows) >= {"| ours", "| SB3"}
    assert all(len(rows[name].split(" | ")[1].split(", ")) == 2 for name in ("| ours", "| SB3"))
    with pytest.raises(SystemExit):
        pendulum_main(["--timesteps", "0"])


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.DISABLED])
def test_a_vector_env_in_any_autoreset_mode_trains_as_in_same_step_mode(mode):
    """A vector env in Gymnasium's default NEXT_STEP mode, or DISABLED, is reset in the step its
    episodes end (``algos.core.envs.SameStepAutoreset``): the agents learn exactly what they learn
    on the SAME_STEP env, on Gymnasium's ``SyncVectorEnv`` (Pendulum-v1, 200-step episodes)
    and on our batched env (episodes that end early, on success)."""

    def pendulum(autoreset):
        return gym.make_vec("Pendulum-v1", 2, vector_kwargs={"autoreset_mode": autoreset})

    def panda(autoreset):
        return KinPandaReachVectorEnv(num_envs=2, autoreset_mode=autoreset)

    cases = [(SAC, sac_config("sb3", seed=0, n_envs=2, learning_starts=100, batch_size=32),
              pendulum, 600),
             (PPO, PPOConfig(seed=0, n_envs=2, n_steps=128, batch_size=64, n_epochs=2),
              panda, 1024)]  # fmt: skip
    for agent_class, config, make, steps in cases:
        learned = []
        for autoreset in (AutoresetMode.SAME_STEP, mode):
            agent = agent_class(config, env=make(autoreset))
            agent.learn(steps)
            nets = [agent.policy] if agent_class is PPO else [agent.actor, agent.critic]
            learned.append([p.detach().clone() for net in nets for p in net.parameters()])
        assert all(torch.equal(a, b) for a, b in zip(*learned, strict=True)), agent_class
    unknown = pendulum(AutoresetMode.SAME_STEP)
    unknown.metadata = {**unknown.metadata, "autoreset_mode": None}
    with pytest.raises(ValueError, match="autoreset_mode"):
        SAC(sac_config("sb3", n_envs=2), env=unknown)


@pytest.mark.slow
def test_ppo_learns_pendulum_as_sb3s_does_on_rl_zoo3s_settings():
    """rl-zoo3's Pendulum-v1 PPO (4 envs, gSDE, 100K steps), ours on seeds 0-2: the median of
    the mean returns over 10 deterministic episodes past -200, as SB3's is (`python -m
    algos.pendulum --algo ppo`, docs/agents.md). Over seeds, not one: each library has a seed
    that plateaus near -267, and which one depends on the CPU's kernels (ours seed 0 on the
    AVX-512 EPYC of 2026-12-21, SB3's seed 1 on both EPYCs), so seed 0 alone against SB3's
    seed 0 failed there while the medians were -165 against -167."""
    steps, fields = ZOO["ppo"]
    returns = []
    for seed in range(3):
        agent = PPO(ppo_config("sb3", seed=seed, **fields), env="Pendulum-v1")
        agent.learn(steps)
        returns.append(mean_return(agent.predict))
    assert sorted(returns)[1] > -200, returns
