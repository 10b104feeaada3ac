"""Replay episodes into a Rerun recording, with Rerun's own types.

`rerun mcap convert` reads our files too, but turns depth into a plain image and JSON into
blobs; decoding here lets the viewer show a placed pinhole camera, metric depth, the
back-projected cloud coloured by label, the TCP path and plots of joints, gripper and actions.
Policy rollouts also show what the policy saw and chose, under `world/policy`: its SGP cloud
coloured by category, placed by its reference frame; the predicted horizon as TCP positions;
the executed targets.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
from sgdapp.recorder import channels as ch
from sgdapp.recorder.reader import EpisodeReader

log = logging.getLogger(__name__)
TIMELINE = "episode_time"
FRAME_TIMELINE = "frame"
# Label colours for the annotation context: background grey, then distinct object colours.
_PALETTE = [(80, 80, 80), (230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48),
            (145, 30, 180), (70, 240, 240), (240, 50, 230), (210, 245, 60)]


@dataclass(frozen=True)
class ReplayConfig:
    """How much to log: the cloud is subsampled by `point_stride` in each image axis."""

    point_stride: int = 2
    max_depth_m: float = 5.0
    log_points: bool = True
    log_policy: bool = True  # the policy's view, where the episode has one
    skip_damaged: bool = False  # show the intact frames of a damaged episode (else it is an error)


def backproject(depth: np.ndarray, K: np.ndarray, T_base_camera: np.ndarray, stride: int = 1,
                max_depth: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame points of valid depth pixels, and their (row, col) pixel indices."""
    d = depth[::stride, ::stride]
    rows, cols = np.nonzero((d > 0) & (d < max_depth))
    z = d[rows, cols].astype(np.float64)
    v, u = rows * stride, cols * stride
    x = (u - K[0, 2]) * z / K[0, 0]
    y = (v - K[1, 2]) * z / K[1, 1]
    pc = np.stack([x, y, z], axis=1)
    pts = pc @ T_base_camera[:3, :3].T + T_base_camera[:3, 3]
    return pts, np.stack([v, u], axis=1)


def log_episode(ep: EpisodeReader, rec: rr.RecordingStream, prefix: str = "",
                config: ReplayConfig | None = None) -> int:
    """Log every frame of `ep` under `prefix`; returns the number of frames logged."""
    cfg = config or ReplayConfig()
    p = prefix.rstrip("/") + "/" if prefix else ""
    n = len(ep)
    rec.log(f"{p}world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log(f"{p}world", rr.AnnotationContext(
        [rr.AnnotationInfo(id=i, label="background" if i == 0 else f"object {i}", color=c)
         for i, c in enumerate(_PALETTE)]), static=True)
    if n == 0:
        return 0
    arrs = ep.load_arrays(rgb=False)
    t0 = float(arrs.t[0])
    H, W = arrs.depth.shape[1:]
    rec.log(f"{p}world/camera/image", rr.Pinhole(image_from_camera=arrs.K, resolution=[W, H],
                                                 camera_xyz=rr.ViewCoordinates.RDF), static=True)
    rec.log(f"{p}world/tcp_path", rr.LineStrips3D([arrs.tcp[:, :3, 3]], colors=[(255, 200, 0)]), static=True)
    names = [f"{p}robot/joints/{j}" for j in ch.JOINT_NAMES]
    for i in range(n):
        rec.set_time(TIMELINE, duration=float(arrs.t[i]) - t0)
        rec.set_time(FRAME_TIMELINE, sequence=i)
        Tbc, tcp = arrs.T_base_camera[i], arrs.tcp[i]
        rec.log(f"{p}world/camera", rr.Transform3D(translation=Tbc[:3, 3], mat3x3=Tbc[:3, :3]))
        fmt, data = ep.color_encoded(i)
        rec.log(f"{p}world/camera/image/color",
                rr.EncodedImage(contents=data, media_type="image/png" if fmt == "png" else "image/jpeg"))
        rec.log(f"{p}world/camera/image/depth", rr.DepthImage(arrs.depth[i], meter=1.0))
        labels = None if arrs.labels is None else arrs.labels[i]
        if labels is not None:
            rec.log(f"{p}world/camera/image/labels", rr.SegmentationImage(labels.astype(np.uint16)))
        if cfg.log_points:
            pts, pix = backproject(arrs.depth[i], arrs.K, Tbc, cfg.point_stride, cfg.max_depth_m)
            if labels is not None:
                rec.log(f"{p}world/points", rr.Points3D(pts, class_ids=labels[pix[:, 0], pix[:, 1]], radii=0.002))
            else:
                rgb = ep[i].rgb
                rec.log(f"{p}world/points", rr.Points3D(pts, colors=rgb[pix[:, 0], pix[:, 1]], radii=0.002))
        rec.log(f"{p}world/tcp", rr.Transform3D(translation=tcp[:3, 3], mat3x3=tcp[:3, :3]),
                rr.TransformAxes3D(axis_length=0.05))
        for name, val in zip(names, arrs.q[i], strict=True):
            rec.log(name, rr.Scalars(float(val)))
        rec.log(f"{p}robot/gripper", rr.Scalars(float(arrs.gripper[i])))
        a = arrs.action[i]
        if np.all(np.isfinite(a)):
            for k, val in zip(("dx", "dy", "dz", "gripper"), a, strict=True):
                rec.log(f"{p}action/{k}", rr.Scalars(float(val)))
            rec.log(f"{p}action/dyaw", rr.Scalars(float(arrs.delta_yaw[i])))
    if cfg.log_policy and ep.has_policy_view:
        log_policy_view(ep, rec, p, t0)
    for evt in ep.events():
        t = float(evt.get("timestamp", t0)) - t0
        rec.set_time(TIMELINE, duration=max(t, 0.0))
        rec.set_time(FRAME_TIMELINE, sequence=int(evt.get("frame", 0)))
        name = str(evt.get("event", "?"))
        detail = {k: v for k, v in (evt.get("detail") or {}).items() if k != "meta"}
        level = rr.TextLogLevel.WARN if name in ("discard", "drop") else rr.TextLogLevel.INFO
        rec.log(f"{p}events", rr.TextLog(f"{name} {detail}" if detail else name, level=level))
    return n


