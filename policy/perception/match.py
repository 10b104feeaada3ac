"""Find the first episode's objects again in a later episode's first frame.

The user clicks the objects once, on episode 0. For every later episode each object is
described by what survives a new start position: its colours, whether it stands off the table
or lies flat on it, and its size in square metres (not pixels, so moving away from the camera
does not change it). Candidate regions of the new frame are scored against each description,
objects are assigned to candidates one-to-one, and a click is re-seeded at the interior point
of the winner. Each `Match` carries its score so a screen can ask the user to correct the weak ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from sgdapp.policy.perception.click import ClickConfig, Scene, analyse
from sgdapp.policy.perception.segment import ROBOT_LABEL, ClickPoint, Frame, SegmentError
from sgdapp.policy.perception.tracker import palette, palette_distance


@dataclass(frozen=True)
class MatchConfig:
    segment: ClickConfig = field(default_factory=ClickConfig)
    palette_size: int = 4
    colour_gate: float = 20.0  # Lab distance to the object's palette that still counts as its colour
    min_area_ratio: float = 0.15  # candidates smaller than this share of the object are noise
    distance_scale: float = 0.4  # m: how strongly a far-away candidate is penalised
    min_score: float = 0.35  # below this a match is reported as needing the user's review


@dataclass(frozen=True)
class ObjectModel:
    """What is known of one object from the reference episode's first mask."""

    obj: int
    palette: np.ndarray  # (k, 3) CIELAB
    raised: bool
    area_m2: float
    centroid: np.ndarray  # (3,) base frame


@dataclass(frozen=True)
class Match:
    """Where object `obj` was found: the click to re-seed it with, and how sure the match is."""

    obj: int
    click: ClickPoint | None  # None: not found
    score: float  # 0 (no idea) .. 1 (same colour, size and place)
    ok: bool  # score >= MatchConfig.min_score
    reason: str


def describe(frame: Frame, labels: np.ndarray, cfg: MatchConfig = MatchConfig()) -> list[ObjectModel]:
    """Describe every object of a label image (objects with no pixels are left out)."""
    scene = analyse(frame, cfg.segment)
    labels = np.asarray(labels)
    out = []
    for k in sorted(int(v) for v in np.unique(labels) if 0 < v < ROBOT_LABEL):
        m = labels == k
        good = m & np.isfinite(scene.height)
        if not good.any():
            continue
        out.append(ObjectModel(
            obj=k, palette=palette(scene.lab[m], cfg.palette_size),
            raised=bool(np.count_nonzero(scene.off[m]) > 0.5 * m.sum()),
            area_m2=pixel_area_m2(frame, good), centroid=np.median(scene.points[good], axis=0)))
    return out


def pixel_area_m2(frame: Frame, mask: np.ndarray) -> float:
    """Approximate area of a mask on the object's surface: each pixel covers (z/fx)(z/fy) m²."""
    z = np.asarray(frame.depth, np.float64)[mask]
    z = z[z > 0]
    return float(np.sum(z * z) / (frame.K[0][0] * frame.K[1][1]))


def _interior(mask: np.ndarray) -> tuple[float, float]:
    d = cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
    y, x = np.unravel_index(int(d.argmax()), d.shape)
    return float(x), float(y)


def candidates(scene: Scene, model: ObjectModel, frame: Frame, cfg: MatchConfig) -> list[tuple[np.ndarray, float]]:
    """Regions of the frame with the object's colours and depth kind, each with its score."""
    valid = np.isfinite(scene.height)
    kind = scene.off if model.raised else (valid & ~scene.off)
    mask = kind & (palette_distance(scene.lab, model.palette) < cfg.colour_gate)
    mask = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
    n, comp, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    out = []
    for c in range(1, n):
        if stats[c, cv2.CC_STAT_AREA] < 4:
            continue
        region = comp == c
        area = pixel_area_m2(frame, region)
        ratio = area / max(model.area_m2, 1e-9)
        if ratio < cfg.min_area_ratio:
            continue
        pts = scene.points[region & valid]
        centre = np.median(pts, axis=0) if len(pts) else model.centroid
        colour = float(np.mean(palette_distance(scene.lab[region], model.palette)))
        score = (np.exp(-abs(np.log(ratio))) * np.exp(-colour / cfg.colour_gate)
                 * np.exp(-float(np.linalg.norm(centre[:2] - model.centroid[:2])) / cfg.distance_scale))
        out.append((region, float(score) ** (1 / 3)))  # geometric mean of the three terms
    return out


def match_objects(models: list[ObjectModel], frame: Frame, cfg: MatchConfig = MatchConfig()) -> list[Match]:
    """One re-seeded click per reference object, assigned one-to-one (Hungarian on -log score)."""
    if not models:
        raise SegmentError("the reference mask has no objects to match")
    scene = analyse(frame, cfg.segment)
    cands = [candidates(scene, m, frame, cfg) for m in models]
    regions: list[np.ndarray] = []
    cost_cols: list[np.ndarray] = []
    for i, cs in enumerate(cands):
        for region, score in cs:
            col = np.full(len(models), 1e6)  # a region found for one object is no candidate for another
            col[i] = -np.log(max(score, 1e-9))
            regions.append(region)
            cost_cols.append(col)
    if not regions:
        return [Match(m.obj, None, 0.0, False, "no region of its colour found") for m in models]
    cost = np.stack(cost_cols, axis=1)
    rows, cols = linear_sum_assignment(cost)
    chosen = dict(zip(rows.tolist(), cols.tolist(), strict=True))
    out = []
    for i, m in enumerate(models):
        j = chosen.get(i)
        if j is None or cost[i, j] >= 1e6:
            out.append(Match(m.obj, None, 0.0, False, "no region of its colour found"))
            continue
        score = float(np.exp(-cost[i, j]))
        x, y = _interior(regions[j])
        ok = score >= cfg.min_score
        out.append(Match(m.obj, ClickPoint(x, y, True, m.obj), score, ok,
                         "matched" if ok else "weak match: please check"))
    return out
