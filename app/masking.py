"""Masking a dataset: the glue between the recorder's episodes and the segmenters and trackers.

Both `sgdapp mask --headless` and the interactive mask screen drive a `MaskSession`:

    session = MaskSession.open("data/pick", MaskOptions(segmenter="click"))
    ref = session.episodes[0]
    frame = session.frame(ref)                       # first frame, as a policy.segment.Frame
    labels = session.segment(frame, points)          # after every click: cheap, cached per frame
    session.set_reference(frame, labels, points)     # the user pressed enter
    result = session.mask_episode(ref, labels)       # track through the episode, write /labels
    for entry in session.episodes[1:]:
        prop = session.propose(entry)                # matched clicks + labels + scores
        # show prop.labels; if any(not m.ok for m in prop.matches), let the user fix prop.points
        session.mask_episode(entry, prop.labels, matches=prop.matches)

`mask_dataset` runs exactly that loop without a screen.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sgdapp.drivers.interfaces import Observation, SgdappError
from sgdapp.policy.perception.match import Match, describe, match_objects
from sgdapp.policy.perception.segment import (
    ROBOT_LABEL,
    ClickPoint,
    Frame,
    OracleSegmenter,
    Segmenter,
    SegmentError,
    Tracker,
    apply_mapping,
    label_ious,
    oracle_mapping,
)
from sgdapp.recorder.dataset import Dataset, DatasetError, EpisodeEntry
from sgdapp.recorder.reader import EpisodeArrays, EpisodeError, EpisodeReader

SEGMENTERS = ("click", "sam", "oracle")
TRACKERS = ("reproject", "cutie", "oracle")


class MaskingError(SgdappError, RuntimeError):
    """Masking cannot go on (bad clicks, no oracle, unreadable episode); the message says why."""


@dataclass(frozen=True)
class MaskOptions:
    """Which backends to use. checkpoint feeds `sam` or `cutie`; tracker_checkpoint `cutie` when both do."""

    segmenter: str = "click"
    tracker: str = "reproject"
    checkpoint: Path | None = None
    tracker_checkpoint: Path | None = None
    sam_model: str | None = None  # vit_t (MobileSAM), vit_b, vit_l, vit_h; None: read from the checkpoint

    @property
    def source(self) -> str:
        """What is written as the labels' source in the episode metadata, e.g. "click+reproject"."""
        return f"{self.segmenter}+{self.tracker}"


# --- backends ----------------------------------------------------------------------------
def make_segmenter(name: str, checkpoint: Path | None = None, sam_model: str | None = None) -> Segmenter:
    """A segmenter by name; `sam` needs a checkpoint file (the project never downloads weights)."""
    if name == "click":
        from sgdapp.policy.perception.click import ClickSegmenter

        return ClickSegmenter()
    if name == "oracle":
        return OracleSegmenter()
    if name == "sam":
        if checkpoint is None:
            raise MaskingError("the sam segmenter needs --checkpoint PATH (a SAM or MobileSAM state dict); "
                               "sgdapp never downloads weights")
        from sgdapp.policy.perception.sam import SamSegmenter

        try:
            return SamSegmenter.from_checkpoint(checkpoint, model_type=sam_model)
        except (SegmentError, OSError) as exc:
            raise MaskingError(str(exc)) from exc
    raise MaskingError(f"unknown segmenter {name!r}; choose one of {', '.join(SEGMENTERS)}")


def make_tracker(name: str, checkpoint: Path | None = None) -> Tracker:
    """A tracker by name; `cutie` needs a checkpoint file."""
    if name == "reproject":
        from sgdapp.policy.perception.tracker import ReprojectTracker

        return ReprojectTracker()
    if name == "oracle":
        from sgdapp.policy.perception.tracker import OracleTracker

        return OracleTracker()
    if name == "cutie":
        if checkpoint is None:
            raise MaskingError("the cutie tracker needs a checkpoint (--checkpoint, or --tracker-checkpoint "
                               "when the segmenter takes one too); sgdapp never downloads weights")
        from sgdapp.policy.perception.cutie import CutieTracker

        try:
            return CutieTracker.from_checkpoint(checkpoint)
        except (SegmentError, OSError) as exc:
            raise MaskingError(str(exc)) from exc
    raise MaskingError(f"unknown tracker {name!r}; choose one of {', '.join(TRACKERS)}")


