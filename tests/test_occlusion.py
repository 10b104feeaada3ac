"""Object permanence: a hidden object is kept where it was last seen, or moves with the hand."""

import numpy as np
import pytest
from sgdapp.policy.config import PolicyConfig, SGPConfig
from sgdapp.policy.data import build_frames, cache_key
from sgdapp.policy.occlusion import OcclusionMemory
from sgdapp.policy.sgp import observation_cloud, occlusion_memory
from sgdapp.policy.synthetic import camera, gripper_h, reach_episode, render

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def cloud_of(center, n=20, c=1):
    pts = np.asarray(center, np.float32) + np.random.default_rng(0).normal(0, 0.005, (n, 3)).astype(np.float32)
    return pts, np.full(n, c, np.int64)


def with_table(pts, cats, n=50):
    table = np.random.default_rng(1).uniform(-0.5, 0.5, (n, 3)).astype(np.float32)
    return np.concatenate([table, pts]), np.concatenate([np.zeros(n, np.int64), cats])


def test_a_visible_object_passes_through_unchanged():
    mem = OcclusionMemory(n_objects=1, hidden_below=10, carry_radius=0.1)
    pts, cats = with_table(*cloud_of([0.5, 0.0, 0.02]))
    out_p, out_c = mem.fill(pts, cats, np.array([0.3, 0.0, 0.2]))
    assert out_p is pts and out_c is cats and mem.filled == ()


def test_a_hidden_object_far_from_the_hand_stays_where_it_was_last_seen():
    mem = OcclusionMemory(n_objects=1, hidden_below=10, carry_radius=0.1)
    obj, cats = cloud_of([0.5, 0.0, 0.02])
    mem.fill(*with_table(obj, cats), np.array([0.3, 0.0, 0.2]))  # 0.28 m from the hand
    few = obj[:3]  # the arm now hides all but three of its points
    out_p, out_c = mem.fill(*with_table(few, cats[:3]), np.array([0.1, 0.2, 0.3]))
    assert mem.filled == (1,)
    assert (out_c == 1).sum() == 3 + len(obj)  # the visible few and the remembered cloud
    np.testing.assert_allclose(out_p[out_c == 1][3:], obj, atol=1e-6)


def test_a_hidden_object_at_the_hand_moves_with_it():
    mem = OcclusionMemory(n_objects=1, hidden_below=10, carry_radius=0.1)
    obj, cats = cloud_of([0.5, 0.0, 0.02])
    tcp0 = np.array([0.45, 0.0, 0.03])  # pushing it: 5 cm behind
    mem.fill(*with_table(obj, cats), tcp0)
    moved = np.array([0.0, 0.04, 0.0])
    out_p, out_c = mem.fill(*with_table(obj[:0], cats[:0]), tcp0 + moved)
    np.testing.assert_allclose(out_p[out_c == 1], obj + moved, atol=1e-6)


def test_an_object_never_seen_stays_absent_and_reset_forgets():
    mem = OcclusionMemory(n_objects=2, hidden_below=10, carry_radius=0.1)
    obj, cats = cloud_of([0.5, 0.0, 0.02])
    mem.fill(*with_table(obj, cats), np.zeros(3))  # object 2 never seen
    out_p, out_c = mem.fill(*with_table(obj[:0], cats[:0]), np.zeros(3))
    assert mem.filled == (1,) and not (out_c == 2).any() and (out_c == 1).sum() == len(out_p) - 50
    mem.reset()
    _, out_c = mem.fill(*with_table(obj[:0], cats[:0]), np.zeros(3))
    assert mem.filled == () and not (out_c > 0).any()


def test_bad_settings_are_refused():
    with pytest.raises(ValueError):
        OcclusionMemory(1, hidden_below=0, carry_radius=0.1)
    with pytest.raises(ValueError):
        OcclusionMemory(1, hidden_below=5, carry_radius=-1.0)
    assert occlusion_memory(SGPConfig()) is None  # off by default
    assert isinstance(occlusion_memory(SGPConfig(remember_occluded=True)), OcclusionMemory)


def test_through_sgp_the_hidden_box_keeps_its_share_of_points():
    """The rendered box is hidden in the second frame (labelled background, as a tracker that lost
    it would): without the memory its share goes to the table; with it, it keeps its share, at its
    last-seen place in the reference frame of the new TCP."""
    K, T = camera()
    tcp = np.array([0.05, -0.02, 0.3])
    depth, labels = render(K, T, (60, 80), np.array([0.1, 0.05]), 0.06, 0.05, tcp)
    h = gripper_h(tcp, 0.0)
    hidden = np.where(labels == 1, 0, labels)
    cfg = SGPConfig(n_points=90, remember_occluded=True)
    mem = occlusion_memory(cfg)
    first = observation_cloud(depth, labels, K, T, h, cfg, np.random.default_rng(0), mem)
    h2 = gripper_h(tcp + np.array([0.2, 0.0, 0.0]), 0.0)  # the hand moved 0.2 m away (beyond carry_radius)
    second = observation_cloud(depth, hidden, K, T, h2, cfg, np.random.default_rng(0), mem)
    off = observation_cloud(depth, hidden, K, T, h2, SGPConfig(n_points=90), np.random.default_rng(0))
    assert np.bincount(off.labels).tolist() == [90]
    assert np.bincount(second.labels).tolist() == [45, 45]
    box_then = first.points[first.labels == 1].mean(axis=0) + first.origin
    box_now = second.points[second.labels == 1].mean(axis=0) + second.origin
    np.testing.assert_allclose(box_now, box_then, atol=0.01)


def test_training_clouds_are_the_same_with_it_on_when_nothing_is_hidden():
    """The synthetic demos keep the box in view in every frame, so turning the memory on must not
    change one number of the training clouds (what lets it be scored on older checkpoints)."""
    eps = [reach_episode(s, steps=12) for s in range(2)]
    for ep in eps:
        assert ((ep["labels"] == 1).reshape(len(ep["labels"]), -1).sum(axis=1) >= 10).all()
    off = build_frames(eps, PolicyConfig(), seed=3)
    cfg = PolicyConfig()
    cfg.sgp.remember_occluded = True
    on = build_frames(eps, cfg, seed=3)
    for name in ("points", "labels", "h", "rotation", "origin", "action", "episode_start"):
        np.testing.assert_array_equal(getattr(on, name), getattr(off, name))


def test_the_memory_is_in_the_cache_key_only_when_on():
    sgp = SGPConfig()
    before = cache_key(sgp, False, 0, ["0:abc"])
    assert before == cache_key(SGPConfig(hidden_below=3), False, 0, ["0:abc"])  # off: its settings do not matter
    assert before != cache_key(SGPConfig(remember_occluded=True), False, 0, ["0:abc"])
