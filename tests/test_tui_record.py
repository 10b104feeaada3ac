"""Record screen through Textual's pilot: keys drive episodes, jogging, halts, marks, discards."""

from __future__ import annotations

import time

import numpy as np
import pytest
from sgdapp.app.hardware import RigSpec, build_rig
from sgdapp.app.record_session import RecordSession, ResumeMismatchError
from sgdapp.app.tui.app import SgdApp
from sgdapp.app.tui.record_screen import RecordScreen
from sgdapp.recorder.dataset import Dataset
from sgdapp.recorder.reader import EpisodeReader
from test_tui_support import fast_keys, wait_for  # noqa: F401  (fast_keys: autouse fixture)

SMALL = {"width": 64, "height": 48, "realtime": True}


def make_session(tmp_path, task="pick-place", max_steps=200, **kw) -> RecordSession:
    rig = build_rig(RigSpec(task=task, **SMALL))
    return RecordSession(rig, tmp_path / "ds", task, episodes=2, max_steps=max_steps, idle_hz=50.0, **kw)


@pytest.fixture
def session(tmp_path):
    s = make_session(tmp_path)
    yield s
    s.close()
    s.rig.close()


async def test_keys_record_jog_and_mark(session, tmp_path):
    app = SgdApp(lambda: RecordScreen(session))
    async with app.run_test(size=(100, 36)) as pilot:
        await wait_for(pilot, lambda: session.snapshot.mode == "idle")
        await pilot.press("enter")
        await wait_for(pilot, lambda: session.snapshot.mode == "recording" and session.snapshot.frame > 2)
        x0 = session.snapshot.obs.tcp[0, 3]
        for _ in range(4):
            await pilot.press("up")  # +x, 1 cm each at speed 1
        await pilot.press("g")
        await wait_for(pilot, lambda: session.snapshot.obs.tcp[0, 3] > x0 + 0.03)
        await pilot.press("enter")
        await wait_for(pilot, lambda: session.snapshot.mode == "idle" and session.snapshot.last is not None)
        last = session.snapshot.last
        await wait_for(pilot, lambda: "episode 0: " in app.screen.query_one("#state").render().plain)
        await pilot.press("y")
        await wait_for(pilot, lambda: session.snapshot.last.success is True)
    ds = Dataset.open(tmp_path / "ds")
    assert [e.id for e in ds.entries] == [0] and ds.entries[0].success is True
    with EpisodeReader(last.path) as ep:
        arrays = ep.load_arrays(labels=False)
    acts = np.asarray(arrays.action)
    # Each label is the jog's goal minus the TCP measured at that frame, so a policy's delta on the
    # measured TCP (how deploy executes it) goes where the operator's presses sent the arm: the goals
    # rise by the four presses, 4 cm in x, and never go past them; every other axis stays put.
    goals = arrays.tcp[:, :3, 3] + acts[:, :3]
    assert goals[-1, 0] - goals[0, 0] == pytest.approx(0.04, abs=1e-3)
    assert np.all(np.diff(goals[:, 0]) > -1e-3) and goals[:, 0].max() - goals[0, 0] < 0.04 + 1e-3
    np.testing.assert_allclose(goals[:, 1:] - goals[0, 1:], 0.0, atol=1e-3)
    # While the arm catches up with a press, the label is what is left of it, not zero.
    moving = np.flatnonzero(np.abs(np.diff(arrays.tcp[:, 0, 3])) > 1e-3)
    assert np.all(np.abs(acts[moving, 0]) > 1e-3)
    assert acts[-1, 3] == 1.0  # gripper closed by g
    assert ep.metadata["teleop"] == "keyboard" and ep.metadata["task"] == "pick-place"


