"""The dataset folder: `DATASET/episodes/episode_NNNNNN.mcap` plus `DATASET/dataset.json`.

The index is rewritten atomically after each change and an advisory lock (`flock`, released
by the kernel even on SIGKILL) stops two writers. Episode files on disk that the index does
not list are crash leftovers: `Dataset.open` reports them and `repair()` makes them readable.
Training reads the dataset only through this module, never by globbing.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from sgdapp.drivers.interfaces import SgdappError
from sgdapp.recorder.reader import EpisodeError, EpisodeReader
from sgdapp.recorder.rewrite import RepairResult, _fsync_dir, repair_episode, replace_labels
from sgdapp.recorder.writer import EpisodeInfo, EpisodeWriter, WriterConfig, WriteReport

log = logging.getLogger(__name__)

INDEX_NAME = "dataset.json"
LOCK_NAME = ".lock"
EPISODES = "episodes"
TRASH = "trash"
FORMAT = "sgdapp-dataset"
_EP_RE = re.compile(r"^episode_(\d{6,})\.mcap$")


class DatasetError(SgdappError, RuntimeError):
    """The dataset folder or its index is unusable; the message names the file."""


class DatasetLockedError(DatasetError):
    """Another process is writing to this dataset."""


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


@dataclass
class EpisodeEntry:
    """One line of the index. `path` is absolute; `file` is relative to the dataset root."""

    id: int
    file: str
    task: str
    frames: int
    duration: float
    success: bool | None
    complete: bool
    sha256: str
    dropped: int = 0
    seed: int | None = None
    created: str = ""
    note: str = ""
    root: Path = field(default=Path("."), repr=False, compare=False)

    @property
    def path(self) -> Path:
        return self.root / self.file

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("root")
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any], root: Path) -> EpisodeEntry:
        known = {f.name for f in fields(cls)} - {"root"}
        return cls(**{k: v for k, v in d.items() if k in known}, root=root)


@dataclass(frozen=True)
class Problem:
    """A finding of `validate()` or `open()`: which file, what is wrong."""

    file: str
    message: str
    episode_id: int | None = None


class Dataset:
    """An episode folder and its index. Reading needs no lock; changing it does."""

    def __init__(self, root: Path, index: dict[str, Any]) -> None:
        self.root = root
        self._index = index
        self.entries = [EpisodeEntry.from_json(e, root) for e in index.get("episodes", [])]
        self._lock_fh = None

    # -- creating and opening --------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, name: str | None = None) -> Dataset:
        """Open the dataset at path, creating an empty one if the folder has no index."""
        root = Path(path).resolve()
        if (root / INDEX_NAME).exists():
            return cls.open(root, strict=False)
        if root.exists() and not root.is_dir():
            raise DatasetError(f"{root}: exists and is not a folder")
        if root.is_dir() and _holds_other_files(root):
            # Never write a dataset's files among someone else's (a typo in --out, a home folder).
            raise DatasetError(f"{root}: the folder exists, holds other files and is not a dataset (no {INDEX_NAME}); "
                               "choose a new or empty folder")
        (root / EPISODES).mkdir(parents=True, exist_ok=True)
        ds = cls(root, {"format": FORMAT, "version": 1, "name": name or root.name, "created": _now(),
                        "episodes": []})
        with ds.lock():
            ds._save()
        return ds

    @classmethod
    def open(cls, path: str | Path, strict: bool = True) -> Dataset:
        """Open an existing dataset. strict: fail if the index names an episode file that is missing."""
        root = Path(path).resolve()
        index_path = root / INDEX_NAME
        if not index_path.is_file():
            raise DatasetError(f"{index_path}: no dataset index here (is {root} a dataset folder?)")
        try:
            index = json.loads(index_path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DatasetError(f"{index_path}: unreadable index: {exc}") from exc
        if not isinstance(index, dict) or index.get("format") != FORMAT:
            raise DatasetError(f"{index_path}: not an sgdapp dataset index")
        try:
            ds = cls(root, index)
        except TypeError as exc:
            raise DatasetError(f"{index_path}: malformed episode entry: {exc}") from exc
        missing = [e for e in ds.entries if not e.path.is_file()]
        if missing and strict:
            names = ", ".join(e.file for e in missing)
            raise DatasetError(f"{index_path}: index names missing episode file(s): {names}")
        leftovers = ds.unindexed()
        if leftovers:
            log.warning("%s: %d episode file(s) not in the index (cut off by a crash?): %s; "
                        "run `sgdapp dataset repair %s`", root, len(leftovers),
                        ", ".join(p.name for p in leftovers), root)
        return ds

    @property
    def index_path(self) -> Path:
        return self.root / INDEX_NAME

    @property
    def episodes_dir(self) -> Path:
        return self.root / EPISODES

    # -- reading ---------------------------------------------------------------------------
    def episodes(self, include_incomplete: bool = False, include_failed: bool = False) -> list[EpisodeEntry]:
        """Indexed episodes in id order; by default only complete, successful ones."""
        out = []
        for e in sorted(self.entries, key=lambda e: e.id):
            if not e.complete and not include_incomplete:
                continue
            if e.success is not True and not include_failed:
                continue
            out.append(e)
        return out

    def unindexed(self) -> list[Path]:
        """Episode files in the folder that the index does not list (crash leftovers)."""
        known = {e.path.resolve() for e in self.entries}
        if not self.episodes_dir.is_dir():
            return []
        return sorted(p for p in self.episodes_dir.iterdir()
                      if _EP_RE.match(p.name) and p.resolve() not in known)

    def totals(self) -> dict[str, Any]:
        es = self.entries
        return {"episodes": len(es), "successful": sum(e.success is True for e in es),
                "complete": sum(e.complete for e in es), "frames": sum(e.frames for e in es),
                "duration": round(sum(e.duration for e in es), 3), "dropped": sum(e.dropped for e in es),
                "bytes": sum(e.path.stat().st_size for e in es if e.path.is_file()),
                "unindexed": len(self.unindexed())}

    def info(self) -> dict[str, Any]:
        return {"root": str(self.root), "name": self._index.get("name"), "created": self._index.get("created"),
                "episodes": [e.to_json() for e in sorted(self.entries, key=lambda e: e.id)],
                "totals": self.totals(), "unindexed": [p.name for p in self.unindexed()]}

    def validate(self) -> list[Problem]:
        """Check each indexed file's sha256 and readability, and look for crash leftovers."""
        problems = []
        for e in sorted(self.entries, key=lambda e: e.id):
            if not e.path.is_file():
                problems.append(Problem(e.file, "missing (named by the index)", e.id))
                continue
            digest = sha256_of(e.path)
            if digest != e.sha256:
                problems.append(Problem(e.file, f"sha256 {digest[:12]}... differs from the index's "
                                                f"{e.sha256[:12]}...", e.id))
            try:
                with EpisodeReader(e.path) as ep:
                    if len(ep) != e.frames:
                        problems.append(Problem(e.file, f"has {len(ep)} frames, the index says {e.frames}", e.id))
                    for i in range(len(ep)):
                        ep[i]
            except EpisodeError as exc:
                problems.append(Problem(e.file, str(exc), e.id))
        for p in self.unindexed():
            problems.append(Problem(str(p.relative_to(self.root)), "not in the index (crashed recording?): "
                                    "run `sgdapp dataset repair`"))
        return problems

    # -- locking ---------------------------------------------------------------------------
    def lock(self) -> _Lock:
        return _Lock(self)

    def _require_lock(self) -> None:
        if self._lock_fh is None:
            raise DatasetError(f"{self.root}: changing the dataset needs its lock (use `with ds.lock():`)")

    def _reload(self) -> None:
        index = json.loads(self.index_path.read_text()) if self.index_path.exists() else self._index
        self._index = index
        self.entries = [EpisodeEntry.from_json(e, self.root) for e in index.get("episodes", [])]

    def _save(self, entries: list[EpisodeEntry] | None = None) -> None:
        """Write the index atomically; with `entries`, those become `self.entries` only once on disk."""
        self._require_lock()
        entries = self.entries if entries is None else entries
        self._index["episodes"] = [e.to_json() for e in sorted(entries, key=lambda e: e.id)]
        self._index["updated"] = _now()
        tmp = self.root / f".{INDEX_NAME}.tmp"
        with open(tmp, "w") as fh:
            json.dump(self._index, fh, indent=1)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.index_path)
        _fsync_dir(self.root)
        self.entries = entries

    # -- writing ---------------------------------------------------------------------------
    def next_id(self) -> int:
        ids = [e.id for e in self.entries]
        for p in self.episodes_dir.iterdir() if self.episodes_dir.is_dir() else ():
            m = _EP_RE.match(p.name)
            if m:
                ids.append(int(m.group(1)))
        return max(ids, default=-1) + 1

    def begin_episode(self, info: EpisodeInfo, config: WriterConfig | None = None) -> EpisodeWriter:
        """Start writing the next episode file (the index learns of it in `finish_episode`)."""
        self._require_lock()
        ep_id = self.next_id()
        path = self.episodes_dir / f"episode_{ep_id:06d}.mcap"
        return EpisodeWriter(path, info, config)

    def finish_episode(self, writer: EpisodeWriter, success: bool | None, note: str = "") -> EpisodeEntry:
        """Close the writer, hash the file and append it to the index."""
        self._require_lock()
        report: WriteReport = writer.close(success=success, note=note)
        entry = self._entry_for(writer.path, report.frames, report.duration, success, True, report.dropped,
                                writer.info.task, writer.info.seed, note)
        self._save([*self.entries, entry])
        return entry

    def _entry_for(self, path: Path, frames: int, duration: float, success: bool | None, complete: bool,
                   dropped: int, task: str, seed: int | None, note: str) -> EpisodeEntry:
        m = _EP_RE.match(path.name)
        if m is None:
            raise DatasetError(f"{path}: not an episode file name")
        return EpisodeEntry(id=int(m.group(1)), file=str(path.relative_to(self.root)), task=task,
                            frames=frames, duration=round(duration, 6), success=success, complete=complete,
                            sha256=sha256_of(path), dropped=dropped, seed=seed, created=_now(), note=note,
                            root=self.root)

    _EDITABLE = frozenset({"success", "note", "complete"})

    def update_entry(self, entry_id: int, **changes: Any) -> EpisodeEntry:
        """Change an entry's marks (success, note, complete) in the index, which is the authority
        training filters on; the episode file itself is not rewritten."""
        self._require_lock()
        bad = set(changes) - self._EDITABLE
        if bad:
            raise DatasetError(f"{self.index_path}: cannot change {', '.join(sorted(bad))} of an episode "
                               f"(editable: {', '.join(sorted(self._EDITABLE))})")
        return self._replace_entry(entry_id, **changes)

    def _replace_entry(self, entry_id: int, **changes: Any) -> EpisodeEntry:
        """Swap in a changed copy of an entry after the index is on disk: entries already handed out
        (to a UI thread, say) are never mutated, so nobody sees a mark that is not saved yet."""
        old = next((e for e in self.entries if e.id == entry_id), None)
        if old is None:
            raise DatasetError(f"{self.index_path}: no episode {entry_id} in the index")
        new = replace(old, **changes)
        self._save([new if e is old else e for e in self.entries])
        return new

    def discard(self, writer: EpisodeWriter) -> Path:
        """Abandon an episode being written: close it and move it to the trash, unindexed."""
        self._require_lock()
        writer.event("discard")
        writer.close(success=False, note="discarded")
        return self._to_trash(writer.path)

    def discard_last(self) -> EpisodeEntry:
        """Remove the last episode from the index and move its file to `trash/`."""
        self._require_lock()
        if not self.entries:
            raise DatasetError(f"{self.index_path}: no episodes to discard")
        last = max(self.entries, key=lambda e: e.id)
        if last.path.exists():
            self._to_trash(last.path)
        self._save([e for e in self.entries if e is not last])
        return last

    def _to_trash(self, path: Path) -> Path:
        trash = self.root / TRASH
        trash.mkdir(exist_ok=True)
        dest = trash / path.name
        n = 1
        while dest.exists():
            dest = trash / f"{path.stem}.{n}{path.suffix}"
            n += 1
        shutil.move(path, dest)
        return dest

    def repair(self) -> list[RepairResult]:
        """Make every crash leftover and every damaged file usable; returns what was rewritten.

        A crash-cut file (no summary) is rewritten with one, keeping every intact chunk, and
        indexed as incomplete. An indexed file that `validate` rejects (its bytes no longer match
        the index's sha256, or a chunk fails its CRC) is rewritten from every chunk that passes,
        before and after the damage: if frames were lost, the entry becomes incomplete and its
        note says which; if none were, it keeps its marks. An unindexed file that is complete
        (the process died between closing it and updating the index) is indexed as it is,
        unchanged. Each file is handled on its own: an unreadable one is reported and skipped,
        not fatal to the others.
        """
        self._require_lock()
        results: list[RepairResult] = []
        errors: list[str] = []
        todo: list[tuple[Path, bool, EpisodeEntry | None]] = []  # (path, needs a rewrite, its entry)
        for path in self.unindexed():
            try:
                with EpisodeReader(path, damaged="skip") as ep:
                    todo.append((path, not ep.complete or bool(ep.unrepaired_lost_frames), None))
            except EpisodeError as exc:
                errors.append(str(exc))
        for e in self.entries:
            # An indexed file is complete and sound as indexed, so only one whose bytes changed since
            # (cut, damaged) needs reading; the others are not decompressed for nothing.
            if e.path.is_file() and sha256_of(e.path) != e.sha256:
                try:
                    EpisodeReader(e.path, damaged="skip").close()  # readable at all?
                    todo.append((e.path, True, e))
                except EpisodeError as exc:
                    errors.append(str(exc))
        for path, rewrite, old in todo:
            res = None
            if rewrite:
                try:
                    res = repair_episode(path, backup_dir=self.root / TRASH)
                except EpisodeError as exc:
                    errors.append(str(exc))
                    continue
            with EpisodeReader(path) as ep:
                md = ep.metadata
                frames, duration = len(ep), float(md["duration"])
            if old is not None and res is not None:  # an indexed file: keep its marks, say what was lost
                why = res.outcome()
                note = f"{old.note}; repaired: {why}" if old.note else f"repaired: {why}"
                entry = replace(self._entry_for(path, frames, duration, old.success, res.complete and old.complete,
                                                old.dropped, old.task, old.seed, note), created=old.created)
            else:
                note = f"repaired: {res.problem}" if res else "indexed after a crash"
                entry = self._entry_for(path, frames, duration, md.get("success"), bool(md.get("complete")),
                                        int(md.get("dropped_frames") or 0), str(md.get("task", "")), md.get("seed"),
                                        note)
            self.entries = [e for e in self.entries if e.path.resolve() != path.resolve()]
            self.entries.append(entry)
            self._save()
            if res is not None:
                results.append(res)
            else:
                log.warning("%s: complete but missing from the index; indexed it unchanged", path.name)
        if errors:
            raise DatasetError("; ".join(errors) + (f" (repaired {len(results)} other file(s))" if results else ""))
        return results

    def write_labels(self, entry: EpisodeEntry, labels: Sequence[np.ndarray] | np.ndarray, source: str = "mask",
                     objects: Sequence[str] | None = None) -> EpisodeEntry:
        """Replace an episode's `/labels` channel (atomic file replace) and update its sha256."""
        self._require_lock()
        current = next((e for e in self.entries if e.id == entry.id), None)
        if current is None:
            raise DatasetError(f"{self.index_path}: no episode {entry.id} in the index")
        replace_labels(current.path, labels, source=source, objects=objects)
        return self._replace_entry(entry.id, sha256=sha256_of(current.path))


