"""A tiny analytic scene and scripted reach-and-grasp demos, for tests and benchmarks.

A camera looks straight down on a table with one box (label 1) and the gripper (label 255,
as the sim's oracle labels give it). Depth is exact, so tests can check geometry, and the
demo is learnable, so training tests can check that the loss really falls.
"""

from __future__ import annotations

import numpy as np


def camera(height: float = 1.0, w: int = 80, hgt: int = 60, f: float = 70.0) -> tuple[np.ndarray, np.ndarray]:
    """K and T_base_camera of a camera at (0, 0, height) looking down (-z)."""
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (hgt - 1) / 2], [0, 0, 1]], np.float64)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # optical x = base x, y = -base y, z = -base z
    T[:3, 3] = [0, 0, height]
    return K, T


def gripper_h(tcp: np.ndarray, opening: float, yaw: float = 0.0) -> np.ndarray:
    """9-D h: TCP and fingertips +-opening/2 along the yaw direction."""
    d = np.array([np.cos(yaw), np.sin(yaw), 0.0]) * (0.04 * (1.0 - opening) + 0.005)
    return np.concatenate([tcp, tcp - d, tcp + d]).astype(np.float32)


def render(
    K: np.ndarray, T: np.ndarray, shape: tuple[int, int], box_xy: np.ndarray, box_size: float, box_h: float,
    tcp: np.ndarray, grip_size: float = 0.03,
) -> tuple[np.ndarray, np.ndarray]:
    """Depth (metres) and labels of the table (0), the box (1) and the gripper (255)."""
    hgt, w = shape
    cam_z = T[2, 3]
    u, v = np.meshgrid(np.arange(w), np.arange(hgt))
    rx, ry = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    depth = np.full(shape, cam_z, np.float32)
    labels = np.zeros(shape, np.int32)
    for z_top, center, half, lab in ((box_h, box_xy, box_size / 2, 1), (tcp[2], tcp[:2], grip_size / 2, 255)):
        d = cam_z - z_top
        x, y = T[0, 3] + rx * d, T[1, 3] - ry * d
        hit = (np.abs(x - center[0]) <= half) & (np.abs(y - center[1]) <= half) & (d < depth)
        depth[hit] = d
        labels[hit] = lab
    return depth, labels


def reach_episode(seed: int, steps: int = 30, shape: tuple[int, int] = (60, 80)) -> dict[str, np.ndarray]:
    """A scripted demo: move above the box, descend, close. Arrays in the recorder's layout."""
    rng = np.random.default_rng(seed)
    K, T = camera(w=shape[1], hgt=shape[0])
    box = rng.uniform(-0.15, 0.15, 2)
    tcp = np.array([*rng.uniform(-0.2, 0.2, 2), 0.35])
    grip = 0.0
    out: dict[str, list] = {k: [] for k in ("depth", "labels", "T_base_camera", "h", "action", "tcp", "gripper")}
    for _ in range(steps):
        depth, labels = render(K, T, shape, box, 0.05, 0.05, tcp)
        target = np.array([box[0], box[1], 0.35 if np.linalg.norm(tcp[:2] - box) > 0.01 else 0.07])
        delta = np.clip(target - tcp, -0.03, 0.03)
        close = 1.0 if tcp[2] < 0.08 else 0.0
        out["depth"].append(depth)
        out["labels"].append(labels)
        out["T_base_camera"].append(T)
        out["h"].append(gripper_h(tcp, grip))
        out["action"].append(np.array([*delta, close], np.float32))
        out["gripper"].append(grip)
        pose = np.eye(4)
        pose[:3, 3] = tcp
        out["tcp"].append(pose)
        tcp = tcp + delta
        grip = close
    arrays = {k: np.stack(v) for k, v in out.items()}
    arrays["K"] = K
    arrays["t"] = np.arange(steps) * 0.1
    arrays["delta_yaw"] = np.zeros(steps, np.float32)
    return arrays
