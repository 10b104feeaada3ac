"""Faults during a deploy that the app must notice by itself (issue 16, section 2).

- A gripper fault (the Robotiq's FLT register, injected at the mock's URCap socket) stops the arm
  at once, from the gripper's poller, while the 10 Hz loop is busy elsewhere; the loop's next wait
  raises it; a reset clears it, and a fault that a reset does not clear is said so.
- A camera that stops delivering frames ends the episode with `CameraStallError` within the
  camera timeout and the arm stopped, instead of blocking the loop forever; once frames come
  again the camera works again.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest
from sgdapp.app.hardware import Rig
from sgdapp.app.rig_env import RigEnv
from sgdapp.app.rollout import OracleLabeler, run_episode
from sgdapp.drivers.camera_watchdog import CameraStallError, TimedCamera
from sgdapp.drivers.interfaces import Action, CameraFrame, CameraInfo, RobotState
from sgdapp.drivers.mock_ur.backend import KinematicArm
from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController
from sgdapp.drivers.mock_ur.fault_port import FaultPort, inject
from sgdapp.drivers.motion import WorkspaceBox
from sgdapp.drivers.robotiq import GripperFaultError
from sgdapp.drivers.ur5e.robot import UR5eConfig
from sgdapp.drivers.ur5e.rtde_client import RTDEClient, RTDEConfig
from sgdapp.drivers.ur5e.servo_process import ProcessRobot, ServoProcessConfig
from sgdapp.drivers.ur5e.urscript import ProgramConfig, ProgramState
from test_servo_process import motion_only_env

pytestmark = pytest.mark.timeout(120)

REGS = ProgramConfig().registers


@pytest.fixture
def mock():
    m = MockURController(KinematicArm(), MockConfig(ports=MockPorts.ephemeral(), powered=True)).start()
    yield m
    m.close()



def test_the_fault_port_faults_the_gripper(mock: MockURController) -> None:
    port = FaultPort(mock).start()
    try:
        assert inject(port.port, "gripper_fault 0x0C sticky") == "ok"
        assert mock.gripper.faulted and mock.gripper.vars["FLT"] == 0x0C
        assert inject(port.port, "gripper_fault 3").startswith("error: gripper fault code 0x03")
        assert "gripper_fault" in inject(port.port, "gripper_explodes")
    finally:
        port.close()


def test_a_gripper_fault_stops_the_arm_at_once_is_raised_and_a_reset_clears_it(tmp_path, start_mock_ur) -> None:
    """The mock in its own process, as on a real cell; the fault comes through its fault port."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        fault_port = s.getsockname()[1]
    ports = start_mock_ur(tmp_path, "--backend", "kinematic", "--fault-port", str(fault_port), "--realtime")
    robot = ProcessRobot(ServoProcessConfig(robot=UR5eConfig.for_ports(ports, power_on=True)))
    observer = RTDEClient(RTDEConfig(port=ports.rtde, extra_outputs=(f"output_int_register_{REGS.state}",)))
    observer.connect()
    observer.start()
    env = motion_only_env(robot)
    errors: list[BaseException] = []
    busy = threading.Event()

    def loop() -> None:
        try:
            env.step(Action(np.array([0.0, 0.0, -0.05]), 0.0))  # 5 cm down: 0.4 s of travel, 0.1 s of it here
            busy.set()
            time.sleep(3.0)  # "inference" (torch lets go of the GIL): the loop does not look at the stream
            env.step(Action(np.zeros(3), 0.0))  # its next wait hears of the fault
        except BaseException as exc:
            errors.append(exc)

    def qd_and_state() -> tuple[float, int]:
        st = observer.wait_for_update()
        return float(np.abs(st.actual_qd).max()), int(st.extra[f"output_int_register_{REGS.state}"])  # type: ignore[call-overload]

    try:
        t = threading.Thread(target=loop)
        t.start()
        assert busy.wait(20.0), errors
        # Moving when the gripper faults. A cycle the servo process misses reads qd = 0 on this arm,
        # and under load it misses several in a row, so look for up to 0.2 s (0.3 s of travel are left).
        t_look = time.monotonic()
        while qd_and_state()[0] <= 0.01:
            assert time.monotonic() - t_look < 0.2, "the arm was not moving when the gripper faulted"
        assert inject(fault_port, "gripper_fault 0x0E") == "ok"
        t_fault = time.monotonic()
        # Stopped on command (HALT_STOP: without the poller's stop the program would still be servoing
        # the step's target), by the poller (FLT every 40 ms), while the loop still sleeps, and then
        # at rest for 50 ms running (missed cycles read as rest, so the state is what says stopped).
        # The time is loose: on a loaded machine each of the poller's round trips can take tens of ms.
        rest_since = None
        while rest_since is None or time.monotonic() - rest_since < 0.05:
            assert time.monotonic() - t_fault < 2.5, "the arm did not stop on the gripper fault"
            speed, state = qd_and_state()
            at_rest = speed <= 1e-6 and state == ProgramState.HALT_STOP
            rest_since = (rest_since or time.monotonic()) if at_rest else None
        assert t.is_alive()
        assert rest_since - t_fault < 1.0
        t.join(20.0)
        assert len(errors) == 1 and isinstance(errors[0], GripperFaultError), errors
        assert "gripper fault 0x0e (overcurrent)" in str(errors[0]) and "arm was stopped" in str(errors[0])
        with pytest.raises(GripperFaultError):  # refused until the gripper is reset
            robot.set_gripper(1.0)
        robot.recover_gripper()
        robot.set_gripper(1.0)  # works again
        assert inject(fault_port, "gripper_fault 0x0C sticky") == "ok"  # a reset does not clear this one
        deadline = time.monotonic() + 5.0
        while robot._poller is not None and robot._poller.fault is None:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        with pytest.raises(GripperFaultError, match="persists after a reset"):
            robot.recover_gripper()
    finally:
        env.rig.close()
        observer.close()


