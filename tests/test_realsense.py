"""RealSense driver and calibration files, against a stand-in for the pyrealsense2 module."""

from __future__ import annotations

import json
import types

import numpy as np
import pytest
from sgdapp.drivers.calibration import (
    CalibrationError,
    HandEyeCalibration,
    load_calibration,
    quaternion_matrix,
    save_calibration,
)
from sgdapp.drivers.interfaces import Camera
from sgdapp.drivers.realsense import CameraTimeoutError, RealSenseCamera, RealSenseConfig, RealSenseError

T_CAM = np.array([[0.0, -1.0, 0.0, 0.5], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.9], [0, 0, 0, 1]])


def fake_rs(serials=("111", "222"), w=64, h=48, scale=0.001, timeout_after: int | None = None):
    """Just enough of pyrealsense2's API: devices, a pipeline, aligned frames, intrinsics."""
    ns = types.SimpleNamespace()
    ns.camera_info = types.SimpleNamespace(serial_number="serial", name="name")
    ns.stream = types.SimpleNamespace(depth="depth", color="color")
    ns.format = types.SimpleNamespace(z16="z16", rgb8="rgb8")
    state = {"reads": 0, "enabled": [], "device": None, "stopped": False}
    ns.state = state

    class Dev:
        def __init__(self, s):
            self.s = s

        def get_info(self, what):
            return self.s if what == "serial" else "Intel RealSense D435"

    class Ctx:
        def query_devices(self):
            return [Dev(s) for s in serials]

    class Config:
        def enable_device(self, s):
            state["device"] = s

        def enable_stream(self, *a):
            state["enabled"].append(a)

    class Intr:
        fx, fy, ppx, ppy, width, height = 50.0, 51.0, 31.5, 23.5, w, h

    class Profile:
        def get_device(self):
            sensor = types.SimpleNamespace(get_depth_scale=lambda: scale)
            return types.SimpleNamespace(first_depth_sensor=lambda: sensor)

        def get_stream(self, _):
            return types.SimpleNamespace(as_video_stream_profile=lambda: types.SimpleNamespace(get_intrinsics=Intr))

    class Frame:
        def __init__(self, data):
            self.data = data

        def get_data(self):
            return self.data

        def __bool__(self):
            return True

    class Frames:
        def get_timestamp(self):
            return 1000.0 * state["reads"] / 30

    class Pipeline:
        def start(self, cfg):
            return Profile()

        def wait_for_frames(self, timeout):
            state["reads"] += 1
            if timeout_after is not None and state["reads"] > timeout_after:
                raise RuntimeError("Frame didn't arrive within 1000")
            return Frames()

        def stop(self):
            state["stopped"] = True

    class Align:
        def __init__(self, to):
            assert to == "color"

        def process(self, frames):
            depth = np.full((h, w), 750, np.uint16)
            depth[0, 0] = 0
            depth[1, 1] = 60000  # 60 m: beyond max depth, dropped
            rgb = np.zeros((h, w, 3), np.uint8)
            rgb[..., 0] = 200
            return types.SimpleNamespace(get_color_frame=lambda: Frame(rgb), get_depth_frame=lambda: Frame(depth))

    ns.context, ns.config, ns.pipeline, ns.align = Ctx, Config, Pipeline, Align
    return ns


@pytest.fixture
def cal_file(tmp_path):
    p = tmp_path / "cal.json"
    save_calibration(HandEyeCalibration(T_CAM, camera_serial="222", method="park", residual_mm=1.5), p)
    return p


def test_opens_selected_serial_with_intrinsics_and_metres(cal_file):
    rs = fake_rs()
    cam = RealSenseCamera(RealSenseConfig(width=64, height=48, serial="222", calibration=cal_file), rs=rs)
    assert isinstance(cam, Camera)
    assert rs.state["device"] == "222"
    assert ("color", 64, 48, "rgb8", 30) in rs.state["enabled"]
    info = cam.info
    np.testing.assert_allclose(info.K, [[50, 0, 31.5], [0, 51, 23.5], [0, 0, 1]])
    np.testing.assert_allclose(info.T_base_camera, T_CAM)
    f = cam.read()
    assert f.rgb.shape == (48, 64, 3) and f.depth.dtype == np.float32
    assert f.depth[5, 5] == pytest.approx(0.75) and f.depth[0, 0] == 0 and f.depth[1, 1] == 0
    cam.close()
    assert rs.state["stopped"]


def test_serial_problems_are_explained(cal_file):
    with pytest.raises(RealSenseError, match="no RealSense with serial 999; connected: 111"):
        RealSenseCamera(RealSenseConfig(serial="999", calibration=cal_file), rs=fake_rs())
    with pytest.raises(RealSenseError, match="calibration is for camera 222, but 111"):
        RealSenseCamera(RealSenseConfig(serial="111", calibration=cal_file), rs=fake_rs())
    with pytest.raises(RealSenseError, match="no RealSense camera found"):
        RealSenseCamera(RealSenseConfig(calibration=cal_file), rs=fake_rs(serials=()))
    with pytest.raises(RealSenseError, match="--calibration"):
        RealSenseCamera(RealSenseConfig(), rs=fake_rs())


def test_camera_that_stops_sending_frames_raises_timeout(cal_file):
    cam = RealSenseCamera(RealSenseConfig(width=64, height=48, serial="222", calibration=cal_file),
                          rs=fake_rs(timeout_after=2))
    cam.read()
    cam.read()
    with pytest.raises(CameraTimeoutError, match="sent no frame"):
        cam.read()


def test_missing_pyrealsense2_is_a_clear_error(cal_file, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_rs(name, *a, **kw):
        if name == "pyrealsense2":
            raise ImportError("No module named 'pyrealsense2'")
        return real_import(name, *a, **kw)

    monkeypatch.setattr(builtins, "__import__", no_rs)
    with pytest.raises(RealSenseError, match=r"pip install 'sgdapp\[realsense\]'"):
        RealSenseCamera(RealSenseConfig(calibration=cal_file))


def test_calibration_round_trip_and_quaternion_form(tmp_path, cal_file):
    cal = load_calibration(cal_file)
    assert cal.camera_serial == "222" and cal.method == "park" and cal.residual_mm == 1.5
    np.testing.assert_allclose(cal.T_base_camera, T_CAM)
    q = tmp_path / "q.json"
    # 180 degrees about x: camera looking straight down from 1 m
    q.write_text(json.dumps({"format": "sgdapp-hand-eye", "translation": [0.4, 0, 1.0],
                             "quaternion_xyzw": [1, 0, 0, 0]}))
    T = load_calibration(q).T_base_camera
    np.testing.assert_allclose(T[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(quaternion_matrix([0, 0, 0, 1]), np.eye(3))


@pytest.mark.parametrize("content, message", [
    ("{not json", "unreadable"),
    ('{"format": "other"}', "format is 'other'"),
    ('{"format": "sgdapp-hand-eye"}', "needs T_base_camera"),
    ('{"T_base_camera": [[1, 0, 0], [0, 1, 0]]}', "finite 4x4"),
    ('{"T_base_camera": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}', "not a proper rotation"),
    ('{"T_base_camera": [[-1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}', "not a proper rotation"),
    ('{"T_base_camera": [[1,0,0,400],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}', "in metres"),
])
def test_bad_calibration_files(tmp_path, content, message):
    p = tmp_path / "bad.json"
    p.write_text(content)
    with pytest.raises(CalibrationError, match=message):
        load_calibration(p)
    with pytest.raises(CalibrationError, match="no such calibration file"):
        load_calibration(tmp_path / "missing.json")
