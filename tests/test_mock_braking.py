"""The mock's stops brake like stopj: from the arm's own motion, at the program's deceleration.

Issue 16, section 3: on the MuJoCo backend a SIGKILLed client's arm took 144-210 ms to reach
|qd| < 1e-3 rad/s and about 500 ms to reach 1e-6, because the stand-in's PD servo crept to rest
after the program's stopj had ended on the command. The claim is now watchdog delay + braking at
the program's deceleration, and it is measured here on both backends.
"""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType, SimpleNamespace

import numpy as np
import pytest
from sgdapp.drivers.mock_ur import controller as controller_module
from sgdapp.drivers.mock_ur.backend import KinematicArm
from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController
from sgdapp.drivers.mock_ur.program import ProgramEmulator
from sgdapp.drivers.ur5e import urscript
from sgdapp.drivers.ur5e.urscript import Mode, ProgramConfig, ProgramState

pytestmark = pytest.mark.timeout(120)

DT = 0.002
SPEED = 0.3  # rad/s, the base joint's cruise speed in issue 16's measurement


def _cruise(prog: ProgramEmulator, q0: np.ndarray, cycles: int) -> tuple[np.ndarray, float]:
    """Servo the base joint at SPEED for `cycles`, the arm (observed) following exactly."""
    q, now = q0.copy(), 0.0
    v = np.array([SPEED, 0, 0, 0, 0, 0])
    for k in range(cycles):
        q = q + v * DT
        now = k * DT
        prog.observe(q, v)
        cmd = prog.step(k + 1, Mode.SERVO_JOINTS, q, lambda p, qn: qn, now)
        assert cmd.servoing and not cmd.braking
    return q, now


def test_watchdog_stopj_brakes_the_arms_measured_motion_at_the_programs_deceleration() -> None:
    """A physical servo still moves after its target went stale; stopj must brake that motion,
    not the command's (which the stale target had already stopped dead)."""
    cfg = ProgramConfig()
    q0 = np.zeros(6)
    prog = ProgramEmulator(cfg, q0)
    q_last, now = _cruise(prog, q0, 50)
    # The client is gone: the target stays, the arm still coasts at 0.2 rad/s (servo lag).
    arm_q = q_last + np.array([0.001, 0, 0, 0, 0, 0])
    arm_qd = np.array([0.2, 0, 0, 0, 0, 0])
    cmd = None
    while cmd is None or not cmd.braking:
        now += DT
        prog.observe(arm_q, arm_qd)
        cmd = prog.step(50, Mode.SERVO_JOINTS, q_last, lambda p, qn: qn, now)
    assert prog.state == ProgramState.HALT_WATCHDOG and cmd.qd is not None
    speeds = [float(cmd.qd[0])]
    assert speeds[0] == pytest.approx(0.2 - cfg.stop_deceleration * DT)
    assert cmd.q[0] == pytest.approx(arm_q[0] + speeds[0] * DT)  # from where the arm is
    while speeds[-1] > 0:
        now += DT
        cmd = prog.step(50, Mode.SERVO_JOINTS, q_last, lambda p, qn: qn, now)
        assert cmd.qd is not None
        speeds.append(float(cmd.qd[0]))
    np.testing.assert_allclose(-np.diff(speeds[:-1]), cfg.stop_deceleration * DT, rtol=1e-9)
    assert len(speeds) == pytest.approx(0.2 / (cfg.stop_deceleration * DT), abs=1)
    rest = cmd.q.copy()
    for _ in range(20):  # at rest it stays braking (held exactly), not handed back to the servo
        now += DT
        cmd = prog.step(50, Mode.SERVO_JOINTS, q_last, lambda p, qn: qn, now)
        assert cmd.braking and not np.any(cmd.qd)
        np.testing.assert_array_equal(cmd.q, rest)


def test_a_new_servo_target_ends_the_braking() -> None:
    prog = ProgramEmulator(ProgramConfig(), np.zeros(6))
    q, now = _cruise(prog, np.zeros(6), 10)
    cmd = prog.step(11, Mode.STOP, q, lambda p, qn: qn, now + DT)
    assert cmd.braking and prog.state == ProgramState.HALT_STOP
    prog.step(12, Mode.IDLE, q, lambda p, qn: qn, now + 2 * DT)  # re-arm
    cmd = prog.step(13, Mode.SERVO_JOINTS, cmd.q, lambda p, qn: qn, now + 3 * DT)
    assert cmd.servoing and not cmd.braking


class _Clock:
    """The controller module's clock, stepped one cycle per `_cycle()` so braking is exact."""

    def __init__(self) -> None:
        self.t = 1000.0

    def monotonic(self) -> float:
        return self.t


def _servo_register_cycle(mock: MockURController, clock: _Clock, seq: int, q: np.ndarray) -> None:
    regs = urscript.Registers()
    mock._inputs[f"input_int_register_{regs.seq}"] = seq
    mock._inputs[f"input_int_register_{regs.mode}"] = int(Mode.SERVO_JOINTS)
    for i, v in zip(regs.targets, q, strict=True):
        mock._inputs[f"input_double_register_{i}"] = float(v)
    clock.t += DT
    mock._cycle()


