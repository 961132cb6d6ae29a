"""An env's bad output is named where it enters training, for every registered algorithm (issue
50 item 8: a NaN observation from step 150 was "non-finite critic loss at update 49: training
diverged"), and an action range float32 cannot hold is refused when the agent is built."""

import gymnasium as gym
import numpy as np
import pytest

from algos.envs import EnvOutputError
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
