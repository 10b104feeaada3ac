"""Depth back-projection and point sampling: plain numpy, no policy knowledge."""

from __future__ import annotations

from functools import lru_cache

import fpsample
import numpy as np
from sgdapp.policy.errors import EmptyCloudError, PolicyInputError


@lru_cache(maxsize=8)
def _pixel_rays(h: int, w: int, fx: float, fy: float, cx: float, cy: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel (x/z, y/z) of the OpenCV optical frame; cached because K rarely changes."""
    u = (np.arange(w, dtype=np.float32) - np.float32(cx)) / np.float32(fx)
    v = (np.arange(h, dtype=np.float32) - np.float32(cy)) / np.float32(fy)
    return np.broadcast_to(u[None, :], (h, w)).ravel(), np.broadcast_to(v[:, None], (h, w)).ravel()


@lru_cache(maxsize=8)
def stride_mask(h: int, w: int, stride: int) -> np.ndarray:
    """Flat (h*w,) mask of every `stride`-th pixel in both directions."""
    m = np.zeros((h, w), bool)
    m[::stride, ::stride] = True
    return m.ravel()


def backproject(
    depth: np.ndarray,
    K: np.ndarray,
    T_base_camera: np.ndarray,
    labels: np.ndarray | None = None,
    min_depth: float = 0.05,
    max_depth: float = 3.0,
    pixel_mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame points (M, 3) float32 and their labels (M,) int32 for valid depth pixels.

    Depth is metres along the optical axis, 0 = no reading; K is the 3x3 intrinsics and
    T_base_camera the 4x4 pose of the OpenCV optical frame in the base frame. `pixel_mask`
    (flat, h*w) restricts the pixels used, so skipped pixels cost nothing.
    """
    if depth.ndim != 2:
        raise PolicyInputError(f"depth must be HxW, got shape {depth.shape}")
    h, w = depth.shape
    if labels is not None and labels.shape != depth.shape:
        raise PolicyInputError(f"labels shape {labels.shape} does not match depth {depth.shape}")
    if K.shape != (3, 3) or T_base_camera.shape != (4, 4):
        raise PolicyInputError("K must be 3x3 and T_base_camera 4x4")
    rx, ry = _pixel_rays(h, w, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    z = depth.reshape(-1)
    valid = (z > min_depth) & (z < max_depth)
    if pixel_mask is not None:
        valid &= pixel_mask
    idx = np.flatnonzero(valid)
    z = z[idx].astype(np.float32, copy=False)
    cam = np.stack([rx[idx] * z, ry[idx] * z, z], axis=1)
    R = T_base_camera[:3, :3].astype(np.float32)
    t = T_base_camera[:3, 3].astype(np.float32)
    pts = cam @ R.T + t
    lab = np.zeros(len(idx), np.int32) if labels is None else labels.reshape(-1)[idx].astype(np.int32)
    return pts, lab


def fps_indices(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Farthest-point sampling of n indices (all, then random repeats, when there are too few)."""
    m = len(points)
    if m <= n:
        return fill_indices(m, n, rng)
    start = int(rng.integers(m))
    if m > 4096:
        return fpsample.bucket_fps_kdline_sampling(points, n, h=7, start_idx=start).astype(np.int64)
    return fpsample.fps_sampling(points, n, start_idx=start).astype(np.int64)


def random_indices(m: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """n distinct random indices of m, or all of them plus random repeats when m < n."""
    if m >= n:
        return rng.choice(m, size=n, replace=False)
    return fill_indices(m, n, rng)


def fill_indices(m: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """Every index once, then random repeats up to n (sampling with replacement)."""
    if m == 0:
        raise EmptyCloudError("cannot sample from an empty set of points")
    base = np.arange(m)
    if m >= n:
        return base[:n]
    return np.concatenate([base, rng.integers(0, m, size=n - m)])