def test_dashboard_stop_brakes_at_the_programs_deceleration(monkeypatch: pytest.MonkeyPatch) -> None:
    """Stopping the program used to stop the arm dead within a cycle (an infinite deceleration)."""
    clock = _Clock()
    monkeypatch.setattr(controller_module, "time", SimpleNamespace(monotonic=clock.monotonic))
    mock = MockURController(KinematicArm(), MockConfig(ports=MockPorts.ephemeral(), powered=True))
    cfg = ProgramConfig(stop_deceleration=6.0)  # the uploaded program's own deceleration is used
    mock._start_program(urscript.render(cfg))
    q = mock.robot_state().q.copy()
    for k in range(1, 40):
        q = q + np.array([SPEED, 0, 0, 0, 0, 0]) * DT
        _servo_register_cycle(mock, clock, k, q)
    assert mock.robot_state().qd[0] == pytest.approx(SPEED)
    q_stop = mock.robot_state().q.copy()
    assert mock.dashboard_reply("stop") == "Stopped"
    speeds = []
    for _ in range(80):
        clock.t += DT
        mock._cycle()
        speeds.append(float(mock.robot_state().qd[0]))
    cycles_moving = sum(s > 0 for s in speeds)
    assert cycles_moving == pytest.approx(SPEED / (cfg.stop_deceleration * DT), abs=1)
    np.testing.assert_allclose(-np.diff(speeds[:cycles_moving]), cfg.stop_deceleration * DT, rtol=1e-6)
    travelled = mock.robot_state().q[0] - q_stop[0]
    assert travelled == pytest.approx(SPEED**2 / (2 * cfg.stop_deceleration), abs=SPEED * DT)


def test_sim_robot_follows_a_braking_trajectory_exactly_then_rests() -> None:
    mujoco = pytest.importorskip("mujoco")
    from sgdapp.sim.env import SimConfig, SimEnv

    env = SimEnv("pick-place", SimConfig(render=False))
    env.reset(0)
    robot = env.robot
    q = robot.state().q.copy()
    v = np.array([SPEED, 0.1, 0, 0, 0, 0])
    for i in range(300):
        q = q + v * min(1.0, i / 100) * DT
        robot.servo_joints(q)
        robot.sync()
    st = robot.state()
    q, v = st.q.copy(), st.qd.copy()  # braking starts from the arm's own motion
    decel = 15.0
    while np.any(v):
        speed = float(np.max(np.abs(v)))
        v = v * max(0.0, speed - decel * DT) / speed
        q = q + v * DT
        robot.brake_along(q, v)
        st = robot.sync()
        np.testing.assert_allclose(st.qd, v, atol=1e-12)
        np.testing.assert_allclose(st.q, q, atol=1e-12)
    tcp = st.tcp.copy()
    mujoco.mj_forward(env.model, env.data)  # the poses were updated with the joints
    np.testing.assert_allclose(robot.state().tcp, tcp, atol=1e-12)
    for _ in range(100):  # held at rest: no creep, no drift
        robot.brake_along(q, np.zeros(6))
        st = robot.sync()
        assert np.max(np.abs(st.qd)) == 0.0
        np.testing.assert_allclose(st.q, q, atol=1e-12)
    for _ in range(100):  # handed back to the servo at rest: it stays there
        robot.servo_joints(q)
        st = robot.sync()
    assert np.max(np.abs(st.qd)) < 1e-6
    np.testing.assert_allclose(st.q, q, atol=1e-6)
    with pytest.raises(Exception, match="finite"):
        robot.brake_along(np.full(6, np.nan), np.zeros(6))


@pytest.fixture
def stop_time() -> Iterator[ModuleType]:
    """benchmarks/stop_time.py, the measurement the docs quote, imported as a module."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "stop_time.py"
    spec = importlib.util.spec_from_file_location("stop_time", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["stop_time"] = module
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop("stop_time", None)


TOLERANCE = 0.015  # s: the watchdog's 2 ms cycle, the probe's 2 ms sample, scheduling on a busy machine


@pytest.mark.parametrize("backend", ["sim", "kinematic"])
def test_killed_clients_arm_at_rest_within_watchdog_plus_braking(stop_time: ModuleType, backend: str) -> None:
    """SIGKILL a client streaming the base joint at 0.3 rad/s, the mock in its own process, the
    state read by ur_rtde's RTDEReceiveInterface (our RTDEClient where it cannot run): the arm is
    at |qd| < 1e-3 and < 1e-6 rad/s within watchdog + v / stopj deceleration + 15 ms, and stays."""
    if backend == "sim":
        pytest.importorskip("mujoco")
    probe, trials = stop_time.run(backend, 3, SPEED, "auto")
    # A client starved at start-up may be killed before it cruises (0.19 rad/s at load 8, once 0 on
    # the kinematic arm): braking from less only ends sooner. Trials that never moved test nothing.
    moving = [t for t in trials if t.speed >= 0.5 * SPEED]
    assert moving, trials
    for t in trials:
        assert t.speed <= SPEED + 0.02
        assert t.bound == pytest.approx(0.1 + t.speed / 15.0, abs=0.002)  # watchdog + v / a, from v at the kill
        for threshold in (1e-3, 1e-6):
            assert t.rest[threshold] <= t.bound + TOLERANCE, (probe, threshold, t)
        assert t.drift < 1e-9
