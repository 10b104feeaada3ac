"""Later episodes: the first episode's objects found again by matching."""

import cv2
import numpy as np
from sgdapp.policy.perception.click import ClickSegmenter
from sgdapp.policy.perception.match import describe, match_objects
from sgdapp.policy.perception.segment import ClickPoint, Frame, label_ious
from sgdapp.sim.env import SimConfig, SimEnv


def interior(mask):
    d = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
    y, x = np.unravel_index(int(d.argmax()), d.shape)
    return float(x), float(y)


def frame_of(obs) -> Frame:
    return Frame(obs.rgb, obs.depth, obs.K, obs.T_base_camera, obs.tcp, obs.gripper)


def test_matching_reseeds_every_object_in_new_episodes():
    for task in ("pick-place", "shelf-place"):
        env = SimEnv(task, SimConfig(width=320, height=240))
        first = env.reset(0)
        seg = ClickSegmenter()
        ref = seg.segment(frame_of(first), [ClickPoint(*interior(first.labels == k), True, k) for k in (1, 2)])
        models = describe(frame_of(first), ref)
        assert [m.obj for m in models] == [1, 2]
        for seed in (7, 8):
            obs = env.reset(seed)
            matches = match_objects(models, frame_of(obs))
            assert [m.obj for m in matches] == [1, 2]
            assert all(m.ok and m.click is not None for m in matches), matches
            lab = seg.segment(frame_of(obs), [m.click for m in matches])
            assert min(label_ious(lab, obs.labels, [1, 2]).values()) >= 0.8
        env.close()


def test_missing_object_is_reported_not_invented():
    env = SimEnv("pick-place", SimConfig(width=320, height=240))
    first = env.reset(0)
    ref = (first.labels == 1).astype(np.int32)
    models = describe(frame_of(first), ref)
    obs = env.reset(5)
    rgb = obs.rgb.copy()
    rgb[obs.labels == 1] = rgb[0, 0]  # paint the cube out of the colour image
    frame = Frame(rgb, obs.depth, obs.K, obs.T_base_camera)
    (m,) = match_objects(models, frame)
    assert m.click is None and not m.ok and m.score == 0.0
    env.close()
