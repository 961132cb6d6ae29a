"""PPOConfig against SB3's own defaults, its validation, and presets as data."""

import dataclasses
import inspect
import json

import gymnasium as gym
import pytest
import stable_baselines3 as sb3
from torch import nn

import kin_panda  # noqa: F401
from algos.core.config import load_config, save_config
from algos.ppo import PRESETS, PPOConfig, ppo_config
from algos.sac import sac_config

SB3_ONLY = {"policy", "env", "self", "rollout_buffer_class", "rollout_buffer_kwargs"}
SB3_ONLY |= {"stats_window_size", "tensorboard_log", "policy_kwargs", "verbose", "seed"}
SB3_ONLY |= {"device", "_init_setup_model"}


def sb3_ppo_defaults() -> dict:
    signature = inspect.signature(sb3.PPO.__init__)
    return {k: p.default for k, p in signature.parameters.items() if k not in SB3_ONLY}


def test_every_sb3_ppo_argument_is_a_field_with_sb3s_default():
    ours = PPOConfig()
    for name, default in sb3_ppo_defaults().items():
        assert hasattr(ours, name), f"PPOConfig lacks SB3's {name}"
        assert getattr(ours, name) == default, name


def test_policy_defaults_match_sb3s_mlp_policy():
    model = sb3.PPO("MlpPolicy", gym.make("KinPandaReach-v0"), device="cpu")
    policy, ours = model.policy, PPOConfig()
    assert policy.net_arch == {"pi": list(ours.net_arch), "vf": list(ours.net_arch)}
    assert policy.activation_fn is nn.Tanh and ours.activation == "tanh"
    assert policy.ortho_init is ours.ortho_init is True
    assert policy.log_std_init == ours.log_std_init == 0.0
    assert not policy.share_features_extractor or policy.features_extractor is not None
    assert policy.optimizer.defaults["eps"] == 1e-5  # what PPO passes and we hard-wire
    assert policy.log_std.detach().eq(0.0).all()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("learning_rate", 0.0),
        ("learning_rate", -1e-3),
        ("learning_rate", float("nan")),
        ("gamma", 0.0),
        ("gamma", 1.01),
        ("gae_lambda", -0.1),
        ("gae_lambda", 1.5),
        ("n_steps", 0),
        ("n_steps", 2.5),
        ("n_epochs", 0),
        ("n_envs", 0),
        ("batch_size", 0),
        ("clip_range", 0.0),
        ("clip_range_vf", -0.2),
        ("ent_coef", -0.01),
        ("vf_coef", -1.0),
        ("max_grad_norm", 0.0),
        ("sde_sample_freq", 0),
        ("target_kl", 0.0),
        ("net_arch", ()),
        ("net_arch", (64, 0)),
        ("activation", "sigmoid"),
        ("log_std_init", float("inf")),
    ],
)
def test_impossible_values_raise_naming_field_and_value(field, value):
    with pytest.raises(ValueError) as error:
        PPOConfig(**{field: value})
    assert str(error.value).startswith(f"{field}={value!r}: must be ")


def test_batch_size_cannot_exceed_the_rollout():
    with pytest.raises(ValueError, match=r"batch_size=4097: must be <= n_steps \* n_envs = 4096"):
        PPOConfig(n_steps=1024, n_envs=4, batch_size=4097)
    PPOConfig(n_steps=1024, n_envs=4, batch_size=4096)


def test_a_minibatch_of_one_needs_advantage_normalisation_off():
    with pytest.raises(ValueError, match=r"batch_size=1: .*normalize_advantage"):
        PPOConfig(batch_size=1)
    PPOConfig(batch_size=1, normalize_advantage=False)


def test_configs_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        PPOConfig().gamma = 0.5  # type: ignore[misc]


def test_presets_are_the_protocols_tables():
    assert ppo_config("sb3") == PPOConfig()
    assert ppo_config("paper-default") == PPOConfig()  # the paper's default column is SB3's
    best = ppo_config("paper-best")
    assert (best.learning_rate, best.n_steps, best.batch_size) == (0.0153, 559, 193)
    assert (best.gamma, best.gae_lambda, best.clip_range) == (0.9657, 0.8543, 0.2865)
    assert (best.ent_coef, best.vf_coef, best.max_grad_norm) == (0.0548, 0.3999, 9.4229)
    assert ppo_config("paper-best", seed=3, n_envs=2).seed == 3
    with pytest.raises(ValueError, match="unknown preset 'nope'"):
        ppo_config("nope")


