"""What the deploy soaks share (benchmarks/servo_soak.py, benchmarks/fault_soak.py): a free port
offset for a mock of their own, and the operator's click on the first task object."""

from __future__ import annotations

import random
from typing import Any

import numpy as np


def free_offset() -> int:
    """A port offset at which every port of a mock controller is free on loopback."""
    from sgdapp.drivers.mock_ur.controller import MockPorts, port_free

    for _ in range(50):
        off = random.randint(1000, 65535 - 63352)
        ports = MockPorts().offset(off)
        if all(port_free(p) for p in (ports.rtde, ports.dashboard, ports.primary, ports.secondary,
                                      ports.realtime, ports.gripper)):
            return off
    raise RuntimeError("no free port offset for the mock")


def object_pixel(obs: Any) -> tuple[int, int]:
    """A pixel on the first task object (the stand-in's labels stand in for the operator's eye)."""
    ys, xs = np.nonzero(obs.labels == 1)
    if len(xs) == 0:
        return obs.rgb.shape[1] // 2, obs.rgb.shape[0] // 2
    k = int(np.argmin((xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2))
    return int(xs[k]), int(ys[k])
