"""Hardware selection (`--robot sim|ur5e --host H`, `--camera sim|realsense`).

`build_rig` turns the command-line choice into a `Rig`: a `Robot`, a `Camera` and, in the
stand-in, the `SimEnv` that owns scene resets and success checks. `app.rig_env.RigEnv` runs
episodes on a rig.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from sgdapp.app.cell import CellConfig, CellError, default_cell, load_cell
from sgdapp.app.errors import CliError
from sgdapp.drivers.interfaces import (
    Camera,
    CameraFrame,
    CameraInfo,
    Robot,
    SgdappError,
)

ROBOTS = ("sim", "ur5e")
CAMERAS = ("sim", "realsense")


def add_hardware_args(p: argparse.ArgumentParser, task_required: bool = False) -> None:
    """The flags every mode that touches hardware shares."""
    p.add_argument("--robot", default="sim", choices=ROBOTS, help="sim: the MuJoCo stand-in; ur5e: a UR5e over RTDE")
    add_rig_args(p)


def add_rig_args(p: argparse.ArgumentParser) -> None:
    """Everything but --robot (which `record` declares itself, with its own help)."""
    p.add_argument("--host", default="127.0.0.1", help="UR controller address (with --robot ur5e)")
    p.add_argument("--port-offset", type=int, default=0,
                   help="added to every controller port (RTDE 30004, dashboard 29999, script 30002, gripper "
                        "63352): for a mock started with `sgdapp mock-ur --port-offset N` (default 0)")
    p.add_argument("--camera", default=None, choices=CAMERAS,
                   help="camera (default: sim with --robot sim, realsense with --robot ur5e)")
    p.add_argument("--serial", default=None, help="RealSense serial number (default: the first camera found)")
    p.add_argument("--calibration", type=Path, default=None,
                   help="hand-eye calibration JSON: the camera pose in the robot base frame (RealSense)")
    p.add_argument("--cell", type=Path, default=None,
                   help="cell JSON: home joints and the TCP workspace box (default: the stand-in's table)")
    p.add_argument("--in-process-servo", action="store_true",
                   help="with --robot ur5e: run the RTDE driver and its 500 Hz stream in a thread of this process "
                        "instead of a servo process of its own (the default; see docs/ur5e.md)")


class HardwareError(SgdappError, RuntimeError):
    """The chosen robot or camera cannot be used; the message says why and what to do."""


@dataclass
class Rig:
    """What a mode drives: a robot, a camera, and the stand-in's environment when simulated."""

    robot: Robot
    camera: Camera
    kind: str
    env: Any = None  # sgdapp.sim.env.SimEnv in the stand-in, else None
    closers: list[Callable[[], None]] = field(default_factory=list)
    cell: CellConfig | None = None  # home and workspace box; None: the stand-in's (see app/cell.py)

    @property
    def cell_config(self) -> CellConfig:
        return self.cell if self.cell is not None else default_cell()

    def close(self) -> None:
        for fn in reversed(self.closers):
            with contextlib.suppress(Exception):  # closing must not hide the error that led here
                fn()
        self.closers.clear()


@dataclass(frozen=True)
class RigSpec:
    robot: str = "sim"
    camera: str | None = None
    host: str = "127.0.0.1"
    task: str = "pick-place"
    width: int = 320
    height: int = 240
    realtime: bool = True
    serial: str | None = None
    calibration: Path | None = None
    cell: Path | None = None  # cell JSON (home, workspace box); None: the stand-in's table
    ports: Any = None  # MockPorts-like object (tests, `sgdapp mock-ur` on other ports)
    region_scale: float = 1.0
    watchdog: float | None = None  # UR control program watchdog, s (None: the driver's 0.1 s)
    sync_timeout: float | None = None  # how long a stalled RTDE stream is tolerated (None: the driver's)
    servo_process: bool = True  # UR5e: the driver and its stream in a process of their own
    servo_config: Any = None  # a ServoProcessConfig for that process (its `robot` is replaced); None: defaults

    @staticmethod
    def from_args(args: argparse.Namespace, **overrides: Any) -> RigSpec:
        keys = ("robot", "camera", "host", "task", "width", "height", "serial", "calibration", "cell", "region_scale")
        kw = {k: getattr(args, k) for k in keys if getattr(args, k, None) is not None}
        if getattr(args, "in_process_servo", False):
            kw["servo_process"] = False
        offset = getattr(args, "port_offset", 0) or 0
        if not 0 <= offset <= 65535 - 63352:
            raise CliError("--port-offset must keep every port below 65536")
        if offset:
            from sgdapp.drivers.mock_ur.controller import MockPorts

            kw["ports"] = MockPorts().offset(offset)
        kw.update(overrides)
        return RigSpec(**kw)


