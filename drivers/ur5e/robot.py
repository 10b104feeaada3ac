"""`UR5eRobot`: the `Robot` interface on a UR5e over RTDE, the dashboard and the Robotiq socket.

Connecting checks remote control and the robot/safety modes (optionally powering on), opens
RTDE with our input registers, uploads the numbers-only control program and waits until it
reports READY. Each servo call validates the target completely (finite, within the joint limits,
not a jump) before writing one whole RTDE package; an invalid target stops the arm and raises.
The controller-side watchdog halts the arm if this process stops writing, so a crash or a lost
connection leaves a stopped arm. `sync()` waits for the next state package and surfaces a
protective stop as `ProtectiveStopError`, whose `recovery` lists the steps the app can offer.
"""

from __future__ import annotations

import logging
import random
import socket
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from sgdapp.drivers import interfaces
from sgdapp.drivers.interfaces import RobotError, RobotState, UnreachableTargetError
from sgdapp.drivers.robotiq import GripperFaultError, GripperPoller, RobotiqConfig, RobotiqGripper
from sgdapp.drivers.transforms import matrix_to_pose, matrix_to_rotvec, pose_to_matrix
from sgdapp.drivers.ur5e import urscript
from sgdapp.drivers.ur5e.dashboard import PROTECTIVE_STOP_RECOVERY, DashboardClient, DashboardConfig
from sgdapp.drivers.ur5e.rtde_client import ControllerState, RTDEClient, RTDEConfig
from sgdapp.drivers.ur5e.urscript import Mode, ProgramConfig, ProgramState

log = logging.getLogger(__name__)

ROBOT_MODE_RUNNING, ROBOT_MODE_IDLE, ROBOT_MODE_POWER_OFF = 7, 5, 3
RUNTIME_PLAYING = 2


def command_gripper(gripper: RobotiqGripper | None, position: float, speed: float, force: float,
                    poller: GripperPoller | None = None) -> None:
    """The one gripper command of both UR5e drivers (in-process and servo process): refused when
    there is no gripper, a value is not finite (so a NaN action never reaches the hand), or the
    gripper is faulted (until `recover_gripper`)."""
    if gripper is None:
        raise RobotError("no gripper configured (use_gripper=False)")
    if not all(np.isfinite(v) for v in (position, speed, force)):
        raise RobotError("gripper command is not finite")
    if poller is not None and poller.fault is not None:
        raise poller.fault
    gripper.move(position, speed, force)


def reset_gripper(poller: GripperPoller | None) -> None:
    """Both drivers' `recover_gripper`: reset a faulted (or reconnect a dropped) gripper."""
    if poller is None:
        raise RobotError("no gripper configured (use_gripper=False)")
    poller.reset()


def robot_state(t: float, q: np.ndarray, qd: np.ndarray, tcp_pose: np.ndarray, gripper: float,
                finger_stroke: float) -> RobotState:
    """A `RobotState` from controller fields (TCP as x, y, z, axis-angle) and the gripper opening;
    the fingertips are placed either side of the TCP along its y axis."""
    tcp = pose_to_matrix(tcp_pose)
    half = 0.5 * finger_stroke * (1.0 - gripper)
    y = tcp[:3, 1]
    tips = np.stack([tcp[:3, 3] + y * half, tcp[:3, 3] - y * half])
    return RobotState(t=float(t), q=np.array(q, dtype=np.float64), qd=np.array(qd, dtype=np.float64),
                      tcp=tcp, gripper=gripper, fingertips=tips)


class ProtectiveStopError(interfaces.ProtectiveStopError):
    """The controller's safety system stopped the arm; see `recovery` for what to do."""

    recovery = tuple(PROTECTIVE_STOP_RECOVERY)


class ControlProgramError(RobotError):
    """The control program is not running or halted the arm (watchdog, limit, IK)."""


class ControllerPorts(Protocol):
    """Where a controller listens (the mock's `MockPorts` fits)."""

    @property
    def rtde(self) -> int: ...

    @property
    def dashboard(self) -> int: ...

    @property
    def secondary(self) -> int: ...

    @property
    def gripper(self) -> int: ...


