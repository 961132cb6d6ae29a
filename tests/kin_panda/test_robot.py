"""The kinematic model: URDF discovery, the reduced 7-DoF model, batched FK against Pinocchio."""

import numpy as np
import pinocchio as pin
import pytest

from kin_panda.robot import (
    BASE_POSITION_M,
    EE_FRAME,
    URDF_ENV_VAR,
    PandaKinematics,
    find_panda_urdf,
    load_panda,
)


@pytest.fixture(scope="module")
def robot() -> PandaKinematics:
    return load_panda()


def test_urdf_is_found_in_the_wheel():
    assert find_panda_urdf().name == "panda.urdf"


def test_explicit_urdf_path_and_env_var(monkeypatch, tmp_path):
    urdf = find_panda_urdf()
    assert find_panda_urdf(urdf) == urdf
    monkeypatch.setenv(URDF_ENV_VAR, str(urdf))
    assert find_panda_urdf() == urdf
    monkeypatch.setenv(URDF_ENV_VAR, str(tmp_path / "missing.urdf"))
    with pytest.raises(FileNotFoundError, match=URDF_ENV_VAR):
        find_panda_urdf()
    with pytest.raises(FileNotFoundError, match="urdf_path"):
        find_panda_urdf(tmp_path / "missing.urdf")


def test_missing_package_names_what_to_install(monkeypatch):
    import importlib.metadata

    def no_dist(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.delenv(URDF_ENV_VAR, raising=False)
    monkeypatch.setattr(importlib.metadata, "distribution", no_dist)
    with pytest.raises(FileNotFoundError, match="pip install example-robot-data"):
        find_panda_urdf()


def test_foreign_urdf_is_rejected(tmp_path):
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(
        '<robot name="one"><link name="a"/><link name="b"/>'
        '<joint name="j" type="revolute"><parent link="a"/><child link="b"/>'
        '<axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint></robot>'
    )
    with pytest.raises(ValueError, match="not the Panda"):
        PandaKinematics(urdf)


def test_reduced_model_has_seven_revolute_joints_and_the_tool_frame(robot):
    assert robot.model.nq == 7
    assert [j.shortname() for j in robot.model.joints[1:]] == ["JointModelRZ"] * 7
    assert robot.model.existFrame(EE_FRAME)
    np.testing.assert_allclose(robot.lower[[3, 5]], [-3.0718, -0.0175])
    np.testing.assert_allclose(robot.upper[[3, 5]], [-0.0698, 3.7525])


def test_base_is_moved_to_minus_0_6(robot):
    # The world position of joint 1's origin is the base plus the URDF's 0.333 m column.
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, robot.q0)
    np.testing.assert_allclose(data.oMi[1].translation, BASE_POSITION_M + [0, 0, 0.333])


def test_ee_at_neutral_matches_panda_gym(robot):
    # panda-gym's neutral puts the tool about 4 cm ahead of the origin and 20 cm up.
    np.testing.assert_allclose(robot.ee_position(robot.q0), [0.0384, 0.0, 0.1990], atol=1e-3)


def test_batched_fk_matches_pinocchio_on_10k_configurations(robot):
    rng = np.random.default_rng(0)
    q = rng.uniform(robot.lower, robot.upper, size=(10_000, 7))
    reference = np.array([robot.ee_position(qi) for qi in q])
    assert np.abs(robot.ee_positions(q) - reference).max() < 1e-9


def test_small_batches_take_the_pinocchio_path_and_agree(robot):
    q = np.random.default_rng(2).uniform(robot.lower, robot.upper, size=(5, 7))
    np.testing.assert_array_equal(robot.ee_positions(q), [robot.ee_position(qi) for qi in q])
    assert robot.ee_positions(q[:0]).shape == (0, 3)


def test_fk_returns_copies_not_views(robot):
    first = robot.ee_position(robot.q0)
    robot.ee_position(robot.upper)
    np.testing.assert_allclose(first, robot.ee_position(robot.q0))
    q0 = robot.q0
    q0[:] = 0
    assert robot.q0[1] == pytest.approx(0.41)


def test_jacobian_matches_finite_differences(robot):
    rng = np.random.default_rng(1)
    for q in rng.uniform(robot.lower, robot.upper, size=(5, 7)):
        h = 1e-6
        numeric = np.stack(
            [(robot.ee_position(q + h * e) - robot.ee_position(q - h * e)) / (2 * h)
             for e in np.eye(7)], axis=1,
        )  # fmt: skip
        np.testing.assert_allclose(robot.ee_jacobian(q), numeric, atol=1e-7)


def test_batched_fk_rejects_bad_shapes(robot):
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        robot.ee_positions(np.zeros(7))


def test_link_positions_end_at_the_tool(robot):
    links = robot.link_positions(robot.q0)
    np.testing.assert_allclose(links[0], BASE_POSITION_M)
    np.testing.assert_allclose(links[-1], robot.ee_position(robot.q0))


def test_batched_fk_falls_back_to_numpy_where_torch_trig_is_inaccurate(robot, monkeypatch):
    import torch

    from kin_panda import robot as robot_module

    q = np.random.default_rng(3).uniform(robot.lower, robot.upper, size=(100, 7))
    reference = np.array([robot.ee_position(qi) for qi in q])
    true_cos = torch.cos
    monkeypatch.setattr(torch, "cos", lambda x: true_cos(x) * (1 + 1e-8))
    robot_module._torch_trig_is_accurate.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match="numpy's"):
            assert not robot_module._torch_trig_is_accurate()
        assert np.abs(robot.ee_positions(q) - reference).max() < 1e-12
    finally:
        robot_module._torch_trig_is_accurate.cache_clear()
    monkeypatch.undo()
    assert robot_module._torch_trig_is_accurate()