def log_policy_view(ep: EpisodeReader, rec: rr.RecordingStream, p: str, t0: float) -> None:
    """The policy's clouds, predicted chunks and executed targets, at the frames they belong to."""
    root = f"{p}world/policy"
    rec.log(root, rr.AnnotationContext(
        [rr.AnnotationInfo(id=i, label="background" if i == 0 else f"category {i}", color=c)
         for i, c in enumerate(_PALETTE)]), static=True)
    times = ep.frame_times()
    for step in ep.policy_steps():
        rec.set_time(TIMELINE, duration=step.t - t0)
        rec.set_time(FRAME_TIMELINE, sequence=step.index)
        T = step.T_base_reference
        rec.log(f"{root}/reference", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]),
                rr.TransformAxes3D(axis_length=0.03))
        if step.points is not None:
            cats = step.categories if step.categories is not None else np.zeros(len(step.points), np.int64)
            rec.log(f"{root}/reference/cloud", rr.Points3D(step.points, class_ids=cats, radii=0.003))
        if step.chunk is not None:
            xyz = step.chunk[:, :3, 3]
            rec.log(f"{root}/chunk", rr.Points3D(xyz, colors=[(0, 200, 255)], radii=0.006))
            rec.log(f"{root}/chunk/path", rr.LineStrips3D([xyz], colors=[(0, 200, 255)]))
    idx, targets = ep.targets()
    if len(idx):
        rec.log(f"{root}/target_path", rr.LineStrips3D([targets[:, :3, 3]], colors=[(255, 80, 0)]), static=True)
    for i, T in zip(idx, targets, strict=True):
        rec.set_time(TIMELINE, duration=float(times[i]) - t0)
        rec.set_time(FRAME_TIMELINE, sequence=int(i))
        rec.log(f"{root}/target", rr.Points3D([T[:3, 3]], colors=[(255, 80, 0)], radii=0.006))


def save_rrd(episodes: list[tuple[str, Path]], out: str | Path, application_id: str = "sgdapp",
             config: ReplayConfig | None = None) -> dict[str, int]:
    """Log (prefix, episode path) pairs into one recording saved at `out`; frames per prefix.
    The recording is written beside `out` and moved there once whole, so an episode that cannot
    be read leaves an existing `out` as it was."""
    out = Path(out)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    rec = rr.RecordingStream(application_id)
    rec.save(str(tmp))
    counts = {}
    done = False
    damaged = "skip" if config is not None and config.skip_damaged else "error"
    try:
        for prefix, path in episodes:
            with EpisodeReader(path, damaged=damaged) as ep:
                if ep.unrepaired_lost_frames:
                    log.warning("%s; showing the other %d frames", ep.damage_text(), len(ep))
                counts[prefix or str(path)] = log_episode(ep, rec, prefix, config)
        done = True
    finally:
        rec.flush()
        rec.disconnect()
        if done:
            os.replace(tmp, out)
        else:
            tmp.unlink(missing_ok=True)
    return counts
