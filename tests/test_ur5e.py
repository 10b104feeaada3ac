"""Our driver end to end against our mock over loopback: motion, watchdog, faults, bad input."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from sgdapp.drivers.interfaces import Robot, RobotError, UnreachableTargetError
from sgdapp.drivers.mock_ur.backend import KinematicArm, KinematicArmConfig
from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController
from sgdapp.drivers.motion import MotionStreamer, StreamerConfig
from sgdapp.drivers.ur5e.robot import ControlProgramError, ProtectiveStopError, UR5eConfig, UR5eRobot
from sgdapp.drivers.ur5e.rtde_client import RTDEConnectionError, RTDEError
from sgdapp.drivers.ur5e.urscript import ProgramConfig, ProgramState

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def mock() -> MockURController:
    m = MockURController(KinematicArm(KinematicArmConfig(object_at=0.6)),
                         MockConfig(ports=MockPorts.ephemeral(), protective_unlock_delay=0.2)).start()
    yield m
    m.close()


def _robot(m: MockURController, **kw: object) -> UR5eRobot:
    # Tests that are not about the watchdog use a longer one (and a patient sync), so a CI
    # machine that starves this process for 100 ms does not halt the arm mid-test.
    kw.setdefault("program", ProgramConfig(watchdog=0.5))
    kw.setdefault("sync_timeout", 2.0)
    return UR5eRobot(UR5eConfig.for_ports(m.ports, power_on=True, **kw))


def _input_seq(m: MockURController) -> int:
    return int(m._inputs["input_int_register_24"])


def test_connect_read_state_and_move_joints(mock: MockURController) -> None:
    with _robot(mock) as robot:
        assert isinstance(robot, Robot)
        assert robot.period == pytest.approx(0.002)
        st = robot.state()
        np.testing.assert_allclose(st.q, mock.robot_state().q, atol=1e-9)
        np.testing.assert_allclose(st.tcp, mock.robot_state().tcp, atol=1e-9)
        assert robot.program_state() == ProgramState.READY
        q0 = st.q.copy()
        goal = q0 + np.array([0.3, -0.2, 0.25, 0.1, -0.1, 0.4])
        n = 400
        for i in range(1, n + 1):
            s = 0.5 - 0.5 * np.cos(np.pi * i / n)  # smooth ramp: no jump larger than a cycle's worth
            robot.servo_joints(q0 + s * (goal - q0))
            robot.sync()
        for _ in range(20):
            robot.servo_joints(goal)
            robot.sync()
        np.testing.assert_allclose(mock.robot_state().q, goal, atol=1e-6)
        np.testing.assert_allclose(robot.state().q, goal, atol=1e-4)
    assert not mock.program_running  # close() ends the program


def test_cartesian_trajectory_followed(mock: MockURController) -> None:
    with _robot(mock) as robot:
        start = robot.state().tcp
        streamer = MotionStreamer(StreamerConfig(), start)
        c = start[:3, 3]
        errors = []
        for k in range(1, 31):  # a 10 Hz circle of targets, streamed at 500 Hz
            ang = 2 * np.pi * k / 30
            goal = c + 0.05 * np.array([np.cos(ang) - 1, np.sin(ang), 0.0])
            streamer.set_target(goal)
            for _ in range(50):
                cmd = streamer.step()
                robot.servo_tcp(cmd)
                robot.sync()
                errors.append(np.linalg.norm(mock.robot_state().tcp[:3, 3] - cmd[:3, 3]))
        # the simulated arm tracks the streamed targets to within a few millimetres
        assert np.percentile(errors, 95) < 0.003
        np.testing.assert_allclose(mock.robot_state().tcp[:3, :3], start[:3, :3], atol=1e-4)


WATCHDOG_CLIENT = r"""
import sys, numpy as np
from sgdapp.drivers.ur5e.robot import ControlProgramError, UR5eConfig, UR5eRobot
from sgdapp.drivers.mock_ur.controller import MockPorts
ports = MockPorts(*map(int, sys.argv[1:7]))
robot = UR5eRobot(UR5eConfig.for_ports(ports, power_on=True, use_gripper=False))
q0 = robot.state().q.copy()
i = 0
while True:
    q = q0.copy(); q[0] += 0.15 * np.sin(i * 0.002 * 2.0); q[1] += 0.1 * np.sin(i * 0.002 * 1.5)
    try:
        robot.servo_joints(q); robot.sync()
    except ControlProgramError:  # this process was starved past the watchdog: carry on
        pass
    i += 1
    if i == 100:
        print("streaming", flush=True)
