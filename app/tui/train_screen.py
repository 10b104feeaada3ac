"""The train screen: loss curve, steps/s, ETA; cancel stops cleanly and keeps a checkpoint.

The screen drives any `TrainJob` (a small callback interface) in a worker thread, so the UI
stays live while torch trains. `TrainerJob` adapts `sgdapp.policy.train.Trainer`: its progress
callback is where a cancel request is noticed (every step), and a cancelled run still writes
the checkpoint of the step it reached, so nothing trained so far is lost.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Protocol

from sgdapp.app.tui.app import ModeScreen, SgdApp
from textual import work
from textual.app import ComposeResult
from textual.binding import Binding
from textual.widgets import Footer, ProgressBar, Sparkline, Static


@dataclass(frozen=True)
class TrainProgress:
    step: int
    total: int
    loss: float
    steps_per_s: float
    eta_s: float


class TrainJob(Protocol):
    """What the screen needs of a training run."""

    total_steps: int
    description: str

    def run(self, on_progress: Callable[[TrainProgress], None], should_stop: Callable[[], bool]) -> Path: ...


class CancelledError(Exception):
    """Raised inside the training loop's callback to stop it between steps."""


class TrainerJob:
    """A `sgdapp.policy.train.Trainer` as a TrainJob (progress every step, cancel -> save)."""

    def __init__(self, trainer: Any, description: str = "") -> None:
        self.trainer = trainer
        self.total_steps = int(trainer.train.steps)
        self.description = description
        self.cancelled = False

    def run(self, on_progress: Callable[[TrainProgress], None], should_stop: Callable[[], bool]) -> Path:
        def callback(p: Any) -> None:
            on_progress(TrainProgress(p.step, p.total, p.loss, p.steps_per_s, p.eta_s))
            if should_stop():
                raise CancelledError

        try:
            self.trainer.run(callback=callback, every=1)
        except CancelledError:
            self.cancelled = True
            return Path(self.trainer.save())  # the step reached so far, as a loadable checkpoint
        return Path(self.trainer.out_dir)


def dataset_trainer(dataset: Path, out: Path, preset: str = "sgd", size: str = "small", steps: int = 6000,
                    batch: int = 64, seed: int = 0, device: str = "auto", log: Callable[[str], None] | None = None,
                    checkpoint_every: int = 500) -> Any:
    """A Trainer for a dataset folder, through the same glue as `sgdapp train` (app.training):
    usable episodes, SGP cache beside the dataset, object count from the masks."""
    from sgdapp.app.training import prepare_frames, usable_entries
    from sgdapp.policy.data import make_samples
    from sgdapp.policy.presets import make_config
    from sgdapp.policy.train import TrainConfig, Trainer

    entries = usable_entries(dataset)
    cfg = make_config(preset, size)
    frames = prepare_frames(dataset, entries, cfg, seed, log=log or (lambda s: None))
    train = TrainConfig(steps=steps, batch_size=batch, seed=seed, device=device,
                        checkpoint_every=max(1, min(checkpoint_every, steps)))
    return Trainer(cfg, train, frames, make_samples(frames, cfg), out)


def format_eta(s: float) -> str:
    if not math.isfinite(s):
        return "--"
    s = round(s)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class TrainScreen(ModeScreen):
    BINDINGS: ClassVar = [
        Binding("c", "cancel", "cancel (keeps checkpoint)"),
        Binding("escape", "quit_mode", "quit"),
    ]

    DEFAULT_CSS = """
    #loss { height: 1fr; min-height: 4; }
    #stats { height: auto; padding: 0 1; }
    """

    def __init__(self, job: TrainJob, autostart: bool = True) -> None:
        super().__init__()
        self.job = job
        self.autostart = autostart
        self.losses: list[float] = []
        self.last: TrainProgress | None = None
        self.state = "ready"  # ready | training | cancelling | cancelled | done | failed
        self.checkpoint: Path | None = None
        self.error = ""
        self._stop = threading.Event()
        self._started = 0.0

    def compose_body(self) -> ComposeResult:
        yield Static(f"training {self.job.description}", id="title")
        yield Sparkline([0.0], id="loss")
        yield ProgressBar(total=self.job.total_steps, show_eta=False, id="bar")
        yield Static("", id="stats")
        yield Footer()

    def on_mount(self) -> None:
        super().on_mount()
        if self.autostart:
            self.start()

    def start(self) -> None:
        self.state = "training"
        self._started = time.monotonic()
        self._run()
        self._show()

    @work(thread=True, exclusive=True)
    def _run(self) -> None:
        def on_progress(p: TrainProgress) -> None:
            self.app.call_from_thread(self._progress, p)

        try:
            path = self.job.run(on_progress, self._stop.is_set)
        except Exception as exc:  # a failed run says why; an earlier checkpoint stays on disk
            self.app.call_from_thread(self._finished, None, f"{type(exc).__name__}: {exc}")
        else:
            self.app.call_from_thread(self._finished, path, "")

    def _progress(self, p: TrainProgress) -> None:
        self.last = p
        if math.isfinite(p.loss):
            self.losses.append(p.loss)
        self._show()

    def _finished(self, path: Path | None, error: str) -> None:
        self.checkpoint = path
        if path is None:
            self.state, self.error = "failed", error
        else:
            self.state = "cancelled" if self._stop.is_set() else "done"
        self._show()

    def _show(self) -> None:
        if self.losses:
            self.query_one("#loss", Sparkline).data = self.losses[-400:]
        p = self.last
        bar = self.query_one("#bar", ProgressBar)
        lines = [f"state {self.state}"]
        if p is not None:
            bar.update(total=p.total, progress=p.step)
            lines.append(f"step {p.step}/{p.total}   loss {p.loss:.4f}   {p.steps_per_s:.2f} steps/s   "
                         f"ETA {format_eta(p.eta_s)}   elapsed {format_eta(time.monotonic() - self._started)}")
        if self.state == "cancelled":
            lines.append(f"cancelled at step {p.step if p else 0}; checkpoint kept in {self.checkpoint}")
        elif self.state == "done":
            lines.append(f"finished; checkpoint in {self.checkpoint}; escape quits")
        elif self.state == "failed":
            lines.append(f"training failed: {self.error}")
        self.query_one("#stats", Static).update("\n".join(lines))

    def action_cancel(self) -> None:
        if self.state == "training":
            self._stop.set()
            self.state = "cancelling"
            self._show()

    def action_quit_mode(self) -> None:
        if self.state in ("training", "cancelling"):
            self.action_cancel()  # stop first; the run saves its checkpoint, then escape quits
            return
        self.app.result = self.checkpoint
        self.app.exit(0 if self.state in ("done", "cancelled") else 1)


def run_train_tui(job: TrainJob) -> int:
    """Entry point for `sgdapp train` without --headless; returns the exit status."""
    app = SgdApp(lambda: TrainScreen(job))
    code = app.run()
    print(f"checkpoint: {app.result}" if app.result else "no checkpoint written")
    return int(code or 0)