def build_rig(spec: RigSpec) -> Rig:
    """Open the robot and camera the spec names; raise HardwareError with a clear message."""
    if spec.robot not in ROBOTS:
        raise HardwareError(f"unknown robot {spec.robot!r}; choose one of {', '.join(ROBOTS)}")
    camera = spec.camera or ("sim" if spec.robot == "sim" else "realsense")
    if camera not in CAMERAS:
        raise HardwareError(f"unknown camera {camera!r}; choose one of {', '.join(CAMERAS)}")
    try:  # checked before anything connects or moves
        cell = load_cell(spec.cell)
    except CellError as exc:
        raise HardwareError(str(exc)) from exc
    if spec.robot == "sim":
        if camera != "sim":
            raise HardwareError("the stand-in renders its own camera: use --camera sim with --robot sim")
        env = _sim_env(spec)
        rig = Rig(robot=env.robot, camera=ThreadSimCamera(env), kind="sim", env=env, cell=cell)
        return rig
    robot = _ur5e(spec)
    rig = Rig(robot=robot, camera=None, kind="ur5e", cell=cell)  # type: ignore[arg-type]
    rig.closers.append(robot.close)
    try:
        if camera == "realsense":
            from sgdapp.drivers.realsense import RealSenseCamera, RealSenseConfig

            rig.camera = RealSenseCamera(RealSenseConfig(width=spec.width, height=spec.height, serial=spec.serial,
                                                         calibration=spec.calibration))
        else:
            env = _sim_env(spec)
            rig.env = env
            rig.camera = MirroredSimCamera(env, robot)
            rig.closers.insert(0, env.close)
        rig.closers.append(rig.camera.close)
    except Exception:
        rig.close()
        raise
    return rig


def _sim_env(spec: RigSpec):
    os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering; must precede `import mujoco`
    try:
        from sgdapp.sim.env import SimConfig, SimEnv
        from sgdapp.sim.tasks import TASKS
    except Exception as exc:  # no MuJoCo / OpenGL
        raise HardwareError(f"the MuJoCo stand-in cannot start: {exc}") from exc
    if spec.task not in TASKS:
        raise HardwareError(f"unknown task {spec.task!r}; known tasks: {', '.join(TASKS)}")
    try:
        return SimEnv(spec.task, SimConfig(width=spec.width, height=spec.height, realtime=spec.realtime,
                                           region_scale=spec.region_scale))
    except (ValueError, RuntimeError) as exc:
        raise HardwareError(f"the MuJoCo stand-in cannot start: {exc}") from exc


def _ur5e(spec: RigSpec) -> Robot:
    try:
        from sgdapp.drivers.ur5e.robot import UR5eConfig, UR5eRobot
        from sgdapp.drivers.ur5e.servo_process import ProcessRobot, ServoProcessConfig
    except ImportError as exc:
        raise HardwareError(f"the UR5e driver is not available in this build: {exc}") from exc
    from sgdapp.drivers.interfaces import RobotError

    extra: dict[str, Any] = {}
    if spec.watchdog is not None:
        from sgdapp.drivers.ur5e.urscript import ProgramConfig

        extra["program"] = ProgramConfig(watchdog=spec.watchdog)
    if spec.sync_timeout is not None:
        extra["sync_timeout"] = spec.sync_timeout
    cfg = (UR5eConfig.for_ports(spec.ports, host=spec.host, **extra) if spec.ports is not None
           else UR5eConfig(host=spec.host, **extra))
    try:
        if spec.servo_process:
            base = spec.servo_config if spec.servo_config is not None else ServoProcessConfig()
            return ProcessRobot(replace(base, robot=cfg))
        return UR5eRobot(cfg)
    except (OSError, RobotError) as exc:
        raise HardwareError(f"cannot connect to the UR5e at {spec.host}: {exc}") from exc


def build_rig_or_exit(spec: RigSpec) -> Rig:
    """`build_rig` for command functions: hardware problems become one-line CLI errors."""
    try:
        return build_rig(spec)
    except HardwareError as exc:
        raise CliError(str(exc)) from exc


def reset_scene(env: Any, seed: int) -> None:
    """`SimEnv.reset` without its first render (the screen's own thread renders, see ThreadSimCamera)."""
    cfg = env.config
    env.config = replace(cfg, render=False)
    try:
        env.reset(seed)
    finally:
        env.config = cfg


class ThreadSimCamera:
    """The stand-in's camera, rendered by whichever thread reads it.

    An EGL context can be current in one thread only; the control thread of a screen does the
    rendering, so the renderer is created lazily there (and again if another thread takes over).
    """

    def __init__(self, env: Any) -> None:
        self.env = env
        self._thread: int | None = None

    @property
    def info(self) -> CameraInfo:
        return self.env.camera_info

    def read(self) -> CameraFrame:
        me = threading.get_ident()
        if self._thread != me:
            self.env._camera = None  # a renderer bound to another thread's context cannot be used here
            self._thread = me
        return self.env.camera.read(labels=self.env.config.labels)

    def release(self) -> None:
        """Free the renderer from the thread that owns it (call at the end of that thread)."""
        if self._thread == threading.get_ident():
            self.env.close()
            self._thread = None

    def close(self) -> None:
        self.release()


class MirroredSimCamera:
    """A stand-in camera that renders a local copy of the scene with the real arm's joints.

    Used with `--robot ur5e --camera sim` (the mock controller, a dry run without a RealSense):
    the arm in the picture follows the controller's state; the objects are the local scene's.
    """

    def __init__(self, env: Any, robot: Robot) -> None:
        self.env, self.robot = env, robot

        self._cam = ThreadSimCamera(env)

    @property
    def info(self) -> CameraInfo:
        return self.env.camera_info

    def read(self) -> CameraFrame:
        s = self.robot.state()
        self.env.robot.reset_to(s.q, gripper=s.gripper)  # reset_to runs mj_forward
        f = self._cam.read()
        return CameraFrame(t=s.t, rgb=f.rgb, depth=f.depth, labels=f.labels)

    def release(self) -> None:
        self._cam.release()

    def close(self) -> None:
        self._cam.release()


def home_pose(rig: Rig) -> np.ndarray:
    """The pose the reset phase returns to: the cell's home (the stand-in's: above the table)."""
    return rig.cell_config.home_tcp()
