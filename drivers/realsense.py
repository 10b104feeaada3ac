"""Intel RealSense D4xx as a `Camera`: colour with depth aligned to it, intrinsics, serial selection.

`pyrealsense2` is an optional extra (`pip install 'sgdapp[realsense]'`); it is imported when a
camera is opened, and tests pass a stand-in module instead. Depth is aligned to the colour
stream, so one K serves both, and converted to float32 metres with the device's depth scale
(0 stays "no reading"). The camera's pose in the robot base frame comes from a hand-eye
calibration file (see `drivers.calibration`); without one the camera is refused, because a
policy fed points in the wrong frame moves the arm somewhere wrong.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sgdapp.drivers.calibration import CalibrationError, HandEyeCalibration, load_calibration
from sgdapp.drivers.interfaces import CameraFrame, CameraInfo, SgdappError


class RealSenseError(SgdappError, RuntimeError):
    """The RealSense cannot be opened or used; the message says what to do."""


class CameraTimeoutError(RealSenseError):
    """No frame arrived in time (cable, USB bandwidth, camera reset)."""


@dataclass(frozen=True)
class RealSenseConfig:
    width: int = 640  # colour stream; depth is aligned (resampled) to it
    height: int = 480
    fps: int = 30
    depth_width: int = 640  # D4xx depth modes differ from colour modes (no 320x240 depth)
    depth_height: int = 480
    serial: str | None = None  # None: the only (or first) connected camera
    calibration: Path | None = None
    calibration_data: HandEyeCalibration | None = None  # instead of a file (tests, tools)
    timeout_ms: int = 1000
    max_depth_m: float = 4.0  # readings beyond this are treated as no reading


def list_devices(rs: Any) -> list[tuple[str, str]]:
    """(serial, name) of every connected RealSense."""
    out = []
    for dev in rs.context().query_devices():
        out.append((dev.get_info(rs.camera_info.serial_number), dev.get_info(rs.camera_info.name)))
    return out


def _import_rs() -> Any:
    try:
        import pyrealsense2 as rs
    except ImportError as exc:
        raise RealSenseError("RealSense support is not installed: pip install 'sgdapp[realsense]' "
                             "(pyrealsense2)") from exc
    return rs


class RealSenseCamera:
    """Implements `drivers.interfaces.Camera` on a RealSense D4xx."""

    def __init__(self, config: RealSenseConfig = RealSenseConfig(), rs: Any = None) -> None:
        self.config = config
        self.rs = rs or _import_rs()
        cal = config.calibration_data
        if cal is None:
            if config.calibration is None:
                raise RealSenseError("a RealSense needs its pose in the robot base frame: pass --calibration FILE "
                                     "(a hand-eye calibration, see drivers/calibration.py)")
            try:
                cal = load_calibration(config.calibration)
            except CalibrationError as exc:
                raise RealSenseError(str(exc)) from exc
        devices = list_devices(self.rs)
        if not devices:
            raise RealSenseError("no RealSense camera found (is it plugged into a USB 3 port?)")
        serials = [s for s, _ in devices]
        serial = config.serial or serials[0]
        if serial not in serials:
            raise RealSenseError(f"no RealSense with serial {serial}; connected: "
                                 + ", ".join(f"{s} ({n})" for s, n in devices))
        if cal.camera_serial and cal.camera_serial != serial:
            raise RealSenseError(f"the calibration is for camera {cal.camera_serial}, but {serial} was opened; "
                                 "recalibrate or pass --serial")
        self.serial = serial
        self.calibration = cal
        rs_ = self.rs
        self.pipeline = rs_.pipeline()
        cfg = rs_.config()
        cfg.enable_device(serial)
        cfg.enable_stream(rs_.stream.depth, config.depth_width, config.depth_height, rs_.format.z16, config.fps)
        cfg.enable_stream(rs_.stream.color, config.width, config.height, rs_.format.rgb8, config.fps)
        try:
            profile = self.pipeline.start(cfg)
        except RuntimeError as exc:
            raise RealSenseError(f"RealSense {serial} cannot stream {config.width}x{config.height} at "
                                 f"{config.fps} Hz: {exc}") from exc
        self.depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self.align = rs_.align(rs_.stream.color)
        intr = profile.get_stream(rs_.stream.color).as_video_stream_profile().get_intrinsics()
        K = np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]])
        self._info = CameraInfo(width=int(intr.width), height=int(intr.height), K=K,
                                T_base_camera=np.asarray(cal.T_base_camera, dtype=np.float64),
                                name=f"realsense-{serial}")
        self._open = True

    @property
    def info(self) -> CameraInfo:
        return self._info

    def read(self) -> CameraFrame:
        if not self._open:
            raise RealSenseError("the camera is closed")
        try:
            frames = self.pipeline.wait_for_frames(self.config.timeout_ms)
        except RuntimeError as exc:
            raise CameraTimeoutError(f"RealSense {self.serial} sent no frame in {self.config.timeout_ms} ms "
                                     f"({exc}); check the cable and USB port") from exc
        aligned = self.align.process(frames)
        color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
        if not color or not depth:
            raise CameraTimeoutError(f"RealSense {self.serial} delivered an incomplete frame set")
        rgb = np.array(np.asanyarray(color.get_data()), dtype=np.uint8, copy=True)
        d = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self.depth_scale)
        d[(d > self.config.max_depth_m) | ~np.isfinite(d)] = 0.0
        h, w = self._info.height, self._info.width
        if rgb.shape != (h, w, 3) or d.shape != (h, w):
            raise RealSenseError(f"RealSense {self.serial} frame is {rgb.shape}/{d.shape}, expected {h}x{w}")
        return CameraFrame(t=float(frames.get_timestamp()) / 1000.0, rgb=rgb, depth=d)

    def close(self) -> None:
        if self._open:
            self._open = False
            with contextlib.suppress(RuntimeError):
                self.pipeline.stop()

    def __enter__(self) -> RealSenseCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
