"""The peers: Stable-Baselines3's SAC and SBX's, built from the same config, and our weights
copied into SB3's (the parity tests start both from one state).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import kin_panda
from algos.core.schedules import sb3_schedule
from algos.sac.agent import SAC
from algos.sac.config import SACConfig


def sac_arguments(config: SACConfig, env_id: str = kin_panda.ENV_ID) -> dict[str, Any]:
    """The SAC arguments SB3 and SBX share, from our config (SB3's names are ours)."""
    from stable_baselines3.common.env_util import make_vec_env

    if config.compute_dtype != "float32":
        raise ValueError(
            f"compute_dtype={config.compute_dtype!r} is ours only: SB3's and SBX's SAC multiply "
            "in float32 (compare them with our float32 config)"
        )
    ent_coef: float | str = config.ent_coef
    if config.learn_ent_coef:
        ent_coef = "auto" if config.ent_coef == 1.0 else f"auto_{config.ent_coef}"
    return {
        "env": make_vec_env(env_id, n_envs=config.n_envs, seed=config.seed),
        "learning_rate": sb3_schedule(config.learning_rate, config.learning_rate_schedule),
        "buffer_size": config.buffer_size,
        "learning_starts": config.learning_starts,
        "batch_size": config.batch_size,
        "tau": config.tau,
        "gamma": config.gamma,
        "train_freq": config.train_freq,
        "gradient_steps": config.gradient_steps,
        "ent_coef": ent_coef,
        "target_entropy": "auto" if config.target_entropy is None else config.target_entropy,
        "seed": config.seed,
        "device": "cpu",
    }


def sb3_sac(config: SACConfig, env_id: str = kin_panda.ENV_ID):
    """SB3's SAC with the same hyperparameters (the fields both libraries have), on ``env_id``."""
    import stable_baselines3 as sb3

    from algos.peers.sb3 import SB3_ACTIVATIONS

    return sb3.SAC(
        "MlpPolicy",
        **sac_arguments(config, env_id),
        target_update_interval=config.target_update_interval,
        use_sde=config.use_sde,
        sde_sample_freq=config.sde_sample_freq,
        use_sde_at_warmup=config.use_sde_at_warmup,
        policy_kwargs={
            "net_arch": list(config.net_arch),
            "activation_fn": SB3_ACTIVATIONS[config.activation],
            "log_std_init": config.log_std_init,
            "clip_mean": config.clip_mean,
        },
    )


def sbx_sac(config: SACConfig):
    """SBX's SAC (``sbx-rl``: SB3's API on JAX) with the same hyperparameters: a second peer for
    speed. SBX updates the targets after every gradient step and has no gSDE in SAC (its
    ``use_sde`` keeps one noise sample), so a config that needs either is refused, not
    approximated."""
    if config.use_sde:
        raise ValueError("sbx_sac: SBX's SAC has no gSDE (use_sde=True is not comparable)")
    if config.target_update_interval != 1:
        raise ValueError(
            f"sbx_sac: target_update_interval={config.target_update_interval}: SBX updates the "
            "targets after every gradient step (1)"
        )
    import flax.linen
    import sbx

    activation = {"tanh": flax.linen.tanh, "relu": flax.linen.relu, "elu": flax.linen.elu}
    return sbx.SAC(
        "MlpPolicy",
        **sac_arguments(config),
        policy_kwargs={
            "net_arch": list(config.net_arch),
            "activation_fn": activation[config.activation],
        },
    )


def _sb3_pairs(agent: SAC, model: Any) -> dict[str, list[Any]]:
    """Per optimiser: (our parameter, SB3's parameter, our layout -> SB3's) for every tensor."""
    from algos.peers.sb3 import critic_pairs, mlp_pairs

    def rows(lo: int, hi: int) -> Callable:
        return lambda t: t[lo:hi]

    same: Callable = lambda t: t  # noqa: E731
    A = agent.action_dim
    actor = dict(model.actor.named_parameters())
    trunk = agent.actor.trunk
    pairs = mlp_pairs(trunk.weights, trunk.biases, 0, actor, "latent_pi")
    head = agent.actor.head
    if agent.actor.sde is not None:
        pairs += [(head.weight, actor["mu.0.weight"], same), (head.bias, actor["mu.0.bias"], same),
                  (agent.actor.sde.log_std, actor["log_std"], same)]  # fmt: skip
    else:
        pairs += [(head.weight, actor["mu.weight"], rows(0, A)),
                  (head.bias, actor["mu.bias"], rows(0, A)),
                  (head.weight, actor["log_std.weight"], rows(A, 2 * A)),
                  (head.bias, actor["log_std.bias"], rows(A, 2 * A))]  # fmt: skip
    groups = {"actor": pairs, "critic": critic_pairs(agent.critic, model.critic)}
    groups["critic_target"] = critic_pairs(agent.critic_target, model.critic_target)
    if model.ent_coef_optimizer is not None:
        groups["ent_coef"] = [(agent.log_ent_coef, model.log_ent_coef, same)]
    return groups


def copy_sac_into_sb3(agent: SAC, model: Any) -> None:
    """Our SAC's whole training state into SB3's SAC of the same config: weights, target
    critics, temperature, every Adam moment and step count, and the replay buffer. SB3's next
    gradient step then starts from where ours is (so the two can be timed from one state, and
    ``tests/algos/test_sac.py`` checks that one step of each agrees). One env only (n_envs=1)."""
    from algos.peers.sb3 import copy_into_sb3

    ours_optimisers = {"actor": agent.actor_optimizer, "critic": agent.critic_optimizer,
                       "ent_coef": agent.ent_coef_optimizer}  # fmt: skip
    theirs_optimisers = {"actor": model.actor.optimizer, "critic": model.critic.optimizer,
                         "ent_coef": model.ent_coef_optimizer}  # fmt: skip
    copy_into_sb3(agent, model, _sb3_pairs(agent, model), ours_optimisers, theirs_optimisers)
