"""The stand-in's workspace box and motion-stream limits (no MuJoCo import, so the app can
use them before an OpenGL backend is chosen)."""

from __future__ import annotations

from sgdapp.drivers.motion import MotionLimits, StreamerConfig, WorkspaceBox

# The box the stand-in's TCP may be commanded into (base frame, metres): the table's reachable part.
TABLE_WORKSPACE = WorkspaceBox(lo=(0.22, -0.42, 0.012), hi=(0.75, 0.42, 0.45))
# Cartesian limits of the stand-in's motion stream: well within a UR5e's, and brisk enough that a
# 10 Hz delta of up to 2.5 cm is reached within its step.
SIM_MOTION_LIMITS = MotionLimits(velocity=0.6, acceleration=10.0, jerk=500.0)


def sim_streamer_config(period: float = 0.002, box: WorkspaceBox = TABLE_WORKSPACE,
                        max_delta: float = 0.05) -> StreamerConfig:
    """The motion stream of the stand-in: demos, evaluation and deployment all move through it."""
    return StreamerConfig(period=period, box=box, limits=SIM_MOTION_LIMITS, max_delta=max_delta)
