"""The servo process: the UR5e driver, RTDE included, and the control-rate stream, alone in a process.

In the app's process the stream shared one interpreter lock with inference, rendering, the
recorder and the TUI, and a 2 ms cycle waited behind whichever of them held it. Here the loop has
an interpreter to itself and, where the OS allows, a real-time scheduling class. It is clocked by
the controller: one `select` waits on the RTDE socket and the app's pipe together; each state
package is checked, answered at once with the next servo target, and published to the state ring
(`state_ring`); each message from the app is handled the moment it arrives.

Safety, whatever happens to the app:
- a fault in the stream (a halt, a protective stop, a lost connection, a refused target) stops the
  arm and is reported to the app, which raises it as the same exception;
- the app gone stops the arm, ends the control program and exits. "Gone" is seen the moment the
  kernel starts on the app's exit (Linux: PF_EXITING in /proc/<pid>/stat, checked every 5 ms),
  not only once the app's end of the pipe is closed or this process re-parented: those come
  after the kernel has freed the app's memory, which took a torch-sized app 0.6-1.3 s on a loaded
  2-core machine, while this loop went on streaming the last target;
- SIGTERM does the same; SIGINT is ignored (Ctrl-C is the app's to handle: it closes the robot);
- if this process dies, the control program's watchdog halts the arm (it stops seeing fresh
  sequence numbers).
"""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import select
import signal
import time
from typing import Any

import numpy as np
from ruckig import InputParameter, OutputParameter, Result, Ruckig
from sgdapp.drivers.interfaces import RobotError
from sgdapp.drivers.loop_stats import LoopStats
from sgdapp.drivers.motion import MotionStreamer
from sgdapp.drivers.realtime import raise_priority
from sgdapp.drivers.ur5e import servo_ipc as ipc
from sgdapp.drivers.ur5e.robot import ControlProgramError, UR5eRobot
from sgdapp.drivers.ur5e.rtde_client import ControllerState, RTDEConnectionError
from sgdapp.drivers.ur5e.state_ring import LoopMode, StateRing

log = logging.getLogger(__name__)

_DEFERRED = object()  # a call answered later (a joint move replies when it ends)
_PF_EXITING = 0x4  # include/linux/sched.h: the task has begun to exit
_EXIT_CHECK = 0.005  # s between two looks at the app's process
_REST_QD = 1e-3  # rad/s: a joint move has ended when no joint is faster than this


def main(config: ipc.ServoProcessConfig, conn: Any, buffer: Any, parent_pid: int) -> None:
    """The process's entry point (multiprocessing 'spawn' target)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    terminated: list[int] = []
    signal.signal(signal.SIGTERM, lambda signum, frame: terminated.append(signum))
    root = logging.getLogger()
    root.handlers[:] = [ipc.PipeLogHandler(conn.send)]
    root.setLevel(logging.INFO)
    priority = raise_priority(config.priority)
    try:
        robot = UR5eRobot(config.robot)
    except BaseException as exc:  # every failure to connect goes back as data; nothing to stop yet
        conn.send((ipc.FAILED, ipc.error_data(exc)))
        conn.close()
        return
    child = ServoChild(robot, conn, StateRing(buffer), parent_pid, config, terminated)
    child.publish(robot.rtde.latest())  # the app reads state as soon as it hears READY
    conn.send((ipc.READY, {"frequency": robot.rtde.frequency, "period": robot.period, "priority": priority,
                           "pid": os.getpid(), "controller_version": robot.rtde.controller_version}))
    if config.freeze_gc:
        gc.collect()
        gc.freeze()
    child.run()


class _JointMove:
    """A Ruckig trajectory over the six joints from the measured joints, one servo per cycle, on the
    controller's clock (as the Cartesian stream: see `ServoChild._periods`)."""

    def __init__(self, call_id: int, q_now: np.ndarray, q_goal: np.ndarray, limits: tuple[float, float, float],
                 timeout: float, period: float) -> None:
        self.call_id = call_id
        self.otg, self.inp, self.out = Ruckig(6, period), InputParameter(6), OutputParameter(6)
        self.inp.current_position = np.asarray(q_now, dtype=np.float64).tolist()
        self.inp.current_velocity = [0.0] * 6
        self.inp.current_acceleration = [0.0] * 6
        self.inp.target_position = np.asarray(q_goal, dtype=np.float64).tolist()
        v, a, j = limits
        self.inp.max_velocity, self.inp.max_acceleration, self.inp.max_jerk = [v] * 6, [a] * 6, [j] * 6
        self.timeout = timeout
        self.cycles_left = max(1, int(timeout / period))
        self.settle_cycles = max(1, round(0.05 / period))  # after the end, until the arm is at rest
        self.finished = False

    def next(self, cycles: int = 1) -> np.ndarray:
        """The trajectory `cycles` control periods on (the controller's clock; fewer if it ends)."""
        for _ in range(max(1, cycles)):
            result = self.otg.update(self.inp, self.out)
            if result not in (Result.Working, Result.Finished):
                raise RobotError(f"Ruckig failed on the joint move: {result}")
            self.out.pass_to_input(self.inp)
            self.finished = result == Result.Finished
            self.cycles_left -= 1
            if self.finished:
                break
        if not self.finished and self.cycles_left <= 0:
            raise RobotError(f"the joint move did not finish within {self.timeout:.0f} s")
        return np.array(self.out.new_position)


