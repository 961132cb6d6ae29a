"""The peer: Stable-Baselines3's PPO, built from the same config."""

from __future__ import annotations

import kin_panda
from algos.core.schedules import sb3_schedule
from algos.ppo.config import PPOConfig


def sb3_ppo(config: PPOConfig, env_id: str = kin_panda.ENV_ID):
    """SB3's PPO with the same hyperparameters (the fields both libraries have), on ``env_id``."""
    import stable_baselines3 as sb3
    from stable_baselines3.common.env_util import make_vec_env

    from algos.peers.sb3 import SB3_ACTIVATIONS

    net = list(config.net_arch)
    return sb3.PPO(
        "MlpPolicy",
        make_vec_env(env_id, n_envs=config.n_envs, seed=config.seed),
        learning_rate=sb3_schedule(config.learning_rate, config.learning_rate_schedule),
        n_steps=config.n_steps,
        batch_size=config.batch_size,
        n_epochs=config.n_epochs,
        gamma=config.gamma,
        gae_lambda=config.gae_lambda,
        clip_range=sb3_schedule(config.clip_range, config.clip_range_schedule),
        clip_range_vf=config.clip_range_vf,
        normalize_advantage=config.normalize_advantage,
        ent_coef=config.ent_coef,
        vf_coef=config.vf_coef,
        max_grad_norm=config.max_grad_norm,
        use_sde=config.use_sde,
        sde_sample_freq=config.sde_sample_freq,
        target_kl=config.target_kl,
        policy_kwargs={
            "net_arch": {"pi": net, "vf": net},
            "activation_fn": SB3_ACTIVATIONS[config.activation],
            "log_std_init": config.log_std_init,
            "ortho_init": config.ortho_init,
        },
        seed=config.seed,
        device="cpu",
    )
