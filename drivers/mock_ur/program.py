"""The mock controller's emulation of our URScript control program (see `urscript.py`).

The mock does not interpret URScript; it recognises our program by its marker, recovers its
numbers with `urscript.parse`, and runs the same state machine in Python once per cycle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from sgdapp.drivers.interfaces import UnreachableTargetError
from sgdapp.drivers.ur5e.urscript import Mode, ProgramConfig, ProgramState


@dataclass
class Command:
    """What the program asks the arm to do this cycle."""

    q: np.ndarray  # joint target for this cycle
    servoing: bool  # True: a client target; False: holding or decelerating
    qd: np.ndarray | None = None  # the stopj trajectory's joint velocity while braking, else None

    @property
    def braking(self) -> bool:
        """The joints follow a stopj trajectory (or rest at its end) rather than a servo target."""
        return self.qd is not None


class Decelerator:
    """stopj(a): slow the joint motion to rest along its current direction.

    The leading joint (the fastest) slows at `decel` and the others in proportion, so every
    joint stops in the same |v|/decel seconds, as stopj's `a` (of the leading axis) does.
    """

    def __init__(self, q: np.ndarray, v: np.ndarray, decel: float) -> None:
        self.q = q.copy()
        self.v = v.copy()
        self.decel = decel

    def step(self, dt: float) -> np.ndarray:
        speed = float(np.max(np.abs(self.v)))
        if speed > 0.0:
            new = max(0.0, speed - self.decel * dt)
            self.v *= new / speed
            self.q = self.q + self.v * dt
        return self.q

    @property
    def done(self) -> bool:
        return not np.any(self.v)


class ProgramEmulator:
    """Runs our control program's semantics against register values."""

    def __init__(self, config: ProgramConfig, q_now: np.ndarray) -> None:
        self.config = config
        self.state = ProgramState.READY
        self.last_seq: int | None = None
        self.stale = 0
        self.echo = 0
        self._q_cmd = np.asarray(q_now, dtype=np.float64).copy()
        self._v_cmd = np.zeros(6)
        self._decel: Decelerator | None = None
        self._braking = False  # the joints follow a stopj trajectory (or rest at its end)
        self._actual: tuple[np.ndarray, np.ndarray] | None = None  # the arm's (q, qd), last seen
        self._last: Command | None = None  # the latest command, until taken
        self.servo_log: list[tuple[int, float]] = []  # (seq, monotonic time) when first servoed
        # What a controller sees of its client: cycles that began servoing, those of them without a
        # fresh target (the client missed the cycle), the longest run of those, and halts by code.
        self.servo_cycles = 0
        self.stale_servo_cycles = 0
        self.missed_servo_cycles = 0  # stale although the client had had half a period since the last state
        self.longest_stale_run = 0
        self.halts: dict[str, int] = {}
        self._fresh_at: float | None = None
        self._late_run = 0  # consecutive cycles this mock started late (it was not scheduled)
        self._since_late = 3  # cycles since its last late one
        self._last_now: float | None = None

    def observe(self, q: np.ndarray, qd: np.ndarray) -> None:
        """The arm's measured joints, each cycle: stopj brakes the arm's motion, not the command's.

        A client that stops writing leaves a stale target, on which the servo has already stopped
        the command; the arm itself may still be moving (a physical servo lags its target).
        """
        self._actual = (np.asarray(q, dtype=np.float64), np.asarray(qd, dtype=np.float64))

    def _brake(self, decel: float) -> None:
        """Start a stopj(decel) from the arm's measured motion (the command's when never measured)."""
        q, v = self._actual if self._actual is not None else (self._q_cmd, self._v_cmd)
        self._q_cmd, self._v_cmd = q.copy(), v.copy()
        self._decel = Decelerator(q, v, decel)
        self._braking = True

    def _halt(self, code: ProgramState) -> None:
        self.halts[code.name] = self.halts.get(code.name, 0) + 1
        self.state = code
        self._brake(self.config.stop_deceleration)

    def stop(self) -> None:
        """The program was stopped (dashboard stop or pause): brake at its stopj deceleration.

        A safety stop's harder braking, already under way, is left alone.
        """
        if not self._braking:
            self._brake(self.config.stop_deceleration)

    def hold(self, now: float) -> Command:
        """A cycle while the program is stopped: finish any braking, then stay."""
        dt = self.config.dt if self._last_now is None else min(max(now - self._last_now, self.config.dt),
                                                                 10 * self.config.dt)
        self._last_now = now
        return self._hold(dt)

    def _hold(self, dt: float) -> Command:
        if self._decel is not None:
            q = self._decel.step(dt)
            self._v_cmd = self._decel.v.copy()
            self._q_cmd = q.copy()
            if self._decel.done:
                self._decel = None
        else:
            self._v_cmd[:] = 0.0
        qd = self._v_cmd.copy() if self._braking else None
        return self._emit(Command(self._q_cmd.copy(), servoing=False, qd=qd))

    def _emit(self, cmd: Command) -> Command:
        self._last = cmd
        return cmd

    def take_command(self) -> Command | None:
        """The command this cycle produced, once: the controller reads its braking velocity.

        None when the cycle produced none (the brakes held, the program was not asked).
        """
        cmd, self._last = self._last, None
        return cmd

    def step(self, seq: int, mode: int, target: np.ndarray,
             ik: Callable[[np.ndarray, np.ndarray], np.ndarray], now: float, window: float | None = None) -> Command:
        """One controller cycle. `ik(pose6, q_near)` plays get_inverse_kin. `window`: how long the
        client has had since the last state package went out (a late mock shortens it: a stale
        target counts as the client's miss only when the window was at least half a period; a
        cycle's own work takes the rest)."""
        cfg = self.config
        # A real controller's cycles are hard real time; the mock's thread is not. Use elapsed
        # wall time for the watchdog and the braking so that a starved mock still stops on time.
        raw = cfg.dt if self._last_now is None else now - self._last_now
        dt = min(max(raw, cfg.dt), 10 * cfg.dt)
        self._last_now = now
        if raw > 2.5 * cfg.dt:
            self._late_run, self._since_late = self._late_run + 1, 0
        else:
            self._late_run, self._since_late = 0, self._since_late + 1
        if self.last_seq is None:
            self.last_seq = seq
            self._fresh_at = now
        if seq != self.last_seq:
            self.stale = 0
            self.last_seq = seq
            self._fresh_at = now
            fresh = True
        else:
            self.stale += 1
            fresh = False
        self.echo = seq
        if self.state == ProgramState.SERVOING:
            self.servo_cycles += 1
            if not fresh:
                self.stale_servo_cycles += 1
                self.longest_stale_run = max(self.longest_stale_run, self.stale)
                if window is not None and window >= 0.5 * cfg.dt:
                    self.missed_servo_cycles += 1
        if self.state.halted:
            if mode == Mode.IDLE and self.stale == 0:
                self.state = ProgramState.READY
            return self._hold(dt)
        if mode == Mode.STOP:
            self._halt(ProgramState.HALT_STOP)
            return self._hold(dt)
        if mode == Mode.IDLE:
            if self.state == ProgramState.SERVOING:
                self._brake(cfg.stop_deceleration)
            self.state = ProgramState.READY
            return self._hold(dt)
        # On a cycle of its own that started late and the two after it, the mock gives its RTDE
        # threads time to read what the client wrote meanwhile: a starved mock must not halt a healthy
        # client whose packages wait unread in the socket (a controller's cycle is never late). A dead
        # client is halted at most three cycles later than on time, even if every cycle is late.
        deferred = self._since_late <= 2 and self._late_run <= 3
        if now - (self._fresh_at or now) > cfg.watchdog and not deferred:
            self._halt(ProgramState.HALT_WATCHDOG)
            return self._hold(dt)
        if mode not in (Mode.SERVO_JOINTS, Mode.SERVO_TCP):
            return self._hold(dt)
        q = np.asarray(target, dtype=np.float64)
        if mode == Mode.SERVO_TCP:
            try:
                q = ik(q, self._q_cmd)
            except UnreachableTargetError:
                self._halt(ProgramState.HALT_IK)
                return self._hold(dt)
        lo, hi = np.asarray(cfg.q_min), np.asarray(cfg.q_max)
        if not np.all(np.isfinite(q)) or np.any(q < lo) or np.any(q > hi):
            self._halt(ProgramState.HALT_LIMIT)
            return self._hold(dt)
        self._decel = None
        self._braking = False
        self._v_cmd = (q - self._q_cmd) / dt
        self._q_cmd = q.copy()
        self.state = ProgramState.SERVOING
        if fresh:
            self.servo_log.append((seq, now))
            del self.servo_log[:-5000]
        return self._emit(Command(q.copy(), servoing=True))

    def protective_stop(self, decel: float) -> None:
        """Safety system stop: decelerate hard; the program is then stopped by the controller."""
        self._brake(decel)
