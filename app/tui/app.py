"""The Textual application shell shared by every mode.

`SgdApp` opens one mode screen (record, mask, train, deploy). Every screen derives from
`ModeScreen`, which replaces its content by a clear message while the terminal is smaller than
the screen needs, and restores it when the window grows again; nothing running underneath
(an episode, a training job) is interrupted by that.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from textual.app import App, ComposeResult
from textual.containers import Container
from textual.events import Resize
from textual.screen import Screen
from textual.widgets import Static

MIN_COLS, MIN_ROWS = 60, 18


class ModeScreen(Screen):
    """A mode's screen; subclasses put their widgets inside `#body` via `compose_body`."""

    min_size: tuple[int, int] = (MIN_COLS, MIN_ROWS)

    DEFAULT_CSS = """
    #too-small { display: none; width: 100%; height: 100%; content-align: center middle; color: $warning; }
    ModeScreen.small #too-small { display: block; }
    ModeScreen.small #body { display: none; }
    #body { width: 100%; height: 100%; }
    """

    def compose(self) -> ComposeResult:
        yield Static("", id="too-small")
        with Container(id="body"):
            yield from self.compose_body()

    def compose_body(self) -> ComposeResult:  # pragma: no cover - overridden
        yield from ()

    @property
    def too_small(self) -> bool:
        return self.has_class("small")

    def on_mount(self) -> None:
        self._check_size(self.app.size.width, self.app.size.height)

    def on_resize(self, event: Resize) -> None:
        self._check_size(event.size.width, event.size.height)

    def _check_size(self, cols: int, rows: int) -> None:
        need_c, need_r = self.min_size
        small = cols < need_c or rows < need_r
        self.set_class(small, "small")
        if small:
            self.query_one("#too-small", Static).update(
                f"The terminal is too small: {cols}x{rows} characters, this screen needs at least "
                f"{need_c}x{need_r}.\nEnlarge the window (or reduce the font size). Nothing has been stopped "
                "or lost; space still halts the arm.")


class SgdApp(App):
    """Runs one mode screen; `result` carries what the screen produced (exit code, paths)."""

    TITLE = "sgdapp"

    def __init__(self, screen_factory: Callable[[], Screen], **kw: Any) -> None:
        super().__init__(**kw)
        self._factory = screen_factory
        self.result: Any = None

    def on_mount(self) -> None:
        self.push_screen(self._factory())
