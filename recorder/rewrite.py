"""Rewrite an episode file safely: crash repair, and replacing the `/labels` channel.

Both build a complete new MCAP next to the original (same folder, so the rename is atomic),
fsync it, then `os.replace` it over the old one: a failure at any point leaves the original
untouched.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer
from sgdapp.recorder import channels as ch
from sgdapp.recorder import codec
from sgdapp.recorder.mcapio import McapFile
from sgdapp.recorder.reader import EpisodeError, EpisodeReader
from sgdapp.recorder.writer import metadata_record


@dataclass(frozen=True)
class RepairResult:
    path: Path
    frames: int
    duration: float
    chunks_kept: int
    bytes_lost: int  # bytes after the last intact record, not recoverable
    problem: str | None
    lost_frames: tuple[int, ...] = ()  # frame numbers the file no longer holds (damage, a crash's gap)
    complete: bool = False  # the repaired file still holds every frame that was recorded

    def outcome(self) -> str:
        """What was kept and what was lost (an index note says it too)."""
        from sgdapp.recorder.reader import frame_ranges

        lost = (f"frames {frame_ranges(list(self.lost_frames))} lost" if self.lost_frames else "no frame lost")
        tail = f", {self.bytes_lost} trailing byte(s) unrecoverable" if self.bytes_lost else ""
        return (f"{self.frames} frames, {self.duration:.1f} s kept from {self.chunks_kept} chunk(s); "
                f"{lost}{tail} ({self.problem})")

    def describe(self) -> str:
        """One line for the user."""
        return f"repaired {self.path.name}: {self.outcome()}"


def _fsync_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _copy(src: McapFile, dst: Path, *, skip_topics: Sequence[str] = (),
          extra: Iterable[tuple[str, int, int, bytes]] = (), final_meta: dict[str, Any]) -> None:
    """Write `dst` with src's channels and messages (minus skip_topics) plus `extra` messages."""
    scan = src.scan
    items: list[tuple[int, int, str, int, int, bytes]] = []
    for order, m in enumerate(scan.messages):
        c = scan.channels.get(m.channel_id)
        if c is None or c.topic in skip_topics:
            continue
        items.append((m.log_time, order, c.topic, m.sequence, m.publish_time, src.payload(m)))
    base = len(items)
    for k, (topic, log_time, seq, data) in enumerate(extra):
        items.append((log_time, base + k, topic, seq, log_time, data))
    items.sort(key=lambda x: (x[0], x[1]))
    with open(dst, "xb") as fh:
        w = Writer(fh, compression=CompressionType.ZSTD, chunk_size=4 << 20)
        header = scan.header
        w.start(profile=header.profile if header else ch.PROFILE,
                library=header.library if header and header.library else "sgdapp")
        ids: dict[str, int] = {}
        schema_ids: dict[int, int] = {}
        for c in scan.channels.values():
            if c.topic in skip_topics and c.topic not in {e[2] for e in items}:
                continue
            sc = scan.schemas.get(c.schema_id)
            if sc is None:
                sid = 0
            elif sc.id not in schema_ids:
                sid = schema_ids[sc.id] = w.register_schema(sc.name, sc.encoding, sc.data)
            else:
                sid = schema_ids[sc.id]
            ids[c.topic] = w.register_channel(c.topic, c.message_encoding, sid, dict(c.metadata))
        for _, _, topic, *_ in items:
            if topic not in ids:  # a new known channel (e.g. /labels added to an old file)
                spec = ch.BY_TOPIC[topic]
                sid = w.register_schema(spec.schema, ch.schema_encoding(spec), ch.schema_bytes(spec))
                ids[topic] = w.register_channel(topic, spec.encoding, sid)
        for log_time, _, topic, seq, pub, data in items:
            w.add_message(ids[topic], log_time=log_time, data=data, publish_time=pub, sequence=seq)
        for rec in scan.metadata:
            if rec.name != ch.METADATA_NAME:
                w.add_metadata(rec.name, dict(rec.metadata))
        w.add_metadata(ch.METADATA_NAME, metadata_record(final_meta))
        w.finish()
        fh.flush()
        os.fsync(fh.fileno())


