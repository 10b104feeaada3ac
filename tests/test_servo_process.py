"""The UR5e driver and its stream in a servo process of their own (drivers/ur5e/servo_process.py).

End to end against the mock controller over real sockets: the stream keeps going while this
process hogs its own interpreter, the driver's errors come back as the same classes, a dead
servo process is a clear error (and the watchdog halts the arm), a dead app makes the servo
process stop the arm itself. Timing is only asserted with wide margins: these tests run on a
loaded 2-core CI machine.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from sgdapp.drivers.interfaces import Action, RobotError
from sgdapp.drivers.loop_stats import Histogram, LoopStats
from sgdapp.drivers.mock_ur.backend import KinematicArm
from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController
from sgdapp.drivers.mock_ur.program import ProgramEmulator
from sgdapp.drivers.motion import MotionStreamer, StreamerConfig, WorkspaceBox, stream_joint_move
from sgdapp.drivers.ur5e import servo_ipc
from sgdapp.drivers.ur5e.robot import ControlProgramError, ProtectiveStopError, UR5eConfig
from sgdapp.drivers.ur5e.rtde_client import RTDEClient, RTDEConfig, RTDEConnectionError
from sgdapp.drivers.ur5e.servo_process import ProcessRobot, ServoProcessConfig, ServoProcessError
from sgdapp.drivers.ur5e.state_ring import SLOTS, StateRing, allocate
from sgdapp.drivers.ur5e.urscript import Mode, ProgramConfig, ProgramState

pytestmark = pytest.mark.timeout(300)


def _process_robot(ports: MockPorts, **kw: object) -> ProcessRobot:
    return ProcessRobot(ServoProcessConfig(robot=UR5eConfig.for_ports(ports, power_on=True, **kw)))


@pytest.fixture
def mock():
    m = MockURController(KinematicArm(), MockConfig(ports=MockPorts.ephemeral(), powered=True,
                                                    protective_unlock_delay=0.2)).start()
    yield m
    m.close()


def _hog(seconds: float) -> None:
    """Hold this process's interpreter lock (pure Python, no system calls) for `seconds`."""
    end = time.monotonic() + seconds
    x = 0
    while time.monotonic() < end:
        for _ in range(1000):
            x += 1


def _arrive(robot: ProcessRobot, xyz: np.ndarray, timeout: float = 15.0) -> None:
    deadline = time.monotonic() + timeout
    while np.linalg.norm(robot.state().tcp[:3, 3] - xyz) > 1e-3:
        assert time.monotonic() < deadline, f"the arm did not reach {xyz}: at {robot.state().tcp[:3, 3]}"
        robot.sync()


def test_the_stream_keeps_time_in_its_own_process_while_the_app_hogs_its_interpreter(tmp_path, start_mock_ur):
    ports = start_mock_ur(tmp_path, "--backend", "kinematic")
    with _process_robot(ports) as robot:
        assert robot.pid != os.getpid() and robot.alive
        start = robot.state().tcp
        streamer = MotionStreamer(StreamerConfig(period=robot.period), start)
        with robot.servo_stream(streamer) as stream:
            for k in range(1, 4):
                stream.execute(Action(np.array([0.03, 0.0, 0.0]), 0.0), 0.1)
                _hog(0.5)  # five watchdog periods without a word from this process
                _arrive(robot, start[:3, 3] + [0.03 * k, 0.0, 0.0])  # the stream carried it out meanwhile
                assert robot.program_state() == ProgramState.SERVOING
        robot.hold()
        stats = robot.stats()
    assert stats.watchdog_trips == 0 and not stats.faults
    # Streamed throughout (controller cycles spanned: a loaded machine's servo process misses some
    # packages, and the trajectory no longer needs a package per period), each target taken up.
    assert stats.cycles + stats.missed > 500 and stats.target_latency.n == 3


