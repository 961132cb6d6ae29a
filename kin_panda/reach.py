"""``KinPandaReach-v0``: reach a random point with the Panda's tool, kinematics only.

The rules live in the pure functions at the top (sample a goal, apply an action, reward,
observation); :class:`KinPandaReachEnv` and the batched :mod:`kin_panda.vector` are thin shells
over them, so the single and the batched env cannot drift apart.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from kin_panda.robot import GOAL_HIGH_M, GOAL_LOW_M, PandaKinematics, load_panda

ACTION_DIM = 7
REWARD_TYPES = ("dense", "sparse")
OBS_TYPES = ("state", "dict")
try:  # the ufunc behind np.clip: np.clip's Python wrapper costs more than a 7-element clip
    from numpy._core.umath import clip as _clip
except ImportError:  # pragma: no cover - numpy < 2 spells the module numpy.core
    try:
        from numpy.core.umath import clip as _clip
    except ImportError:
        _clip = np.clip
# Bounds of the end-effector position in the observation space: the tool stays within 1.3 m of
# the base for any joint angles (the Panda's reach is about 1.19 m from joint 1, plus the tool).
_EE_LOW_M = np.array([-0.6 - 1.3, -1.3, -1.3])
_EE_HIGH_M = np.array([-0.6 + 1.3, 1.3, 1.3])


# --- the rules, as pure functions over single (7,) or batched (N, 7) arrays -----------------
def validate_action(action: Any, batch_shape: tuple[int, ...] = ()) -> np.ndarray:
    """The action as float64 of shape ``batch_shape + (7,)``, or a ValueError naming the problem.

    Finite out-of-range values are accepted (they are clipped later, as in panda-gym); NaN, inf,
    non-numeric data and wrong shapes are rejected.
    """
    expected = (*batch_shape, ACTION_DIM)
    if type(action) is np.ndarray and action.shape == expected and action.dtype.kind == "f":
        # Hot path (every env step): one copy and one reduction; a non-finite sum means a NaN
        # or inf somewhere, or finite values that overflowed, which the slow path tells apart.
        array = action.astype(np.float64)
        if math.isfinite(array.sum()):
            return array
    array = np.asarray(action)
    if array.dtype.kind not in "iuf":
        raise ValueError(f"action must be real numbers, got dtype {array.dtype}")
    if array.shape != expected:
        raise ValueError(f"action must have shape {expected}, got {array.shape}")
    array = array.astype(np.float64)
    if not np.isfinite(array).all():
        bad = np.argwhere(~np.isfinite(array))[0].tolist()
        raise ValueError(f"action must be finite, got {array[tuple(bad)]} at index {bad}")
    return array


def apply_action(
    q: np.ndarray,
    action: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    max_joint_delta_rad: float,
) -> np.ndarray:
    """``clip(q + max_joint_delta_rad * clip(action, -1, 1), lower, upper)``, radians."""
    return _clip(q + max_joint_delta_rad * _clip(action, -1.0, 1.0), lower, upper)


def sample_goal(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """(3,) uniform goal in the goal box, metres, or (n, 3) of them.

    ``sample_goal(rng, n)`` equals n successive ``sample_goal(rng)`` calls bit for bit and leaves
    ``rng`` in the same state (numpy fills the block in order), which lets the batched env draw
    goals in blocks and still match single envs.
    """
    return rng.uniform(GOAL_LOW_M, GOAL_HIGH_M, None if n is None else (n, 3))


def goal_distance(achieved_goal: np.ndarray, desired_goal: np.ndarray) -> np.ndarray:
    """Euclidean distance over the last axis, metres: (..., 3), (..., 3) -> (...)."""
    return np.linalg.norm(np.asarray(achieved_goal) - np.asarray(desired_goal), axis=-1)


def reward_from_distance(
    distance: float | np.ndarray, reward_type: str, distance_threshold: float
) -> float | np.ndarray:
    """Dense: ``-distance`` (metres); sparse: ``-1.0`` until within the threshold, then 0.

    A float in, a float out; an array in, a float64 array out.
    """
    if reward_type == "dense":
        return -distance
    return 0.0 - (distance >= distance_threshold)  # 0.0 - bool: -1.0 or 0.0, never -0.0


def make_observation(
    q: np.ndarray, ee: np.ndarray, goal: np.ndarray, obs_type: str
) -> np.ndarray | dict[str, np.ndarray]:
    """The paper's state ``[q (7), ee (3), goal (3)]`` as float32, or panda-gym's Dict.

    Works on single (7,), (3,), (3,) and batched (N, 7), (N, 3), (N, 3) inputs.
    """
    if obs_type == "state":
        return np.concatenate((q, ee, goal), axis=-1, dtype=np.float32)
    return {
        "observation": np.concatenate([q, ee], axis=-1).astype(np.float32),
        "achieved_goal": ee.astype(np.float32),
        "desired_goal": goal.astype(np.float32),
    }


def observation_space(robot: PandaKinematics, obs_type: str) -> spaces.Space:
    """Box(13,) for ``state``; Dict(observation (10,), achieved_goal, desired_goal) otherwise."""
    q_low, q_high = robot.lower, robot.upper
    ee = spaces.Box(_EE_LOW_M.astype(np.float32), _EE_HIGH_M.astype(np.float32), dtype=np.float32)
    goal = spaces.Box(GOAL_LOW_M.astype(np.float32), GOAL_HIGH_M.astype(np.float32))
    if obs_type == "state":
        low = np.concatenate([q_low, ee.low, goal.low]).astype(np.float32)
        high = np.concatenate([q_high, ee.high, goal.high]).astype(np.float32)
        return spaces.Box(low, high, dtype=np.float32)
    joint_and_ee = spaces.Box(
        np.concatenate([q_low, ee.low]).astype(np.float32),
        np.concatenate([q_high, ee.high]).astype(np.float32),
        dtype=np.float32,
    )
    return spaces.Dict({"observation": joint_and_ee, "achieved_goal": ee, "desired_goal": goal})


def validate_reset_options(
    options: dict[str, Any] | None, robot: PandaKinematics, batch_shape: tuple[int, ...] = ()
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``options["goal"]`` and ``options["q"]`` as float64, checked against the box and limits."""
    options = options or {}
    unknown = set(options) - {"goal", "q", "reset_mask"}
    if unknown:
        raise ValueError(f"unknown reset option(s) {sorted(unknown)}; known: goal, q, reset_mask")
    goal = options.get("goal")
    if goal is not None:
        goal = _as_batch(goal, "goal", (*batch_shape, 3), "metres")
        if not np.isfinite(goal).all():
            raise ValueError(f"options['goal'] must be finite, got {goal}")
        if (goal < GOAL_LOW_M - 1e-9).any() or (goal > GOAL_HIGH_M + 1e-9).any():
            raise ValueError(
                f"options['goal']={goal.tolist()} is outside the goal box "
                f"{GOAL_LOW_M.tolist()}..{GOAL_HIGH_M.tolist()} m"
            )
    q = options.get("q")
    if q is not None:
        q = _as_batch(q, "q", (*batch_shape, 7), "radians")
        if not np.isfinite(q).all():
            raise ValueError(f"options['q'] must be finite, got {q}")
        if (q < robot.lower - 1e-9).any() or (q > robot.upper + 1e-9).any():
            raise ValueError(
                f"options['q']={q.tolist()} is outside the joint limits "
                f"{robot.lower.tolist()}..{robot.upper.tolist()} rad"
            )
    return goal, q