# --- episodes as frames ------------------------------------------------------------------
def sim_object_names(task: str, count: int) -> list[str] | None:
    """The stand-in task's object names in click order, when the count fits."""
    try:
        from sgdapp.sim.tasks import TASKS
    except Exception:  # pragma: no cover - the sim is part of the install
        return None
    t = TASKS.get(task)
    if t is None or count > len(t.labelled_bodies):
        return None
    return list(t.labelled_bodies[:count])


class EpisodeFrames:
    """One episode's frames for masking, decoded one at a time (a long real-robot episode does not fit
    in memory as arrays).

    `renderer_labels(i)` gives the stand-in renderer's labels (255 = robot) when they can be had: as
    recorded, if the `/labels` channel was never rewritten, or else by replaying the recorded
    actions in the stand-in from the episode's seed (checked against the recorded depth).
    """

    def __init__(self, path: Path, want_renderer: bool = False) -> None:
        self.path = Path(path)
        try:
            self._reader = EpisodeReader(self.path)
        except EpisodeError as exc:
            raise MaskingError(str(exc)) from exc
        self.meta: dict[str, Any] = dict(self._reader.metadata)
        if len(self._reader) == 0:
            self.close()
            raise MaskingError(f"{self.path}: the episode has no complete frames")
        first = self._step(0)
        self.shape: tuple[int, int] = (int(first.rgb.shape[0]), int(first.rgb.shape[1]))
        self._replayed: np.ndarray | None = None
        self.renderer_source: str | None = None
        if want_renderer:
            self.renderer_source = self._find_renderer(first.labels)

    def __len__(self) -> int:
        return len(self._reader)

    def _step(self, i: int):
        try:
            return self._reader[i]
        except EpisodeError as exc:
            raise MaskingError(str(exc)) from exc

    def frame(self, i: int) -> Frame:
        s = self._step(i)
        if s.rgb is None or s.depth is None:
            raise MaskingError(f"{self.path}: frame {i} has no colour or depth image")
        return Frame(rgb=s.rgb, depth=s.depth, K=s.K, T_base_camera=s.T_base_camera, tcp=s.tcp,
                     gripper=float(s.gripper), labels=self._renderer_of(i, s.labels))

    def renderer_labels(self, i: int) -> np.ndarray | None:
        """The renderer's labels of frame i, or None when this episode has none."""
        return self._renderer_of(i, self._step(i).labels if self.renderer_source == "recorded" else None)

    def _renderer_of(self, i: int, recorded: np.ndarray | None) -> np.ndarray | None:
        if self.renderer_source == "recorded":
            return recorded
        if self.renderer_source == "replayed" and self._replayed is not None:
            return self._replayed[i].astype(np.int32)
        return None

    def _find_renderer(self, first_labels: np.ndarray | None) -> str:
        if self.meta.get("robot") != "sim":
            raise MaskingError(f"{self.path.name}: the oracle needs the stand-in's renderer labels; this episode "
                               f"was recorded on robot {self.meta.get('robot')!r}")
        if "labels" not in self.meta and first_labels is not None and np.any(first_labels == ROBOT_LABEL):
            return "recorded"
        try:
            arrays = self._reader.load_arrays(rgb=False, labels=False)
        except EpisodeError as exc:
            raise MaskingError(str(exc)) from exc
        self._replayed = resimulate_labels(self.path, self.meta, arrays)
        return "replayed"

    def close(self) -> None:
        self._reader.close()


