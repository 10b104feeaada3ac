"""Mask screen through the pilot: clicks become points, the overlay follows, enter tracks and writes."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from sgdapp.app.masking import MaskOptions, MaskSession
from sgdapp.app.recording import RecordConfig, record_sim
from sgdapp.app.tui.app import SgdApp
from sgdapp.app.tui.mask_screen import ClickableImage, MaskScreen
from sgdapp.recorder.dataset import Dataset
from sgdapp.recorder.reader import EpisodeReader
from test_tui_support import fast_keys, wait_for  # noqa: F401

SIZE = (100, 40)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("mask") / "ds"
    record_sim(RecordConfig(task="pick-place", episodes=2, out=out), width=128, height=96, log=lambda s: None)
    with EpisodeReader(Dataset.open(out).entries[0].path) as ep:
        truth = ep[0].labels.copy()  # the renderer's labels as recorded
    return out, truth


@pytest.fixture
def dataset(recorded, tmp_path):
    src, truth = recorded
    dst = tmp_path / "ds"
    shutil.copytree(src, dst)
    return dst, truth


def centre(mask: np.ndarray) -> tuple[float, float]:
    ys, xs = np.nonzero(mask)
    i = np.argmin((xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2)  # a pixel of the object near its middle
    return float(xs[i]), float(ys[i])


async def click_pixel(pilot, screen, px, py, **kw) -> None:
    view = screen.query_one("#image", ClickableImage)
    cx, cy = view.fit.to_cell(px, py)
    await pilot.click("#image", offset=(cx, cy), **kw)


def iou(a, b) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


async def test_click_accept_tracks_and_writes_every_episode(dataset):
    root, truth = dataset
    session = MaskSession.open(root, MaskOptions(segmenter="click"))
    app = SgdApp(lambda: MaskScreen(session))
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause(0.1)
        screen = app.screen
        px, py = centre(truth == 1)
        await click_pixel(pilot, screen, px, py)
        assert len(screen.points) == 1 and screen.points[0].positive and screen.points[0].obj == 1
        assert screen.labels is not None and iou(screen.labels == 1, truth == 1) > 0.5
        shown = screen.query_one("#image", ClickableImage).image
        assert not np.array_equal(shown, session.frame(session.episodes[0]).rgb)  # overlay painted
        await pilot.press("tab")
        assert screen.obj == 2
        px2, py2 = centre(truth == 2)
        await click_pixel(pilot, screen, px2, py2)
        assert iou(screen.labels == 2, truth == 2) > 0.5
        await pilot.press("enter")
        await wait_for(pilot, lambda: screen.index == 1 and not screen.busy, what="reference tracked")
        assert screen.proposal is not None and screen.labels.max() == 2  # matched from the reference
        await pilot.press("enter")
        await wait_for(pilot, lambda: screen.done, what="all episodes masked")
        await pilot.press("escape")
    assert app.return_code == 0
    for e in Dataset.open(root).entries:
        with EpisodeReader(e.path) as ep:
            lab = ep.load_arrays(labels=True).labels
            assert ep.metadata["labels"]["source"] == "click+reproject"
        assert lab.shape[0] == e.frames and set(np.unique(lab[0])) <= {0, 1, 2} and (lab[0] == 1).any()


async def test_right_and_shift_click_are_negative_and_outside_is_refused(dataset):
    root, truth = dataset
    session = MaskSession.open(root, MaskOptions(segmenter="click"))
    app = SgdApp(lambda: MaskScreen(session))
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause(0.1)
        screen = app.screen
        px, py = centre(truth == 1)
        await click_pixel(pilot, screen, px, py)
        await click_pixel(pilot, screen, 5, 5, button=3)
        await click_pixel(pilot, screen, 10, 5, shift=True)
        assert [p.positive for p in screen.points] == [True, False, False]
        view = screen.query_one("#image", ClickableImage)
        assert view.fit.off_x > 0  # the 4:3 image leaves a margin in a wide terminal
        await pilot.click("#image", offset=(0, 0))
        assert len(screen.points) == 3 and "outside the image" in screen.message
        await pilot.press("u")
        assert len(screen.points) == 2
        await pilot.press("c")
        assert screen.points == [] and screen.labels is None
        await pilot.press("enter")  # nothing clicked: refused, nothing written
        assert "empty" in screen.message and not screen.busy


async def test_oracle_segments_without_clicks(dataset):
    root, truth = dataset
    session = MaskSession.open(root, MaskOptions(segmenter="oracle", tracker="oracle"))
    app = SgdApp(lambda: MaskScreen(session))
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause(0.1)
        screen = app.screen
        assert screen.labels is not None and iou(screen.labels == 1, truth == 1) == 1.0
        await pilot.press("enter")
        await wait_for(pilot, lambda: screen.index == 1 and not screen.busy)
        await pilot.press("enter")
        await wait_for(pilot, lambda: screen.done)
    with EpisodeReader(Dataset.open(root).entries[1].path) as ep:
        assert (ep.load_arrays(labels=True).labels[0] == 2).any()