class _Robot:
    """A still arm (every call answered at once) that counts its stops."""

    period = 0.002

    def __init__(self) -> None:
        tcp = np.eye(4)
        tcp[:3, 3] = (0.4, 0.0, 0.3)
        tcp[:3, :3] = np.diag([1.0, -1.0, -1.0])
        self._state = RobotState(0.0, np.zeros(6), np.zeros(6), tcp, 0.0, np.zeros((2, 3)))
        self.stops = 0

    def state(self) -> RobotState:
        return self._state

    def servo_tcp(self, tcp: np.ndarray) -> None:
        pass

    def servo_joints(self, q: np.ndarray) -> None:
        pass

    def sync(self) -> RobotState:
        return self._state

    def set_gripper(self, position: float, speed: float = 1.0, force: float = 1.0) -> None:
        pass

    def stop(self) -> None:
        self.stops += 1

    def hold(self) -> None:
        pass

    def close(self) -> None:
        pass


class _StallingCamera:
    """Frames until `stall` is set; then `read` blocks until `resume` is set."""

    info = CameraInfo(8, 6, np.eye(3), np.eye(4))

    def __init__(self) -> None:
        self.stall, self.resume = threading.Event(), threading.Event()
        self.reads = 0

    def read(self) -> CameraFrame:
        self.reads += 1
        if self.stall.is_set():
            self.resume.wait()
        return CameraFrame(0.0, np.zeros((6, 8, 3), np.uint8), np.ones((6, 8), np.float32),
                           np.ones((6, 8), np.int32))

    def close(self) -> None:
        pass


class _Still:
    n_obs_steps = 1

    def __init__(self, camera: _StallingCamera, at: int) -> None:
        self.camera, self.at, self.calls = camera, at, 0

    def reset(self) -> None:
        pass

    def act(self, history: list) -> list[Action]:
        self.calls += 1
        if self.calls == self.at:
            self.camera.stall.set()
        return [Action(np.zeros(3), 0.0)]


def test_a_stalled_camera_ends_the_episode_with_the_arm_stopped_and_frames_come_back() -> None:
    camera, robot = _StallingCamera(), _Robot()
    rig = Rig(robot=robot, camera=camera, kind="ur5e")  # type: ignore[arg-type]
    env = RigEnv(rig, servo_thread=False, box=WorkspaceBox(), camera_timeout=0.3)
    out: list = []

    def episode() -> None:
        first = env.observe()
        t0 = time.monotonic()
        out.append(run_episode(env, _Still(camera, at=3), OracleLabeler(), first))
        out.append(time.monotonic() - t0)

    t = threading.Thread(target=episode, daemon=True)
    t.start()
    t.join(10.0)
    assert not t.is_alive(), "the loop is stuck in the camera's read (no stall timeout)"
    result, _ = out
    assert isinstance(result.fault, CameraStallError), result.error
    assert "no frame within 0.3 s" in (result.error or "")
    assert result.steps == 2 and robot.stops >= 1  # the third step's frame never came: arm stopped
    with pytest.raises(CameraStallError, match="still stalled"):
        env.observe()
    camera.stall.clear()
    camera.resume.set()  # the camera comes back: the stuck frame is dropped, a fresh one read
    reads = camera.reads
    env.observe()
    assert camera.reads == reads + 1
    env.release_camera()


