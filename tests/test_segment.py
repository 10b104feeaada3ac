"""The shared mask helpers: clicks, geometry, label images, the oracle."""

import numpy as np
import pytest
from sgdapp.policy.perception.segment import (
    ClickPoint,
    Frame,
    OracleSegmenter,
    Segmenter,
    SegmentError,
    backproject_image,
    check_points,
    compose,
    iou,
    label_ious,
    overlay,
    project,
    table_height,
)

K = np.array([[250.0, 0, 80], [0, 250.0, 60], [0, 0, 1]])


def _look_down(height: float) -> np.ndarray:
    """A camera `height` m above the base origin looking straight down (optical z = -base z)."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[2, 3] = height
    return T


def test_backproject_then_project_round_trips():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 1.5, (120, 160)).astype(np.float32)
    T = _look_down(1.0)
    pts = backproject_image(depth, K, T)
    uv, z = project(pts.reshape(-1, 3), K, T)
    v, u = np.mgrid[0:120, 0:160]
    assert np.allclose(uv[:, 0], u.ravel(), atol=1e-3) and np.allclose(uv[:, 1], v.ravel(), atol=1e-3)
    assert np.allclose(z, depth.ravel(), atol=1e-5)


def test_missing_depth_is_nan():
    depth = np.zeros((4, 5), np.float32)
    depth[1, 2] = 0.7
    pts = backproject_image(depth, K, _look_down(1.0))
    assert np.isfinite(pts[1, 2]).all() and np.isnan(pts[0, 0]).all()


def test_table_plane_known_and_ransac_fallback():
    depth = np.full((120, 160), 1.0, np.float32)  # a table 1 m below the camera
    depth[50:70, 70:90] = 0.95  # a 5 cm box on it
    h, kind = table_height(backproject_image(depth, K, _look_down(1.0)))
    assert kind == "known"
    assert abs(float(np.nanmedian(h[55:65, 75:85])) - 0.05) < 1e-3
    # The calibration is 4 cm off: the known z = 0 plane explains nothing, RANSAC finds the table.
    h, kind = table_height(backproject_image(depth, K, _look_down(1.04)))
    assert kind == "ransac"
    assert abs(float(np.nanmedian(h[0:20, 0:20]))) < 1e-3
    assert abs(float(np.nanmedian(h[55:65, 75:85])) - 0.05) < 2e-3


@pytest.mark.parametrize("x,y", [(-1, 5), (160, 5), (5, 120), (5, -0.6), (float("nan"), 3)])
def test_click_outside_the_image_is_a_clear_error(x, y):
    with pytest.raises(SegmentError, match=r"outside|not a number"):
        check_points([ClickPoint(x, y)], (120, 160))


def test_object_zero_is_refused():
    with pytest.raises(SegmentError, match="numbered from 1"):
        check_points([ClickPoint(3, 3, obj=0)], (120, 160))


def test_iou_and_label_ious():
    a = np.zeros((10, 10), bool)
    b = np.zeros((10, 10), bool)
    a[:5] = True
    b[:, :5] = True
    assert iou(a, b) == pytest.approx(25 / 75)
    assert iou(np.zeros((3, 3)), np.zeros((3, 3))) == 1.0
    truth = np.zeros((10, 10), int)
    truth[:5] = 1
    truth[9] = 255  # the robot is not an object
    assert label_ious(a.astype(int), truth) == {1: 1.0}


def test_compose_gives_overlaps_to_the_first_clicked():
    m1 = np.zeros((4, 4), bool)
    m2 = np.zeros((4, 4), bool)
    m1[:2] = True
    m2[1:3] = True
    lab = compose({2: m2, 1: m1}, (4, 4))
    assert lab.dtype == np.int32
    assert (lab[:2] == 1).all() and (lab[2] == 2).all() and (lab[3] == 0).all()


def test_overlay_tints_objects_and_marks_clicks():
    rgb = np.full((8, 8, 3), 100, np.uint8)
    lab = np.zeros((8, 8), int)
    lab[:4] = 1
    out = overlay(rgb, lab, [ClickPoint(6, 6, True), ClickPoint(1, 6, False)])
    assert out.shape == rgb.shape and out.dtype == np.uint8
    assert not np.array_equal(out[0, 0], rgb[0, 0])
    assert np.array_equal(out[7, 7 - 3], rgb[7, 4])  # untouched background
    assert (out[6, 6] == 255).all() and (out[6, 1] == 0).all()


def test_oracle_numbers_objects_by_click():
    renderer = np.zeros((20, 20), np.int32)
    renderer[2:6, 2:6] = 1
    renderer[10:15, 10:15] = 2
    renderer[0, :] = 255
    frame = Frame(np.zeros((20, 20, 3), np.uint8), np.ones((20, 20), np.float32), K, np.eye(4), labels=renderer)
    seg = OracleSegmenter()
    assert isinstance(seg, Segmenter)
    lab = seg.segment(frame, [ClickPoint(12, 12, True, 1), ClickPoint(3, 3, True, 2)])
    assert (lab[10:15, 10:15] == 1).all() and (lab[2:6, 2:6] == 2).all() and lab[0].max() == 0
    assert set(np.unique(seg.segment(frame, []))) == {0, 1, 2}
    with pytest.raises(SegmentError, match="renderer"):
        seg.segment(Frame(frame.rgb, frame.depth, K, np.eye(4)), [])