def resimulate_labels(path: Path, meta: dict[str, Any], arrays: EpisodeArrays, depth_tol: float = 0.002) -> np.ndarray:
    """Replay an episode's recorded actions in the stand-in and render the renderer's labels (uint8).

    Needed once `/labels` holds a mask rather than the renderer's output. The stand-in is
    deterministic for a seed; the replay is checked frame by frame against the recorded depth,
    so an episode that cannot be reproduced (teleoperated outside SimEnv.step, camera moved)
    fails loudly instead of giving a wrong ground truth.
    """
    from sgdapp.drivers.interfaces import Action
    from sgdapp.sim.env import SimConfig, SimEnv

    extra = meta.get("extra") or {}
    try:
        cfg = SimConfig(width=int(meta["width"]), height=int(meta["height"]),
                        region_scale=float(extra.get("region_scale", 1.0)),
                        control_hz=float(extra.get("control_hz", 10.0)))
        env = SimEnv(str(meta["task"]), cfg)
        seed = int(meta["seed"])
    except (KeyError, TypeError, ValueError) as exc:
        raise MaskingError(f"{path.name}: cannot replay the episode in the stand-in ({exc})") from exc
    try:
        if not np.allclose(env.camera_info.T_base_camera, arrays.T_base_camera[0], atol=1e-6):
            raise MaskingError(f"{path.name}: the recorded camera pose is not the stand-in's nominal one; "
                               "cannot replay for the oracle")
        out = np.zeros(arrays.depth.shape, np.uint8)  # renderer labels are 0..255
        obs = env.reset(seed)
        for i in range(len(arrays)):
            if i:
                a = arrays.action[i - 1]
                if not np.all(np.isfinite(a)):
                    raise MaskingError(f"{path.name}: frame {i - 1} has no action; cannot replay for the oracle")
                obs = env.step(Action(a[:3].copy(), float(a[3]), float(arrays.delta_yaw[i - 1]), "expert"))
            rec = arrays.depth[i]
            both = (rec > 0) & (obs.depth > 0) & (obs.depth < 65.0)
            if both.any() and np.median(np.abs(obs.depth[both] - rec[both])) > depth_tol:
                raise MaskingError(f"{path.name}: frame {i}: the replay differs from the recording; "
                                   "the oracle is not available for this episode")
            out[i] = obs.labels
        return out
    finally:
        env.close()


# --- one session -------------------------------------------------------------------------
@dataclass
class Proposal:
    """A later episode's first-frame mask, made from the reference by matching."""

    entry: EpisodeEntry
    frame: Frame
    points: list[ClickPoint]
    labels: np.ndarray
    matches: list[Match]

    @property
    def needs_review(self) -> bool:
        return any(not m.ok for m in self.matches)


@dataclass
class EpisodeMaskResult:
    entry: EpisodeEntry
    frames: int
    objects: int
    seconds: float
    matches: list[Match] | None = None  # None for the reference episode
    iou_first: dict[int, float] | None = None  # against the oracle, when asked
    iou_mean: dict[int, float] | None = None
    iou_last: dict[int, float] | None = None


ProgressFn = Callable[[int, int], None]  # (frames done, frames in the episode)


