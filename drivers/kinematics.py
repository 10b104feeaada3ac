"""UR5e kinematics with pinocchio, loaded from the same MJCF the stand-in simulates.

FK gives the TCP pose and the two fingertip positions; IK is damped least squares on the
6-D pose error, clamped to the joint limits at every iteration and started from the current
configuration, so it returns the solution nearest to where the arm already is (no wrist or
elbow flips mid-motion). An unreachable target raises `UnreachableTargetError`; a NaN never
leaves this module.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pinocchio as pin
from sgdapp.drivers.interfaces import UnreachableTargetError
from sgdapp.drivers.ur5e_model import (
    FINGER_JOINTS,
    FINGERTIP_SITES,
    JOINT_LOWER,
    JOINT_UPPER,
    TCP_SITE,
    robot_mjcf,
)


@dataclass(frozen=True)
class IKConfig:
    max_iterations: int = 200
    position_tolerance: float = 1e-5  # m
    rotation_tolerance: float = 1e-4  # rad
    damping: float = 1e-3
    max_step: float = 0.5  # rad per iteration, keeps DLS well inside its linear region


@lru_cache(maxsize=1)
def _load_model() -> pin.Model:
    # pinocchio reads MJCF from a file only.
    fd, path = tempfile.mkstemp(suffix=".xml", prefix="sgdapp_ur5e_")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(robot_mjcf())
        return pin.buildModelFromMJCF(path)
    finally:
        os.unlink(path)


class UR5eKinematics:
    """FK/IK of the UR5e arm (6 joints) and the fingertip positions of its gripper."""

    def __init__(self, config: IKConfig = IKConfig()) -> None:
        self.config = config
        self.model = _load_model()
        self.data = self.model.createData()
        self._tcp = self.model.getFrameId(TCP_SITE)
        self._tips = [self.model.getFrameId(n) for n in FINGERTIP_SITES]
        self._finger_idx = [self.model.joints[self.model.getJointId(n)].idx_q for n in FINGER_JOINTS]
        self.lower = JOINT_LOWER.copy()
        self.upper = JOINT_UPPER.copy()

    def _full_q(self, q: np.ndarray, finger_travel: float = 0.0) -> np.ndarray:
        full = np.zeros(self.model.nq)
        full[:6] = q
        for i in self._finger_idx:
            full[i] = finger_travel
        return full

    def fk(self, q: np.ndarray) -> np.ndarray:
        """TCP pose (4x4, base frame) for arm joints `q`."""
        pin.framesForwardKinematics(self.model, self.data, self._full_q(np.asarray(q, dtype=float)))
        return self.data.oMf[self._tcp].homogeneous.copy()

    def fingertips(self, q: np.ndarray, finger_travel: float) -> np.ndarray:
        """(2, 3) fingertip positions for arm joints `q` and one finger's travel (m)."""
        pin.framesForwardKinematics(self.model, self.data, self._full_q(np.asarray(q, dtype=float), finger_travel))
        return np.stack([self.data.oMf[i].translation.copy() for i in self._tips])

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """6x6 TCP Jacobian (linear; angular) in the base frame at the TCP."""
        full = self._full_q(q)
        pin.computeJointJacobians(self.model, self.data, full)
        pin.updateFramePlacements(self.model, self.data)
        J = pin.getFrameJacobian(self.model, self.data, self._tcp, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return J[:, :6]

    def ik(self, target: np.ndarray, q_seed: np.ndarray) -> np.ndarray:
        """Joint positions reaching `target` (4x4), nearest to `q_seed`.

        Raises UnreachableTargetError when the target is not finite or no solution within the
        joint limits is found.
        """
        target = np.asarray(target, dtype=float)
        q_seed = np.asarray(q_seed, dtype=float)
        if target.shape != (4, 4) or not np.all(np.isfinite(target)):
            raise UnreachableTargetError(f"IK target is not a finite 4x4 pose: {target!r}")
        if q_seed.shape != (6,) or not np.all(np.isfinite(q_seed)):
            raise UnreachableTargetError("IK seed is not a finite 6-vector")
        goal = pin.SE3(target[:3, :3], target[:3, 3])
        q, converged = self._solve(goal, q_seed)
        if not converged:
            # A second start from a reflected wrist sometimes escapes a local minimum; keep the
            # nearest of whatever converges.
            candidates = []
            for dq in (np.array([0, 0, 0, 0.5, 0.5, 0]), np.array([0, 0, 0, -0.5, -0.5, 0])):
                qc, ok = self._solve(goal, np.clip(q_seed + dq, self.lower, self.upper))
                if ok:
                    candidates.append(qc)
            if not candidates:
                p = target[:3, 3]
                raise UnreachableTargetError(f"no IK solution for TCP target at {np.round(p, 4).tolist()}")
            q = min(candidates, key=lambda c: float(np.linalg.norm(c - q_seed)))
        return q

    def _solve(self, goal: pin.SE3, q0: np.ndarray) -> tuple[np.ndarray, bool]:
        cfg = self.config
        q = np.clip(q0.copy(), self.lower, self.upper)
        lam2 = cfg.damping**2
        for _ in range(cfg.max_iterations):
            full = self._full_q(q)
            pin.framesForwardKinematics(self.model, self.data, full)
            current = self.data.oMf[self._tcp]
            err_pos = goal.translation - current.translation
            err_rot = current.rotation @ pin.log3(current.rotation.T @ goal.rotation)
            if np.linalg.norm(err_pos) < cfg.position_tolerance and np.linalg.norm(err_rot) < cfg.rotation_tolerance:
                return q, True
            pin.computeJointJacobians(self.model, self.data, full)
            J = pin.getFrameJacobian(self.model, self.data, self._tcp, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:, :6]
            err = np.concatenate([err_pos, err_rot])
            dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), err)
            step = np.max(np.abs(dq))
            if step > cfg.max_step:
                dq *= cfg.max_step / step
            q = np.clip(q + dq, self.lower, self.upper)
        return q, False


def tool_down_pose(position: np.ndarray, yaw: float = 0.0) -> np.ndarray:
    """A TCP pose at `position` with the tool z axis pointing down and the fingers' closing
    axis (tool y) turned by `yaw` about the base z axis."""
    c, s = np.cos(yaw), np.sin(yaw)
    # Tool axes in the base frame: z down; y at angle yaw in the horizontal plane; x = y cross z.
    y = np.array([c, s, 0.0])
    z = np.array([0.0, 0.0, -1.0])
    x = np.cross(y, z)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, y, z
    T[:3, 3] = position
    return T


def tool_yaw(tcp: np.ndarray) -> float:
    """Yaw of the closing axis (tool y) about the base z axis, for a roughly tool-down pose."""
    y = tcp[:3, 1]
    return float(np.arctan2(y[1], y[0]))
