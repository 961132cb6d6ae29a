"""The peer: Stable-Baselines3's TD3, built from the same config, and our weights copied into it."""

from __future__ import annotations

from typing import Any

import numpy as np

import kin_panda
from algos.core.schedules import sb3_schedule
from algos.td3.agent import TD3, Actor
from algos.td3.config import TD3Config


def sb3_td3(config: TD3Config, env_id: str = kin_panda.ENV_ID) -> Any:
    """SB3's TD3 with the same hyperparameters (the fields both libraries have), on ``env_id``."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.noise import NormalActionNoise

    from algos.peers.sb3 import SB3_ACTIVATIONS

    env = make_vec_env(env_id, n_envs=config.n_envs, seed=config.seed)
    dim = env.action_space.shape[0]
    noise = None
    if config.action_noise > 0:
        noise = NormalActionNoise(np.zeros(dim), np.full(dim, config.action_noise))
    return sb3.TD3(
        "MlpPolicy",
        env,
        learning_rate=sb3_schedule(config.learning_rate, config.learning_rate_schedule),
        buffer_size=config.buffer_size,
        learning_starts=config.learning_starts,
        batch_size=config.batch_size,
        tau=config.tau,
        gamma=config.gamma,
        train_freq=config.train_freq,
        gradient_steps=config.gradient_steps,
        action_noise=noise,
        policy_delay=config.policy_delay,
        target_policy_noise=config.target_policy_noise,
        target_noise_clip=config.target_noise_clip,
        policy_kwargs={
            "net_arch": list(config.net_arch),
            "activation_fn": SB3_ACTIVATIONS[config.activation],
        },
        seed=config.seed,
        device="cpu",
    )


def copy_td3_into_sb3(agent: TD3, model: Any) -> None:
    """Our TD3's whole training state into SB3's TD3 of the same config: weights, targets,
    every Adam moment and step count, the replay buffer, and the update count the policy delay
    reads. One env only (n_envs=1)."""
    from algos.peers.sb3 import copy_into_sb3, critic_pairs, mlp_pairs

    def actor_pairs(ours: Actor, theirs: Any) -> list[Any]:
        named = dict(theirs.named_parameters())
        return mlp_pairs(ours.mu.weights, ours.mu.biases, 0, named, "mu")

    groups = {
        "actor": actor_pairs(agent.actor, model.actor),
        "actor_target": actor_pairs(agent.actor_target, model.actor_target),
        "critic": critic_pairs(agent.critic, model.critic),
        "critic_target": critic_pairs(agent.critic_target, model.critic_target),
    }
    ours = {"actor": agent.actor_optimizer, "critic": agent.critic_optimizer}
    theirs = {"actor": model.actor.optimizer, "critic": model.critic.optimizer}
    copy_into_sb3(agent, model, groups, ours, theirs)
    model._n_updates = agent.num_gradient_steps
