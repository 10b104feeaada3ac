"""Dashboard client against the mock, and ur-rtde's DashboardClient against the same mock."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from sgdapp.drivers.mock_ur.backend import KinematicArm
from sgdapp.drivers.mock_ur.controller import MockConfig, MockPorts, MockURController
from sgdapp.drivers.ur5e.dashboard import DashboardClient, DashboardConfig, DashboardError

pytestmark = pytest.mark.timeout(30)


@pytest.fixture
def mock() -> MockURController:
    m = MockURController(KinematicArm(), MockConfig(ports=MockPorts.ephemeral(),
                                                    protective_unlock_delay=0.0)).start()
    yield m
    m.close()


def test_power_up_and_queries(mock: MockURController) -> None:
    with DashboardClient(DashboardConfig(port=mock.ports.dashboard)) as d:
        assert d.robot_mode() == "POWER_OFF"
        d.power_on()
        d.brake_release()
        assert d.is_in_remote_control()
        assert d.polyscope_version().startswith("URSoftware 5.11")
        assert d.command("get serial number").isdigit()
        assert d.running() is False
        assert d.program_state().startswith("STOPPED")
        with pytest.raises(DashboardError, match="Failed to execute: play"):
            d.play()
        d.load("pick.urp")
        with pytest.raises(ValueError):
            d.load("../../etc/passwd")
        with pytest.raises(ValueError):
            d.command("stop\npower off")


def test_protective_stop_unlock(mock: MockURController) -> None:
    mock.trigger_protective_stop()
    with DashboardClient(DashboardConfig(port=mock.ports.dashboard)) as d:
        assert d.safety_mode() == "PROTECTIVE_STOP"
        d.close_safety_popup()
        d.unlock_protective_stop()
        assert d.safety_status() == "NORMAL"


def test_refused_port() -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(DashboardError, match="refused"):
        DashboardClient(DashboardConfig(port=port)).connect()


UR_RTDE_DASHBOARD = r"""
import json, sys, dashboard_client
d = dashboard_client.DashboardClient("127.0.0.1", int(sys.argv[1]))
d.connect()
d.powerOn(); d.brakeRelease()
out = {"connected": d.isConnected(), "version": d.polyscopeVersion(), "serial": d.getSerialNumber(),
       "remote": d.isInRemoteControl(), "running": d.running(), "state": d.programState(),
       "safety": d.safetystatus(), "mode": d.robotmode()}
d.unlockProtectiveStop(); d.closeSafetyPopup(); d.closePopup(); d.stop()
d.disconnect()
print(json.dumps(out))
"""


def test_ur_rtde_dashboard_client(mock: MockURController) -> None:
    pytest.importorskip("dashboard_client")
    # ur-rtde holds the GIL while it blocks, so it runs in its own process.
    proc = subprocess.run([sys.executable, "-c", UR_RTDE_DASHBOARD, str(mock.ports.dashboard)],
                          capture_output=True, text=True, timeout=20)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["connected"] and out["remote"] is True and out["running"] is False
    assert out["serial"] == mock.config.serial_number
    assert out["version"].startswith("5.11")
    assert out["safety"] == "Safetystatus: NORMAL"
    assert out["mode"] in ("Robotmode: POWER_OFF", "Robotmode: IDLE", "Robotmode: RUNNING")
