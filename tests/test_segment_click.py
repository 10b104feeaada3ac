"""The offline click segmenter against the stand-in renderer's labels (the oracle)."""


import cv2
import numpy as np
import pytest
from sgdapp.policy.perception.click import ClickSegmenter
from sgdapp.policy.perception.segment import ClickPoint, Frame, Segmenter, SegmentError, iou, label_ious
from sgdapp.sim.env import SimConfig, SimEnv
from sgdapp.sim.tasks import TASKS


def interior(mask: np.ndarray) -> tuple[float, float]:
    """Where a user would click: the point deepest inside the object."""
    d = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
    y, x = np.unravel_index(int(d.argmax()), d.shape)
    return float(x), float(y)


def frame_of(obs) -> Frame:
    return Frame(obs.rgb, obs.depth, obs.K, obs.T_base_camera, obs.tcp, obs.gripper)


def clicks_for(labels: np.ndarray, n: int = 2) -> list[ClickPoint]:
    return [ClickPoint(*interior(labels == k), True, k) for k in range(1, n + 1)]


@pytest.fixture(scope="module")
def scenes():
    """Two first frames of each task (seeds 3 and 4), with the renderer's labels."""
    out = {}
    for task in TASKS:
        env = SimEnv(task, SimConfig(width=320, height=240))
        out[task] = [env.reset(seed) for seed in (3, 4)]
        env.close()
    return out


def test_click_segmenter_reaches_oracle_iou_on_every_task(scenes):
    seg = ClickSegmenter()
    assert isinstance(seg, Segmenter)
    worst = {}
    for task, observations in scenes.items():
        for obs in observations:
            lab = seg.segment(frame_of(obs), clicks_for(obs.labels))
            for k, v in label_ious(lab, obs.labels, [1, 2]).items():
                worst[(task, k)] = min(worst.get((task, k), 1.0), v)
    assert min(worst.values()) >= 0.8, worst


def test_labels_follow_click_order(scenes):
    obs = scenes["pick-place"][0]
    swapped = [ClickPoint(p.x, p.y, True, 3 - p.obj) for p in clicks_for(obs.labels)]
    lab = ClickSegmenter().segment(frame_of(obs), swapped)
    assert lab.dtype == np.int32 and set(np.unique(lab)) == {0, 1, 2}
    assert iou(lab == 1, obs.labels == 2) >= 0.8 and iou(lab == 2, obs.labels == 1) >= 0.8


def test_negative_click_cuts_the_region(scenes):
    obs = scenes["shelf-place"][0]
    shelf = obs.labels == 2
    ys, xs = np.nonzero(shelf)
    seg = ClickSegmenter()
    left = ClickPoint(float(xs.min() + 2), float(ys[xs.argmin()]), True, 1)
    whole = seg.segment(frame_of(obs), [left])
    assert iou(whole == 1, shelf) >= 0.8
    # A negative click on the far side of the same surface: that side is no longer the object.
    far = ClickPoint(float(xs.max() - 2), float(ys[xs.argmax()]), False, 1)
    cut = seg.segment(frame_of(obs), [left, far])
    assert cut[int(far.y), int(far.x)] == 0
    assert cut[int(left.y), int(left.x)] == 1
    assert (cut == 1).sum() < (whole == 1).sum()


def test_gripper_is_not_part_of_a_clicked_object(scenes):
    obs = scenes["pick-place"][0]
    lab = ClickSegmenter().segment(frame_of(obs), clicks_for(obs.labels))
    assert not np.any((lab > 0) & (obs.labels == 255))


def test_click_outside_the_image_names_the_click(scenes):
    obs = scenes["push"][0]
    with pytest.raises(SegmentError, match=r"\(320, 10\) lies outside the 320x240 image"):
        ClickSegmenter().segment(frame_of(obs), [ClickPoint(320, 10)])


def test_frame_without_depth_is_refused(scenes):
    obs = scenes["push"][0]
    f = Frame(obs.rgb, np.zeros_like(obs.depth), obs.K, obs.T_base_camera)
    with pytest.raises(SegmentError, match="no readings"):
        ClickSegmenter().segment(f, [ClickPoint(10, 10)])


def test_stale_calibration_falls_back_to_the_fitted_table(scenes):
    """A bumped camera: the pose says the table is 4 cm off and tilted 4.6 degrees; RANSAC finds it."""
    from sgdapp.policy.perception.click import analyse

    c, s = np.cos(0.08), np.sin(0.08)
    tilt = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    for task in ("pick-place", "shelf-place"):
        obs = scenes[task][1]
        T = obs.T_base_camera.copy()
        T[2, 3] += 0.04
        T[:3, :3] = tilt @ T[:3, :3]
        frame = Frame(obs.rgb, obs.depth, obs.K, T)
        assert analyse(frame).plane == "ransac"
        lab = ClickSegmenter().segment(frame, clicks_for(obs.labels))
        assert min(label_ious(lab, obs.labels, [1, 2]).values()) >= 0.8
