"""Spatially equivariant augmentation: invertible, rigid, label- and gripper-preserving."""

import math

import numpy as np
import pytest
import torch
from sgdapp.policy.augment import apply_transform, augment, yaw_rotations
from sgdapp.policy.config import AugmentConfig


@pytest.fixture(autouse=True)
def one_thread():
    """Small tensors: one torch thread is faster, and far faster on a busy machine."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def batch(b=5, t=2, n=50, horizon=4, d=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.rand(b, t, n, 3, generator=g, dtype=torch.float64) - 0.5
    h = torch.rand(b, t, 9, generator=g, dtype=torch.float64) - 0.5
    act = torch.rand(b, horizon, d, generator=g, dtype=torch.float64) - 0.5
    return pts, h, act


def test_transform_then_inverse_is_identity():
    pts, h, act = batch()
    yaw = torch.linspace(0, 6, 5, dtype=torch.float64)
    R = yaw_rotations(yaw)
    c = h[:, -1, :3]
    p2, h2, a2 = apply_transform(pts, h, act, R, c)
    p3, h3, a3 = apply_transform(p2, h2, a2, R.transpose(1, 2), c)
    torch.testing.assert_close(p3, pts)
    torch.testing.assert_close(h3, h)
    torch.testing.assert_close(a3, act)


def test_rotation_is_about_the_current_gripper_and_rigid():
    pts, h, act = batch()
    p2, h2, a2 = augment(pts, h, act, AugmentConfig(), torch.Generator().manual_seed(1))
    torch.testing.assert_close(h2[:, -1, :3], h[:, -1, :3])  # the centre stays put
    allp = torch.cat([pts.flatten(1, 2), h.reshape(5, -1, 3)], dim=1)
    allp2 = torch.cat([p2.flatten(1, 2), h2.reshape(5, -1, 3)], dim=1)
    torch.testing.assert_close(torch.cdist(allp, allp), torch.cdist(allp2, allp2))
    assert not torch.allclose(p2, pts)
    # z is untouched by a yaw, and so are gripper command and delta yaw
    torch.testing.assert_close(p2[..., 2], pts[..., 2])
    torch.testing.assert_close(a2[..., 2:], act[..., 2:])
    torch.testing.assert_close(a2[..., :2].norm(dim=-1), act[..., :2].norm(dim=-1))


def test_actions_follow_the_scene():
    """A delta that moves the gripper onto a point still does so after augmentation."""
    pts, h, act = batch(b=3)
    act[:, 0, :3] = pts[:, -1, 0] - h[:, -1, :3]
    p2, h2, a2 = augment(pts, h, act, AugmentConfig(), torch.Generator().manual_seed(2))
    torch.testing.assert_close(h2[:, -1, :3] + a2[:, 0, :3], p2[:, -1, 0])


def test_off_is_identity_and_range_is_respected():
    pts, h, act = batch()
    out = augment(pts, h, act, AugmentConfig(yaw=False), torch.Generator())
    assert out[0] is pts and out[2] is act
    cfg = AugmentConfig(yaw_range=(0.5, 0.5))
    _, _, a2 = augment(pts, h, act, cfg, torch.Generator().manual_seed(0))
    expected = act[..., :2] @ yaw_rotations(torch.full((5,), 0.5, dtype=torch.float64))[:, :2, :2].transpose(1, 2)
    torch.testing.assert_close(a2[..., :2], expected)


def test_translation_jitter_moves_points_and_h_together():
    pts, h, act = batch()
    p2, h2, a2 = augment(pts, h, act, AugmentConfig(yaw=False, translate=0.05), torch.Generator().manual_seed(3))
    shift = p2[:, 0, 0] - pts[:, 0, 0]
    assert float(shift.abs().max()) <= 0.05 and float(shift.abs().max()) > 0
    torch.testing.assert_close(h2[:, -1, :3] - h[:, -1, :3], shift)
    torch.testing.assert_close(a2, act)


def test_yaw_draws_cover_the_circle():
    pts, h, act = batch(b=400, n=1, t=1)
    act[..., :3] = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    _, _, a2 = augment(pts, h, act, AugmentConfig(), torch.Generator().manual_seed(4))
    ang = np.arctan2(a2[:, 0, 1].numpy(), a2[:, 0, 0].numpy()) % (2 * math.pi)
    hist = np.histogram(ang, bins=8, range=(0, 2 * math.pi))[0]
    assert hist.min() > 25
