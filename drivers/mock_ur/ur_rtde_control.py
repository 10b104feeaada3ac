"""The mock's emulation of ur_rtde's control script (what `rtde_control.RTDEControlInterface` uploads).

The mock does not interpret URScript. It recognises the script ur_rtde sends by its banner and
plays its register protocol, as observed on the wire, once per control cycle:

- The client writes a command number to `input_int_register_<off>` and its arguments to the
  input registers after it (floats from `input_double_register_<off>`, integers from
  `input_int_register_<off + 1>`); `off` is 0, or 24 with ur_rtde's upper-range registers.
- The script answers in `output_int_register_<off>`: 1 ready for a command, 2 done with it. A
  blocking command (a synchronous movej or stopj) reports done only when the motion has ended;
  the client then writes command 0 and the script goes back to ready.
- Streaming commands (servoJ, speedJ, ...) are taken every cycle and answered ready at once.
- `output_int_register_<off + 2>` carries the progress of asynchronous moves: bits 24-30 an
  operation id, bits 16-23 a write counter, bit 15 running, bits 0-14 progress.
- Command 35 arms RTDE's watchdog on the command register: when the client stops writing it
  for longer than a period of the given minimum frequency, the program stops. Command 255 ends
  the script.

Motion follows URScript's semantics closely enough for clients to be tested against: movej is a
trapezoid in joint space (the leading joint at v and a), movel a trapezoid along the Cartesian
line (orientation interpolated), servoj follows its target, speedj ramps to its velocities at a,
and stopj brakes at its deceleration. Commands outside that set end the program with a log line
rather than answer with made-up values.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from sgdapp.drivers.interfaces import UnreachableTargetError
from sgdapp.drivers.mock_ur.program import Decelerator
from sgdapp.drivers.transforms import matrix_to_rotvec, pose_to_matrix, rotvec_to_matrix

log = logging.getLogger(__name__)

BANNER = "RTDE Control Script"
PROGRAM_NAME = "rtde_control"
READY, DONE = 1, 2
PROGRAM_STOP_DECELERATION = 4.0  # rad/s^2 when the program stops under a moving arm

IK = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (4x4 TCP target, seed q) -> q


class Cmd(IntEnum):
    NONE = 0
    MOVEJ = 1
    MOVEJ_IK = 2
    MOVEL = 3
    SPEEDJ = 9
    SERVOJ = 11
    SPEED_STOP = 15
    SERVO_STOP = 16
    SET_PAYLOAD = 17
    SET_TCP = 29
    STOPJ = 34
    WATCHDOG = 35
    STOP_SCRIPT = 255


# Commands the script processes every cycle and answers "ready" at once (its main loop's list).
REALTIME = frozenset({6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
# Accepted and answered, with nothing to emulate on a mock arm.
NO_OPS = frozenset({Cmd.SET_PAYLOAD, Cmd.SET_TCP, 8, 20, 21})


def recognise(text: str) -> int | None:
    """The register offset of ur_rtde's control script, or None for any other program."""
    if not text.lstrip().startswith("def rtde_control():") or BANNER not in text:
        return None
    m = re.search(r"reg_offset_int\s*=\s*(?:#[^\n]*\n)?\s*(\d+)", text)
    return int(m.group(1)) if m else 0


def trapezoid(distance: float, v: float, a: float, t: float) -> tuple[float, bool]:
    """Distance covered at time t by a rest-to-rest move limited to speed v and acceleration a."""
    if distance <= 0.0:
        return 0.0, True
    v, a = max(v, 1e-6), max(a, 1e-6)
    ta = v / a
    if a * ta * ta > distance:  # never reaches v: a triangle
        ta = math.sqrt(distance / a)
        v = a * ta
    da = 0.5 * a * ta * ta
    tc = (distance - 2.0 * da) / v
    total = 2.0 * ta + tc
    if t >= total:
        return distance, True
    if t < ta:
        return 0.5 * a * t * t, False
    if t < ta + tc:
        return da + v * (t - ta), False
    left = total - t
    return distance - 0.5 * a * left * left, False


@dataclass
class JointMove:
    """movej: a straight line in joint space, timed by its leading joint."""

    q0: np.ndarray
    q1: np.ndarray
    v: float
    a: float
    t: float = 0.0

    def step(self, dt: float) -> tuple[np.ndarray, bool]:
        self.t += dt
        span = self.q1 - self.q0
        distance = float(np.max(np.abs(span)))
        s, done = trapezoid(distance, self.v, self.a, self.t)
        return (self.q1.copy() if done else self.q0 + span * (s / distance)), done