def _tmp_for(path: Path, tag: str) -> Path:
    tmp = path.with_name(f".{path.name}.{tag}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    return tmp


def _final_meta(path: Path) -> dict[str, Any]:
    with EpisodeReader(path) as ep:
        meta = dict(ep.metadata)
        return meta


def repair_episode(path: str | Path, backup_dir: str | Path | None = None) -> RepairResult:
    """Rewrite an episode from every intact chunk, with a proper summary.

    A crash-cut file (no summary) keeps what was written before the cut and is marked incomplete.
    A closed file with damage inside keeps every chunk that passes its check, before and after
    the damage; if frames were lost it is marked incomplete and its metadata lists them
    (`lost_frames`), so the reader splits the episode there and says so; if none were (the damage
    was in the index records), it stays complete. The original is moved to `backup_dir` (when
    given) after the repaired file is in place.
    """
    path = Path(path)
    with EpisodeReader(path, damaged="skip") as ep:  # validates channels, counts complete frames
        meta = dict(ep.metadata)
        frames, duration = len(ep), float(meta["duration"])
        lost, recorded, was_complete = list(ep.lost_frames), ep.recorded_frames, ep.complete
        damage = ep.damage
    with McapFile(path) as src:
        problem = "; ".join(damage) or src.scan.problem
        if problem is None:
            problem = "the index records did not match the file" if was_complete else "file had no summary"
        lost_bytes = 0 if src.scan.complete else path.stat().st_size - src.scan.intact_bytes
        chunks = len(src.scan.chunks)
        complete = was_complete and not lost and bool(meta.get("complete"))
        meta.update({"complete": complete, "frames": recorded, "duration": duration, "repaired": problem,
                     "lost_frames": lost})
        meta.pop("recorded_frames", None)
        if meta.get("success") is None:
            meta["success"] = None
        tmp = _tmp_for(path, "repair")
        try:
            _copy(src, tmp, final_meta=meta)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    if backup_dir is not None:
        bdir = Path(backup_dir)
        bdir.mkdir(parents=True, exist_ok=True)
        tag = "crashed" if not was_complete else "damaged"
        backup = bdir / f"{path.stem}.{tag}.mcap"
        n = 1
        while backup.exists():
            backup = bdir / f"{path.stem}.{tag}.{n}.mcap"
            n += 1
        os.link(path, backup)  # keep the original; the hard link survives the replace below
    os.replace(tmp, path)
    _fsync_dir(path.parent)
    return RepairResult(path, frames, duration, chunks, lost_bytes, problem, tuple(lost), complete)


def replace_labels(path: str | Path, labels: Sequence[np.ndarray] | np.ndarray, source: str = "mask",
                   objects: Sequence[str] | None = None) -> Path:
    """Write (or replace) the `/labels` channel of an episode, one label image per frame.

    labels[i] is the (H, W) integer label image of frame i (0 background, 1..N objects).
    """
    path = Path(path)
    with EpisodeReader(path) as ep:
        n = len(ep)
        if len(labels) != n:
            raise EpisodeError(f"{path}: {len(labels)} label images for {n} frames")
        H, W = ep._first_size()
        seqs = list(ep._frames)
        times = [ep._per_step[ch.COLOR.topic][s].log_time for s in seqs]
        meta = dict(ep.metadata)
        complete = ep.complete
    extra = []
    for i, (seq, lt) in enumerate(zip(seqs, times, strict=True)):
        lab = np.asarray(labels[i])
        if lab.shape != (H, W):
            raise EpisodeError(f"{path}: frame {i}: label image is {lab.shape}, frames are {(H, W)}")
        try:
            data = codec.encode_labels(lab, lt * 1e-9)
        except ValueError as exc:
            raise EpisodeError(f"{path}: frame {i}: {exc}") from exc
        extra.append((ch.LABELS.topic, lt, seq, data))
    meta["labels"] = {"source": source, "objects": list(objects) if objects else None,
                      "count": int(max((int(np.max(x)) for x in labels), default=0))}
    meta["complete"] = complete and meta.get("complete", True)
    tmp = _tmp_for(path, "labels")
    try:
        with McapFile(path) as src:
            _copy(src, tmp, skip_topics=(ch.LABELS.topic,), extra=extra, final_meta=meta)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    _fsync_dir(path.parent)
    return path


def metadata_of(path: str | Path) -> dict[str, Any]:
    """The episode's metadata dict (for tools that do not need the frames)."""
    return _final_meta(Path(path))

