"""Robotiq 2F-85 client over the URCap's socket (TCP 63352).

Positions, speeds and forces are [0, 1] at the API (0 open / 1 closed, like `RobotState`) and
0..255 on the wire. Every value is clamped and converted to an int before it is formatted, so
only `SET`/`GET` lines with known variable names and integers are ever sent.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

from sgdapp.drivers.interfaces import RobotError

log = logging.getLogger(__name__)

VARIABLES = frozenset({"ACT", "GTO", "ATR", "ADR", "FOR", "SPE", "POS", "STA", "PRE", "OBJ", "FLT"})


class GripperError(RobotError):
    """The gripper socket failed, or the gripper did not activate or move."""


# The 2F-85's major faults (its manual's gFLT): the fingers stop and moves are ignored until a
# reset, a rising edge of ACT. (0x05 and 0x07 are minor: a command before activation finished.)
MAJOR_FAULTS = {
    0x08: "maximum operating temperature exceeded",
    0x09: "no communication for at least 1 s",
    0x0A: "under the minimum operating voltage",
    0x0B: "automatic release in progress",
    0x0C: "internal processor fault",
    0x0D: "activation fault",
    0x0E: "overcurrent",
    0x0F: "automatic release completed",
}


class GripperFaultError(GripperError):
    """The gripper reports a major fault (`FLT`): its fingers stopped; the arm must stop too."""

    def __init__(self, code: int, message: str = "") -> None:
        self.code = int(code)
        what = MAJOR_FAULTS.get(self.code, "unknown fault")
        super().__init__(message or f"gripper fault {self.code:#04x} ({what}): the fingers stopped and the arm was "
                                    "stopped; clear the cause, then reset the gripper")


class ObjectStatus(IntEnum):
    MOVING = 0
    CONTACT_OPENING = 1
    CONTACT_CLOSING = 2
    AT_DESTINATION = 3


@dataclass(frozen=True)
class RobotiqConfig:
    host: str = "127.0.0.1"
    port: int = 63352
    timeout: float = 2.0
    activation_timeout: float = 5.0


def to_byte(value: float) -> int:
    """[0, 1] to 0..255 (NaN is refused, not guessed)."""
    v = float(value)
    if not math.isfinite(v):
        raise ValueError("gripper values must be finite")
    return round(min(1.0, max(0.0, v)) * 255)


def from_byte(value: int) -> float:
    return min(255, max(0, int(value))) / 255.0


class RobotiqGripper:
    def __init__(self, config: RobotiqConfig = RobotiqConfig()) -> None:
        self.config = config
        self._sock: socket.socket | None = None
        self._lock = threading.Lock()
        self._buf = b""

    def connect(self) -> None:
        cfg = self.config
        try:
            self._sock = socket.create_connection((cfg.host, cfg.port), timeout=cfg.timeout)
        except ConnectionRefusedError as exc:
            raise GripperError(f"gripper socket {cfg.host}:{cfg.port} refused the connection "
                               "(is the Robotiq URCap installed?)") from exc
        except OSError as exc:
            raise GripperError(f"cannot reach gripper at {cfg.host}:{cfg.port}: {exc}") from exc
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._buf = b""

    def __enter__(self) -> RobotiqGripper:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- wire ----------------------------------------------------------------------------------

    def _recv(self, until: bytes | None, exact: bytes | None = None) -> bytes:
        assert self._sock is not None
        while True:
            if exact is not None and self._buf.startswith(exact):
                self._buf = self._buf[len(exact):]
                return exact
            if until is not None and until in self._buf:
                line, self._buf = self._buf.split(until, 1)
                return line
            if exact is not None and len(self._buf) >= len(exact):
                raise GripperError(f"unexpected gripper reply {self._buf!r}")
            try:
                data = self._sock.recv(1024)
            except OSError as exc:
                self.close()  # the next call reconnects
                raise GripperError(f"gripper connection failed: {exc}") from exc
            if not data:
                self.close()
                raise GripperError("gripper closed the connection")
            self._buf += data

    def _send(self, data: bytes) -> None:
        assert self._sock is not None
        try:
            self._sock.sendall(data)
        except OSError as exc:
            self.close()
            raise GripperError(f"gripper connection failed: {exc}") from exc

    def set(self, **values: int) -> None:
        """`SET VAR n ...`; answers exactly `ack`."""
        parts = []
        for name, v in values.items():
            if name not in VARIABLES:
                raise ValueError(f"unknown gripper variable {name}")
            iv = int(v)
            if not 0 <= iv <= 255:
                raise ValueError(f"{name}={v} outside 0..255")
            parts.append(f"{name} {iv}")
        with self._lock:
            if self._sock is None:
                self.connect()
            assert self._sock is not None
            self._send(("SET " + " ".join(parts) + "\n").encode("ascii"))
            self._recv(None, exact=b"ack")

    def get(self, name: str) -> int:
        """`GET VAR` -> `VAR n`."""
        if name not in VARIABLES:
            raise ValueError(f"unknown gripper variable {name}")
        with self._lock:
            if self._sock is None:
                self.connect()
            assert self._sock is not None
            self._send(f"GET {name}\n".encode("ascii"))
            line = self._recv(b"\n").decode("ascii", "replace").strip()
        parts = line.split()
        if len(parts) != 2 or parts[0] != name:
            raise GripperError(f"unexpected gripper reply {line!r}")
        if parts[1] == "?":
            raise GripperError("gripper unavailable (emergency stop?)")
        try:
            return int(parts[1])
        except ValueError as exc:
            raise GripperError(f"unexpected gripper reply {line!r}") from exc

    # -- high level ----------------------------------------------------------------------------

    def activate(self) -> None:
        """Reset and activate; returns once the gripper reports STA 3."""
        if self.get("STA") == 3:
            return
        self.set(ACT=0)
        self.set(ACT=1)
        deadline = time.monotonic() + self.config.activation_timeout
        while self.get("STA") != 3:
            if time.monotonic() > deadline:
                raise GripperError("gripper did not activate (STA never reached 3)")
            time.sleep(0.01)

    def fault(self) -> int:
        """The major fault code `FLT` reports (0: none; minor codes read as 0)."""
        code = self.get("FLT")
        return code if code in MAJOR_FAULTS else 0

    def reset(self) -> None:
        """Clear a fault: a rising edge of ACT (deactivate, reactivate); raises GripperFaultError
        if the fault is still reported after the reactivation."""
        self.set(ACT=0)
        self.set(ACT=1)
        deadline = time.monotonic() + self.config.activation_timeout
        while self.get("STA") != 3:
            if time.monotonic() > deadline:
                raise GripperError("gripper did not reactivate after a reset (STA never reached 3)")
            time.sleep(0.01)
        code = self.fault()
        if code:
            raise GripperFaultError(code, f"gripper fault {code:#04x} ({MAJOR_FAULTS[code]}) persists after a "
                                          "reset: power-cycle the gripper or check its cabling")

    def move(self, position: float, speed: float = 1.0, force: float = 1.0) -> None:
        """Start a move; position 0 open .. 1 closed. Does not wait."""
        self.set(POS=to_byte(position), SPE=to_byte(speed), FOR=to_byte(force), GTO=1)

    def position(self) -> float:
        return from_byte(self.get("POS"))

    def object_status(self) -> ObjectStatus:
        return ObjectStatus(self.get("OBJ"))

    def wait(self, timeout: float = 3.0) -> ObjectStatus:
        """Block until the move ends (destination or contact)."""
        deadline = time.monotonic() + timeout
        time.sleep(0.02)  # let the requested position register before polling
        while True:
            status = self.object_status()
            if status != ObjectStatus.MOVING:
                return status
            if time.monotonic() > deadline:
                raise GripperError(f"gripper move did not finish within {timeout} s")
            time.sleep(0.01)


class GripperPoller:
    """The gripper's position, read by a thread every 20 ms, so reading it never waits on the socket.

    A robot's `state()` runs every control cycle; a socket round trip to the gripper there would
    cost the cycle its timing. A failing gripper (e-stop answers `?`, a lost socket) is retried
    every 0.5 s and the last position kept. Its fault register is read every `fault_every` polls
    (every 40 ms): a new major fault is kept in `fault` and handed to `on_fault` once (the robot stops
    the arm there, from this thread, whatever the control loop is busy with); `reset` clears it.
    """

    def __init__(self, gripper: RobotiqGripper, on_fault: Callable[[GripperFaultError], None] | None = None,
                 fault_every: int = 2) -> None:
        self.gripper = gripper
        self.position = 0.0
        self.on_fault = on_fault
        self.fault_every = fault_every
        self.fault: GripperFaultError | None = None
        self._closing = threading.Event()
        self._thread: threading.Thread | None = None
        self._fault_lock = threading.Lock()

    def start(self) -> None:
        """Connect, activate and read the position once; then poll from a thread."""
        self.gripper.connect()
        self.gripper.activate()
        self.position = self.gripper.position()
        self._thread = threading.Thread(target=self._run, name="gripper-poll", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        failing = False
        n = 0
        while not self._closing.wait(0.5 if failing else 0.02):
            try:
                self.position = self.gripper.position()
                n += 1
                if n % self.fault_every == 0:
                    self._check_fault(self.gripper.fault())
                failing = False
            except RobotError as exc:
                if not failing and not self._closing.is_set():
                    log.warning("gripper poll failed: %s", exc)
                failing = True

    def _check_fault(self, code: int) -> None:
        with self._fault_lock:
            if not code or self.fault is not None:
                return
            self.fault = err = GripperFaultError(code)
        log.warning("%s", err)
        if self.on_fault is not None:
            self.on_fault(err)

    def reset(self) -> None:
        """Reset the gripper (clearing a fault) and forget the fault; raises if it persists."""
        with self._fault_lock:
            self.gripper.reset()
            self.fault = None

    def close(self) -> None:
        self._closing.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        self.gripper.close()
