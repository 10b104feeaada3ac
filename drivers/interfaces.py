"""The typed seams between hardware and logic.

Everything above `drivers/` (recording, deployment, evaluation, the app) talks to a robot and a
camera only through these protocols, so the MuJoCo stand-in, the RTDE driver and any future arm
are interchangeable.

Conventions used everywhere in sgdapp:

* All poses are 4x4 homogeneous matrices in the **robot base frame**, metres.
* Gripper positions are in [0, 1] with **0 = fully open, 1 = fully closed** (the Robotiq
  convention, where POS 0..255 runs from open to closed). Commands and state use the same scale.
* Cameras use the OpenCV optical frame (x right, y down, z forward); depth is float32 metres
  along the optical axis, 0 where there is no reading.
* Time stamps are seconds from the device's own monotonic clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, Self, runtime_checkable

import numpy as np


class SgdappError(Exception):
    """The root of every error sgdapp raises on purpose; commands catch it and print one line.

    It lives here, at the bottom of the dependency graph, because every wing (`recorder`,
    `policy`, `sim`, `app`) may import `drivers.interfaces` (numpy only) without breaking the
    downward import rule; each wing derives its own errors from it.
    """


class RobotError(SgdappError, RuntimeError):
    """A robot refused or failed a command; the arm has been (or must be) stopped."""


class ProtectiveStopError(RobotError):
    """The controller's safety system stopped the arm; `recovery` lists what the operator must do."""

    recovery: tuple[str, ...] = ()


class UnreachableTargetError(RobotError):
    """A Cartesian target has no inverse-kinematics solution within the joint limits."""


@dataclass(frozen=True)
class RobotState:
    """One snapshot of the arm and gripper."""

    t: float
    q: np.ndarray  # (6,) joint positions, rad
    qd: np.ndarray  # (6,) joint velocities, rad/s
    tcp: np.ndarray  # (4, 4) tool centre point pose in the base frame
    gripper: float  # [0, 1], 0 open, 1 closed
    fingertips: np.ndarray  # (2, 3) fingertip positions in the base frame

    @property
    def h(self) -> np.ndarray:
        """The paper's 9-D gripper "pose": TCP position then the two fingertip positions."""
        return gripper_points(self.tcp[:3, 3], self.fingertips)


def gripper_points(tcp_xyz: np.ndarray, fingertips: np.ndarray) -> np.ndarray:
    """Stack the TCP and fingertip positions into the 9-vector `h` (three 3-D points)."""
    return np.concatenate([np.asarray(tcp_xyz, dtype=np.float64).reshape(3),
                           np.asarray(fingertips, dtype=np.float64).reshape(6)])


@dataclass(frozen=True)
class CameraFrame:
    """One RGB-D frame. `labels` is filled only by sources that know the segmentation (the sim)."""

    t: float
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 = no reading
    labels: np.ndarray | None = None  # (H, W) int32, 0 background, 1..N task objects


@dataclass(frozen=True)
class CameraInfo:
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    T_base_camera: np.ndarray  # (4, 4) camera (OpenCV optical frame) pose in the base frame
    name: str = "camera"


@dataclass(frozen=True)
class Action:
    """One policy/teleop step: a relative TCP motion in the base frame and a gripper command."""

    delta_xyz: np.ndarray  # (3,) metres
    gripper: float  # [0, 1], 1 = closed
    delta_yaw: float = 0.0  # rad, about the base z axis
    source: str = "policy"  # teleop | expert | policy

    def as_array(self) -> np.ndarray:
        """[dx, dy, dz, gripper] (the paper's 4-D action); delta_yaw is kept separately."""
        return np.array([*np.asarray(self.delta_xyz, dtype=np.float64), self.gripper])


@dataclass(frozen=True)
class Observation:
    """One step of everything the policy may see."""

    t: float
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_base_camera: np.ndarray
    q: np.ndarray
    tcp: np.ndarray
    gripper: float
    h: np.ndarray
    labels: np.ndarray | None = None
    extras: dict = field(default_factory=dict)


@runtime_checkable
class Robot(Protocol):
    """An arm with a parallel gripper, commanded by streaming servo targets.

    Commands take effect from the next control cycle; `sync()` blocks until that cycle has
    happened and returns the new state. On a real controller that means waiting for the next
    state packet; the stand-in advances its physics instead.
    """

    period: float  # seconds per control cycle (0.002 at 500 Hz)

    def state(self) -> RobotState: ...

    def servo_joints(self, q: np.ndarray) -> None: ...

    def servo_tcp(self, tcp: np.ndarray) -> None: ...

    def set_gripper(self, position: float, speed: float = 1.0, force: float = 1.0) -> None: ...

    def sync(self) -> RobotState: ...

    def stop(self) -> None: ...

    def hold(self) -> None:
        """Stop servoing and hold still without a halt: streaming is about to pause (file I/O,
        waiting for the operator). A no-op where nothing watches the stream (the stand-in)."""
        ...

    def close(self) -> None: ...

    def __enter__(self) -> Self: ...

    def __exit__(self, *exc: object) -> None: ...


@runtime_checkable
class Camera(Protocol):
    """An RGB-D camera with known intrinsics and a known pose in the robot base frame."""

    @property
    def info(self) -> CameraInfo: ...

    def read(self) -> CameraFrame: ...

    def close(self) -> None: ...


@runtime_checkable
class ProtectiveStopRecovery(Protocol):
    """A robot that can clear a protective stop itself and restart its control program."""

    def recover_protective_stop(self, timeout: float = 10.0) -> None: ...


@runtime_checkable
class Env(Protocol):
    """One closed-loop episode at the control rate, the same for every environment: the MuJoCo
    stand-in, MetaWorld and the real rig. `reset` starts an episode (a seed names a scene where
    the env has scenes), `step` executes one action and returns the next observation, and
    `end_episode` is called once when the loop is done with it (after a fault: `fault`)."""

    @property
    def max_steps(self) -> int:
        """The time limit, in control steps."""
        ...

    def reset(self, seed: int) -> Observation: ...

    def step(self, action: Action) -> Observation: ...

    def success(self) -> bool: ...

    def end_episode(self, fault: BaseException | None = None) -> None: ...
