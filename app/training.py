"""Glue between the recorder and the policy trainer: dataset folder -> arrays -> Frames cache.

policy/ only takes arrays; this module reads episodes through `sgdapp.recorder`, decides
which ones are usable, and keeps the SGP point-cloud cache beside the dataset
(`<dataset>/.sgp-cache/<key>.npz`, keyed by the SGP settings and the episode files' hashes).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
from sgdapp.app.errors import CliError
from sgdapp.policy.config import PolicyConfig
from sgdapp.policy.data import Frames, build_frames, cache_key, load_frames, save_frames
from sgdapp.policy.errors import EmptyCloudError

CACHE_DIR = ".sgp-cache"


def usable_entries(dataset: str | Path, include_incomplete: bool = False, include_failed: bool = False) -> list:
    """Index entries to train on; a CliError when the dataset cannot be opened or has none."""
    from sgdapp.recorder.dataset import Dataset, DatasetError

    try:
        ds = Dataset.open(dataset)
    except (DatasetError, OSError, ValueError) as exc:
        raise CliError(f"cannot open dataset {dataset}: {exc}") from exc
    entries = ds.episodes(include_incomplete=include_incomplete, include_failed=include_failed)
    if not entries:
        total = len(ds.episodes(include_incomplete=True, include_failed=True))
        raise CliError(
            f"dataset {dataset} has no usable episodes ({total} in all; incomplete and failed ones are "
            "left out unless --include-incomplete / --include-failed)"
        )
    return entries


def clean_actions(arrays: dict[str, Any], where: str) -> dict[str, Any]:
    """Drop trailing frames without an action; fill rare gaps (dropped messages) with a hold."""
    a = np.asarray(arrays["action"], np.float64)
    missing = ~np.all(np.isfinite(a), axis=1)
    if missing.all():
        raise CliError(f"{where}: no frame has an action")
    last = int(np.flatnonzero(~missing)[-1]) + 1
    if last < len(a):
        arrays = {
            k: (v[:last] if isinstance(v, np.ndarray) and k != "K" and len(v) == len(a) else v)
            for k, v in arrays.items()
        }
        a, missing = a[:last], missing[:last]
    if missing.any():
        if missing.mean() > 0.1:
            raise CliError(f"{where}: {int(missing.sum())} of {len(a)} frames have no action")
        a = a.copy()
        for i in np.flatnonzero(missing):
            a[i] = [0.0, 0.0, 0.0, a[i - 1, 3] if i > 0 else 0.0]
        arrays = arrays | {"action": a}
    return arrays


def load_episode(entry, skip_damaged: bool = False, log: Callable[[str], None] = print) -> list[dict[str, Any]]:
    """One episode's arrays (no colour) as the dicts that policy.data expects: one per run of
    consecutive frames, so a training sample never spans frames that were not neighbours (one
    for a sound episode; more where damage, or a repair of it, took frames out). Damaged frames
    are an error unless `skip_damaged`, which leaves them out with a warning."""
    from sgdapp.recorder.reader import EpisodeReader, frame_ranges

    try:
        with EpisodeReader(entry.path, damaged="skip" if skip_damaged else "error") as ep:
            if ep.unrepaired_lost_frames:
                log(f"warning: {ep.damage_text()}; training on the other {len(ep)} frames")
            arr = ep.load_arrays(rgb=False)
            segments = ep.segments()
            lost = ep.lost_frames
    except Exception as exc:  # the reader raises its own error types for broken files
        raise CliError(f"cannot read episode {entry.id} ({entry.path}): {exc}") from exc
    arrays = {f.name: getattr(arr, f.name) for f in dataclasses.fields(arr)}
    if len(segments) > 1:
        log(f"episode {entry.id}: frames {frame_ranges(lost)} are missing; its {len(segments)} runs "
            "of frames are trained on apart")
    T = len(arr)
    out = []
    for a, b in segments:
        part = {k: (v[a:b] if isinstance(v, np.ndarray) and k != "K" and len(v) == T else v) for k, v in arrays.items()}
        out.append(clean_actions(part, f"episode {entry.id}" + (f", frames {a}-{b - 1}" if len(segments) > 1 else "")))
    return out


def count_objects(arrays: dict[str, Any], robot_label: int) -> int:
    labels = arrays.get("labels")
    if labels is None:
        return 0
    values = np.unique(labels)
    values = values[(values != robot_label) & (values > 0)]
    return int(values.max()) if len(values) else 0


def crop_text(cfg: PolicyConfig) -> str:
    """The SGP workspace box as the user reads it: '[x0..x1, y0..y1, z0..z1] m (FRAME frame)'."""
    box = ", ".join(f"{lo:g}..{hi:g}" for lo, hi in zip(cfg.sgp.crop_min, cfg.sgp.crop_max, strict=True))
    return f"[{box}] m ({cfg.sgp.frame} frame)"


def prepare_frames(
    dataset: str | Path,
    entries: list,
    cfg: PolicyConfig,
    seed: int,
    log: Callable[[str], None] = print,
    n_objects: int | None = None,
    skip_damaged: bool = False,
) -> Frames:
    """Frames for `entries`, from the on-disk cache or built (one episode in memory at a time).

    Sets cfg.sgp.n_objects from the first episode's masks unless given. The cache is keyed by
    the index's sha256 of each file, so clouds built from a file before it was damaged stay valid.
    """
    first_parts = load_episode(entries[0], skip_damaged, log)
    first = first_parts[0]
    if n_objects is None:
        n_objects = count_objects(first, cfg.sgp.robot_label)
    cfg.sgp.n_objects = n_objects
    cfg.validate()
    if first.get("labels") is None:
        log("warning: the episodes have no masks; every point is background (run `sgdapp mask` first)")
    key = cache_key(cfg.sgp, cfg.use_delta_yaw, seed, [f"{e.id}:{e.sha256}" for e in entries],
                    cfg.augment.cloud_draws)
    path = Path(dataset) / CACHE_DIR / f"{key}.npz"
    frames = load_frames(path)
    if frames is not None and frames.n_episodes >= len(entries) * cfg.augment.cloud_draws:  # runs: >= 1 each
        log(f"point clouds: cached ({path})")
        return frames

    loaded = [1]  # episodes read so far (an episode may yield several runs of frames)

    def episodes() -> Iterator[dict[str, Any]]:
        yield from first_parts
        for entry in entries[1:]:
            parts = load_episode(entry, skip_damaged, log)
            loaded[0] += 1
            yield from parts

    def progress(done: int, frames_done: int) -> None:
        log(f"point clouds: episode {loaded[0]}/{len(entries)} ({frames_done} frames)")

    try:
        frames = build_frames(episodes(), cfg, seed=seed, progress=progress)
    except EmptyCloudError as exc:
        raise CliError(f"{exc}; the crop (--crop) is {crop_text(cfg)}") from exc
    except ValueError as exc:  # PolicyInputError and friends
        raise CliError(str(exc)) from exc
    try:
        save_frames(frames, path)
    except OSError as exc:
        log(f"warning: could not write the point-cloud cache {path}: {exc}")
    return frames