@dataclass(frozen=True)
class UR5eConfig:
    host: str = "127.0.0.1"
    rtde_port: int = 30004
    dashboard_port: int = 29999
    script_port: int = 30002
    gripper_port: int = 63352
    frequency: float | None = None  # None: 500 Hz e-Series, 125 Hz CB3
    program: ProgramConfig = field(default_factory=ProgramConfig)
    connect_timeout: float = 2.0
    program_start_timeout: float = 2.0
    sync_timeout: float = 0.5  # s without a state package before sync() reports a lost stream
    power_on: bool = False  # power on and release the brakes when the arm is off
    power_on_timeout: float = 15.0
    use_dashboard: bool = True
    use_gripper: bool = True
    max_joint_jump: float = 0.25  # rad: a servo target this far from the arm is refused
    max_tcp_jump: float = 0.05  # m: a TCP target this far from the TCP is refused
    max_tcp_turn: float = 0.5  # rad: likewise for the TCP orientation
    finger_stroke: float = 0.085  # m, 2F-85; fingertips are placed either side of the TCP
    rtde_reader_thread: bool = True  # False: sync() reads the socket itself (the servo process)

    @staticmethod
    def for_ports(ports: ControllerPorts, host: str = "127.0.0.1", **overrides: Any) -> UR5eConfig:
        """A config for a controller whose ports are given as attributes (e.g. the mock's)."""
        return UR5eConfig(host=host, rtde_port=ports.rtde, dashboard_port=ports.dashboard,
                          script_port=ports.secondary, gripper_port=ports.gripper, **overrides)


