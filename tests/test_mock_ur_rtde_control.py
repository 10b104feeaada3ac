"""The mock runs ur_rtde's control script: RTDEControlInterface against it, and the emulation alone."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from sgdapp.drivers.mock_ur.backend import KinematicArm
from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController, port_free
from sgdapp.drivers.mock_ur.ur_rtde_control import DONE, READY, Cmd, UrRtdeControl, recognise, trapezoid
from sgdapp.drivers.ur5e import dh as ur5e_dh

pytestmark = pytest.mark.timeout(120)

# ur_rtde dials RTDE 30004, the dashboard 29999 and the real-time port 30003 for its script.
UR_PORTS = MockPorts(30004, 29999, 30001, 30002, 30003, 0)

UR_RTDE_CONTROL_CLIENT = r"""
import json, time, rtde_control, rtde_receive
c = rtde_control.RTDEControlInterface("127.0.0.1")
r = rtde_receive.RTDEReceiveInterface("127.0.0.1")
out = {"running": c.isProgramRunning()}
q0 = r.getActualQ()
q1 = list(q0); q1[0] += 0.2
t0 = time.monotonic(); c.moveJ(q1, 1.0, 2.0); out["movej_s"] = time.monotonic() - t0
out["after_movej"] = r.getActualQ()
p0 = r.getActualTCPPose(); p1 = list(p0); p1[2] -= 0.05
c.moveL(p1, 0.25, 1.0)
out["pose_before_movel"], out["after_movel"] = p0, r.getActualTCPPose()
q2 = r.getActualQ()
for i in range(100):
    t = c.initPeriod(); q = list(q2); q[1] += 0.001 * i; c.servoJ(q, 0.0, 0.0, 0.002, 0.1, 300); c.waitPeriod(t)
c.servoStop(); time.sleep(0.1)
out["servo_start"], out["after_servo"] = q2, r.getActualQ()
c.speedJ([0.1, 0, 0, 0, 0, 0], 0.5, 0.002); time.sleep(0.5); c.speedStop(); time.sleep(0.1)
out["speed_start"], out["after_speed"], out["qd_after_speed"] = out["after_servo"], r.getActualQ(), r.getActualQd()
c.moveJ(q1, 1.0, 2.0, True); time.sleep(0.05); c.stopJ(2.0); time.sleep(0.1)
out["qd_after_stopj"] = r.getActualQd()
c.stopScript(); time.sleep(0.2)
out["running_after_stop_script"] = c.isProgramRunning()
c.reuploadScript(); t0 = time.monotonic()
while not c.isProgramRunning() and time.monotonic() - t0 < 3: time.sleep(0.01)
out["running_after_reupload"] = c.isProgramRunning()
out["watchdog_set"] = c.setWatchdog(10.0)
for _ in range(20):
    c.kickWatchdog(); time.sleep(0.02)