"""


def test_watchdog_stops_arm_when_client_is_killed(mock: MockURController) -> None:
    ports = mock.ports
    proc = subprocess.Popen([sys.executable, "-c", WATCHDOG_CLIENT, *map(str, (
        ports.rtde, ports.dashboard, ports.primary, ports.secondary, ports.realtime, ports.gripper))],
        stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "streaming"
        deadline = time.monotonic() + 5.0
        while not (np.max(np.abs(mock.robot_state().qd)) > 0.05
                   and mock.program.state == ProgramState.SERVOING):  # moving under the client
            assert time.monotonic() < deadline, "client never streamed"
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        proc.wait(timeout=5)
        samples = []
        while time.monotonic() - t_kill < 0.45:
            samples.append((time.monotonic() - t_kill, mock.robot_state().q.copy(),
                            mock.robot_state().qd.copy()))
            time.sleep(0.002)
        late = [(t, q, qd) for t, q, qd in samples if t >= 0.15]
        assert late
        q_still = late[0][1]
        for _t, q, qd in late:
            assert np.max(np.abs(qd)) < 1e-6  # at rest within 150 ms
            np.testing.assert_allclose(q, q_still, atol=1e-9)  # and it moves no further
        assert mock.program.state == ProgramState.HALT_WATCHDOG
    finally:
        if proc.poll() is None:
            proc.kill()


def test_watchdog_reported_to_a_slow_client(mock: MockURController) -> None:
    with _robot(mock, use_gripper=False, program=ProgramConfig(watchdog=0.1)) as robot:
        q = robot.state().q
        robot.servo_joints(q)
        time.sleep(0.3)  # the client stops writing for longer than the watchdog
        with pytest.raises(ControlProgramError, match="watchdog"):
            robot.sync()
        robot.servo_joints(q)  # the next command re-arms
        robot.sync()
        robot.sync()
        assert robot.program_state() == ProgramState.SERVOING


def test_watchdog_halt_is_raised_by_the_next_servo_not_silently_rearmed(mock: MockURController) -> None:
    """A client that stalls and then servos again (no sync in between) must learn of the halt: the
    old driver re-armed on the spot, so a halted arm jerked back into motion every 10 Hz step."""
    with _robot(mock, use_gripper=False, program=ProgramConfig(watchdog=0.1)) as robot:
        q = robot.state().q
        robot.servo_joints(q)
        robot.sync()
        time.sleep(0.3)  # longer than the watchdog, and no sync() to notice it
        with pytest.raises(ControlProgramError, match="watchdog"):
            robot.servo_joints(q)
        robot.servo_joints(q)  # the caller has been told: the next command re-arms
        robot.sync()
        robot.sync()
        assert robot.program_state() == ProgramState.SERVOING


def test_servo_loop_keeps_the_watchdog_fed_while_the_caller_is_busy(mock: MockURController) -> None:
    """The deploy loop's camera, tracker and log take longer than the 100 ms watchdog between two
    steps; with the servo thread the arm keeps streaming through them."""
    from sgdapp.drivers.interfaces import Action
    from sgdapp.drivers.servo_loop import ServoLoop

    with _robot(mock, program=ProgramConfig(watchdog=0.1)) as robot:
        streamer = MotionStreamer(StreamerConfig(), robot.state().tcp)
        start = robot.state().tcp[:3, 3].copy()
        with ServoLoop(robot, streamer) as loop:
            during = []
            for _ in range(5):
                loop.execute(Action(np.array([0.01, 0.0, 0.0]), 0.0), 0.1)
                n = loop.cycles
                time.sleep(0.25)  # a slow step's other work: 2.5 watchdog periods without a target
                during.append(loop.cycles - n)
            assert min(during) > 10  # it kept streaming through every pause (125 cycles when unloaded)
            assert robot.program_state() == ProgramState.SERVOING  # and the watchdog never halted it
        moved = robot.state().tcp[:3, 3] - start
        # Five 1 cm steps along x, each from the measured TCP (a starved mock runs fewer cycles, so less).
        assert 0.02 < moved[0] < 0.055
        assert np.abs(moved[1:]).max() < 0.005


def test_servo_loop_raises_the_threads_fault_in_the_caller(mock: MockURController) -> None:
    from sgdapp.drivers.interfaces import Action
    from sgdapp.drivers.servo_loop import ServoLoop

    with _robot(mock) as robot:
        streamer = MotionStreamer(StreamerConfig(), robot.state().tcp)
        with pytest.raises(ProtectiveStopError), ServoLoop(robot, streamer) as loop:
            loop.execute(Action(np.zeros(3), 0.0), 0.05)
            mock.trigger_protective_stop()
            for _ in range(20):
                loop.execute(Action(np.zeros(3), 0.0), 0.05)
        assert mock.robot_state().qd.max() < 1.0  # the arm was stopped, not left servoing


def test_protective_stop_surfaced_and_recovered(mock: MockURController) -> None:
    with _robot(mock, use_gripper=False) as robot:
        q0 = robot.state().q.copy()
        for i in range(100):
            q = q0.copy()
            q[0] += 0.001 * i
            robot.servo_joints(q)
            robot.sync()
        mock.trigger_protective_stop()
        with pytest.raises(ProtectiveStopError) as info:
            for _ in range(50):
                robot.servo_joints(q)
                robot.sync()
        assert "protective stop" in str(info.value)
        assert len(info.value.recovery) >= 3
        time.sleep(0.3)
        still = mock.robot_state().q.copy()
        time.sleep(0.1)
        np.testing.assert_allclose(mock.robot_state().q, still, atol=1e-9)
        with pytest.raises(ProtectiveStopError):
            robot.servo_joints(q)
        robot.recover_protective_stop(timeout=5.0)
        assert robot.dashboard.safety_mode() == "NORMAL"
        q_now = robot.state().q
        for i in range(70):
            robot.servo_joints(q_now + np.array([0.001 * min(i, 49), 0, 0, 0, 0, 0]))
            robot.sync()
        assert mock.robot_state().q[0] == pytest.approx(q_now[0] + 0.049, abs=1e-4)


@pytest.mark.parametrize("bad", [
    np.array([np.nan, 0, 0, 0, 0, 0]),
    np.array([0.0, 0, 0, 0, 0, 7.0]),  # outside the joint limits
    np.zeros(5),
])
def test_bad_joint_targets_refused_before_sending(mock: MockURController, bad: np.ndarray) -> None:
    with _robot(mock, use_gripper=False) as robot:
        q = robot.state().q
        deadline = time.monotonic() + 2.0
        while not mock.program.servo_log:  # until the controller has servoed a good target
            assert time.monotonic() < deadline
            robot.servo_joints(q)
            robot.sync()
        sent = mock.program.servo_log[-1][0]
        with pytest.raises(RobotError):
            robot.servo_joints(bad)
        time.sleep(0.05)
        # nothing of the bad target reached the controller; the arm was told to stop
        assert mock.program.servo_log[-1][0] == sent
        assert mock.program.state == ProgramState.HALT_STOP
        targets = [mock._inputs[f"input_double_register_{i}"] for i in range(24, 30)]
        assert np.all(np.isfinite(targets)) and np.max(np.abs(targets)) < 2 * np.pi


def test_far_jump_and_bad_pose_refused(mock: MockURController) -> None:
    with _robot(mock, use_gripper=False) as robot:
        q = robot.state().q
        with pytest.raises(RobotError, match="stream intermediate targets"):
            robot.servo_joints(q + 0.5)
        bad = robot.state().tcp.copy()
        bad[0, 3] = np.inf
        with pytest.raises(UnreachableTargetError):
            robot.servo_tcp(bad)
        far = robot.state().tcp.copy()
        far[:3, 3] += [0.06, 0.0, 0.0]
        with pytest.raises(RobotError, match="stream intermediate targets"):
            robot.servo_tcp(far)
        turned = robot.state().tcp.copy()
        c, s = np.cos(0.6), np.sin(0.6)
        turned[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ turned[:3, :3]
        with pytest.raises(RobotError, match="stream intermediate targets"):
            robot.servo_tcp(turned)


def test_unreachable_tcp_target_halts_on_the_controller(mock: MockURController) -> None:
    with _robot(mock, use_gripper=False, max_tcp_jump=10.0) as robot:
        far = robot.state().tcp.copy()
        far[:3, 3] = [3.0, 0.0, 0.5]  # far beyond the UR5e's reach
        robot.servo_tcp(far)
        with pytest.raises(UnreachableTargetError):
            for _ in range(50):
                robot.sync()
        assert mock.program.state == ProgramState.HALT_IK


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_refused_port_gives_clear_error() -> None:
    port = _free_port()
    cfg = UR5eConfig(rtde_port=port, dashboard_port=port, use_gripper=False)
    with pytest.raises(RobotError, match="refused"):
        UR5eRobot(cfg)


def test_unreachable_host_gives_clear_error() -> None:
    # TEST-NET-1 is never routed; the connect times out (or the network says unreachable).
    cfg = UR5eConfig(host="192.0.2.1", connect_timeout=0.3, use_dashboard=False, use_gripper=False)
    t0 = time.monotonic()
    with pytest.raises(RTDEConnectionError, match=r"cannot reach|refused"):
        UR5eRobot(cfg)
    assert time.monotonic() - t0 < 3


def test_controller_that_never_starts_the_program(mock: MockURController) -> None:
    mock.faults.refuse_programs = True
    with pytest.raises(ControlProgramError, match="did not start the control program"):
        _robot(mock, use_gripper=False, program_start_timeout=0.5)


def test_unsupported_controller_version() -> None:
    m = MockURController(KinematicArm(), MockConfig(ports=MockPorts.ephemeral(), version=(10, 0, 0, 0)))
    with m.start(), pytest.raises(RTDEError, match="unsupported controller version"):
        _robot(m, use_gripper=False)


def test_power_off_arm_needs_explicit_power_on(mock: MockURController) -> None:
    with pytest.raises(RobotError, match="power"):
        UR5eRobot(UR5eConfig.for_ports(mock.ports, use_gripper=False))


def test_lost_connection_mid_motion_stops_arm(mock: MockURController) -> None:
    robot = _robot(mock, use_gripper=False)
    try:
        q0 = robot.state().q.copy()
        with pytest.raises(RTDEConnectionError):
            for i in range(2000):
                q = q0.copy()
                q[0] += 0.0005 * i
                robot.servo_joints(q)
                robot.sync()
                if i == 100:
                    mock.drop_connections()
        deadline = time.monotonic() + 3.0
        while mock.program.state != ProgramState.HALT_WATCHDOG:  # the controller's watchdog
            assert time.monotonic() < deadline
            time.sleep(0.01)
        time.sleep(0.1)  # braking
        still = mock.robot_state().q.copy()
        time.sleep(0.1)
        np.testing.assert_allclose(mock.robot_state().q, still, atol=1e-9)
        assert mock.program.state == ProgramState.HALT_WATCHDOG
        with pytest.raises(RTDEConnectionError):
            robot.servo_joints(q0)
        robot.stop()  # best effort: does not raise while handling the fault
        robot.reconnect()
        robot.servo_joints(robot.state().q)
        robot.sync()
    finally:
        robot.close()


def test_gripper_through_robot(mock: MockURController) -> None:
    with _robot(mock) as robot:
        robot.set_gripper(1.0)
        assert robot.gripper.wait(timeout=3.0).name == "CONTACT_CLOSING"
        time.sleep(0.1)
        assert robot.state().gripper == pytest.approx(0.6, abs=0.01)


def test_emergency_stop_surfaced(mock: MockURController) -> None:
    with _robot(mock) as robot:
        robot.servo_joints(robot.state().q)
        robot.sync()
        mock.trigger_emergency_stop()
        with pytest.raises(RobotError, match="emergency stop"):
            for _ in range(20):
                robot.sync()
        with pytest.raises(RobotError, match="emergency stop"):
            robot.servo_joints(robot.state().q)
        mock.release_emergency_stop()
        assert mock.dashboard_reply("robotmode") == "Robotmode: IDLE"


def test_connect_and_rearm_over_a_slow_link(mock: MockURController) -> None:
    mock.faults.latency = 0.05  # 50 ms each way on state and inputs
    with _robot(mock, use_gripper=False, program_start_timeout=3.0) as robot:
        assert robot.program_state() == ProgramState.READY
        robot.stop()
        robot.sync()
        q = robot.state().q
        robot.servo_joints(q)  # re-arms across the latency
        for _ in range(100):
            robot.servo_joints(q)
            robot.sync()
        assert robot.program_state() == ProgramState.SERVOING
