"""kin_panda: a kinematic Franka Panda reach task on Pinocchio, single and natively batched.

Importing the package registers ``KinPandaReach-v0`` with Gymnasium::

    import gymnasium as gym
    import kin_panda  # noqa: F401

    env = gym.make("KinPandaReach-v0")  # 50-step episodes; max_episode_steps=5 to evaluate
    envs = gym.make_vec("KinPandaReach-v0", num_envs=1024, vectorization_mode="vector_entry_point")
"""

from gymnasium.envs.registration import register, registry

from kin_panda.reach import KinPandaReachEnv, KinPandaReachGoalEnv
from kin_panda.robot import PandaKinematics, load_panda
from kin_panda.vector import KinPandaReachVectorEnv

ENV_ID = "KinPandaReach-v0"
TRAIN_MAX_EPISODE_STEPS = 50
EVAL_MAX_EPISODE_STEPS = 5

if ENV_ID not in registry:
    register(
        id=ENV_ID,
        entry_point="kin_panda.reach:make_reach_env",
        vector_entry_point="kin_panda.vector:KinPandaReachVectorEnv",
        max_episode_steps=TRAIN_MAX_EPISODE_STEPS,
    )

__all__ = [
    "ENV_ID",
    "EVAL_MAX_EPISODE_STEPS",
    "TRAIN_MAX_EPISODE_STEPS",
    "KinPandaReachEnv",
    "KinPandaReachGoalEnv",
    "KinPandaReachVectorEnv",
    "PandaKinematics",
    "load_panda",
]