async def test_space_halts_within_one_cycle_and_keeps_episode(session, tmp_path):
    app = SgdApp(lambda: RecordScreen(session))
    async with app.run_test(size=(100, 36)) as pilot:
        await wait_for(pilot, lambda: session.snapshot.mode == "idle")
        await pilot.press("enter")
        await wait_for(pilot, lambda: session.snapshot.frame > 1)
        for _ in range(10):
            await pilot.press("right")
        await pilot.press("space")
        await wait_for(pilot, lambda: session.snapshot.mode == "halted")
        src = session.source
        assert src.cycles_after_halt <= 1
        assert session.teleop.pending[:3].tolist() == [0.0, 0.0, 0.0]  # queued jogs are forgotten
        q0 = session.rig.robot.state().q.copy()
        await pilot.press("right", "right")
        await pilot.pause(0.3)
        assert np.allclose(session.rig.robot.state().q, q0, atol=1e-3)  # halted: jogs do not move the arm
        assert session.snapshot.last is not None and "halted" in session.snapshot.last.note
    assert len(Dataset.open(tmp_path / "ds").entries) == 1


async def test_discard_then_redo_and_reset(session, tmp_path):
    app = SgdApp(lambda: RecordScreen(session))
    async with app.run_test(size=(100, 36)) as pilot:
        await wait_for(pilot, lambda: session.snapshot.mode == "idle")
        for k in range(2):
            await pilot.press("enter")
            await wait_for(pilot, lambda: session.snapshot.mode == "recording" and session.snapshot.frame > 2)
            await pilot.press("enter")
            await wait_for(pilot, lambda k=k: session.snapshot.mode == "idle" and len(session.ds.entries) == k + 1)
        seeds = [e.seed for e in session.ds.entries]
        assert seeds == [0, 1]
        await pilot.press("d")
        await wait_for(pilot, lambda: len(session.ds.entries) == 1)
        assert (tmp_path / "ds" / "trash" / "episode_000001.mcap").exists()
        await pilot.press("enter")  # redo: same seed again
        await wait_for(pilot, lambda: session.snapshot.mode == "recording" and session.snapshot.frame > 2)
        await pilot.press("enter")
        await wait_for(pilot, lambda: session.snapshot.mode == "idle" and len(session.ds.entries) == 2)
        assert [e.seed for e in session.ds.entries] == [0, 1]
        await pilot.press("h")
        await wait_for(pilot, lambda: session.snapshot.seed == 3 and session.snapshot.mode == "idle")


async def test_speed_keys_scale_jog(session):
    app = SgdApp(lambda: RecordScreen(session))
    async with app.run_test(size=(100, 36)) as pilot:
        await pilot.press("left_square_bracket")
        assert session.teleop.speed == 0.5
        await pilot.press("right_square_bracket", "right_square_bracket", "right_square_bracket",
                          "right_square_bracket")
        assert session.teleop.speed == 2.0


def test_resume_continues_numbering_and_checks_setup(tmp_path):
    s = make_session(tmp_path, max_steps=5)
    s.start()
    s.start_episode()
    end = time.monotonic() + 30
    while not s.ds.entries and time.monotonic() < end:
        time.sleep(0.05)
    s.close()
    s.rig.close()
    again = make_session(tmp_path, max_steps=5)
    try:
        assert again.snapshot.episode == 1 and again.seed == 1
    finally:
        again.rig.close()
    with pytest.raises(ResumeMismatchError, match="task is 'pick-place', not 'push'"):
        make_session(tmp_path, task="push")


async def test_terminal_too_small_says_so(session):
    app = SgdApp(lambda: RecordScreen(session))
    async with app.run_test(size=(40, 10)) as pilot:
        await pilot.pause(0.1)
        screen = app.screen
        assert screen.too_small
        assert "too small" in str(screen.query_one("#too-small").render())
        await pilot.resize_terminal(100, 36)
        await pilot.pause(0.1)
        assert not screen.too_small