class _Lock:
    """Context manager holding the dataset's writer lock (non-blocking: fails if held)."""

    def __init__(self, ds: Dataset) -> None:
        self.ds = ds

    def __enter__(self) -> Dataset:
        ds = self.ds
        ds.root.mkdir(parents=True, exist_ok=True)
        fh = open(ds.root / LOCK_NAME, "a+")
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.seek(0)
            holder = fh.read().strip() or "another process"
            fh.close()
            raise DatasetLockedError(f"{ds.root}: dataset is locked by {holder}; "
                                     "only one recorder may write at a time") from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"pid {os.getpid()}\n")
        fh.flush()
        ds._lock_fh = fh
        ds._reload()  # the index may have changed since it was opened
        return ds

    def __exit__(self, *exc: object) -> None:
        fh, self.ds._lock_fh = self.ds._lock_fh, None
        if fh is not None:
            fh.seek(0)
            fh.truncate()
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)
            fh.close()


def _holds_other_files(root: Path) -> bool:
    """Anything in `root` but what an interrupted `Dataset.create` leaves (the lock, an empty episodes folder)."""
    for p in root.iterdir():
        if p.name == LOCK_NAME or (p.name == EPISODES and p.is_dir() and not any(p.iterdir())):
            continue
        return True
    return False
