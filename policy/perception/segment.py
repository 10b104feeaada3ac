"""Task-relevant masks: the segmenter and tracker protocols and the geometry they share.

A *label image* is an int32 (H, W) array: 0 background, 1..N the task objects in click order.
The first frame of an episode is segmented from clicks (`Segmenter`), the frames after it are
tracked (`Tracker`). Everything here takes and returns arrays, so the same backends serve the
headless command, the interactive screen and deployment.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
from sgdapp.drivers.interfaces import SgdappError

ROBOT_LABEL = 255  # what the stand-in's renderer writes on the robot; never an object here


class SegmentError(SgdappError, ValueError):
    """Input a segmenter or tracker cannot use (a click outside the image, missing depth, ...)."""


@dataclass(frozen=True)
class ClickPoint:
    """One click on the image: pixel (x right, y down), positive or negative, for object `obj` (1..N)."""

    x: float
    y: float
    positive: bool = True
    obj: int = 1


@dataclass(frozen=True)
class Frame:
    """What a segmenter or tracker may look at in one step.

    tcp/gripper let the tracker move grasped objects with the hand; labels is the renderer's
    segmentation (stand-in only, 255 = robot) and is read by the oracle backends alone.
    """

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres, 0 = no reading
    K: np.ndarray  # (3, 3)
    T_base_camera: np.ndarray  # (4, 4) OpenCV optical frame in the robot base frame
    tcp: np.ndarray | None = None  # (4, 4) TCP pose in the base frame
    gripper: float | None = None  # [0, 1], 1 = closed
    labels: np.ndarray | None = None  # renderer labels (oracle only)

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.rgb.shape[0]), int(self.rgb.shape[1])


@runtime_checkable
class Segmenter(Protocol):
    """Turn clicks on one frame into a label image (objects numbered by ClickPoint.obj)."""

    name: str

    def segment(self, frame: Frame, points: Sequence[ClickPoint]) -> np.ndarray: ...


@runtime_checkable
class Tracker(Protocol):
    """Carry a label image from frame to frame: `start` on the first, then `track` each next one."""

    name: str

    def start(self, frame: Frame, labels: np.ndarray) -> None: ...

    def track(self, frame: Frame) -> np.ndarray: ...


# --- input checks ------------------------------------------------------------------------
def check_frame(frame: Frame, need_depth: bool = True) -> None:
    """Raise SegmentError naming what is wrong with a frame's arrays."""
    rgb, depth = np.asarray(frame.rgb), np.asarray(frame.depth)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise SegmentError(f"colour image must be HxWx3 uint8, got {rgb.shape} {rgb.dtype}")
    if need_depth:
        if depth.shape != rgb.shape[:2]:
            raise SegmentError(f"depth image {depth.shape} does not match colour {rgb.shape[:2]}")
        if not np.any(depth > 0):
            raise SegmentError("depth image has no readings")
    if np.shape(frame.K) != (3, 3) or np.shape(frame.T_base_camera) != (4, 4):
        raise SegmentError("K must be 3x3 and T_base_camera 4x4")


def check_points(points: Sequence[ClickPoint], shape: tuple[int, int]) -> None:
    """A click outside the image or for object 0 is the user's mistake: say which one."""
    h, w = shape
    for p in points:
        if not (np.isfinite(p.x) and np.isfinite(p.y)):
            raise SegmentError(f"click ({p.x}, {p.y}) is not a number")
        if not (0 <= p.x <= w - 1 and 0 <= p.y <= h - 1):
            raise SegmentError(f"click ({p.x:g}, {p.y:g}) lies outside the {w}x{h} image "
                               f"(x must be in 0..{w - 1}, y in 0..{h - 1})")
        if int(p.obj) < 1:
            raise SegmentError(f"click ({p.x:g}, {p.y:g}) names object {p.obj}; objects are numbered from 1")


def pixel_of(p: ClickPoint) -> tuple[int, int]:
    """The (x, y) pixel a click falls on."""
    return int(np.rint(p.x)), int(np.rint(p.y))


