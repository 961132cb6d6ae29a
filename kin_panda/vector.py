"""The batched ``KinPandaReach-v0``: N arms stepped at once in numpy.

``gymnasium.make_vec("KinPandaReach-v0", num_envs=N, vectorization_mode="vector_entry_point")``
builds it. It runs the same pure rules as :class:`kin_panda.reach.KinPandaReachEnv` over (N, ...)
arrays and gives each sub-env its own random generator seeded like ``SyncVectorEnv`` does
(``seed + i``), so N arms here equal N single envs with the same seeds and actions, step for step
(``tests/kin_panda/test_vector.py``).

## Autoreset
``autoreset_mode`` (``metadata["autoreset_mode"]``), Gymnasium's three modes:

- ``SAME_STEP`` (default): an episode that ends is reset inside the same ``step``; the returned
  observation is the new episode's first, and the last observation of the ended episode is in
  ``infos["final_obs"]`` (a full (N, 13) array, valid where ``infos["_final_obs"]``). This is
  what the agents use: a truncated step bootstraps from ``final_obs``.
- ``NEXT_STEP`` (Gymnasium's default): the step after an end resets that sub-env, ignores its
  action and returns reward 0, not terminated, not truncated.
- ``DISABLED``: nothing resets by itself; call ``reset(options={"reset_mask": mask})``. A
  sub-env stepped after its episode ended just carries on from where it is (the evaluator uses
  this: it steps all targets K times and reads each one's first termination).

``infos["distance"]`` and ``infos["is_success"]`` always describe the transition just taken
(for an ended episode, its final state), with the ``_distance`` / ``_is_success`` masks of
Gymnasium's vector info convention. Truncation follows ``TimeLimit``: ``truncated`` is set when
the step count reaches ``max_episode_steps``, even on a terminating step.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from kin_panda.reach import (
    ACTION_DIM,
    apply_action,
    goal_distance,
    make_observation,
    observation_space,
    reward_from_distance,
    sample_goal,
    validate_action,
    validate_env_args,
    validate_reset_options,
)
from kin_panda.robot import load_panda

GOAL_BLOCK = 64
"""Goals drawn at a time from each sub-env's generator (a Python call per sub-env per 64 resets,
not per reset: at N=16384 per-reset draws took half the step time)."""


class KinPandaReachVectorEnv(VectorEnv):
    """N kinematic Panda arms reaching N goals; the rules of ``KinPandaReachEnv`` batched."""

    metadata: ClassVar[dict[str, Any]] = {
        "autoreset_mode": AutoresetMode.SAME_STEP,
        "render_modes": [],
    }

    def __init__(
        self,
        num_envs: int = 1,
        max_episode_steps: int = 50,
        autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
        reward_type: str = "dense",
        obs_type: str = "state",
        distance_threshold: float = 0.05,
        max_joint_delta_rad: float = 0.05,
        render_mode: str | None = None,
        urdf_path: str | None = None,
    ) -> None:
        validate_env_args(reward_type, obs_type, distance_threshold, max_joint_delta_rad)
        if not (isinstance(num_envs, int | np.integer) and num_envs >= 1):
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if not (isinstance(max_episode_steps, int | np.integer) and max_episode_steps >= 1):
            raise ValueError(f"max_episode_steps must be an integer >= 1, got {max_episode_steps}")
        if render_mode is not None:
            raise ValueError("the batched env does not render; use KinPandaReachEnv for pictures")
        self.autoreset_mode = AutoresetMode(autoreset_mode)
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode}
        self.robot = load_panda(urdf_path)
        self.num_envs = int(num_envs)
        self.max_episode_steps = int(max_episode_steps)
        self.reward_type = reward_type
        self.obs_type = obs_type
        self.distance_threshold = float(distance_threshold)
        self.max_joint_delta_rad = float(max_joint_delta_rad)
        self.render_mode = None

        self.single_action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), dtype=np.float32)
        self.single_observation_space = observation_space(self.robot, obs_type)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)

        n = self.num_envs
        self._lower, self._upper, self._q0 = self.robot.lower, self.robot.upper, self.robot.q0
        # Each sub-env's generator is made at its first random goal: an evaluation that passes
        # 100,000 goals explicitly never pays for building a generator it does not use.
        self._seeds: list[int | None] = [None] * n
        self._rngs: list[np.random.Generator | None] = [None] * n
        self._goal_block = np.empty((n, GOAL_BLOCK, 3))  # goals drawn ahead, per sub-env
        self._goal_cursor = np.full(n, GOAL_BLOCK)  # next unused row; GOAL_BLOCK: none left
        self._q = np.tile(self._q0, (n, 1))  # (N, 7) rad
        self._goal = np.zeros((n, 3))  # (N, 3) m
        self._ee = self.robot.ee_positions(self._q)  # (N, 3) m
        self._elapsed = np.zeros(n, dtype=np.int64)  # steps in the current episode
        self._needs_reset = np.zeros(n, dtype=bool)  # NEXT_STEP / DISABLED bookkeeping

    # --- Gymnasium API --------------------------------------------------------------------------
    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray | dict[str, np.ndarray], dict[str, Any]]:
        """Reset all sub-envs, or those in ``options["reset_mask"]``; ``seed`` int -> seed + i."""
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, int) else seed
            if len(seeds) != self.num_envs:
                raise ValueError(f"seed must be an int or {self.num_envs} seeds, got {len(seeds)}")
            self._seeds, self._rngs = list(seeds), [None] * self.num_envs
            self._goal_cursor[:] = GOAL_BLOCK
        mask = np.ones(self.num_envs, dtype=bool)
        if options is not None and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"])
            if mask.dtype != np.bool_ or mask.shape != (self.num_envs,):
                raise ValueError(
                    f"options['reset_mask'] must be a bool array of shape ({self.num_envs},), "
                    f"got {mask.dtype} {mask.shape}"
                )
        goal, q = validate_reset_options(options, self.robot, (self.num_envs,))
        self._reset_envs(np.flatnonzero(mask), goal, q)
        return self._observation(), self._info(goal_distance(self._ee, self._goal))

    def step(
        self, actions: np.ndarray
    ) -> tuple[
        np.ndarray | dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray, dict[str, Any]
    ]:
        actions = validate_action(actions, (self.num_envs,))  # before any state changes
        stepping = ~self._needs_reset

        q = apply_action(self._q, actions, self._lower, self._upper, self.max_joint_delta_rad)
        self._q = q if stepping.all() else np.where(stepping[:, None], q, self._q)
        self._ee = self.robot.ee_positions(self._q)
        distance = goal_distance(self._ee, self._goal)
        rewards = reward_from_distance(distance, self.reward_type, self.distance_threshold)
        terminated = distance < self.distance_threshold
        self._elapsed += stepping
        truncated = self._elapsed >= self.max_episode_steps
        infos = self._info(distance)

        if not stepping.all():  # NEXT_STEP: the sub-envs that ended last step restart now
            restarting = ~stepping
            self._reset_envs(np.flatnonzero(restarting))
            rewards[restarting], terminated[restarting], truncated[restarting] = 0.0, False, False
            infos["distance"][restarting] = goal_distance(self._ee, self._goal)[restarting]
            infos["is_success"][restarting] = False
            self._needs_reset[restarting] = False
        ended = (terminated | truncated) & stepping

        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            if ended.any():
                infos["final_obs"] = self._observation()
                infos["_final_obs"] = ended
                self._reset_envs(np.flatnonzero(ended))
        elif self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._needs_reset |= ended
        return self._observation(), rewards, terminated, truncated, infos

    # --- state accessors (copies) -----------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        """(N, 7) current joint angles, radians."""
        return self._q.copy()

    @property
    def goal(self) -> np.ndarray:
        """(N, 3) current goals, world frame, metres."""
        return self._goal.copy()

    # --- state, for exact resume -----------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        """Everything the env's future depends on, as copies: each sub-env's joints, goal, tool
        position, step count and pending reset, its goal stream (seed, generator state and the
        goals drawn ahead). :meth:`set_state` on an env of the same size continues it exactly,
        so a training run resumed from a checkpoint goes on mid-episode as if never stopped."""
        return {
            "num_envs": self.num_envs,
            "q": self._q.copy(),
            "goal": self._goal.copy(),
            "ee": self._ee.copy(),
            "elapsed": self._elapsed.copy(),
            "needs_reset": self._needs_reset.copy(),
            "goal_block": self._goal_block.copy(),
            "goal_cursor": self._goal_cursor.copy(),
            "seeds": list(self._seeds),
            "rngs": [None if r is None else r.bit_generator.state for r in self._rngs],
        }

    def set_state(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`get_state`'s record (``ValueError`` for another env size)."""
        if state.get("num_envs") != self.num_envs:
            raise ValueError(f"a state of {state.get('num_envs')} sub-envs, not {self.num_envs}")
        self._q = np.array(state["q"], dtype=float)
        self._goal = np.array(state["goal"], dtype=float)
        self._ee = np.array(state["ee"], dtype=float)
        self._elapsed = np.array(state["elapsed"], dtype=np.int64)
        self._needs_reset = np.array(state["needs_reset"], dtype=bool)
        self._goal_block = np.array(state["goal_block"], dtype=float)
        self._goal_cursor = np.array(state["goal_cursor"], dtype=np.int64)
        self._seeds = list(state["seeds"])
        self._rngs = []
        for seed, rng_state in zip(self._seeds, state["rngs"], strict=True):
            if rng_state is None:
                self._rngs.append(None)
                continue
            rng = seeding.np_random(seed)[0]
            rng.bit_generator.state = rng_state
            self._rngs.append(rng)

    # --- internals -------------------------------------------------------------------------------
    def _reset_envs(
        self, indices: np.ndarray, goal: np.ndarray | None = None, q: np.ndarray | None = None
    ) -> None:
        """New episodes for ``indices``: pinned goal / q rows if given, else sampled / q0."""
        if indices.size == 0:
            return
        if goal is not None:
            self._goal[indices] = goal[indices]
        else:
            self._goal[indices] = self._next_goals(indices)
        self._q[indices] = q[indices] if q is not None else self._q0
        self._ee[indices] = self.robot.ee_positions(self._q[indices])
        self._elapsed[indices] = 0
        self._needs_reset[indices] = False

    def _next_goals(self, indices: np.ndarray) -> np.ndarray:
        """(len(indices), 3) the next goal of each sub-env's own stream, as a single env draws."""
        for i in indices[self._goal_cursor[indices] == GOAL_BLOCK]:
            rng = self._rngs[i]
            if rng is None:
                rng = self._rngs[i] = seeding.np_random(self._seeds[i])[0]
            self._goal_block[i] = sample_goal(rng, GOAL_BLOCK)
            self._goal_cursor[i] = 0
        goals = self._goal_block[indices, self._goal_cursor[indices]]
        self._goal_cursor[indices] += 1
        return goals

    def _observation(self) -> np.ndarray | dict[str, np.ndarray]:
        return make_observation(self._q, self._ee, self._goal, self.obs_type)

    def _info(self, distance: np.ndarray) -> dict[str, Any]:
        mask = np.ones(self.num_envs, dtype=bool)
        return {
            "distance": distance,
            "_distance": mask,
            "is_success": distance < self.distance_threshold,
            "_is_success": mask.copy(),
        }
