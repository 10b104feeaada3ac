"""The episode writer: one MCAP file per episode, written off the control loop.

`write()` only checks shapes and enqueues; a thread encodes (JPEG, 16-bit depth, protobuf),
appends to zstd chunks and closes a chunk at least every `flush_interval_s` of wall-clock or
device time, so a SIGKILL loses at most that much. A full queue drops the step and counts it:
the count is logged, written to the file's metadata and returned in the report.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import logging
import os
import queue
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer
from sgdapp.drivers.interfaces import Action, CameraInfo, Observation, SgdappError
from sgdapp.recorder import channels as ch
from sgdapp.recorder import codec

log = logging.getLogger(__name__)

ACTION_SOURCES = ("teleop", "expert", "policy")


class RecorderError(SgdappError, RuntimeError):
    """Recording cannot go on (bad input or I/O failure); the message names file and frame."""


def app_version() -> str:
    try:
        from importlib.metadata import version

        return version("sgdapp")
    except Exception:
        return "unknown"


@dataclass(frozen=True)
class WriterConfig:
    """How an episode is written; defaults suit 10-30 Hz RGB-D on a small CPU."""

    color_format: str = "jpeg"  # "jpeg" or "png" (lossless)
    jpeg_quality: int = 90
    queue_size: int = 64  # steps buffered between the control loop and the writer thread
    flush_interval_s: float = 0.5  # close a chunk at least this often (wall clock and device time)
    chunk_bytes: int = 8 << 20  # and whenever a chunk grows past this
    compression: str = "zstd"  # "zstd", "lz4" or "none"
    fsync: bool = True  # fsync on each flush: survives power loss, not just a killed process
    block_when_full: bool = False  # offline conversion: wait for the writer instead of dropping


@dataclass(frozen=True)
class EpisodeInfo:
    """What the MCAP metadata record says about an episode, known when it starts."""

    task: str
    robot: str
    camera: CameraInfo
    teleop: str = ""
    seed: int | None = None
    operator_note: str = ""
    camera_model: str = "pinhole"
    app_version: str = field(default_factory=app_version)
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json_dict(self) -> dict[str, Any]:
        c = self.camera
        return {
            "format_version": ch.FORMAT_VERSION, "task": self.task, "robot": self.robot,
            "teleop": self.teleop, "seed": self.seed, "operator_note": self.operator_note,
            "app_version": self.app_version, "camera_name": c.name, "camera_model": self.camera_model,
            "width": int(c.width), "height": int(c.height),
            "K": np.asarray(c.K, dtype=float).tolist(),
            "T_base_camera": np.asarray(c.T_base_camera, dtype=float).tolist(), "extra": self.extra,
        }


def metadata_record(fields: dict[str, Any]) -> dict[str, str]:
    """MCAP metadata maps strings to strings: every value is stored as JSON text."""
    return {k: json.dumps(v, separators=(",", ":")) for k, v in fields.items()}


@dataclass(frozen=True)
class WriteReport:
    path: Path
    frames: int
    dropped: int
    duration: float
    success: bool | None
    writer_cpu_s: float
    bytes: int
    policy_dropped: int = 0
    """Policy-view and target messages left out: their step was dropped, or the queue was full."""


@dataclass(frozen=True)
class PolicyRecord:
    """What the policy saw and predicted at one call, as the episode file keeps it.

    The cloud stays in the policy's own reference frame (that is what the network was fed);
    `T_base_reference` places that frame, so any viewer can draw it over the scene.
    """

    T_base_reference: np.ndarray
    """(4, 4) pose of the reference frame in the base frame."""
    points: np.ndarray | None = None
    """(N, 3) float32 in the reference frame; None leaves the cloud out."""
    categories: np.ndarray | None = None
    """(N,) SGP category index of each point (0 background, 1..n objects, then the robot)."""
    chunk: np.ndarray | None = None
    """(H, 4, 4) TCP poses of the predicted horizon, base frame; None leaves it out."""


_STOP = object()


class EpisodeWriter:
    """Write one episode. Use as a context manager or call `close()`; `write()` never blocks."""

    def __init__(self, path: str | Path, info: EpisodeInfo, config: WriterConfig | None = None) -> None:
        self.path = Path(path)
        self.info = info
        self.config = config or WriterConfig()
        if self.config.color_format not in ("jpeg", "png"):
            raise ValueError(f"color_format must be jpeg or png, not {self.config.color_format!r}")
        self._shape = (int(info.camera.height), int(info.camera.width))
        self._submitted = 0
        self._written = 0
        self._dropped = 0
        self._last_t: float | None = None
        self._first_t: float | None = None
        self._error: BaseException | None = None
        self._closed = False
        self._success_logged = False
        self._unreported_drops = 0
        self._cpu = 0.0
        self._last_step_queued = False
        self._policy_dropped = 0
        self._q: queue.Queue = queue.Queue(maxsize=self.config.queue_size)
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}[self.config.compression]
        try:  # "x": never overwrite an existing episode
            self._fh = open(self.path, "xb")  # noqa: SIM115 - closed in close()/abort()
        except FileExistsError:
            raise
        except OSError as exc:
            raise RecorderError(f"{self.path}: cannot create the episode file: {exc.strerror}") from exc
        self._mcap = Writer(self._fh, chunk_size=self.config.chunk_bytes, compression=comp)
        self._mcap.start(profile=ch.PROFILE, library=f"sgdapp {info.app_version}")
        self._ids: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        for spec in ch.RECORDED:
            self._register(spec)
        self._mcap.add_metadata("sgdapp.recording", metadata_record(
            {"started_utc": _dt.datetime.now(_dt.UTC).isoformat(), **info.to_json_dict()}))
        self._fh.flush()
        self._last_flush = time.monotonic()
        self._unflushed_since_t: float | None = None
        self._thread = threading.Thread(target=self._run, name=f"episode-writer:{self.path.name}", daemon=True)
        self._thread.start()

    # -- control-loop side ---------------------------------------------------------------
    @property
    def frames_submitted(self) -> int:
        return self._submitted

    @property
    def dropped(self) -> int:
        return self._dropped

    def _fail(self, what: str) -> RecorderError:
        return RecorderError(f"{self.path}: frame {self._submitted}: {what}")

    def write(self, obs: Observation, action: Action | None = None, qd: np.ndarray | None = None) -> bool:
        """Queue one step (the observation and the command issued after it). False if dropped."""
        self._raise_pending()
        if self._closed:
            raise self._fail("episode is already closed")
        self._check(obs, action)
        t = float(obs.t)
        labels = None if obs.labels is None else np.array(obs.labels, copy=True)
        item = ("step", t, np.array(obs.rgb, copy=True), np.array(obs.depth, dtype=np.float32, copy=True),
                np.array(obs.K, dtype=float), np.array(obs.T_base_camera, dtype=float),
                np.array(obs.q, dtype=float), None if qd is None else np.array(qd, dtype=float),
                np.array(obs.tcp, dtype=float), float(obs.gripper), np.array(obs.h, dtype=float),
                labels, action)
        self._submitted += 1
        if self._first_t is None:
            self._first_t = t
        self._last_t = t
        self._last_step_queued = False
        try:
            if self.config.block_when_full:
                self._q.put(item)
            else:
                self._q.put_nowait(item)
            self._last_step_queued = True
        except queue.Full:
            self._dropped += 1
            self._unreported_drops += 1
            if self._dropped == 1 or self._dropped % 50 == 0:
                log.warning("%s: writer queue full, dropped %d step(s) so far", self.path.name, self._dropped)
            return False
        if self._unreported_drops:  # mark the gap in /events, without ever blocking the loop
            try:
                self._q.put_nowait(("event", t, "drop", {"count": self._unreported_drops, "total": self._dropped}))
                self._unreported_drops = 0
            except queue.Full:
                pass
        return True

    def write_policy(self, record: PolicyRecord) -> bool:
        """Attach what the policy saw and predicted to the step last written. False if left out."""
        T = np.array(record.T_base_reference, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise self._fail(f"policy reference frame must be a finite 4x4, got {T.shape}")
        points = cats = chunk = None
        if record.points is not None:
            points = np.array(record.points, dtype=np.float32).reshape(-1, 3)
            cats = np.zeros(len(points), np.uint8) if record.categories is None else np.array(record.categories)
            if cats.shape != (len(points),):
                raise self._fail(f"policy cloud has {len(points)} points but {cats.shape} categories")
        if record.chunk is not None:
            chunk = np.array(record.chunk, dtype=np.float64).reshape(-1, 4, 4)
        return self._attach(("policy", T, points, cats, chunk))

    def write_target(self, pose: np.ndarray) -> bool:
        """Attach the TCP target executed for the step last written (4x4, base frame)."""
        T = np.array(pose, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise self._fail(f"target must be a finite 4x4, got {T.shape}")
        return self._attach(("target", T))

    def _attach(self, payload: tuple) -> bool:
        """Queue a message that belongs to the last step; left out (and counted) when that step
        was dropped, so nothing lands on the wrong frame, or when the queue is full."""
        self._raise_pending()
        if self._closed:
            raise self._fail("episode is already closed")
        if not self._last_step_queued or self._last_t is None:
            self._policy_dropped += 1
            return False
        item = (payload[0], self._last_t, *payload[1:])
        try:
            if self.config.block_when_full:
                self._q.put(item)
            else:
                self._q.put_nowait(item)
        except queue.Full:
            self._policy_dropped += 1
            return False
        return True

    def event(self, name: str, t: float | None = None, **detail: Any) -> None:
        """Log an event (start, stop, discard, success, note); events are never dropped."""
        self._raise_pending()
        stamp = t if t is not None else (self._last_t if self._last_t is not None else 0.0)
        self._success_logged |= name == "success"
        self._q.put(("event", float(stamp), name, detail))

    def close(self, success: bool | None = None, note: str = "") -> WriteReport:
        """Finish the file: stop event, metadata record with the outcome, summary, fsync."""
        if self._closed:
            raise self._fail("episode is already closed")
        self._closed = True
        if self._thread.is_alive():
            t = self._last_t if self._last_t is not None else 0.0
            if self._unreported_drops:
                self._q.put(("event", t, "drop", {"count": self._unreported_drops, "total": self._dropped}))
                self._unreported_drops = 0
            if success and not self._success_logged:
                self._q.put(("event", t, "success", {}))
            self._q.put(("event", t, "stop", {"success": success, "dropped": self._dropped}))
            self._q.put(_STOP)
            self._thread.join()
        try:
            if self._error is not None:
                raise RecorderError(f"{self.path}: writing failed: {self._error}") from self._error
            if self._dropped:
                log.warning("%s: %d of %d steps were dropped (writer queue full)",
                            self.path.name, self._dropped, self._submitted)
            duration = 0.0 if self._first_t is None else float(self._last_t - self._first_t)
            if self._policy_dropped:
                log.warning("%s: %d policy-view/target message(s) left out", self.path.name, self._policy_dropped)
            fields = {**self.info.to_json_dict(), "success": success, "frames": self._written,
                      "dropped_frames": self._dropped, "dropped_policy_messages": self._policy_dropped,
                      "duration": duration, "complete": True,
                      "note": note, "closed_utc": _dt.datetime.now(_dt.UTC).isoformat()}
            self._mcap.add_metadata(ch.METADATA_NAME, metadata_record(fields))
            self._mcap.finish()
            self._fh.flush()
            os.fsync(self._fh.fileno())
        finally:
            self._fh.close()
        return WriteReport(self.path, self._written, self._dropped, duration, success, self._cpu,
                           self.path.stat().st_size, self._policy_dropped)

    def abort(self) -> None:
        """Stop without a summary (the file stays readable up to its last chunk)."""
        if self._closed:
            return
        self._closed = True
        self._stop_thread()
        self._fh.close()

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if not self._closed:
            if exc_type is None:
                self.close()
            else:
                self.abort()

    def _raise_pending(self) -> None:
        if self._error is not None:
            err, self._error = self._error, None
            self._closed = True
            self._stop_thread()  # the thread only drains after an error; end it and release the file
            self._fh.close()
            raise RecorderError(f"{self.path}: writing failed: {err}") from err

    def _stop_thread(self) -> None:
        while self._thread.is_alive():
            try:
                self._q.put(_STOP, timeout=0.1)
                break
            except queue.Full:
                continue
        self._thread.join()

    def _check(self, obs: Observation, action: Action | None) -> None:
        H, W = self._shape
        rgb, depth = np.asarray(obs.rgb), np.asarray(obs.depth)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise self._fail(f"colour image must be HxWx3 uint8, got {rgb.shape} {rgb.dtype}")
        if rgb.shape[:2] != (H, W):
            raise self._fail(f"colour image is {rgb.shape[1]}x{rgb.shape[0]} but the episode is {W}x{H} "
                             "(resolution changed mid-episode)")
        if depth.shape != (H, W):
            raise self._fail(f"depth image is {depth.shape[1] if depth.ndim > 1 else '?'}x{depth.shape[0]} "
                             f"but the episode is {W}x{H}")
        if obs.labels is not None and np.shape(obs.labels) != (H, W):
            raise self._fail(f"label image shape {np.shape(obs.labels)} differs from the episode's {(H, W)}")
        for name, val, shape in (("K", obs.K, (3, 3)), ("T_base_camera", obs.T_base_camera, (4, 4)),
                                 ("q", obs.q, (6,)), ("tcp", obs.tcp, (4, 4)), ("h", obs.h, (9,))):
            if np.shape(val) != shape:
                raise self._fail(f"{name} has shape {np.shape(val)}, expected {shape}")
            if not np.all(np.isfinite(val)):
                raise self._fail(f"{name} is not finite")
        if not np.isfinite(obs.gripper):
            raise self._fail(f"gripper position {obs.gripper!r} is not finite")
        if not np.isfinite(obs.t) or (self._last_t is not None and obs.t < self._last_t):
            raise self._fail(f"time stamp {obs.t} is not monotonic (previous {self._last_t})")
        if action is not None:
            if np.shape(action.delta_xyz) != (3,) or not np.all(np.isfinite(action.delta_xyz)):
                raise self._fail(f"action delta_xyz must be 3 finite numbers, got {action.delta_xyz!r}")
            if not (np.isfinite(action.gripper) and np.isfinite(action.delta_yaw)):
                raise self._fail(f"action gripper/delta_yaw must be finite, got {action!r}")
            if action.source not in ACTION_SOURCES:
                raise self._fail(f"action source {action.source!r} is not one of {ACTION_SOURCES}")

    # -- writer thread -------------------------------------------------------------------
    def _run(self) -> None:
        started = False
        wait = max(0.02, self.config.flush_interval_s / 4)
        while True:
            try:
                item = self._q.get(timeout=wait)
            except queue.Empty:
                self._maybe_flush(None)
                continue
            if item is _STOP:
                if not started and self._error is None:
                    self._handle(("event", 0.0, "start", {"meta": self.info.to_json_dict()}))
                return
            if self._error is not None:
                continue  # drain; the error is reported on the caller's next call
            c0 = time.thread_time()
            try:
                if not started:  # stamped with the first sample's device time
                    started = True
                    self._handle(("event", item[1], "start", {"meta": self.info.to_json_dict()}))
                self._handle(item)
                self._maybe_flush(item[1])
            except BaseException as exc:  # disk full, encoder failure: stop writing, report it
                self._error = exc
                with contextlib.suppress(Exception):  # keep what is buffered; readers skip a half step
                    self._mcap.flush()
            self._cpu += time.thread_time() - c0

    def _register(self, spec: ch.ChannelSpec) -> int:
        """The channel id of `spec`, registering it (and its schema, once) on first use."""
        if spec.topic not in self._ids:
            sid = self._schema_ids.get(spec.schema)
            if sid is None:
                sid = self._schema_ids[spec.schema] = self._mcap.register_schema(
                    spec.schema, ch.schema_encoding(spec), ch.schema_bytes(spec))
            self._ids[spec.topic] = self._mcap.register_channel(spec.topic, spec.encoding, sid)
        return self._ids[spec.topic]

    def _msg(self, topic: str, t: float, seq: int, data: bytes) -> None:
        ns = max(0, round(t * 1e9))
        self._mcap.add_message(self._ids[topic], log_time=ns, data=data, publish_time=ns, sequence=seq)

    def _handle_policy(self, item: tuple) -> None:
        """Policy-view and target messages, numbered with the frame of the step they follow."""
        i = self._written - 1
        if item[0] == "target":
            _, t, T = item
            self._register(ch.POLICY_TARGET)
            self._msg(ch.POLICY_TARGET.topic, t, i, codec.encode_tcp(T, t))
            return
        _, t, T, points, cats, chunk = item
        for spec in (ch.POLICY_FRAME, ch.POLICY_CLOUD, ch.POLICY_CHUNK):
            self._register(spec)
        self._msg(ch.POLICY_FRAME.topic, t, i, codec.encode_frame(t, ch.BASE_FRAME, ch.REFERENCE_FRAME, T))
        if points is not None:
            self._msg(ch.POLICY_CLOUD.topic, t, i, codec.encode_point_cloud(points, cats, t, ch.REFERENCE_FRAME))
        if chunk is not None:
            self._msg(ch.POLICY_CHUNK.topic, t, i, codec.encode_poses(chunk, t, ch.BASE_FRAME))

    def _handle(self, item: tuple) -> None:
        if item[0] == "event":
            _, t, name, detail = item
            self._msg(ch.EVENTS.topic, t, self._written, codec.encode_json(
                {"timestamp": t, "event": name, "frame": self._written, "detail": detail}))
            if self._unflushed_since_t is None:
                self._unflushed_since_t = t
            return
        if item[0] in ("policy", "target"):
            self._handle_policy(item)
            return
        _, t, rgb, depth, K, Tbc, q, qd, tcp, grip, h, labels, action = item
        i, cfg = self._written, self.config
        H, W = depth.shape
        self._msg(ch.CALIBRATION.topic, t, i, codec.encode_calibration(K, W, H, t))
        self._msg(ch.COLOR.topic, t, i, codec.encode_color(rgb, t, cfg.color_format, cfg.jpeg_quality))
        self._msg(ch.DEPTH.topic, t, i, codec.encode_mono16(codec.depth_to_mm(depth), t))
        if labels is not None:
            self._msg(ch.LABELS.topic, t, i, codec.encode_labels(labels, t))
        self._msg(ch.TF.topic, t, i, codec.encode_tf(t, Tbc, tcp, h[3:9].reshape(2, 3)))
        self._msg(ch.JOINTS.topic, t, i, codec.encode_joints(q, t, qd))
        self._msg(ch.TCP.topic, t, i, codec.encode_tcp(tcp, t))
        self._msg(ch.GRIPPER.topic, t, i, codec.encode_json(
            {"timestamp": t, "position": grip, "h": [float(v) for v in h]}))
        if action is not None:
            self._msg(ch.ACTION.topic, t, i, codec.encode_json({
                "timestamp": t, "delta_xyz": [float(v) for v in action.delta_xyz],
                "delta_yaw": float(action.delta_yaw), "gripper": float(action.gripper),
                "source": action.source}))
        self._written += 1
        if self._unflushed_since_t is None:
            self._unflushed_since_t = t

    def _maybe_flush(self, t: float | None) -> None:
        if self._unflushed_since_t is None and t is None:
            return
        now = time.monotonic()
        span = 0.0 if t is None or self._unflushed_since_t is None else t - self._unflushed_since_t
        if now - self._last_flush >= self.config.flush_interval_s or span >= self.config.flush_interval_s:
            self._mcap.flush()
            if self.config.fsync:
                os.fsync(self._fh.fileno())
            self._last_flush = now
            self._unflushed_since_t = None


def report_dict(r: WriteReport) -> dict[str, Any]:
    d = asdict(r)
    d["path"] = str(r.path)
    return d