def objects_of(points: Sequence[ClickPoint]) -> list[int]:
    """Object indices that have at least one positive click, in ascending order."""
    return sorted({int(p.obj) for p in points if p.positive})


# --- geometry ----------------------------------------------------------------------------
def backproject_image(depth: np.ndarray, K: np.ndarray, T_base_camera: np.ndarray,
                      max_depth: float = 3.0) -> np.ndarray:
    """(H, W, 3) float32 base-frame points; NaN where there is no reading (0, or beyond max_depth).

    Kept as an image (not a list) because segmentation needs pixel neighbourhoods.
    """
    h, w = depth.shape
    K = np.asarray(K, dtype=np.float64)
    u = (np.arange(w, dtype=np.float32) - np.float32(K[0, 2])) / np.float32(K[0, 0])
    v = (np.arange(h, dtype=np.float32) - np.float32(K[1, 2])) / np.float32(K[1, 1])
    z = np.asarray(depth, dtype=np.float32)
    z = np.where((z > 0) & (z < max_depth), z, np.nan).astype(np.float32)
    cam = np.stack([u[None, :] * z, v[:, None] * z, z], axis=-1)
    R = np.asarray(T_base_camera, dtype=np.float32)[:3, :3]
    t = np.asarray(T_base_camera, dtype=np.float32)[:3, 3]
    return cam @ R.T + t


