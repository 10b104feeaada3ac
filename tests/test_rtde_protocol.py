"""RTDE framing and recipes, and the parsers under malformed input (property-based)."""

from __future__ import annotations

import contextlib
import socket
import struct
import threading

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sgdapp.drivers.mock_ur.backend import KinematicArm
from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController
from sgdapp.drivers.ur5e import rtde_protocol as rp
from sgdapp.drivers.ur5e.rtde_client import RTDEClient, RTDEConfig, RTDEError

pytestmark = pytest.mark.timeout(60)


def test_recipe_round_trip_all_types() -> None:
    names = ("a", "b", "c", "d", "e", "f", "g", "h", "i", "j")
    types = ("BOOL", "UINT8", "UINT32", "UINT64", "INT32", "DOUBLE", "VECTOR3D", "VECTOR6D",
             "VECTOR6INT32", "VECTOR6UINT32")
    values = {"a": True, "b": 200, "c": 2**32 - 1, "d": 2**64 - 1, "e": -5, "f": 1.5,
              "g": (1.0, 2.0, 3.0), "h": tuple(float(i) for i in range(6)), "i": (-1,) * 6, "j": (7,) * 6}
    recipe = rp.Recipe(3, names, types)
    packet = rp.pack_data(recipe, values)
    (pkt,) = rp.PacketParser().feed(packet)
    assert pkt.ptype == rp.DATA_PACKAGE
    assert recipe.unpack(pkt.payload) == values


def test_recipe_ids_fit_one_byte() -> None:
    """A 256th id used to be masked to 0 (the "refused" answer) and then fail every pack."""
    rp.Recipe(rp.MAX_RECIPE_ID, ("t",), ("DOUBLE",))
    for bad in (256, -1):
        with pytest.raises(rp.RTDEProtocolError, match="one byte"):
            rp.Recipe(bad, ("t",), ("DOUBLE",))
        with pytest.raises(rp.RTDEProtocolError, match="one byte"):
            rp.pack_setup_reply(rp.CONTROL_PACKAGE_SETUP_OUTPUTS, bad, ["DOUBLE"])


def test_parser_reassembles_split_packets() -> None:
    data = rp.pack_text_message("hello", "src", rp.LEVEL_WARNING) + rp.pack_version_request()
    parser = rp.PacketParser()
    got = []
    for i in range(len(data)):
        got += parser.feed(data[i:i + 1])
    assert [p.ptype for p in got] == [rp.TEXT_MESSAGE, rp.REQUEST_PROTOCOL_VERSION]
    assert rp.unpack_text_message(got[0].payload) == ("hello", "src", rp.LEVEL_WARNING)


def test_names_ignore_trailing_comma() -> None:
    assert rp.split_names(b"actual_q,timestamp,") == ["actual_q", "timestamp"]


def test_official_types() -> None:
    assert rp.OUTPUT_TYPES["actual_q"] == "VECTOR6D"
    assert rp.OUTPUT_TYPES["robot_mode"] == "INT32"
    assert rp.OUTPUT_TYPES["runtime_state"] == "UINT32"
    assert rp.OUTPUT_TYPES["actual_digital_input_bits"] == "UINT64"
    assert rp.OUTPUT_TYPES["joint_mode"] == "VECTOR6INT32"
    assert rp.INPUT_TYPES["input_double_register_30"] == "DOUBLE"


@given(st.binary(max_size=300))
@settings(max_examples=300, deadline=None)
def test_parser_raises_only_protocol_errors(data: bytes) -> None:
    parser = rp.PacketParser()
    recipe = rp.Recipe(1, ("x", "y"), ("DOUBLE", "VECTOR6D"))
    try:
        for pkt in parser.feed(data):
            for fn in (rp.unpack_text_message, rp.unpack_controller_version, rp.unpack_version_request,
                       rp.unpack_setup_reply, rp.unpack_setup_outputs_request, recipe.unpack):
                with contextlib.suppress(rp.RTDEProtocolError):
                    fn(pkt.payload)
    except rp.RTDEProtocolError:
        pass


@given(st.integers(0, 2), st.binary(max_size=64))
@settings(max_examples=200, deadline=None)
def test_wrongly_typed_data_package(offset: int, junk: bytes) -> None:
    recipe = rp.Recipe(1, ("q", "mode"), ("VECTOR6D", "INT32"))
    payload = bytes([1 + offset]) + junk
    if offset == 0 and len(junk) == recipe.struct.size:
        recipe.unpack(payload)
        return
    with pytest.raises(rp.RTDEProtocolError):
        recipe.unpack(payload)


@pytest.fixture(scope="module")
def mock() -> MockURController:
    m = MockURController(KinematicArm(), MockConfig(ports=MockPorts.ephemeral(), powered=True)).start()
    yield m
    m.close()


def _session_ok(port: int) -> None:
    """A fresh well-formed session still works (the server survived)."""
    with socket.create_connection(("127.0.0.1", port), timeout=2) as s:
        s.sendall(rp.pack_version_request())
        (pkt,) = rp.PacketParser().feed(s.recv(16))
        assert pkt.payload == b"\x01"


valid_prefix = st.sampled_from([b"", rp.pack_version_request(), rp.pack_setup_inputs(["input_int_register_30"])])


