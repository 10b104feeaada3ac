"""The offline click segmenter: depth first, colour second, no learned weights.

On a tabletop almost every task object either sticks out of the table plane (a cube, a shelf)
or sinks below it (a hole), and then depth alone separates it: back-project, measure the height
above the table, take the connected off-plane region under the click, cut where depth jumps (so
a gripper in front of the object does not join it). Flat objects (a target disc on the table)
have no depth signature, so their region is grown by colour from the click instead. Either seed
is then refined by GrabCut, with the user's negative clicks and the other objects as background,
which recovers the thin band where an object meets the table.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from sgdapp.policy.perception.segment import (
    ClickPoint,
    Frame,
    PlaneConfig,
    SegmentError,
    backproject_image,
    check_frame,
    check_points,
    compose,
    objects_of,
    pixel_of,
    table_height,
)


@dataclass(frozen=True)
class ClickConfig:
    """Thresholds of the click segmenter, in metres, pixels and CIELAB units."""

    plane: PlaneConfig = field(default_factory=PlaneConfig)
    max_depth: float = 3.0  # readings beyond this are background (the far wall, the floor)
    depth_jump: float = 0.015  # metres between neighbouring pixels that splits two surfaces
    snap_radius: int = 4  # px: a click this close to an off-plane region selects it
    colour_tol: float = 16.0  # Lab distance that grows a flat object's region from its click
    flat_max_frac: float = 0.05  # a flat region larger than this share of the image is a leak
    grabcut_iters: int = 3
    margin: int = 10  # px of context around the seed that GrabCut sees
    click_radius: int = 2  # px: clicks are painted as small discs of certain fore/background
    table_sigma: float = 4.0  # chroma distance (Mahalanobis) within which a sunken surface is table
    refine: bool = True


@dataclass
class Scene:
    """Per-frame quantities every object's segmentation shares (computed once per frame)."""

    points: np.ndarray  # (H, W, 3) base frame, NaN = no reading
    height: np.ndarray  # (H, W) signed height above the table
    off: np.ndarray  # (H, W) bool: clearly above or below the table
    parts: np.ndarray  # (H, W) int32 components of off-plane pixels, cut at depth jumps; 0 = none
    lab: np.ndarray  # (H, W, 3) float32 CIELAB
    bgr: np.ndarray  # (H, W, 3) uint8, GrabCut's input
    plane: str  # "known" or "ransac"
    tablelike: np.ndarray  # (H, W) bool: the table's chroma (its shaded sides, a hole's walls)


def depth_edges(points: np.ndarray, jump: float) -> np.ndarray:
    """Pixels where a 4-neighbour's 3-D point is more than `jump` away (or missing)."""
    h, w = points.shape[:2]
    edge = np.zeros((h, w), bool)
    dx = np.linalg.norm(points[:, 1:] - points[:, :-1], axis=-1)
    dy = np.linalg.norm(points[1:] - points[:-1], axis=-1)
    bx = ~(dx <= jump)  # NaN counts as a jump
    by = ~(dy <= jump)
    edge[:, 1:] |= bx
    edge[:, :-1] |= bx
    edge[1:] |= by
    edge[:-1] |= by
    return edge


def analyse(frame: Frame, cfg: ClickConfig = ClickConfig()) -> Scene:
    """Back-project, find the table, and split what is off it into surfaces."""
    check_frame(frame)
    pts = backproject_image(frame.depth, frame.K, frame.T_base_camera, cfg.max_depth)
    height, plane = table_height(pts, cfg.plane)
    off = np.isfinite(height) & (np.abs(height) > cfg.plane.tolerance)
    core = off & ~depth_edges(pts, cfg.depth_jump)
    _, parts = cv2.connectedComponents(core.astype(np.uint8), connectivity=4)
    bgr = np.ascontiguousarray(np.asarray(frame.rgb)[..., ::-1])
    lab = cv2.cvtColor(bgr.astype(np.float32) / 255.0, cv2.COLOR_BGR2Lab)
    return Scene(pts, height, off, parts.astype(np.int32), lab, bgr, plane,
                 table_chroma(lab, np.isfinite(height) & ~off, cfg.table_sigma))


