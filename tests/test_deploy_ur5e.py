"""The real-arm path end to end: `sgdapp deploy --robot ur5e` against `sgdapp mock-ur` in its own process.

The mock keeps a real controller's 100 ms watchdog here (the driver's default); nothing in
these tests loosens it. A 10 Hz step's other work (camera frame, mask tracker, episode log,
inference) outlasts that on this machine, so these tests fail unless the stream is kept
alive independently of the loop (drivers.servo_loop).
"""

from __future__ import annotations

import numpy as np
import pytest
from sgdapp.app.cli import main
from sgdapp.app.hardware import RigSpec, build_rig
from sgdapp.app.rig_env import RigEnv
from sgdapp.drivers.kinematics import JOINT_LOWER, JOINT_UPPER
from sgdapp.drivers.motion import stream_joint_move
from sgdapp.recorder.dataset import Dataset

pytestmark = pytest.mark.timeout(600)

W, H = 96, 72


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """Two stand-in expert demos of pick-place and a few training steps: enough to act, not to succeed."""
    root = tmp_path_factory.mktemp("deploy-ur5e")
    demos, ckpt = root / "demos", root / "ckpt"
    assert main(["record", "--robot", "sim", "--teleop", "expert", "--task", "pick-place", "--episodes", "2",
                 "--out", str(demos), "--seed", "0", "--until-success", "--headless",
                 "--width", str(W), "--height", str(H)]) == 0
    assert main(["train", str(demos), "--out", str(ckpt), "--steps", "30", "--batch", "16", "--points", "128",
                 "--threads", "1", "--headless"]) == 0
    return ckpt


def test_headless_deploy_of_20_episodes_never_trips_the_watchdog(tmp_path, start_mock_ur, tiny_checkpoint,
                                                                 capsys):
    ports = start_mock_ur(tmp_path, "--task", "pick-place")
    log = tmp_path / "log"
    rc = main(["deploy", "--ckpt", str(tiny_checkpoint), "--robot", "ur5e", "--host", "127.0.0.1",
               "--port-offset", str(ports.rtde - 30004), "--camera", "sim", "--mask", "click",
               "--points", f"{W // 2},{H // 2}", "--headless", "--episodes", "20", "--max-steps", "15",
               "--width", str(W), "--height", str(H), "--log", str(log)])
    out = capsys.readouterr().out
    assert rc == 0, out
    lines = [ln for ln in out.splitlines() if ln.startswith("seed ")]
    assert len(lines) == 20, out
    assert "watchdog" not in out and "halted" not in out, out
    # Every episode ran its 15 steps on the arm (none ended early on a fault) and was logged.
    assert all("after 15 steps" in ln and "(" not in ln for ln in lines), out
    entries = Dataset.open(log).entries
    assert len(entries) == 20
    assert all(not e.note for e in entries), [e.note for e in entries]


def test_go_home_from_random_start_poses(tmp_path, start_mock_ur):
    """A real arm starts wherever it was left: going home must work from any reachable pose
    (the kinematic mock starts far outside the stand-in's workspace box)."""
    ports = start_mock_ur(tmp_path, "--backend", "kinematic")
    rig = build_rig(RigSpec(robot="ur5e", camera="sim", task="pick-place", width=W, height=H, ports=ports))
    try:
        source = RigEnv(rig)
        home = np.asarray(rig.cell_config.home_q)
        rng = np.random.default_rng(7)
        lo, hi = np.asarray(JOINT_LOWER), np.asarray(JOINT_UPPER)
        for trial in range(4):
            if trial:  # somewhere else reachable: up to 1.2 rad from home on every joint
                start = np.clip(home + rng.uniform(-1.2, 1.2, 6), lo + 0.1, hi - 0.1)
                stream_joint_move(rig.robot, start)
                np.testing.assert_allclose(rig.robot.state().q, start, atol=2e-3)
            source.go_home()
            np.testing.assert_allclose(rig.robot.state().q, home, atol=2e-3)
            assert np.abs(rig.robot.state().qd).max() < 1e-2  # arrived and at rest
    finally:
        rig.close()


def test_a_refused_way_home_is_one_line_not_a_traceback(tmp_path, start_mock_ur, tiny_checkpoint, capsys,
                                                        monkeypatch):
    """Whatever the driver refuses on the way home (here: the first joint target) ends the command
    with one line naming the refusal, the arm stopped, and no traceback."""
    from sgdapp.app import rig_env
    from sgdapp.drivers.interfaces import RobotError

    def refused(robot, q_goal, **kw):
        raise RobotError("joint target 1.300 rad from the arm (limit 0.25 rad): stream intermediate targets")

    monkeypatch.setattr(rig_env, "stream_joint_move", refused)
    ports = start_mock_ur(tmp_path, "--backend", "kinematic")
    rc = main(["deploy", "--ckpt", str(tiny_checkpoint), "--robot", "ur5e", "--host", "127.0.0.1",
               "--port-offset", str(ports.rtde - 30004), "--camera", "sim", "--mask", "click",
               "--points", f"{W // 2},{H // 2}", "--headless", "--episodes", "1", "--max-steps", "5",
               "--width", str(W), "--height", str(H), "--log", str(tmp_path / "log")])
    err = capsys.readouterr().err
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.startswith("sgdapp deploy: error:")]
    assert len(lines) == 1 and "going home" in lines[0] and "1.300 rad" in lines[0], err
    assert "Traceback" not in err