def test_timed_camera_reads_in_one_thread_and_passes_errors_through() -> None:
    seen: set[int] = set()

    class Cam(_StallingCamera):
        def read(self) -> CameraFrame:
            seen.add(threading.get_ident())
            if self.reads == 2:
                self.reads += 1
                raise OSError("unplugged")
            return super().read()

    cam = TimedCamera(Cam(), timeout=1.0)
    cam.read()
    cam.read()
    with pytest.raises(OSError, match="unplugged"):
        cam.read()
    cam.read()
    assert len(seen) == 1 and threading.get_ident() not in seen
    cam.release()
    with pytest.raises(ValueError):
        TimedCamera(Cam(), timeout=0.0)


class _CountingRobot(_Robot):
    def __init__(self) -> None:
        super().__init__()
        self.servos = 0
        self.log: list[str] = []

    def servo_tcp(self, tcp: np.ndarray) -> None:
        assert np.all(np.isfinite(tcp))
        self.servos += 1
        self.log.append("servo")

    def stop(self) -> None:
        super().stop()
        self.log.append("stop")


class _Network:
    """sgdapp.policy's side (arrays in, arrays out): its third chunk is NaN."""

    class cfg:  # noqa: N801  (the attribute PolicyAdapter reads)
        n_obs_steps = 1

    def __init__(self) -> None:
        self.calls = 0

    def reset(self) -> None:
        pass

    def act(self, obs: list) -> np.ndarray:
        self.calls += 1
        chunk = np.tile([0.005, 0.0, 0.0, 0.0], (2, 1))
        return np.full_like(chunk, np.nan) if self.calls == 3 else chunk


def test_a_nan_chunk_is_refused_before_anything_reaches_the_robot() -> None:
    from sgdapp.app.rollout import PolicyAdapter

    camera, robot = _StallingCamera(), _CountingRobot()
    rig = Rig(robot=robot, camera=camera, kind="ur5e")  # type: ignore[arg-type]
    env = RigEnv(rig, servo_thread=False, box=WorkspaceBox(), camera_timeout=5.0)
    result = run_episode(env, PolicyAdapter(_Network()), OracleLabeler(), env.observe())
    assert result.steps == 4  # two chunks of two actions ran; the third chunk never did
    assert isinstance(result.fault, ValueError)
    assert result.error is not None and "NaN" in result.error and "refused before it reached the robot" in result.error
    assert robot.log[-1] == "stop" and "servo" in robot.log  # no servo command after the NaN: the arm stopped
    env.release_camera()


def test_the_deploy_screen_offers_recovery_for_every_fault_the_session_can_recover_from() -> None:
    """The r key used to work after a protective stop only; a gripper fault, a lost connection, a
    stopped program or a stalled camera left the operator no way on but restarting the app."""
    from sgdapp.app.deploy_session import DeploySession, DeploySnapshot
    from sgdapp.app.tui.deploy_screen import format_deploy
    from sgdapp.drivers.ur5e.robot import ControlProgramError, ProtectiveStopError
    from sgdapp.drivers.ur5e.rtde_client import RTDEConnectionError

    cases = {GripperFaultError(0x0E): "Gripper fault", RTDEConnectionError("lost"): "Connection lost",
             ControlProgramError("stopped"): "Control program stopped", CameraStallError("none"): "Camera stalled",
             ProtectiveStopError("stop"): "Protective stop"}
    for exc, title in cases.items():
        f = DeploySession._fault(exc)
        assert f["fault_title"] == title and len(f["recovery"]) >= 2, f
        text = format_deploy(DeploySnapshot(mode="error", recovery=f["recovery"], fault_title=title), False)
        assert f"{title}. To recover: (1) " in text and "Then press r." in text
    assert DeploySession._fault(ValueError("NaN")) == {}  # nothing to recover: n starts the next episode


def test_the_first_frame_may_take_longer_than_the_rest() -> None:
    """A camera starts up in its reading thread (a renderer and its GL context, a RealSense's first
    frames): the stand-in's first frame took over 2 s under load, so a first read used to be
    reported as a stalled camera."""

    class Slow(_StallingCamera):
        def read(self) -> CameraFrame:
            time.sleep(0.4 if self.reads in (0, 2) else 0.0)
            return super().read()

    cam = TimedCamera(Slow(), timeout=0.2, first_timeout=2.0)
    cam.read()  # 0.4 s: the first one, allowed
    cam.read()
    with pytest.raises(CameraStallError, match=r"within 0\.2 s"):
        cam.read()  # 0.4 s later on: a stall
    cam.release()