def table_chroma(lab: np.ndarray, table: np.ndarray, sigma: float, sample: int = 4000) -> np.ndarray:
    """Pixels whose chroma (a, b) is within `sigma` Mahalanobis units of the table top's.

    Chroma, not lightness, because the table's own side faces (inside a hole, at its edge) are
    the same material in shade: depth calls them off-plane, colour says they are table.
    """
    ab = lab[..., 1:]
    ref = ab[table]
    if len(ref) < 50:
        return np.zeros(table.shape, bool)
    if len(ref) > sample:
        ref = ref[np.random.default_rng(0).choice(len(ref), sample, replace=False)]
    mu = ref.mean(axis=0)
    cov = np.cov(ref.T) + np.eye(2) * 1.0
    d = ab - mu
    d2 = np.einsum("...i,ij,...j->...", d, np.linalg.inv(cov), d)
    return d2 < sigma * sigma


def _disc(shape: tuple[int, int], x: float, y: float, r: int) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    cv2.circle(m, (int(np.rint(x)), int(np.rint(y))), r, 1, -1)
    return m.astype(bool)


def _component_at(mask: np.ndarray, x: int, y: int) -> np.ndarray:
    """The 8-connected component of `mask` holding pixel (x, y)."""
    _, comp = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    k = comp[y, x]
    return comp == k if k else np.zeros_like(mask)


def _snap_part(scene: Scene, x: int, y: int, r: int) -> int:
    """The off-plane part under (x, y), or the nearest one within r pixels; 0 if none."""
    p = int(scene.parts[y, x])
    if p:
        return p
    h, w = scene.parts.shape
    y0, y1, x0, x1 = max(0, y - r), min(h, y + r + 1), max(0, x - r), min(w, x + r + 1)
    win = scene.parts[y0:y1, x0:x1]
    ys, xs = np.nonzero(win)
    if len(ys) == 0:
        return 0
    d = (ys + y0 - y) ** 2 + (xs + x0 - x) ** 2
    if np.isfinite(scene.height[y, x]) and not scene.off[y, x] and d.min() > 2:
        return 0  # on the table itself: only snap when the click is right at the object's edge
    return int(win[ys[d.argmin()], xs[d.argmin()]])


def seed_for_click(scene: Scene, p: ClickPoint, cfg: ClickConfig) -> tuple[np.ndarray, bool]:
    """The first guess for one positive click and whether it is a raised (off-plane) object."""
    x, y = pixel_of(p)
    part = _snap_part(scene, x, y, cfg.snap_radius)
    if part:
        seed = scene.parts == part
        # Give back the rim that the depth-jump cut removed, but only on the same side of the table.
        rim = cv2.dilate(seed.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=2).astype(bool)
        sign = np.sign(np.nanmedian(scene.height[seed]))
        seed |= rim & scene.off & (scene.parts == 0) & (np.sign(scene.height) == sign)
        if not scene.tablelike[y, x]:
            seed &= ~scene.tablelike
        return seed, True
    if not np.isfinite(scene.height[y, x]) and not np.any(np.isfinite(scene.height)):
        raise SegmentError(f"click ({p.x:g}, {p.y:g}): no depth reading there")
    y0, y1, x0, x1 = max(0, y - 1), y + 2, max(0, x - 1), x + 2
    ref = np.median(scene.lab[y0:y1, x0:x1].reshape(-1, 3), axis=0)
    close = np.linalg.norm(scene.lab - ref, axis=-1) < cfg.colour_tol
    close &= ~scene.off
    close[y, x] = True
    region = _component_at(close, x, y)
    if region.sum() > cfg.flat_max_frac * region.size:
        # The colour leaked into the table: keep a small disc, GrabCut decides the rest.
        region = _disc(region.shape, x, y, 4) & ~scene.off
    return region, False


def grabcut_refine(scene: Scene, seed: np.ndarray, fg_clicks: np.ndarray, bg: np.ndarray,
                   raised: bool, cfg: ClickConfig) -> np.ndarray:
    """GrabCut in a window around the seed: seed probably foreground, its surroundings probably not."""
    ys, xs = np.nonzero(seed)
    if len(ys) == 0:
        return seed
    h, w = seed.shape
    pad = max(cfg.margin, int(0.5 * max(np.ptp(ys) + 1, np.ptp(xs) + 1)))
    y0, y1 = max(0, ys.min() - pad), min(h, ys.max() + pad + 1)
    x0, x1 = max(0, xs.min() - pad), min(w, xs.max() + pad + 1)
    s = seed[y0:y1, x0:x1]
    gc = np.full(s.shape, cv2.GC_PR_BGD, np.uint8)
    gc[s] = cv2.GC_PR_FGD
    core = cv2.erode(s.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=2).astype(bool)
    gc[core] = cv2.GC_FGD
    gc[fg_clicks[y0:y1, x0:x1]] = cv2.GC_FGD
    ring = cv2.dilate(s.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=4).astype(bool)
    gc[~ring] = cv2.GC_BGD
    gc[bg[y0:y1, x0:x1]] = cv2.GC_BGD
    if not np.any(gc == cv2.GC_BGD) or not np.any((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)):
        return seed
    if not np.any((gc == cv2.GC_BGD) | (gc == cv2.GC_PR_BGD)):
        return seed
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(np.ascontiguousarray(scene.bgr[y0:y1, x0:x1]), gc, None, bgd, fgd, cfg.grabcut_iters,
                    cv2.GC_INIT_WITH_MASK)
    except cv2.error:
        return seed
    out = np.zeros_like(seed)
    out[y0:y1, x0:x1] = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    return out


