"""The search spaces: the paper's fields and ranges, every point a valid config, bounds named."""

from pathlib import Path

import numpy as np
import pytest
from optuna.trial import FixedTrial

from algos.core.tuning import Param, check_space
from algos.ppo import PPOConfig, fit_sampled
from algos.registry import algorithm
from hpo.study import (
    StudySettings,
    search_space,
    trial_config,
)

ROOT = Path(__file__).resolve().parents[2]


# PROTOCOL.md tables 3 and 4: (low, high) of every searched field.
PAPER_SPACES = {
    "ppo": {"learning_rate": (1e-5, 1e-1), "n_steps": (64, 4096), "batch_size": (16, 256),
            "gamma": (0.95, 0.999), "ent_coef": (0.0, 0.1), "vf_coef": (0.2, 1.0),
            "max_grad_norm": (0.1, 10.0), "gae_lambda": (0.8, 0.99), "clip_range": (0.1, 0.4)},
    "sac": {"buffer_size": (1_000, 1_000_000), "learning_starts": (100, 10_000),
            "batch_size": (16, 256), "tau": (0.001, 0.1), "gamma": (0.9, 0.999),
            "learning_rate": (1e-5, 1e-1), "ent_coef": (0.0, 0.2),
            "target_update_interval": (1, 100), "gradient_steps": (1, 20),
            "use_sde": (False, True)},
}  # fmt: skip


def random_point(space, rng):
    point = {}
    for p in space:
        if p.choices:
            point[p.name] = p.choices[rng.integers(len(p.choices))]
            continue
        edge = rng.random()
        if edge < 0.15:
            value = p.low
        elif edge < 0.3:
            value = p.high
        elif p.log:
            value = float(np.exp(rng.uniform(np.log(p.low), np.log(p.high))))
        else:
            value = float(rng.uniform(p.low, p.high))
        point[p.name] = round(value) if p.integer else value
    return point


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_spaces_are_the_papers_and_every_point_is_a_valid_config(algo):
    space = algorithm(algo).space("paper")
    described = {p.name: (p.choices if p.choices else (p.low, p.high)) for p in space}
    assert described == {k: tuple(v) for k, v in PAPER_SPACES[algo].items()}
    settings = StudySettings(algo=algo)
    rng = np.random.default_rng(0)
    for _ in range(300):
        point = random_point(space, rng)
        config = trial_config(settings, FixedTrial(point))
        for name, value in point.items():
            if not (algo == "ppo" and name == "batch_size"):
                assert getattr(config, name) == value
    assert {p.name for p in space if p.log} >= {"learning_rate"}  # decades: log scale


def test_the_batched_sac_space_is_the_papers_fields_plus_the_batched_env():
    """SAC's batched space: the paper's fields and ranges but batches up to 4,096, gradient
    steps per vector step, n_envs and a log-scale temperature from 1e-4; every point is a
    valid config within the replay cap, which lowers gradient_steps (and the batch where one
    step of it is over the cap), and the default SAC study searches it."""
    from algos.core.tuning import MAX_REPLAY, replay_per_env_step

    space = algorithm("sac").space("batched")
    described = {p.name: (p.choices if p.choices else (p.low, p.high)) for p in space}
    paper = dict(PAPER_SPACES["sac"])
    assert described == paper | {"batch_size": (64, 4096), "gradient_steps": (1, 16),
                                 "n_envs": (16, 32, 64, 128), "ent_coef": (1e-4, 0.2)}  # fmt: skip
    assert {p.name for p in space if p.log} >= {"batch_size", "ent_coef"}
    settings = StudySettings.for_algo("sac")
    assert settings.space == "batched" and search_space(settings) == space
    rng = np.random.default_rng(0)
    lowered = 0
    for _ in range(300):
        point = random_point(space, rng)
        config = trial_config(settings, FixedTrial(point))
        assert replay_per_env_step(config) <= MAX_REPLAY
        for name, value in point.items():
            if name not in ("gradient_steps", "batch_size"):
                assert getattr(config, name) == value
        assert 1 <= config.gradient_steps <= point["gradient_steps"]
        assert config.batch_size == min(point["batch_size"], MAX_REPLAY * config.n_envs)
        lowered += config.gradient_steps < point["gradient_steps"]
    assert lowered > 0  # the cap binds somewhere in the space
    assert search_space({"algo": "sac"}) == algorithm("sac").space("paper")  # older studies
    with pytest.raises(ValueError, match=r"unknown search space 'wide'; spaces: \['batched'"):
        StudySettings(algo="sac", space="wide")
    with pytest.raises(ValueError, match="unknown search space 'batched'"):
        StudySettings(algo="ppo", space="batched")


def test_a_minibatch_larger_than_the_rollout_is_cut_to_it():
    base = PPOConfig()
    assert fit_sampled(base, {"n_steps": 64, "batch_size": 256})["batch_size"] == 64
    assert fit_sampled(base, {"n_steps": 512, "batch_size": 256})["batch_size"] == 256
    point = {p.name: p.low for p in algorithm("ppo").space()} | {"batch_size": 200}
    assert trial_config(StudySettings(), FixedTrial(point)).batch_size == 64


def test_a_bound_the_dataclass_rejects_is_named():
    with pytest.raises(ValueError, match=r"gamma bound 1.5 is outside what PPOConfig accepts"):
        check_space(PPOConfig, (Param("gamma", 0.9, 1.5),), PPOConfig())
    with pytest.raises(ValueError, match="no field 'gama'"):
        check_space(PPOConfig, (Param("gama", 0.9, 0.99),), PPOConfig())
