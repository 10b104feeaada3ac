"""`SimEnv`: one task of the stand-in at the policy's 10 Hz, for experts, data and tests.

A step takes an `Action` (a TCP delta in the base frame, an optional yaw delta and a gripper
command) and moves the arm exactly as a deployment does: the delta is applied to the measured
TCP, clamped to the workspace box, and streamed through Ruckig at 500 Hz, each cycle's TCP
target solved by IK and servoed (`drivers.motion.stream_chunk`). Demos recorded here therefore
have the same dynamics as the policy's rollouts, which is what lets a policy trained on them
reproduce them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import mujoco
import numpy as np
from sgdapp.drivers.interfaces import Action, CameraInfo, Observation, RobotState
from sgdapp.drivers.kinematics import UR5eKinematics, closing_axis_yaw
from sgdapp.drivers.motion import MotionStreamer, WorkspaceBox, stream_chunk
from sgdapp.sim.camera import CameraConfig
from sgdapp.sim.robot import HOME_Q, SimCamera, SimRobot
from sgdapp.sim.scene import geom_labels, new_spec
from sgdapp.sim.tasks import Task, make_task
from sgdapp.sim.workspace import TABLE_WORKSPACE, sim_streamer_config


@dataclass(frozen=True)
class SimConfig:
    width: int = 320
    height: int = 240
    fovy_deg: float = 50.0
    region_scale: float = 1.0
    camera_offset: tuple[float, float, float, float, float, float] = (0.0,) * 6
    calibrated: bool = True
    """False: the camera is moved by `camera_offset` but observations carry its nominal pose, as
    after a bump nobody re-calibrated, so every back-projected point is displaced; with True they
    carry the moved camera's true extrinsics."""
    control_hz: float = 10.0
    render: bool = True
    labels: bool = True
    realtime: bool = False
    max_delta: float = 0.05  # metres per step; larger deltas are scaled down
    max_delta_yaw: float = 0.3  # rad per step
    workspace: WorkspaceBox = TABLE_WORKSPACE
    menagerie: str | None = None  # local MuJoCo Menagerie for mesh visuals (else $SGDAPP_MENAGERIE)

    def __post_init__(self) -> None:
        if not np.isfinite(self.region_scale) or self.region_scale <= 0:
            raise ValueError(f"region scale must be > 0, got {self.region_scale}")
        if self.control_hz <= 0:
            raise ValueError("control rate must be positive")

    def camera(self) -> CameraConfig:
        return CameraConfig(width=self.width, height=self.height, fovy_deg=self.fovy_deg,
                            offset=tuple(float(v) for v in self.camera_offset))


