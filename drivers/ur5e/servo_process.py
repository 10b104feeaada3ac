"""`ProcessRobot`: the UR5e's `Robot` interface, with the driver and its stream in a process of its own.

The app keeps calling the same interface (`state`, `servo_*`, `sync`, `stop`, `hold`, a servo
stream for the 10 Hz loop, a joint move home); behind it, `servo_child` runs the RTDE connection
and the 500 Hz Ruckig stream in a spawned process. Commands go down a pipe, timestamped; state
comes back through a shared-memory ring (`state_ring`) that any thread reads without waiting.
The gripper and a dashboard connection for status stay here: neither is on the control cycle.

Errors raised in the servo process are raised here as the same classes (`servo_ipc`). If the
servo process dies, the controller's watchdog halts the arm and the next call here raises
`ServoProcessError`; if this process dies, the servo process notices within a cycle and stops
the arm itself.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np
from sgdapp.drivers.interfaces import Action, Robot, RobotError, RobotState
from sgdapp.drivers.loop_stats import LoopStats
from sgdapp.drivers.motion import JointLimits, MotionStreamer, step_goal
from sgdapp.drivers.robotiq import GripperFaultError, GripperPoller, RobotiqConfig, RobotiqGripper
from sgdapp.drivers.servo_loop import ServoLoopError
from sgdapp.drivers.ur5e import servo_child, state_ring
from sgdapp.drivers.ur5e import servo_ipc as ipc
from sgdapp.drivers.ur5e.dashboard import DashboardClient, DashboardConfig
from sgdapp.drivers.ur5e.robot import command_gripper, reset_gripper, robot_state
from sgdapp.drivers.ur5e.rtde_client import RTDEConnectionError
from sgdapp.drivers.ur5e.state_ring import RingRecord, StateRing
from sgdapp.drivers.ur5e.urscript import ProgramState

log = logging.getLogger(__name__)

ServoProcessConfig = ipc.ServoProcessConfig
_JOINT_LIMITS = JointLimits()
ServoProcessError = ipc.ServoProcessError


class ProcessRobot:
    """Implements `drivers.interfaces.Robot` (and protective-stop recovery) on a UR5e through the
    servo process. `servo_joints`/`servo_tcp` are forwarded as they come and their refusals are
    raised by the next `sync`; the 10 Hz loop should use `servo_stream`, which the servo process
    steps every cycle by itself."""

    def __init__(self, config: ServoProcessConfig | None = None, connect: bool = True) -> None:
        self.config = config or ServoProcessConfig()
        cfg = self.config.robot
        self.period = 1.0 / cfg.program.frequency
        self.priority = ""  # what the servo process got from the scheduler
        self.pid = 0  # the servo process's
        self.gripper = (RobotiqGripper(RobotiqConfig(cfg.host, cfg.gripper_port, cfg.connect_timeout))
                        if cfg.use_gripper else None)
        self._poller = GripperPoller(self.gripper, self._on_gripper_fault) if self.gripper is not None else None
        self.dashboard = (DashboardClient(DashboardConfig(cfg.host, cfg.dashboard_port, cfg.connect_timeout))
                          if cfg.use_dashboard else None)
        self._proc: Any = None
        self._conn: Any = None
        self.ring: StateRing | None = None
        self._send_lock = threading.Lock()
        self._calls: dict[int, list[Any]] = {}
        self._ids = itertools.count(1)
        self._fault: RobotError | None = None
        self._faults_received = 0
        self._fault_cond = threading.Condition()
        self._dead = False
        self._closing = False
        self._reader: threading.Thread | None = None
        self.stats_at_close: LoopStats | None = None
        if connect:
            self.connect()

    # -- the process ---------------------------------------------------------------------------
    def connect(self) -> None:
        """Start the servo process and wait until it has connected and started the control program."""
        ctx = mp.get_context("spawn")  # never fork: the app may hold torch's threads and the GL context
        buffer = state_ring.allocate(ctx)
        self.ring = StateRing(buffer)
        conn, child_conn = ctx.Pipe(duplex=True)
        child_cfg = replace(self.config, robot=replace(self.config.robot, use_gripper=False,
                                                       rtde_reader_thread=False))
        proc = ctx.Process(target=servo_child.main, args=(child_cfg, child_conn, buffer, os.getpid()),
                           name="sgdapp-servo", daemon=True)
        proc.start()
        child_conn.close()
        self._proc, self._conn = proc, conn
        try:
            info = self._await_ready()
            self.period = float(info["period"])
            self.priority = str(info["priority"])
            self.pid = int(info["pid"])
            self._reader = threading.Thread(target=self._read, name="servo-process-reader", daemon=True)
            self._reader.start()
            if self.dashboard is not None:
                self.dashboard.connect()
            if self._poller is not None:
                self._poller.start()
        except BaseException:
            self.close()
            raise
        log.info("servo process %d streaming at %.0f Hz (%s)", self.pid, 1.0 / self.period, self.priority)

    def _await_ready(self) -> dict[str, Any]:
        deadline = time.monotonic() + self.config.ready_timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ServoProcessError(f"the servo process did not connect within {self.config.ready_timeout:.0f} s")
            try:
                if not self._conn.poll(min(remaining, 0.1)):
                    if not self._proc.is_alive():
                        raise ServoProcessError(f"the servo process exited while connecting (exit code "
                                                f"{self._proc.exitcode})")
                    continue
                msg = self._conn.recv()
            except (EOFError, OSError) as exc:
                self._proc.join(2.0)
                raise ServoProcessError(f"the servo process exited while connecting (exit code "
                                        f"{self._proc.exitcode})") from exc
            if msg[0] == ipc.READY:
                return dict(msg[1])
            if msg[0] == ipc.FAILED:
                self._proc.join(5.0)
                raise ipc.rebuild_error(msg[1])
            if msg[0] == ipc.LOG:
                self._log(msg)

    def _read(self) -> None:
        """The pipe's reader: replies to their callers, faults to the next wait, logs to logging."""
        conn = self._conn
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                break
            kind = msg[0]
            if kind == ipc.REPLY:
                slot = self._calls.get(msg[1])
                if slot is not None:
                    slot[1], slot[2] = msg[2], msg[3]
                    slot[0].set()
            elif kind == ipc.FAULT:
                with self._fault_cond:
                    self._fault = ipc.rebuild_error(msg[1])
                    self._faults_received += 1
                    self._fault_cond.notify_all()
            elif kind == ipc.LOG:
                self._log(msg)
        with self._fault_cond:
            self._dead = True
            self._fault_cond.notify_all()
        for slot in list(self._calls.values()):
            slot[0].set()

    @staticmethod
    def _log(msg: tuple) -> None:
        _, level, name, text = msg
        logging.getLogger(name).log(int(level), "[servo process] %s", text)

    def _death(self) -> ServoProcessError:
        code = self._proc.exitcode if self._proc is not None else None
        if code is None and self._proc is not None:
            self._proc.join(0.2)
            code = self._proc.exitcode
        return ServoProcessError(f"the servo process ended (exit code {code}); the control program's watchdog "
                                 "halts the arm: reconnect to go on")

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive() and not self._dead

    def _send(self, msg: tuple) -> None:
        if self._dead or self._conn is None:
            raise self._death()
        with self._send_lock:
            try:
                self._conn.send(msg)
            except (OSError, ValueError) as exc:
                raise self._death() from exc

    def _call(self, name: str, *args: Any, timeout: float = 10.0, poll: Callable[[], None] | None = None) -> Any:
        """Ask the servo process and wait for its answer (re-raising its error)."""
        cid = next(self._ids)
        slot: list[Any] = [threading.Event(), None, None]
        self._calls[cid] = slot
        try:
            self._send((ipc.CALL, cid, name, args))
            deadline = time.monotonic() + timeout
            while not slot[0].wait(0.005 if poll is not None else 0.05):
                if poll is not None:
                    poll()
                if self._dead:
                    raise self._death()
                if time.monotonic() > deadline:
                    raise ServoProcessError(f"the servo process did not answer {name!r} within {timeout:.0f} s")
            if slot[1] is None:
                raise self._death()
        finally:
            self._calls.pop(cid, None)
        if not slot[1]:
            raise ipc.rebuild_error(slot[2])
        return slot[2]

    # -- faults --------------------------------------------------------------------------------
    def raise_fault(self) -> None:
        """Raise (once) the fault the servo process reported, or its death."""
        ring = self.ring
        with self._fault_cond:
            if ring is not None and ring.faults > self._faults_received and not self._dead:
                # The fault is counted before it is sent: its message is on the way.
                self._fault_cond.wait_for(lambda: ring.faults <= self._faults_received or self._dead, 0.5)
            err, self._fault = self._fault, None
        if err is not None:
            raise err
        if self._dead and not self._closing:
            raise self._death()

    def _clear_fault(self) -> None:
        with self._fault_cond:
            self._fault = None

    # -- state ---------------------------------------------------------------------------------
    def record(self) -> RingRecord:
        """The newest published cycle (controller state and what the loop is doing)."""
        rec = self.ring.latest() if self.ring is not None else None
        if rec is None:
            raise RTDEConnectionError("no state from the servo process yet")
        return rec

    def state(self) -> RobotState:
        rec = self.record()
        gripper = self._poller.position if self._poller is not None else 0.0
        return robot_state(rec.t, rec.q, rec.qd, rec.tcp_pose, gripper, self.config.robot.finger_stroke)

    def program_state(self) -> ProgramState:
        try:
            return ProgramState(self.record().program_state)
        except ValueError:
            return ProgramState.NOT_RUNNING

    def sync(self) -> RobotState:
        """Wait for the next published cycle; raise a fault the servo process reported."""
        self.raise_fault()
        n0 = self.record().count
        deadline = time.monotonic() + self.config.robot.sync_timeout
        assert self.ring is not None
        while self.ring.count <= n0:
            if self._dead:
                raise self._death()
            if time.monotonic() > deadline:
                raise RTDEConnectionError(f"no state from the servo process for "
                                          f"{self.config.robot.sync_timeout:.2f} s (stream stalled)")
            time.sleep(0.0002)
        self.raise_fault()
        return self.state()

    def wait_cycles(self, n: int, gate: Callable[[], None] | None = None) -> RobotState:
        """Block until `n` control periods of controller time have passed; `gate` is called at
        least every 2 ms (the stop key's check). No new cycle within `cycle_timeout` stops the arm."""
        rec = self.record()
        goal = rec.t + (n - 0.5) * self.period
        seen, progress = rec.count, time.monotonic()
        timeout = self.config.cycle_timeout
        while True:
            self.raise_fault()
            if gate is not None:
                gate()
            rec = self.record()
            if rec.t >= goal:
                break
            now = time.monotonic()
            if rec.count != seen:
                seen, progress = rec.count, now
            elif now - progress > timeout:
                self.stop()
                if self._dead:
                    raise self._death()
                raise ServoLoopError(f"no control cycle within {timeout:.1f} s; arm stopped")
            time.sleep(min(max(goal - rec.t - 0.001, 0.0005), 0.002))
        self.raise_fault()
        return self.state()

    # -- commands ------------------------------------------------------------------------------
    def servo_joints(self, q: np.ndarray) -> None:
        self.raise_fault()
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            self.stop()
            raise RobotError(f"joint target is not a finite 6-vector: {q!r}")
        self._send((ipc.SERVO_JOINTS, q.tolist()))

    def servo_tcp(self, tcp: np.ndarray) -> None:
        self.raise_fault()
        T = np.asarray(tcp, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            self.stop()
            raise RobotError(f"TCP target is not a finite 4x4 pose: {T!r}")
        self._send((ipc.SERVO_TCP, T.tolist()))

    def stop(self) -> None:
        """Controlled stop now (whatever streams). Best effort, never raises: without the servo
        process the control program's watchdog halts the arm."""
        try:
            self._send((ipc.STOP,))
        except RobotError as exc:
            log.warning("stop not sent (%s); the control program's watchdog halts the arm", exc)

    def hold(self) -> None:
        self._call("hold", timeout=5.0)

    def servo_stream(self, streamer: MotionStreamer, gate: Callable[[], None] | None = None,
                     via: Robot | None = None) -> ProcessServoStream:
        """The 10 Hz loop's stream (the `ServoLoop` interface), stepped in the servo process."""
        return ProcessServoStream(self, streamer, gate, via)

    def move_joints(self, q_goal: np.ndarray, limits: JointLimits = _JOINT_LIMITS, timeout: float = 30.0,
                    should_stop: Callable[[], bool] | None = None) -> RobotState:
        """`motion.stream_joint_move`, run by the servo process: every cycle of the move is on time
        whatever this process is doing. `should_stop` is asked every 5 ms."""
        self.raise_fault()
        q_goal = np.asarray(q_goal, dtype=np.float64).reshape(-1)
        if q_goal.shape != (6,) or not np.all(np.isfinite(q_goal)):
            raise RobotError(f"joint goal is not a finite 6-vector: {q_goal!r}")
        stopped: list[bool] = []

        def poll() -> None:
            if not stopped and should_stop is not None and should_stop():
                stopped.append(True)
                self.stop()

        self._call("joint_move", q_goal.tolist(), (limits.velocity, limits.acceleration, limits.jerk), timeout,
                   timeout=timeout + 5.0, poll=poll)
        return self.state()

    def set_gripper(self, position: float, speed: float = 1.0, force: float = 1.0) -> None:
        command_gripper(self.gripper, position, speed, force, self._poller)

    def _on_gripper_fault(self, fault: GripperFaultError) -> None:
        """The poller saw a gripper fault (its thread): stop the arm now, whatever the 10 Hz loop is
        busy with; the next wait or sync raises the fault, as one from the servo process."""
        self.stop()
        with self._fault_cond:
            self._fault = fault
            self._fault_cond.notify_all()

    def recover_gripper(self) -> None:
        """Reset the gripper after a fault (or reconnect its socket); raises if it stays faulted."""
        reset_gripper(self._poller)
        self._clear_fault()

    # -- recovery ------------------------------------------------------------------------------
    def recover_protective_stop(self, timeout: float = 10.0) -> None:
        self._call("recover_protective_stop", timeout, timeout=timeout + 5.0)
        self._clear_fault()

    def reconnect(self) -> None:
        self._call("reconnect", timeout=30.0)
        self._clear_fault()

    def start_program(self) -> None:
        self._call("start_program", timeout=self.config.robot.program_start_timeout + 5.0)
        self._clear_fault()

    def stats(self) -> LoopStats:
        """The servo loop's timing so far (see `loop_stats.LoopStats`)."""
        return LoopStats.from_dict(self._call("stats"))

    def reset_stats(self) -> None:
        self._call("reset_stats")

    # -- closing -------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the arm, end the program and the servo process, release the sockets. Safe twice."""
        if self._closing:
            return
        self._closing = True
        if self._poller is not None:
            self._poller.close()
        if self.dashboard is not None:
            self.dashboard.close()
        proc = self._proc
        if proc is not None:
            if self._reader is not None and not self._dead:
                try:
                    self.stats_at_close = LoopStats.from_dict(self._call("close", timeout=10.0))
                except RobotError as exc:
                    log.warning("servo process did not close cleanly: %s", exc)
            proc.join(5.0)
            if proc.is_alive():
                proc.terminate()  # SIGTERM: it stops the arm and ends the program
                proc.join(3.0)
            if proc.is_alive():
                proc.kill()
                proc.join(1.0)
        if self._conn is not None:
            self._conn.close()

    def __enter__(self) -> ProcessRobot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ProcessServoStream:
    """`ServoLoop`'s interface for the 10 Hz loop, the stream itself in the servo process.

    The loop's own `streamer` stays here as a mirror: targets are clamped and logged through it
    exactly as before, then sent (timestamped) to the servo process's copy, which is the one
    stepped every cycle. `gate` (the stop key's check) is called while waiting for cycles.
    """

    def __init__(self, robot: ProcessRobot, streamer: MotionStreamer, gate: Callable[[], None] | None = None,
                 via: Robot | None = None) -> None:
        self.robot, self.streamer = robot, streamer
        self.gate = gate
        self.via: Robot = via if via is not None else robot
        self._tag = 0
        self._start = 0
        self._open = False

    def __enter__(self) -> ProcessServoStream:
        self.robot.raise_fault()
        self.robot._call("stream_start", self.streamer.config, self.streamer.pose(), timeout=5.0)
        self._start = self.robot.record().count
        self._open = True
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
        if exc[0] is None:
            self.robot.raise_fault()

    def close(self) -> None:
        """End the stream (the arm keeps its last target; the caller holds or stops it next)."""
        if self._open:
            self._open = False
            try:
                self.robot._send((ipc.STREAM_END,))
            except RobotError as exc:
                log.warning("stream end not sent: %s", exc)

    @property
    def cycles(self) -> int:
        return self.robot.record().count - self._start

    def state(self) -> RobotState:
        return self.robot.state()

    def set_target(self, xyz: np.ndarray, yaw: float | None = None) -> None:
        goal = self.streamer.set_target(xyz, yaw)
        self._tag += 1
        self.robot._send((ipc.TARGET, goal[:3].tolist(), float(goal[3]), time.monotonic(), self._tag))

    def wait_cycles(self, n: int) -> RobotState:
        return self.robot.wait_cycles(n, self.gate)

    def execute(self, action: Action, step_duration: float) -> RobotState:
        """One 10 Hz step, as `ServoLoop.execute`: the delta on the measured TCP becomes the target,
        the gripper command is sent, then `step_duration` of control time passes."""
        state = self.state()
        goal = step_goal(state, action, self.streamer)
        self.set_target(goal[:3], goal[3])
        self.via.set_gripper(float(np.clip(action.gripper, 0.0, 1.0)))
        return self.wait_cycles(max(1, round(step_duration / self.robot.period)))
