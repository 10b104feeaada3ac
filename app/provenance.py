"""What a checkpoint was trained on, so that running it on another task is a clear error, not a
silent failure: a pick-place policy rolled out on push, or a stand-in policy on MetaWorld."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sgdapp.app.errors import CliError

ANY_TASK_HELP = "run a checkpoint trained on another task's demos (refused otherwise)"


def training_provenance(dataset: str | Path, entries: list) -> dict[str, Any]:
    """The record `sgdapp train` stores beside the weights: the demos' task names (as the recorder
    wrote them: `pick-place` on the stand-in or a real cell, `metaworld/push` on MetaWorld)."""
    return {
        "tasks": sorted({e.task for e in entries}),
        "dataset": str(Path(dataset).resolve()),
        "episodes": [e.id for e in entries],
        "frames": int(sum(e.frames for e in entries)),
    }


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
