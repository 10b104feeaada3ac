"""What the app and its servo process share: the configuration, the messages, and errors as data.

Messages are tuples of plain values (str, int, float, lists, the frozen config dataclasses) over a
`multiprocessing` pipe between two processes of this program; nothing is read from a file. An
error crosses as (module, class name, message) and is rebuilt in the app as the same class when
that class is one of the drivers' RobotErrors, so a caller catches `ControlProgramError`,
`ProtectiveStopError` (with its recovery steps) or `RTDEConnectionError` exactly as it would from
the in-process driver.
"""

from __future__ import annotations

import contextlib
import importlib
import logging
from dataclasses import dataclass, field
from typing import Any

from sgdapp.drivers.interfaces import RobotError
from sgdapp.drivers.realtime import PriorityRequest
from sgdapp.drivers.ur5e.robot import UR5eConfig

# app -> servo process
CALL = "call"  # (CALL, id, name, args): answered by REPLY
TARGET = "target"  # (TARGET, [x, y, z], yaw, t_sent, tag): the Cartesian stream's new goal
STREAM_END = "stream_end"  # (STREAM_END,): stop streaming; the arm keeps its last target
STOP = "stop"  # (STOP,): controlled stop now, whatever runs
SERVO_JOINTS = "servo_joints"  # (SERVO_JOINTS, [6 floats]): the app servos itself (passthrough)
SERVO_TCP = "servo_tcp"  # (SERVO_TCP, [[4 floats] x 4])
# servo process -> app
READY = "ready"  # (READY, info dict) once connected; (FAILED, error) instead
FAILED = "failed"
REPLY = "reply"  # (REPLY, id, ok, result or error)
FAULT = "fault"  # (FAULT, error): the stream stopped the arm on a fault
LOG = "log"  # (LOG, level, logger name, message)

ErrorData = tuple[str, str, str]


class ServoProcessError(RobotError):
    """The servo process ended, stalled or failed in a way that is not one of the driver's own errors."""


@dataclass(frozen=True)
class ServoProcessConfig:
    """The UR5e driver run in a process of its own (see `servo_process`)."""

    robot: UR5eConfig = field(default_factory=UR5eConfig)
    priority: PriorityRequest = field(default_factory=PriorityRequest)
    spin: float = 0.0  # s busy-waiting before each expected state package (0: block until it comes)
    catch_up: float = 0.02  # s of missed packages the Cartesian trajectory catches up on in one write
    ready_timeout: float = 30.0  # s for the process to start, connect and start the program
    cycle_timeout: float = 1.0  # s without a published cycle before a wait gives up and stops the arm
    freeze_gc: bool = True  # keep the set-up's objects out of the garbage collector's passes


def error_data(exc: BaseException) -> ErrorData:
    cls = type(exc)
    return (cls.__module__, cls.__qualname__, str(exc))


def rebuild_error(data: ErrorData) -> RobotError:
    """The app-side exception for an error the servo process raised: the same class for the
    drivers' own RobotErrors, else a ServoProcessError naming it."""
    module, name, message = data
    if module.startswith("sgdapp.drivers.") and name.isidentifier():
        try:
            cls = getattr(importlib.import_module(module), name, None)
        except ImportError:
            cls = None
        if isinstance(cls, type) and issubclass(cls, RobotError):
            try:
                return cls(message)
            except Exception:  # a constructor with other arguments: fall through to the generic one
                pass
    return ServoProcessError(f"{name}: {message}" if name not in ("RobotError",) else message)


class PipeLogHandler(logging.Handler):
    """Forward the servo process's log records to the app, whose logging (or screen) shows them:
    the child's own stderr is the terminal the TUI draws on."""

    def __init__(self, send: Any) -> None:
        super().__init__()
        self._send = send

    def emit(self, record: logging.LogRecord) -> None:
        with contextlib.suppress(Exception):  # the app is gone; nothing to tell
            self._send((LOG, record.levelno, record.name, record.getMessage()))