class SimEnv:
    """A task, the robot, the camera; `reset(seed)` then `step(action)` at `control_hz`."""

    def __init__(self, task: str | Task, config: SimConfig = SimConfig()) -> None:
        self.task = make_task(task) if isinstance(task, str) else task
        self.config = config
        cam_cfg = config.camera()
        spec = new_spec(cam_cfg, name=self.task.name, menagerie=config.menagerie)
        self.task.build(spec)
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.task.bind(self.model)
        self.kinematics = UR5eKinematics()
        self.robot = SimRobot(self.model, self.data, realtime=config.realtime, kinematics=self.kinematics)
        self.label_of_geom = geom_labels(self.model, list(self.task.labelled_bodies))
        self._camera: SimCamera | None = None
        self.substeps = round(1.0 / (config.control_hz * self.model.opt.timestep))
        self.steps = 0
        self.last_target: np.ndarray | None = None
        """The TCP target (4x4, base frame) the last `step` executed; None when it moved nothing."""
        self.seed: int | None = None
        home = self.kinematics.fk(HOME_Q)
        self.home_yaw = closing_axis_yaw(home)
        self.streamer_config = sim_streamer_config(float(self.model.opt.timestep), config.workspace, config.max_delta)
        self.streamer = MotionStreamer(self.streamer_config, home)

    # --- parts ----------------------------------------------------------------------
    @property
    def camera(self) -> SimCamera:
        if self._camera is None:
            self._camera = SimCamera(self.model, self.data, self.config.camera(), self.label_of_geom)
        return self._camera

    @property
    def camera_info(self) -> CameraInfo:
        """Intrinsics and the pose observations carry (see `SimConfig.calibrated`)."""
        cam = self.config.camera()
        info = cam.info()
        return info if self.config.calibrated else replace(info, T_base_camera=cam.nominal_pose.copy())

    @property
    def max_steps(self) -> int:
        """The task's time limit in control steps."""
        return round(self.task.time_limit_s * self.config.control_hz)

    @property
    def done(self) -> bool:
        return self.steps >= self.max_steps

    def robot_state(self) -> RobotState:
        return self.robot.state()

    def set_camera_offset(self, offset: tuple[float, ...]) -> None:
        self.config = replace(self.config, camera_offset=tuple(float(v) for v in offset))
        if self._camera is not None:
            self._camera.config = self.config.camera()
            self._camera.apply_pose()

    # --- episode --------------------------------------------------------------------
    def reset(self, seed: int) -> Observation:
        """Deterministic for a seed: the same start state and the same first frame."""
        self.seed = int(seed)
        rng = np.random.default_rng(self.seed)
        mujoco.mj_resetData(self.model, self.data)
        self.robot.reset_to(HOME_Q, gripper=0.0)
        self.task.reset(self.model, self.data, rng, self.config.region_scale)
        mujoco.mj_forward(self.model, self.data)
        # Let the objects settle on the table before the episode starts.
        for _ in range(10):
            self.robot.step_physics()
        self.data.time = 0.0
        self.steps = 0
        self.streamer.reset(self.robot.state().tcp)
        return self.observe()

    def step(self, action: Action) -> Observation:
        dxyz = np.asarray(action.delta_xyz, dtype=float)
        if dxyz.shape != (3,) or not np.all(np.isfinite(dxyz)) or not np.isfinite(action.gripper) \
                or not np.isfinite(action.delta_yaw):
            self.robot.stop()
            raise ValueError(f"action is not finite: {action}")
        dyaw = float(np.clip(action.delta_yaw, -self.config.max_delta_yaw, self.config.max_delta_yaw))
        gripper = float(np.clip(action.gripper, 0.0, 1.0))
        self.last_target = None
        stream_chunk(self.robot, self.streamer, [Action(dxyz, gripper, dyaw, action.source)],
                     step_duration=1.0 / self.config.control_hz)
        self.last_target = self.streamer.target_pose()
        self.steps += 1
        return self.observe()

    def observe(self) -> Observation:
        s = self.robot.state()
        cam = self.camera_info
        if self.config.render:
            frame = self.camera.read(labels=self.config.labels)
            rgb, depth, labels = frame.rgb, frame.depth, frame.labels
        else:
            rgb = np.zeros((0, 0, 3), np.uint8)
            depth = np.zeros((0, 0), np.float32)
            labels = None
        return Observation(t=s.t, rgb=rgb, depth=depth, K=cam.K, T_base_camera=cam.T_base_camera, q=s.q,
                           tcp=s.tcp, gripper=s.gripper, h=s.h, labels=labels,
                           extras={"qd": s.qd, "fingertips": s.fingertips})

    def success(self) -> bool:
        return self.task.success(self.model, self.data)

    def end_episode(self, fault: BaseException | None = None) -> None:
        """The loop is done with this episode; after a fault the arm is stopped where it is."""
        if fault is not None:
            self.robot.stop()

    def object_pos(self) -> np.ndarray:
        return self.task.object_pos(self.model, self.data)

    def goal_pos(self) -> np.ndarray:
        """Where the task wants its object (world frame; the target, the hole's or the shelf's centre)."""
        return self.task.goal.copy()

    @property
    def grasping(self) -> bool:
        """Whether the task's object must be carried (for the failure classes of an episode)."""
        return self.task.grasping

    def close(self) -> None:
        if self._camera is not None:
            self._camera.close()
            self._camera = None
