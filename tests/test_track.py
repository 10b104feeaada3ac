"""Trackers on real expert episodes of the stand-in, scored against the renderer's labels."""

import cv2
import numpy as np
import pytest
from sgdapp.policy.perception.click import ClickSegmenter
from sgdapp.policy.perception.segment import ClickPoint, Frame, SegmentError, Tracker, label_ious
from sgdapp.policy.perception.tracker import OracleTracker, ReprojectTracker
from sgdapp.sim.env import SimConfig, SimEnv
from sgdapp.sim.experts import make_expert


def interior(mask):
    d = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
    y, x = np.unravel_index(int(d.argmax()), d.shape)
    return float(x), float(y)


def frame_of(obs, jpeg: bool = False) -> Frame:
    """As the tracker sees a frame; jpeg: after the recorder's JPEG colour and millimetre depth."""
    rgb, depth = obs.rgb, obs.depth
    if jpeg:
        _, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 90])
        rgb = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
        depth = (np.round(depth * 1000.0) * 0.001).astype(np.float32)
    return Frame(rgb, depth, obs.K, obs.T_base_camera, obs.tcp, obs.gripper, labels=obs.labels)


def expert_episode(task: str, seed: int, frames: int):
    env = SimEnv(task, SimConfig(width=320, height=240))
    obs = env.reset(seed)
    expert = make_expert(env)
    out = [obs]
    while len(out) <= frames and not env.done:
        obs = env.step(expert.act(obs))
        out.append(obs)
    env.close()
    return out


_EPISODES: dict[str, list] = {}


def episode(task: str) -> list:
    if task not in _EPISODES:
        _EPISODES[task] = expert_episode(task, 0, 60)
    return _EPISODES[task]


@pytest.fixture(scope="module")
def pick_place():
    return episode("pick-place")


@pytest.mark.parametrize("task,jpeg", [("pick-place", False), ("pick-place", True), ("shelf-place", True)],
                         ids=["pick-place-rendered", "pick-place-as-recorded", "shelf-place-as-recorded"])
def test_reproject_tracker_holds_iou_after_50_frames(task, jpeg):
    """Frame 50: the cube is in the closed gripper, carried to the target (or the shelf)."""
    frames = episode(task)
    first = frames[0]
    clicks = [ClickPoint(*interior(first.labels == k), True, k) for k in (1, 2)]
    labels = ClickSegmenter().segment(frame_of(first, jpeg), clicks)
    tracker = ReprojectTracker()
    assert isinstance(tracker, Tracker)
    tracker.start(frame_of(first, jpeg), labels)
    ious = []
    for obs in frames[1:51]:
        ious.append(label_ious(tracker.track(frame_of(obs, jpeg)), obs.labels, [1, 2]))
    assert frames[50].gripper > 0.2, "frame 50 should show the cube held"
    assert min(ious[-1].values()) >= 0.7, ious[-1]
    assert np.mean([min(i.values()) for i in ious]) >= 0.8


def test_held_object_moves_with_the_tcp(pick_place):
    first = pick_place[0]
    labels = (first.labels == 1).astype(np.int32)
    tracker = ReprojectTracker()
    tracker.start(frame_of(first), labels)
    for obs in pick_place[1:]:
        tracker.track(frame_of(obs))
        if obs.gripper > 0.2 and obs.tcp[2, 3] > 0.1:  # lifted
            break
    assert tracker.objects[1].attached
    centre = np.median(tracker.objects[1].points, axis=0)
    assert np.linalg.norm(centre - obs.tcp[:3, 3]) < 0.03


def test_oracle_tracker_keeps_the_first_frame_numbering(pick_place):
    first = pick_place[0]
    swapped = np.zeros_like(first.labels)
    swapped[first.labels == 1] = 2
    swapped[first.labels == 2] = 1
    tracker = OracleTracker()
    tracker.start(frame_of(first), swapped)
    obs = pick_place[30]
    out = tracker.track(frame_of(obs))
    assert np.array_equal(out == 2, obs.labels == 1) and np.array_equal(out == 1, obs.labels == 2)
    assert not np.any(out == 255)


def test_tracking_before_start_is_an_error(pick_place):
    for tracker in (ReprojectTracker(), OracleTracker()):
        with pytest.raises(SegmentError, match="before"):
            tracker.track(frame_of(pick_place[1]))


def test_start_checks_the_label_image(pick_place):
    with pytest.raises(SegmentError, match="does not match"):
        ReprojectTracker().start(frame_of(pick_place[0]), np.zeros((10, 10), np.int32))
