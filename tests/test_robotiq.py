"""Robotiq 2F-85 client against the mock's URCap socket."""

from __future__ import annotations

import socket
import time

import pytest
from sgdapp.drivers.mock_ur.backend import KinematicArm, KinematicArmConfig
from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController
from sgdapp.drivers.robotiq import GripperError, ObjectStatus, RobotiqConfig, RobotiqGripper, from_byte, to_byte

pytestmark = pytest.mark.timeout(30)


@pytest.fixture
def mock() -> MockURController:
    m = MockURController(KinematicArm(KinematicArmConfig(object_at=0.55)),
                         MockConfig(ports=MockPorts.ephemeral(), powered=True)).start()
    yield m
    m.close()


def test_byte_mapping() -> None:
    assert to_byte(0.0) == 0 and to_byte(1.0) == 255 and to_byte(2.0) == 255 and to_byte(-1) == 0
    assert from_byte(255) == 1.0
    with pytest.raises(ValueError):
        to_byte(float("nan"))


def test_wire_replies_are_exact(mock: MockURController) -> None:
    with socket.create_connection(("127.0.0.1", mock.ports.gripper), timeout=2) as s:
        s.sendall(b"SET ACT 1\n")
        assert s.recv(16) == b"ack"
        s.sendall(b"GET POS\n")
        assert s.recv(16) == b"POS 0\n"


def test_activate_close_on_object_and_open(mock: MockURController) -> None:
    with RobotiqGripper(RobotiqConfig(port=mock.ports.gripper)) as g:
        g.activate()
        assert g.get("STA") == 3
        g.move(1.0, speed=1.0, force=0.5)
        assert g.wait(timeout=3.0) == ObjectStatus.CONTACT_CLOSING
        assert g.position() == pytest.approx(0.55, abs=0.01)
        assert g.get("PRE") == 255
        g.move(0.0)
        assert g.wait(timeout=3.0) == ObjectStatus.AT_DESTINATION
        assert g.position() == 0.0


def test_move_without_object_reaches_destination() -> None:
    m = MockURController(KinematicArm(), MockConfig(ports=MockPorts.ephemeral())).start()
    try:
        with RobotiqGripper(RobotiqConfig(port=m.ports.gripper)) as g:
            g.activate()
            g.move(0.5)
            assert g.wait() == ObjectStatus.AT_DESTINATION
            assert g.position() == pytest.approx(0.5, abs=0.01)
    finally:
        m.close()


def test_refused_and_lost_connections(mock: MockURController) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(GripperError, match="refused"):
        RobotiqGripper(RobotiqConfig(port=port)).connect()
    g = RobotiqGripper(RobotiqConfig(port=mock.ports.gripper, timeout=1.0))
    g.connect()
    g.activate()
    mock.drop_connections()
    time.sleep(0.05)
    with pytest.raises(GripperError):
        g.get("POS")
    with pytest.raises(ValueError):
        g.set(BOGUS=1)


def test_reconnects_after_a_dropped_connection(mock: MockURController) -> None:
    g = RobotiqGripper(RobotiqConfig(port=mock.ports.gripper, timeout=1.0))
    g.connect()
    g.activate()
    mock.drop_connections()
    time.sleep(0.05)
    with pytest.raises(GripperError):
        g.get("POS")
    assert g.get("STA") == 3  # a fresh connection to the same (still active) gripper
    g.close()
