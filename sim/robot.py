"""The stand-in's `Robot` and `Camera`: a simulated UR5e behind the same interfaces as the
real arm.

Servo targets are checked (finite, inside the joint limits) before they touch the actuators,
and rate-limited to the arm's joint speed limits, as the real controller does. `sync()`
advances the physics by one 500 Hz cycle; with `realtime=True` it also waits for the wall
clock (teleoperation), otherwise it runs as fast as the CPU allows (data generation).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np
from sgdapp.drivers.interfaces import CameraFrame, CameraInfo, RobotError, RobotState
from sgdapp.drivers.kinematics import UR5eKinematics
from sgdapp.drivers.ur5e.model import (
    ARM_JOINTS,
    FINGER_JOINTS,
    FINGER_TRAVEL,
    FINGERTIP_SITES,
    JOINT_LOWER,
    JOINT_UPPER,
    JOINT_VEL_MAX,
    TCP_SITE,
    finger_to_gripper,
    gripper_to_finger,
)
from sgdapp.sim.camera import CameraConfig, RGBDLRenderer

# UR5e "home" for tabletop work: the tool points down above the table's near half.
HOME_Q = np.array([2.8408, -1.6867, 1.9446, -1.8287, -1.5708, -0.3007])  # TCP (0.45, 0, 0.25)
GRIPPER_SPEED = 0.12  # m/s per finger at speed 1.0 (about 0.35 s from open to closed)
_HOMOGENEOUS_ROW = np.array([0.0, 0.0, 0.0, 1.0])


@dataclass
class _Ids:
    qpos: np.ndarray
    qvel: np.ndarray
    act: np.ndarray
    finger_qpos: np.ndarray
    finger_act: np.ndarray
    tcp: int
    tips: tuple[int, int]

    @classmethod
    def of(cls, model: mujoco.MjModel) -> _Ids:
        return cls(
            qpos=np.array([model.jnt_qposadr[model.joint(n).id] for n in ARM_JOINTS]),
            qvel=np.array([model.jnt_dofadr[model.joint(n).id] for n in ARM_JOINTS]),
            act=np.array([model.actuator(n.replace("_joint", "")).id for n in ARM_JOINTS]),
            finger_qpos=np.array([model.jnt_qposadr[model.joint(n).id] for n in FINGER_JOINTS]),
            finger_act=np.array([model.actuator(n.replace("_joint", "")).id for n in FINGER_JOINTS]),
            tcp=model.site(TCP_SITE).id,
            tips=(model.site(FINGERTIP_SITES[0]).id, model.site(FINGERTIP_SITES[1]).id),
        )

    def fast(self) -> _FastIds:
        return _FastIds(qpos=_as_index(self.qpos), qvel=_as_index(self.qvel), act=_as_index(self.act),
                        finger_qpos=tuple(int(i) for i in self.finger_qpos), finger_act=_as_index(self.finger_act),
                        tips=np.array(self.tips))


@dataclass(frozen=True)
class _FastIds:
    """The same indices as `_Ids`, as slices where they are consecutive: the servo loop reads and
    writes them every 2 ms cycle, and a slice is a view where an index array is a gather."""

    qpos: slice | np.ndarray
    qvel: slice | np.ndarray
    act: slice | np.ndarray
    finger_qpos: tuple[int, ...]
    finger_act: slice | np.ndarray
    tips: np.ndarray


def _as_index(idx: np.ndarray) -> slice | np.ndarray:
    """A slice selecting the same elements as `idx` when they are consecutive, else `idx`."""
    idx = np.asarray(idx, dtype=int)
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return idx


class SimRobot:
    """`drivers.interfaces.Robot` on a MuJoCo model that contains the UR5e description."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, realtime: bool = False,
                 kinematics: UR5eKinematics | None = None) -> None:
        self.model, self.data = model, data
        self.period = float(model.opt.timestep)
        self.realtime = realtime
        self.kin = kinematics or UR5eKinematics()
        self.ids = _Ids.of(model)
        self._fast = self.ids.fast()
        # Views into MjData (its buffers never move) read every servo cycle by `state`.
        self._tcp_xmat = data.site_xmat[self.ids.tcp].reshape(3, 3)
        self._tcp_xpos = data.site_xpos[self.ids.tcp]
        self._dq_max = JOINT_VEL_MAX * self.period  # per-cycle joint step limit
        self._dq_min = -self._dq_max
        self._q_cmd = data.qpos[self.ids.qpos].copy()
        self._q_goal = self._q_cmd.copy()
        self._finger_goal = 0.0
        self._finger_cmd = 0.0
        self._finger_rate = GRIPPER_SPEED
        self._stopped = False
        self._pinned: tuple[np.ndarray, np.ndarray] | None = None  # (q, qd) set by brake_along
        # Velocity feed-forward: the servo's damping (-kv qd) makes a PD position servo trail a
        # moving target by (kv/kp) * velocity; leading the command by that much cancels it, as the
        # real controller's servo loop does. From the actuators' own gains: biasprm = (0, -kp, -kv).
        bias = model.actuator_biasprm[self.ids.act]
        self._lead = np.where(bias[:, 1] != 0, bias[:, 2] / np.where(bias[:, 1] != 0, bias[:, 1], 1.0), 0.0)
        self._wall_start: float | None = None
        self._sim_start = 0.0

    # --- state ----------------------------------------------------------------------
    def state(self) -> RobotState:
        # Read every servo cycle (`sync`): slices and one gather instead of per-field fancy indexing.
        d, ids = self.data, self._fast
        tcp = np.empty((4, 4))
        tcp[:3, :3] = self._tcp_xmat
        tcp[:3, 3] = self._tcp_xpos
        tcp[3] = _HOMOGENEOUS_ROW
        qpos = d.qpos
        travel = sum(float(qpos[i]) for i in ids.finger_qpos) / len(ids.finger_qpos)
        return RobotState(
            t=float(d.time),
            q=qpos[ids.qpos].copy(),
            qd=d.qvel[ids.qvel].copy(),
            tcp=tcp,
            gripper=finger_to_gripper(travel),
            fingertips=d.site_xpos[ids.tips],
        )

    @property
    def joint_command(self) -> np.ndarray:
        return self._q_goal.copy()

    # --- commands -------------------------------------------------------------------
    def reset_to(self, q: np.ndarray, gripper: float = 0.0) -> None:
        """Teleport (simulation only): joints and gripper set, commands aligned, no motion."""
        d, ids = self.data, self.ids
        d.qpos[ids.qpos] = q
        d.qvel[ids.qvel] = 0
        travel = gripper_to_finger(gripper)
        d.qpos[ids.finger_qpos] = travel
        self._q_cmd = np.array(q, dtype=float)
        self._q_goal = self._q_cmd.copy()
        self._finger_goal = self._finger_cmd = travel
        d.ctrl[ids.act] = self._q_cmd
        d.ctrl[ids.finger_act] = travel
        self._stopped = False
        self._pinned = None
        self._wall_start = None
        mujoco.mj_forward(self.model, d)

    def servo_joints(self, q: np.ndarray) -> None:
        q = np.asarray(q, dtype=float)
        # Every servo cycle: one test passes a finite target within the limits (NaN fails it).
        if q.shape != (6,) or not ((q >= JOINT_LOWER) & (q <= JOINT_UPPER)).all():
            self.stop()
            if q.shape != (6,) or not np.isfinite(q).all():
                raise RobotError(f"joint target is not a finite 6-vector: {q!r}")
            raise RobotError(f"joint target outside the limits: {np.round(q, 4).tolist()}")
        self._stopped = False
        self._pinned = None
        self._q_goal = q

    def brake_along(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Put the joints at (q, qd) of a stopj trajectory after the next step, then rest there.

        A real controller's stopj is tracked to within encoder counts, and the arm then stays
        still. The stand-in's PD servo would trail the trajectory and creep to rest for about half
        a second (issue 16), so while braking the arm joints follow the trajectory exactly; the
        fingers and the scene are still simulated. `servo_joints` hands the joints back.
        """
        q = np.asarray(q, dtype=float)
        qd = np.asarray(qd, dtype=float)
        if q.shape != (6,) or qd.shape != (6,) or not (np.isfinite(q).all() and np.isfinite(qd).all()):
            raise RobotError(f"braking state is not two finite 6-vectors: {q!r}, {qd!r}")
        if not ((q >= JOINT_LOWER) & (q <= JOINT_UPPER)).all():
            raise RobotError(f"braking target outside the limits: {np.round(q, 4).tolist()}")
        self._pinned = (q.copy(), qd.copy())
        self._q_goal = q.copy()
        self._q_cmd = q.copy()

    def servo_tcp(self, tcp: np.ndarray) -> None:
        try:
            q = self.kin.ik(tcp, self._q_goal)
        except RobotError:
            self.stop()
            raise
        self.servo_joints(q)

    def set_gripper(self, position: float, speed: float = 1.0, force: float = 1.0) -> None:
        if not (np.isfinite(position) and np.isfinite(speed)):
            raise RobotError("gripper command is not finite")
        self._finger_goal = gripper_to_finger(position)
        self._finger_rate = GRIPPER_SPEED * float(np.clip(speed, 0.05, 1.0))

    def stop(self) -> None:
        """Hold the current position (the sim's stand-in for a controlled stop)."""
        self._stopped = True
        self._pinned = None
        self._q_goal = self.data.qpos[self.ids.qpos].copy()
        self._q_cmd = self._q_goal.copy()

    def hold(self) -> None:
        """Nothing watches the stand-in's stream: holding still needs no command."""

    # --- time -----------------------------------------------------------------------
    def step_physics(self) -> None:
        """One control cycle: rate-limit the commands, apply them, advance the physics.

        Runs 500 times per simulated second: in-place `np.maximum`/`np.minimum` and `min(max(...))`
        are `np.clip` without its Python-level dispatch and temporaries (the same values, NaN
        included).
        """
        dt = self.period
        dq = self._q_goal - self._q_cmd
        np.minimum(np.maximum(dq, self._dq_min, out=dq), self._dq_max, out=dq)
        self._q_cmd += dq  # its own array: __init__, reset_to() and stop() make copies
        lead = dq / dt
        lead *= self._lead
        rate = self._finger_rate * dt
        df = min(max(self._finger_goal - self._finger_cmd, -rate), rate)
        self._finger_cmd = float(min(max(self._finger_cmd + df, 0.0), FINGER_TRAVEL))
        ctrl = lead
        ctrl += self._q_cmd
        np.minimum(np.maximum(ctrl, JOINT_LOWER, out=ctrl), JOINT_UPPER, out=ctrl)
        d, ids = self.data, self._fast
        d.ctrl[ids.act] = ctrl
        d.ctrl[ids.finger_act] = self._finger_cmd
        mujoco.mj_step(self.model, d)
        if self._pinned is not None:
            self._apply_pin(*self._pinned)

    def _apply_pin(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Overwrite the arm joints' state with the braking trajectory's and update the poses."""
        d, ids = self.data, self._fast
        d.qpos[ids.qpos] = q
        d.qvel[ids.qvel] = qd
        mujoco.mj_kinematics(self.model, d)

    def sync(self) -> RobotState:
        self.step_physics()
        if self.realtime:
            now = time.monotonic()
            if self._wall_start is None:
                self._wall_start, self._sim_start = now, self.data.time
            lag = (self.data.time - self._sim_start) - (now - self._wall_start)
            if lag > 0:
                time.sleep(lag)
        return self.state()

    def close(self) -> None:
        self.stop()

    def __enter__(self) -> SimRobot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SimCamera:
    """`drivers.interfaces.Camera` rendering the simulated scene, labels included."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, config: CameraConfig,
                 label_of_geom: np.ndarray) -> None:
        self.model, self.data, self.config = model, data, config
        self._renderer = RGBDLRenderer(model, config, label_of_geom, camera_id=model.camera(config.name).id)
        self.apply_pose()

    def apply_pose(self) -> None:
        """Move the model camera to the configured pose (nominal plus offset)."""
        from sgdapp.sim.camera import mujoco_camera_pose

        pos, quat = mujoco_camera_pose(self.config.T_base_camera)
        cid = self.model.camera(self.config.name).id
        self.model.cam_pos[cid] = pos
        self.model.cam_quat[cid] = quat
        self.model.cam_fovy[cid] = self.config.fovy_deg
        mujoco.mj_camlight(self.model, self.data)  # the renderer reads the camera pose from data

    @property
    def info(self) -> CameraInfo:
        return self.config.info()

    def read(self, labels: bool = True) -> CameraFrame:
        rgb, depth, lab = self._renderer.render(self.data, want_labels=labels)
        return CameraFrame(t=float(self.data.time), rgb=rgb, depth=depth, labels=lab)

    def close(self) -> None:
        self._renderer.close()
