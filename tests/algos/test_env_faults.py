"""What a machine or an env cannot give is named before training, for every registered
algorithm: an env's non-finite output where it enters training (issue 50 item 8: a NaN
observation from step 150 was "non-finite critic loss at update 49: training diverged"), an
action range float32 cannot hold, and sizes and devices this machine cannot hold (item 7)."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from algos.core.envs import EnvOutputError
from algos.core.machine import check_machine
from algos.registry import ALGOS, agent_class, resolve_config

SMALL = {
    "ppo": {"n_steps": 64, "batch_size": 64},
    "sac": {"learning_starts": 50, "batch_size": 32},
    "td3": {"learning_starts": 50, "batch_size": 32},
}


class GoesBad(gym.Wrapper):
    """Pendulum-v1 whose ``field`` turns to ``value`` from env step ``at`` on."""

    def __init__(self, field: str, value: float, at: int = 150) -> None:
        super().__init__(gym.make("Pendulum-v1"))
        self.field, self.value, self.at, self.steps = field, value, at, 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        if self.steps >= self.at:
            if self.field == "observation":
                obs = obs.copy()
                obs[1] = self.value
            else:
                reward = self.value
        return obs, reward, terminated, truncated, info


@pytest.mark.parametrize("algo", sorted(ALGOS))
@pytest.mark.parametrize(("field", "value"), [("observation", np.nan), ("reward", np.inf)])
def test_a_non_finite_env_output_is_named_with_the_env_step_and_field(algo, field, value):
    config = resolve_config(algo, "sb3", {"seed": 0, **SMALL.get(algo, {})})
    agent = agent_class(algo)(config, env=GoesBad(field, value))
    with pytest.raises(EnvOutputError, match=f"Pendulum-v1 returned a non-finite {field}") as bad:
        agent.learn(400)
    step = int(str(bad.value).split("by env step ")[1].split(":")[0].replace(",", ""))
    assert 150 <= step <= 150 + SMALL.get(algo, {}).get("n_steps", 1)
    assert "not a divergence" in str(bad.value)


@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_an_action_range_float32_cannot_hold_is_refused_when_the_agent_is_built(algo):
    env = gym.make("Pendulum-v1")
    env.action_space = gym.spaces.Box(-3e38, 3e38, (1,), np.float32)
    with pytest.raises(ValueError, match=r"overflows float32.*RescaleAction"):
        agent_class(algo)(resolve_config(algo, "sb3", {"seed": 0}), env=env)


@pytest.mark.parametrize("algo", sorted(ALGOS))
@pytest.mark.parametrize(
    ("field", "value"),
    [("batch_size", 10**9), ("buffer_size", 10**12), ("net_arch", (10**6, 10**6)),
     ("n_envs", 10**7)],
)  # fmt: skip
def test_a_size_this_machine_cannot_hold_is_named_before_anything_is_allocated(algo, field, value):
    """Issue 50 item 7: these ended in RuntimeError or AssertionError tracebacks, or ran for
    minutes with no output (n_envs)."""
    try:
        config = resolve_config(algo, "sb3", {"seed": 0, field: value})
    except ValueError:  # not a field of this algorithm (PPO has no buffer), or out of bounds
        pytest.skip(f"{algo} has no {field}={value}")
    with pytest.raises(
        ValueError, match=rf"this config needs about .* for [a-z_ ]*{field}"
    ) as error:
        check_machine(config)
    assert "GiB available" in str(error.value)
    with pytest.raises(ValueError, match="GiB available"):
        agent_class(algo)(config, env="KinPandaReach-v0")


def test_a_device_torch_cannot_reach_is_named():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    config = resolve_config("sac", "sb3", {"device": "cuda"})
    with pytest.raises(ValueError, match=r"device='cuda': this torch .* reaches no CUDA device"):
        agent_class("sac")(config, env="KinPandaReach-v0")
    with pytest.raises(ValueError, match="device='tpu'"):
        check_machine(resolve_config("sac", "sb3", {"device": "tpu"}))


def test_algos_train_refuses_a_size_before_writing_anything(tmp_path, capsys):
    from algos.train import main

    with pytest.raises(SystemExit) as exit_info:
        main(["--algo", "sac", "--set", "buffer_size=1000000000000", "--timesteps", "256",
              "--out", str(tmp_path), "--name", "exp"])  # fmt: skip
    assert exit_info.value.code == 2 and "for buffer_size" in capsys.readouterr().err
    assert not (tmp_path / "exp").exists()
