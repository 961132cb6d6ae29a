"""``agent.export``: the deterministic policy out of Python, for every registered algorithm, run
without this package (``torch.jit.load``, onnxruntime) against ``agent.predict`` on 1,000
observations, in the env's units (issue 52 item 3)."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from algos.registry import ALGOS, agent_class, resolve_config

SMALL = {
    "ppo": {"n_steps": 64, "batch_size": 64},
    "sac": {"learning_starts": 64, "batch_size": 32},
    "td3": {"learning_starts": 64, "batch_size": 32},
}


def trained(algo: str, env: str) -> object:
    agent = agent_class(algo)(resolve_config(algo, "sb3", {"seed": 0, **SMALL[algo]}), env=env)
    agent.learn(192)  # past the warm-up: weights moved by a few updates
    return agent


def observations(agent, n: int = 1_000) -> np.ndarray:
    return np.random.default_rng(0).normal(size=(n, agent.obs_dim)).astype(np.float32)


@pytest.mark.parametrize("env", ["KinPandaReach-v0", "Pendulum-v1"])  # [-1, 1] and [-2, 2]
@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_a_torchscript_export_acts_as_predict(algo, env, tmp_path):
    agent = trained(algo, env)
    path = agent.export(tmp_path / "policy.pt")
    policy = torch.jit.load(str(path))
    obs = observations(agent)
    actions = policy(torch.from_numpy(obs)).numpy()
    np.testing.assert_allclose(actions, agent.predict(obs), atol=1e-5)
    box = gym.make(env).action_space
    assert actions.shape == (len(obs), box.shape[0])


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_an_onnx_export_runs_in_onnxruntime_as_predict(algo, tmp_path):
    onnxruntime = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    agent = trained(algo, "Pendulum-v1")
    path = agent.export(tmp_path / "policy.onnx")
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    obs = observations(agent)
    (actions,) = session.run(["action"], {"obs": obs})
    np.testing.assert_allclose(actions, agent.predict(obs), atol=1e-5)


def test_an_export_to_an_unknown_format_is_named(tmp_path):
    agent = trained("ppo", "KinPandaReach-v0")
    with pytest.raises(ValueError, match=r"policy\.zip: export writes \.onnx, \.pt, \.ts files"):
        agent.export(tmp_path / "policy.zip")
    assert not (tmp_path / "policy.zip").exists()