def app_exiting(pid: int) -> bool:
    """Whether process `pid` has begun to exit: PF_EXITING in its /proc stat flags (set when the
    kernel acts on a fatal signal, before the process's memory and files are released), or a
    zombie, or no such process. False where /proc cannot tell (not Linux)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read()
    except FileNotFoundError:
        return True
    except OSError:
        return False
    fields = stat.rsplit(b")", 1)[-1].split()  # after "pid (comm)": state, ppid, pgrp, session, tty, tpgid, flags
    try:
        return fields[0] in (b"Z", b"X", b"x") or bool(int(fields[6]) & _PF_EXITING)
    except (IndexError, ValueError):
        return False


class ServoChild:
    """The loop: `run()` until the app closes it or goes away."""

    def __init__(self, robot: UR5eRobot, conn: Any, ring: StateRing, parent_pid: int,
                 config: ipc.ServoProcessConfig, terminated: list[int]) -> None:
        self.robot, self.conn, self.ring = robot, conn, ring
        self.parent_pid = parent_pid
        self.config = config
        self._terminated = terminated
        self.period = robot.period
        self.stall_timeout = config.robot.sync_timeout
        self.mode = LoopMode.IDLE
        self.streamer: MotionStreamer | None = None
        self.joint: _JointMove | None = None
        self.tag = 0
        self._pending: list[float] = []  # send times of targets no servo write has served yet
        self.stats = LoopStats(self.period)
        self._last_ts: float | None = None  # controller time of the previous package while streaming
        # The stream's trajectory runs on the controller's clock: controller time of the package the
        # last servo write answered, and the most periods one write catches up on after missed ones.
        self._write_ts: float | None = None
        self._catch_up = max(1, round(config.catch_up / self.period))
        self._last_write: float | None = None
        self._last_received = self._last_react = 0.0  # of the last package answered while streaming
        self._last_packet = time.monotonic()
        self._sent_seq = np.full(256, -1, dtype=np.int64)
        self._sent_t = np.zeros(256)
        self._last_echo = -1
        self.closing = False
        self._pid = os.getpid()
        self._exit_checked = 0.0

    # -- the loop ------------------------------------------------------------------------------
    def run(self) -> None:
        try:
            while not self.closing:
                self.ring.beat(self._pid)
                if self._terminated:
                    self._abandon("terminated (SIGTERM)")
                    break
                if os.getppid() != self.parent_pid or self._app_exiting():
                    self._abandon("the app's process is gone")
                    break
                self._turn()
        except BaseException as exc:  # a bug here must still stop the arm and say so
            log.exception("servo process failed")
            self._abandon(f"internal error: {type(exc).__name__}: {exc}")
        finally:
            self.conn.close()

    def _app_exiting(self) -> bool:
        """The app's process has begun to exit (killed, crashed), at most every `_EXIT_CHECK` s."""
        now = time.monotonic()
        if now - self._exit_checked < _EXIT_CHECK:
            return False
        self._exit_checked = now
        return app_exiting(self.parent_pid)

    def _turn(self) -> None:
        rtde = self.robot.rtde
        live = rtde.connected
        fd = rtde.fileno() if live else -1
        waiting = [self.conn, fd] if live else [self.conn]
        if not live or self.mode == LoopMode.FAULTED:
            timeout = 0.02
        else:
            timeout = max(0.0, self._last_packet + self.stall_timeout - time.monotonic())
        if self.config.spin > 0 and live and self.mode in (LoopMode.CARTESIAN, LoopMode.JOINT_MOVE):
            ready = self._spin_wait(waiting, timeout)
        else:
            ready = select.select(waiting, [], [], timeout)[0]
        if self.conn in ready:
            self._messages()
            if self.closing:
                return
        if live and fd in ready:
            self._packet()
        elif live and self.mode != LoopMode.FAULTED and time.monotonic() - self._last_packet > self.stall_timeout:
            self._fault(RTDEConnectionError(f"no RTDE state for {self.stall_timeout:.2f} s (stream stalled)"))

    def _spin_wait(self, waiting: list[Any], timeout: float) -> list[Any]:
        """Sleep (in select) until `spin` before the next package is due, then poll without sleeping
        until it comes or a period has passed."""
        due = self._last_packet + self.period
        coarse = min(timeout, due - self.config.spin - time.monotonic())
        if coarse > 0:
            ready = select.select(waiting, [], [], coarse)[0]
            if ready:
                return ready
        give_up = due + self.period
        while time.monotonic() < give_up:
            ready = select.select(waiting, [], [], 0)[0]
            if ready:
                return ready
        return select.select(waiting, [], [], max(0.0, self._last_packet + self.stall_timeout - time.monotonic()))[0]

    # -- state packages ------------------------------------------------------------------------
    def _packet(self) -> None:
        try:
            if not self.robot.rtde.poll_update():
                return  # part of a package; the rest follows
        except RobotError as exc:
            self._fault(exc)
            return
        st = self.robot.rtde.latest()
        self._last_packet = st.received
        if self.mode != LoopMode.FAULTED:
            try:
                self.robot.check_state(st, halts=self.mode != LoopMode.IDLE)
                if self.mode in (LoopMode.CARTESIAN, LoopMode.JOINT_MOVE):
                    self._count(st)
                    self._command(st)
            except Exception as exc:
                self._fault(exc)
        self.publish(st)

    def _count(self, st: ControllerState) -> None:
        stats = self.stats
        stats.cycles += 1
        if self._last_ts is not None:
            gap = round((st.timestamp - self._last_ts) / self.period) - 1
            if gap > 0:
                stats.missed += gap
        self._last_ts = st.timestamp
        echo = self.robot.echo_of(st)
        if echo != self._last_echo:
            self._last_echo = echo
            i = echo & 255
            if self._sent_seq[i] == echo:
                stats.echo_latency.add(st.received - self._sent_t[i])

    def _periods(self, st: ControllerState) -> int:
        """Control periods since the last servo write, by the controller's clock (1 when this loop
        saw every package; more after missed ones, at most `catch_up`'s worth).

        The trajectory is advanced by that many periods, not by one per package served: a servo
        process descheduled for a few packages (a loaded machine) would otherwise run the planned
        motion slower than planned, while the app waits in controller time, so each 10 Hz step
        would execute only part of its action and the next step's target, applied to the measured
        pose, would cut the rest off. A longer gap is not caught up on in one jump (the servo
        target would leap ahead of the arm); the trajectory slows by the excess instead."""
        last, self._write_ts = self._write_ts, st.timestamp
        if last is None:
            return 1
        return min(max(1, round((st.timestamp - last) / self.period)), self._catch_up)

    def _command(self, st: ControllerState) -> None:
        """This cycle's servo target, written at once."""
        if self.mode == LoopMode.CARTESIAN:
            assert self.streamer is not None
            n = self._periods(st)
            for _ in range(n - 1):
                self.streamer.step()
            self.robot.servo_tcp(self.streamer.step())
            self._wrote(st)
        elif self.mode == LoopMode.JOINT_MOVE:
            jm = self.joint
            assert jm is not None
            if jm.finished:
                # The last target was written a cycle ago. A write that caught up on missed packages
                # may have ended the move with a jump, so the arm is still arriving: keep servoing
                # the last target until it is at rest (at most 50 ms of cycles), then hold and answer.
                if np.abs(st.actual_qd).max() > _REST_QD and jm.settle_cycles > 0:
                    jm.settle_cycles -= 1
                    self.robot.servo_joints(np.array(jm.out.new_position))
                    self._wrote(st)
                    return
                self.joint = None
                self.robot.hold()
                self.mode = LoopMode.IDLE
                self._reply(jm.call_id, True, None)
                return
            self.robot.servo_joints(jm.next(self._periods(st)))
            self._wrote(st)

    def _wrote(self, st: ControllerState) -> None:
        now = time.monotonic()
        stats = self.stats
        seq = self.robot.sequence
        self._sent_seq[seq & 255] = seq
        self._sent_t[seq & 255] = now
        react = now - st.received
        if self._last_write is not None:
            period = now - self._last_write
            stats.period.add(period)
            stats.period_error.add(abs(period - self.period))
            stats.arrival_error.add(abs(st.received - self._last_received - self.period))
            stats.react_jitter.add(abs(react - self._last_react))
        stats.react.add(react)
        self._last_received, self._last_react = st.received, react
        for sent in self._pending:
            stats.target_latency.add(now - sent)
        self._pending.clear()
        self._last_write = now

    def publish(self, st: ControllerState) -> None:
        self.ring.write(st.timestamp, st.received, st.actual_q, st.actual_qd, st.actual_tcp_pose, st.robot_mode,
                        st.safety_mode, st.runtime_state, int(self.robot.program_state_of(st)), int(self.mode),
                        self.tag, st.safety_status_bits)

    # -- faults and endings --------------------------------------------------------------------
    def _fault(self, exc: BaseException) -> None:
        """Stop the arm, tell the app (the joint move's caller, if one waits), wait for orders."""
        self.robot.stop()
        stats = self.stats
        name = type(exc).__name__
        stats.faults[name] = stats.faults.get(name, 0) + 1
        if isinstance(exc, ControlProgramError) and "watchdog" in str(exc):
            stats.watchdog_trips += 1
        error = exc if isinstance(exc, RobotError) else ipc.ServoProcessError(f"{name}: {exc}")
        self._end_motion()
        self.mode = LoopMode.FAULTED
        jm, self.joint = self.joint, None
        if jm is not None:
            self._reply(jm.call_id, False, ipc.error_data(error))
        else:
            self.ring.add_fault()
            self._send((ipc.FAULT, ipc.error_data(error)))

    def _end_motion(self) -> None:
        self.streamer = None
        self._pending.clear()
        self._last_ts = None
        self._last_write = None
        self._write_ts = None

    def _abandon(self, why: str) -> None:
        """The app is gone or asked us to go: stop the arm, end the program, leave."""
        log.warning("servo process: %s; stopping the arm", why)
        self.closing = True
        try:
            self.robot.stop()
            self.robot.close()
        except Exception as exc:
            log.error("servo process: closing the robot failed: %s", exc)

    # -- the app's messages --------------------------------------------------------------------
    def _messages(self) -> None:
        while not self.closing and self.conn.poll():
            try:
                msg = self.conn.recv()
            except (EOFError, OSError):
                self._abandon("the app closed its end of the pipe")
                return
            try:
                self._handle(msg)
            except Exception as exc:
                self._fault(exc)

    def _handle(self, msg: tuple) -> None:
        op = msg[0]
        if op == ipc.TARGET:
            _, xyz, yaw, sent, tag = msg
            if self.mode == LoopMode.CARTESIAN and self.streamer is not None:
                self.streamer.set_target(np.asarray(xyz, dtype=np.float64), float(yaw))
                self.streamer.prepare()  # the new trajectory now, between cycles, not in the next one
                self._pending.append(float(sent))
                self.tag = int(tag)
        elif op == ipc.STOP:
            self.robot.stop()
            self._end_motion()
            self.mode = LoopMode.IDLE
            jm, self.joint = self.joint, None
            if jm is not None:
                self._reply(jm.call_id, True, "stopped")
        elif op == ipc.STREAM_END:
            if self.mode == LoopMode.CARTESIAN:
                self._end_motion()
                self.mode = LoopMode.IDLE
        elif op in (ipc.SERVO_JOINTS, ipc.SERVO_TCP):
            self._end_motion()
            self.joint = None
            self.mode = LoopMode.PASSTHROUGH
            target = np.asarray(msg[1], dtype=np.float64)
            if op == ipc.SERVO_JOINTS:
                self.robot.servo_joints(target)
            else:
                self.robot.servo_tcp(target)
        elif op == ipc.CALL:
            _, call_id, name, args = msg
            try:
                result = self._call(call_id, name, args)
            except BaseException as exc:
                self._reply(call_id, False, ipc.error_data(exc))
            else:
                if result is not _DEFERRED:
                    self._reply(call_id, True, result)
        else:
            raise ipc.ServoProcessError(f"unknown message {op!r}")

    def _call(self, call_id: int, name: str, args: tuple) -> Any:
        robot = self.robot
        if name == "stream_start":
            config, start_pose = args
            self._end_motion()
            self.joint = None
            self.streamer = MotionStreamer(config, np.asarray(start_pose, dtype=np.float64))
            self.mode = LoopMode.CARTESIAN
            self.tag = 0
            return None
        if name == "joint_move":
            q_goal, limits, timeout = args
            self._end_motion()
            st = robot.rtde.latest()
            robot.check_state(st)
            self.joint = _JointMove(call_id, st.actual_q, np.asarray(q_goal, dtype=np.float64), tuple(limits),
                                    float(timeout), self.period)
            self.mode = LoopMode.JOINT_MOVE
            return _DEFERRED
        if name == "hold":
            self._end_motion()
            robot.hold()
            self.mode = LoopMode.IDLE
            return None
        if name in ("recover_protective_stop", "reconnect", "start_program"):
            self._end_motion()
            self.mode = LoopMode.FAULTED  # until it succeeds: read state without checks
            getattr(robot, name)(*args)
            self.mode = LoopMode.IDLE
            self._last_packet = time.monotonic()
            return None
        if name == "stats":
            return self.stats.to_dict()
        if name == "reset_stats":
            self.stats = LoopStats(self.period)
            return None
        if name == "close":
            stats = self.stats.to_dict()
            self.closing = True
            self._end_motion()
            robot.close()
            return stats
        raise ipc.ServoProcessError(f"unknown call {name!r}")

    def _reply(self, call_id: int, ok: bool, payload: Any) -> None:
        self._send((ipc.REPLY, call_id, ok, payload))

    def _send(self, msg: tuple) -> None:
        with contextlib.suppress(OSError, ValueError):  # the app is gone; the next turn notices and stops
            self.conn.send(msg)
