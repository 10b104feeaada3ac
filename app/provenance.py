"""What a checkpoint was trained on, so that running it on another task is a clear error, not a
silent failure: a pick-place policy rolled out on push, or a stand-in policy on MetaWorld."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sgdapp.app.errors import CliError
from sgdapp.drivers.interfaces import SgdappError

ANY_TASK_HELP = "run a checkpoint trained on another task's demos (refused otherwise)"


def training_provenance(dataset: str | Path, entries: list) -> dict[str, Any]:
    """The record `sgdapp train` stores beside the weights: the demos' task names (as the recorder
    wrote them: `pick-place` on the stand-in or a real cell, `metaworld/push` on MetaWorld)."""
    record: dict[str, Any] = {
        "tasks": sorted({e.task for e in entries}),
        "dataset": str(Path(dataset).resolve()),
        "episodes": [e.id for e in entries],
        "frames": int(sum(e.frames for e in entries)),
    }
    view = recorded_view(entries)
    if view is not None:
        record["view"] = view
    return record


def recorded_view(entries: list) -> str | None:
    """The camera set-up the demos were recorded in (`sgdapp metaworld record --view`, kept in each
    episode's metadata); None where the recorder does not say (the stand-in, a real cell). One
    recording has one view, so the first readable episode answers."""
    from sgdapp.recorder.reader import EpisodeReader

    for e in entries:
        try:
            with EpisodeReader(e.path) as reader:
                extra = reader.metadata.get("extra") or {}
        except (SgdappError, OSError):  # a damaged file is training's to report, not this lookup's
            continue
        view = extra.get("view") if isinstance(extra, dict) else None
        return view if isinstance(view, str) else None
    return None


def trained_view(ckpt: str | Path) -> str | None:
    """The view of the checkpoint's demos: from its provenance, or, for a checkpoint trained before
    the view was kept there, from the first episode of its dataset where that is still on disk."""
    from sgdapp.policy.checkpoint import load_provenance
    from sgdapp.policy.errors import PolicyError
    from sgdapp.recorder.dataset import Dataset

    try:
        record = load_provenance(ckpt)
    except PolicyError as exc:
        raise CliError(f"cannot load checkpoint {ckpt}: {exc}") from None
    if isinstance(record.get("view"), str):
        return record["view"]
    dataset = record.get("dataset")
    if not isinstance(dataset, str) or not Path(dataset).is_dir():
        return None
    try:
        return recorded_view(list(Dataset.open(dataset).episodes()))
    except (SgdappError, OSError):  # an unreadable old dataset leaves the view unknown
        return None


def trained_tasks(ckpt: str | Path) -> list[str]:
    """The task names of the checkpoint's training demos ([] for one trained before they were kept)."""
    from sgdapp.policy.checkpoint import load_provenance
    from sgdapp.policy.errors import PolicyError

    try:
        return list(load_provenance(ckpt).get("tasks", []))
    except PolicyError as exc:
        raise CliError(f"cannot load checkpoint {ckpt}: {exc}") from None


def check_task(ckpt: str | Path, task: str, any_task: bool = False) -> None:
    """Refuse to run `ckpt` on `task` when its demos were of another task, unless `any_task`."""
    tasks = trained_tasks(ckpt)
    if tasks and task not in tasks and not any_task:
        raise CliError(f"checkpoint {ckpt} was trained on {', '.join(tasks)} demos, not {task}; "
                       f"pass --any-task to run it on {task} anyway")
