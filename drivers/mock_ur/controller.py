"""A mock UR e-Series controller: real RTDE, dashboard, script and gripper servers on loopback.

Behind the sockets a backend arm (anything implementing `drivers.interfaces.Robot`: the MuJoCo
stand-in in the app, `KinematicArm` in protocol tests) is stepped at 500 Hz. RTDE streams its
state with the official field types, the control program our driver uploads (and ur_rtde's, see
`ur_rtde_control`) is recognised and its register semantics emulated (watchdog included), the
dashboard and gripper answer with the replies real clients compare byte for byte, and
robot/safety modes move as a controller's do.
Faults (protective stop, dropped connections, a stalled stream, added latency, a controller
that never starts the program) can be injected for tests.
"""

from __future__ import annotations

import collections
import logging
import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from sgdapp.drivers.interfaces import Robot, RobotError, RobotState
from sgdapp.drivers.loop_stats import Histogram
from sgdapp.drivers.mock_ur import ur_rtde_control
from sgdapp.drivers.mock_ur.dashboard import (
    IDLE,
    POWER_OFF,
    RUNNING,
    SAFETY_NORMAL,
    SAFETY_PROTECTIVE_STOP,
    SAFETY_ROBOT_EMERGENCY_STOP,
    dashboard_reply,
)
from sgdapp.drivers.mock_ur.gripper import GripperEmulator
from sgdapp.drivers.mock_ur.io_state import OutputIO
from sgdapp.drivers.mock_ur.net import TcpServer
from sgdapp.drivers.mock_ur.program import ProgramEmulator
from sgdapp.drivers.mock_ur.ur_rtde_control import UrRtdeControl
from sgdapp.drivers.transforms import matrix_to_pose, pose_to_matrix
from sgdapp.drivers.ur5e import dh as ur5e_dh
from sgdapp.drivers.ur5e import rtde_protocol as rp
from sgdapp.drivers.ur5e import urscript

log = logging.getLogger(__name__)

RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2

IK = Callable[[np.ndarray, np.ndarray], np.ndarray]


def port_free(port: int, host: str = "127.0.0.1") -> bool:
    """Whether `port` can be bound on `host` now: clients with fixed ports (ur_rtde dials 30004,
    29999 and 30003) can only be pointed at a mock when nothing else holds them."""
    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


@dataclass(frozen=True)
class MockPorts:
    rtde: int = 30004
    dashboard: int = 29999
    primary: int = 30001
    secondary: int = 30002
    realtime: int = 30003
    gripper: int = 63352

    def offset(self, n: int) -> MockPorts:
        return MockPorts(*(p + n for p in (self.rtde, self.dashboard, self.primary, self.secondary,
                                           self.realtime, self.gripper)))

    @staticmethod
    def ephemeral() -> MockPorts:
        """Port 0 everywhere: the OS picks free ports (parallel tests never clash)."""
        return MockPorts(0, 0, 0, 0, 0, 0)


@dataclass
class MockConfig:
    host: str = "127.0.0.1"
    ports: MockPorts = field(default_factory=MockPorts)
    version: tuple[int, int, int, int] = (5, 11, 1, 108318)
    frequency: float | None = None  # None: 500 Hz for an e-Series version, 125 Hz for CB3
    powered: bool = False  # start RUNNING (brakes released) instead of POWER_OFF
    power_on_delay: float = 0.05  # s from 'power on' to IDLE and from 'brake release' to RUNNING
    protective_unlock_delay: float = 5.0  # s after a protective stop before unlocking is allowed
    protective_decel: float = 20.0  # rad/s^2 the safety system brakes with
    remote_control: bool = True
    fieldbus_lower_registers: bool = False  # answer IN_USE for input registers 0-23
    serial_number: str = "20235500001"
    polyscope: str = "URSoftware 5.11.1.108318 (Nov 12 2021)"


@dataclass
class Faults:
    """Live fault switches (set attributes while the mock runs)."""

    stalled: bool = False  # keep connections open but send no state packages
    latency: float = 0.0  # s added to the state stream and to applying inputs
    refuse_programs: bool = False  # accept uploads but never start them


