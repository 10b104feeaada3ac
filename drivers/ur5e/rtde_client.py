"""A socket-level RTDE v2 client: negotiation, recipes, a reader thread, input writes.

Our own implementation (no RTDE library) so that every byte the app sends a controller is ours
and is exercised against the mock controller in tests. The reader thread keeps only the latest
state (a slow consumer skips packets, as the controller does) and wakes `wait_for_update`.

Without the reader thread (`RTDEConfig.reader_thread=False`, the servo process's choice) the
caller's own `wait_for_update`/`poll_update` read the socket: one thread, one wake-up per cycle
instead of two, and no hand-over of the GIL between a reader and the loop.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NoReturn

import numpy as np
from sgdapp.drivers.interfaces import RobotError
from sgdapp.drivers.ur5e import rtde_protocol as rp

log = logging.getLogger(__name__)

SUPPORTED_MAJOR = (3, 5)  # CB3 and e-Series


class RTDEError(RobotError):
    """The RTDE connection failed or the controller refused a request."""


class RTDEConnectionError(RTDEError):
    """Could not reach the controller, or the connection was lost."""


# Outputs the driver needs, in a fixed order.
STATE_OUTPUTS: tuple[str, ...] = (
    "timestamp", "actual_q", "actual_qd", "target_q", "actual_TCP_pose", "actual_TCP_speed",
    "robot_mode", "safety_mode", "runtime_state", "robot_status_bits", "safety_status_bits",
    "speed_scaling",
)


@dataclass(frozen=True)
class ControllerState:
    """One typed RTDE state package, plus when we received it (local monotonic seconds)."""

    timestamp: float
    actual_q: np.ndarray
    actual_qd: np.ndarray
    target_q: np.ndarray
    actual_tcp_pose: np.ndarray  # x, y, z, rx, ry, rz (axis-angle)
    actual_tcp_speed: np.ndarray
    robot_mode: int
    safety_mode: int
    runtime_state: int
    robot_status_bits: int
    safety_status_bits: int
    speed_scaling: float
    received: float
    extra: dict[str, object] = field(default_factory=dict)

    @property
    def protective_stop(self) -> bool:
        return self.safety_mode == 3 or bool(self.safety_status_bits & (1 << 2))

    @property
    def emergency_stop(self) -> bool:
        return self.safety_mode in (6, 7) or bool(self.safety_status_bits & (1 << 7))

    @staticmethod
    def from_values(values: dict[str, object], received: float) -> ControllerState:
        known = set(STATE_OUTPUTS)

        def vec(name: str) -> np.ndarray:
            return np.asarray(values[name], dtype=np.float64)

        return ControllerState(
            timestamp=float(values["timestamp"]),  # type: ignore[arg-type]
            actual_q=vec("actual_q"), actual_qd=vec("actual_qd"), target_q=vec("target_q"),
            actual_tcp_pose=vec("actual_TCP_pose"), actual_tcp_speed=vec("actual_TCP_speed"),
            robot_mode=int(values["robot_mode"]),  # type: ignore[call-overload]
            safety_mode=int(values["safety_mode"]),  # type: ignore[call-overload]
            runtime_state=int(values["runtime_state"]),  # type: ignore[call-overload]
            robot_status_bits=int(values["robot_status_bits"]),  # type: ignore[call-overload]
            safety_status_bits=int(values["safety_status_bits"]),  # type: ignore[call-overload]
            speed_scaling=float(values["speed_scaling"]),  # type: ignore[arg-type]
            received=received,
            extra={k: v for k, v in values.items() if k not in known},
        )


@dataclass(frozen=True)
class RTDEConfig:
    host: str = "127.0.0.1"
    port: int = 30004
    frequency: float | None = None  # None: 500 Hz on e-Series, 125 Hz on CB3
    connect_timeout: float = 2.0
    reply_timeout: float = 2.0
    stream_timeout: float = 1.0  # no state package for this long = connection lost
    extra_outputs: tuple[str, ...] = ()
    reconnect_attempts: int = 3
    reconnect_backoff: float = 0.2  # s, doubled per attempt
    reader_thread: bool = True  # False: the caller's wait_for_update/poll_update read the socket


class RTDEClient:
    """One RTDE connection. Use `connect()`, `setup_inputs()`, `start()`, then read/write."""

    def __init__(self, config: RTDEConfig = RTDEConfig()) -> None:
        self.config = config
        self._sock: socket.socket | None = None
        self._parser = rp.PacketParser()
        self._send_lock = threading.Lock()
        self._cond = threading.Condition()
        self._latest: ControllerState | None = None
        self._count = 0
        self._reader: threading.Thread | None = None
        self._running = False
        self._error: BaseException | None = None
        self._output_recipe: rp.Recipe | None = None
        self._input_recipes: list[tuple[rp.Recipe, dict[str, object]]] = []
        self.controller_version: tuple[int, int, int, int] | None = None
        self.frequency = 0.0
        self.messages: list[tuple[str, str, int]] = []

    # -- connection ----------------------------------------------------------------------------

    def connect(self) -> None:
        """Open the socket, negotiate protocol 2 and read the controller version."""
        cfg = self.config
        try:
            sock = socket.create_connection((cfg.host, cfg.port), timeout=cfg.connect_timeout)
        except ConnectionRefusedError as exc:
            raise RTDEConnectionError(
                f"RTDE port {cfg.host}:{cfg.port} refused the connection "
                "(is the controller running and RTDE enabled?)") from exc
        except (TimeoutError, socket.gaierror, OSError) as exc:
            raise RTDEConnectionError(f"cannot reach RTDE at {cfg.host}:{cfg.port}: {exc}") from exc
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(cfg.reply_timeout)
        self._sock = sock
        self._parser = rp.PacketParser()
        try:
            reply = self._request(rp.pack_version_request(rp.PROTOCOL_VERSION), rp.REQUEST_PROTOCOL_VERSION)
            if not rp.unpack_uint8(reply, "protocol version reply"):
                raise RTDEError("controller refused RTDE protocol version 2 (controller too old?)")
            reply = self._request(rp.pack_packet(rp.GET_URCONTROL_VERSION), rp.GET_URCONTROL_VERSION)
            version = rp.unpack_controller_version(reply)
            if version[0] not in SUPPORTED_MAJOR:
                raise RTDEError(f"unsupported controller version {'.'.join(map(str, version))} "
                                f"(supported: major {SUPPORTED_MAJOR})")
            self.controller_version = version
            self.frequency = float(cfg.frequency or (500.0 if version[0] >= 5 else 125.0))
            names = list(STATE_OUTPUTS) + [n for n in cfg.extra_outputs if n not in STATE_OUTPUTS]
            reply = self._request(rp.pack_setup_outputs(self.frequency, names),
                                  rp.CONTROL_PACKAGE_SETUP_OUTPUTS)
            rid, types = rp.unpack_setup_reply(reply)
            bad = [n for n, t in zip(names, types, strict=False) if t in (rp.NOT_FOUND, rp.IN_USE)]
            if bad or len(types) != len(names) or rid == 0:
                raise RTDEError(f"controller rejected output recipe: {bad or types}")
            self._output_recipe = rp.Recipe(rid, tuple(names), tuple(types))
        except rp.RTDEProtocolError as exc:
            self._close_socket()
            raise RTDEError(f"RTDE protocol error during set-up: {exc}") from exc
        except BaseException:
            self._close_socket()
            raise

    def setup_inputs(self, names: Sequence[str], initial: dict[str, object] | None = None) -> int:
        """Register an input recipe; returns its index for `send`. Call before `start()`."""
        reply = self._request(rp.pack_setup_inputs(names), rp.CONTROL_PACKAGE_SETUP_INPUTS)
        rid, types = rp.unpack_setup_reply(reply)
        if rid == 0 or len(types) != len(names) or any(t in (rp.NOT_FOUND, rp.IN_USE) for t in types):
            held = [n for n, t in zip(names, types, strict=False) if t == rp.IN_USE]
            if held:
                raise RTDEError(f"input registers already in use by another client: {held}")
            raise RTDEError(f"controller rejected input recipe {list(names)}: {types}")
        recipe = rp.Recipe(rid, tuple(names), tuple(types))
        values = {n: (0.0 if t == "DOUBLE" else 0) for n, t in zip(names, types, strict=True)}
        values.update(initial or {})
        self._input_recipes.append((recipe, values))
        return len(self._input_recipes) - 1

    def start(self) -> None:
        """Ask for the output stream and start the reader thread."""
        reply = self._request(rp.pack_packet(rp.CONTROL_PACKAGE_START), rp.CONTROL_PACKAGE_START)
        if not rp.unpack_uint8(reply, "start reply"):
            raise RTDEError("controller refused to start RTDE streaming")
        assert self._sock is not None
        self._sock.settimeout(self.config.stream_timeout)
        self._running = True
        self._error = None
        if self.config.reader_thread:
            self._reader = threading.Thread(target=self._read_loop, name="rtde-reader", daemon=True)
            self._reader.start()
        self.wait_for_update(timeout=self.config.stream_timeout)

    def close(self) -> None:
        """Pause the stream (politely), stop the reader and close the socket."""
        if self._sock is None:
            return
        if self._running:
            self._running = False
            with contextlib.suppress(RTDEError):
                self._send_raw(rp.pack_packet(rp.CONTROL_PACKAGE_PAUSE))
            if self._reader is not None and self._reader is not threading.current_thread():
                self._reader.join(timeout=self.config.stream_timeout + 0.5)
        self._close_socket()

    def reconnect(self) -> None:
        """Reconnect with exponential backoff, re-creating the same recipes."""
        inputs = [(r.names, dict(v)) for r, v in self._input_recipes]
        self.close()
        delay = self.config.reconnect_backoff
        last: Exception | None = None
        for attempt in range(max(1, self.config.reconnect_attempts)):
            if attempt:
                time.sleep(delay)
                delay *= 2
            try:
                self._input_recipes = []
                self.connect()
                for names, values in inputs:
                    self.setup_inputs(names, values)
                self.start()
                return
            except RTDEConnectionError as exc:
                last = exc
                log.warning("RTDE reconnect attempt %d failed: %s", attempt + 1, exc)
        raise RTDEConnectionError(f"RTDE reconnect failed after {self.config.reconnect_attempts} "
                                  f"attempts: {last}")

    def __enter__(self) -> RTDEClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def local_port(self) -> int:
        """This end's TCP port (how the controller side tells connections apart)."""
        if self._sock is None:
            raise RTDEConnectionError("RTDE client is not connected")
        return int(self._sock.getsockname()[1])

    def fileno(self) -> int:
        """The socket's descriptor, to wait on it together with other things (select)."""
        if self._sock is None:
            raise RTDEConnectionError("RTDE client is not connected")
        return self._sock.fileno()

    @property
    def connected(self) -> bool:
        return self._sock is not None and self._running and self._error is None

    # -- reading -------------------------------------------------------------------------------

    def latest(self) -> ControllerState:
        """The newest state; raises if the stream has died."""
        self._raise_if_failed()
        with self._cond:
            if self._latest is None:
                raise RTDEError("no RTDE state received yet")
            return self._latest

    def wait_for_update(self, timeout: float | None = None) -> ControllerState:
        """Block until a state newer than the current one arrives (one control cycle)."""
        timeout = self.config.stream_timeout if timeout is None else timeout
        if not self.config.reader_thread:
            return self._read_until_new(timeout)
        with self._cond:
            count = self._count
            ok = self._cond.wait_for(lambda: self._count != count or self._error is not None
                                     or not self._running, timeout)
        self._raise_if_failed()
        if not ok:
            raise RTDEConnectionError(f"no RTDE state for {timeout:.2f} s (stream stalled)")
        return self.latest()

    def poll_update(self) -> bool:
        """Without a reader thread: take whatever has arrived, without waiting; True when a newer
        state came with it."""
        if self.config.reader_thread:
            raise RTDEError("poll_update is for a client without a reader thread")
        count = self._count
        self._receive(None)
        return self._count != count

    def _read_until_new(self, timeout: float) -> ControllerState:
        """The reader thread's work, in the caller: receive until a newer data package is in.

        One recv takes every byte that has arrived, so a late caller gets the backlog at once and
        keeps its newest package (the older ones are skipped, as the controller skips for a slow
        reader).
        """
        count = self._count
        deadline = time.monotonic() + timeout
        while self._count == count:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise RTDEConnectionError(f"no RTDE state for {timeout:.2f} s (stream stalled)")
            self._receive(remaining)
            if not self._running:
                raise RTDEConnectionError("the controller paused the RTDE stream")
        return self.latest()

    def _receive(self, timeout: float | None) -> None:
        """One recv (None: without waiting) and its parse; a failed stream is failed for good."""
        self._raise_if_failed()
        sock = self._sock
        assert sock is not None
        try:
            if timeout is None:
                data = sock.recv(65536, socket.MSG_DONTWAIT)
            else:
                sock.settimeout(timeout)
                data = sock.recv(65536)
        except (BlockingIOError, TimeoutError):
            return
        except OSError as exc:
            self._fail(exc)
        if not data:
            self._fail(RTDEConnectionError("controller closed the connection"))
        try:
            self._consume(data)
        except rp.RTDEProtocolError as exc:
            self._fail(exc)

    def _fail(self, exc: BaseException) -> NoReturn:
        self._error = exc
        log.error("RTDE stream lost: %s", exc)
        raise RTDEConnectionError(f"RTDE connection lost: {exc}") from exc

    def _consume(self, data: bytes) -> None:
        """Parse received bytes: the newest data package becomes `latest`; messages are logged."""
        assert self._output_recipe is not None
        now = time.monotonic()
        newest: dict[str, object] | None = None
        for pkt in self._parser.feed(data):
            if pkt.ptype == rp.DATA_PACKAGE:
                newest = self._output_recipe.unpack(pkt.payload)
            elif pkt.ptype == rp.TEXT_MESSAGE:
                self._on_message(rp.unpack_text_message(pkt.payload))
            elif pkt.ptype == rp.CONTROL_PACKAGE_PAUSE:
                self._running = False
        if newest is not None:
            state = ControllerState.from_values(newest, now)
            with self._cond:
                self._latest = state
                self._count += 1
                self._cond.notify_all()

    @property
    def packets_received(self) -> int:
        return self._count

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise RTDEConnectionError(f"RTDE connection lost: {self._error}") from self._error
        if self._sock is None:
            raise RTDEConnectionError("RTDE client is not connected")

    def _read_loop(self) -> None:
        sock = self._sock
        assert sock is not None and self._output_recipe is not None
        try:
            while self._running:
                try:
                    data = sock.recv(65536)
                except TimeoutError as exc:
                    raise RTDEConnectionError(
                        f"no data for {self.config.stream_timeout:.2f} s") from exc
                if not data:
                    raise RTDEConnectionError("controller closed the connection")
                self._consume(data)  # a pause reply ends the loop (close() sent the pause)
        except (OSError, rp.RTDEProtocolError, RTDEError) as exc:
            if self._running:
                self._error = exc
                log.error("RTDE reader stopped: %s", exc)
        finally:
            with self._cond:
                self._cond.notify_all()

    def _on_message(self, msg: tuple[str, str, int]) -> None:
        self.messages.append(msg)
        del self.messages[:-100]
        level = {0: logging.ERROR, 1: logging.ERROR, 2: logging.WARNING}.get(msg[2], logging.INFO)
        log.log(level, "controller message from %s: %s", msg[1], msg[0])

    # -- writing -------------------------------------------------------------------------------

    def send(self, index: int, values: dict[str, object]) -> None:
        """Write the given fields of input recipe `index` (others keep their last values).

        The whole package is built (and validated) before a byte is sent, so a bad value never
        leaves half a package on the wire.
        """
        recipe, current = self._input_recipes[index]
        unknown = set(values) - set(recipe.names)
        if unknown:
            raise ValueError(f"fields not in input recipe: {sorted(unknown)}")
        merged = {**current, **values}
        packet = rp.pack_data(recipe, merged)
        self._raise_if_failed()
        self._send_raw(packet)
        current.update(values)

    def _send_raw(self, data: bytes) -> None:
        sock = self._sock
        if sock is None:
            raise RTDEConnectionError("RTDE client is not connected")
        with self._send_lock:
            try:
                sock.sendall(data)
            except OSError as exc:
                raise RTDEConnectionError(f"RTDE send failed: {exc}") from exc

    def _request(self, packet: bytes, reply_type: int) -> bytes:
        """Send one request and return the payload of its reply (text messages are logged)."""
        sock = self._sock
        if sock is None:
            raise RTDEConnectionError("RTDE client is not connected")
        self._send_raw(packet)
        deadline = time.monotonic() + self.config.reply_timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise RTDEError(f"no reply to RTDE request {chr(packet[2])!r}")
            sock.settimeout(remaining)
            try:
                data = sock.recv(65536)
            except TimeoutError as exc:
                raise RTDEError(f"no reply to RTDE request {chr(packet[2])!r} "
                                f"within {self.config.reply_timeout} s") from exc
            except OSError as exc:
                raise RTDEConnectionError(f"RTDE connection lost: {exc}") from exc
            if not data:
                raise RTDEConnectionError("controller closed the RTDE connection")
            try:
                for pkt in self._parser.feed(data):
                    if pkt.ptype == reply_type:
                        return pkt.payload
                    if pkt.ptype == rp.TEXT_MESSAGE:
                        self._on_message(rp.unpack_text_message(pkt.payload))
                    # Data packages before our reply are stale stream leftovers: drop them.
            except rp.RTDEProtocolError as exc:
                self._close_socket()
                raise RTDEError(f"RTDE protocol error from the controller: {exc}") from exc

    def _close_socket(self) -> None:
        sock, self._sock = self._sock, None
        self._running = False
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()

