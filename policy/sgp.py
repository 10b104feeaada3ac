"""SGP: one observation's arrays -> the policy's task-focused point cloud.

`observation_cloud` is the single function that both training (through the cache) and
`Policy.act` use, so the two can never disagree on frames, crops or sampling.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from sgdapp.policy.config import SGPConfig
from sgdapp.policy.errors import EmptyCloudError, PolicyInputError
from sgdapp.policy.occlusion import OcclusionMemory
from sgdapp.policy.pointcloud import backproject, fps_indices, random_indices, stride_mask


@dataclass
class Cloud:
    """A sampled cloud in the reference frame, with the frame that produced it."""

    points: np.ndarray
    """(N, 3) float32 xyz in the reference frame."""
    labels: np.ndarray
    """(N,) int64 category index in 0..n_categories-1."""
    h: np.ndarray
    """(9,) float32 TCP and fingertips in the reference frame."""
    rotation: np.ndarray
    """(3, 3) base-from-reference rotation (identity unless frame is gripper-yaw)."""
    origin: np.ndarray
    """(3,) reference origin in the base frame."""


def gripper_yaw(h: np.ndarray) -> float:
    """Yaw of the finger-closing direction (fingertip 1 -> 2) projected on the base xy plane."""
    v = np.asarray(h[6:9], np.float64) - np.asarray(h[3:6], np.float64)
    if np.hypot(v[0], v[1]) < 1e-6:
        raise PolicyInputError("gripper-yaw frame needs distinct fingertips in h; they coincide in xy")
    return float(np.arctan2(v[1], v[0]))


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], np.float32)


def reference_frame(h: np.ndarray, frame: str) -> tuple[np.ndarray, np.ndarray]:
    """(rotation, origin) of the reference frame in the base frame, from the 9-D h."""
    if frame == "base":
        return np.eye(3, dtype=np.float32), np.zeros(3, np.float32)
    origin = np.asarray(h[:3], np.float32)
    if frame == "gripper":
        return np.eye(3, dtype=np.float32), origin
    if frame == "gripper-yaw":
        return yaw_matrix(gripper_yaw(h)), origin
    raise ValueError(f"unknown frame {frame!r}")


def to_reference(points: np.ndarray, rotation: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Base-frame points (..., 3) into the reference frame: R^T (p - o)."""
    return ((points - origin) @ rotation).astype(np.float32, copy=False)


def label_table(cfg: SGPConfig, max_raw: int) -> np.ndarray:
    """Lookup raw label -> category index; -1 = drop (robot_mode 'drop'), -2 = not allowed."""
    lut = np.full(max(max_raw, cfg.robot_label, *cfg.background_labels) + 1, -2, np.int64)
    lut[: cfg.n_objects + 1] = np.arange(cfg.n_objects + 1)
    lut[cfg.robot_label] = {"background": 0, "category": cfg.n_objects + 1, "drop": -1}[cfg.robot_mode]
    lut[list(cfg.background_labels)] = 0
    return lut


def map_labels(raw: np.ndarray, cfg: SGPConfig) -> np.ndarray:
    """Raw label values -> category indices (-1 where the robot is dropped)."""
    raw = raw.astype(np.int64, copy=False)
    lo, hi = (int(raw.min()), int(raw.max())) if raw.size else (0, 0)
    if lo < 0:
        raise PolicyInputError(f"labels must be >= 0, got {lo}")
    cats = label_table(cfg, hi)[raw]
    if (cats == -2).any():
        vals = np.unique(raw[cats == -2])[:5].tolist()
        raise PolicyInputError(
            f"labels {vals} are outside 0..{cfg.n_objects} (and robot {cfg.robot_label}); "
            "the policy was configured for that many objects (set SGPConfig.n_objects, or --objects)"
        )
    return cats