@given(valid_prefix, st.binary(min_size=1, max_size=200))
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_mock_server_closes_cleanly_on_garbage(mock: MockURController, prefix: bytes, junk: bytes) -> None:
    port = mock.ports.rtde
    with socket.create_connection(("127.0.0.1", port), timeout=2) as s:
        s.sendall(prefix + junk)
        s.settimeout(0.3)
        try:
            while s.recv(4096):
                pass
        except (TimeoutError, ConnectionResetError):
            pass
    _session_ok(port)


def _garbage_server(replies: list[bytes]) -> tuple[socket.socket, threading.Thread]:
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def run() -> None:
        c, _ = srv.accept()
        with c:
            for r in replies:
                c.recv(4096)
                c.sendall(r)
            c.recv(4096)

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return srv, t


@given(st.binary(min_size=1, max_size=40))
@settings(max_examples=25, deadline=None)
def test_client_raises_rtde_error_on_garbage_reply(junk: bytes) -> None:
    srv, t = _garbage_server([junk])
    client = RTDEClient(RTDEConfig(port=srv.getsockname()[1], reply_timeout=0.3))
    try:
        with pytest.raises(RTDEError):
            client.connect()
        assert client._sock is None  # closed cleanly
    finally:
        srv.close()
        t.join(timeout=2)


def test_client_refuses_unsupported_version() -> None:
    srv, t = _garbage_server([rp.pack_packet(rp.REQUEST_PROTOCOL_VERSION, b"\x01"),
                              rp.pack_packet(rp.GET_URCONTROL_VERSION, struct.pack(">IIII", 2, 0, 0, 0))])
    client = RTDEClient(RTDEConfig(port=srv.getsockname()[1], reply_timeout=1.0))
    try:
        with pytest.raises(RTDEError, match=r"unsupported controller version 2\.0\.0\.0"):
            client.connect()
    finally:
        srv.close()
        t.join(timeout=2)


def test_client_refused_protocol_version() -> None:
    srv, t = _garbage_server([rp.pack_packet(rp.REQUEST_PROTOCOL_VERSION, b"\x00")])
    client = RTDEClient(RTDEConfig(port=srv.getsockname()[1], reply_timeout=1.0))
    try:
        with pytest.raises(RTDEError, match="refused RTDE protocol version 2"):
            client.connect()
    finally:
        srv.close()
        t.join(timeout=2)


def _streaming_server(junk: bytes) -> tuple[socket.socket, threading.Thread]:
    """A well-behaved controller until streaming starts, then `junk` instead of data packages."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)

    def run() -> None:
        c, _ = srv.accept()
        parser = rp.PacketParser()
        with c:
            c.settimeout(3)
            try:
                while True:
                    data = c.recv(4096)
                    if not data:
                        return
                    for pkt in parser.feed(data):
                        if pkt.ptype == rp.REQUEST_PROTOCOL_VERSION:
                            c.sendall(rp.pack_packet(pkt.ptype, b"\x01"))
                        elif pkt.ptype == rp.GET_URCONTROL_VERSION:
                            c.sendall(rp.pack_controller_version(5, 11, 1, 0))
                        elif pkt.ptype == rp.CONTROL_PACKAGE_SETUP_OUTPUTS:
                            _, names = rp.unpack_setup_outputs_request(pkt.payload)
                            c.sendall(rp.pack_setup_reply(pkt.ptype, 1, [rp.OUTPUT_TYPES[n] for n in names]))
                        elif pkt.ptype == rp.CONTROL_PACKAGE_START:
                            c.sendall(rp.pack_packet(pkt.ptype, b"\x01") + junk)
            except OSError:
                return

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return srv, t


@given(st.binary(min_size=3, max_size=120))
@settings(max_examples=25, deadline=None)
def test_client_stream_garbage_fails_cleanly(junk: bytes) -> None:
    srv, t = _streaming_server(junk)
    client = RTDEClient(RTDEConfig(port=srv.getsockname()[1], reply_timeout=1.0, stream_timeout=0.3))
    try:
        client.connect()
        with pytest.raises(RTDEError):
            client.start()  # waits for a first state package, which never comes intact
            for _ in range(5):
                client.wait_for_update(timeout=0.3)
    finally:
        client.close()
        assert client._sock is None
        srv.close()
        t.join(timeout=3)


@pytest.mark.parametrize("bad", [
    b"\x00\x01V",  # size smaller than the header
    b"\x00\x05Z\x00\x00",  # unknown packet type
    rp.pack_packet(rp.REQUEST_PROTOCOL_VERSION, b"\x00\x02\x00"),  # wrong payload length
    rp.pack_packet(rp.CONTROL_PACKAGE_SETUP_OUTPUTS, b"\x7f\xf8\x00\x00\x00\x00\x00\x00q"),  # NaN rate
    rp.pack_packet(rp.DATA_PACKAGE, b"\x07" + b"\x00" * 8),  # data for a recipe never set up
])
def test_mock_closes_the_connection_on_malformed_packets(mock: MockURController, bad: bytes) -> None:
    with socket.create_connection(("127.0.0.1", mock.ports.rtde), timeout=2) as s:
        s.sendall(bad)
        assert s.recv(4096) == b""  # closed by the server, no reply
    _session_ok(mock.ports.rtde)
