"""Spatially equivariant augmentation: invertible, rigid, label- and gripper-preserving."""

import math

import numpy as np
import pytest
import torch
from sgdapp.policy.augment import apply_transform, augment, yaw_rotations
from sgdapp.policy.config import AugmentConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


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


def test_history_in_the_current_frame_matches_building_it_from_the_base_frame():
    """`in_current_frame` re-expresses older steps in the current step's reference frame: the same
    as transforming their base-frame points with the current frame directly (rotations included)."""
    from sgdapp.policy.augment import yaw_rotations
    from sgdapp.policy.data import in_current_frame

    g = torch.Generator().manual_seed(3)
    B, T, N = 4, 3, 16
    base_pts = torch.rand(B, T, N, 3, generator=g)
    base_h = torch.rand(B, T, 9, generator=g)
    R = yaw_rotations(torch.rand(B * T, generator=g) * 6.28).reshape(B, T, 3, 3)  # base-from-reference
    o = torch.rand(B, T, 3, generator=g)

    def to_ref(p, k):  # (B, ..., 3) base -> step k's reference frame, as sgp.to_reference does
        return (p - o[:, k].reshape(B, *([1] * (p.dim() - 2)), 3)) @ R[:, k].reshape(B, *([1] * (p.dim() - 3)), 3, 3)

    own_pts = torch.stack([to_ref(base_pts[:, k], k) for k in range(T)], 1)
    own_h = torch.stack([to_ref(base_h[:, k].reshape(B, 3, 3), k).reshape(B, 9) for k in range(T)], 1)
    pts, h = in_current_frame(own_pts, own_h, R, o)
    cur = T - 1
    want_pts = torch.stack([to_ref(base_pts[:, k], cur) for k in range(T)], 1)
    want_h = torch.stack([to_ref(base_h[:, k].reshape(B, 3, 3), cur).reshape(B, 9) for k in range(T)], 1)
    torch.testing.assert_close(pts, want_pts, atol=1e-5, rtol=0)
    torch.testing.assert_close(h, want_h, atol=1e-5, rtol=0)
    assert torch.equal(pts[:, -1], own_pts[:, -1])  # the current step is untouched
    # In the gripper frame (no rotation) the older step's TCP entry is the gripper's motion, reversed.
    gh = own_h.clone()
    gh[..., :3] = 0.0
    _, h2 = in_current_frame(own_pts, gh, torch.eye(3).expand(B, T, 3, 3), o)
    torch.testing.assert_close(h2[:, 0, :3], o[:, 0] - o[:, -1])


def test_config_overrides_are_checked():
    from sgdapp.policy.config import ConfigError, apply_overrides
    from sgdapp.policy.presets import make_config
    from sgdapp.policy.train import TrainConfig

    cfg = make_config()
    apply_overrides(cfg, ["history_frame=current", "sgp.n_points=512", "n_action_steps=2",
                          "model.down_dims=[64,128]"], sections=("sgp", "model", "diffusion", "augment"))
    assert (cfg.history_frame, cfg.sgp.n_points, cfg.n_action_steps, cfg.model.down_dims) == \
        ("current", 512, 2, (64, 128))
    train = TrainConfig()
    apply_overrides(train, ["ema_power=0.8", "lr=1e-3"])
    assert (train.ema_power, train.lr) == (0.8, 1e-3)
    for bad in (["sgp.n_pionts=5"], ["n_points=5"], ["sgp.n_points=many"], ["sgp.n_points=1.5"], ["horizon"],
                ["nosection.x=1"], ["sgp=3"]):
        with pytest.raises(ConfigError):
            apply_overrides(make_config(), bad, sections=("sgp", "model", "diffusion", "augment"))


def test_a_config_written_before_history_frame_existed_keeps_its_own_frames():
    from sgdapp.policy.config import PolicyConfig
    from sgdapp.policy.presets import make_config

    data = make_config().to_dict()
    assert data["history_frame"] == "current"  # the default for new policies
    del data["history_frame"]
    assert PolicyConfig.from_dict(data).history_frame == "own"


def test_a_config_written_before_point_scale_existed_loads_unscaled():
    from sgdapp.policy.config import PolicyConfig
    from sgdapp.policy.presets import make_config

    cfg = make_config()
    cfg.model.point_scale, cfg.model.point_radius = 3.0, 0.2
    data = cfg.to_dict()
    again = PolicyConfig.from_dict(data).model
    assert (again.point_scale, again.point_radius) == (3.0, 0.2)  # written values win over defaults
    del data["model"]["point_scale"], data["model"]["point_radius"]
    old = PolicyConfig.from_dict(data).model
    assert (old.point_scale, old.point_radius) == (1.0, 0.0)  # metres, as such a checkpoint was trained


def test_point_radius_defaults_to_a_decimetre_and_rejects_negative():
    from sgdapp.policy.config import ConfigError, PolicyConfig
    from sgdapp.policy.presets import make_config

    cfg = PolicyConfig()
    assert (cfg.model.point_scale, cfg.model.point_radius) == (10.0, 0.1)  # rule 4's default
    assert make_config("sgd").model.point_radius == 0.1
    assert make_config("dp3").model.point_scale == 1.0 and make_config("dp3").model.point_radius == 0.0
    data = cfg.to_dict()
    del data["model"]["point_radius"]  # written when point_scale existed but the fall-off did not
    assert PolicyConfig.from_dict(data).model.point_radius == 0.0
    cfg.model.point_radius = -0.1
    with pytest.raises(ConfigError, match="point_radius"):
        cfg.validate()
