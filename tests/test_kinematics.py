"""Pinocchio kinematics against MuJoCo (an independent implementation of the same MJCF)."""

import mujoco
import numpy as np
import pytest
from sgdapp.drivers.interfaces import UnreachableTargetError
from sgdapp.drivers.kinematics import UR5eKinematics, closing_axis_yaw, tool_down_pose
from sgdapp.drivers.ur5e.model import (
    DH_A,
    DH_ALPHA,
    DH_D,
    FINGER_JOINTS,
    JOINT_LOWER,
    JOINT_UPPER,
    TCP_Z,
    robot_mjcf,
)
from sgdapp.sim.robot import HOME_Q


@pytest.fixture(scope="module")
def kin():
    return UR5eKinematics()


@pytest.fixture(scope="module")
def mj():
    model = mujoco.MjModel.from_xml_string(robot_mjcf())
    return model, mujoco.MjData(model)


def dh_fk(q):
    """Textbook DH forward kinematics of the UR5e flange, written independently."""
    T = np.eye(4)
    for qi, d, a, alpha in zip(q, DH_D, DH_A, DH_ALPHA, strict=True):
        ct, st, ca, sa = np.cos(qi), np.sin(qi), np.cos(alpha), np.sin(alpha)
        row = [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]]
        T = T @ np.array(row)
    return T


def test_fk_matches_mujoco_on_1000_configurations(kin, mj):
    model, data = mj
    rng = np.random.default_rng(0)
    tcp = model.site("tcp").id
    tips = [model.site("left_fingertip").id, model.site("right_fingertip").id]
    finger_adr = [model.jnt_qposadr[model.joint(n).id] for n in FINGER_JOINTS]
    worst = 0.0
    for _ in range(1000):
        q = rng.uniform(JOINT_LOWER, JOINT_UPPER)
        travel = rng.uniform(0, 0.0425)
        data.qpos[:6] = q
        data.qpos[finger_adr] = travel
        mujoco.mj_kinematics(model, data)
        T = kin.fk(q)
        worst = max(worst, np.abs(T[:3, 3] - data.site_xpos[tcp]).max(),
                    np.abs(T[:3, :3] - data.site_xmat[tcp].reshape(3, 3)).max())
        ft = kin.fingertips(q, travel)
        worst = max(worst, np.abs(ft - data.site_xpos[tips]).max())
    assert worst < 1e-9


def test_fk_is_the_published_dh_chain(kin):
    rng = np.random.default_rng(1)
    for _ in range(100):
        q = rng.uniform(JOINT_LOWER, JOINT_UPPER)
        flange = dh_fk(q)
        expected_tcp = flange[:3, 3] + flange[:3, 2] * TCP_Z
        np.testing.assert_allclose(kin.fk(q)[:3, 3], expected_tcp, atol=1e-9)


def test_ik_round_trips_and_stays_near_the_seed(kin):
    rng = np.random.default_rng(2)
    for _ in range(100):
        q_true = HOME_Q + rng.uniform(-0.4, 0.4, 6)
        target = kin.fk(q_true)
        seed = q_true + rng.uniform(-0.05, 0.05, 6)
        q = kin.ik(target, seed)
        np.testing.assert_allclose(kin.fk(q), target, atol=1e-5)
        assert np.all(q >= JOINT_LOWER) and np.all(q <= JOINT_UPPER)
        # the nearest solution: the one we started next to, not another branch
        assert np.abs(q - q_true).max() < 1e-3


def test_tool_down_pose_round_trips_yaw():
    for yaw in np.linspace(-3, 3, 13):
        T = tool_down_pose(np.array([0.4, 0.1, 0.2]), yaw)
        assert np.isclose(closing_axis_yaw(T), yaw)
        np.testing.assert_allclose(T[:3, 2], [0, 0, -1])
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("target", [
    np.array([1.5, 0.0, 0.3]),  # beyond the 0.85 m reach
    np.array([np.nan, 0.0, 0.3]),
])
def test_unreachable_or_nan_target_raises(kin, target):
    T = tool_down_pose(np.nan_to_num(target, nan=0.0))
    if np.isnan(target).any():
        T[0, 3] = np.nan
    with pytest.raises(UnreachableTargetError):
        kin.ik(T, HOME_Q)
