"""The deploy screen: mask the new scene's first frame, run the policy, watch, stop.

Mouse (mask phase, click masks): left click positive, right or shift+click negative; tab next
object, u undo, c clear. Keys: enter accept the mask and start the closed loop, space stop (the
arm halts within one control cycle), n next scene, r recover from the fault that ended the episode
(a protective stop, a gripper fault, a lost connection, a stopped program, a stalled camera; after the
listed steps), escape quit. The view shows colour with the tracked labels overlaid
and depth; on a real arm the dashboard's robot and safety modes are shown as well.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from sgdapp.app.deploy_session import DeploySession, DeploySnapshot
from sgdapp.app.tui.app import ModeScreen, SgdApp
from sgdapp.app.tui.image import ImageView, depth_to_rgb, overlay_labels
from sgdapp.app.tui.mask_screen import ClickableImage
from sgdapp.policy.perception.segment import ClickPoint
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal
from textual.widgets import Footer, Static


def format_deploy(s: DeploySnapshot, dry_run: bool) -> str:
    lines = [f"mode {s.mode:<8} episode {s.episode + (s.mode == 'running')}   step {s.step}   seed {s.seed}   "
             f"policy {s.policy_ms:.0f} ms{'   DRY RUN (the arm does not move)' if dry_run else ''}"]
    if s.robot_status:
        lines.append(s.robot_status)
    if s.recovery:
        steps = "  ".join(f"({i + 1}) {t}" for i, t in enumerate(s.recovery))
        lines.append(f"{s.fault_title or 'Fault'}. To recover: {steps}  Then press r.")
    lines.append(s.message)
    return "\n".join(lines)


class DeployScreen(ModeScreen):
    BINDINGS: ClassVar = [
        Binding("space", "halt", "STOP", priority=True),
        Binding("enter", "accept", "start"),
        Binding("tab", "next_object", "next object", priority=True),
        Binding("u", "undo", "undo"),
        Binding("c", "clear", "clear"),
        Binding("n", "next_scene", "next scene"),
        Binding("r", "recover", "recover"),
        Binding("escape", "quit_mode", "quit"),
    ]

    DEFAULT_CSS = """
    #views { height: 1fr; }
    #state { height: auto; min-height: 3; padding: 0 1; }
    """

    def __init__(self, session: DeploySession, poll_hz: float = 10.0) -> None:
        super().__init__()
        self.session = session
        self.poll_hz = poll_hz
        self.points: list[ClickPoint] = []
        self.obj = 1
        self.labels: np.ndarray | None = None
        self.note = ""
        self._shown: DeploySnapshot | None = None
        self._mask_for: object = None

    def compose_body(self) -> ComposeResult:
        with Horizontal(id="views"):
            yield ClickableImage("colour", id="colour")
            yield ImageView("depth", id="depth")
        yield Static("starting...", id="state")
        yield Footer()

    def on_mount(self) -> None:
        super().on_mount()
        if self.session._thread is None:
            self.session.start()
        self.session.prepare()
        self.set_interval(1.0 / self.poll_hz, self.refresh_view)

    # -- view ------------------------------------------------------------------------------------
    def refresh_view(self, force: bool = False) -> None:
        s = self.session.snapshot
        if s is self._shown and not force:
            return
        if s.mode == "mask" and s.obs is not None and self._mask_for is not s.obs:
            self._mask_for = s.obs  # a new scene: fresh clicks
            self.points, self.obj, self.labels = [], 1, None
            if self.session.options.mask == "oracle":
                self._segment()
        if s.obs is not None:
            labels = self.labels if s.mode == "mask" else s.labels
            pts = [(p.x, p.y, p.positive) for p in self.points] if s.mode == "mask" else None
            self.query_one("#colour", ClickableImage).set_image(overlay_labels(s.obs.rgb, labels, points=pts))
            if self._shown is None or s.obs is not self._shown.obs:
                self.query_one("#depth", ImageView).set_image(depth_to_rgb(s.obs.depth))
        text = format_deploy(s, self.session.options.dry_run)
        if self.note and s.mode == "mask":
            text += "\n" + self.note
        self.query_one("#state", Static).update(text)
        self._shown = s

    def _segment(self) -> None:
        obs = self.session.snapshot.obs
        if obs is None:
            return
        try:
            self.labels = self.session.segment(obs, self.points)
            self.note = f"object {self.obj}; {int(self.labels.max(initial=0))} object(s) in the mask"
        except Exception as exc:  # bad click, no depth: say so, keep the clicks
            self.note = f"segmentation failed: {exc}"

    # -- input -----------------------------------------------------------------------------------
    def on_clickable_image_clicked(self, msg: ClickableImage.Clicked) -> None:
        if self.session.snapshot.mode != "mask" or self.session.options.mask != "click":
            return
        if msg.pixel is None:
            self.note = "that click is outside the image: click on the picture"
        else:
            x, y = msg.pixel
            self.points.append(ClickPoint(float(x), float(y), positive=msg.positive, obj=self.obj))
            self._segment()
        self.refresh_view(force=True)

    def action_next_object(self) -> None:
        if any(p.obj == self.obj and p.positive for p in self.points):
            self.obj += 1
        self.note = f"now clicking object {self.obj}"
        self.refresh_view(force=True)

    def action_undo(self) -> None:
        if self.points:
            self.points.pop()
            if self.points:
                self._segment()
            else:
                self.labels = None
        self.refresh_view(force=True)

    def action_clear(self) -> None:
        self.points, self.obj, self.labels = [], 1, None
        self.refresh_view(force=True)

    def action_accept(self) -> None:
        s = self.session.snapshot
        if s.mode != "mask":
            return
        if self.labels is None or not np.any(self.labels > 0):
            self.note = "the mask is empty: click at least one object"
            self.refresh_view(force=True)
            return
        self.session.run(None if self.session.options.mask == "oracle" else self.labels.copy())

    def action_halt(self) -> None:
        self.session.halt()

    def action_next_scene(self) -> None:
        if self.session.snapshot.mode in ("done", "error"):
            self.session.prepare()

    def action_recover(self) -> None:
        if self.session.snapshot.recovery:
            self.session.recover()

    def action_quit_mode(self) -> None:
        self.session.close()
        self.app.result = self.session.results
        self.app.exit(0)


def run_deploy_tui(session: DeploySession) -> int:
    app = SgdApp(lambda: DeployScreen(session))
    try:
        app.run()
    finally:
        session.close()
    results = [r for r in session.results if r is not None]
    ok = sum(r.success for r in results)
    print(f"deployed {len(results)} episode(s), {ok} successful"
          + (f"; logged in {session.options.log_dir}" if session.options.log_dir else ""))
    return 0