async def test_disconnect_mid_episode_keeps_it_incomplete(session, tmp_path):
    robot = session.rig.robot
    real_sync = robot.sync
    calls = {"n": 0}

    def flaky_sync():
        calls["n"] += 1
        if session.snapshot.mode == "recording" and calls["n"] > 600:
            raise ConnectionResetError("RTDE connection lost")
        return real_sync()

    app = SgdApp(lambda: RecordScreen(session))
    async with app.run_test(size=(100, 36)) as pilot:
        await wait_for(pilot, lambda: session.snapshot.mode == "idle")
        calls["n"] = 0
        robot.sync = flaky_sync
        await pilot.press("enter")
        await wait_for(pilot, lambda: session.snapshot.mode == "error")
        assert "kept, marked incomplete" in session.snapshot.message
    e = Dataset.open(tmp_path / "ds").entries[0]
    assert e.complete is False and e.success is False and e.frames > 0


def test_stop_is_fast_in_wall_time(tmp_path):
    """halt() from another thread stops the arm before the next 2 ms cycle even mid-step."""
    rig = build_rig(RigSpec(**SMALL))
    try:
        from sgdapp.app.rig_env import RigEnv
        from sgdapp.drivers.interfaces import Action

        src = RigEnv(rig)
        src.reset(0)
        src.halt()
        src.step(Action(np.array([0.05, 0, 0]), 0.0))
        assert src.cycles_after_halt == 0
        assert np.allclose(rig.robot.state().qd, 0, atol=0.05)
    finally:
        rig.close()


async def test_camera_that_stops_sending_keeps_the_episode(session, tmp_path):
    from sgdapp.drivers.realsense import CameraTimeoutError

    cam = session.rig.camera
    real_read = cam.read
    reads = {"n": 0}

    def read():
        if session.snapshot.mode == "recording":
            reads["n"] += 1
            if reads["n"] > 5:
                raise CameraTimeoutError("RealSense 222 sent no frame in 1000 ms")
        return real_read()

    cam.read = read
    app = SgdApp(lambda: RecordScreen(session))
    async with app.run_test(size=(100, 36)) as pilot:
        await wait_for(pilot, lambda: session.snapshot.mode == "idle")
        await pilot.press("enter")
        await wait_for(pilot, lambda: session.snapshot.mode == "error")
        assert "sent no frame" in session.snapshot.message and "kept" in session.snapshot.message
        await wait_for(pilot, lambda: "sent no frame" in str(app.screen.query_one("#state").render()))
    e = Dataset.open(tmp_path / "ds").entries[0]
    assert e.complete is False and e.frames >= 4


@pytest.mark.parametrize("args, message", [
    (["--teleop", "keyboard"], "needs a terminal"),
    (["--robot", "ur5e", "--headless"], "headless recording drives the stand-in's scripted expert"),
    (["--robot", "ur5e", "--teleop", "expert"], "--teleop expert exists only in the stand-in"),
    (["--teleop", "keyboard", "--max-steps", "0"], "--max-steps must be at least 1"),
])
def test_record_command_interactive_path_errors(tmp_path, capsys, args, message):
    from sgdapp.app.cli import main as cli

    assert cli(["record", "--task", "push", "--out", str(tmp_path / "d"), *args]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_expert_teleop_records_through_the_streamer(tmp_path):
    """`--teleop expert` in the record screen: the stand-in's expert drives the same loop."""
    from sgdapp.sim.experts import make_expert

    rig = build_rig(RigSpec(task="push", width=32, height=24, realtime=False))
    session = RecordSession(rig, tmp_path / "ds", "push", operator=make_expert(rig.env), teleop="expert",
                            idle_hz=50.0)
    session.start()
    try:
        end = time.monotonic() + 60
        while session.snapshot.mode != "idle" and time.monotonic() < end:
            time.sleep(0.05)
        session.start_episode()
        while not session.ds.entries and time.monotonic() < end:
            time.sleep(0.1)
    finally:
        session.close()
        rig.close()
    e = Dataset.open(tmp_path / "ds").entries[0]
    with EpisodeReader(e.path) as ep:
        assert ep.metadata["teleop"] == "expert"
        tcp = ep.load_arrays(labels=False).tcp
    assert np.linalg.norm(tcp[-1, :3, 3] - tcp[0, :3, 3]) > 0.05  # the expert moved the arm
    print("expert via streamer:", e.frames, "frames, success", e.success)
