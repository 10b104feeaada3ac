"""`sgdapp mock-ur` as a process, and the mock backed by the MuJoCo stand-in."""

from __future__ import annotations

import json
import os
import random
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from sgdapp.app.cli import main
from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController
from sgdapp.drivers.motion import MotionStreamer, StreamerConfig, WorkspaceBox
from sgdapp.drivers.ur5e import rtde_protocol as rp
from sgdapp.drivers.ur5e.robot import UR5eConfig, UR5eRobot
from sgdapp.drivers.ur5e.urscript import ProgramConfig

pytestmark = pytest.mark.timeout(90)


def _free_offset() -> int:
    for _ in range(50):
        off = random.randrange(1000, 1900)
        ok = True
        for p in (MockPorts().offset(off).__dict__.values()):
            with socket.socket() as s:
                try:
                    s.bind(("127.0.0.1", p))
                except OSError:
                    ok = False
                    break
        if ok:
            return off
    pytest.skip("no free port offset")


def test_cli_mock_serves_our_driver() -> None:
    off = _free_offset()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "sgdapp.app.cli", "mock-ur", "--backend", "kinematic",
                             "--port-offset", str(off), "--seconds", "20"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        assert f"RTDE {30004 + off}" in line, proc.stderr.read() if proc.poll() is not None else line
        cfg = UR5eConfig.for_ports(MockPorts().offset(off), power_on=True, sync_timeout=2.0,
                                   program=ProgramConfig(watchdog=0.5))
        with UR5eRobot(cfg) as robot:
            q0 = robot.state().q.copy()
            for i in range(100):
                robot.servo_joints(q0 + np.array([0.001 * i, 0, 0, 0, 0, 0]))
                robot.sync()
            time.sleep(0.05)
            assert robot.state().q[0] == pytest.approx(q0[0] + 0.099, abs=1e-3)
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def _ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6) as s:
            s.bind(("::1", 0))
    except OSError:
        return False
    return True


def test_cli_mock_on_ipv6_loopback() -> None:
    """`--host ::1` serves on IPv6 (before: an IPv4 socket was asked to bind ::1 and failed)."""
    off = _free_offset()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "sgdapp.app.cli", "mock-ur", "--backend", "kinematic",
                             "--host", "::1", "--port-offset", str(off), "--seconds", "15"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        if not _ipv6_loopback():  # then one clear line and a non-zero exit
            assert proc.wait(timeout=30) != 0
            err = proc.stderr.read().strip().splitlines()
            assert len(err) == 1 and "IPv6 is not supported" in err[0], err
            return
        line = proc.stdout.readline()
        assert f"RTDE {30004 + off}" in line, proc.stderr.read() if proc.poll() is not None else line
        with socket.create_connection(("::1", 30004 + off), timeout=5) as s:
            s.sendall(rp.pack_version_request())
            (pkt,) = rp.PacketParser().feed(s.recv(16))
            assert pkt.payload == b"\x01"
        with socket.create_connection(("::1", 29999 + off), timeout=5) as s:
            assert s.recv(100).startswith(b"Connected: Universal Robots Dashboard Server")
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_ipv6_missing_is_said_in_one_line() -> None:
    """Where the OS has no IPv6, the bind fails with a reason that is not a port clash."""
    import errno

    from sgdapp.app.commands.mock_ur import _bind_error

    msg = _bind_error("::1", 0, OSError(errno.EADDRNOTAVAIL, "Cannot assign requested address"))
    assert "IPv6 is not supported" in msg and "\n" not in msg
    assert "try --port-offset" in _bind_error("::1", 0, OSError(errno.EADDRINUSE, "Address in use"))


def test_cli_errors(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["mock-ur", "--backend", "kinematic", "--host", "localhost-ish"]) == 2
    assert "IP address" in capsys.readouterr().err
    assert main(["mock-ur", "--port-offset", "9999999"]) == 2


def test_mock_backed_by_the_stand_in_moves_the_sim_arm() -> None:
    pytest.importorskip("mujoco")
    from sgdapp.sim.env import SimConfig, SimEnv

    env = SimEnv("pick-place", SimConfig(render=False))
    env.reset(0)
    mock = MockURController(env.robot, MockConfig(ports=MockPorts.ephemeral(), powered=True),
                            ik=env.kinematics.ik).start()
    try:
        cfg = UR5eConfig.for_ports(mock.ports, sync_timeout=2.0, program=ProgramConfig(watchdog=0.5))
        with UR5eRobot(cfg) as robot:
            start = robot.state().tcp
            np.testing.assert_allclose(start, env.robot.state().tcp, atol=1e-6)
            p0 = start[:3, 3]
            box = WorkspaceBox(lo=tuple(p0 - 0.15), hi=tuple(p0 + 0.15))
            streamer = MotionStreamer(StreamerConfig(box=box), start)
            goal = p0 + np.array([0.05, -0.04, -0.06])
            streamer.set_target(goal)
            for _ in range(600):
                robot.servo_tcp(streamer.step())
                robot.sync()
            np.testing.assert_allclose(env.robot.state().tcp[:3, 3], goal, atol=0.004)
            robot.set_gripper(1.0)
            robot.gripper.wait(timeout=3.0)
            assert env.robot.state().gripper > 0.9
    finally:
        mock.close()


def test_cli_mock_fault_port_stats_and_cb3(tmp_path, start_mock_ur) -> None:
    """`mock-ur --cb3 --fault-port N --stats F`: a 125 Hz controller whose faults a soak injects from
    another process, writing what it measured when terminated."""
    from sgdapp.drivers.interfaces import ProtectiveStopError
    from sgdapp.drivers.mock_ur.fault_port import inject
    from sgdapp.drivers.ur5e.rtde_client import RTDEClient, RTDEConfig, RTDEConnectionError

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        fault_port = s.getsockname()[1]
    stats = tmp_path / "mock.json"
    ports = start_mock_ur(tmp_path, "--backend", "kinematic", "--cb3", "--unlock-delay", "0.2",
                          "--fault-port", str(fault_port), "--stats", str(stats))
    assert inject(fault_port, "no_such_fault").startswith("error: unknown fault")
    watcher = RTDEClient(RTDEConfig(port=ports.rtde))
    watcher.connect()
    watcher.start()
    try:
        with UR5eRobot(UR5eConfig.for_ports(ports, power_on=True, use_gripper=False)) as robot:
            assert robot.period == pytest.approx(1 / 125)
            q = robot.state().q
            for _ in range(10):
                robot.servo_joints(q)
                robot.sync()
            assert inject(fault_port, "protective_stop") == "ok"
            with pytest.raises(ProtectiveStopError):
                for _ in range(50):
                    robot.sync()
            robot.recover_protective_stop(timeout=5.0)
            assert inject(fault_port, f"drop_rtde keep {watcher.local_port}") == "ok"
            with pytest.raises(RTDEConnectionError):
                for _ in range(200):
                    robot.sync()
            assert watcher.wait_for_update().timestamp > 0  # the spared connection still streams
    finally:
        watcher.close()
    proc = start_mock_ur.procs[-1]
    proc.terminate()  # SIGTERM: the mock closes and writes --stats
    proc.wait(10)
    data = json.loads(stats.read_text())
    assert data["frequency"] == 125.0 and data["servo_cycles"] >= 5 and data["cycles"] > 20