def test_config_files_round_trip_in_json_and_yaml(tmp_path):
    config = ppo_config("paper-best", n_envs=4, seed=7, net_arch=(32, 32), clip_range_vf=0.1)
    path = tmp_path / "ppo.json"
    save_config(config, path, algo="ppo")
    assert json.loads(path.read_text())["algo"] == "ppo"
    assert load_config(PPOConfig, path, PRESETS) == config
    yaml_file = tmp_path / "ppo.yaml"
    yaml_file.write_text("preset: paper-best\nn_envs: 4\nnet_arch: [32, 32]\nlearning_rate: 1\n")
    loaded = load_config(PPOConfig, yaml_file, PRESETS)
    assert loaded.net_arch == (32, 32) and loaded.n_steps == 559
    assert loaded.learning_rate == 1.0 and isinstance(loaded.learning_rate, float)
    assert load_config(PPOConfig, "paper-best", PRESETS) == ppo_config("paper-best")


def test_bad_config_files_fail_clearly(tmp_path):
    unknown = tmp_path / "unknown.json"
    unknown.write_text(json.dumps({"learning_rat": 1e-3}))
    with pytest.raises(ValueError, match=r"unknown PPOConfig field\(s\) \['learning_rat'\]"):
        load_config(PPOConfig, unknown, PRESETS)
    bad_value = tmp_path / "bad.yaml"
    bad_value.write_text("gamma: 2\n")
    with pytest.raises(ValueError, match=r"gamma=2\.0: must be in"):
        load_config(PPOConfig, bad_value, PRESETS)
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(ValueError, match="cannot be read"):
        load_config(PPOConfig, broken, PRESETS)
    with pytest.raises(ValueError, match="does not exist"):
        load_config(PPOConfig, tmp_path / "missing.yaml", PRESETS)
    with pytest.raises(ValueError, match="unknown preset"):
        load_config(PPOConfig, "paper-worst", PRESETS)


def test_files_written_atomically_get_the_usual_permissions(tmp_path):
    import os
    import stat

    from algos.core.io import atomic_write_bytes

    mask = os.umask(0o022)
    try:
        atomic_write_bytes(tmp_path / "x.json", b"{}")
    finally:
        os.umask(mask)
    assert stat.S_IMODE((tmp_path / "x.json").stat().st_mode) == 0o644


@pytest.mark.parametrize(
    ("field", "value"),
    [("gamma", 1.0), ("gae_lambda", 0.0), ("gae_lambda", 1.0), ("ent_coef", 0.0),
     ("vf_coef", 0.0), ("n_steps", 1), ("n_epochs", 1), ("sde_sample_freq", -1),
     ("sde_sample_freq", 1), ("batch_size", 2048)],
)  # fmt: skip
def test_values_at_the_bounds_are_accepted(field, value):
    overrides = {field: value}
    if field == "n_steps":
        overrides["batch_size"] = 1
        overrides["normalize_advantage"] = False  # a minibatch of one cannot be normalised
    assert getattr(PPOConfig(**overrides), field) == value


@pytest.mark.parametrize(
    ("make", "field", "value", "rule"),
    [
        (ppo_config, "normalize_advantage", "false", "true or false"),  # "false" would be true
        (ppo_config, "use_sde", "no", "true or false"),
        (ppo_config, "ortho_init", 1, "true or false"),
        (ppo_config, "clip_range", "abc", "a number"),
        (ppo_config, "n_steps", True, "an integer"),
        (ppo_config, "n_epochs", 2.5, "an integer"),
        (ppo_config, "net_arch", 64, "a list of integers such as [64, 64]"),
        (ppo_config, "target_kl", "x", "a number or null"),
        (ppo_config, "activation", 3, "a string"),
        (sac_config, "use_sde", "yes", "true or false"),
        (sac_config, "learn_ent_coef", "false", "true or false"),
        (sac_config, "tau", [0.1], "a number"),
    ],
)
def test_a_value_of_the_wrong_type_is_refused_by_name(make, field, value, rule):
    with pytest.raises(ValueError) as error:
        make("sb3", **{field: value})
    assert str(error.value) == f"{field}={value!r}: must be {rule}"


def test_sb3s_auto_temperature_points_to_learn_ent_coef():
    for spelling in ("auto", "auto_0.1"):
        with pytest.raises(ValueError, match=r"'auto' \(a learned temperature\) is learn_ent_coef"):
            sac_config("sb3", ent_coef=spelling)


def test_a_yaml_number_written_without_a_dot_is_read_as_a_number(tmp_path):
    path = tmp_path / "lr.yaml"
    path.write_text("preset: sb3\nlearning_rate: 3e-4\n")  # YAML 1.1 loads 3e-4 as a string
    assert load_config(PPOConfig, path, PRESETS).learning_rate == 3e-4
