"""The cell file (`--cell FILE`): home joints and workspace box, checked before anything moves."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sgdapp.app.cell import CellError, default_cell, load_cell
from sgdapp.app.hardware import HardwareError, RigSpec, build_rig, home_pose
from sgdapp.app.rig_env import RigEnv
from sgdapp.drivers.kinematics import UR5eKinematics
from sgdapp.sim.robot import HOME_Q
from sgdapp.sim.workspace import TABLE_WORKSPACE

# A second home: the stand-in's with the base turned by 0.2 rad (TCP still above the table).
OTHER_HOME = [float(HOME_Q[0]) - 0.2, *map(float, HOME_Q[1:])]
BOX = {"min": [0.2, -0.5, 0.02], "max": [0.7, 0.5, 0.5]}


def write(tmp_path, data, name="cell.json"):
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return path


def test_default_is_the_stand_ins_home_and_table():
    cell = default_cell()
    np.testing.assert_allclose(cell.home_tcp()[:3, 3], [0.45, 0.0, 0.25], atol=2e-3)
    assert cell.box == TABLE_WORKSPACE
    assert load_cell(None) == cell


def test_a_cell_file_sets_home_and_box(tmp_path):
    cell = load_cell(write(tmp_path, {"home_q": OTHER_HOME, "workspace": BOX, "note": "bench 2"}))
    assert cell.box.lo == tuple(BOX["min"]) and cell.box.hi == tuple(BOX["max"])
    want = UR5eKinematics().fk(np.array(OTHER_HOME))
    np.testing.assert_allclose(cell.home_tcp(), want, atol=1e-12)
    assert np.linalg.norm(want[:3, 3] - default_cell().home_tcp()[:3, 3]) > 0.05  # really another home


@pytest.mark.parametrize("data, needle", [
    ("{not json", "not a JSON cell file"),
    ({"home_q": OTHER_HOME}, "missing workspace"),
    ({"home_q": OTHER_HOME, "workspace": BOX, "workspce": BOX}, "unknown key(s) workspce"),
    ({"home_q": OTHER_HOME[:5], "workspace": BOX}, "list of 6 numbers"),
    ('{"home_q": [NaN, 0, 0, 0, 0, 0], "workspace": {"min": [0,0,0], "max": [1,1,1]}}', "finite numbers"),
    ({"home_q": [*OTHER_HOME[:2], 4.0, *OTHER_HOME[3:]], "workspace": BOX}, "home_q[2] = 4.0000 rad is outside"),
    ({"home_q": OTHER_HOME, "workspace": {"min": [0.7, -0.5, 0.02], "max": [0.2, 0.5, 0.5]}}, "must be below"),
    ({"home_q": OTHER_HOME, "workspace": {"min": [200, -500, 20], "max": [700, 500, 500]}}, "far beyond the UR5e"),
    ({"home_q": OTHER_HOME, "workspace": {"min": [0.2, -0.5, 0.3], "max": [0.7, 0.5, 0.5]}},
     "outside the workspace box"),
    ({"home_q": OTHER_HOME, "workspace": {"min": [0, 0, 0]}}, "workspace must be"),
])
def test_bad_cell_files_are_refused_with_the_reason(tmp_path, data, needle):
    with pytest.raises(CellError) as err:
        load_cell(write(tmp_path, data))
    assert needle in str(err.value)


def test_missing_file_says_so(tmp_path):
    with pytest.raises(CellError, match="cannot read the cell file"):
        load_cell(tmp_path / "nope.json")


def test_the_rig_streams_inside_the_cells_box_and_goes_to_its_home(tmp_path):
    path = write(tmp_path, {"home_q": OTHER_HOME, "workspace": BOX})
    rig = build_rig(RigSpec(task="pick-place", width=64, height=48, realtime=False, cell=path))
    try:
        source = RigEnv(rig)
        assert source.streamer.config.box.lo == tuple(BOX["min"]) and source.streamer.config.box.hi == tuple(BOX["max"])
        np.testing.assert_allclose(home_pose(rig), UR5eKinematics().fk(np.array(OTHER_HOME)), atol=1e-12)
        source.go_home()  # the real-arm reset path, here on the stand-in's arm
        np.testing.assert_allclose(rig.robot.state().tcp[:3, 3], home_pose(rig)[:3, 3], atol=3e-3)
    finally:
        rig.close()


def test_a_bad_cell_stops_before_connecting_to_the_arm(tmp_path):
    path = write(tmp_path, {"home_q": OTHER_HOME, "workspace": {"min": [0, 0, 0], "max": [0.1, 0.1, 0.1]}})
    # nothing listens on this port: had it tried to connect first, the error would be the connection's
    with pytest.raises(HardwareError, match="outside the workspace box"):
        build_rig(RigSpec(robot="ur5e", host="127.0.0.1", camera="sim", cell=path))