out["running_while_kicked"] = c.isProgramRunning()
time.sleep(0.5)
out["running_after_silence"], out["qd_after_watchdog"] = c.isProgramRunning(), r.getActualQd()
r.disconnect(); c.disconnect()
print(json.dumps(out))
"""


def test_ur_rtde_control_interface_drives_the_mock() -> None:
    pytest.importorskip("rtde_control")
    if not all(port_free(port) for port in UR_PORTS.__dict__.values() if port):
        pytest.skip("ur-rtde's fixed ports (30001-30004, 29999) are busy")
    m = MockURController(KinematicArm(), MockConfig(ports=UR_PORTS, powered=True))
    try:
        m.start()
    except OSError as exc:
        pytest.skip(f"a fixed port was taken meanwhile: {exc}")
    try:
        # Before: the mock ran no foreign script, and the constructor timed out after 5 s.
        proc = subprocess.run([sys.executable, "-c", UR_RTDE_CONTROL_CLIENT], capture_output=True, text=True,
                              timeout=90)
        assert proc.returncode == 0, proc.stderr[-2000:]
        out = json.loads(proc.stdout.strip().splitlines()[-1])
    finally:
        m.close()
    assert out["running"]
    q1 = np.array(out["after_movej"])
    # The receive stream may be a cycle or two (2 ms each) behind the move's end when the machine is loaded
    # (0.19998 seen at a load of 5 on two cores, 4 ms of the final braking): 1e-4 rad still tells
    # a finished move from any other outcome.
    assert q1[0] == pytest.approx(0.2, abs=1e-4)
    assert out["movej_s"] > 0.5  # blocked for the move: a triangle profile of 0.63 s at 2 rad/s^2
    p0, p1 = np.array(out["pose_before_movel"]), np.array(out["after_movel"])
    np.testing.assert_allclose(p1[:3] - p0[:3], [0.0, 0.0, -0.05], atol=1e-4)
    servo = np.array(out["after_servo"]) - np.array(out["servo_start"])
    # Followed the stream to its last target, 0.099 rad, then braked at servoStop. The mock takes its
    # speed from the last cycle's step, so on a loaded machine two targets landing in one 2 ms cycle
    # make it brake from about 1 rad/s, which takes 0.05 rad more at servoStop's 10 rad/s^2 (0.148
    # seen with a training beside the suite). A stream not followed stops short of 0.08.
    assert 0.08 <= servo[1] <= 0.099 + 0.07
    speed = np.array(out["after_speed"]) - np.array(out["speed_start"])
    assert 0.01 < speed[0] < 0.07 and np.allclose(out["qd_after_speed"], 0.0, atol=1e-9)
    assert np.allclose(out["qd_after_stopj"], 0.0, atol=1e-9)
    assert not out["running_after_stop_script"] and out["running_after_reupload"]
    assert out["watchdog_set"] and out["running_while_kicked"]
    assert not out["running_after_silence"] and np.allclose(out["qd_after_watchdog"], 0.0, atol=1e-9)


# -- the emulation without a client --------------------------------------------------------------

SCRIPT = "def rtde_control():\n    global reg_offset_int = 24\n    textmsg(\"RTDE Control Script Loaded\")\nend\n"


def _regs(offset: int = 0, cmd: int = 0, floats: list[float] | None = None, ints: list[int] | None = None
          ) -> dict[str, object]:
    regs: dict[str, object] = {f"input_int_register_{i}": 0 for i in range(48)}
    regs.update({f"input_double_register_{i}": 0.0 for i in range(48)})
    regs[f"input_int_register_{offset}"] = cmd
    for i, v in enumerate(floats or []):
        regs[f"input_double_register_{offset + i}"] = v
    for i, v in enumerate(ints or []):
        regs[f"input_int_register_{offset + 1 + i}"] = v
    return regs


def test_recognises_the_script_and_its_register_offset() -> None:
    assert recognise(SCRIPT) == 24
    assert recognise(SCRIPT.replace("24", "0")) == 0
    assert recognise("def other():\n  textmsg(\"RTDE Control Script\")\nend\n") is None


def test_trapezoid_reaches_the_distance_within_its_limits() -> None:
    assert trapezoid(1.0, 1.0, 2.0, 10.0) == (1.0, True)
    assert trapezoid(1.0, 1.0, 2.0, 0.25) == (pytest.approx(0.0625), False)  # accelerating
    total = 1.0 / 1.0 + 1.0 / 2.0  # cruise + the two ramps of a trapezoid
    assert trapezoid(1.0, 1.0, 2.0, total - 1e-3)[1] is False
    assert trapezoid(1.0, 1.0, 2.0, total + 1e-9)[1] is True


def test_a_synchronous_movej_reports_done_only_at_the_end() -> None:
    q0 = np.zeros(6)
    prog = UrRtdeControl(0, q0, lambda T, q: ur5e_dh.ik(T, q))
    tcp = ur5e_dh.fk(q0)
    target = [0.1, 0, 0, 0, 0, 0, 1.0, 2.0]
    t, q = 0.0, q0
    states = []
    for _ in range(400):
        t += 0.002
        q = prog.step(_regs(0, Cmd.MOVEJ, target), t, t, tcp)
        states.append(prog.state)
    assert q[0] == pytest.approx(0.1)
    first_done = states.index(DONE)
    assert first_done * 0.002 >= 2 * np.sqrt(0.1 / 2.0) - 0.01  # 0.45 s: never reaches 1 rad/s
    assert all(s == READY for s in states[:first_done])
    prog.step(_regs(0, Cmd.NONE), t + 0.002, t, tcp)
    assert prog.state == READY


def test_watchdog_stops_the_program_and_brakes() -> None:
    prog = UrRtdeControl(24, np.zeros(6), lambda T, q: ur5e_dh.ik(T, q))
    tcp = ur5e_dh.fk(np.zeros(6))
    prog.step(_regs(24, Cmd.WATCHDOG, [10.0]), 0.002, 0.002, tcp)
    for i in range(50):  # speedj, written every cycle
        now = 0.004 + 0.002 * i
        prog.step(_regs(24, Cmd.SPEEDJ, [0.5, 0, 0, 0, 0, 0, 5.0]), now, now, tcp)
    assert not prog.finished
    now, last = 0.104, 0.102
    while now < last + 0.1:  # silent for less than the period: still running
        prog.step(_regs(24, Cmd.SPEEDJ, [0.5, 0, 0, 0, 0, 0, 5.0]), now, last, tcp)
        now += 0.002
    assert not prog.finished
    prog.step(_regs(24, Cmd.SPEEDJ), now + 0.004, last, tcp)
    assert prog.finished and "watchdog" in prog.why
    moving = prog.step(_regs(24), now + 0.006, last, tcp)
    for i in range(200):  # 0.5 rad/s braked at 4 rad/s^2: at rest within 0.13 s
        q = prog.step(_regs(24), now + 0.008 + 0.002 * i, last, tcp)
    assert q[0] > moving[0]
    np.testing.assert_array_equal(prog.step(_regs(24), now + 0.5, last, tcp), q)


def test_unknown_commands_end_the_script_instead_of_answering_zeros() -> None:
    prog = UrRtdeControl(0, np.zeros(6), lambda T, q: ur5e_dh.ik(T, q))
    prog.step(_regs(0, 30), 0.002, 0.002, ur5e_dh.fk(np.zeros(6)))  # get_inverse_kin: not emulated
    assert prog.finished and "30" in prog.why
