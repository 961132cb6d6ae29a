"""The contracts every registered algorithm keeps, parametrised over ``ALGOS`` (as SB3's tests
are over its ``MODEL_LIST``): a new algorithm is checked by every one with no edit here.

Each algorithm trains a small config made from its own presets by shrinking whichever of the
common fields it has (buffers, batches, rollouts, widths), so no test names an algorithm.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import kin_panda
from algos.core.agent import AgentFileError
from algos.registry import ALGOS, agent_class, resolve_config

SMALL = {
    "n_envs": 4, "n_steps": 32, "batch_size": 32, "n_epochs": 2, "learning_starts": 64,
    "buffer_size": 5_000, "net_arch": (32, 32),
}  # fmt: skip
"""The fields a small run shrinks, where the algorithm's config has them."""
STEPS = 512
"""Env steps of a learn call: past every config's warm-up, one metrics row at its end."""
TIMING = {"steps_per_s", "wall_s", "gradient_steps_per_s"}  # what the machine's speed changes


def small_config(algo: str, seed: int = 3):
    config = resolve_config(algo, "sb3")
    fields = {k: v for k, v in SMALL.items() if hasattr(config, k)}
    return resolve_config(algo, "sb3", {**fields, "seed": seed})


def make(algo: str, seed: int = 3):
    return agent_class(algo)(small_config(algo, seed), env=kin_panda.ENV_ID)


def rows_of(agent, steps: int) -> list[dict[str, float]]:
    rows: list[dict[str, float]] = []
    agent.learn(steps, callback=lambda a, m: rows.append({k: m[k] for k in m if k not in TIMING}))
    return rows


def same_rows(a, b) -> bool:
    def equal(x, y):
        return x == y or (math.isnan(x) and math.isnan(y))

    return len(a) == len(b) and all(
        x.keys() == y.keys() and all(equal(x[k], y[k]) for k in x)
        for x, y in zip(a, b, strict=True)
    )


def observations(agent) -> np.ndarray:
    """Observations the policies are compared on."""
    return np.random.default_rng(0).normal(size=(64, agent.obs_dim)).astype(np.float32)


def test_the_contracts_cover_every_algorithm():
    assert ALGOS  # every entry, a new one too, is a parameter of every test here
    for algo in ALGOS:
        assert small_config(algo).seed == 3


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_same_seed_same_numbers_and_another_seed_others(algo):
    first, again, other = make(algo), make(algo), make(algo, seed=4)
    rows = rows_of(first, STEPS)
    assert rows and same_rows(rows, rows_of(again, STEPS))
    obs = observations(first)
    np.testing.assert_array_equal(first.predict(obs), again.predict(obs))
    rows_of(other, STEPS)
    assert not np.array_equal(first.predict(obs), other.predict(obs))


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_a_saved_agent_loads_and_acts_the_same(algo, tmp_path):
    agent = make(algo)
    rows_of(agent, STEPS)
    agent.save(tmp_path / "agent.pt")
    loaded = agent_class(algo).load(tmp_path / "agent.pt")
    assert loaded.num_timesteps == agent.num_timesteps and loaded.config == agent.config
    obs = observations(agent)
    np.testing.assert_array_equal(loaded.predict(obs), agent.predict(obs))
    np.testing.assert_array_equal(loaded.predict(obs[0]), agent.predict(obs[0]))


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_a_file_of_another_algorithm_or_none_is_refused_by_name(algo, tmp_path):
    other = next(a for a in sorted(ALGOS) if a != algo)
    make(other).save(tmp_path / "other.pt")
    with pytest.raises(AgentFileError, match=f"a {other} checkpoint, not {algo}"):
        agent_class(algo).load(tmp_path / "other.pt")
    (tmp_path / "cut.pt").write_bytes(b"cut short")
    with pytest.raises(AgentFileError, match="not a readable kin-panda checkpoint"):
        agent_class(algo).load(tmp_path / "cut.pt")
    with pytest.raises(AgentFileError, match="no such checkpoint file"):
        agent_class(algo).load(tmp_path / "none.pt")


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_a_resumed_agent_continues_the_uninterrupted_run_bit_for_bit(algo, tmp_path):
    """Two learn calls in one process, or the same two with a save and a load between them:
    the same rows and the same policy, bit for bit."""
    whole = make(algo)
    whole_rows = rows_of(whole, STEPS) + rows_of(whole, STEPS)
    stopped = make(algo)
    first_rows = rows_of(stopped, STEPS)
    stopped.save(tmp_path / "resume.pt", **type(stopped).resume_options)
    resumed = agent_class(algo).load(tmp_path / "resume.pt", env=kin_panda.ENV_ID)
    assert same_rows(whole_rows, first_rows + rows_of(resumed, STEPS))
    obs = observations(whole)
    np.testing.assert_array_equal(whole.predict(obs), resumed.predict(obs))


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_bad_input_is_refused_by_name_before_anything_runs(algo):
    cls = agent_class(algo).config_class
    with pytest.raises(ValueError, match=rf"unknown {cls.__name__} field"):
        resolve_config(algo, "sb3", {"no_such_field": 1})
    with pytest.raises(ValueError, match="seed=-1: must be >= 0"):
        resolve_config(algo, "sb3", {"seed": -1})
    with pytest.raises(ValueError, match="no-such-preset"):
        resolve_config(algo, "no-such-preset")
    agent = make(algo)
    with pytest.raises(ValueError, match="total_timesteps"):
        agent.learn(0)


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_predict_refuses_a_non_finite_or_misshapen_observation_by_name(algo):
    """A NaN observation made NaN actions without a word (an env's or a user's fault, found
    only when the arm went nowhere); a wrong shape, actions from garbage or a torch error."""
    agent = make(algo)
    obs = observations(agent)
    bad = obs.copy()
    bad[5, 2] = np.nan
    with pytest.raises(ValueError, match=r"predict: observation value nan at index \(5, 2\)"):
        agent.predict(bad)
    with pytest.raises(ValueError, match="value inf at index"):
        agent.predict(np.full(agent.obs_dim, np.inf, np.float32))
    with pytest.raises(
        ValueError, match=rf"shape \(4,\), where this agent takes \({agent.obs_dim},\)"
    ):
        agent.predict(np.zeros(4, np.float32))
    with pytest.raises(ValueError, match="shape"):
        agent.predict(obs[None])  # (1, B, obs_dim)
    assert agent.predict(obs).shape == (64, agent.action_dim)
    assert agent.predict(obs[0]).shape == (agent.action_dim,)