def frame_key(frame: Frame) -> bytes:
    """A content hash of a frame's images, so a cache never serves another frame's analysis."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(frame.rgb).tobytes())
    h.update(np.ascontiguousarray(frame.depth).tobytes())
    h.update(np.asarray(frame.K, np.float64).tobytes())
    h.update(np.asarray(frame.T_base_camera, np.float64).tobytes())
    return h.digest()


class ClickSegmenter:
    """Depth-aware click segmentation (see the module docstring)."""

    name = "click"

    def __init__(self, config: ClickConfig | None = None) -> None:
        self.config = config or ClickConfig()
        self._scene_key: bytes | None = None
        self._scene: Scene | None = None

    def scene(self, frame: Frame) -> Scene:
        """The frame's analysis, cached: the interactive screen re-segments after every click."""
        key = frame_key(frame)
        if self._scene is None or self._scene_key != key:
            self._scene = analyse(frame, self.config)
            self._scene_key = key
        return self._scene

    def segment(self, frame: Frame, points: Sequence[ClickPoint]) -> np.ndarray:
        check_frame(frame)
        check_points(points, frame.shape)
        scene = self.scene(frame)
        masks: dict[int, np.ndarray] = {}
        for k in objects_of(points):
            masks[k] = self.segment_object(scene, [p for p in points if p.obj == k],
                                           taken=[m for j, m in masks.items() if j != k])
        return compose(masks, frame.shape)

    def segment_object(self, scene: Scene, points: Sequence[ClickPoint],
                       taken: Sequence[np.ndarray] = (), prior: np.ndarray | None = None) -> np.ndarray:
        """One object's mask from its clicks (and optionally a prior mask, as the tracker gives).

        `taken`: masks of other objects, which are background for this one.
        """
        cfg = self.config
        shape = scene.height.shape
        pos = [p for p in points if p.positive]
        neg = [p for p in points if not p.positive]
        fg_clicks = np.zeros(shape, bool)
        bg = np.zeros(shape, bool)
        for p in pos:
            fg_clicks |= _disc(shape, p.x, p.y, cfg.click_radius)
        for p in neg:
            bg |= _disc(shape, p.x, p.y, cfg.click_radius)
        for m in taken:
            bg |= m
        seed = np.zeros(shape, bool) if prior is None else prior.copy()
        raised_any = False
        for p in pos:
            s, raised = seed_for_click(scene, p, cfg)
            seed |= s
            raised_any |= raised
        if raised_any:
            # Other raised surfaces (the gripper, a second object) are not this object.
            seed_parts = np.unique(scene.parts[seed])
            bg |= (scene.parts > 0) & ~np.isin(scene.parts, seed_parts[seed_parts > 0])
        seed &= ~bg
        fg_clicks &= ~bg
        mask = grabcut_refine(scene, seed, fg_clicks, bg, raised_any, cfg) if cfg.refine else seed
        mask &= ~bg
        return keep_connected(mask, pos, seed)


def keep_connected(mask: np.ndarray, pos: Sequence[ClickPoint], seed: np.ndarray) -> np.ndarray:
    """Drop islands: keep the parts of `mask` that hold a positive click or most of a seed part."""
    n, comp = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask
    keep = set()
    for p in pos:
        x, y = pixel_of(p)
        if comp[y, x]:
            keep.add(int(comp[y, x]))
    overlap = np.bincount(comp[seed].ravel(), minlength=n)
    sizes = np.bincount(comp.ravel(), minlength=n)
    for k in range(1, n):
        if overlap[k] >= 0.5 * sizes[k] and overlap[k] >= 3:
            keep.add(k)
    if not keep:
        return mask
    return np.isin(comp, sorted(keep))