def test_the_drivers_errors_come_back_as_the_same_classes(mock: MockURController) -> None:
    with _process_robot(mock.ports) as robot:
        q = robot.state().q
        # A refused target (too far from the arm): validated in the servo process, raised here.
        robot.servo_joints(q + 0.5)
        with pytest.raises(RobotError, match="stream intermediate targets"):
            for _ in range(20):
                robot.sync()
        # A protective stop while streaming: the same class, with its recovery steps.
        streamer = MotionStreamer(StreamerConfig(period=robot.period), robot.state().tcp)
        with pytest.raises(ProtectiveStopError) as err, robot.servo_stream(streamer) as stream:
            stream.execute(Action(np.array([0.01, 0.0, 0.0]), 0.0), 0.1)
            mock.trigger_protective_stop()
            for _ in range(10):
                stream.execute(Action(np.array([0.01, 0.0, 0.0]), 0.0), 0.1)
        assert err.value.recovery and "protective stop" in str(err.value)
        robot.recover_protective_stop(timeout=5.0)
        robot.sync()
        assert mock.safety_mode == 1 and robot.program_state() == ProgramState.READY
        # A watchdog halt: the servo process frozen for 0.3 s cannot feed the program.
        stream = robot.servo_stream(MotionStreamer(StreamerConfig(period=robot.period), robot.state().tcp))
        stream.__enter__()
        stream.wait_cycles(20)
        os.kill(robot.pid, signal.SIGSTOP)
        time.sleep(0.3)
        os.kill(robot.pid, signal.SIGCONT)
        with pytest.raises(ControlProgramError, match="watchdog"):
            stream.wait_cycles(50)
        stream.close()
        # ... and after being told, the app moves the arm again (the next command re-arms).
        q_goal = robot.state().q + 0.05
        stream_joint_move(robot, q_goal)
        np.testing.assert_allclose(robot.state().q, q_goal, atol=2e-3)
        assert robot.stats().watchdog_trips == 1


def test_a_dead_servo_process_is_a_clear_error_and_the_watchdog_halts_the_arm(mock: MockURController) -> None:
    robot = _process_robot(mock.ports)
    try:
        streamer = MotionStreamer(StreamerConfig(period=robot.period), robot.state().tcp)
        stream = robot.servo_stream(streamer).__enter__()
        z0 = robot.state().tcp[2, 3]
        stream.set_target(robot.state().tcp[:3, 3] + np.array([0.0, 0.0, -0.2]))
        stream.wait_cycles(150)
        assert robot.state().tcp[2, 3] < z0 - 0.005  # under way
        os.kill(robot.pid, signal.SIGKILL)
        with pytest.raises(ServoProcessError, match="servo process ended"):
            stream.wait_cycles(500)
        deadline = time.monotonic() + 2.0
        while mock.program.state != ProgramState.HALT_WATCHDOG or np.abs(mock.robot_state().qd).max() > 1e-6:
            assert time.monotonic() < deadline, "the watchdog did not halt the arm"
            time.sleep(0.01)
    finally:
        robot.close()  # the process is gone: closing must not hang or raise


APP = """
import sys, time
import numpy as np
from sgdapp.drivers.mock_ur.controller import MockPorts
from sgdapp.drivers.motion import MotionStreamer, StreamerConfig
from sgdapp.drivers.ur5e.robot import UR5eConfig
from sgdapp.drivers.ur5e.servo_process import ProcessRobot, ServoProcessConfig

robot = ProcessRobot(ServoProcessConfig(robot=UR5eConfig.for_ports(MockPorts().offset(int(sys.argv[1])),
                                                                   power_on=True, use_gripper=False)))
tcp = robot.state().tcp
stream = robot.servo_stream(MotionStreamer(StreamerConfig(period=robot.period), tcp)).__enter__()
stream.set_target(tcp[:3, 3] + np.array([0.0, 0.0, -0.4]))  # 1.6 s of travel at 0.25 m/s
print(robot.pid, flush=True)
time.sleep(60)
"""