class _RTDEConnection:
    """Per-client RTDE session state; replies and streamed packets share one send path."""

    def __init__(self, sock: socket.socket, conn_id: int) -> None:
        self.sock = sock
        self.id = conn_id
        self.lock = threading.Lock()
        self.version = 1
        self.outputs: dict[int, tuple[rp.Recipe, int]] = {}  # id -> (recipe, period in ticks)
        self.inputs: dict[int, rp.Recipe] = {}
        self.started = False
        self.pending = b""
        self.sent = 0
        self.skipped = 0

    def reply(self, data: bytes) -> None:
        with self.lock:
            if self.pending:
                self.sock.sendall(self.pending)
                self.pending = b""
            self.sock.sendall(data)

    def stream(self, data: bytes) -> None:
        """Send without blocking; skip (not queue) when the client reads slowly."""
        with self.lock:
            try:
                if self.pending:
                    n = self.sock.send(self.pending, socket.MSG_DONTWAIT)
                    self.pending = self.pending[n:]
                    if self.pending:
                        self.skipped += 1
                        return
                n = self.sock.send(data, socket.MSG_DONTWAIT)
                self.pending = data[n:]
                self.sent += 1
            except BlockingIOError:
                self.skipped += 1
            except OSError:
                self.started = False


class MockURController:
    """Start with `start()` (or a `with` block); ports in `.ports` are the bound ones."""

    def __init__(self, backend: Robot, config: MockConfig | None = None, ik: IK | None = None) -> None:
        self.backend = backend
        self.config = config or MockConfig()
        self.faults = Faults()
        self._ik: IK = ik or (lambda T, q: ur5e_dh.ik(T, q))
        self._lock = threading.RLock()
        self._state: RobotState = backend.state()
        self.robot_mode = RUNNING if self.config.powered else POWER_OFF
        self.safety_mode = SAFETY_NORMAL
        self._pending_mode: tuple[float, int] | None = None
        self._protective_since = 0.0
        self.program: ProgramEmulator | None = None
        self.ur_rtde: UrRtdeControl | None = None  # ur_rtde's control script, when that runs
        self.program_name = "<unnamed>"
        self.loaded_urp: str | None = None
        self.scripts: list[str] = []
        self._inputs: dict[str, object] = {name: _default(t) for name, t in rp.INPUT_TYPES.items()}
        self._outputs_regs: dict[str, object] = {}
        self.io = OutputIO()
        self._io_fields = self.io.fields()
        # Whole input packages, applied in order once due (masks act per package).
        self._input_queue: collections.deque[tuple[float, dict[str, object]]] = collections.deque()
        self._input_written: dict[str, float] = {}  # when each input was last written (watchdogs)
        self._held_inputs: dict[str, int] = {}
        self._rtde_conns: dict[int, _RTDEConnection] = {}
        self._next_conn = 1
        self._snapshots: collections.deque[tuple[float, collections.abc.Mapping[str, object]]] = collections.deque()
        self._snapshot: collections.abc.Mapping[str, object] = {}
        self._q_cmd = self._state.q.copy()
        self._prev_tcp = self._state.tcp.copy()
        self._tick = 0
        self._t0 = time.monotonic()
        self._running = False
        self._thread: threading.Thread | None = None
        self.cycle_overruns = 0
        self._lost_cycles = 0
        # Measured for benchmarks (`stats()`): how late each cycle started, and how long an RTDE input
        # package waited between arriving and the cycle that applied it.
        self.cycle_lateness = Histogram()
        self.input_delay = Histogram()
        self._cycles_run = 0
        self._last_streamed: float | None = None
        self._servo_cycles_total = 0
        self._stale_total = 0
        self._missed_total = 0
        self._longest_stale = 0
        self._halts_total: dict[str, int] = {}
        self.gripper = GripperEmulator(backend)
        host, ports = self.config.host, self.config.ports
        self._servers = {
            "rtde": TcpServer("rtde", host, ports.rtde, self._serve_rtde),
            "dashboard": TcpServer("dashboard", host, ports.dashboard, self._serve_dashboard),
            "primary": TcpServer("primary", host, ports.primary, self._serve_script),
            "secondary": TcpServer("secondary", host, ports.secondary, self._serve_script),
            "realtime": TcpServer("realtime", host, ports.realtime, self._serve_script),
            "gripper": TcpServer("gripper", host, ports.gripper, self.gripper.serve),
        }
        self._update_snapshot()

    # -- lifecycle -----------------------------------------------------------------------------

    def start(self) -> MockURController:
        started = []
        try:
            for server in self._servers.values():
                server.start()
                started.append(server)
        except OSError:
            for s in started:
                s.close()
            raise
        self._running = True
        self._thread = threading.Thread(target=self._control_loop, name="mock-ur-control", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        for server in self._servers.values():
            server.close()

    def __enter__(self) -> MockURController:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def ports(self) -> MockPorts:
        s = self._servers
        return MockPorts(s["rtde"].port, s["dashboard"].port, s["primary"].port, s["secondary"].port,
                         s["realtime"].port, s["gripper"].port)

    @property
    def period(self) -> float:
        return 1.0 / self.frequency

    @property
    def frequency(self) -> float:
        f = self.config.frequency
        return float(f) if f else (500.0 if self.config.version[0] >= 5 else 125.0)

    # -- fault injection -----------------------------------------------------------------------

    def trigger_protective_stop(self) -> None:
        with self._lock:
            self.safety_mode = SAFETY_PROTECTIVE_STOP
            self._protective_since = time.monotonic()
            self._brake_programs(self.config.protective_decel)
            self._stop_program("protective stop")

    def trigger_emergency_stop(self) -> None:
        """The e-stop button: brake hard, stop the program, the gripper answers `?`."""
        with self._lock:
            self.safety_mode = SAFETY_ROBOT_EMERGENCY_STOP
            self._brake_programs(self.config.protective_decel)
            self._stop_program("emergency stop")
            self.gripper.estopped = True

    def _brake_programs(self, decel: float) -> None:
        if self.program is not None:
            self.program.protective_stop(decel)
        if self.ur_rtde is not None:
            self.ur_rtde.protective_stop(decel)

    def release_emergency_stop(self) -> None:
        """Button released; as on a real arm the brakes stay on until power on + brake release."""
        with self._lock:
            self.safety_mode = SAFETY_NORMAL
            self.robot_mode = IDLE
            self.gripper.estopped = False

    def drop_connections(self, *names: str, keep: frozenset[int] = frozenset()) -> None:
        """Close every client connection on the named ports (rtde, dashboard, primary, secondary,
        realtime, gripper; all when none are named), but those from client ports in `keep`; the
        servers keep listening."""
        unknown = set(names) - set(self._servers)
        if unknown:
            raise ValueError(f"unknown ports {sorted(unknown)}")
        for name, server in self._servers.items():
            if not names or name in names:
                server.drop_clients(keep)

    # -- observation for tests -----------------------------------------------------------------
    def stats(self) -> dict[str, object]:
        """What this controller measured of its own timing and of its client's (benchmarks)."""
        prog = self.program
        return {
            "frequency": self.frequency, "cycles": self._cycles_run, "overruns": self.cycle_overruns,
            "cycle_lateness_ms": self.cycle_lateness.summary(),
            "input_delay_ms": self.input_delay.summary(),
            # Cycles our control program began while servoing, those without a fresh target from the
            # client, and those of them where the client had had at least half a period since the last
            # state package (the others are the mock's own lateness), over every program this mock ran.
            "servo_cycles": self._servo_cycles_total + (prog.servo_cycles if prog else 0),
            "stale_servo_cycles": self._stale_total + (prog.stale_servo_cycles if prog else 0),
            "missed_servo_cycles": self._missed_total + (prog.missed_servo_cycles if prog else 0),
            "longest_stale_run": max(self._longest_stale, prog.longest_stale_run if prog else 0),
            "halts": _merged(self._halts_total, prog.halts if prog else {}),
        }


    def robot_state(self) -> RobotState:
        with self._lock:
            return self._state

    @property
    def program_running(self) -> bool:
        return (self.program is not None or self.ur_rtde is not None) and self._program_playing

    _program_playing = False

    # -- the 500 Hz loop -----------------------------------------------------------------------

    def _control_loop(self) -> None:
        period = self.period
        next_t = time.monotonic()
        while self._running:
            self.cycle_lateness.add(max(0.0, time.monotonic() - next_t))
            try:
                self._cycle()
            except Exception:
                log.exception("mock controller cycle failed")
            self._cycles_run += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -period:
                # Late by more than a cycle: drop the lost cycles (a real controller never is).
                lost = int(-delay / period)
                self.cycle_overruns += lost
                self._lost_cycles += lost
                next_t = time.monotonic()
                time.sleep(0)  # let the RTDE threads take in what arrived while this one was late

    def _cycle(self) -> None:
        now = time.monotonic()
        with self._lock:
            self._apply_inputs(now)
            self._advance_modes(now)
            q_cmd = self._command(now)
            if q_cmd is not None:
                try:
                    self._drive(q_cmd)
                    self._q_cmd = q_cmd
                except (RobotError, ValueError) as exc:
                    # What a real controller does when a joint would leave its range.
                    log.warning("mock: backend refused a joint target (%s): protective stop", exc)
                    self.trigger_protective_stop()
            self.gripper.apply()
            self._prev_tcp = self._state.tcp
            self._state = self.backend.sync()
            if self.program is not None:  # the arm's motion, for a stop before the next cycle too
                self.program.observe(self._state.q, self._state.qd)
            self.gripper.step(self._state.gripper)
            self._tick += 1
            self._update_snapshot()
            snapshot = self._snapshot
            if self.faults.latency > 0:
                cutoff = now - self.faults.latency
                self._snapshots.append((now, snapshot))
                while len(self._snapshots) > 1 and self._snapshots[1][0] <= cutoff:
                    self._snapshots.popleft()
                snapshot = self._snapshots[0][1]
            else:
                self._snapshots.clear()
            conns = list(self._rtde_conns.values())
        if self.faults.stalled:
            return
        for conn in conns:
            if conn.started:
                self._stream_to(conn, snapshot)
        self._last_streamed = time.monotonic()

    def _stream_to(self, conn: _RTDEConnection, snapshot: collections.abc.Mapping[str, object]) -> None:
        """One client's due packages; a failure stops that client only, never the others."""
        try:
            for recipe, every in list(conn.outputs.values()):
                if self._tick % every == 0:
                    conn.stream(rp.pack_data(recipe, snapshot))
        except Exception:
            log.exception("mock RTDE: cannot stream to connection %d; stopping its stream", conn.id)
            conn.started = False

    def _apply_inputs(self, now: float) -> None:
        q = self._input_queue
        changed = False
        while q and q[0][0] <= now - self.faults.latency:
            arrived, package = q.popleft()
            self.input_delay.add(now - arrived)
            self._inputs.update(package)
            self._input_written.update(dict.fromkeys(package, now))
            self.io.apply(package, self._inputs)
            changed = True
        if changed:
            self._io_fields = self.io.fields()

    def _advance_modes(self, now: float) -> None:
        if self._pending_mode is not None and now >= self._pending_mode[0]:
            self.robot_mode = self._pending_mode[1]
            self._pending_mode = None

    def _drive(self, q: np.ndarray) -> None:
        """Send one cycle's joint target; our program's stopj trajectory exactly, where the backend
        can follow one (a real arm tracks stopj to within encoder counts; a soft simulated servo
        would trail it and creep to rest for hundreds of milliseconds)."""
        cmd = self.program.take_command() if self.program is not None else None
        brake = getattr(self.backend, "brake_along", None)
        if cmd is not None and cmd.qd is not None and brake is not None:
            brake(q, cmd.qd)
        else:
            self.backend.servo_joints(q)

    def _command(self, now: float) -> np.ndarray | None:
        """The joint target for this cycle, or None to leave the backend alone."""
        prog = self.program
        if self.robot_mode != RUNNING:
            return self._q_cmd  # brakes hold
        if self.ur_rtde is not None:
            return self._ur_rtde_command(self.ur_rtde, now)
        if prog is None:
            return self._q_cmd
        regs = prog.config.registers
        seq = int(self._inputs[f"input_int_register_{regs.seq}"])  # type: ignore[call-overload]
        mode = int(self._inputs[f"input_int_register_{regs.mode}"])  # type: ignore[call-overload]
        target = np.array([self._inputs[f"input_double_register_{i}"] for i in regs.targets], dtype=float)
        if not self._program_playing:
            return prog.hold(now).q  # finish a safety deceleration, then stay
        window = now - self._last_streamed if self._last_streamed is not None else None
        cmd = prog.step(seq, mode, target, lambda p, qn: self._ik(pose_to_matrix(p), qn), now, window)
        self._outputs_regs[f"output_int_register_{regs.state}"] = int(prog.state)
        self._outputs_regs[f"output_int_register_{regs.echo}"] = int(prog.echo)
        return cmd.q

    def _ur_rtde_command(self, script: UrRtdeControl, now: float) -> np.ndarray:
        """A cycle of ur_rtde's control script; it ends the program itself (stopScript, watchdog)."""
        if not self._program_playing:
            script.stop("program stopped")
        written = self._input_written.get(script.command_field, script.started_at)
        q = script.step(self._inputs, now, written, self._state.tcp)
        self._outputs_regs.update(script.outputs)
        if script.finished:
            self._stop_program(script.why)
        return q

    def _update_snapshot(self) -> None:
        st = self._state
        dt = self.period
        tcp_pose = matrix_to_pose(st.tcp)
        lin = (st.tcp[:3, 3] - self._prev_tcp[:3, 3]) / dt
        playing = self._program_playing
        powered = self.robot_mode in (IDLE, RUNNING)
        robot_bits = (1 if powered else 0) | (2 if playing else 0)
        safety_bits = (1 | (4 if self.safety_mode == SAFETY_PROTECTIVE_STOP else 0)
                       | (128 if self.safety_mode == SAFETY_ROBOT_EMERGENCY_STOP else 0))
        zeros6 = (0.0,) * 6
        dynamic: dict[str, object] = {
            # Controller time advances by exactly one period per cycle, as on a real controller.
            "timestamp": (self._tick + self._lost_cycles) * dt,
            "actual_q": tuple(st.q), "actual_qd": tuple(st.qd),
            "target_q": tuple(self._q_cmd), "target_qd": tuple(st.qd), "target_qdd": zeros6,
            "actual_TCP_pose": tuple(tcp_pose), "target_TCP_pose": tuple(tcp_pose),
            "actual_TCP_speed": (*lin, 0.0, 0.0, 0.0), "target_TCP_speed": (*lin, 0.0, 0.0, 0.0),
            "robot_mode": self.robot_mode, "safety_mode": self.safety_mode,
            "safety_status": self.safety_mode,
            "runtime_state": RUNTIME_PLAYING if playing else RUNTIME_STOPPED,
            "robot_status_bits": robot_bits, "safety_status_bits": safety_bits,
            "speed_scaling": 1.0, "target_speed_fraction": 1.0,
            "joint_mode": (253 if self.robot_mode == RUNNING else 229,) * 6,
            "joint_temperatures": (30.0,) * 6, "actual_main_voltage": 48.0,
            "actual_robot_voltage": 48.0 if powered else 0.0,
            "actual_joint_voltage": (48.0 if powered else 0.0,) * 6,
            "actual_execution_time": 0.2, "payload": 1.0, "tool_mode": 0,
            "control_step": self._tick + self._lost_cycles,
        }
        # Layers instead of one merged dict: a cycle only builds what changes.
        self._snapshot = collections.ChainMap(dynamic, self._io_fields, dict(self._outputs_regs),
                                              dict(self._inputs), _DEFAULT_OUTPUTS)

    # -- programs ------------------------------------------------------------------------------

    def _start_program(self, text: str) -> None:
        with self._lock:
            self.scripts.append(text)
            del self.scripts[:-20]
            if not self.config.remote_control:
                log.warning("mock: script rejected, not in remote control")
                return
            if self.faults.refuse_programs:
                log.info("mock: fault injection, program upload ignored")
                return
            stripped = text.lstrip()
            if stripped.startswith("sec "):
                return  # secondary programs run beside the main one; nothing to emulate
            if self.robot_mode != RUNNING or self.safety_mode != SAFETY_NORMAL:
                log.warning("mock: cannot start program, robot not running or not safe")
                return
            if self.ur_rtde is not None:
                self.ur_rtde.stop("replaced by another program")
            offset = ur_rtde_control.recognise(text)
            if offset is not None:
                self._start_ur_rtde(offset)
                return
            cfg = urscript.parse(text)
            if cfg is None:
                # A foreign program replaces ours; we do not emulate it, so it "ends" at once.
                self._stop_program("replaced by a foreign program")
                return
            cfg = replace(cfg)
            self.ur_rtde = None
            self._retire_program()
            self.program = ProgramEmulator(cfg, self._q_cmd)
            self.program_name = urscript.PROGRAM_NAME
            self._outputs_regs[f"output_int_register_{cfg.registers.state}"] = int(self.program.state)
            self._program_playing = True

    def _retire_program(self) -> None:
        """Keep the counts of a program being replaced (a reconnecting client uploads a new one)."""
        prog = self.program
        if prog is not None:
            self._servo_cycles_total += prog.servo_cycles
            self._stale_total += prog.stale_servo_cycles
            self._missed_total += prog.missed_servo_cycles
            self._longest_stale = max(self._longest_stale, prog.longest_stale_run)
            self._halts_total = _merged(self._halts_total, prog.halts)

    def _start_ur_rtde(self, offset: int) -> None:
        """ur_rtde's control script replaces whatever ran; the caller holds the lock."""
        self._retire_program()
        self.program = None
        self.ur_rtde = UrRtdeControl(offset, self._q_cmd, self._ik, self.period, time.monotonic())
        self.program_name = ur_rtde_control.PROGRAM_NAME
        self._outputs_regs.update(self.ur_rtde.outputs)
        self._program_playing = True
        log.info("mock: ur_rtde's control script started (registers from %d)", offset)

    def _stop_program(self, why: str) -> None:
        if self._program_playing:
            log.info("mock: program stopped (%s)", why)
            if self.program is not None and self.robot_mode == RUNNING:
                self.program.stop()  # a moving arm brakes at the program's stopj deceleration
        self._program_playing = False

    def _serve_script(self, sock: socket.socket) -> None:
        """Collect text; a program is complete at a top-level `end` line (or on disconnect)."""
        buf = ""
        sock.settimeout(None)
        while True:
            data = sock.recv(65536)
            if not data:
                break
            buf += data.decode("utf-8", "replace")
            while True:
                program, buf = _take_program(buf)
                if program is None:
                    break
                self._start_program(program)
        if buf.strip():
            self._start_program(buf)

    # -- RTDE server ---------------------------------------------------------------------------

    def _serve_rtde(self, sock: socket.socket) -> None:
        # A small send buffer makes a slow reader visible within a second (then we skip).
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 32768)
        with self._lock:
            conn = _RTDEConnection(sock, self._next_conn)
            self._next_conn += 1
            self._rtde_conns[conn.id] = conn
        parser = rp.PacketParser()
        try:
            while True:
                data = sock.recv(65536)
                if not data:
                    return
                for pkt in parser.feed(data):
                    self._handle_rtde(conn, pkt)
        except rp.RTDEProtocolError as exc:
            log.warning("mock RTDE: closing connection %d on protocol error: %s", conn.id, exc)
        finally:
            with self._lock:
                conn.started = False
                self._rtde_conns.pop(conn.id, None)
                for name in [n for n, c in self._held_inputs.items() if c == conn.id]:
                    del self._held_inputs[name]

    def _handle_rtde(self, conn: _RTDEConnection, pkt: rp.Packet) -> None:
        t = pkt.ptype
        if t == rp.REQUEST_PROTOCOL_VERSION:
            version = rp.unpack_version_request(pkt.payload)
            ok = version == rp.PROTOCOL_VERSION
            if ok:
                conn.version = version
            conn.reply(rp.pack_packet(t, bytes([1 if ok else 0])))
        elif t == rp.GET_URCONTROL_VERSION:
            conn.reply(rp.pack_controller_version(*self.config.version))
        elif t == rp.CONTROL_PACKAGE_SETUP_OUTPUTS:
            freq, names = rp.unpack_setup_outputs_request(pkt.payload)
            types = [rp.OUTPUT_TYPES.get(n, rp.NOT_FOUND) for n in names]
            max_f = self.frequency
            ok = names and rp.NOT_FOUND not in types and 0 < freq <= max_f
            rid = 0
            if ok and _recipe_slot_left(conn.outputs, conn.id, "output"):
                rid = len(conn.outputs) + 1
                every = max(1, round(max_f / freq))
                conn.outputs[rid] = (rp.Recipe(rid, tuple(names), tuple(types)), every)
            conn.reply(rp.pack_setup_reply(t, rid, types))
        elif t == rp.CONTROL_PACKAGE_SETUP_INPUTS:
            names = rp.split_names(pkt.payload)
            types = []
            with self._lock:
                for n in names:
                    typ = rp.INPUT_TYPES.get(n, rp.NOT_FOUND)
                    holder = self._held_inputs.get(n)
                    if typ != rp.NOT_FOUND and holder is not None and holder != conn.id:
                        typ = rp.IN_USE
                    if typ != rp.NOT_FOUND and self.config.fieldbus_lower_registers and _lower_register(n):
                        typ = rp.IN_USE
                    types.append(typ)
                ok = names and all(x not in (rp.NOT_FOUND, rp.IN_USE) for x in types)
                rid = 0
                if ok and _recipe_slot_left(conn.inputs, conn.id, "input"):
                    rid = len(conn.inputs) + 1
                    conn.inputs[rid] = rp.Recipe(rid, tuple(names), tuple(types))
                    for n in names:
                        self._held_inputs[n] = conn.id
            conn.reply(rp.pack_setup_reply(t, rid, types))
        elif t == rp.CONTROL_PACKAGE_START:
            ok = bool(conn.outputs) or bool(conn.inputs)
            conn.reply(rp.pack_packet(t, bytes([1 if ok else 0])))
            conn.started = ok and bool(conn.outputs)
        elif t == rp.CONTROL_PACKAGE_PAUSE:
            conn.started = False
            conn.reply(rp.pack_packet(t, bytes([1])))
        elif t == rp.DATA_PACKAGE:
            if not pkt.payload or pkt.payload[0] not in conn.inputs:
                raise rp.RTDEProtocolError("data package for an unknown input recipe")
            values = conn.inputs[pkt.payload[0]].unpack(pkt.payload)
            # The controller keeps the last finite value of a register written with a NaN or inf.
            package = {name: value for name, value in values.items() if _finite(value)}
            with self._lock:
                self._input_queue.append((time.monotonic(), package))
        elif t == rp.TEXT_MESSAGE:
            rp.unpack_text_message(pkt.payload)
        else:
            raise rp.RTDEProtocolError(f"unexpected packet type {t}")

    # -- dashboard -----------------------------------------------------------------------------

    def _serve_dashboard(self, sock: socket.socket) -> None:
        sock.sendall(b"Connected: Universal Robots Dashboard Server\n")
        f = sock.makefile("rb")
        try:
            for raw in f:
                cmd = raw.decode("utf-8", "replace").strip()
                if cmd in ("quit",):
                    sock.sendall(b"Disconnected\n")
                    return
                if cmd == "shutdown":
                    sock.sendall(b"Shutting down\n")
                    return
                sock.sendall((self.dashboard_reply(cmd) + "\n").encode("utf-8"))
        finally:
            f.close()

    def dashboard_reply(self, cmd: str) -> str:
        """The one-line reply to one dashboard command (and its effect on the controller)."""
        with self._lock:
            return dashboard_reply(self, cmd)


