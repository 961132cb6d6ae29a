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
