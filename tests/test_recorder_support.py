"""Shared helpers for the recorder tests: a deterministic synthetic RGB-D + robot source.

(Named test_recorder_* so it sits with the recorder's tests; it defines no tests itself.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from sgdapp.drivers.interfaces import Action, CameraInfo, Observation
from sgdapp.recorder.writer import EpisodeInfo, EpisodeWriter, WriterConfig

H, W = 48, 64
K = np.array([[60.0, 0.0, 32.0], [0.0, 60.0, 24.0], [0.0, 0.0, 1.0]])


def camera_pose() -> np.ndarray:
    T = np.eye(4)
    # looking down at the table from 0.8 m, rotated 180 deg about x (OpenCV optical frame)
    T[:3, :3] = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    T[:3, 3] = [0.5, 0.0, 0.8]
    return T


CAMERA = CameraInfo(width=W, height=H, K=K, T_base_camera=camera_pose(), name="fake")


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def fake_obs(i: int, h: int = H, w: int = W, dt: float = 0.1, t0: float = 100.0, labels: bool = True) -> Observation:
    """Frame i of a smooth synthetic episode; every field depends on i so mix-ups show."""
    rng = np.random.default_rng(i)
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = (4 * i) % 256
    rgb[:, : w // 2, 1] = 200
    rgb[h // 2:, :, 2] = 120
    depth = np.full((h, w), 0.8, np.float32) - 0.001 * i
    depth[: h // 4, : w // 4] = 0.0  # no reading
    depth[h // 2: h // 2 + 8, w // 2: w // 2 + 8] = 0.7 + rng.uniform(0, 0.01, (8, 8)).astype(np.float32)
    lab = None
    if labels:
        lab = np.zeros((h, w), np.int32)
        lab[h // 2: h // 2 + 8, w // 2: w // 2 + 8] = 1
        lab[2:6, 40:50] = 2
    tcp = np.eye(4)
    tcp[:3, :3] = rot_z(0.05 * i) @ np.diag([1.0, -1.0, -1.0])
    tcp[:3, 3] = [0.4 + 0.002 * i, -0.1 + 0.001 * i, 0.3 - 0.001 * i]
    tips = tcp[:3, 3] + np.array([[0, 0.03, -0.05], [0, -0.03, -0.05]])
    return Observation(t=t0 + dt * i, rgb=rgb, depth=depth, K=K, T_base_camera=camera_pose(),
                       q=np.linspace(-1, 1, 6) + 0.01 * i, tcp=tcp, gripper=min(1.0, 0.02 * i),
                       h=np.concatenate([tcp[:3, 3], tips.ravel()]), labels=lab)


def fake_action(i: int) -> Action:
    return Action(delta_xyz=np.array([0.002, 0.001, -0.001]) * (1 + i % 3), gripper=float(i > 10),
                  delta_yaw=0.01 * (i % 2), source="expert")


def info(task: str = "pick-place", seed: int | None = 7) -> EpisodeInfo:
    return EpisodeInfo(task=task, robot="fake", camera=CAMERA, teleop="expert", seed=seed, operator_note="test")


def write_episode(path: Path, n: int = 20, config: WriterConfig | None = None, success: bool = True,
                  labels: bool = True, dt: float = 0.1) -> Path:
    with EpisodeWriter(path, info(), config or WriterConfig(color_format="png")) as w:
        for i in range(n):
            w.write(fake_obs(i, labels=labels, dt=dt), fake_action(i))
        w.close(success=success)
    return path