class UR5eRobot:
    """Implements `sgdapp.drivers.interfaces.Robot` on a real (or mock) UR5e controller."""

    def __init__(self, config: UR5eConfig | None = None, connect: bool = True) -> None:
        self.config = config or UR5eConfig()
        urscript.validate(self.config.program)
        cfg = self.config
        self.rtde = RTDEClient(RTDEConfig(host=cfg.host, port=cfg.rtde_port, frequency=cfg.frequency,
                                          connect_timeout=cfg.connect_timeout,
                                          extra_outputs=tuple(cfg.program.registers.output_names()),
                                          reader_thread=cfg.rtde_reader_thread))
        self.dashboard = (DashboardClient(DashboardConfig(cfg.host, cfg.dashboard_port, cfg.connect_timeout))
                          if cfg.use_dashboard else None)
        self.gripper = (RobotiqGripper(RobotiqConfig(cfg.host, cfg.gripper_port, cfg.connect_timeout))
                        if cfg.use_gripper else None)
        self._program = cfg.program
        self.period = 1.0 / cfg.program.frequency
        self._regs = cfg.program.registers
        self._inputs = -1
        # A random start, so output registers left by an earlier session can never echo our
        # first sequence number and pass for a freshly started program.
        self._seq = random.SystemRandom().randrange(1, 2**30)
        self._last_target: np.ndarray | None = None
        self._mode = Mode.IDLE
        self._wrote = False
        self._lock = threading.RLock()
        self._poller = GripperPoller(self.gripper, self._on_gripper_fault) if self.gripper is not None else None
        self._gripper_fault: GripperFaultError | None = None  # raised once by the next sync()
        self._connected = False
        if connect:
            self.connect()

    # -- connection ----------------------------------------------------------------------------

    def connect(self) -> None:
        """Bring the arm to a state where servo commands work, or raise a clear RobotError."""
        try:
            if self.dashboard is not None:
                self.dashboard.connect()
                if not self.dashboard.is_in_remote_control():
                    raise RobotError("the teach pendant is in Local mode: switch it to Remote Control")
            self.rtde.connect()
            self.period = 1.0 / self.rtde.frequency
            if abs(self.rtde.frequency - self._program.frequency) > 1e-6:
                # The program's servo time must match the controller cycle (125 Hz on CB3).
                log.info("controller runs at %.0f Hz; the control program follows", self.rtde.frequency)
                self._program = replace(self._program, frequency=self.rtde.frequency)
            self._inputs = self.rtde.setup_inputs(self._regs.input_names())
            self.rtde.start()
            self._ensure_powered()
            self._check_safety(self.rtde.latest())
            self.start_program()
            if self._poller is not None:
                self._poller.start()
            self._connected = True
        except BaseException:
            self._shutdown(quiet=True)
            raise

    def _ensure_powered(self) -> None:
        st = self.rtde.latest()
        if st.robot_mode == ROBOT_MODE_RUNNING:
            return
        if not self.config.power_on or self.dashboard is None:
            raise RobotError(f"arm is not running (robot mode {st.robot_mode}): power it on and release "
                             "the brakes on the pendant, or connect with power_on=True")
        log.info("powering on the arm and releasing the brakes")
        self.dashboard.power_on()
        self.dashboard.brake_release()
        deadline = time.monotonic() + self.config.power_on_timeout
        while self.rtde.wait_for_update().robot_mode != ROBOT_MODE_RUNNING:
            if time.monotonic() > deadline:
                raise RobotError("arm did not reach RUNNING after power on and brake release")

    def start_program(self) -> None:
        """Upload the control program and wait until it reports READY for our sequence number."""
        text = urscript.render(self._program)
        cfg = self.config
        try:
            with socket.create_connection((cfg.host, cfg.script_port), timeout=cfg.connect_timeout) as s:
                s.sendall(text.encode("ascii"))
        except OSError as exc:
            raise RobotError(f"cannot upload the control program to {cfg.host}:{cfg.script_port}: "
                             f"{exc}") from exc
        self._write(Mode.IDLE, np.zeros(6) if self._last_target is None else self._last_target)
        deadline = time.monotonic() + cfg.program_start_timeout
        while True:
            st = self.rtde.wait_for_update()
            if (st.runtime_state == RUNTIME_PLAYING and self._program_state(st) == ProgramState.READY
                    and self._echo(st) == self._seq):
                break
            if time.monotonic() > deadline:
                raise ControlProgramError(
                    "the controller did not start the control program within "
                    f"{cfg.program_start_timeout} s (remote control off, a pop-up, or the program "
                    "was refused; check the pendant's log)")
        self._mode = Mode.IDLE

    def reconnect(self) -> None:
        """After a lost connection: reconnect RTDE with backoff and restart the program."""
        with self._lock:
            self.rtde.reconnect()
            self._inputs = 0
            self._check_safety(self.rtde.latest())
            self.start_program()

    def close(self) -> None:
        """Stop the arm, end the program, release the sockets. Safe to call twice."""
        self._shutdown(quiet=False)

    def _shutdown(self, quiet: bool) -> None:
        if self.rtde.connected and self._inputs >= 0:
            try:
                self._write(Mode.STOP, self._last_target if self._last_target is not None else np.zeros(6))
                self.rtde.wait_for_update(timeout=0.5)
            except RobotError:
                pass
        if self.dashboard is not None:
            try:
                if self._connected:
                    self.dashboard.stop()
            except RobotError as exc:
                if not quiet:
                    log.warning("dashboard stop failed: %s", exc)
            self.dashboard.close()
        self.rtde.close()
        if self._poller is not None:
            self._poller.close()
        self._connected = False

    def __enter__(self) -> UR5eRobot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- state ---------------------------------------------------------------------------------

    def _program_state(self, st: ControllerState) -> ProgramState:
        raw = int(st.extra.get(f"output_int_register_{self._regs.state}", 0))  # type: ignore[call-overload]
        try:
            return ProgramState(raw)
        except ValueError:
            return ProgramState.NOT_RUNNING

    def _echo(self, st: ControllerState) -> int:
        return int(st.extra.get(f"output_int_register_{self._regs.echo}", -1))  # type: ignore[call-overload]

    def controller_state(self) -> ControllerState:
        return self.rtde.latest()

    def program_state(self) -> ProgramState:
        return self._program_state(self.rtde.latest())

    def _to_robot_state(self, st: ControllerState) -> RobotState:
        gripper = self._poller.position if self._poller is not None else 0.0
        return robot_state(st.timestamp, st.actual_q, st.actual_qd, st.actual_tcp_pose, gripper,
                           self.config.finger_stroke)

    def state(self) -> RobotState:
        return self._to_robot_state(self.rtde.latest())

    def _check_safety(self, st: ControllerState) -> None:
        if st.emergency_stop:
            raise RobotError("emergency stop is engaged: release it on the pendant, then reconnect")
        if st.protective_stop:
            self._mode = Mode.STOP
            raise ProtectiveStopError(
                "protective stop: the controller stopped the arm. Recovery: "
                + " ".join(f"({i + 1}) {s}" for i, s in enumerate(PROTECTIVE_STOP_RECOVERY)))

    def _check_program(self, st: ControllerState, halts: bool = True) -> None:
        self._check_safety(st)
        if st.runtime_state != RUNTIME_PLAYING:
            raise ControlProgramError("the control program is not running (stopped on the pendant or "
                                      "by the dashboard); call start_program()")
        if not halts:
            return
        ps = self._program_state(st)
        if ps.halted and ps != ProgramState.HALT_STOP and self._mode != Mode.STOP:
            self._mode = Mode.STOP
            if ps == ProgramState.HALT_IK:
                raise UnreachableTargetError("the controller found no IK solution; arm halted")
            if ps == ProgramState.HALT_LIMIT:
                raise ControlProgramError("target outside the joint limits on the controller; arm halted")
            raise ControlProgramError("control program watchdog: no fresh target within "
                                      f"{self.config.program.watchdog * 1000:.0f} ms; arm halted")

    def check_state(self, st: ControllerState, halts: bool = True) -> None:
        """`sync`'s checks on a state package the caller read itself (the servo process waits for
        its packages its own way): raise what a halt, a stop or a stopped program means. With
        `halts=False` (nothing is being servoed) only safety stops and a stopped program: a halt of
        the program is raised by the next servo command, as `sync` and `servo_*` do."""
        self._check_program(st, halts)

    @property
    def sequence(self) -> int:
        """The sequence number of the last package written (the program echoes it back)."""
        return self._seq

    def echo_of(self, st: ControllerState) -> int:
        return self._echo(st)

    def program_state_of(self, st: ControllerState) -> ProgramState:
        return self._program_state(st)

    def sync(self) -> RobotState:
        """Wait for the next state package; keep the watchdog fed with the current target."""
        if self._mode in (Mode.SERVO_JOINTS, Mode.SERVO_TCP) and not self._wrote and \
                self._last_target is not None:
            self._write(self._mode, self._last_target)
        self._wrote = False
        st = self.rtde.wait_for_update(timeout=self.config.sync_timeout)
        self._check_program(st)
        fault, self._gripper_fault = self._gripper_fault, None
        if fault is not None:
            raise fault
        return self._to_robot_state(st)

    # -- commands ------------------------------------------------------------------------------

    def _write(self, mode: Mode, target: np.ndarray) -> None:
        with self._lock:
            seq = (self._seq + 1) & 0x7FFFFFFF
            values: dict[str, object] = {f"input_int_register_{self._regs.seq}": seq,
                                         f"input_int_register_{self._regs.mode}": int(mode)}
            for i, v in zip(self._regs.targets, target, strict=True):
                values[f"input_double_register_{i}"] = float(v)
            self.rtde.send(self._inputs, values)
            self._seq = seq
            self._wrote = True

    def _prepare_servo(self) -> ControllerState:
        st = self.rtde.latest()
        # A halt this client did not ask for (the watchdog, a limit, IK) is raised here even when no
        # sync() saw it yet; re-arming silently would hide a halted, then jerked-back, arm.
        self._check_program(st)
        if self._mode == Mode.STOP or self._program_state(st).halted:
            self._rearm()
            st = self.rtde.latest()
        return st

    def _rearm(self) -> None:
        """Leave a halt: write IDLE with a fresh sequence number once and wait for READY.

        Written once, not per cycle: with a slow link, a new number every cycle could stay
        ahead of the echo forever.
        """
        target = self._last_target if self._last_target is not None else np.zeros(6)
        deadline = time.monotonic() + max(1.0, 4 * self.config.sync_timeout)
        self._write(Mode.IDLE, target)
        while True:
            st = self.rtde.wait_for_update()
            if self._program_state(st) in (ProgramState.READY, ProgramState.SERVOING) and \
                    self._echo(st) == self._seq:
                break
            if time.monotonic() > deadline:
                raise ControlProgramError("control program did not re-arm after a halt")
        self._mode = Mode.IDLE

    def _refuse(self, message: str, error: type[RobotError] = RobotError) -> None:
        try:
            self.stop()
        except RobotError as exc:
            log.warning("could not stop after refusing a target: %s", exc)
        raise error(message)

    def servo_joints(self, q: np.ndarray) -> None:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            self._refuse(f"joint target is not a finite 6-vector: {q!r}")
        lo, hi = np.asarray(self.config.program.q_min), np.asarray(self.config.program.q_max)
        if np.any(q < lo) or np.any(q > hi):
            self._refuse(f"joint target outside the joint limits: {np.round(q, 4).tolist()}")
        with self._lock:
            st = self._prepare_servo()
            jump = float(np.max(np.abs(q - st.actual_q)))
            if jump > self.config.max_joint_jump:
                self._refuse(f"joint target {jump:.3f} rad from the arm (limit "
                             f"{self.config.max_joint_jump} rad): stream intermediate targets")
            self._write(Mode.SERVO_JOINTS, q)
            self._last_target = q.copy()
            self._mode = Mode.SERVO_JOINTS

    def servo_tcp(self, tcp: np.ndarray) -> None:
        T = np.asarray(tcp, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            self._refuse(f"TCP target is not a finite 4x4 pose: {T!r}", UnreachableTargetError)
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            self._refuse("TCP target rotation is not a rotation matrix", UnreachableTargetError)
        pose = matrix_to_pose(T)
        with self._lock:
            st = self._prepare_servo()
            here = pose_to_matrix(st.actual_tcp_pose)
            dist = float(np.linalg.norm(T[:3, 3] - here[:3, 3]))
            turn = float(np.linalg.norm(matrix_to_rotvec(T[:3, :3] @ here[:3, :3].T)))
            if dist > self.config.max_tcp_jump or turn > self.config.max_tcp_turn:
                self._refuse(f"TCP target {dist * 1000:.0f} mm / {np.degrees(turn):.0f} deg from the TCP "
                             f"(limits {self.config.max_tcp_jump * 1000:.0f} mm, "
                             f"{np.degrees(self.config.max_tcp_turn):.0f} deg): stream intermediate targets")
            self._write(Mode.SERVO_TCP, pose)
            self._last_target = pose
            self._mode = Mode.SERVO_TCP

    def stop(self) -> None:
        """Decelerate to rest (controlled stop); the next servo command re-arms the program.

        Best effort and never raises: callers use it while handling another fault. Without a
        connection nothing can be sent, and the controller's watchdog halts the arm instead.
        """
        with self._lock:
            self._mode = Mode.STOP
            try:
                self._write(Mode.STOP, self._last_target if self._last_target is not None else np.zeros(6))
            except RobotError as exc:
                log.warning("stop not sent (%s); the control program's watchdog halts the arm", exc)

    def hold(self) -> None:
        """Stop servoing and hold still without a halt (the watchdog does not run while idle)."""
        with self._lock:
            self._write(Mode.IDLE, self._last_target if self._last_target is not None else np.zeros(6))
            self._mode = Mode.IDLE

    # -- gripper -------------------------------------------------------------------------------

    def set_gripper(self, position: float, speed: float = 1.0, force: float = 1.0) -> None:
        command_gripper(self.gripper, position, speed, force, self._poller)

    def _on_gripper_fault(self, fault: GripperFaultError) -> None:
        """The poller saw a gripper fault (its thread): stop the arm now; the next sync() raises it."""
        self.stop()
        self._gripper_fault = fault

    def recover_gripper(self) -> None:
        """Reset the gripper after a fault (or reconnect its socket); raises if it stays faulted."""
        reset_gripper(self._poller)
        self._gripper_fault = None

    # -- recovery ------------------------------------------------------------------------------

    def recover_protective_stop(self, timeout: float = 10.0) -> None:
        """The guided recovery, automated: close the pop-up, unlock, restart the program.

        Call it only after the user has checked the cause (see `ProtectiveStopError.recovery`).
        The controller refuses to unlock within 5 s of the stop; this retries until `timeout`.
        """
        if self.dashboard is None:
            raise RobotError("protective-stop recovery needs the dashboard (use_dashboard=True)")
        self.dashboard.close_safety_popup()
        deadline = time.monotonic() + timeout
        while True:
            reply = self.dashboard.command("unlock protective stop")
            if reply.startswith("Protective stop releasing"):
                st = self.rtde.wait_for_update()
                if not st.protective_stop:
                    break
            if time.monotonic() > deadline:
                raise ProtectiveStopError(f"could not unlock the protective stop: {reply}")
            time.sleep(0.2)
        # Wait for a state without the stop, then restart our program.
        while self.rtde.wait_for_update().protective_stop:
            if time.monotonic() > deadline:
                raise ProtectiveStopError("protective stop still shown after unlocking")
        self.start_program()