@dataclass
class MaskSession:
    """Mask the episodes of one dataset with one segmenter and one tracker (see the module docstring)."""

    dataset: Dataset
    options: MaskOptions
    episodes: list[EpisodeEntry]
    compare_oracle: bool = False
    segmenter: Segmenter = field(init=False)
    tracker: Tracker = field(init=False)  # reused per episode: `start()` resets it
    _reference: tuple[Frame, np.ndarray, list[ClickPoint]] | None = field(default=None, init=False)
    _models: list | None = field(default=None, init=False)
    _oracle_map: dict[int, int] | None = field(default=None, init=False)
    _cache: dict[int, EpisodeFrames] = field(default_factory=dict, init=False)

    def __post_init__(self) -> None:
        opts = self.options
        if opts.segmenter not in SEGMENTERS:
            raise MaskingError(f"unknown segmenter {opts.segmenter!r}; choose one of {', '.join(SEGMENTERS)}")
        if opts.tracker not in TRACKERS:
            raise MaskingError(f"unknown tracker {opts.tracker!r}; choose one of {', '.join(TRACKERS)}")
        self.segmenter = make_segmenter(opts.segmenter, opts.checkpoint if opts.segmenter == "sam" else None,
                                        opts.sam_model)
        self.tracker = make_tracker(opts.tracker, self._tracker_checkpoint())  # fails now, not after the clicks

    @classmethod
    def open(cls, path: str | Path, options: MaskOptions, episodes: Sequence[int] | None = None,
             compare_oracle: bool = False) -> MaskSession:
        """Open a dataset for masking; `episodes` are episode ids (default: every indexed episode)."""
        try:
            ds = Dataset.open(path, strict=True)
        except DatasetError as exc:
            raise MaskingError(str(exc)) from exc
        entries = ds.episodes(include_incomplete=True, include_failed=True)
        if episodes is not None:
            known = {e.id: e for e in entries}
            missing = [i for i in episodes if i not in known]
            if missing:
                raise MaskingError(f"{ds.root}: no episode(s) {', '.join(map(str, missing))}; the dataset has "
                                   f"{', '.join(str(e.id) for e in entries) or 'none'}")
            entries = [known[i] for i in episodes]
        if not entries:
            raise MaskingError(f"{ds.root}: no episodes to mask")
        return cls(ds, options, entries, compare_oracle)

    def _tracker_checkpoint(self) -> Path | None:
        o = self.options
        if o.tracker != "cutie":
            return None
        return o.tracker_checkpoint or (o.checkpoint if o.segmenter != "sam" else None)

    @property
    def needs_renderer(self) -> bool:
        return self.compare_oracle or "oracle" in (self.options.segmenter, self.options.tracker)

    def frames(self, entry: EpisodeEntry) -> EpisodeFrames:
        """The episode's frames (cached for the episode being worked on only: they are large)."""
        if entry.id not in self._cache:
            for old in self._cache.values():
                old.close()
            self._cache.clear()
            self._cache[entry.id] = EpisodeFrames(entry.path, want_renderer=self.needs_renderer)
        return self._cache[entry.id]

    def frame(self, entry: EpisodeEntry, i: int = 0) -> Frame:
        return self.frames(entry).frame(i)

    def segment(self, frame: Frame, points: Sequence[ClickPoint]) -> np.ndarray:
        """The label image for the clicks so far (the interactive screen calls this after each click)."""
        try:
            return self.segmenter.segment(frame, list(points))
        except SegmentError as exc:
            raise MaskingError(str(exc)) from exc

    def set_reference(self, frame: Frame, labels: np.ndarray, points: Sequence[ClickPoint] = ()) -> None:
        """The accepted first-episode mask, from which later episodes are matched."""
        if not np.any(labels > 0):
            raise MaskingError("the mask is empty: click at least one object")
        self._reference = (frame, np.asarray(labels), list(points))
        self._models = describe(frame, labels)
        if frame.labels is not None:
            self._oracle_map = {}
            renderer = np.asarray(frame.labels)
            for k in sorted(int(v) for v in np.unique(labels) if v > 0):
                vals, counts = np.unique(renderer[labels == k], return_counts=True)
                ok = (vals > 0) & (vals < ROBOT_LABEL)
                if ok.any():
                    self._oracle_map.setdefault(int(vals[ok][counts[ok].argmax()]), k)

    def propose(self, entry: EpisodeEntry) -> Proposal:
        """Re-seed the reference's objects in this episode's first frame and segment them."""
        if self._reference is None or self._models is None:
            raise MaskingError("mask the first episode before proposing masks for the others")
        frame = self.frame(entry)
        if isinstance(self.segmenter, OracleSegmenter) and frame.labels is not None:
            mapping = self._oracle_map or oracle_mapping(np.asarray(frame.labels), [])
            labels = apply_mapping(np.asarray(frame.labels), mapping)
            matches = [Match(k, None, 1.0, bool(np.any(labels == k)), "oracle") for k in sorted(mapping.values())]
            return Proposal(entry, frame, [], labels, matches)
        try:
            matches = match_objects(self._models, frame)
        except SegmentError as exc:
            raise MaskingError(f"episode {entry.id}: {exc}") from exc
        points = [m.click for m in matches if m.click is not None]
        labels = self.segment(frame, points) if points else np.zeros(frame.shape, np.int32)
        return Proposal(entry, frame, points, labels, matches)

    def track(self, entry: EpisodeEntry, first: np.ndarray, progress: ProgressFn | None = None) -> np.ndarray:
        """(T, H, W) uint16 labels: `first` on frame 0, the tracker's output after it.

        Raise from `progress` to abandon the episode: nothing is written until `write`.
        """
        frames = self.frames(entry)
        tracker = self.tracker
        if first.shape != frames.shape or first.min(initial=0) < 0 or first.max(initial=0) > 65535:
            raise MaskingError(f"episode {entry.id}: the first mask must be a {frames.shape} label image in 0..65535")
        out = np.zeros((len(frames), *frames.shape), np.uint16)
        out[0] = first
        try:
            tracker.start(frames.frame(0), first)
            for i in range(1, len(frames)):
                out[i] = tracker.track(frames.frame(i))
                if progress is not None:
                    progress(i + 1, len(frames))
        except SegmentError as exc:
            raise MaskingError(f"episode {entry.id}: {exc}") from exc
        return out

    def close(self) -> None:
        """Close the episode file held open for reading."""
        for old in self._cache.values():
            old.close()
        self._cache.clear()

    def write(self, entry: EpisodeEntry, labels: np.ndarray) -> EpisodeEntry:
        """Replace the episode's `/labels` channel through the recorder (atomic; index sha updated)."""
        count = int(labels.max(initial=0))
        names = sim_object_names(str(self.frames(entry).meta.get("task", "")), count)
        try:
            with self.dataset.lock():
                return self.dataset.write_labels(entry, labels, source=self.options.source, objects=names)
        except (DatasetError, EpisodeError) as exc:
            raise MaskingError(str(exc)) from exc

    def mask_episode(self, entry: EpisodeEntry, first: np.ndarray, matches: list[Match] | None = None,
                     progress: ProgressFn | None = None) -> EpisodeMaskResult:
        """Track from an accepted first mask, write the labels, and (if asked) score them against the oracle."""
        t0 = time.perf_counter()
        labels = self.track(entry, first, progress)
        result = EpisodeMaskResult(entry, len(labels), int(first.max(initial=0)), 0.0, matches)
        frames = self.frames(entry)
        if self.compare_oracle and frames.renderer_source is not None:
            objs = sorted(int(v) for v in np.unique(first) if v > 0)
            mapping = self._oracle_map or {k: k for k in objs}
            per = [label_ious(labels[i], apply_mapping(frames.renderer_labels(i), mapping), objs)
                   for i in range(len(labels))]
            result.iou_first, result.iou_last = per[0], per[-1]
            result.iou_mean = {k: float(np.mean([p[k] for p in per])) for k in objs}
        self.write(entry, labels)
        result.seconds = time.perf_counter() - t0
        return result