def _default(t: str) -> object:
    if t in rp.VECTOR_LENGTHS:
        return (0.0 if t.endswith("D") else 0,) * rp.VECTOR_LENGTHS[t]
    return {"DOUBLE": 0.0, "BOOL": False}.get(t, 0)


_DEFAULT_OUTPUTS: dict[str, object] = {
    **{name: _default(t) for name, t in rp.OUTPUT_TYPES.items()},
    # Fields whose zero would be implausible on a controller at rest.
    "target_gravity": (0.0, 0.0, -9.82),  # m/s^2 in the base frame, base mounted upright
    "target_execution_time": 0.2,
}


def _merged(a: dict[str, int], b: dict[str, int]) -> dict[str, int]:
    return {k: a.get(k, 0) + b.get(k, 0) for k in {*a, *b}}


def _finite(value: object) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, tuple):
        return all(_finite(v) for v in value)
    return True


def _recipe_slot_left(recipes: collections.abc.Sized, conn_id: int, kind: str) -> bool:
    """Ids are one byte and 0 means refused: the 256th recipe is answered 0 and not kept."""
    if len(recipes) < rp.MAX_RECIPE_ID:
        return True
    log.warning("mock RTDE: connection %d asked for a %s recipe beyond %d; refused",
                conn_id, kind, rp.MAX_RECIPE_ID)
    return False


def _lower_register(name: str) -> bool:
    for prefix in ("input_int_register_", "input_double_register_"):
        if name.startswith(prefix):
            return int(name[len(prefix):]) < 24
    return False


def _take_program(buf: str) -> tuple[str | None, str]:
    """Split one complete `def ...`/`sec ...` program (ending at a column-0 `end`) off `buf`."""
    lines = buf.splitlines(keepends=True)
    started = False
    for i, line in enumerate(lines):
        if not started:
            if line.startswith(("def ", "sec ")):
                started = True
            continue
        if line.rstrip("\r\n") == "end" and line.endswith("\n"):
            return "".join(lines[:i + 1]), "".join(lines[i + 1:])
    return None, buf
