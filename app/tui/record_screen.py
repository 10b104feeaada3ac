"""The record screen: live colour and depth, robot state, and the keys that drive a session.

Keys: enter start/stop an episode, space halt (the arm stops within one control cycle),
arrows jog x/y, w/s jog z, q/e yaw, g gripper, [ ] speed, h reset phase (home, next seed),
d discard the last episode (then enter records it again with the same seed), y/n mark the last
episode success/failure, escape quit (a running episode is stopped and kept).
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from sgdapp.app.record_session import RecordSession, Snapshot
from sgdapp.app.teleop import JOG_KEYS
from sgdapp.app.tui.app import ModeScreen
from sgdapp.app.tui.image import ImageView, depth_to_rgb
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal
from textual.events import Key
from textual.widgets import Footer, Static


def format_state(s: Snapshot) -> str:
    """The text panel under the images (kept a function so tests can read it plainly)."""
    lines = [f"mode {s.mode:<10} episode {min(s.episode + (s.mode == 'recording'), 999)} of {s.target}   "
             f"frame {s.frame}   {s.elapsed:5.1f} s   dropped {s.dropped}   seed {s.seed}   speed x{s.speed:g}"]
    if s.obs is not None:
        p = s.obs.tcp[:3, 3]
        q = np.degrees(s.obs.q)
        lines.append(f"tcp x {p[0]:+.3f}  y {p[1]:+.3f}  z {p[2]:+.3f} m   gripper {s.obs.gripper:.2f} "
                     f"(cmd {'closed' if s.gripper >= 0.5 else 'open'})")
        lines.append("q " + " ".join(f"{v:+7.1f}" for v in q) + " deg")
    if s.last is not None:
        verdict = {True: "success", False: "failed", None: "unmarked"}[s.last.success]
        lines.append(f"last: episode {s.last.id}, {s.last.frames} frames, {verdict}"
                     f"{'' if s.last.complete else ', INCOMPLETE'}")
    lines.append(s.message)
    return "\n".join(lines)


class RecordScreen(ModeScreen):
    BINDINGS: ClassVar = [
        Binding("space", "halt", "HALT", priority=True),
        Binding("enter", "toggle_episode", "start/stop"),
        Binding("g", "gripper", "gripper"),
        Binding("h", "reset_phase", "reset"),
        Binding("d", "discard", "discard"),
        Binding("y", "mark(True)", "success"),
        Binding("n", "mark(False)", "fail"),
        Binding("left_square_bracket", "slower", "slower"),
        Binding("right_square_bracket", "faster", "faster"),
        Binding("escape", "quit_mode", "quit"),
    ]

    DEFAULT_CSS = """
    #views { height: 1fr; }
    #state { height: auto; min-height: 5; padding: 0 1; }
    """

    def __init__(self, session: RecordSession, poll_hz: float = 10.0) -> None:
        super().__init__()
        self.session = session
        self.poll_hz = poll_hz
        self._shown: Snapshot | None = None

    def compose_body(self) -> ComposeResult:
        with Horizontal(id="views"):
            yield ImageView("colour", id="colour")
            yield ImageView("depth", id="depth")
        yield Static("starting...", id="state")
        yield Footer()

    def on_mount(self) -> None:
        super().on_mount()
        if self.session._thread is None:
            self.session.start()
        self.set_interval(1.0 / self.poll_hz, self.refresh_view)

    def refresh_view(self) -> None:
        s = self.session.snapshot
        if s is self._shown:
            return
        if s.obs is not None and (self._shown is None or s.obs is not self._shown.obs):
            self.query_one("#colour", ImageView).set_image(s.obs.rgb)
            self.query_one("#depth", ImageView).set_image(depth_to_rgb(s.obs.depth))
        self.query_one("#state", Static).update(format_state(s))
        self._shown = s

    def on_key(self, event: Key) -> None:
        if event.key in JOG_KEYS:
            self.session.teleop.jog_key(event.key)
            event.stop()

    # -- actions -------------------------------------------------------------------------------
    def action_halt(self) -> None:
        self.session.halt()

    def action_toggle_episode(self) -> None:
        self.session.toggle_episode()

    def action_gripper(self) -> None:
        self.session.teleop.toggle_gripper()

    def action_reset_phase(self) -> None:
        self.session.reset_phase()

    def action_discard(self) -> None:
        self.session.discard_last()

    def action_mark(self, success: bool) -> None:
        self.session.mark(success)

    def action_slower(self) -> None:
        self.session.teleop.slower()

    def action_faster(self) -> None:
        self.session.teleop.faster()

    def action_quit_mode(self) -> None:
        self.session.close()
        self.app.result = self.session.snapshot
        self.app.exit(0)
