"""Named configs: the paper's method, the DP3 baseline and the single ablations, and model sizes.

A method preset changes only SGP frame/sampling, augmentation and the action head; a size
changes only the network and the point count. Both are plain field values applied to a `PolicyConfig`.
"""

from __future__ import annotations

import copy
from typing import Any

from sgdapp.policy.config import ConfigError, PolicyConfig

METRES: dict[str, Any] = {"point_scale": 1.0, "point_radius": 0.0}
"""Points enter the encoder in metres. The base-frame presets keep it: their origin is the robot
base, so a gain that falls off with distance from the gripper has no meaning there."""

METHOD_PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "sgd": {"sgp": {"frame": "gripper", "sampling": "category"}, "augment": {"yaw": True}},
    "dp3": {"sgp": {"frame": "base", "sampling": "uniform"}, "augment": {"yaw": False}, "model": METRES},
    "no-cat": {"sgp": {"frame": "gripper", "sampling": "uniform"}, "augment": {"yaw": True}},
    "base-frame": {"sgp": {"frame": "base", "sampling": "category"}, "augment": {"yaw": True}, "model": METRES},
    "no-aug": {"sgp": {"frame": "gripper", "sampling": "category"}, "augment": {"yaw": False}},
    "sgd-flow": {
        "sgp": {"frame": "gripper", "sampling": "category"},
        "augment": {"yaw": True},
        "diffusion": {"head": "flow", "inference_steps": 1},
    },
}
"""The paper (`sgd`), the DP3 baseline, the paper's single ablations, and `sgd-flow`: the
paper's perception and augmentation with a one-step flow-matching head (one U-Net call per
chunk instead of ten; the paper's `sgd` keeps its DDIM head)."""

SIZES: dict[str, dict[str, dict[str, Any]]] = {
    "small": {
        "model": {"encoder_dims": (64, 128, 256), "down_dims": (128, 256), "kernel_size": 3},
        # 256 points: half the point encoder's cost of 512, and enough for a tabletop scene of
        # two objects (pick-place: 100% at k = 1 over three training seeds; docs/results.md).
        "sgp": {"n_points": 256},
    },
    "paper": {
        "model": {"encoder_dims": (64, 128, 256), "down_dims": (512, 1024, 2048), "kernel_size": 5},
        "sgp": {"n_points": 1024},
    },
}
"""`small` is the CPU default (see benchmarks/policy.py); `paper` is DP3's 255M network."""

DEFAULT_PRESET = "sgd"
DEFAULT_SIZE = "small"


def make_config(preset: str = DEFAULT_PRESET, size: str = DEFAULT_SIZE, **top: Any) -> PolicyConfig:
    """A validated PolicyConfig for a method preset and a size, plus top-level overrides."""
    if preset not in METHOD_PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose from {', '.join(METHOD_PRESETS)}")
    if size not in SIZES:
        raise ConfigError(f"unknown size {size!r}; choose from {', '.join(SIZES)}")
    cfg = PolicyConfig(preset=preset)
    for overrides in (SIZES[size], METHOD_PRESETS[preset]):
        for section, values in overrides.items():
            target = getattr(cfg, section)
            for key, value in values.items():
                setattr(target, key, copy.copy(value))
    for key, value in top.items():
        if not hasattr(cfg, key):
            raise ConfigError(f"unknown config field {key!r}")
        setattr(cfg, key, value)
    return cfg.validate()
