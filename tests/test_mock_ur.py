"""The mock controller over real sockets: RTDE streaming, modes, faults, third-party clients."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from sgdapp.drivers.mock_ur.backend import KinematicArm
from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController, port_free
from sgdapp.drivers.ur5e import rtde_protocol as rp
from sgdapp.drivers.ur5e.rtde_client import RTDEClient, RTDEConfig, RTDEConnectionError, RTDEError

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def mock() -> MockURController:
    m = MockURController(KinematicArm(), MockConfig(ports=MockPorts.ephemeral())).start()
    yield m
    m.close()


def _client(m: MockURController, **kw: object) -> RTDEClient:
    c = RTDEClient(RTDEConfig(port=m.ports.rtde, **kw))  # type: ignore[arg-type]
    c.connect()
    return c


def test_stream_rate_and_state(mock: MockURController) -> None:
    c = _client(mock)
    try:
        assert c.controller_version[:2] == (5, 11)
        assert c.frequency == 500.0
        c.start()
        first, t0 = c.wait_for_update(), time.monotonic()
        time.sleep(0.5)
        last = c.wait_for_update()
        # Controller time runs at wall speed (500 cycles a second, minus any the mock loses on
        # a loaded machine) and advances in whole 2 ms cycles.
        assert (last.timestamp - first.timestamp) / (time.monotonic() - t0) > 0.5
        assert round(last.timestamp / 0.002) == pytest.approx(last.timestamp / 0.002, abs=1e-6)
        st = c.latest()
        np.testing.assert_allclose(st.actual_q, mock.robot_state().q, atol=1e-12)
        assert st.robot_mode == 3  # POWER_OFF at start, as a real controller after boot
        assert st.safety_mode == 1
        assert st.runtime_state == 1
    finally:
        c.close()


def test_cb3_version_gives_125_hz() -> None:
    m = MockURController(KinematicArm(), MockConfig(ports=MockPorts.ephemeral(), version=(3, 15, 7, 0))).start()
    try:
        c = _client(m)
        assert c.frequency == 125.0
        c.start()
        n0 = c.packets_received
        stamps = [c.wait_for_update().timestamp for _ in range(10)]
        time.sleep(0.4)
        assert c.packets_received - n0 < 10 + 0.5 * 125 * 1.3  # never faster than 125 Hz
        steps = np.diff(stamps) / 0.008
        np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
        assert np.all(steps > 1 - 1e-6)
        c.close()
    finally:
        m.close()


def test_unknown_output_and_held_inputs(mock: MockURController) -> None:
    c1 = _client(mock)
    c2 = _client(mock)
    try:
        c1.setup_inputs(["input_int_register_30"])
        with pytest.raises(RTDEError, match="in use"):
            c2.setup_inputs(["input_int_register_30"])
        with pytest.raises(RTDEError):
            c2.setup_inputs(["no_such_register"])
        # the same field may appear in another recipe of the same connection
        c1.setup_inputs(["input_int_register_30", "input_double_register_30"])
    finally:
        c1.close()
        c2.close()
    bad = RTDEClient(RTDEConfig(port=mock.ports.rtde, extra_outputs=("not_a_field",)))
    with pytest.raises(RTDEError, match="rejected output recipe"):
        bad.connect()


def _eventually(cond, timeout: float = 2.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


def test_modes_follow_dashboard(mock: MockURController) -> None:
    assert mock.dashboard_reply("robotmode") == "Robotmode: POWER_OFF"
    assert mock.dashboard_reply("power on") == "Powering on"
    _eventually(lambda: mock.dashboard_reply("robotmode") == "Robotmode: IDLE")
    assert mock.dashboard_reply("brake release") == "Brake releasing"
    _eventually(lambda: mock.dashboard_reply("robotmode") == "Robotmode: RUNNING")
    mock.config.protective_unlock_delay = 0.2
    mock.trigger_protective_stop()
    assert mock.dashboard_reply("safetymode") == "Safetymode: PROTECTIVE_STOP"
    assert mock.dashboard_reply("unlock protective stop").startswith("Cannot unlock")
    time.sleep(0.25)
    assert mock.dashboard_reply("unlock protective stop") == "Protective stop releasing"
    assert mock.dashboard_reply("safetymode") == "Safetymode: NORMAL"
    assert mock.dashboard_reply("power off") == "Powering off"
    assert mock.dashboard_reply("robotmode") == "Robotmode: POWER_OFF"
    assert mock.dashboard_reply("frobnicate") == "could not understand: 'frobnicate'"


def test_stalled_stream_and_dropped_connection(mock: MockURController) -> None:
    c = _client(mock, stream_timeout=0.3)
    c.start()
    mock.faults.stalled = True
    with pytest.raises(RTDEConnectionError, match=r"stall|no data|lost"):
        for _ in range(10):
            c.wait_for_update(timeout=0.5)
    c.close()
    mock.faults.stalled = False
    c = _client(mock)
    c.start()
    mock.drop_connections()
    with pytest.raises(RTDEConnectionError):
        for _ in range(100):
            c.wait_for_update(timeout=0.5)
    c.reconnect()  # backoff and re-negotiation
    assert c.wait_for_update().robot_mode == 3
    c.close()


def test_added_latency_delays_state(mock: MockURController) -> None:
    c = _client(mock)
    c.start()
    try:
        mock.faults.latency = 0.2
        time.sleep(0.3)
        ts = c.wait_for_update().timestamp
        now = (mock._tick + mock._lost_cycles) * mock.period
        assert 0.15 < now - ts < 0.6
    finally:
        mock.faults.latency = 0.0
        c.close()


def test_slow_reader_gets_skipped_not_queued(mock: MockURController) -> None:
    with socket.create_connection(("127.0.0.1", mock.ports.rtde), timeout=2) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        parser = rp.PacketParser()

        def request(pkt: bytes) -> rp.Packet:
            s.sendall(pkt)
            while True:
                got = parser.feed(s.recv(65536))
                if got:
                    return got[0]

        assert request(rp.pack_version_request()).payload == b"\x01"
        request(rp.pack_setup_outputs(500.0, ["timestamp"] + [n for n, t in rp.OUTPUT_TYPES.items()
                                                                 if t == "VECTOR6D"]))
        request(rp.pack_packet(rp.CONTROL_PACKAGE_START))
        time.sleep(1.0)  # do not read: the controller must skip, not queue a backlog
        conn = next(iter(mock._rtde_conns.values()))
        assert conn.skipped > 0


UR_RTDE_CLIENT = r"""
import json, sys, time, rtde_receive, dashboard_client
d = dashboard_client.DashboardClient("127.0.0.1", int(sys.argv[1]))
d.connect()
out = {"robotmode": d.robotmode(), "safetymode": d.safetymode(), "remote": d.isInRemoteControl(),
       "version": d.polyscopeVersion(), "running": d.running()}