def _as_batch(value: Any, name: str, shape: tuple[int, ...], unit: str) -> np.ndarray:
    """``options[name]`` as a float64 array of ``shape`` (one row broadcast to every sub-env),
    or a ``ValueError`` that names the option and the shapes it accepts."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"options[{name!r}] must be numbers in {unit}, got {value!r}") from None
    try:
        return np.broadcast_to(array, shape).copy()
    except ValueError:
        accepted = f"({shape[-1]},)" + (f" or {shape}" if len(shape) > 1 else "")
        raise ValueError(
            f"options[{name!r}] has shape {array.shape}; expected {accepted} ({unit})"
        ) from None


def validate_env_args(
    reward_type: str, obs_type: str, distance_threshold: float, max_joint_delta_rad: float
) -> None:
    """Fail at construction, naming the argument."""
    if reward_type not in REWARD_TYPES:
        raise ValueError(f"reward_type must be one of {REWARD_TYPES}, got {reward_type!r}")
    if obs_type not in OBS_TYPES:
        raise ValueError(f"obs_type must be one of {OBS_TYPES}, got {obs_type!r}")
    if not (np.isfinite(distance_threshold) and distance_threshold > 0):
        raise ValueError(f"distance_threshold must be > 0 metres, got {distance_threshold!r}")
    if not (np.isfinite(max_joint_delta_rad) and max_joint_delta_rad > 0):
        raise ValueError(f"max_joint_delta_rad must be > 0, got {max_joint_delta_rad!r}")


# --- the Gymnasium shell ----------------------------------------------------------------------
class KinPandaReachEnv(gym.Env):
    """Move the Panda's tool (``panda_hand_tcp``) to within 5 cm of a random target.

    A kinematic rebuild of panda-gym's ``PandaReachJointsDense-v3``: no dynamics, the joint
    angles are the whole state of the arm, and forward kinematics comes from Pinocchio.

    ## Action space
    ``Box(-1, 1, (7,), float32)``: joint increments; the joints move by
    ``max_joint_delta_rad * clip(action, -1, 1)`` (0.05 rad by default) and are clipped to
    their limits. Finite values outside [-1, 1] are clipped; NaN, inf or a wrong shape raise
    ``ValueError`` and leave the state unchanged.

    ## Observation space
    ``obs_type="state"`` (default): ``Box(13,) float32`` = joint angles (7, rad), tool position
    (3, m, world), goal position (3, m, world), the paper's state. ``obs_type="dict"`` gives a
    :class:`KinPandaReachGoalEnv`: panda-gym's ``Dict(observation=[q, ee] (10,),
    achieved_goal=ee, desired_goal=goal)`` with a batched ``compute_reward``, for HER.

    ## Rewards
    ``reward_type="dense"`` (default): ``-distance(ee, goal)`` in metres. ``"sparse"``: ``-1``
    until the distance is below ``distance_threshold``, then ``0``.

    ## Starting state
    Joints at panda-gym's neutral ``[0, 0.41, 0, -1.85, 0, 2.26, 0.79]`` rad; the goal uniform
    in ``x, y in [-0.15, 0.15], z in [0, 0.3]`` m (world frame; the base is at (-0.6, 0, 0)).
    ``reset(options={"goal": g, "q": q})`` pins either. All randomness comes from
    ``self.np_random``.

    ## Episode end
    Terminated when the distance is below ``distance_threshold`` (0.05 m): a true terminal.
    Truncated only by the time limit: 50 steps as registered; the paper evaluates with 5
    (``gymnasium.make("KinPandaReach-v0", max_episode_steps=5)``).
    ``info`` carries ``distance`` (m) and ``is_success``.

    ## Version history
    v0: first version.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 12}

    def __init__(
        self,
        reward_type: str = "dense",
        obs_type: str = "state",
        distance_threshold: float = 0.05,
        max_joint_delta_rad: float = 0.05,
        render_mode: str | None = None,
        urdf_path: str | None = None,
    ) -> None:
        validate_env_args(reward_type, obs_type, distance_threshold, max_joint_delta_rad)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.robot = load_panda(urdf_path)
        self.reward_type = reward_type
        self.obs_type = obs_type
        self.distance_threshold = float(distance_threshold)
        self.max_joint_delta_rad = float(max_joint_delta_rad)
        self.render_mode = render_mode
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)
        self.observation_space = observation_space(self.robot, obs_type)
        self._lower, self._upper = self.robot.lower, self.robot.upper
        self._q = self.robot.q0
        self._goal = np.zeros(3)
        self._ee = self.robot.ee_position(self._q)
        self._renderer: Any = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray | dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        goal, q = validate_reset_options(options, self.robot)
        self._goal = goal if goal is not None else sample_goal(self.np_random)
        self._q = q if q is not None else self.robot.q0
        self._ee = self.robot.ee_position(self._q)
        return self._observation(), self._info()

    def step(
        self, action: np.ndarray
    ) -> tuple[np.ndarray | dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        action = validate_action(action)
        self._q = apply_action(self._q, action, self._lower, self._upper, self.max_joint_delta_rad)
        self._ee = self.robot.ee_position(self._q)
        error = self._ee - self._goal
        distance = math.sqrt(error @ error)  # goal_distance for one arm, without its array calls
        reward = reward_from_distance(distance, self.reward_type, self.distance_threshold)
        terminated = distance < self.distance_threshold
        info = {"distance": distance, "is_success": terminated}
        return self._observation(), reward, terminated, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        from kin_panda.render import ArmRenderer  # matplotlib only when a picture is asked for

        if self._renderer is None:
            self._renderer = ArmRenderer()
        return self._renderer.draw(self.robot.link_positions(self._q), self._goal)

    def render_frame(self, tool_path: Any, title: str = "") -> np.ndarray:
        """The frame :meth:`render` draws, with the tool's path so far (T, 3, metres) as a line
        and a title: what ``python -m algos.play`` records."""
        from kin_panda.render import ArmRenderer

        if self._renderer is None:
            self._renderer = ArmRenderer()
        return self._renderer.draw(self.robot.link_positions(self._q), self._goal,
                                   np.asarray(tool_path), title)  # fmt: skip

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # --- state accessors (copies) -------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        """(7,) current joint angles, radians."""
        return self._q.copy()

    @property
    def goal(self) -> np.ndarray:
        """(3,) current goal, world frame, metres."""
        return self._goal.copy()

    def _observation(self) -> np.ndarray | dict[str, np.ndarray]:
        return make_observation(self._q, self._ee, self._goal, self.obs_type)

    def _info(self) -> dict[str, Any]:
        distance = float(goal_distance(self._ee, self._goal))
        return {"distance": distance, "is_success": distance < self.distance_threshold}


class KinPandaReachGoalEnv(KinPandaReachEnv):
    """``KinPandaReachEnv`` with panda-gym's Dict observation and ``compute_reward`` (for HER).

    A separate class because SB3 and panda-gym take any env with ``compute_reward`` to be a
    goal-conditioned env that must have Dict observations.
    """

    def __init__(self, **kwargs: Any) -> None:
        if kwargs.setdefault("obs_type", "dict") != "dict":
            raise ValueError(f"obs_type must be 'dict' here, got {kwargs['obs_type']!r}")
        super().__init__(**kwargs)

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        obs, _, terminated, truncated, info = super().step(action)
        # As in panda-gym: the reward is compute_reward of the (float32) observed goals, so a
        # relabelled transition in a HER buffer gets exactly the reward the env gave.
        reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], info))
        return obs, reward, terminated, truncated, info

    def compute_reward(
        self, achieved_goal: np.ndarray, desired_goal: np.ndarray, info: Any = None
    ) -> np.ndarray:
        """Reward for (..., 3) achieved and desired goals (HER relabelling); ``info`` unused."""
        distance = goal_distance(achieved_goal, desired_goal)
        return reward_from_distance(distance, self.reward_type, self.distance_threshold)


def make_reach_env(obs_type: str = "state", **kwargs: Any) -> KinPandaReachEnv:
    """The ``KinPandaReach-v0`` entry point: the goal-env subclass when ``obs_type="dict"``."""
    if obs_type == "dict":
        return KinPandaReachGoalEnv(**kwargs)
    return KinPandaReachEnv(obs_type=obs_type, **kwargs)
