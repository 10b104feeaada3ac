"""Trackers: carry the first frame's label image through the rest of an episode.

`ReprojectTracker` (the default, no weights) keeps each object as a set of 3-D points in the
base frame. Between two frames it moves the points by what is known about the motion: points
of an object held by the closed gripper move with the TCP, everything else stays where it was
(the camera pose comes with every frame, so a moving camera costs nothing). The moved points
are projected into the new frame, kept where the new depth agrees (not hidden behind the
gripper), and the result seeds the same depth + colour + GrabCut segmentation the click
segmenter uses, which absorbs motion nobody told us about (a pushed puck, a slipping cube).
`OracleTracker` reads the renderer's labels (stand-in only).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from sgdapp.policy.perception.click import ClickConfig, Scene, analyse, grabcut_refine, keep_connected
from sgdapp.policy.perception.segment import (
    ROBOT_LABEL,
    Frame,
    SegmentError,
    apply_mapping,
    check_frame,
    compose,
    oracle_mapping,
    project,
)


@dataclass(frozen=True)
class ReprojectConfig:
    """Motion model and consistency thresholds of the reprojection tracker."""

    # The table-colour filter only ever removes pixels here, so it is kept tighter than at click time.
    segment: ClickConfig = field(default_factory=lambda: ClickConfig(table_sigma=3.0))
    grasp_threshold: float = 0.2  # gripper state above this (0 open, 1 closed) can hold an object
    attach_radius: float = 0.05  # m: an object whose centre is this close to the TCP moves with it
    visible_tol: float = 0.012  # m: a projected point is seen when the new depth is within this
    search_px: int = 4  # px: how far an unmodelled motion may carry an object between frames
    max_points: int = 3000  # per object, subsampled at random (the mask is rebuilt from pixels anyway)
    keep_ratio: float = 0.5  # a view smaller than this share of the expected one may mean the object moved away
    palette_size: int = 4  # colour clusters per object
    colour_gate: float = 22.0  # Lab distance to the nearest cluster beyond which a pixel is not the object
    recover_radius: float = 0.15  # m: how far from its last place a lost object is looked for
    seed: int = 0


@dataclass
class TrackedObject:
    """One object's state between frames."""

    points: np.ndarray  # (M, 3) base frame
    raised: bool  # off the table plane (depth decides) or flat on it (colour decides)
    colour: np.ndarray  # (3,) mean CIELAB of its first mask
    palette: np.ndarray  # (k, 3) CIELAB cluster centres of its first mask: the colours it may have
    attached: bool = False
    area: int = 0  # pixels in the last mask
    tablelike: bool = False  # its colours are the table's (then the table-colour filter is off)
    last_centre: np.ndarray | None = None  # where it was last seen, kept when every point is disproved
    area0: int = 0  # pixels in the first mask: the size a lost object is looked for at (not its last sliver)


def palette(lab: np.ndarray, k: int) -> np.ndarray:
    """Up to k CIELAB cluster centres of an object's pixels (k-means; all pixels if fewer)."""
    x = np.asarray(lab, np.float32).reshape(-1, 3)
    if len(x) <= k:
        return x.copy() if len(x) else np.zeros((1, 3), np.float32)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.5)
    cv2.setRNGSeed(0)
    _, _, centres = cv2.kmeans(x, k, None, crit, 2, cv2.KMEANS_PP_CENTERS)
    return centres


LIGHTNESS_WEIGHT = 0.6  # shading changes lightness far more than hue: a cube's unseen side is darker, not bluer


