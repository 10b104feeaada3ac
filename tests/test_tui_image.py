"""Half-block rendering and the click <-> pixel mapping it implies."""

from __future__ import annotations

import numpy as np
import pytest
from sgdapp.app.tui.image import UPPER_HALF, depth_to_rgb, fit_image, half_block_rows, overlay_labels


def test_top_pixel_is_foreground_bottom_is_background():
    img = np.zeros((2, 2, 3), np.uint8)
    img[0] = (200, 0, 0)
    img[1] = (0, 0, 200)
    (row,) = half_block_rows(img, 2, 1)
    seg = row[0]
    assert seg.text == UPPER_HALF
    assert seg.style.color.triplet[:3] == (200, 0, 0) and seg.style.bgcolor.triplet[:3] == (0, 0, 200)


def test_fit_keeps_aspect_and_centres():
    f = fit_image(240, 320, 100, 30)  # wide terminal: height limits, margins left and right
    assert f.rows == 30 and f.cols == 80 and f.off_x == 10 and f.off_y == 0  # a cell is 1 x 2 pixels


@pytest.mark.parametrize("px, py", [(0, 0), (319, 239), (160, 120), (17, 201)])
def test_cell_and_pixel_round_trip(px, py):
    f = fit_image(240, 320, 100, 30)
    back = f.to_pixel(*f.to_cell(px, py))
    assert back is not None and abs(back[0] - px) <= f.scale and abs(back[1] - py) <= 2 * f.scale


def test_outside_the_image_is_none():
    f = fit_image(240, 320, 100, 30)
    assert f.to_pixel(0, 0) is None and f.to_pixel(99, 5) is None and f.to_pixel(50, 30) is None


def test_depth_colours_and_invalid_black():
    d = np.full((4, 4), 1.0, np.float32)
    d[0, 0] = 0
    d[1, 1] = np.nan
    out = depth_to_rgb(d)
    assert out.shape == (4, 4, 3) and out[0, 0].tolist() == [0, 0, 0] and out[1, 1].tolist() == [0, 0, 0]
    assert depth_to_rgb(np.zeros((3, 3), np.float32)).max() == 0


def test_overlay_paints_labels_and_marks_points():
    rgb = np.zeros((20, 20, 3), np.uint8)
    lab = np.zeros((20, 20), np.int32)
    lab[2:5, 2:5] = 1
    out = overlay_labels(rgb, lab, points=[(15, 15, True), (10, 3, False)])
    assert out[3, 3].any() and not out[8, 2].any()
    assert out[15, 15].tolist() == [0, 255, 0] and out[3, 10].tolist() == [255, 0, 0]
