"""A fault-injection port for a mock controller in another process (soaks, tests): one line in,
one line out, loopback only.

    protective_stop | emergency_stop | release_emergency_stop | drop_rtde | drop_gripper | drop_all
    gripper_fault [CODE] [sticky]

`gripper_fault` faults the Robotiq (FLT = CODE, 0x0E overcurrent by default; `sticky`: a reset
does not clear it). Each answers `ok` (or `error: ...`). A drop may name client ports to spare (`drop_rtde keep 41234`:
the soak's own observer keeps watching). A real controller has no such port; `sgdapp mock-ur
--fault-port N` opens it, so a soak can hit the mock the way the world hits a controller while
the app under test runs in a process of its own.
"""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Callable

from sgdapp.drivers.mock_ur.controller import MockURController
from sgdapp.drivers.mock_ur.net import TcpServer


class FaultPort:
    def __init__(self, mock: MockURController, host: str = "127.0.0.1", port: int = 0) -> None:
        self._actions: dict[str, Callable[[], None]] = {
            "protective_stop": mock.trigger_protective_stop,
            "emergency_stop": mock.trigger_emergency_stop,
            "release_emergency_stop": mock.release_emergency_stop,
        }
        self._drops: dict[str, tuple[str, ...]] = {"drop_rtde": ("rtde",), "drop_gripper": ("gripper",),
                                                   "drop_all": ()}
        self._mock = mock
        self.server = TcpServer("faults", host, port, self._serve)

    @property
    def port(self) -> int:
        return self.server.port

    def start(self) -> FaultPort:
        self.server.start()
        return self

    def close(self) -> None:
        self.server.close()

    def _serve(self, sock: socket.socket) -> None:
        with sock.makefile("rb") as f:
            for raw in f:
                reply = self._run(raw.decode("ascii", "replace").split())
                with contextlib.suppress(OSError):
                    sock.sendall((reply + "\n").encode("ascii", "replace"))


    def _run(self, words: list[str]) -> str:
        if not words:
            return "error: empty command"
        cmd, rest = words[0], words[1:]
        try:
            if cmd in self._actions and not rest:
                self._actions[cmd]()
                return "ok"
            if cmd == "gripper_fault" and len(rest) <= 2 and set(rest[1:]) <= {"sticky"}:
                code = int(rest[0], 0) if rest and rest[0] != "sticky" else 0x0E
                self._mock.gripper.fault(code, sticky="sticky" in rest)
                return "ok"
            if cmd in self._drops and (not rest or rest[0] == "keep"):
                keep = frozenset(int(p) for p in rest[1:])
                self._mock.drop_connections(*self._drops[cmd], keep=keep)
                return "ok"
        except (ValueError, RuntimeError) as exc:
            return f"error: {exc}"
        known = ", ".join([*self._actions, *self._drops, "gripper_fault"])
        return f"error: unknown fault {' '.join(words)[:60]!r}; known: {known}"


def inject(port: int, fault: str, host: str = "127.0.0.1", timeout: float = 5.0) -> str:
    """Send one fault to a mock's fault port; returns its reply line."""
    with socket.create_connection((host, port), timeout=timeout) as s:
        s.sendall((fault + "\n").encode("ascii"))
        return s.makefile("rb").readline().decode("ascii", "replace").strip()