r = rtde_receive.RTDEReceiveInterface("127.0.0.1")
time.sleep(0.3)
out.update(q=r.getActualQ(), robot_mode=r.getRobotMode(), safety_mode=r.getSafetyMode(),
           connected=r.isConnected(), tcp=r.getActualTCPPose())
r.disconnect()
d.disconnect()
print(json.dumps(out))
"""


def test_ur_rtde_package_reads_our_mock() -> None:
    pytest.importorskip("rtde_receive")
    pytest.importorskip("dashboard_client")
    # ur-rtde's RTDEReceiveInterface has no port argument: it always dials 30004.
    if not port_free(30004):
        pytest.skip("port 30004 is busy; ur-rtde's RTDEReceiveInterface cannot use another port")
    try:  # the MuJoCo stand-in when it is installed, else the kinematic arm
        from sgdapp.sim.env import SimConfig, SimEnv

        env = SimEnv("pick-place", SimConfig(render=False))
        env.reset(0)
        arm, ik = env.robot, env.kinematics.ik
    except ImportError:
        arm, ik = KinematicArm(), None
    m = MockURController(arm, MockConfig(ports=MockPorts(30004, 0, 0, 0, 0, 0), powered=True), ik=ik)
    try:
        m.start()
    except OSError as exc:
        pytest.skip(f"port 30004 taken meanwhile: {exc}")
    try:
        # ur-rtde holds the GIL while it connects, so it must run in another process.
        proc = subprocess.run([sys.executable, "-c", UR_RTDE_CLIENT, str(m.ports.dashboard)],
                              capture_output=True, text=True, timeout=30)
        assert proc.returncode == 0, proc.stderr
        out = json.loads(proc.stdout.strip().splitlines()[-1])
        np.testing.assert_allclose(out["q"], m.robot_state().q, atol=1e-12)
        np.testing.assert_allclose(out["tcp"][:3], m.robot_state().tcp[:3, 3], atol=1e-9)
        assert out["robot_mode"] == 7 and out["safety_mode"] == 1 and out["connected"]
        assert out["robotmode"] == "Robotmode: RUNNING"
        assert out["safetymode"] == "Safetymode: NORMAL"
        assert out["remote"] is True and out["running"] is False
    finally:
        m.close()


def test_close_pauses_the_stream_and_types_are_exact(mock: MockURController) -> None:
    seen: list[int] = []
    handle = mock._handle_rtde

    def spy(conn, pkt):  # record what the client sends, then handle it as usual
        seen.append(pkt.ptype)
        return handle(conn, pkt)

    mock._handle_rtde = spy
    c = _client(mock)
    c.start()
    assert c._output_recipe.types[:3] == ("DOUBLE", "VECTOR6D", "VECTOR6D")
    c.close()
    _eventually(lambda: rp.CONTROL_PACKAGE_PAUSE in seen)
    assert seen[:2] == [rp.REQUEST_PROTOCOL_VERSION, rp.GET_URCONTROL_VERSION]
    with socket.create_connection(("127.0.0.1", mock.ports.rtde), timeout=2) as s:
        s.sendall(rp.pack_version_request() + rp.pack_setup_outputs(500.0, ["actual_q", "nope", "runtime_state", ""]))
        parser, got = rp.PacketParser(), []
        while len(got) < 2:
            got += parser.feed(s.recv(4096))
        assert rp.unpack_setup_reply(got[1].payload) == (0, ["VECTOR6D", "NOT_FOUND", "UINT32"])


class _RawSession:
    """An RTDE session driven packet by packet with our protocol code (no client library)."""

    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.parser = rp.PacketParser()
        self.outputs: dict[int, rp.Recipe] = {}
        self.inputs: dict[int, rp.Recipe] = {}
        self.latest: dict[int, dict[str, object]] = {}
        assert self.request(rp.pack_version_request()).payload == b"\x01"

    def _next(self) -> rp.Packet:
        while True:
            for pkt in self.parser.feed(self.sock.recv(65536)):
                if pkt.ptype == rp.DATA_PACKAGE:
                    rid = pkt.payload[0]
                    self.latest[rid] = self.outputs[rid].unpack(pkt.payload)
                else:
                    return pkt

    def request(self, packet: bytes) -> rp.Packet:
        self.sock.sendall(packet)
        return self._next()

    def setup_outputs(self, names: list[str], frequency: float = 500.0) -> tuple[int, list[str]]:
        rid, types = rp.unpack_setup_reply(self.request(rp.pack_setup_outputs(frequency, names)).payload)
        if rid:
            self.outputs[rid] = rp.Recipe(rid, tuple(names), tuple(types))
        return rid, types

    def setup_inputs(self, names: list[str]) -> tuple[int, list[str]]:
        rid, types = rp.unpack_setup_reply(self.request(rp.pack_setup_inputs(names)).payload)
        if rid:
            self.inputs[rid] = rp.Recipe(rid, tuple(names), tuple(types))
        return rid, types

    def start(self) -> None:
        assert self.request(rp.pack_packet(rp.CONTROL_PACKAGE_START)).payload == b"\x01"

    def send(self, rid: int, values: dict[str, object]) -> None:
        self.sock.sendall(rp.pack_data(self.inputs[rid], values))

    def fresh(self, rid: int, timeout: float = 2.0) -> dict[str, object]:
        """The first data package of output recipe `rid` that arrives from now on."""
        self.sock.settimeout(timeout)
        self.latest.pop(rid, None)
        deadline = time.monotonic() + timeout
        while rid not in self.latest:
            assert time.monotonic() < deadline, f"no data for recipe {rid}"
            for pkt in self.parser.feed(self.sock.recv(65536)):
                if pkt.ptype == rp.DATA_PACKAGE:
                    r = pkt.payload[0]
                    self.latest[r] = self.outputs[r].unpack(pkt.payload)
        return self.latest[rid]

    def close(self) -> None:
        self.sock.close()


# e-Series 5.x fields the mock lacked before issue 16 (with their official types).
LATER_OUTPUTS = {
    "joint_position_deviation_ratio": "DOUBLE", "tcp_offset": "VECTOR6D",
    "actual_configurable_digital_input_bits": "UINT64", "actual_configurable_digital_output_bits": "UINT64",
    "encoder0_raw": "INT32", "encoder1_raw": "INT32", "collision_detection_ratio": "DOUBLE",
    "time_scale_source": "INT32", "actual_TCP_acceleration": "VECTOR6D", "target_TCP_acceleration": "VECTOR6D",
    "target_execution_time": "DOUBLE", "actual_robot_energy_consumed": "DOUBLE",
    "actual_robot_braking_energy_dissipated": "DOUBLE", "wrench_calc_from_currents": "VECTOR6D",
    "target_gravity": "VECTOR3D", "target_base_acceleration": "VECTOR6D", "target_base_wrench": "VECTOR6D",
    "control_step": "UINT64",
}
LATER_INPUTS = {
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "external_force_torque": "VECTOR6D",
}


def test_every_published_field_is_accepted(mock: MockURController) -> None:
    s = _RawSession(mock.ports.rtde)
    try:
        names = list(LATER_OUTPUTS)
        rid, types = s.setup_outputs(names)
        assert rid == 1 and types == list(LATER_OUTPUTS.values())
        in_rid, in_types = s.setup_inputs(list(LATER_INPUTS))
        assert in_rid == 1 and in_types == list(LATER_INPUTS.values())
        s.start()
        s.send(in_rid, {"standard_analog_output_mask": 0, "standard_analog_output_type": 0,
                        "standard_analog_output_0": 0.0, "standard_analog_output_1": 0.0,
                        "external_force_torque": (1.0, 2.0, 3.0, 0.0, 0.0, 0.0)})
        first = s.fresh(rid)
        later = s.fresh(rid)
        assert later["target_gravity"] == (0.0, 0.0, -9.82)
        assert later["tcp_offset"] == (0.0,) * 6  # the TCP at the flange, as the kinematic arm has it
        assert 0.0 <= later["joint_position_deviation_ratio"] <= 1.0  # type: ignore[operator]
        assert later["control_step"] > first["control_step"]  # type: ignore[operator]
        # Every other field too, in recipes within the controller's 2048-byte limit on names.
        chunk: list[str] = []
        for name in sorted(rp.OUTPUT_TYPES):
            if len(",".join([*chunk, name])) > 2048:
                rid, types = s.setup_outputs(chunk, frequency=10.0)
                assert rid and rp.NOT_FOUND not in types
                chunk = []
            chunk.append(name)
        assert s.setup_outputs(chunk, frequency=10.0)[0]
    finally:
        s.close()


def test_inputs_drive_the_outputs_under_their_masks(mock: MockURController) -> None:
    s = _RawSession(mock.ports.rtde)
    try:
        out, _ = s.setup_outputs(["actual_digital_output_bits", "actual_configurable_digital_output_bits",
                                  "standard_analog_output0", "standard_analog_output1", "analog_io_types"])
        dig, _ = s.setup_inputs(["standard_digital_output_mask", "standard_digital_output",
                                 "configurable_digital_output_mask", "configurable_digital_output",
                                 "tool_digital_output_mask", "tool_digital_output"])
        ana, _ = s.setup_inputs(list(LATER_INPUTS)[:4])
        s.start()
        s.send(dig, {"standard_digital_output_mask": 0b0110, "standard_digital_output": 0b1111,
                     "configurable_digital_output_mask": 0b1, "configurable_digital_output": 0b1,
                     "tool_digital_output_mask": 0b10, "tool_digital_output": 0b10})
        # output 0 in the voltage domain at half scale, output 1 in the current domain at a quarter
        s.send(ana, {"standard_analog_output_mask": 0b11, "standard_analog_output_type": 0b01,
                     "standard_analog_output_0": 0.5, "standard_analog_output_1": 0.25})
        time.sleep(0.05)
        got = s.fresh(out)
        assert got["actual_digital_output_bits"] == 0b0110 | (0b1 << 8) | (0b10 << 16)
        assert got["actual_configurable_digital_output_bits"] == 0b1
        assert got["standard_analog_output0"] == pytest.approx(5.0)  # volts
        assert got["standard_analog_output1"] == pytest.approx(0.008)  # amperes, 4-20 mA
        assert got["analog_io_types"] & 0b1100 == 0b0100
        # Pins outside the mask keep their state: clear pin 1 only.
        s.send(dig, {"standard_digital_output_mask": 0b0010, "standard_digital_output": 0,
                     "configurable_digital_output_mask": 0, "configurable_digital_output": 0xFF,
                     "tool_digital_output_mask": 0, "tool_digital_output": 0})
        s.send(ana, {"standard_analog_output_mask": 0b10, "standard_analog_output_type": 0b11,
                     "standard_analog_output_0": 0.0, "standard_analog_output_1": 1.0})
        time.sleep(0.05)
        got = s.fresh(out)
        assert got["actual_digital_output_bits"] == 0b0100 | (0b1 << 8) | (0b10 << 16)
        assert got["standard_analog_output0"] == pytest.approx(5.0)  # not in the mask: unchanged
        assert got["standard_analog_output1"] == pytest.approx(10.0)  # now voltage, full scale
    finally:
        s.close()


def test_the_256th_recipe_is_refused_and_other_clients_keep_their_stream(mock: MockURController) -> None:
    greedy = _RawSession(mock.ports.rtde)
    other = _RawSession(mock.ports.rtde)  # connected after: streamed to after the greedy one each cycle
    try:
        assert greedy.setup_outputs(["timestamp"])[0] == 1
        for i in range(2, 256):  # ids are one byte, 0 means refused: 255 fit
            assert greedy.setup_outputs(["timestamp"], frequency=1.0)[0] == i
        rid, types = greedy.setup_outputs(["actual_q", "timestamp"])
        assert rid == 0 and types == ["VECTOR6D", "DOUBLE"]  # refused, as a controller does
        assert greedy.setup_inputs(["input_int_register_40"])[0] == 1
        greedy.start()
        o = other.setup_outputs(["timestamp"])[0]
        other.start()
        t0 = other.fresh(o)["timestamp"]
        time.sleep(0.1)
        assert other.fresh(o)["timestamp"] > t0  # type: ignore[operator]
        assert greedy.fresh(1)["timestamp"] > t0  # type: ignore[operator]
        conn = mock._rtde_conns[min(mock._rtde_conns)]
        assert len(conn.outputs) == 255 and max(conn.outputs) == 255
    finally:
        greedy.close()
        other.close()


UR_RTDE_IO_CLIENT = r"""
import json, time, rtde_io, rtde_receive
io = rtde_io.RTDEIOInterface("127.0.0.1")
r = rtde_receive.RTDEReceiveInterface("127.0.0.1")
ok = [io.setStandardDigitalOut(1, True), io.setConfigurableDigitalOut(2, True), io.setToolDigitalOut(0, True),
      io.setAnalogOutputVoltage(0, 0.5), io.setAnalogOutputCurrent(1, 0.25)]
