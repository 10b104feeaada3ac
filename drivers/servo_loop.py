"""`ServoLoop`: the control-rate stream of a real arm, in a thread of its own for a whole episode.

A UR controller halts the arm when no fresh servo target arrives within its watchdog time
(100 ms). Between two 10 Hz policy steps the loop has other work (the camera frame, the mask
tracker, the episode log, inference), and on a 2-core machine those add up to more than that.
So on a real arm the stream must never wait for the loop: this thread steps the Ruckig
streamer and servos every control cycle from the first target to the end of the episode, and
the 10 Hz loop only sets targets and waits for cycles to pass.

The stand-in does not use it: its time only advances when it is stepped, so it is stepped
synchronously (`drivers.motion.stream_chunk`) and stays deterministic. Both paths turn an
action into a target the same way (`drivers.motion.step_goal`).

A thread still shares the interpreter lock with the loop's work; the UR5e's default is a
process of its own (`drivers.ur5e.servo_process`), whose `servo_stream` has this same interface
(`ServoStream`). `open_servo_stream` picks whichever the robot offers.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Protocol, Self, runtime_checkable

import numpy as np
from sgdapp.drivers.interfaces import Action, Robot, RobotError, RobotState
from sgdapp.drivers.loop_stats import LoopStats
from sgdapp.drivers.motion import MotionStreamer, step_goal


class ServoLoopError(RobotError):
    """The servo thread did not keep up (no cycle within the wait's timeout); the arm was stopped."""


class ServoStream(Protocol):
    """What the 10 Hz loop drives for a whole episode: set targets, let control cycles pass.

    A fault in the stream stops the arm and is raised by the next `execute`/`wait_cycles` and by
    `__exit__`."""

    @property
    def cycles(self) -> int: ...

    def state(self) -> RobotState: ...

    def set_target(self, xyz: np.ndarray, yaw: float | None = None) -> None: ...

    def wait_cycles(self, n: int) -> RobotState: ...

    def execute(self, action: Action, step_duration: float) -> RobotState: ...

    def close(self) -> None: ...

    def __enter__(self) -> Self: ...

    def __exit__(self, *exc: object) -> None: ...


@runtime_checkable
class StreamingRobot(Protocol):
    """A robot that runs the stream itself (the UR5e's servo process): the loop gets a
    `ServoStream` from it instead of servoing it from a thread. `gate` is the stop key's check
    (it stops the arm and raises); `via` the robot facade gripper commands go through."""

    def servo_stream(self, streamer: MotionStreamer, gate: Callable[[], None] | None = None,
                     via: Robot | None = None) -> ServoStream: ...


def open_servo_stream(robot: Robot, streamer: MotionStreamer, inner: Robot | None = None,
                      gate: Callable[[], None] | None = None, stats: LoopStats | None = None) -> ServoStream:
    """The stream for `robot` (a facade such as the app's halt gate), entered: the servo process's
    when the robot underneath (`inner`) runs one (it keeps its own stats), else a `ServoLoop`
    thread on `robot`, measuring into `stats` if given."""
    base = inner if inner is not None else robot
    if isinstance(base, StreamingRobot):
        return base.servo_stream(streamer, gate=gate, via=robot).__enter__()
    return ServoLoop(robot, streamer, stats=stats).__enter__()


class ServoLoop:
    """Servo `streamer`'s trajectory to `robot` every cycle, from a thread, while the block runs.

    Only this thread calls `servo_tcp` and `sync` inside the block; other threads may call
    `execute`, `set_target`, `wait_cycles` and read `state`. A fault in the thread (a refused
    target, a protective stop, a lost stream, a halt) stops the arm, ends the thread and is
    raised, as the same exception object, by the next `execute`/`wait_cycles` and by `__exit__`.
    """

    def __init__(self, robot: Robot, streamer: MotionStreamer, cycle_timeout: float = 1.0,
                 stats: LoopStats | None = None) -> None:
        self.robot, self.streamer = robot, streamer
        self.cycle_timeout = cycle_timeout
        self.stats = stats  # timing, for benchmarks (the same measures as the servo process's)
        self._pending: list[float] = []  # send times of targets not yet served
        self._lock = threading.Lock()  # guards the streamer
        self._cond = threading.Condition()
        self._cycles = 0
        self._state: RobotState | None = None
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._switch = sys.getswitchinterval()  # restored on exit
        self._thread = threading.Thread(target=self._run, name="servo-loop", daemon=True)

    # -- the thread ------------------------------------------------------------------------------
    def _run(self) -> None:
        # Best effort: a higher scheduling priority for this one thread where the OS allows it (root or
        # CAP_SYS_NICE), so the loop's other work (inference, rendering, OpenCV's worker threads) cannot
        # starve the stream. Without the privilege nothing changes.
        with contextlib.suppress(OSError, AttributeError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), -10)
        try:
            last_write: float | None = None
            last_t: float | None = None
            period = self.streamer.config.period
            while not self._stop.is_set():
                with self._lock:
                    target = self.streamer.step()
                    pending, self._pending = self._pending, []
                self.robot.servo_tcp(target)
                if self.stats is not None:
                    last_write = self._measure(self.stats, last_write, pending)
                state = self.robot.sync()
                if self.stats is not None:
                    self.stats.cycles += 1
                    if last_t is not None:
                        self.stats.missed += max(0, round((state.t - last_t) / period) - 1)
                    last_t = state.t
                with self._cond:
                    self._cycles += 1
                    self._state = state
                    self._cond.notify_all()
        except BaseException as exc:  # raised in the caller's thread by wait_cycles / __exit__
            try:
                self.robot.stop()
            finally:
                with self._cond:
                    self._error = exc
                    self._cond.notify_all()

    @staticmethod
    def _measure(stats: LoopStats, last_write: float | None, pending: list[float]) -> float:
        now = time.monotonic()
        if last_write is not None:
            stats.period.add(now - last_write)
            stats.period_error.add(abs(now - last_write - stats.nominal))
        for sent in pending:
            stats.target_latency.add(now - sent)
        return now

    def __enter__(self) -> ServoLoop:
        # The GIL is handed between threads every `switchinterval` (5 ms by default) when the other
        # thread runs Python; a millisecond keeps the 2 ms cycle's wait for it short.
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch, 0.001))
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
        sys.setswitchinterval(self._switch)
        if exc[0] is None:
            self._raise_fault()

    def close(self) -> None:
        """End the thread (the arm holds the last target; the caller stops or holds it next)."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=max(1.0, 2 * self.cycle_timeout))

    # -- what the 10 Hz loop calls -----------------------------------------------------------------
    @property
    def cycles(self) -> int:
        with self._cond:
            return self._cycles

    def state(self) -> RobotState:
        """The state from the latest cycle (the robot's own before the first)."""
        with self._cond:
            s = self._state
        return s if s is not None else self.robot.state()

    def set_target(self, xyz: np.ndarray, yaw: float | None = None) -> None:
        with self._lock:
            self.streamer.set_target(xyz, yaw)
            self._pending.append(time.monotonic())

    def wait_cycles(self, n: int) -> RobotState:
        """Block until `n` more control cycles have run; raise the thread's fault if it failed."""
        with self._cond:
            goal = self._cycles + n
            while self._cycles < goal and self._error is None:
                if not self._thread.is_alive() and self._error is None:
                    raise ServoLoopError("the servo thread is not running")
                if not self._cond.wait(timeout=self.cycle_timeout) and self._error is None:
                    self._stop.set()
                    self.robot.stop()
                    raise ServoLoopError(f"no control cycle within {self.cycle_timeout:.1f} s; arm stopped")
        self._raise_fault()
        return self.state()

    def execute(self, action: Action, step_duration: float) -> RobotState:
        """One 10 Hz step: the delta applied to the measured TCP becomes the stream's target, the
        gripper command is sent, then `step_duration` of control cycles pass."""
        state = self.state()
        with self._lock:
            goal = step_goal(state, action, self.streamer)
            self.streamer.set_target(goal[:3], goal[3])
            self._pending.append(time.monotonic())
        self.robot.set_gripper(float(np.clip(action.gripper, 0.0, 1.0)))
        return self.wait_cycles(max(1, round(step_duration / self.streamer.config.period)))

    def _raise_fault(self) -> None:
        with self._cond:
            err = self._error
        if err is not None:
            raise err
