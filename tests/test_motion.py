"""The Ruckig streamer: limits and the workspace box hold for any target sequence."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sgdapp.drivers.interfaces import Action, RobotError
from sgdapp.drivers.mock_ur.backend import KinematicArm
from sgdapp.drivers.motion import (
    MotionLimits,
    MotionStreamer,
    StreamerConfig,
    WorkspaceBox,
    actions_to_targets,
    stream_chunk,
    tool_yaw,
)
from sgdapp.drivers.transforms import yaw_rotation

pytestmark = pytest.mark.timeout(120)

BOX = WorkspaceBox(lo=(0.2, -0.3, 0.05), hi=(0.6, 0.3, 0.5))
LIMITS = MotionLimits(velocity=0.3, acceleration=1.5, jerk=20.0, yaw_velocity=1.0, yaw_acceleration=4.0,
                      yaw_jerk=40.0)
CFG = StreamerConfig(period=0.002, box=BOX, limits=LIMITS)


def _start() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # tool pointing down
    T[:3, 3] = [0.4, 0.0, 0.3]
    return T


def _check_stream(positions: np.ndarray, dt: float) -> None:
    """Finite differences of the emitted stream against the limits (small numeric slack)."""
    v = np.diff(positions, axis=0) / dt
    a = np.diff(v, axis=0) / dt
    j = np.diff(a, axis=0) / dt
    vmax = np.array([LIMITS.velocity] * 3 + [LIMITS.yaw_velocity])
    amax = np.array([LIMITS.acceleration] * 3 + [LIMITS.yaw_acceleration])
    jmax = np.array([LIMITS.jerk] * 3 + [LIMITS.yaw_jerk])
    assert np.all(np.abs(v) <= vmax * 1.001 + 1e-9)
    assert np.all(np.abs(a) <= amax * 1.01 + 1e-6)
    # Ruckig's jerk is piecewise constant; the sampled third difference straddles switch points.
    assert np.all(np.abs(j) <= jmax * 1.05 + 1e-3)
    lo, hi = np.asarray(BOX.lo), np.asarray(BOX.hi)
    assert np.all(positions[:, :3] >= lo - 1e-9) and np.all(positions[:, :3] <= hi + 1e-9)


targets = st.lists(st.tuples(st.floats(-1.0, 1.5), st.floats(-1.0, 1.0), st.floats(-0.5, 1.0),
                             st.floats(-4.0, 4.0), st.integers(1, 60)), min_size=1, max_size=12)


@given(targets)
@settings(max_examples=40, deadline=None)
def test_stream_respects_limits_and_box(seq: list[tuple[float, float, float, float, int]]) -> None:
    s = MotionStreamer(CFG, _start())
    out = [s.position]
    for x, y, z, yaw, cycles in seq:  # targets anywhere, also outside the box, changing any time
        s.set_target(np.array([x, y, z]), yaw)
        for _ in range(cycles):
            T = s.step()
            out.append(s.position)
            np.testing.assert_allclose(T[:3, 3], s.position[:3])
    for _ in range(1500):  # let it settle
        s.step()
        out.append(s.position)
    _check_stream(np.array(out), CFG.period)


def test_reaches_clamped_target_and_keeps_orientation() -> None:
    s = MotionStreamer(CFG, _start())
    used = s.set_target(np.array([2.0, 0.1, -1.0]), yaw=0.5)
    np.testing.assert_allclose(used[:3], [0.6, 0.1, 0.05])
    for _ in range(3000):
        T = s.step()
    assert s.finished
    np.testing.assert_allclose(T[:3, 3], [0.6, 0.1, 0.05], atol=1e-9)
    np.testing.assert_allclose(T[:3, :3], yaw_rotation(0.5) @ _start()[:3, :3], atol=1e-9)
    assert tool_yaw(T) == pytest.approx(0.5)


def test_actions_to_targets_accumulate_clip_and_clamp() -> None:
    acts = [Action(np.array([0.01, 0, 0]), 0.0), Action(np.array([0.5, 0, 0]), 1.0),
            Action(np.array([0.0, 0, -1.0]), 1.0, delta_yaw=0.1)]
    t = actions_to_targets(np.array([0.4, 0.0, 0.3]), acts, CFG)
    np.testing.assert_allclose(t[0], [0.41, 0.0, 0.3, 0.0])
    np.testing.assert_allclose(t[1], [0.46, 0.0, 0.3, 0.0])  # clipped to max_delta = 5 cm
    np.testing.assert_allclose(t[2], [0.46, 0.0, 0.25, 0.1])
    with pytest.raises(RobotError):
        actions_to_targets(np.zeros(3), [Action(np.array([np.nan, 0, 0]), 0.0)], CFG)
    with pytest.raises(RobotError):
        MotionStreamer(CFG, _start()).set_target(np.array([np.inf, 0, 0]))


def test_stream_chunk_moves_a_robot() -> None:
    arm = KinematicArm()
    start = arm.state().tcp
    box = WorkspaceBox(lo=tuple(start[:3, 3] - 0.2), hi=tuple(start[:3, 3] + 0.2))
    s = MotionStreamer(StreamerConfig(box=box), start)
    acts = [Action(np.array([0.01, 0.0, -0.005]), 1.0) for _ in range(4)]
    stream_chunk(arm, s, acts, step_duration=0.1, relative_to="target")
    for _ in range(300):
        arm.servo_tcp(s.step())
        arm.sync()
    np.testing.assert_allclose(arm.state().tcp[:3, 3], start[:3, 3] + [0.04, 0.0, -0.02], atol=1e-5)
    assert arm.state().gripper > 0.5


def test_box_and_limits_validated() -> None:
    with pytest.raises(ValueError):
        WorkspaceBox(lo=(0, 0, 1), hi=(1, 1, 0))
    with pytest.raises(ValueError):
        MotionLimits(velocity=float("nan"))


@pytest.mark.parametrize("d", [0.02, 0.4 + 0.02 - 0.4, 2 * 10 * 0.1**3])
def test_ruckig_boundary_profiles_do_not_fail(d: float) -> None:
    # Ruckig 0.19 raises on these exact displacements from rest (a = 1, j = 10); we step off them.
    cfg = StreamerConfig(limits=MotionLimits(velocity=0.25, acceleration=1.0, jerk=10.0))
    for axis in range(3):
        s = MotionStreamer(cfg, _start())
        goal = _start()[:3, 3].copy()
        goal[axis] += d
        s.set_target(goal)
        for _ in range(2000):
            s.step()
        assert s.finished
        np.testing.assert_allclose(s.position[:3], goal, atol=2e-6)


def test_measured_deltas_wait_for_a_lagging_arm() -> None:
    """Deltas apply to the measured TCP: an arm that cannot follow never sees its target run away."""
    arm = KinematicArm()
    start = arm.state().tcp
    box = WorkspaceBox(lo=tuple(start[:3, 3] - 0.3), hi=tuple(start[:3, 3] + 0.3))
    s = MotionStreamer(StreamerConfig(box=box), start)

    class StuckArm:
        """Takes commands, never moves (an arm blocked by the table)."""

        period = arm.period

        def state(self):
            return arm.state()

        def servo_tcp(self, _tcp):
            pass

        def set_gripper(self, *_a, **_k):
            pass

        def sync(self):
            return arm.state()

    acts = [Action(np.array([0.0, 0.0, -0.02]), 0.0) for _ in range(10)]
    stream_chunk(StuckArm(), s, acts, step_duration=0.1)
    # ten steps of "2 cm down" against a stuck arm leave the target one step below it, not 20 cm
    assert abs(s.target[2] - (start[2, 3] - 0.02)) < 1e-9
    with pytest.raises(ValueError):
        stream_chunk(StuckArm(), s, acts, relative_to="sideways")


def test_a_prepared_step_is_the_step_it_would_have_been() -> None:
    """`prepare` moves a new target's planning between cycles; the stream must not change."""
    from sgdapp.drivers.motion import MotionStreamer, StreamerConfig

    start = np.eye(4)
    start[:3, :3] = np.diag([1.0, -1.0, -1.0])
    start[:3, 3] = [0.3, 0.1, 0.4]
    a, b = MotionStreamer(StreamerConfig(), start), MotionStreamer(StreamerConfig(), start)
    rng = np.random.default_rng(3)
    for k in range(400):
        if k % 50 == 0 or k == 7:  # new targets, one of them tiny (done in one cycle)
            goal = start[:3, 3] + (rng.uniform(-0.05, 0.05, 3) if k != 7 else 1e-7)
            a.set_target(goal, 0.1 * k / 50)
            b.set_target(goal, 0.1 * k / 50)
            b.prepare()
            b.prepare()  # twice is once
        np.testing.assert_array_equal(a.step(), b.step())
    assert a.finished == b.finished
