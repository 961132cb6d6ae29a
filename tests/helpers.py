"""Test doubles shared by the agent tests."""

import numpy as np
from gymnasium.vector import VectorWrapper


class RecordFinalObs(VectorWrapper):
    """Keeps every ``infos["final_obs"]`` row the wrapped vector env reports."""

    def __init__(self, env):
        super().__init__(env)
        self.finals = []

    def step(self, actions):
        out = self.env.step(actions)
        infos = out[4]
        if "final_obs" in infos:
            self.finals.append(infos["final_obs"][infos["_final_obs"]].copy())
        return out


class NaNRewards(VectorWrapper):
    """Rewards replaced by NaN: a diverging run in miniature."""

    def step(self, actions):
        obs, rewards, terminated, truncated, infos = self.env.step(actions)
        return obs, np.full_like(rewards, np.nan), terminated, truncated, infos


def same_minibatch(agent, model, size=16):
    """``size`` new random transitions in our agent's buffer, and both the agent's and SB3's
    ``model``'s replay samplers patched to return exactly them, in order (the one-step tests)."""
    from stable_baselines3.common.type_aliases import ReplayBufferSamples

    rng = np.random.default_rng(0)
    obs = rng.normal(size=(size, agent.obs_dim)).astype(np.float32)
    actions = rng.uniform(-1, 1, (size, agent.action_dim)).astype(np.float32)
    rewards = -rng.uniform(0, 0.3, size).astype(np.float32)
    next_obs = rng.normal(size=(size, agent.obs_dim)).astype(np.float32)
    terminated = np.arange(size) % 5 == 0
    agent.buffer.add(obs, actions, rewards, next_obs, terminated)
    batch = agent.buffer.split(agent.buffer.rows[agent.buffer.pos - size : agent.buffer.pos])
    samples = ReplayBufferSamples(batch.obs, batch.actions, batch.next_obs,
                                  batch.terminated[:, None], batch.rewards[:, None])  # fmt: skip
    model.replay_buffer.sample = lambda *args, **kwargs: samples
    agent.buffer.sample = lambda *args, **kwargs: batch
