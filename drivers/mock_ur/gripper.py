"""The Robotiq 2F-85 URCap socket of the mock controller, in front of the backend's gripper.

Replies are the exact strings real clients expect (`ack` without a newline, `VAR n\n`). A move
ends at the destination (OBJ 3) or, when the fingers stall short of it, with contact (OBJ 2
closing, 1 opening). Requests are queued and handed to the backend on the control thread.

A fault (`fault(code)`, e.g. 0x0E overcurrent) is what a real 2F-85 does on one: `FLT` reports the
code, the fingers stop where they are and moves are ignored until a reset (a rising edge of `ACT`:
`SET ACT 0`, then `SET ACT 1`) clears it, unless the fault is sticky (a hardware fault that a
reset does not cure).
"""

from __future__ import annotations

import socket
import threading
import time

from sgdapp.drivers.interfaces import Robot


class GripperEmulator:
    """The Robotiq URCap socket in front of the backend's gripper."""

    def __init__(self, backend: Robot) -> None:
        self.backend = backend
        self._lock = threading.Lock()
        self.vars = {"ACT": 0, "GTO": 0, "ATR": 0, "ADR": 0, "FOR": 0, "SPE": 0, "POS": 0,
                     "STA": 0, "PRE": 0, "OBJ": 0, "FLT": 0}
        self._activate_at: float | None = None
        self._moving = False
        self._last = 0.0
        self._still = 0
        self._requested = 0
        self._command: tuple[float, float, float] | None = None
        self._hold = False  # a fault stopped the fingers: hand the backend a stop at their position
        self.estopped = False
        self._sticky = False

    def fault(self, code: int = 0x0E, sticky: bool = False) -> None:
        """Fault the gripper: `FLT` = code, the fingers stop, moves are ignored until a reset."""
        if not 0x08 <= code <= 0x0F:
            raise ValueError(f"gripper fault code {code:#04x}: a major fault is 0x08..0x0F")
        with self._lock:
            self.vars["FLT"] = code
            self._sticky = sticky
            self._moving = False
            self._command = None
            self._hold = True

    @property
    def faulted(self) -> bool:
        with self._lock:
            return self.vars["FLT"] != 0

    def apply(self) -> None:
        """Hand a pending move to the backend (on the control thread: backends are not thread-safe)."""
        with self._lock:
            cmd, self._command = self._command, None
            if self._hold:
                self._hold = False
                cmd = (self._last, 1.0, 1.0)  # stop where the fingers are
        if cmd is not None:
            self.backend.set_gripper(*cmd)

    def step(self, gripper: float) -> None:
        with self._lock:
            now = time.monotonic()
            if self._activate_at is not None and now >= self._activate_at:
                self.vars["STA"] = 3
                self._activate_at = None
            g = float(gripper)
            self.vars["POS"] = round(min(1.0, max(0.0, g)) * 255)
            if self._moving:
                goal = self._requested / 255.0
                if self.vars["POS"] == self._requested:
                    self.vars["OBJ"] = 3
                    self._moving = False
                elif abs(g - self._last) < 1e-6:
                    self._still += 1
                    if self._still > 10:  # stopped: at the goal (within 2 counts) or on an object
                        near = abs(g - goal) < 2.0 / 255
                        self.vars["OBJ"] = 3 if near else (2 if goal > g else 1)
                        self._moving = False
                else:
                    self._still = 0
            self._last = g

    def reply(self, line: str) -> bytes:
        parts = line.split()
        if not parts:
            return b""
        with self._lock:
            if parts[0] == "GET" and len(parts) == 2:
                name = parts[1]
                if name not in self.vars:
                    return f"{name} ?\n".encode()
                if self.estopped:
                    return f"{name} ?\n".encode()
                return f"{name} {self.vars[name]}\n".encode()
            if parts[0] == "SET" and len(parts) >= 3 and len(parts) % 2 == 1:
                pairs = list(zip(parts[1::2], parts[2::2], strict=True))
                try:
                    values = {k: max(0, min(255, int(v))) for k, v in pairs}
                except ValueError:
                    return b"ack"
                rising = values.get("ACT") == 1 and self.vars["ACT"] == 0
                for k, v in values.items():
                    if k in self.vars and k not in ("STA", "OBJ", "FLT", "PRE", "POS"):
                        self.vars[k] = v
                if rising and not self._sticky:
                    self.vars["FLT"] = 0  # a reset clears a fault
                if "ACT" in values:
                    if values["ACT"] == 0:
                        self.vars["STA"] = 0
                        self._activate_at = None
                    elif self.vars["STA"] != 3:
                        self.vars["STA"] = 1
                        self._activate_at = time.monotonic() + 0.05
                if "POS" in values:
                    self._requested = values["POS"]
                    self.vars["PRE"] = values["POS"]
                if values.get("GTO") == 1 and self.vars["STA"] == 3 and not self.vars["FLT"]:
                    self.vars["OBJ"] = 0
                    self._moving = True
                    self._still = 0
                    self._command = (self._requested / 255.0, self.vars["SPE"] / 255.0,
                                     self.vars["FOR"] / 255.0)
                return b"ack"
        return b"ack"

    def serve(self, sock: socket.socket) -> None:
        f = sock.makefile("rb")
        try:
            for raw in f:
                out = self.reply(raw.decode("ascii", "replace").strip())
                if out:
                    sock.sendall(out)
        finally:
            f.close()