def palette_distance(lab: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Distance of each CIELAB colour (..., 3) to the nearest palette colour, lightness down-weighted."""
    w = np.array([LIGHTNESS_WEIGHT, 1.0, 1.0], np.float32)
    d = np.linalg.norm((lab[..., None, :] - centres) * w, axis=-1)
    return d.min(axis=-1)


class ReprojectTracker:
    """Reproject through depth and known motion, then re-segment (see the module docstring)."""

    name = "reproject"

    def __init__(self, config: ReprojectConfig | None = None) -> None:
        self.config = config or ReprojectConfig()
        self.objects: dict[int, TrackedObject] = {}
        self._prev: Frame | None = None
        self._rng = np.random.default_rng(self.config.seed)

    # -- state ---------------------------------------------------------------------------
    def _subsample(self, pts: np.ndarray) -> np.ndarray:
        if len(pts) <= self.config.max_points:
            return pts
        return pts[self._rng.choice(len(pts), self.config.max_points, replace=False)]

    def start(self, frame: Frame, labels: np.ndarray) -> None:
        check_frame(frame)
        labels = np.asarray(labels)
        if labels.shape != frame.shape:
            raise SegmentError(f"label image {labels.shape} does not match the frame {frame.shape}")
        scene = analyse(frame, self.config.segment)
        self.objects = {}
        for k in sorted(int(v) for v in np.unique(labels) if 0 < v < ROBOT_LABEL):
            m = labels == k
            good = m & np.isfinite(scene.height)
            pts = scene.points[good]
            raised = bool(np.count_nonzero(scene.off[m]) > 0.5 * np.count_nonzero(m))
            self.objects[k] = TrackedObject(self._subsample(pts), raised, scene.lab[m].mean(axis=0),
                                            palette(scene.lab[m], self.config.palette_size), area=int(m.sum()),
                                            tablelike=bool(np.count_nonzero(scene.tablelike[m]) > 0.5 * m.sum()),
                                            last_centre=np.median(pts, axis=0) if len(pts) else None,
                                            area0=int(m.sum()))
        if frame.tcp is not None and frame.gripper is not None and frame.gripper > self.config.grasp_threshold:
            self._attach_near(np.asarray(frame.tcp)[:3, 3])  # started mid-grasp (deployment)
        self._prev = frame

    # -- one step ------------------------------------------------------------------------
    def _motion(self, frame: Frame) -> np.ndarray | None:
        """TCP motion from the previous frame to this one, or None if either pose is unknown."""
        prev = self._prev
        if prev is None or prev.tcp is None or frame.tcp is None:
            return None
        return np.asarray(frame.tcp, float) @ np.linalg.inv(np.asarray(prev.tcp, float))

    def _update_attachment(self, frame: Frame) -> None:
        """Objects are picked up when the gripper closes, and let go when it opens.

        Deciding only at the closing moment matters: a closed gripper carrying a cube over the
        target must not pick the target up because it passes close to it. Flat objects (in the
        table plane) are never held.
        """
        cfg, prev = self.config, self._prev
        closed = frame.gripper is not None and frame.gripper > cfg.grasp_threshold
        was_closed = prev is not None and prev.gripper is not None and prev.gripper > cfg.grasp_threshold
        if not closed:
            for obj in self.objects.values():
                obj.attached = False
        elif not was_closed and frame.tcp is not None:
            self._attach_near(np.asarray(frame.tcp)[:3, 3] if prev is None or prev.tcp is None
                              else np.asarray(prev.tcp)[:3, 3])

    def _attach_near(self, tcp_xyz: np.ndarray) -> None:
        for obj in self.objects.values():
            if obj.raised and len(obj.points):
                centre = np.median(obj.points, axis=0)
                obj.attached = bool(np.linalg.norm(centre - tcp_xyz) < self.config.attach_radius)

    def predict(self, frame: Frame) -> dict[int, np.ndarray]:
        """Each object's points moved into this frame's time (also updates the state's points)."""
        self._update_attachment(frame)
        delta = self._motion(frame)
        out = {}
        for k, obj in self.objects.items():
            if obj.attached and delta is not None and len(obj.points):
                obj.points = obj.points @ delta[:3, :3].T + delta[:3, 3]
            out[k] = obj.points
        return out

    def _seed(self, frame: Frame, pts: np.ndarray) -> tuple[np.ndarray, int, float, np.ndarray]:
        """Where the moved points are seen in the new frame.

        Returns the seed mask, how many pixels were expected, the share of points the camera now
        sees *through* (the object left that place), and which points to keep in the model:
        those hidden behind something nearer or outside the view, since nothing contradicts them.
        """
        h, w = frame.shape
        seed = np.zeros((h, w), bool)
        if len(pts) == 0:
            return seed, 0, 0.0, np.zeros(0, bool)
        uv, z = project(pts, frame.K, frame.T_base_camera)
        keep = np.ones(len(pts), bool)
        with np.errstate(invalid="ignore"):
            u = np.round(uv[:, 0])
            v = np.round(uv[:, 1])
        inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        idx = np.flatnonzero(inside)
        u, v, z = u[idx].astype(int), v[idx].astype(int), z[idx]
        expected = np.zeros((h, w), bool)
        expected[v, u] = True
        d = np.asarray(frame.depth)[v, u]
        tol = self.config.visible_tol
        seen = (d > 0) & (np.abs(d - z) < tol)
        through = (d > 0) & (d > z + tol)
        keep[idx[seen | through]] = False  # seen again (replaced by this frame's pixels) or disproved
        gone = float(np.count_nonzero(through)) / max(len(z), 1)
        seed[v[seen], u[seen]] = True
        k = np.ones((3, 3), np.uint8)
        seed = cv2.morphologyEx(seed.astype(np.uint8), cv2.MORPH_CLOSE, k).astype(bool)
        n_exp = int(cv2.morphologyEx(expected.astype(np.uint8), cv2.MORPH_CLOSE, k).sum())
        return seed, n_exp, gone, keep

    def _resegment(self, scene: Scene, obj: TrackedObject, seed: np.ndarray, taken: np.ndarray) -> np.ndarray:
        """Grow the projected seed to what this frame shows: whole surfaces for raised objects,
        same-coloured table pixels for flat ones; then GrabCut."""
        cfg = self.config
        if not seed.any():
            return seed
        r = cfg.search_px
        near = cv2.dilate(seed.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)).astype(bool)
        # Colours the object never had (a black finger against a red cube) are never the object:
        # without this gate a grasped object slowly absorbs the gripper that moves with it.
        foreign = np.zeros_like(near)
        foreign[near] = palette_distance(scene.lab[near], obj.palette) > cfg.colour_gate
        if not obj.tablelike:  # the table's own shaded sides (in a hole, at an edge) are not the object
            foreign |= near & scene.tablelike
        seed = seed & ~foreign
        bg = taken | foreign
        grown = seed.copy()
        if obj.raised:
            parts = scene.parts
            ids, counts = np.unique(parts[seed & (parts > 0)], return_counts=True)
            n_seed = int(seed.sum())
            mine = []
            for p, c in zip(ids, counts, strict=True):
                size = int(np.count_nonzero(parts == p))
                if c >= 0.2 * n_seed or c >= 0.3 * size:
                    mine.append(int(p))
                    region = parts == p
                    # A surface much bigger than the object (the gripper holding it) only counts near the seed.
                    grown |= region if size <= 2 * max(n_seed, obj.area) else region & near
            bg |= (parts > 0) & ~np.isin(parts, mine)
            grown &= scene.off | seed
        else:
            grown |= near & ~scene.off & ~foreign
            bg |= scene.off & ~seed
        grown &= ~bg
        core = cv2.erode(seed.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & ~bg
        # GrabCut may only add: where the moved points are seen again, at the same depth and in the
        # object's colours, the object still is (a dark gripper beside a dark tray fools GrabCut).
        mask = grabcut_refine(scene, grown, core, bg, obj.raised, cfg.segment) | seed
        mask &= ~bg
        return keep_connected(mask, (), grown)

    def _recover(self, scene: Scene, obj: TrackedObject, taken: np.ndarray) -> np.ndarray:
        """The region of the object's colours closest to its last position (within recover_radius)."""
        cfg = self.config
        valid = np.isfinite(scene.height) & ~taken
        gate = np.zeros_like(valid)
        gate[valid] = palette_distance(scene.lab[valid], obj.palette) < cfg.colour_gate
        gate = cv2.morphologyEx(gate.astype(np.uint8), cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
        n, comp, stats, _ = cv2.connectedComponentsWithStats(gate, connectivity=8)
        if n <= 1 or obj.last_centre is None:
            return np.zeros_like(valid)
        last = obj.last_centre
        best, best_score = 0, 0.0
        ref = max(obj.area0, obj.area, 1)
        for c in range(1, n):
            area = int(stats[c, cv2.CC_STAT_AREA])
            if area < max(4, 0.1 * ref) or area > 6 * ref:
                continue
            centre = np.median(scene.points[comp == c], axis=0)
            d = float(np.linalg.norm(centre - last))
            if d > cfg.recover_radius:
                continue
            score = np.exp(-d / (0.5 * cfg.recover_radius)) * np.exp(-abs(np.log(area / ref)))
            if score > best_score:
                best, best_score = c, score
        return comp == best if best else np.zeros_like(valid)

    def track(self, frame: Frame) -> np.ndarray:
        if self._prev is None:
            raise SegmentError("tracker.track() before tracker.start()")
        check_frame(frame)
        scene = analyse(frame, self.config.segment)
        predicted = self.predict(frame)
        masks: dict[int, np.ndarray] = {}
        taken = np.zeros(frame.shape, bool)
        for k in sorted(self.objects):
            obj = self.objects[k]
            seed, expected, gone, keep = self._seed(frame, predicted[k])
            m = self._resegment(scene, obj, seed & ~taken, taken)
            lost = len(obj.points) == 0 or (m.sum() < self.config.keep_ratio * max(expected, 1) and gone > 0.5)
            if lost and obj.last_centre is not None:
                # It moved away faster than the search window (a cube dropping into a hole): look for
                # its colours near where it was, and re-segment from there.
                found = self._recover(scene, obj, taken)
                if found.any():
                    obj.raised = bool(np.count_nonzero(scene.off[found]) > 0.5 * found.sum())
                    m = self._resegment(scene, obj, found, taken)
                    keep[:] = False
            masks[k] = m
            taken |= m
            # The model is what this frame shows plus what is hidden (behind the gripper, under another
            # object), so a covered object comes back whole when it is uncovered.
            new_pts = scene.points[m & np.isfinite(scene.height)]
            if len(new_pts) or not keep.all():
                obj.points = self._subsample(np.concatenate([obj.points[keep], new_pts]))
            if m.any():
                obj.area = int(m.sum())
            if len(obj.points):
                obj.last_centre = np.median(obj.points, axis=0)
        self._prev = frame
        return compose(masks, frame.shape)


class OracleTracker:
    """The renderer's labels on every frame, numbered as the first frame's mask was."""

    name = "oracle"

    def __init__(self) -> None:
        self.mapping: dict[int, int] | None = None

    def start(self, frame: Frame, labels: np.ndarray) -> None:
        if frame.labels is None:
            raise SegmentError("the oracle tracker needs the renderer's labels (stand-in frames only)")
        renderer = np.asarray(frame.labels)
        labels = np.asarray(labels)
        mapping: dict[int, int] = {}
        for k in sorted(int(v) for v in np.unique(labels) if v > 0):
            vals, counts = np.unique(renderer[labels == k], return_counts=True)
            ok = (vals > 0) & (vals < ROBOT_LABEL)
            if ok.any():
                src = int(vals[ok][counts[ok].argmax()])
                mapping.setdefault(src, k)
        self.mapping = mapping or oracle_mapping(renderer, [])

    def track(self, frame: Frame) -> np.ndarray:
        if self.mapping is None:
            raise SegmentError("tracker.track() before tracker.start()")
        if frame.labels is None:
            raise SegmentError("the oracle tracker needs the renderer's labels (stand-in frames only)")
        return apply_mapping(np.asarray(frame.labels), self.mapping)