def test_killing_the_app_makes_the_servo_process_stop_the_arm(tmp_path, start_mock_ur):
    """SIGKILL the app mid-motion: its servo process notices, stops the arm and ends the program (a
    stop it commands: the controller's watchdog never fires), then exits."""
    ports = start_mock_ur(tmp_path, "--backend", "kinematic")
    regs = ProgramConfig().registers
    observer = RTDEClient(RTDEConfig(port=ports.rtde, extra_outputs=(f"output_int_register_{regs.state}",)))
    observer.connect()
    observer.start()
    app = subprocess.Popen([sys.executable, "-c", APP, str(ports.rtde - 30004)], stdout=subprocess.PIPE, text=True)
    try:
        servo_pid = int(app.stdout.readline())
        deadline = time.monotonic() + 10.0
        while np.abs(observer.wait_for_update().actual_qd).max() < 0.1:  # cruising towards the target
            assert time.monotonic() < deadline, "the app never moved the arm"
        os.kill(app.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        app.wait(5)
        states, runtime, at_rest = set(), set(), None
        while time.monotonic() - t_kill < 3.0:
            st = observer.wait_for_update()
            states.add(int(st.extra[f"output_int_register_{regs.state}"]))  # type: ignore[call-overload]
            runtime.add(st.runtime_state)
            moving = np.abs(st.actual_qd).max() > 1e-6
            at_rest = None if moving else (at_rest or time.monotonic() - t_kill)
        # At rest well before the motion would have ended (1 s more of travel), and stopped by the
        # servo process: it ended the program (runtime state 1, STOPPED), the watchdog never halted it.
        assert at_rest is not None and at_rest < 0.8, at_rest
        assert 1 in runtime and ProgramState.HALT_WATCHDOG not in states, (runtime, states)
        with pytest.raises(ProcessLookupError):  # the servo process has exited
            for _ in range(50):
                os.kill(servo_pid, 0)
                time.sleep(0.1)
    finally:
        if app.poll() is None:
            app.kill()
        observer.close()


BIG_APP = """
import torch  # the deploy app's size: its threads and ~800 MB that the kernel frees when it is killed
big = [torch.ones(50_000_000) for _ in range(4)]
""" + APP


def test_a_killed_apps_servo_process_stops_the_arm_before_the_kernel_has_freed_the_app(tmp_path, start_mock_ur):
    """Issue 16, section 2 (found by benchmarks/fault_soak.py): re-parenting and the pipe's EOF come
    only once the kernel has freed the killed app's memory, 0.6-1.3 s for a torch-sized app on a
    loaded machine, and the servo process went on streaming the last target until then. It now
    sees the app's exit begin (PF_EXITING) and stops the arm within a few cycles."""
    ports = start_mock_ur(tmp_path, "--backend", "kinematic")
    observer = RTDEClient(RTDEConfig(port=ports.rtde))
    observer.connect()
    observer.start()
    app = subprocess.Popen([sys.executable, "-c", BIG_APP, str(ports.rtde - 30004)], stdout=subprocess.PIPE,
                           text=True)
    try:
        app.stdout.readline()
        deadline = time.monotonic() + 30.0
        while np.abs(observer.wait_for_update().actual_qd).max() < 0.1:  # cruising towards the target
            assert time.monotonic() < deadline, "the app never moved the arm"
        os.kill(app.pid, signal.SIGKILL)
        t_kill = time.monotonic()
        at_rest = None
        while time.monotonic() - t_kill < 2.0:
            st = observer.wait_for_update()
            moving = np.abs(st.actual_qd).max() > 1e-6
            at_rest = None if moving else (at_rest or st.received - t_kill)
        assert at_rest is not None and at_rest < 0.3, at_rest
    finally:
        if app.poll() is None:
            app.kill()
        app.wait(30)
        observer.close()


def test_app_exiting_reads_the_kernels_view() -> None:
    from sgdapp.drivers.ur5e.servo_child import app_exiting

    assert not app_exiting(os.getpid())
    zombie = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 10.0
    while not app_exiting(zombie.pid):  # exited, not yet reaped: a zombie
        assert time.monotonic() < deadline
        time.sleep(0.01)
    zombie.wait()
    assert app_exiting(zombie.pid)  # reaped: no such process


# -- the parts ------------------------------------------------------------------------------------
def test_state_ring_gives_the_newest_whole_record_and_rejects_a_torn_one() -> None:
    import multiprocessing as mp

    ring = StateRing(allocate(mp.get_context("spawn")))
    assert ring.latest() is None
    for i in range(SLOTS + 5):
        ring.write(0.002 * i, 1.0, np.full(6, i), np.zeros(6), np.arange(6.0), 7, 1, 2, 2, 1, i, 0)
    rec = ring.latest()
    assert rec is not None and rec.count == SLOTS + 5 and rec.target_tag == SLOTS + 4
    np.testing.assert_array_equal(rec.q, np.full(6, SLOTS + 4))
    # A record caught mid-write (its end mark not yet the record's number) is never returned.
    slot = ring._slots[(SLOTS + 4) % SLOTS]
    slot[-1] = 0.0
    reads = []

    def finish() -> None:
        slot[-1] = SLOTS + 5

    import threading

    threading.Timer(0.05, finish).start()
    reads.append(ring.latest())
    assert reads[0] is not None and reads[0].count == SLOTS + 5


def test_errors_cross_as_data_and_only_driver_classes_are_rebuilt() -> None:
    err = servo_ipc.rebuild_error(servo_ipc.error_data(ControlProgramError("watchdog: halted")))
    assert type(err) is ControlProgramError and str(err) == "watchdog: halted"
    assert type(servo_ipc.rebuild_error(servo_ipc.error_data(RTDEConnectionError("lost")))) is RTDEConnectionError
    foreign = servo_ipc.rebuild_error(("os", "system", "rm -rf /"))  # never imported or called
    assert type(foreign) is ServoProcessError and "system" in str(foreign)
    assert type(servo_ipc.rebuild_error(("builtins", "ValueError", "x"))) is ServoProcessError


def test_loop_stats_histogram_percentiles_and_round_trip() -> None:
    h = Histogram()
    for v in [0.002] * 98 + [0.005, 0.040]:
        h.add(v)
    assert abs(h.percentile(50) - 0.002) < 2e-5 and abs(h.percentile(99) - 0.005) < 2e-5 and h.max == 0.040
    st = LoopStats(0.002, period=h, missed=3, faults={"X": 1})
    back = LoopStats.from_dict(st.to_dict())
    assert back.period.percentile(99) == h.percentile(99) and back.missed == 3 and back.faults == {"X": 1}


def test_rtde_client_without_a_reader_thread(mock: MockURController) -> None:
    with RTDEClient(RTDEConfig(port=mock.ports.rtde, reader_thread=False)) as c:
        c.connect()
        c.start()
        t0 = c.wait_for_update().timestamp
        assert c.wait_for_update().timestamp > t0
        t1 = c.latest().timestamp
        time.sleep(0.1)  # a late reader gets the backlog at once and keeps the newest
        assert c.poll_update()
        assert c.latest().timestamp - t1 > 0.08  # not the oldest package of the backlog


def test_the_mock_counts_the_cycles_its_client_missed(mock: MockURController) -> None:
    from sgdapp.drivers.ur5e.robot import UR5eRobot

    with UR5eRobot(UR5eConfig.for_ports(mock.ports, power_on=True, use_gripper=False)) as robot:
        q = robot.state().q
        for _ in range(20):
            robot.servo_joints(q)
            robot.sync()
        before = mock.stats()
        time.sleep(0.06)  # 30 cycles without a write, inside the watchdog
        robot.servo_joints(q)
        robot.sync()
        after = mock.stats()
    # 30 cycles at 500 Hz; a loaded machine's mock runs fewer of them (it drops the cycles it lost)
    assert after["missed_servo_cycles"] - before["missed_servo_cycles"] >= 5
    assert after["stale_servo_cycles"] >= after["missed_servo_cycles"]


def test_a_late_mock_cycle_does_not_halt_a_healthy_client_but_a_dead_one_is_halted() -> None:
    """The mock's own lateness (it is not real time) must not pass for the client's."""
    cfg = ProgramConfig(watchdog=0.1)
    ik = None  # servo_joints targets only

    def run(stale_after_stall: int) -> ProgramState:
        prog = ProgramEmulator(cfg, np.zeros(6))
        t = 0.0
        for i in range(10):
            prog.step(i, Mode.SERVO_JOINTS, np.zeros(6), ik, t)  # type: ignore[arg-type]
            t += 0.002
        t += 0.2  # the mock was not scheduled for 200 ms; the client's packages wait unread
        seq = 9
        for k in range(6):
            if k >= stale_after_stall:
                seq += 1  # the packages come in
            prog.step(seq, Mode.SERVO_JOINTS, np.zeros(6), ik, t)  # type: ignore[arg-type]
            t += 0.002
        return prog.state

    assert run(stale_after_stall=1) == ProgramState.SERVOING  # read one cycle after the stall: no halt
    assert run(stale_after_stall=99) == ProgramState.HALT_WATCHDOG  # nothing ever came: halted


class _NoCamera:
    info = None

    def read(self) -> None:
        return None

    def close(self) -> None:
        pass


def motion_only_env(robot):
    """A RigEnv on `robot` with no camera (only the motion is under test) and the servo thread."""
    from sgdapp.app.hardware import Rig
    from sgdapp.app.rig_env import RigEnv

    rig = Rig(robot=robot, camera=_NoCamera(), kind="ur5e")  # type: ignore[arg-type]
    env = RigEnv(rig, servo_thread=True, box=WorkspaceBox())  # the kinematic arm starts off the stand-in's table
    env.observe = lambda: None  # type: ignore[method-assign]
    return env


def test_the_stop_key_stops_the_arm_at_once_while_the_loop_is_busy(mock: MockURController) -> None:
    """A servo thread saw the halt at its next cycle; the servo process must be told at once, not
    when the 10 Hz loop, busy with inference, next waits for cycles."""
    import threading


    robot = _process_robot(mock.ports)
    env = motion_only_env(robot)
    errors: list[BaseException] = []
    busy = threading.Event()

    def loop() -> None:
        try:
            env.step(Action(np.array([0.0, 0.0, -0.05]), 0.0))  # 5 cm down: 0.4 s of travel, 0.1 s of it here
            busy.set()
            _hog(1.0)  # "inference": this thread does not look at the stream for a second
        except BaseException as exc:
            errors.append(exc)

    try:
        t = threading.Thread(target=loop)
        t.start()
        assert busy.wait(10.0), errors
        # Still moving when the stop key is pressed (0.3 s of travel were left). A cycle the servo
        # process misses reads qd = 0 on this arm, several in a row under load: look for up to 0.2 s.
        t_look = time.monotonic()
        while np.abs(mock.robot_state().qd).max() <= 0.01:
            assert time.monotonic() - t_look < 0.2, "the arm was not moving when the stop key was pressed"
            time.sleep(0.001)
        env.halt()
        t_halt = time.monotonic()
        # Stopped on command (HALT_STOP), while the loop still "infers", then at rest for 50 ms running;
        # missed cycles also read as rest, so the program's state is what says it was stopped.
        rest_since = None
        while rest_since is None or time.monotonic() - rest_since < 0.05:
            assert time.monotonic() - t_halt < 0.6, "the arm did not stop before the loop looked again"
            at_rest = np.abs(mock.robot_state().qd).max() <= 1e-6 and mock.program.state == ProgramState.HALT_STOP
            rest_since = (rest_since or time.monotonic()) if at_rest else None
            time.sleep(0.001)
        assert t.is_alive()
        t.join(5.0)
        assert not errors, errors
        assert rest_since - t_halt < 0.3
    finally:
        env.rig.close()


def _trajectory_time(config: StreamerConfig, start: np.ndarray, goal: np.ndarray) -> float:
    """How long the stream's Ruckig trajectory from rest at `start` to `goal` takes (control time)."""
    s = MotionStreamer(config, start)
    s.set_target(goal)
    n = 0
    while not s.finished:
        s.step()
        n += 1
    return n * config.period


def test_a_starved_servo_process_keeps_the_trajectory_on_the_controllers_clock(mock: MockURController) -> None:
    """The servo process descheduled most of the time (SIGSTOP 6 ms of every 8 ms, as on a loaded
    machine) misses most state packages. The trajectory to a target must still run on the
    controller's clock: the state the app reads reaches the target (1 mm) within the trajectory's
    own duration plus 150 ms. Before, each package it did serve advanced the trajectory by only one
    period, so the arm ran at a fraction of the planned speed and each 10 Hz step executed only part
    of its action (the recorded demo's state lagged its actions)."""
    import threading

    robot = ProcessRobot(ServoProcessConfig(robot=UR5eConfig.for_ports(
        mock.ports, power_on=True, program=ProgramConfig(watchdog=1.0))))
    try:
        start = robot.state().tcp
        config = StreamerConfig(period=robot.period)
        goal = start[:3, 3] + np.array([0.02, 0.0, 0.01])
        travel = _trajectory_time(config, start, goal)
        assert 0.2 < travel < 1.0, travel
        done = threading.Event()

        def starve() -> None:
            while not done.is_set():
                os.kill(robot.pid, signal.SIGSTOP)
                time.sleep(0.006)
                os.kill(robot.pid, signal.SIGCONT)
                time.sleep(0.002)

        with robot.servo_stream(MotionStreamer(config, start)) as stream:
            stream.wait_cycles(10)
            robot.reset_stats()
            starver = threading.Thread(target=starve, daemon=True)
            starver.start()
            try:
                t0 = robot.state().t
                stream.set_target(goal)
                state = stream.wait_cycles(round((travel + 0.15) / robot.period))
            finally:
                done.set()
                starver.join(2.0)
                os.kill(robot.pid, signal.SIGCONT)
            reached = state.tcp[:3, 3]
            elapsed = state.t - t0
        robot.hold()
        stats = robot.stats()
    finally:
        robot.close()
    assert stats.missed > stats.cycles, (stats.missed, stats.cycles)  # it really was starved
    assert stats.watchdog_trips == 0 and not stats.faults
    # The first state at or after travel + 150 ms (a loaded machine publishes it a little later; a
    # stream at the starved rate would have covered a fifth of the way even by travel + 500 ms).
    assert elapsed < travel + 0.5, (elapsed, travel)
    assert np.linalg.norm(reached - goal) < 1e-3, (reached - start[:3, 3], goal - start[:3, 3], travel)


@pytest.mark.parametrize("servo", ["process", "thread"])
def test_jogs_pressed_across_steps_are_carried_out_in_full(mock: MockURController, servo: str) -> None:
    """Two presses of +x and one of +z, landing in three consecutive 10 Hz steps (a loaded TUI
    hands key presses to the loop late): the TCP ends 2 cm along x and 1 cm up, as the recorded
    actions sum. At a real arm's stream limits 1 cm takes about 0.3 s, three steps; applied to the
    measured TCP, each later action (zeros included) retargeted the stream to where the arm had got
    so far and cut the rest of the earlier jogs off (about 1 cm instead of 2 in x)."""
    from sgdapp.drivers.ur5e.robot import UR5eRobot

    # The motion is under test, not the watchdog: allow this loaded test process's servo thread 1 s.
    cfg = UR5eConfig.for_ports(mock.ports, power_on=True, program=ProgramConfig(watchdog=1.0))
    robot = ProcessRobot(ServoProcessConfig(robot=cfg)) if servo == "process" else UR5eRobot(cfg)
    env = motion_only_env(robot)
    try:
        start = robot.state().tcp[:3, 3].copy()
        presses = [(0.01, 0.0), (0.01, 0.0), (0.0, 0.01)] + [(0.0, 0.0)] * 7  # 1 s in all
        for dx, dz in presses:
            env.teleop_step(Action(np.array([dx, 0.0, dz]), 0.0))
        moved = robot.state().tcp[:3, 3] - start
        env.end_episode()
    finally:
        env.rig.close()
    np.testing.assert_allclose(moved, [0.02, 0.0, 0.01], atol=1e-3)


@pytest.mark.parametrize("servo", ["process", "thread"])
def test_a_finished_jog_is_seen_as_done(mock: MockURController, servo: str) -> None:
    """The record screen holds the arm still (and stops streaming) once a jog is carried out. With
    the servo process the app's own streamer never runs the trajectory, so it never said it had
    finished, and an idle record screen streamed zero jogs for ever."""
    from sgdapp.drivers.ur5e.robot import UR5eRobot

    cfg = UR5eConfig.for_ports(mock.ports, power_on=True, program=ProgramConfig(watchdog=1.0))
    robot = ProcessRobot(ServoProcessConfig(robot=cfg)) if servo == "process" else UR5eRobot(cfg)
    env = motion_only_env(robot)
    try:
        env.idle(Action(np.array([0.01, 0.0, 0.0]), 0.0))
        assert not env.motion_done  # 1 cm takes a few hundred ms at the stream's limits
        t0 = time.monotonic()
        while not env.motion_done and time.monotonic() - t0 < 5.0:
            env.idle(Action(np.zeros(3), 0.0))
        settled = time.monotonic() - t0
        assert env.motion_done, "the jog never finished"
        reached = robot.state().tcp[:3, 3] - env.streamer.target[:3]
        env.end_episode()
    finally:
        env.rig.close()
    assert settled < 3.0, settled
    assert np.linalg.norm(reached) < 1e-3
