"""`TimedCamera`: a camera whose frames must come within a deadline, or the control loop hears of it.

A camera that stops delivering (a USB hiccup, a driver that hangs in its wait, a stalled
network stream) would otherwise block the 10 Hz loop in `read()` forever, with the arm still
servoing its last target and nobody told. Here every read runs in one worker thread of the
camera's own and the caller waits at most `timeout`: past it, `CameraStallError` is raised (the
loop ends the episode on it and stops the arm). The stuck read is left to finish in its thread;
its frame, when it comes, is stale and dropped, and the next read asks for a fresh one, so the
camera can be used again once it delivers.

All reads run in that one thread, so a camera that binds a rendering context to the thread
that reads it (the stand-in's EGL renderer) keeps working; `release` frees it there too. The
first read in that thread may take `first_timeout` instead: a camera starts up there (a renderer
and its context are made, a RealSense streams its first frames), which took the stand-in's camera
over 2 s on a loaded 2-core machine.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from typing import Any

from sgdapp.drivers.interfaces import Camera, CameraFrame, CameraInfo, SgdappError


class CameraStallError(SgdappError, RuntimeError):
    """The camera delivered no frame within the deadline; the control loop stops the arm."""


class _Job:
    def __init__(self, fn: Callable[[], Any]) -> None:
        self.fn = fn
        self.done = threading.Event()
        self.value: Any = None
        self.error: BaseException | None = None


class TimedCamera:
    """Implements `Camera` around `camera`, each `read` bounded by `timeout` seconds."""

    def __init__(self, camera: Camera, timeout: float = 1.0, first_timeout: float = 20.0) -> None:
        if not timeout > 0 or not first_timeout > 0:
            raise ValueError("the camera timeouts must be positive")
        self.camera = camera
        self.timeout = float(timeout)
        self.first_timeout = max(float(first_timeout), self.timeout)
        self._fresh = True  # the next read is the first in a new reading thread
        self._jobs: queue.Queue[_Job | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._stuck: _Job | None = None  # a read that outlasted its deadline and has not returned yet

    @property
    def info(self) -> CameraInfo:
        return self.camera.info

    def _worker(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                job.value = job.fn()
            except BaseException as exc:  # handed to the caller, in its thread
                job.error = exc
            finally:
                job.done.set()

    def _submit(self, fn: Callable[[], Any]) -> _Job:
        if self._thread is None or not self._thread.is_alive():
            self._thread = threading.Thread(target=self._worker, name="camera-read", daemon=True)
            self._thread.start()
            self._fresh = True
        job = _Job(fn)
        self._jobs.put(job)
        return job

    def read(self) -> CameraFrame:
        """The next frame, or CameraStallError after `timeout` s without one."""
        stuck = self._stuck
        if stuck is not None:
            if not stuck.done.wait(self.timeout):
                raise CameraStallError(f"the camera is still stalled: no frame for over {self.timeout:.1f} s since "
                                       "it stopped delivering; check its cable and driver")
            self._stuck = None  # it came back; that frame is stale, ask for a fresh one
        job = self._submit(self.camera.read)
        timeout, self._fresh = (self.first_timeout if self._fresh else self.timeout), False
        if not job.done.wait(timeout):
            self._stuck = job
            raise CameraStallError(f"the camera delivered no frame within {timeout:.1f} s; the arm was stopped "
                                   "(check the camera, then start a new episode)")
        if job.error is not None:
            raise job.error
        return job.value

    @property
    def stalled(self) -> bool:
        """A read outlasted its deadline and has not returned since."""
        return self._stuck is not None and not self._stuck.done.is_set()

    def release(self) -> None:
        """Free what the camera holds for its reading thread (in that thread), and end the thread.
        A stalled camera's thread cannot be reached; it is left (a daemon)."""
        thread = self._thread
        if thread is None or not thread.is_alive():
            return
        if not self.stalled:
            fn = getattr(self.camera, "release", None)
            if callable(fn):
                self._submit(fn).done.wait(self.timeout)
        self._jobs.put(None)
        self._thread = None

    def close(self) -> None:
        self.release()
        self.camera.close()