def sample_indices(points: np.ndarray, cats: np.ndarray, cfg: SGPConfig, rng: np.random.Generator) -> np.ndarray:
    """Indices of cfg.n_points points: category-balanced or farthest-point (uniform)."""
    n = cfg.n_points
    if cfg.sampling == "uniform":
        return fps_indices(points, n, rng)
    present = np.flatnonzero(np.bincount(cats))
    share = n // len(present)
    extra = n - share * len(present)
    # The remainder goes to background (category 0), or the first present category without it.
    extra_to = 0 if present[0] == 0 else int(present[0])
    out = []
    for c in present:
        members = np.flatnonzero(cats == c)
        k = share + (extra if c == extra_to else 0)
        pick = fps_indices(points[members], k, rng) if cfg.fps_within_category else random_indices(len(members), k, rng)
        out.append(members[pick])
    return np.concatenate(out)


def occlusion_memory(cfg: SGPConfig) -> OcclusionMemory | None:
    """A fresh per-episode memory when `cfg.remember_occluded`, else None."""
    if not cfg.remember_occluded:
        return None
    return OcclusionMemory(cfg.n_objects, cfg.hidden_below, cfg.carry_radius)


def check_finite(name: str, a: np.ndarray) -> None:
    if not np.all(np.isfinite(a)):
        raise PolicyInputError(f"{name} contains NaN or inf (use depth 0 for 'no reading')")


def observation_cloud(
    depth: np.ndarray,
    labels: np.ndarray | None,
    K: np.ndarray,
    T_base_camera: np.ndarray,
    h: np.ndarray,
    cfg: SGPConfig,
    rng: np.random.Generator,
    memory: OcclusionMemory | None = None,
) -> Cloud:
    """The SGP cloud of one observation, in the configured reference frame.

    `memory` (with `cfg.remember_occluded`; see `occlusion_memory`) is the episode's object
    permanence: give one per episode and the observations in time order.
    Raises EmptyCloudError when no valid point survives the depth range and the crop, and
    ValueError for malformed or non-finite inputs.
    """
    depth = np.asarray(depth)
    K = np.asarray(K, np.float64)
    T_base_camera = np.asarray(T_base_camera, np.float64)
    h = np.asarray(h, np.float32).reshape(-1)
    if h.shape != (9,):
        raise PolicyInputError(f"h must have 9 numbers (TCP xyz, two fingertips xyz), got {h.shape}")
    for name, a in (("depth", depth), ("K", K), ("T_base_camera", T_base_camera), ("h", h)):
        check_finite(name, a)
    if labels is not None and np.shape(labels) != depth.shape:
        raise PolicyInputError(f"labels shape {np.shape(labels)} does not match depth {depth.shape}")
    cats_img = None if labels is None else map_labels(np.asarray(labels).reshape(-1), cfg)
    mask = None
    if cfg.pixel_stride > 1 and depth.ndim == 2:
        mask = stride_mask(depth.shape[0], depth.shape[1], cfg.pixel_stride)
        if cats_img is not None and cfg.sampling == "category":
            mask = mask | (cats_img > 0)  # objects keep every pixel; only background is thinned
    if cats_img is not None:
        keep_px = cats_img >= 0
        mask = keep_px if mask is None else mask & keep_px
    cats_2d = None if cats_img is None else cats_img.reshape(depth.shape)
    pts, cats = backproject(depth, K, T_base_camera, cats_2d, cfg.min_depth, cfg.max_depth, mask)
    if memory is not None and cats_img is not None:
        pts, cats = memory.fill(pts, cats, h[:3])
    rotation, origin = reference_frame(h, cfg.frame)
    pts = to_reference(pts, rotation, origin)
    lo = np.asarray(cfg.crop_min, np.float32)
    hi = np.asarray(cfg.crop_max, np.float32)
    keep = ((pts >= lo) & (pts <= hi)).all(axis=1)
    pts, cats = pts[keep], cats[keep]
    if len(pts) == 0:
        raise EmptyCloudError(
            "the point cloud is empty after the depth range and the workspace crop "
            "(camera blocked, no depth, or a crop box that misses the scene)"
        )
    idx = sample_indices(pts, cats, cfg, rng)
    h_ref = to_reference(h.reshape(3, 3), rotation, origin).reshape(9)
    return Cloud(pts[idx], cats[idx].astype(np.int64), h_ref, rotation, origin)
