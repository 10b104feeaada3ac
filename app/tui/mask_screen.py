"""The mask screen: click the task objects on the first frame, accept, track, next episode.

Mouse: left click = positive point for the current object, right click or shift+click =
negative point. Keys: tab (or o) next object, u undo the last click, c clear the clicks,
enter accept (tracks the episode and writes its `/labels`), escape quit. The first episode
is the reference; each later one opens with a proposal matched from it, which the user
accepts or corrects with clicks (clicks replace the proposal). Segmentation after a click is
fast (tens of ms) and runs inline; tracking a whole episode runs in a worker thread.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from sgdapp.app.masking import EpisodeMaskResult, MaskingError, MaskSession, describe_result
from sgdapp.app.tui.app import ModeScreen, SgdApp
from sgdapp.app.tui.image import ImageView, overlay_labels
from sgdapp.policy.perception.segment import ClickPoint
from textual import work
from textual.app import ComposeResult
from textual.binding import Binding
from textual.events import Click
from textual.message import Message
from textual.widgets import Footer, ProgressBar, Static


class ClickableImage(ImageView):
    """An ImageView that reports clicks in image pixels (or outside = None)."""

    @dataclass
    class Clicked(Message):
        pixel: tuple[int, int] | None
        positive: bool

    def on_click(self, event: Click) -> None:
        px = self.fit.to_pixel(int(event.x), int(event.y))
        positive = event.button == 1 and not event.shift
        self.post_message(self.Clicked(px, positive))
        event.stop()


class MaskScreen(ModeScreen):
    BINDINGS: ClassVar = [
        Binding("enter", "accept", "accept"),
        Binding("tab", "next_object", "next object", priority=True),
        Binding("o", "next_object", "next object", show=False),
        Binding("u", "undo", "undo"),
        Binding("c", "clear", "clear"),
        Binding("escape", "quit_mode", "quit"),
    ]

    DEFAULT_CSS = """
    #image { height: 1fr; }
    #info { height: auto; min-height: 3; padding: 0 1; }
    #progress { height: 1; }
    """

    def __init__(self, session: MaskSession, points: list[ClickPoint] | None = None) -> None:
        super().__init__()
        self.session = session
        self.index = 0  # which of session.episodes is on screen
        self.points: list[ClickPoint] = list(points or [])
        self.obj = max((p.obj for p in self.points), default=1)
        self.labels: np.ndarray | None = None
        self.proposal: Any = None
        self.results: list[EpisodeMaskResult] = []
        self.busy = False
        self.message = ""
        self.done = False

    def compose_body(self) -> ComposeResult:
        yield ClickableImage("first frame", id="image")
        yield Static("", id="info")
        yield ProgressBar(total=1, show_eta=False, id="progress")
        yield Footer()

    def on_mount(self) -> None:
        super().on_mount()
        self.load_episode()

    # -- state ---------------------------------------------------------------------------
    @property
    def entry(self):
        return self.session.episodes[self.index]

    @property
    def frame(self):
        return self.session.frame(self.entry)

    def load_episode(self) -> None:
        """Show the current episode's first frame: clicks for the reference, a proposal for later ones."""
        self.proposal = None
        if self.index == 0:
            self.labels = None
            if self.points:
                self.resegment()
            elif self.session.options.segmenter == "oracle":
                self.resegment()  # the oracle segments every task object without clicks
        else:
            try:
                self.proposal = self.session.propose(self.entry)
            except MaskingError as exc:
                self.message = f"no proposal: {exc}; click the objects"
                self.points, self.labels = [], None
            else:
                self.points = list(self.proposal.points)
                self.labels = self.proposal.labels
                bad = [m for m in self.proposal.matches if not m.ok]
                self.message = ("proposal from the first episode: " +
                                ("; ".join(f"object {m.obj} unsure ({m.reason})" for m in bad) + " -- correct it"
                                 if bad else "all objects matched") + "; enter accepts")
        self.obj = max((p.obj for p in self.points), default=1)
        self.redraw()

    def resegment(self) -> None:
        try:
            self.labels = self.session.segment(self.frame, self.points)
            if self.labels is not None and not np.any(self.labels > 0):
                self.message = "the clicks selected nothing yet"
        except MaskingError as exc:
            self.message = f"segmentation failed: {exc}"

    def redraw(self) -> None:
        f = self.frame
        pts = [(p.x, p.y, p.positive) for p in self.points]
        self.query_one("#image", ClickableImage).set_image(overlay_labels(f.rgb, self.labels, points=pts))
        n = int(self.labels.max(initial=0)) if self.labels is not None else 0
        e = self.entry
        lines = [f"episode {e.id} ({self.index + 1} of {len(self.session.episodes)})   object {self.obj}   "
                 f"{len(self.points)} click(s)   {n} object(s) in the mask   segmenter {self.session.options.segmenter}"
                 f" / tracker {self.session.options.tracker}",
                 self.message]
        self.query_one("#info", Static).update("\n".join(lines))

    # -- input ---------------------------------------------------------------------------
    def on_clickable_image_clicked(self, msg: ClickableImage.Clicked) -> None:
        if self.busy:
            self.message = "tracking in progress; wait for it to finish"
        elif msg.pixel is None:
            self.message = "that click is outside the image: click on the picture"
        else:
            if self.proposal is not None:  # the first correction replaces the matched clicks
                self.proposal = None
                self.points = [p for p in self.points if p.obj != self.obj]
            x, y = msg.pixel
            self.points.append(ClickPoint(float(x), float(y), positive=msg.positive, obj=self.obj))
            self.message = f"{'positive' if msg.positive else 'negative'} click at ({x}, {y}) for object {self.obj}"
            self.resegment()
        self.redraw()

    def action_next_object(self) -> None:
        if any(p.obj == self.obj and p.positive for p in self.points):
            self.obj += 1
            self.message = f"now clicking object {self.obj}"
        else:
            self.message = f"object {self.obj} has no positive click yet"
        self.redraw()

    def action_undo(self) -> None:
        if self.points:
            self.points.pop()
            if self.points:
                self.resegment()
            else:
                self.labels = None
            self.message = "last click removed"
        self.redraw()

    def action_clear(self) -> None:
        self.points, self.labels, self.proposal, self.obj = [], None, None, 1
        self.message = "clicks cleared"
        self.redraw()

    def action_accept(self) -> None:
        if self.busy:
            return
        if self.labels is None or not np.any(self.labels > 0):
            self.message = "the mask is empty: click at least one object"
            self.redraw()
            return
        if self.index == 0:
            try:
                self.session.set_reference(self.frame, self.labels, self.points)
            except MaskingError as exc:
                self.message = str(exc)
                self.redraw()
                return
        self.busy = True
        self.message = f"tracking episode {self.entry.id}..."
        self.redraw()
        matches = None if self.index == 0 or self.proposal is None else self.proposal.matches
        self.track(self.entry, self.labels.copy(), matches)

    @work(thread=True, exclusive=True)
    def track(self, entry, first: np.ndarray, matches) -> None:
        bar = self.query_one("#progress", ProgressBar)

        def progress(done: int, total: int) -> None:
            self.app.call_from_thread(bar.update, total=total, progress=done)

        try:
            result = self.session.mask_episode(entry, first, matches=matches, progress=progress)
        except MaskingError as exc:
            self.app.call_from_thread(self._tracked, None, str(exc))
        else:
            self.app.call_from_thread(self._tracked, result, "")

    def _tracked(self, result: EpisodeMaskResult | None, error: str) -> None:
        self.busy = False
        if result is None:
            self.message = f"tracking failed, nothing written for this episode: {error}"
            self.redraw()
            return
        self.results.append(result)
        if self.index + 1 >= len(self.session.episodes):
            self.done = True
            self.message = f"all {len(self.results)} episode(s) masked: {describe_result(result)}; escape quits"
            self.redraw()
            return
        self.index += 1
        self.points = []
        self.load_episode()
        self.message = f"episode {result.entry.id} written. " + self.message
        self.redraw()

    def action_quit_mode(self) -> None:
        if self.busy:
            self.message = "tracking in progress; quit when it has written the episode"
            self.redraw()
            return
        self.app.result = self.results
        self.app.exit(0 if self.done else 1)


def run_mask_tui(session: MaskSession, points: list[ClickPoint] | None = None) -> int:
    """Entry point of `sgdapp mask DATASET` (without --headless)."""
    app = SgdApp(lambda: MaskScreen(session, points))
    code = app.run()
    results = app.result or []
    for r in results:
        print(describe_result(r))
    print(f"masked {len(results)} of {len(session.episodes)} episode(s)")
    return int(code or 0)
