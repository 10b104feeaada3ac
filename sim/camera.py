"""The stand-in's RGB-D camera: pinhole intrinsics, a pose in the robot base frame, offsets,
and fast offscreen rendering of colour, depth and a label image.

Camera offsets `(tx, ty, tz, rx, ry, rz)` reproduce the paper's viewpoint changes. The
translation (metres) is added in the robot base frame. The rotation (degrees, applied as
Rz(rz) Ry(ry) Rx(rx), axes of the base frame) turns the camera **about its nominal look-at
point** on the table, so a rotated camera still sees the workspace, as a bumped tripod would
after re-aiming; the camera's own orientation turns with it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np
from sgdapp.drivers.interfaces import CameraInfo, SgdappError


def rotation_xyz(rx: float, ry: float, rz: float) -> np.ndarray:
    """Rz(rz) @ Ry(ry) @ Rx(rx), angles in radians."""
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def look_at(position: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 pose of an OpenCV-frame camera at `position` looking at `target`."""
    z = np.asarray(target, float) - np.asarray(position, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("camera looks straight along the up vector; give another up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, position
    return T


def parse_offset(text: str) -> tuple[float, ...]:
    """'tx,ty,tz,rx,ry,rz' (metres, degrees) to a 6-tuple; a clear error otherwise."""
    parts = [p for p in text.replace(" ", "").split(",") if p != ""]
    if len(parts) != 6:
        raise ValueError(f"camera offset needs 6 numbers tx,ty,tz,rx,ry,rz, got {text!r}")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError as exc:
        raise ValueError(f"camera offset {text!r} is not numeric") from exc
    if not all(np.isfinite(values)):
        raise ValueError(f"camera offset {text!r} is not finite")
    return values


@dataclass(frozen=True)
class CameraConfig:
    """A pinhole camera. Intrinsics follow from the size and the vertical field of view."""

    width: int = 320
    height: int = 240
    fovy_deg: float = 50.0
    position: tuple[float, float, float] = (0.98, -0.40, 0.66)
    look_at: tuple[float, float, float] = (0.45, 0.0, 0.06)
    offset: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    near: float = 0.05
    far: float = 4.0
    name: str = "front"

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError("camera size must be positive")
        if not 1.0 < self.fovy_deg < 170.0:
            raise ValueError("camera fovy must be in (1, 170) degrees")
        if len(self.offset) != 6:
            raise ValueError("camera offset needs 6 numbers")

    @property
    def K(self) -> np.ndarray:
        f = 0.5 * self.height / np.tan(np.deg2rad(self.fovy_deg) / 2)
        # Pixel (u, v) is the centre of column u, row v: the principal point sits half a pixel
        # before the image's geometric centre.
        return np.array([[f, 0.0, self.width / 2 - 0.5], [0.0, f, self.height / 2 - 0.5], [0.0, 0.0, 1.0]])

    @property
    def nominal_pose(self) -> np.ndarray:
        return look_at(np.array(self.position), np.array(self.look_at))

    @property
    def T_base_camera(self) -> np.ndarray:
        """The camera pose with the offset applied (see the module docstring)."""
        T = self.nominal_pose
        tx, ty, tz, rx, ry, rz = self.offset
        R = rotation_xyz(*np.deg2rad([rx, ry, rz]))
        pivot = np.array(self.look_at)
        out = np.eye(4)
        out[:3, :3] = R @ T[:3, :3]
        out[:3, 3] = pivot + R @ (T[:3, 3] - pivot) + np.array([tx, ty, tz])
        return out

    def info(self) -> CameraInfo:
        return CameraInfo(self.width, self.height, self.K, self.T_base_camera, self.name)


# OpenCV optical axes (x right, y down, z forward) to MuJoCo camera axes (x right, y up, -z forward).
CV_TO_MJ = np.diag([1.0, -1.0, -1.0])


def mujoco_camera_pose(T_base_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pos, quat wxyz) of a MuJoCo camera body-fixed in the world for an OpenCV-frame pose."""
    import mujoco

    R = T_base_camera[:3, :3] @ CV_TO_MJ
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R).reshape(-1))
    return T_base_camera[:3, 3].copy(), quat


class GLBackendError(SgdappError, RuntimeError):
    """No OpenGL backend could render offscreen."""


GL_HELP = (
    "MuJoCo could not create an offscreen OpenGL context. Install Mesa (Debian: "
    "`apt-get install libegl1 libgl1-mesa-dri libosmesa6`) and set MUJOCO_GL=egl "
    "(or MUJOCO_GL=osmesa) before starting sgdapp."
)


def ensure_gl_backend() -> None:
    """Pick a headless backend when none is set; must run before `import mujoco` renders."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


@dataclass
class RGBDLRenderer:
    """Renders colour, depth and labels of one model camera; shadows and reflections off."""

    model: object
    camera: CameraConfig
    label_of_geom: np.ndarray  # (ngeom + 1,) int32, the last entry for "no geom"
    camera_id: int = 0
    label_of_site: np.ndarray | None = None  # (nsite,) labels of rendered sites (MetaWorld's goal markers)
    _renderer: object = field(init=False, repr=False)

    def __post_init__(self) -> None:
        import mujoco

        try:
            self._renderer = mujoco.Renderer(self.model, self.camera.height, self.camera.width)
        except Exception as exc:  # mujoco raises plain Exceptions for GL failures
            raise GLBackendError(f"{GL_HELP} (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}: {exc})") from exc
        self._geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        self._site_type = int(mujoco.mjtObj.mjOBJ_SITE)

    def render(self, data, want_rgb: bool = True, want_depth: bool = True, want_labels: bool = True):
        r = self._renderer
        r.update_scene(data, camera=self.camera_id)
        rgb = depth = labels = None
        if want_rgb:
            rgb = r.render().copy()
        if want_depth:
            r.enable_depth_rendering()
            depth = r.render().astype(np.float32, copy=True)
            r.disable_depth_rendering()
            depth[depth >= self.camera.far * 0.999] = 0.0
        if want_labels:
            r.enable_segmentation_rendering()
            seg = r.render()
            r.disable_segmentation_rendering()
            ids = np.where(seg[..., 1] == self._geom_type, seg[..., 0], -1)
            labels = self.label_of_geom[ids]  # -1 (background) indexes the last entry
            if self.label_of_site is not None:
                sites = seg[..., 1] == self._site_type
                labels[sites] = self.label_of_site[seg[..., 0][sites]]
        return rgb, depth, labels

    def close(self) -> None:
        self._renderer.close()
