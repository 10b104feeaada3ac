"""Deploy screen through the pilot: mask the first frame, run the loop, stop, log; bad checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
from sgdapp.app.cli import main as cli
from sgdapp.app.deploy_session import DeployOptions, DeploySession
from sgdapp.app.hardware import RigSpec, build_rig
from sgdapp.app.tui.app import SgdApp
from sgdapp.app.tui.deploy_screen import DeployScreen
from sgdapp.app.tui.mask_screen import ClickableImage
from sgdapp.drivers.interfaces import Action
from sgdapp.recorder.dataset import Dataset
from sgdapp.recorder.reader import EpisodeReader
from test_tui_support import fast_keys, wait_for  # noqa: F401

SIZE = (100, 36)


class PushX:
    """A stand-in policy: always 1 cm towards +x, gripper open; counts its calls."""

    n_obs_steps = 2

    def __init__(self) -> None:
        self.calls = 0
        self.seen_labels: list[np.ndarray] = []

    def reset(self) -> None:
        pass

    def act(self, history):
        self.calls += 1
        self.seen_labels.append(history[-1].labels)
        return [Action(np.array([0.01, 0.0, 0.0]), 0.0, source="policy")] * 4


def make(tmp_path, mask="oracle", max_steps=300, dry_run=False, realtime=True):
    rig = build_rig(RigSpec(task="pick-place", width=96, height=72, realtime=realtime))
    policy = PushX()
    opts = DeployOptions(task="pick-place", checkpoint="fake", mask=mask, max_steps=max_steps, dry_run=dry_run,
                         seed=5, log_dir=tmp_path / "log")
    return DeploySession(rig, policy, opts), policy


async def test_oracle_run_then_stop_key_halts_and_logs(tmp_path):
    session, _ = make(tmp_path)
    app = SgdApp(lambda: DeployScreen(session))
    try:
        async with app.run_test(size=SIZE) as pilot:
            screen = app.screen
            await wait_for(pilot, lambda: session.snapshot.mode == "mask" and screen.labels is not None)
            x0 = session.snapshot.obs.tcp[0, 3]
            await pilot.press("enter")
            await wait_for(pilot, lambda: session.snapshot.mode == "running" and session.snapshot.step > 5)
            await pilot.press("space")
            await wait_for(pilot, lambda: session.snapshot.mode == "done")
            snap = session.snapshot
            assert "stopped" in snap.message and snap.result.steps < 300
            assert session.robot.cycles_after_halt <= 1
            assert session.rig.robot.state().tcp[0, 3] > x0 + 0.02  # the policy did move the arm
            held = session.rig.robot.state().tcp[:3, 3]
            for _ in range(100):  # 0.2 s more of physics: a stopped arm stays where it stopped
                session.rig.robot.sync()
            assert np.linalg.norm(session.rig.robot.state().tcp[:3, 3] - held) < 0.005
            await wait_for(pilot, lambda: "stopped" in str(screen.query_one("#state").render()))
            await pilot.press("n")
            await wait_for(pilot, lambda: session.snapshot.mode == "mask" and session.snapshot.seed == 6)
            await pilot.press("escape")
    finally:
        session.close()
        session.rig.close()
    entries = Dataset.open(tmp_path / "log").entries
    # every step is logged with its action, the one the stop cut short included
    assert len(entries) == 1 and entries[0].frames in (snap.result.steps, snap.result.steps + 1)
    with EpisodeReader(entries[0].path) as ep:
        assert ep.metadata["teleop"] == "policy" and ep.metadata["extra"]["checkpoint"] == "fake"
        assert "stopped by the operator" in entries[0].note


async def test_click_mask_then_closed_loop_with_tracked_labels(tmp_path):
    session, policy = make(tmp_path, mask="click", max_steps=6, realtime=False)
    app = SgdApp(lambda: DeployScreen(session))
    try:
        async with app.run_test(size=SIZE) as pilot:
            screen = app.screen
            await wait_for(pilot, lambda: session.snapshot.mode == "mask" and screen._mask_for is not None)
            await pilot.press("enter")
            assert "empty" in screen.note and session.snapshot.mode == "mask"  # no clicks, no run
            truth = session.snapshot.obs.labels
            ys, xs = np.nonzero(truth == 1)
            k = np.argmin((xs - xs.mean()) ** 2 + (ys - ys.mean()) ** 2)
            await pilot.pause(0.1)  # let the layout settle: a click placed with a stale image fit misses the cube
            view = screen.query_one("#colour", ClickableImage)
            await pilot.click("#colour", offset=view.fit.to_cell(xs[k], ys[k]))
            assert screen.labels is not None and (screen.labels == 1).sum() > 0
            assert ((screen.labels == 1) & (truth == 1)).sum() / (screen.labels == 1).sum() > 0.5
            await pilot.press("enter")
            await wait_for(pilot, lambda: session.snapshot.mode == "done")
            assert session.snapshot.result.steps == 6 and policy.calls == 2  # 6 steps, chunks of 4
            assert all(set(np.unique(lab)) <= {0, 1} and (lab == 1).any() for lab in policy.seen_labels)
    finally:
        session.close()
        session.rig.close()
    with EpisodeReader(Dataset.open(tmp_path / "log").entries[0].path) as ep:
        lab = ep.load_arrays(labels=True).labels
    assert lab.shape[0] == 6 and (lab[0] == 1).any() and lab.max() == 1


async def test_dry_run_moves_nothing(tmp_path):
    session, policy = make(tmp_path, max_steps=8, dry_run=True, realtime=False)
    app = SgdApp(lambda: DeployScreen(session))
    try:
        async with app.run_test(size=SIZE) as pilot:
            await wait_for(pilot, lambda: session.snapshot.mode == "mask" and app.screen.labels is not None)
            q0 = session.rig.robot.state().q.copy()
            await pilot.press("enter")
            await wait_for(pilot, lambda: session.snapshot.mode == "done")
            assert policy.calls == 2 and np.allclose(session.rig.robot.state().q, q0)
            assert "DRY RUN" in str(app.screen.query_one("#state").render())
    finally:
        session.close()
        session.rig.close()


@pytest.mark.parametrize("content, message", [
    (None, "does not exist"),
    ({"config.json": "{}"}, "cannot load checkpoint"),
])
def test_bad_checkpoint_is_a_clear_error(tmp_path, capsys, content, message):
    ckpt = tmp_path / "ck"
    if content is not None:
        ckpt.mkdir()
        for name, text in content.items():
            (ckpt / name).write_text(text)
    rc = cli(["deploy", "--ckpt", str(ckpt), "--headless", "--mask", "oracle", "--log", str(tmp_path / "log")])
    err = capsys.readouterr().err
    assert rc == 2 and message in err
    assert not (tmp_path / "log").exists()


def test_headless_click_needs_points(tmp_path, capsys):
    (tmp_path / "ck").mkdir()
    assert cli(["deploy", "--ckpt", str(tmp_path / "ck"), "--headless"]) == 2
    assert "needs --points" in capsys.readouterr().err


async def test_protective_stop_shows_recovery_steps_and_r_recovers(tmp_path):
    """Real-arm path: UR5e driver against an in-process mock controller backed by the stand-in."""
    pytest.importorskip("sgdapp.drivers.ur5e.robot")
    from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController
    from sgdapp.sim.env import SimConfig, SimEnv

    env = SimEnv("pick-place", SimConfig(render=False))
    env.reset(0)
    mock = MockURController(env.robot, MockConfig(ports=MockPorts.ephemeral(), powered=True,
                                                  protective_unlock_delay=0.2), ik=env.kinematics.ik).start()
    rig = build_rig(RigSpec(robot="ur5e", camera="sim", ports=mock.ports, width=64, height=48, watchdog=1.0,
                            sync_timeout=3.0))
    opts = DeployOptions(task="pick-place", checkpoint="fake", mask="click", max_steps=400, seed=0,
                         log_dir=tmp_path / "log")
    session = DeploySession(rig, PushX(), opts)
    app = SgdApp(lambda: DeployScreen(session))
    try:
        async with app.run_test(size=SIZE) as pilot:
            screen = app.screen
            # Wait for the screen, not only the session: the screen clears its labels when it first
            # shows a new scene, which would wipe a mask set before that refresh.
            await wait_for(pilot, lambda: session.snapshot.mode == "mask" and screen._mask_for is session.snapshot.obs,
                           what="first frame shown")
            assert "robot" in session.snapshot.robot_status and "safety" in session.snapshot.robot_status
            screen.labels = np.ones((48, 64), np.int32)  # a mask as if clicked; the clicks are tested above
            await pilot.press("enter")
            await wait_for(pilot, lambda: session.snapshot.mode == "running" and session.snapshot.step > 3,
                           what="running", state=lambda: (session.snapshot.mode, session.snapshot.step,
                                                          session.snapshot.message))
            mock.trigger_protective_stop()
            await wait_for(pilot, lambda: session.snapshot.mode == "error", what="protective stop seen",
                           state=lambda: session.snapshot.message)
            snap = session.snapshot
            assert "ProtectiveStop" in snap.message and len(snap.recovery) == 4
            await wait_for(pilot, lambda: "To recover" in str(screen.query_one("#state").render()))
            await pilot.pause(0.3)  # the controller refuses an unlock in the first moments (5 s on a real arm)
            await pilot.press("r")
            await wait_for(pilot, lambda: session.snapshot.mode == "done", timeout=30, what="recovered",
                           state=lambda: session.snapshot.message)
            assert "NORMAL" in session.snapshot.robot_status
            await pilot.press("n")
            await wait_for(pilot, lambda: session.snapshot.mode == "mask", what="next scene after recovery")
    finally:
        session.close()
        rig.close()
        mock.close()
    e = Dataset.open(tmp_path / "log").entries
    assert len(e) == 1 and "ProtectiveStop" in e[0].note and e[0].success is False


def test_a_log_that_fails_to_start_leaves_the_next_episode_loggable(tmp_path, monkeypatch):
    """The log dataset's lock is released however an episode's start fails (it used to stay held,
    so every later episode failed as locked by this very process)."""
    session, _ = make(tmp_path, max_steps=3, realtime=False)
    real = session.log.begin_episode
    calls = []

    def fails_once(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            raise OSError("disk full")
        return real(*args, **kwargs)

    monkeypatch.setattr(session.log, "begin_episode", fails_once)
    try:
        session._handle("prepare", None)
        with pytest.raises(OSError, match="disk full"):
            session._handle("run", None)
        session._handle("prepare", None)
        session._handle("run", None)
        assert session.snapshot.result.steps == 3 and session.snapshot.mode == "done"
    finally:
        session.rig.close()
    entries = Dataset.open(tmp_path / "log").entries
    assert len(calls) == 2 and len(entries) == 1 and entries[0].frames == 3
