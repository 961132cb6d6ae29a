"""The batched env: equal to N single envs, its autoreset modes, bad input."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import kin_panda
from kin_panda.vector import KinPandaReachVectorEnv

N = 6
# The single env runs Pinocchio's FK, the batched one its numpy kernel; they agree to round-off
# (about 1e-16 m), so rewards and distances are compared to 1e-12 and the float32 tool position
# to 1e-7 m (one float32 step); joints, goals (from the generators) and flags must be identical.
FLOAT_ATOL = 1e-12


def _assert_same_obs(batched, single):
    np.testing.assert_array_equal(batched[:7], single[:7])
    np.testing.assert_allclose(batched[7:10], single[7:10], rtol=0, atol=1e-7)
    np.testing.assert_array_equal(batched[10:], single[10:])


def _singles(n, max_episode_steps=50):
    return [gym.make(kin_panda.ENV_ID, max_episode_steps=max_episode_steps) for _ in range(n)]


def _actions(steps, n, seed=0):
    # Large actions so that some episodes terminate and others truncate.
    return np.random.default_rng(seed).uniform(-3, 3, size=(steps, n, 7)).astype(np.float32)


def test_make_vec_builds_the_native_env():
    envs = gym.make_vec(kin_panda.ENV_ID, num_envs=4, vectorization_mode="vector_entry_point")
    assert isinstance(envs.unwrapped, KinPandaReachVectorEnv)
    assert envs.unwrapped.max_episode_steps == 50
    assert envs.observation_space.shape == (4, 13)
    assert envs.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP


def test_same_step_matches_n_single_envs():
    """Same seeds and actions: identical observations, rewards, flags and final observations."""
    limit, steps = 10, 60
    vec = KinPandaReachVectorEnv(num_envs=N, max_episode_steps=limit)
    singles = _singles(N, limit)
    obs, _ = vec.reset(seed=42)
    single_obs = [env.reset(seed=42 + i)[0] for i, env in enumerate(singles)]
    for batched, single in zip(obs, single_obs, strict=True):
        _assert_same_obs(batched, single)
    ends = {"terminated": 0, "truncated": 0}
    actions = _actions(steps, N)
    for t in range(steps):
        obs, rewards, terminated, truncated, infos = vec.step(actions[t])
        for i, env in enumerate(singles):
            o, r, te, tr, info = env.step(actions[t, i])
            assert (te, tr) == (terminated[i], truncated[i])
            assert r == pytest.approx(rewards[i], abs=FLOAT_ATOL)
            assert info["distance"] == pytest.approx(infos["distance"][i], abs=FLOAT_ATOL)
            if te or tr:
                _assert_same_obs(infos["final_obs"][i], o)
                assert infos["_final_obs"][i]
                ends["terminated" if te else "truncated"] += 1
                o, _ = env.reset()
            _assert_same_obs(obs[i], o)
    assert ends["truncated"] > 0


def test_same_step_terminations_match_single_envs():
    """Goals near the start so that episodes end by termination too."""
    vec = KinPandaReachVectorEnv(num_envs=N, max_episode_steps=50)
    singles = _singles(N)
    start = vec.robot.ee_position(vec.robot.q0)
    goal = np.clip(start + [0.0, 0.0, 0.07], [-0.15, -0.15, 0], [0.15, 0.15, 0.3])
    vec.reset(seed=1, options={"goal": goal})
    for i, env in enumerate(singles):
        env.reset(seed=1 + i, options={"goal": goal})
    rng = np.random.default_rng(0)
    terminations = 0
    for _ in range(40):
        actions = rng.uniform(-1, 1, (N, 7)).astype(np.float32)
        obs, rewards, terminated, truncated, _ = vec.step(actions)
        for i, env in enumerate(singles):
            o, r, te, tr, _ = env.step(actions[i])
            assert (te, tr) == (terminated[i], truncated[i])
            assert r == pytest.approx(rewards[i], abs=FLOAT_ATOL)
            if te or tr:
                terminations += te
                o, _ = env.reset()
            _assert_same_obs(obs[i], o)
    assert terminations > 0


def test_next_step_autoreset_follows_gymnasium():
    limit = 3
    vec = KinPandaReachVectorEnv(num_envs=2, max_episode_steps=limit, autoreset_mode="NextStep")
    vec.reset(seed=0)
    zero = np.zeros((2, 7), dtype=np.float32)
    for _ in range(limit - 1):
        assert not vec.step(zero)[3].any()
    obs, _, _, truncated, infos = vec.step(zero)
    assert truncated.all() and "final_obs" not in infos
    goals_before = vec.goal
    obs, rewards, terminated, truncated, _ = vec.step(np.ones((2, 7), dtype=np.float32))
    np.testing.assert_array_equal(rewards, [0.0, 0.0])
    assert not terminated.any() and not truncated.any()
    # The restarted sub-envs ignored the action: they are back at q0.
    np.testing.assert_allclose(obs[:, :7], np.tile(vec.robot.q0, (2, 1)), atol=1e-7)
    assert not np.array_equal(vec.goal, goals_before)


def test_disabled_autoreset_never_resets_by_itself():
    vec = KinPandaReachVectorEnv(num_envs=2, max_episode_steps=1, autoreset_mode="Disabled")
    vec.reset(seed=0)
    goals = vec.goal
    vec.step(np.zeros((2, 7), dtype=np.float32))
    _, _, _, truncated, infos = vec.step(np.ones((2, 7), dtype=np.float32))
    assert truncated.all() and "final_obs" not in infos
    np.testing.assert_array_equal(vec.goal, goals)  # same episodes, carried on
    assert not np.allclose(vec.q, vec.robot.q0)
    vec.reset(options={"reset_mask": np.array([True, False])})
    assert not np.array_equal(vec.goal[0], goals[0])
    np.testing.assert_array_equal(vec.goal[1], goals[1])


def test_bad_batched_action_leaves_state_unchanged():
    vec = KinPandaReachVectorEnv(num_envs=3)
    vec.reset(seed=0)
    q = vec.q
    bad = np.zeros((3, 7))
    bad[1, 4] = np.nan
    with pytest.raises(ValueError, match=r"finite.*\[1, 4\]"):
        vec.step(bad)
    with pytest.raises(ValueError, match="shape"):
        vec.step(np.zeros((2, 7)))
    np.testing.assert_array_equal(vec.q, q)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [({"num_envs": 0}, "num_envs"), ({"max_episode_steps": 0}, "max_episode_steps"),
     ({"reward_type": "x"}, "reward_type"), ({"autoreset_mode": "sometimes"}, "sometimes")],
)  # fmt: skip
def test_bad_constructor_arguments_are_named(kwargs, name):
    with pytest.raises(ValueError, match=name):
        KinPandaReachVectorEnv(**kwargs)


def test_dict_observations_batch():
    vec = KinPandaReachVectorEnv(num_envs=3, obs_type="dict")
    obs, _ = vec.reset(seed=0)
    assert obs["observation"].shape == (3, 10) and obs["desired_goal"].shape == (3, 3)
    assert vec.observation_space.contains(obs)


def test_seeded_batches_are_deterministic():
    def run(seed):
        vec = KinPandaReachVectorEnv(num_envs=4, max_episode_steps=5)
        out = [vec.reset(seed=seed)[0]]
        for actions in _actions(12, 4):
            out.append(vec.step(actions)[0])
        return np.stack(out)

    np.testing.assert_array_equal(run(3), run(3))


def test_goal_streams_match_single_envs_across_many_resets():
    """150 one-step episodes per sub-env: past the batched env's block of 64 prefetched goals."""
    vec = KinPandaReachVectorEnv(num_envs=3, max_episode_steps=1)
    singles = _singles(3, max_episode_steps=1)
    vec.reset(seed=11)
    for i, env in enumerate(singles):
        env.reset(seed=11 + i)
    zero = np.zeros((3, 7), dtype=np.float32)
    for _ in range(150):
        vec.step(zero)
        for i, env in enumerate(singles):
            env.step(zero[i])
            env.reset()
            np.testing.assert_array_equal(vec.goal[i], env.unwrapped.goal)
