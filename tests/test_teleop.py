"""Teleop sources: keyboard increments, SpaceMouse deflections (fake event source), speed, gripper."""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
import pytest
from sgdapp.app.teleop import SPEEDS, SpaceMouseTeleop, TeleopConfig, TeleopOperator

State = namedtuple("State", "x y z roll pitch yaw buttons")


class FakeMouse:
    """Replays a script of SpaceMouse states, then reports 'no new event' (None)."""

    def __init__(self, states):
        self.states = list(states)
        self.closed = False

    def read(self):
        return self.states.pop(0) if self.states else None

    def close(self):
        self.closed = True


def still(buttons=(0, 0)):
    return State(0, 0, 0, 0, 0, 0, list(buttons))


def test_key_presses_queue_increments_and_drain_at_most_max_delta():
    op = TeleopOperator(TeleopConfig(jog_step=0.02, max_delta=0.05))
    for _ in range(4):
        assert op.jog_key("up")
    assert not op.jog_key("x")  # not a jog key
    first, second = op.act(), op.act()
    assert first.delta_xyz[0] == pytest.approx(0.05) and second.delta_xyz[0] == pytest.approx(0.03)
    assert op.act().delta_xyz.tolist() == [0, 0, 0]
    assert first.source == "teleop"


def test_every_axis_and_yaw_has_its_key():
    op = TeleopOperator()
    for key in ("down", "left", "s", "q"):
        op.jog_key(key)
    a = op.act()
    assert a.delta_xyz.tolist() == pytest.approx([-0.01, 0.01, -0.01])
    assert a.delta_yaw == pytest.approx(math.radians(5))


def test_speed_scaling_bounds_and_effect():
    op = TeleopOperator()
    for _ in range(10):
        op.slower()
    assert op.speed == SPEEDS[0]
    op.jog_key("w")
    assert op.act().delta_xyz[2] == pytest.approx(0.01 * SPEEDS[0])
    for _ in range(10):
        op.faster()
    assert op.speed == SPEEDS[-1]


def test_gripper_toggle_and_clear():
    op = TeleopOperator()
    assert op.toggle_gripper() == 1.0 and op.act().gripper == 1.0
    assert op.toggle_gripper() == 0.0
    op.jog_key("up")
    op.clear()
    assert op.act().delta_xyz.tolist() == [0, 0, 0]


def test_spacemouse_deflection_becomes_velocity_and_button_toggles_on_press_only():
    cfg = TeleopConfig(spacemouse_speed=0.1, deadband=0.1)
    mouse = FakeMouse([State(1.0, -0.5, 0.05, 0, 0, 0.5, [1, 0]),  # x full, y half, z in the deadband
                       State(0, 0, 0, 0, 0, 0, [1, 0]),  # button still held: no second toggle
                       still(), State(0, 0, 0, 0, 0, 0, [1, 0])])
    op = TeleopOperator(cfg)
    op.sources.append(SpaceMouseTeleop(mouse, cfg, dt=0.1))
    a = op.act()
    assert a.delta_xyz.tolist() == pytest.approx([0.01, -0.005, 0.0])
    assert a.delta_yaw == pytest.approx(0.5 * cfg.spacemouse_yaw_speed * 0.1)
    assert a.gripper == 1.0
    assert op.act().gripper == 1.0  # held
    assert op.act().gripper == 1.0  # released
    assert op.act().gripper == 0.0  # pressed again: toggled back
    assert op.act().delta_xyz.tolist() == [0, 0, 0]  # no event: no motion


def test_spacemouse_ignores_non_finite_and_clips_overrange():
    cfg = TeleopConfig(spacemouse_speed=0.1)
    mouse = FakeMouse([State(float("nan"), 0, 0, 0, 0, 0, []), State(5.0, 0, 0, 0, 0, 0, [])])
    op = TeleopOperator(cfg)
    op.sources.append(SpaceMouseTeleop(mouse, cfg, dt=0.1))
    assert op.act().delta_xyz.tolist() == [0, 0, 0]
    assert op.act().delta_xyz[0] == pytest.approx(0.01)  # clipped to full deflection


def test_spacemouse_drives_the_arm_through_the_record_loop(tmp_path):
    """The fake SpaceMouse moves the stand-in's TCP through the motion streamer."""
    from sgdapp.app.hardware import RigSpec, build_rig
    from sgdapp.app.rig_env import RigEnv

    rig = build_rig(RigSpec(width=32, height=24, realtime=False))
    try:
        cfg = TeleopConfig(spacemouse_speed=0.1)
        op = TeleopOperator(cfg)
        op.sources.append(SpaceMouseTeleop(FakeMouse([State(0, 1.0, 0, 0, 0, 0, [])] * 10), cfg, dt=0.1))
        src = RigEnv(rig)
        obs = src.reset(0)
        y0 = obs.tcp[1, 3]
        for _ in range(14):
            obs = src.step(op.act(obs))
        assert obs.tcp[1, 3] - y0 == pytest.approx(0.1, abs=0.01)  # 10 steps x 1 cm
        assert np.allclose(obs.tcp[[0, 2], 3], [0.45, 0.25], atol=0.01)
    finally:
        rig.close()
