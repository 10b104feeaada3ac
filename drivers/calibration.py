"""Hand-eye calibration files: where a fixed (eye-to-hand) camera sits in the robot base frame.

The policy's point clouds live in the base frame, so a real camera needs `T_base_camera`: the
pose of the camera's OpenCV optical frame (x right, y down, z forward) in the base frame. It
comes from a hand-eye calibration (for example OpenCV's `calibrateRobotWorldHandEye` with a
board on the flange). The file is JSON so it can be read, diffed and written by any tool:

    {
      "format": "sgdapp-hand-eye", "version": 1,
      "camera_serial": "123456789012",          optional; checked against the opened camera
      "T_base_camera": [[r, r, r, x], [r, r, r, y], [r, r, r, z], [0, 0, 0, 1]],
      "method": "park",                         optional, informative
      "residual_mm": 1.8,                       optional, informative
      "created": "2026-12-13T10:00:00Z"         optional, informative
    }

Instead of the matrix, `"translation": [x, y, z]` (metres) with `"quaternion_xyzw": [x, y, z, w]`
may be given. Rotations must be proper (orthonormal, determinant +1) to 1e-3.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sgdapp.drivers.interfaces import SgdappError

FORMAT = "sgdapp-hand-eye"


class CalibrationError(SgdappError, ValueError):
    """The calibration file is missing, malformed or not a rigid transform; the message names the file."""


@dataclass(frozen=True)
class HandEyeCalibration:
    T_base_camera: np.ndarray
    camera_serial: str | None = None
    method: str = ""
    residual_mm: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"format": FORMAT, "version": 1, "T_base_camera": np.asarray(self.T_base_camera).tolist()}
        if self.camera_serial:
            d["camera_serial"] = self.camera_serial
        if self.method:
            d["method"] = self.method
        if self.residual_mm is not None:
            d["residual_mm"] = self.residual_mm
        return {**self.extra, **d}


def quaternion_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q_xyzw, dtype=np.float64) / np.linalg.norm(q_xyzw)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def check_transform(T: np.ndarray, where: str = "calibration") -> np.ndarray:
    """A finite 4x4 rigid transform with a proper rotation, or CalibrationError."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise CalibrationError(f"{where}: T_base_camera must be a finite 4x4 matrix")
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise CalibrationError(f"{where}: the last row of T_base_camera must be 0 0 0 1")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise CalibrationError(f"{where}: the rotation of T_base_camera is not a proper rotation "
                               "(orthonormal, determinant +1); was the matrix transposed or scaled?")
    if np.linalg.norm(T[:3, 3]) > 10.0:
        raise CalibrationError(f"{where}: the camera is {np.linalg.norm(T[:3, 3]):.1f} m from the base; "
                               "translations are in metres")
    return T


def parse_calibration(d: Any, where: str = "calibration") -> HandEyeCalibration:
    if not isinstance(d, dict):
        raise CalibrationError(f"{where}: expected a JSON object")
    if d.get("format", FORMAT) != FORMAT:
        raise CalibrationError(f"{where}: format is {d.get('format')!r}, expected {FORMAT!r}")
    try:
        if "T_base_camera" in d:
            T = np.asarray(d["T_base_camera"], dtype=np.float64)
        elif "translation" in d and "quaternion_xyzw" in d:
            t = np.asarray(d["translation"], dtype=np.float64).reshape(3)
            q = np.asarray(d["quaternion_xyzw"], dtype=np.float64).reshape(4)
            if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
                raise CalibrationError(f"{where}: quaternion_xyzw is not a rotation")
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = quaternion_matrix(q), t
        else:
            raise CalibrationError(f"{where}: needs T_base_camera, or translation with quaternion_xyzw")
    except (TypeError, ValueError) as exc:
        if isinstance(exc, CalibrationError):
            raise
        raise CalibrationError(f"{where}: malformed transform: {exc}") from exc
    known = {"format", "version", "T_base_camera", "translation", "quaternion_xyzw", "camera_serial", "method",
             "residual_mm"}
    serial = d.get("camera_serial")
    residual = d.get("residual_mm")
    return HandEyeCalibration(check_transform(T, where), None if serial is None else str(serial),
                              str(d.get("method", "")), None if residual is None else float(residual),
                              {k: v for k, v in d.items() if k not in known})


def load_calibration(path: str | Path) -> HandEyeCalibration:
    p = Path(path)
    try:
        d = json.loads(p.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{p}: no such calibration file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CalibrationError(f"{p}: unreadable calibration file: {exc}") from exc
    return parse_calibration(d, str(p))


def save_calibration(cal: HandEyeCalibration, path: str | Path) -> None:
    check_transform(cal.T_base_camera, str(path))
    Path(path).write_text(json.dumps(cal.to_json(), indent=1) + "\n")
