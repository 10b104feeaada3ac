"""Dashboard server client (TCP 29999): power, brakes, program control, safety recovery.

One command line out, exactly one reply line back. Commands are fixed strings chosen here; the
only caller-supplied text (`load`) is checked to be a plain program file name.
"""

from __future__ import annotations

import re
import socket
import threading
from dataclasses import dataclass

from sgdapp.drivers.interfaces import RobotError

GREETING = "Connected: Universal Robots Dashboard Server"


class DashboardError(RobotError):
    """The dashboard server is unreachable or refused a command."""


@dataclass(frozen=True)
class DashboardConfig:
    host: str = "127.0.0.1"
    port: int = 29999
    timeout: float = 2.0


# Guided recovery after a protective stop, in the order the app should offer it.
PROTECTIVE_STOP_RECOVERY = (
    "Check why the arm stopped (collision, payload, speed) and clear the workspace.",
    "Close the safety pop-up on the teach pendant (or let the app send 'close safety popup').",
    "Unlock the protective stop (at least 5 s after it happened).",
    "Restart the control program; the app re-uploads it.",
)


class DashboardClient:
    """A blocking, thread-safe dashboard connection."""

    def __init__(self, config: DashboardConfig = DashboardConfig()) -> None:
        self.config = config
        self._sock: socket.socket | None = None
        self._file = None
        self._lock = threading.Lock()

    def connect(self) -> None:
        cfg = self.config
        try:
            sock = socket.create_connection((cfg.host, cfg.port), timeout=cfg.timeout)
        except ConnectionRefusedError as exc:
            raise DashboardError(f"dashboard {cfg.host}:{cfg.port} refused the connection") from exc
        except OSError as exc:
            raise DashboardError(f"cannot reach dashboard at {cfg.host}:{cfg.port}: {exc}") from exc
        sock.settimeout(cfg.timeout)
        self._sock = sock
        self._file = sock.makefile("rb")
        greeting = self._readline()
        if not greeting.startswith(GREETING):
            self.close()
            raise DashboardError(f"not a UR dashboard server (greeting {greeting!r})")

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def __enter__(self) -> DashboardClient:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _readline(self) -> str:
        assert self._file is not None
        try:
            line = self._file.readline()
        except OSError as exc:
            raise DashboardError(f"dashboard connection failed: {exc}") from exc
        if not line:
            raise DashboardError("dashboard closed the connection")
        return line.decode("utf-8", "replace").rstrip("\r\n")

    def command(self, text: str) -> str:
        """Send one command line and return its reply line."""
        if "\n" in text or "\r" in text:
            raise ValueError("dashboard commands are single lines")
        with self._lock:
            if self._sock is None:
                self.connect()
            assert self._sock is not None
            try:
                self._sock.sendall(text.encode("ascii") + b"\n")
            except OSError as exc:
                raise DashboardError(f"dashboard send failed: {exc}") from exc
            return self._readline()

    def _expect(self, text: str, prefix: str) -> str:
        reply = self.command(text)
        if not reply.startswith(prefix):
            raise DashboardError(f"dashboard refused {text!r}: {reply}")
        return reply

    # -- commands ------------------------------------------------------------------------------

    def power_on(self) -> None:
        self._expect("power on", "Powering on")

    def power_off(self) -> None:
        self._expect("power off", "Powering off")

    def brake_release(self) -> None:
        self._expect("brake release", "Brake releasing")

    def play(self) -> None:
        self._expect("play", "Starting program")

    def stop(self) -> None:
        self._expect("stop", "Stopped")

    def pause(self) -> None:
        self._expect("pause", "Pausing program")

    def load(self, program: str) -> None:
        if not re.fullmatch(r"[A-Za-z0-9_./-]{1,200}\.urp", program) or ".." in program:
            raise ValueError(f"not a plain .urp file name: {program!r}")
        self._expect(f"load {program}", "Loading program")

    def robot_mode(self) -> str:
        return self._expect("robotmode", "Robotmode: ").split(": ", 1)[1].strip()

    def safety_mode(self) -> str:
        return self._expect("safetymode", "Safetymode: ").split(": ", 1)[1].strip()

    def safety_status(self) -> str:
        return self._expect("safetystatus", "Safetystatus: ").split(": ", 1)[1].strip()

    def running(self) -> bool:
        return self._expect("running", "Program running: ").endswith("true")

    def program_state(self) -> str:
        return self.command("programState")

    def polyscope_version(self) -> str:
        return self._expect("PolyscopeVersion", "URSoftware")

    def is_in_remote_control(self) -> bool:
        reply = self.command("is in remote control").strip().lower()
        if reply not in ("true", "false"):
            raise DashboardError(f"unexpected remote-control reply: {reply!r}")
        return reply == "true"

    def unlock_protective_stop(self) -> None:
        self._expect("unlock protective stop", "Protective stop releasing")

    def close_safety_popup(self) -> None:
        self._expect("close safety popup", "closing safety popup")

    def close_popup(self) -> None:
        self._expect("close popup", "closing popup")
