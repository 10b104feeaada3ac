"""The servo process's state, shared with the app through a ring of fixed-size records.

One writer (the servo process, once per control cycle) and any number of readers (the app's
threads). A reader never waits on the writer and never takes a lock: the writer marks a slot with
the record's number, fills it, marks its end with the same number, then publishes it by advancing
the count; a reader takes the count, copies the newest slot and accepts the copy only if both
marks name that record, so a slot caught mid-write (a reader stalled for a whole lap of the ring)
is read again. On x86-64 stores are seen in program order, which is all this needs; the two marks
also catch a torn copy where they are not.

The buffer is a `multiprocessing` RawArray, handed to the spawned process at its start: no
named shared-memory segment to leak, no pickled state, only float64s.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

SLOTS = 64
SLOT = 32  # float64s per record, the last two the begin and end marks
HEADER = 4  # count, heartbeat, child pid, faults reported

# Record layout (float64 offsets).
T, RECEIVED, PUBLISHED = 0, 1, 2
Q, QD, TCP = slice(3, 9), slice(9, 15), slice(15, 21)
ROBOT_MODE, SAFETY_MODE, RUNTIME, PROGRAM, LOOP_MODE, TARGET_TAG, SAFETY_BITS = 21, 22, 23, 24, 25, 26, 27
_BEGIN, _END, _DATA = SLOT - 2, SLOT - 1, slice(0, SLOT - 2)
_COUNT, _HEARTBEAT, _PID, _FAULTS = 0, 1, 2, 3


class LoopMode(IntEnum):
    """What the servo process is doing (published with every record)."""

    IDLE = 0  # reading state, writing nothing (the program holds or was told to stop)
    CARTESIAN = 1  # streaming the Ruckig trajectory to the latest target, every cycle
    JOINT_MOVE = 2  # a joint-space move from the measured joints, every cycle
    PASSTHROUGH = 3  # forwarding the app's own servo commands
    FAULTED = 4  # a fault stopped the arm; waiting for the app


@dataclass(frozen=True)
class RingRecord:
    """One published cycle: the controller's state as the servo process saw it."""

    count: int  # records published so far (this is the count-th)
    t: float  # controller timestamp, s
    received: float  # when the package arrived (time.monotonic, shared by both processes)
    published: float
    q: np.ndarray
    qd: np.ndarray
    tcp_pose: np.ndarray  # x, y, z, axis-angle
    robot_mode: int
    safety_mode: int
    runtime_state: int
    program_state: int
    loop_mode: LoopMode
    target_tag: int  # the app's last target that the stream has taken up
    safety_status_bits: int


def allocate(ctx: Any) -> Any:
    """A zeroed buffer for the ring from a multiprocessing context (pass it to the child's args)."""
    return ctx.RawArray("d", HEADER + SLOTS * SLOT)


class StateRing:
    """A view of the buffer; `write` in the servo process, `latest` anywhere."""

    def __init__(self, buffer: Any) -> None:
        a = np.frombuffer(buffer, dtype=np.float64)
        if a.size != HEADER + SLOTS * SLOT:
            raise ValueError(f"state ring buffer has {a.size} doubles, expected {HEADER + SLOTS * SLOT}")
        self._header = a[:HEADER]
        self._slots = a[HEADER:].reshape(SLOTS, SLOT)
        self._scratch = np.zeros(SLOT)

    # -- writer --------------------------------------------------------------------------------
    def write(self, t: float, received: float, q: Any, qd: Any, tcp_pose: Any, robot_mode: int,
              safety_mode: int, runtime_state: int, program_state: int, loop_mode: int, target_tag: int,
              safety_status_bits: int) -> None:
        n = int(self._header[_COUNT])
        r = self._scratch
        r[T], r[RECEIVED], r[PUBLISHED] = t, received, time.monotonic()
        r[Q], r[QD], r[TCP] = q, qd, tcp_pose
        r[ROBOT_MODE], r[SAFETY_MODE], r[RUNTIME], r[PROGRAM] = robot_mode, safety_mode, runtime_state, program_state
        r[LOOP_MODE], r[TARGET_TAG], r[SAFETY_BITS] = loop_mode, target_tag, safety_status_bits
        slot = self._slots[n % SLOTS]
        slot[_BEGIN] = n + 1
        slot[_DATA] = r[_DATA]
        slot[_END] = n + 1
        self._header[_COUNT] = n + 1

    def beat(self, pid: int) -> None:
        """The writer is alive (each loop turn, records or not)."""
        self._header[_HEARTBEAT] = time.monotonic()
        self._header[_PID] = pid

    def add_fault(self) -> None:
        """A fault message is on its way to the app (counted before it is sent, so a reader that
        sees a newer count knows to wait for the message)."""
        self._header[_FAULTS] += 1

    # -- readers -------------------------------------------------------------------------------
    @property
    def count(self) -> int:
        return int(self._header[_COUNT])

    @property
    def faults(self) -> int:
        return int(self._header[_FAULTS])

    @property
    def heartbeat(self) -> float:
        return float(self._header[_HEARTBEAT])

    def latest(self) -> RingRecord | None:
        """The newest record, or None before the first."""
        while True:
            n = int(self._header[_COUNT])
            if n == 0:
                return None
            r = self._slots[(n - 1) % SLOTS].copy()
            if r[_BEGIN] == n and r[_END] == n:
                return _record(n, r)


def _record(n: int, r: np.ndarray) -> RingRecord:
    return RingRecord(count=n, t=float(r[T]), received=float(r[RECEIVED]), published=float(r[PUBLISHED]),
                      q=r[Q].copy(), qd=r[QD].copy(), tcp_pose=r[TCP].copy(), robot_mode=int(r[ROBOT_MODE]),
                      safety_mode=int(r[SAFETY_MODE]), runtime_state=int(r[RUNTIME]),
                      program_state=int(r[PROGRAM]), loop_mode=LoopMode(int(r[LOOP_MODE])),
                      target_tag=int(r[TARGET_TAG]), safety_status_bits=int(r[SAFETY_BITS]))
