"""A pure-numpy kinematic arm implementing `Robot`, so protocol tests need no physics engine.

Joints follow servo targets at a bounded speed (a perfect position servo); the gripper closes at
a fixed rate and stops on an optional object, which is what contact detection needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from sgdapp.drivers.interfaces import RobotState, UnreachableTargetError
from sgdapp.drivers.ur5e import dh as ur5e_dh

HOME_Q = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)


@dataclass
class KinematicArmConfig:
    period: float = 0.002
    q0: tuple[float, ...] = HOME_Q
    max_joint_speed: float = 3.14  # rad/s, the UR5e's wrist limit; a conservative bound
    gripper_time: float = 0.6  # s for a full stroke at speed 1
    object_at: float | None = None  # gripper position where fingers meet an object (None: none)
    finger_stroke: float = 0.085  # m, 2F-85
    tool_length: float = 0.15  # m from flange to fingertips
    tcp_offset: np.ndarray = field(default_factory=lambda: np.eye(4))


class KinematicArm:
    """Implements `sgdapp.drivers.interfaces.Robot`; `sync()` advances simulated time one period."""

    def __init__(self, config: KinematicArmConfig | None = None) -> None:
        self.config = config or KinematicArmConfig()
        self.period = self.config.period
        self._q = np.array(self.config.q0, dtype=np.float64)
        self._qd = np.zeros(6)
        self._target = self._q.copy()
        self._g = 0.0
        self._g_target = 0.0
        self._g_speed = 1.0
        self._t = 0.0

    def _tcp(self, q: np.ndarray) -> np.ndarray:
        return ur5e_dh.fk(q) @ self.config.tcp_offset

    def state(self) -> RobotState:
        tcp = self._tcp(self._q)
        half = 0.5 * self.config.finger_stroke * (1.0 - self._g)
        y, z = tcp[:3, 1], tcp[:3, 2]
        tip = tcp[:3, 3] + z * self.config.tool_length
        fingertips = np.stack([tip + y * half, tip - y * half])
        return RobotState(t=self._t, q=self._q.copy(), qd=self._qd.copy(), tcp=tcp,
                          gripper=self._g, fingertips=fingertips)

    def servo_joints(self, q: np.ndarray) -> None:
        q = np.asarray(q, dtype=np.float64).reshape(6)
        if not np.all(np.isfinite(q)):
            raise ValueError("joint target must be finite")
        self._target = q.copy()

    def servo_tcp(self, tcp: np.ndarray) -> None:
        T = np.asarray(tcp, dtype=np.float64) @ np.linalg.inv(self.config.tcp_offset)
        try:
            q = ur5e_dh.ik(T, self._target)
        except UnreachableTargetError:
            raise
        self.servo_joints(q)

    def set_gripper(self, position: float, speed: float = 1.0, force: float = 1.0) -> None:
        self._g_target = float(np.clip(position, 0.0, 1.0))
        self._g_speed = float(np.clip(speed, 0.01, 1.0))

    def sync(self) -> RobotState:
        dt = self.period
        step = np.clip(self._target - self._q, -self.config.max_joint_speed * dt,
                       self.config.max_joint_speed * dt)
        self._qd = step / dt
        self._q = self._q + step
        rate = self._g_speed * dt / self.config.gripper_time
        goal = self._g_target
        obj = self.config.object_at
        if obj is not None and goal > obj >= self._g - 1e-9:
            goal = obj
        self._g = float(self._g + np.clip(goal - self._g, -rate, rate))
        self._t += dt
        return self.state()

    def stop(self) -> None:
        self._target = self._q.copy()

    def close(self) -> None:
        pass

    def __enter__(self) -> KinematicArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