time.sleep(0.3)
out = {"ok": ok, "bits": r.getActualDigitalOutputBits(), "a0": r.getStandardAnalogOutput0(),
       "a1": r.getStandardAnalogOutput1()}
io.setStandardDigitalOut(1, False)
time.sleep(0.3)
out["bits_after"] = r.getActualDigitalOutputBits()
io.disconnect()
r.disconnect()
print(json.dumps(out))
"""


def test_ur_rtde_io_interface_sets_outputs_on_our_mock() -> None:
    pytest.importorskip("rtde_io")
    if not port_free(30004):
        pytest.skip("port 30004 is busy; ur-rtde's interfaces cannot use another port")
    m = MockURController(KinematicArm(), MockConfig(ports=MockPorts(30004, 0, 0, 0, 0, 0), powered=True))
    try:
        m.start()
    except OSError as exc:
        pytest.skip(f"port 30004 taken meanwhile: {exc}")
    try:
        # Before issue 16 the analog recipe came back NOT_FOUND, ur-rtde's recipe ids lost step
        # with the mock's, and the client aborted (SIGABRT) on the dropped connection.
        proc = subprocess.run([sys.executable, "-c", UR_RTDE_IO_CLIENT],
                              capture_output=True, text=True, timeout=40)
        assert proc.returncode == 0, proc.stderr[-2000:]
        out = json.loads(proc.stdout.strip().splitlines()[-1])
        assert out["ok"] == [True] * 5
        assert out["bits"] == (1 << 1) | (1 << (8 + 2)) | (1 << 16)
        assert out["bits_after"] == (1 << (8 + 2)) | (1 << 16)
        assert out["a0"] == pytest.approx(5.0)
        assert out["a1"] == pytest.approx(0.008)
    finally:
        m.close()


UR_RTDE_DASHBOARD_CLIENT = r"""
import json, sys, dashboard_client
d = dashboard_client.DashboardClient("127.0.0.1", int(sys.argv[1]))
d.connect()
out = {"saved_none": d.isProgramSaved()}
d.loadURP("pick.urp")
out["saved"] = d.isProgramSaved()
d.disconnect()
print(json.dumps(out))
"""


def test_ur_rtde_dashboard_reads_is_program_saved(mock: MockURController) -> None:
    pytest.importorskip("dashboard_client")
    proc = subprocess.run([sys.executable, "-c", UR_RTDE_DASHBOARD_CLIENT, str(mock.ports.dashboard)],
                          capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out == {"saved_none": False, "saved": True}  # before: False after loading ("true ...")
    assert mock.dashboard_reply("isProgramSaved") == "True pick.urp"
