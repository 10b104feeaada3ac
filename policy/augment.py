"""Spatially equivariant augmentation: one yaw about the current gripper position per sample.

Applied jointly to the points of every observation step, to all three points of h and to the
delta xyz of every action, so the demonstrated motion stays consistent with the scene; the
gripper command and delta yaw are invariant to a rotation about z and are left alone.
"""

from __future__ import annotations

import torch
from sgdapp.policy.config import AugmentConfig


def yaw_rotations(yaw: torch.Tensor) -> torch.Tensor:
    """(B,) angles -> (B, 3, 3) rotations about z."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    z, o = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([c, -s, z, s, c, z, z, z, o], dim=-1).reshape(-1, 3, 3)


def apply_transform(
    points: torch.Tensor,
    h: torch.Tensor,
    action: torch.Tensor,
    rotation: torch.Tensor,
    center: torch.Tensor,
    shift: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rotate about `center` then shift: points (B,T,N,3), h (B,T,9), action (B,H,D>=3).

    rotation (B,3,3), center (B,3), shift (B,3) or None. Actions are deltas, so only the
    rotation applies to their xyz.
    """
    b = points.shape[0]
    c = center.reshape(b, 1, 1, 3)
    rt = rotation.transpose(1, 2).reshape(b, 1, 3, 3)
    new_points = (points - c) @ rt + c
    h3 = h.reshape(b, h.shape[1], 3, 3)
    new_h = (h3 - c) @ rt + c
    if shift is not None:
        s = shift.reshape(b, 1, 1, 3)
        new_points = new_points + s
        new_h = new_h + s
    new_action = action.clone()
    new_action[..., :3] = action[..., :3] @ rotation.transpose(1, 2)
    return new_points, new_h.reshape(h.shape), new_action


def augment(
    points: torch.Tensor,
    h: torch.Tensor,
    action: torch.Tensor,
    cfg: AugmentConfig,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Draw and apply one random transform per sample (identity when augmentation is off)."""
    if not cfg.yaw and cfg.translate <= 0:
        return points, h, action
    b, dev = points.shape[0], points.device
    lo, hi = cfg.yaw_range
    if cfg.yaw:
        yaw = lo + (hi - lo) * torch.rand(b, generator=generator, device=generator.device, dtype=points.dtype).to(dev)
    else:
        yaw = torch.zeros(b, device=dev, dtype=points.dtype)
    shift = None
    if cfg.translate > 0:
        shift = torch.rand(b, 3, generator=generator, device=generator.device, dtype=points.dtype).to(dev)
        shift = (shift * 2 - 1) * cfg.translate
    center = h[:, -1, :3]
    return apply_transform(points, h, action, yaw_rotations(yaw), center, shift)