def mask_dataset(path: str | Path, options: MaskOptions, points: Sequence[ClickPoint] = (),
                 episodes: Sequence[int] | None = None, compare_oracle: bool = False,
                 log: Callable[[str], None] = print, progress: ProgressFn | None = None) -> list[EpisodeMaskResult]:
    """Headless masking: clicks on the first episode, matching and tracking for all of them."""
    session = MaskSession.open(path, options, episodes, compare_oracle)
    try:
        ref = session.episodes[0]
        frame = session.frame(ref)
        if not points and options.segmenter != "oracle":
            raise MaskingError(f"the {options.segmenter} segmenter needs clicks: --points x,y[,object] ...")
        first = session.segment(frame, points)
        if not np.any(first > 0):
            raise MaskingError(f"episode {ref.id}: the clicks selected nothing; check --points against the first frame")
        session.set_reference(frame, first, points)
        results = [session.mask_episode(ref, first, progress=progress)]
        log(describe_result(results[-1]))
        for entry in session.episodes[1:]:
            prop = session.propose(entry)
            for m in prop.matches:
                if not m.ok:
                    log(f"warning: episode {entry.id}: object {m.obj}: {m.reason} (score {m.score:.2f}); "
                        "correct it in the mask screen")
            results.append(session.mask_episode(entry, prop.labels, prop.matches, progress))
            log(describe_result(results[-1]))
    finally:
        session.close()
    return results


