"""UR5e kinematics with pinocchio, loaded from the same MJCF the stand-in simulates.

FK gives the TCP pose and the two fingertip positions; IK is damped least squares on the
6-D pose error, clamped to the joint limits at every iteration and started from the current
configuration, so it returns the solution nearest to where the arm already is (no wrist or
elbow flips mid-motion). An unreachable target raises `UnreachableTargetError`; a NaN never
leaves this module.
"""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pinocchio as pin
from sgdapp.drivers.interfaces import UnreachableTargetError
from sgdapp.drivers.ur5e.model import (
    FINGER_JOINTS,
    FINGERTIP_SITES,
    JOINT_LOWER,
    JOINT_UPPER,
    TCP_SITE,
    robot_mjcf,
)

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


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
        # IK runs every 2 ms servo cycle. It has its own pinocchio data (so FK calls cannot touch
        # what it caches), a scratch configuration (fingers at 0) and the damping term made once.
        self._ik_data = self.model.createData()
        self._ik_full = self._full_q(np.zeros(6))
        self._ik_damping = config.damping**2 * np.eye(6)
        self._ik_at: bytes | None = None  # the q whose TCP pose and Jacobians are in _ik_data
        self._ik_pose: tuple[np.ndarray, np.ndarray] = (np.zeros(3), np.eye(3))
        self._ik_last: tuple[bytes, bytes, np.ndarray] | None = None  # (target, seed, answer)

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
        if target.shape != (4, 4) or not np.isfinite(target).all():
            raise UnreachableTargetError(f"IK target is not a finite 4x4 pose: {target!r}")
        if q_seed.shape != (6,) or not np.isfinite(q_seed).all():
            raise UnreachableTargetError("IK seed is not a finite 6-vector")
        # A servo loop holding still asks again for the pose it just got, from that answer: the
        # answer is the same (the solve is a deterministic function of target and seed).
        key_target, key_seed = target.tobytes(), q_seed.tobytes()
        last = self._ik_last
        if last is not None and last[0] == key_target and last[1] == key_seed:
            return last[2].copy()
        goal = (target[:3, 3], target[:3, :3])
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
        self._ik_last = (key_target, q.tobytes(), q.copy())
        return q

    def _solve(self, goal: tuple[np.ndarray, np.ndarray], q0: np.ndarray) -> tuple[np.ndarray, bool]:
        """Damped least squares from `q0` towards `goal` (position, rotation matrix).

        Called once per servo cycle with the previous cycle's solution as the seed, so it
        usually ends after one or two iterations, and the Python around each pinocchio call is
        the cost: each iteration makes one kinematics pass (`computeJointJacobians` places the
        joints, then only the TCP frame is placed), none at all for the seed when it is the q
        the last pass was made at, and the Jacobian only when a step is taken. The arithmetic
        is that of a `framesForwardKinematics` + `computeJointJacobians` + `getFrameJacobian`
        + `np.linalg.solve` iteration, operation for operation.
        """
        cfg = self.config
        model, data, tcp, full = self.model, self._ik_data, self._tcp, self._ik_full
        lower, upper, damping = self.lower, self.upper, self._ik_damping
        goal_p, goal_R = goal
        pos_tol, rot_tol, max_step = cfg.position_tolerance, cfg.rotation_tolerance, cfg.max_step
        q = np.minimum(np.maximum(q0, lower), upper)
        for _ in range(cfg.max_iterations):
            key = q.tobytes()
            if key != self._ik_at:
                full[:6] = q
                pin.computeJointJacobians(model, data, full)  # joint placements and Jacobians
                current = pin.updateFramePlacement(model, data, tcp)
                self._ik_pose = (current.translation, current.rotation)
                self._ik_at = key
            p, R = self._ik_pose
            err_pos = goal_p - p
            err_rot = R @ pin.log3(R.T @ goal_R)
            if math.sqrt(err_pos.dot(err_pos)) < pos_tol and math.sqrt(err_rot.dot(err_rot)) < rot_tol:
                return q, True
            J = pin.getFrameJacobian(model, data, tcp, _LWA)[:, :6]
            dq = J.T @ _linear_solve(J @ J.T + damping, np.concatenate((err_pos, err_rot)))
            step = max(map(abs, dq.tolist()))
            if step > max_step:
                dq *= max_step / step
            q = np.minimum(np.maximum(q + dq, lower), upper)
        return q, False


_SOLVE1 = getattr(getattr(np.linalg, "_umath_linalg", None), "solve1", None)


def _linear_solve(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`np.linalg.solve(A, b)` for a float64 matrix and vector, bit for bit, without the ~5 us
    of checks and error-state set-up around its LAPACK call (the servo IK solves a 6x6 system
    in most 2 ms cycles). Anything but a finite answer goes through `np.linalg.solve` itself,
    so a singular matrix raises `LinAlgError` exactly as before."""
    if _SOLVE1 is not None:
        x = _SOLVE1(A, b, signature="dd->d")
        if np.isfinite(x).all():
            return x
    return np.linalg.solve(A, b)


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


def closing_axis_yaw(tcp: np.ndarray) -> float:
    """Yaw of the closing axis (tool y) about the base z axis, for a roughly tool-down pose: the
    angle `tool_down_pose` takes. (`drivers.motion.tool_yaw` measures the tool x axis instead.)"""
    y = tcp[:3, 1]
    return float(np.arctan2(y[1], y[0]))
