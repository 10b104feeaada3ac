"""Shared helpers for the TUI tests (no tests here).

Textual's pilot waits for the *process* to go idle after each key (up to 1 s, twice); our
screens run a control thread that is never idle, so every press would cost 2 s. `fast_keys`
replaces that wait with a short yield; tests then wait on the state they expect instead.
"""

from __future__ import annotations

import asyncio
import time

import pytest


async def _short_idle(min_sleep: float = 0.0, max_sleep: float = 1.0) -> None:
    await asyncio.sleep(0.005)


@pytest.fixture(autouse=True)
def fast_keys(monkeypatch):
    import textual.app
    import textual.pilot

    monkeypatch.setattr(textual.app, "wait_for_idle", _short_idle)
    monkeypatch.setattr(textual.pilot, "wait_for_idle", _short_idle)


async def wait_for(pilot, cond, timeout: float = 30.0, what: str = "condition", state=None) -> None:
    """Poll `cond` while the app runs; on timeout say what was awaited and, if given, `state()`."""
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            extra = f"; state: {state()}" if state is not None else ""
            raise AssertionError(f"{what} not reached in {timeout} s{extra}")
        await pilot.pause(0.05)