@dataclass
class LinearMove:
    """movel: the TCP on a straight line (orientation interpolated), joints from IK each cycle."""

    T0: np.ndarray
    T1: np.ndarray
    v: float
    a: float
    ik: IK
    t: float = 0.0

    def step(self, dt: float, q_seed: np.ndarray) -> tuple[np.ndarray, bool]:
        self.t += dt
        R0, R1 = self.T0[:3, :3], self.T1[:3, :3]
        turn = matrix_to_rotvec(R0.T @ R1)
        shift = self.T1[:3, 3] - self.T0[:3, 3]
        distance = float(np.linalg.norm(shift)) or float(np.linalg.norm(turn))
        s, done = trapezoid(distance, self.v, self.a, self.t)
        f = 1.0 if done or distance == 0.0 else s / distance
        T = np.eye(4)
        T[:3, :3] = R0 @ rotvec_to_matrix(turn * f)
        T[:3, 3] = self.T0[:3, 3] + shift * f
        return self.ik(T, q_seed), done or distance == 0.0


def async_progress(op_id: int, count: int, progress: int | None) -> int:
    """The async progress register: None means no asynchronous operation is running."""
    value = (op_id & 0x7F) << 24 | (count & 0x7F) << 16
    if progress is not None:
        value |= 0x8000 | min(max(progress, 0), 0x7FFF)
    return value


