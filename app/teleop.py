"""Teleoperation sources: the keyboard (through the TUI) and a 3Dconnexion SpaceMouse.

Both feed one `TeleopOperator`, which the recorder's loop asks for an `Action` once per 10 Hz
step. Terminals report key presses but not releases, so a key is a jog *increment*: each press
queues a fixed Cartesian step (scaled by the speed setting); the queue drains at most
`max_delta` per control step, so a burst of auto-repeated presses cannot command a jump. A
SpaceMouse reports deflections continuously; they become velocities, integrated over the step.
Everything is thread-safe: keys arrive on the UI thread, `act` runs on the control thread.
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from sgdapp.drivers.interfaces import Action, Observation

SPEEDS = (0.25, 0.5, 1.0, 2.0)  # speed scaling steps offered by the UI

# Keyboard jogging: key -> (axis, sign); axes 0..2 = base x, y, z, 3 = yaw.
JOG_KEYS: dict[str, tuple[int, int]] = {
    "up": (0, +1), "down": (0, -1),
    "left": (1, +1), "right": (1, -1),
    "w": (2, +1), "s": (2, -1),
    "q": (3, +1), "e": (3, -1),
}


@dataclass(frozen=True)
class TeleopConfig:
    jog_step: float = 0.01  # m per key press at speed 1.0
    jog_yaw: float = math.radians(5.0)  # rad per key press at speed 1.0
    max_delta: float = 0.05  # m per control step (the stand-in's and streamer's clip)
    max_delta_yaw: float = 0.3  # rad per control step
    spacemouse_speed: float = 0.15  # m/s at full deflection, speed 1.0
    spacemouse_yaw_speed: float = 1.0  # rad/s at full deflection
    deadband: float = 0.08  # SpaceMouse deflection below this is noise


class TeleopOperator:
    """Collects jog requests and a gripper state; `act(obs)` returns the next step's Action."""

    def __init__(self, config: TeleopConfig = TeleopConfig(), control_hz: float = 10.0) -> None:
        self.config = config
        self.dt = 1.0 / control_hz
        self._lock = threading.Lock()
        self._pending = np.zeros(4)
        self._gripper = 0.0
        self._speed_index = SPEEDS.index(1.0)
        self.sources: list[SpaceMouseTeleop] = []

    # -- UI side ----------------------------------------------------------------------------
    @property
    def speed(self) -> float:
        return SPEEDS[self._speed_index]

    def faster(self) -> float:
        self._speed_index = min(len(SPEEDS) - 1, self._speed_index + 1)
        return self.speed

    def slower(self) -> float:
        self._speed_index = max(0, self._speed_index - 1)
        return self.speed

    @property
    def gripper(self) -> float:
        return self._gripper

    def toggle_gripper(self) -> float:
        with self._lock:
            self._gripper = 0.0 if self._gripper >= 0.5 else 1.0
            return self._gripper

    def set_gripper(self, value: float) -> None:
        with self._lock:
            self._gripper = float(np.clip(value, 0.0, 1.0))

    def jog_key(self, key: str) -> bool:
        """Queue the jog increment of a key; False if the key is not a jog key."""
        if key not in JOG_KEYS:
            return False
        axis, sign = JOG_KEYS[key]
        step = self.config.jog_yaw if axis == 3 else self.config.jog_step
        self.jog(axis, sign * step * self.speed)
        return True

    def jog(self, axis: int, amount: float) -> None:
        with self._lock:
            self._pending[axis] += amount

    def clear(self) -> None:
        """Forget queued motion (after a halt nothing queued may move the arm)."""
        with self._lock:
            self._pending[:] = 0.0

    @property
    def pending(self) -> np.ndarray:
        with self._lock:
            return self._pending.copy()

    # -- control side -----------------------------------------------------------------------
    def reset(self) -> None:
        self.clear()

    def act(self, obs: Observation | None = None) -> Action:
        for src in self.sources:
            src.poll(self)
        c = self.config
        with self._lock:
            want = self._pending.copy()
            d = want[:3]
            n = float(np.linalg.norm(d))
            take = d * (c.max_delta / n) if n > c.max_delta else d
            yaw = float(np.clip(want[3], -c.max_delta_yaw, c.max_delta_yaw))
            self._pending[:3] -= take
            self._pending[3] -= yaw
            grip = self._gripper
        return Action(delta_xyz=take.copy(), gripper=grip, delta_yaw=yaw, source="teleop")


class SpaceMouseState(Protocol):
    """What a SpaceMouse read returns (pyspacemouse's namedtuple fits): deflections in [-1, 1]."""

    x: float
    y: float
    z: float
    yaw: float
    buttons: list[int]


class SpaceMouseSource(Protocol):
    def read(self) -> SpaceMouseState | None: ...

    def close(self) -> None: ...


class SpaceMouseTeleop:
    """Turns SpaceMouse deflections into jog velocities; button 0 toggles the gripper.

    `poll` is called by the operator each control step: it integrates the current deflection
    over one step and toggles the gripper on a button's rising edge only.
    """

    def __init__(self, source: SpaceMouseSource, config: TeleopConfig = TeleopConfig(), dt: float = 0.1) -> None:
        self.source = source
        self.config = config
        self.dt = dt
        self._buttons: list[int] = []

    def poll(self, op: TeleopOperator) -> None:
        st = self.source.read()
        if st is None:
            return
        c = self.config
        axes = np.array([st.x, st.y, st.z, st.yaw], dtype=float)
        axes = np.where(np.abs(axes) < c.deadband, 0.0, np.clip(axes, -1.0, 1.0))
        if not np.all(np.isfinite(axes)):
            return
        scale = np.array([c.spacemouse_speed] * 3 + [c.spacemouse_yaw_speed]) * op.speed * self.dt
        for axis, v in enumerate(axes * scale):
            if v:
                op.jog(axis, float(v))
        buttons = list(st.buttons or [])
        if buttons and buttons[0] and not (self._buttons and self._buttons[0]):
            op.toggle_gripper()
        self._buttons = buttons

    def close(self) -> None:
        self.source.close()


class PySpaceMouseSource:
    """The real device through the optional `pyspacemouse` package (`pip install sgdapp[spacemouse]`)."""

    def __init__(self, opener: Callable[[], object] | None = None) -> None:
        try:
            import pyspacemouse
        except ImportError as exc:
            raise RuntimeError("no SpaceMouse support: install the optional extra, pip install 'sgdapp[spacemouse]'") \
                from exc
        self._lib = pyspacemouse
        ok = (opener or pyspacemouse.open)()
        if not ok:
            raise RuntimeError("no SpaceMouse found (is it plugged in, and is the hidraw device readable?)")

    def read(self) -> SpaceMouseState | None:
        return self._lib.read()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._lib.close()


def spacemouse_available() -> bool:
    try:
        import pyspacemouse  # noqa: F401
    except ImportError:
        return False
    return True