def describe_result(r: EpisodeMaskResult) -> str:
    """One log line per masked episode."""
    line = f"episode {r.entry.id:6d}  {r.frames:4d} frames  {r.objects} object(s)  {r.seconds:5.1f} s"
    if r.matches is not None:
        line += "  matched " + ", ".join(f"{m.obj}:{m.score:.2f}{'' if m.ok else '?'}" for m in r.matches)
    if r.iou_mean is not None:
        def fmt(d: dict[int, float] | None) -> str:
            return "/".join(f"{v:.2f}" for v in (d or {}).values())

        line += f"  IoU vs oracle first {fmt(r.iou_first)} mean {fmt(r.iou_mean)} last {fmt(r.iou_last)}"
    return line + f"  -> {r.entry.file} /labels"


# --- labels for the closed loop (deploy and eval) ---------------------------------------
def obs_frame(obs: Observation):
    """An Observation as the segmenters' Frame."""
    return Frame(rgb=obs.rgb, depth=obs.depth, K=obs.K, T_base_camera=obs.T_base_camera, tcp=obs.tcp,
                 gripper=float(obs.gripper), labels=obs.labels)


class TrackingLabeler:
    """The accepted first-frame mask, carried on by a tracker (reproject by default)."""

    def __init__(self, first: np.ndarray, tracker: Any) -> None:
        self._first, self.tracker = np.asarray(first, np.int32), tracker

    def first(self, obs: Observation) -> np.ndarray:
        self.tracker.start(obs_frame(obs), self._first)
        return self._first

    def next(self, obs: Observation) -> np.ndarray:
        return np.asarray(self.tracker.track(obs_frame(obs)), np.int32)


def simulated_clicks(labels: np.ndarray, n_objects: int) -> list[ClickPoint]:
    """One positive click per object, where a careful user would put it: the object pixel
    farthest from the object's outline (from the renderer's labels; stand-in only)."""
    import cv2

    clicks = []
    for k in range(1, n_objects + 1):
        mask = (np.asarray(labels) == k).astype(np.uint8)
        if not mask.any():
            continue
        dist = cv2.distanceTransform(np.pad(mask, 1), cv2.DIST_L2, 3)[1:-1, 1:-1]
        y, x = np.unravel_index(int(np.argmax(dist)), dist.shape)
        clicks.append(ClickPoint(float(x), float(y), True, k))
    return clicks


class ClickTrackLabeler:
    """The user's path in the stand-in: one click per object on the first frame, the click
    segmenter, then the tracker for every later frame."""

    def __init__(self, n_objects: int, segmenter: str = "click", tracker: str = "reproject") -> None:
        self.n_objects = n_objects
        self.segmenter = make_segmenter(segmenter)
        self.tracker = make_tracker(tracker)

    def first(self, obs) -> np.ndarray:
        if obs.labels is None:
            raise MaskingError("simulated clicks need the renderer's labels (the stand-in)")
        frame = obs_frame(obs)
        labels = np.asarray(self.segmenter.segment(frame, simulated_clicks(obs.labels, self.n_objects)), np.int32)
        self.tracker.start(frame, labels)
        return labels

    def next(self, obs) -> np.ndarray:
        return np.asarray(self.tracker.track(obs_frame(obs)), np.int32)