class UrRtdeControl:
    """Plays ur_rtde's control script against register values, one call to `step` per cycle."""

    def __init__(self, offset: int, q_now: np.ndarray, ik: IK, dt: float = 0.002, now: float = 0.0) -> None:
        self.offset = offset
        self.started_at = now
        self.ik = ik
        self.dt = dt
        self.finished = False  # the script ended (stopScript, the watchdog, an error)
        self.why = ""
        self._q = np.asarray(q_now, dtype=np.float64).copy()
        self._v = np.zeros(6)
        self._executing = False
        self._blocking = False  # a synchronous command's motion is under way
        self._motion: JointMove | LinearMove | Decelerator | None = None
        self._servo_target: np.ndarray | None = None
        self._speed: tuple[np.ndarray, float] | None = None  # (joint velocities, acceleration)
        self._watchdog: float | None = None  # s without a command-register write before stopping
        self._last_now: float | None = None
        self._op_id = 0
        self._count = 0
        self.state = READY
        self.progress = 0
        self._signal_async(None)

    # -- registers -----------------------------------------------------------------------------

    @property
    def outputs(self) -> dict[str, int]:
        """The output registers the script writes, by field name."""
        return {f"output_int_register_{self.offset}": self.state,
                f"output_int_register_{self.offset + 2}": self.progress}

    @property
    def command_field(self) -> str:
        return f"input_int_register_{self.offset}"

    def _float(self, regs: Mapping[str, object], i: int) -> float:
        return float(regs[f"input_double_register_{self.offset + i}"])  # type: ignore[arg-type]

    def _int(self, regs: Mapping[str, object], i: int) -> int:
        return int(regs[f"input_int_register_{self.offset + i}"])  # type: ignore[call-overload]

    def _vector(self, regs: Mapping[str, object], first: int = 0) -> np.ndarray:
        return np.array([self._float(regs, first + i) for i in range(6)])

    def _signal_async(self, progress: int | None) -> None:
        """write_async_progress_register: a new operation id on start, a counter on each write."""
        self._count = (self._count + 1) % 128
        if progress == 0:
            self._op_id = (self._op_id + 1) % 128
        self.progress = async_progress(self._op_id, self._count, progress)

    # -- the cycle -----------------------------------------------------------------------------

    def step(self, regs: Mapping[str, object], now: float, command_written_at: float, tcp: np.ndarray) -> np.ndarray:
        """One controller cycle; returns the joint target. `tcp` is the arm's pose now (4x4)."""
        dt = self.dt if self._last_now is None else min(max(now - self._last_now, self.dt), 10 * self.dt)
        self._last_now = now
        if self.finished:
            return self._advance(dt)
        if self._watchdog is not None and now - command_written_at > self._watchdog:
            self.stop("RTDE watchdog: the command register was not written in time")
            return self._advance(dt)
        if self._blocking:
            q = self._advance(dt)
            if self._motion is None:
                self._blocking = False
                self._executing = True
                self.state = DONE
            return q
        cmd = self._int(regs, 0)
        if cmd in REALTIME:
            self._process(cmd, regs, tcp)
            if not self.finished:
                self.state = READY
        elif cmd == Cmd.NONE:
            self._executing = False
            self.state = READY
        elif not self._executing:
            self._process(cmd, regs, tcp)
            self._executing = True
            if not (self._blocking or self.finished):
                self.state = DONE
        return self._advance(dt)

    def stop(self, why: str, decel: float = PROGRAM_STOP_DECELERATION) -> None:
        """The program ends; a moving arm brakes at `decel` (a safety stop passes its own)."""
        if not self.finished:
            log.info("mock: ur_rtde control script stopped (%s)", why)
        self.finished = True
        self.why = self.why or why
        self._servo_target = None
        self._speed = None
        self._blocking = False
        self._motion = Decelerator(self._q, self._v, decel)

    def _advance(self, dt: float) -> np.ndarray:
        """Move the commanded joints one cycle along whatever is active."""
        q_prev = self._q.copy()
        motion = self._motion
        if isinstance(motion, JointMove):
            self._q, done = motion.step(dt)
        elif isinstance(motion, LinearMove):
            try:
                self._q, done = motion.step(dt, self._q)
            except UnreachableTargetError:
                self.stop("movel: no inverse kinematics solution on the way")
                return self._q.copy()
        elif isinstance(motion, Decelerator):
            self._q = motion.step(dt)
            done = motion.done
        elif self._servo_target is not None:
            self._q, done = self._servo_target.copy(), False
        elif self._speed is not None:
            qd, a = self._speed
            change = qd - self._v
            peak = float(np.max(np.abs(change)))
            if peak > a * dt:
                change *= a * dt / peak
            self._v = self._v + change
            self._q = self._q + self._v * dt
            return self._q.copy()
        else:
            done = True
        if motion is not None and done:
            self._motion = None
            if not self._blocking:
                self._signal_async(None)
        self._v = (self._q - q_prev) / dt
        return self._q.copy()

    # -- commands ------------------------------------------------------------------------------

    def _process(self, cmd: int, regs: Mapping[str, object], tcp: np.ndarray) -> None:
        if cmd == Cmd.SERVOJ:
            self._motion, self._speed = None, None
            self._servo_target = self._vector(regs)
        elif cmd == Cmd.SPEEDJ:
            self._motion, self._servo_target = None, None
            self._speed = (self._vector(regs), self._float(regs, 6))
        elif cmd in (Cmd.MOVEJ, Cmd.MOVEJ_IK, Cmd.MOVEL):
            self._move(cmd, regs, tcp)
        elif cmd in (Cmd.STOPJ, Cmd.SPEED_STOP, Cmd.SERVO_STOP):
            self._brake(self._float(regs, 0), asynchronous=cmd == Cmd.STOPJ and self._int(regs, 1) == 1)
        elif cmd == Cmd.WATCHDOG:
            frequency = self._float(regs, 0)
            self._watchdog = 1.0 / frequency if frequency > 0 else None
        elif cmd == Cmd.STOP_SCRIPT:
            self.stop("stopScript")
        elif cmd not in NO_OPS:
            log.warning("mock: ur_rtde command %d is not emulated; the control script stops", cmd)
            self.stop(f"command {cmd} is not emulated by the mock")

    def _move(self, cmd: int, regs: Mapping[str, object], tcp: np.ndarray) -> None:
        target = self._vector(regs)
        v, a = self._float(regs, 6), self._float(regs, 7)
        asynchronous = self._int(regs, 1) == 1
        self._servo_target, self._speed = None, None
        try:
            if cmd == Cmd.MOVEL:
                self._motion = LinearMove(tcp.copy(), pose_to_matrix(target), v, a, self.ik)
            else:
                q1 = self.ik(pose_to_matrix(target), self._q) if cmd == Cmd.MOVEJ_IK else target
                self._motion = JointMove(self._q.copy(), np.asarray(q1, dtype=np.float64), v, a)
        except UnreachableTargetError:
            self.stop("movej: no inverse kinematics solution for the target")
            return
        self._blocking = not asynchronous
        if asynchronous:
            self._signal_async(0)

    def _brake(self, decel: float, asynchronous: bool) -> None:
        self._servo_target, self._speed = None, None
        self._motion = Decelerator(self._q, self._v, max(decel, 0.1))
        self._blocking = not asynchronous
        if asynchronous:
            self._signal_async(0)

    def protective_stop(self, decel: float) -> None:
        self.stop("protective stop", decel)