def project(points: np.ndarray, K: np.ndarray, T_base_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame points (M, 3) to pixel coordinates (M, 2) and depth along the optical axis (M,)."""
    T = np.linalg.inv(np.asarray(T_base_camera, dtype=np.float64))
    cam = np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam[:, :2] / z[:, None]) * np.array([K[0][0], K[1][1]]) + np.array([K[0][2], K[1][2]])
    return uv, z


@dataclass(frozen=True)
class PlaneConfig:
    """The table plane: z = 0 in the base frame, checked against the data and re-fitted if it is off."""

    tolerance: float = 0.006  # metres; closer than this to the plane counts as table
    min_support: float = 0.2  # fraction of valid pixels the known plane must explain to be trusted
    ransac_iters: int = 60
    seed: int = 0


def table_height(points: np.ndarray, cfg: PlaneConfig = PlaneConfig()) -> tuple[np.ndarray, str]:
    """Signed height of each point above the table plane (NaN where no reading), and which plane was used.

    The known plane z = 0 comes from the calibration; a bumped camera or a table that is not at
    z = 0 shows up as poor support, and then the dominant plane is found by RANSAC instead.
    """
    z = points[..., 2]
    valid = np.isfinite(z)
    n_valid = int(valid.sum())
    if n_valid == 0:
        return z, "none"
    support = float(np.count_nonzero(np.abs(z[valid]) < cfg.tolerance)) / n_valid
    if support >= cfg.min_support:
        return z, "known"
    flat = points[valid]
    rng = np.random.default_rng(cfg.seed)
    best, best_n = None, -1
    sample = flat[rng.choice(len(flat), size=min(len(flat), 4000), replace=False)]
    for _ in range(cfg.ransac_iters):
        a, b, c = sample[rng.choice(len(sample), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n = n / norm
        if n[2] < 0:
            n = -n
        if n[2] < 0.5:  # not a table: steeper than 60 degrees from the base's up axis
            continue
        count = int(np.count_nonzero(np.abs((sample - a) @ n) < cfg.tolerance))
        if count > best_n:
            best, best_n = (n, a), count
    if best is None:
        return z, "known"
    n, a = best
    return (points - a) @ n, "ransac"


def load_tensors(path: str | Path) -> dict[str, Any]:
    """A state dict from a .safetensors file or a torch file, read with weights_only (never unpickles code).

    For the optional learned backends (SAM, Cutie); torch is imported only here.
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise SegmentError(f"{path}: no such checkpoint file")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            sd = load_file(str(path))
        else:
            sd = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch and safetensors raise many types for a bad file
        raise SegmentError(f"{path}: cannot read the checkpoint ({type(exc).__name__}: "
                           f"{str(exc).splitlines()[0] if str(exc) else ''})") from exc
    if isinstance(sd, dict) and "model" in sd and isinstance(sd["model"], dict):
        sd = sd["model"]  # some training scripts wrap the state dict
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise SegmentError(f"{path}: not a state dict of tensors")
    return sd


# --- label images ------------------------------------------------------------------------
def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = np.count_nonzero(a | b)
    return 1.0 if union == 0 else float(np.count_nonzero(a & b)) / union


def label_ious(pred: np.ndarray, truth: np.ndarray, objects: Sequence[int] | None = None) -> dict[int, float]:
    """Per-object IoU of two label images with the same numbering (truth's robot label is ignored)."""
    if objects is None:
        objects = sorted(int(v) for v in np.unique(truth) if 0 < v < ROBOT_LABEL)
    return {int(k): iou(pred == k, truth == k) for k in objects}


def compose(masks: dict[int, np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """Label image from per-object masks; where two overlap, the lower index (clicked first) wins."""
    out = np.zeros(shape, np.int32)
    for k in sorted(masks, reverse=True):
        out[np.asarray(masks[k], bool)] = k
    return out


PALETTE = np.array([[0, 0, 0], [230, 60, 50], [60, 200, 90], [70, 120, 240], [240, 190, 40],
                    [200, 80, 220], [40, 210, 220], [250, 130, 60], [150, 150, 150]], np.uint8)


def overlay(rgb: np.ndarray, labels: np.ndarray, points: Sequence[ClickPoint] = (), alpha: float = 0.5) -> np.ndarray:
    """A colour preview: each object tinted with its palette colour, clicks drawn as 3x3 dots.

    Positive clicks are white, negative ones black, so the user sees what they clicked.
    """
    out = np.asarray(rgb, np.float32).copy()
    lab = np.asarray(labels)
    for k in np.unique(lab):
        if k == 0 or k >= ROBOT_LABEL:
            continue
        colour = PALETTE[1 + (int(k) - 1) % (len(PALETTE) - 1)].astype(np.float32)
        m = lab == k
        out[m] = (1 - alpha) * out[m] + alpha * colour
    img = out.astype(np.uint8)
    h, w = lab.shape
    for p in points:
        x, y = pixel_of(p)
        img[max(0, y - 1):min(h, y + 2), max(0, x - 1):min(w, x + 2)] = 255 if p.positive else 0
    return img


# --- the oracle (stand-in only) ----------------------------------------------------------
def _renderer_labels(frame: Frame) -> np.ndarray:
    if frame.labels is None:
        raise SegmentError("the oracle needs the renderer's labels, which only stand-in frames carry")
    return np.asarray(frame.labels)


def oracle_mapping(renderer: np.ndarray, points: Sequence[ClickPoint]) -> dict[int, int]:
    """Which renderer label becomes which object: the label under each object's positive clicks.

    Without clicks every task object keeps its renderer number (the task's click order).
    """
    if not points:
        return {int(v): int(v) for v in np.unique(renderer) if 0 < v < ROBOT_LABEL}
    mapping: dict[int, int] = {}
    for p in points:
        if not p.positive:
            continue
        v = int(renderer[pixel_of(p)[::-1]])
        if 0 < v < ROBOT_LABEL and v not in mapping:
            mapping[v] = int(p.obj)
    return mapping


def apply_mapping(renderer: np.ndarray, mapping: dict[int, int]) -> np.ndarray:
    out = np.zeros(renderer.shape, np.int32)
    for src, dst in mapping.items():
        out[renderer == src] = dst
    return out


class OracleSegmenter:
    """The renderer's segmentation, renumbered by the clicks: the ground truth for tests."""

    name = "oracle"

    def segment(self, frame: Frame, points: Sequence[ClickPoint]) -> np.ndarray:
        renderer = _renderer_labels(frame)
        check_points(points, renderer.shape)
        return apply_mapping(renderer, oracle_mapping(renderer, points))
