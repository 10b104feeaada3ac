"""The UR5e + parallel-gripper description, built in code with MuJoCo's MjSpec.

One source of truth for the arm: the stand-in (`sgdapp.sim`) attaches this to its scene, and
the pinocchio kinematics (`sgdapp.drivers.kinematics`) load the very same MJCF, so FK/IK on the
real arm and in simulation cannot drift apart.

Bodies follow the UR5e's published Denavit-Hartenberg parameters exactly: body *i* is placed
in body *i-1* by the fixed part of DH row *i-1* (Tz(d) Tx(a) Rx(alpha)) and joint *i* turns
about its local z axis. The base frame is the controller's `base` frame, so `actual_TCP_pose`
from a real controller and our FK agree. Geometry is primitive (capsules, cylinders, boxes)
because software rendering of the 185k-face Menagerie meshes is ~20x slower.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from sgdapp.drivers.ur5e.dh import ALPHA as DH_ALPHA
from sgdapp.drivers.ur5e.dh import A as DH_A
from sgdapp.drivers.ur5e.dh import D as DH_D

# The UR5e DH parameters (d, a, alpha per joint) live in the MuJoCo-free ur5e_dh module, so the
# simulated arm and the mock's numpy kinematics cannot drift apart.

ARM_JOINTS = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
BASE_BODY = "base"
ARM_BODIES = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link")
FINGER_JOINTS = ("left_finger_joint", "right_finger_joint")
TCP_SITE = "tcp"
FINGERTIP_SITES = ("left_fingertip", "right_fingertip")

# UR5e joint limits (rad): +-2 pi everywhere, the elbow +-pi (self-collision in practice).
JOINT_LOWER = np.array([-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi])
JOINT_UPPER = -JOINT_LOWER
# Maximum joint speeds (rad/s): 180 deg/s for every joint of the e-Series arm.
JOINT_VEL_MAX = np.full(6, np.pi)
# Published link masses (kg), base excluded.
LINK_MASSES = (3.761, 8.058, 2.846, 1.37, 1.3, 0.365)

# Gripper: a 2F-85-like parallel jaw, 85 mm stroke, fingers sliding along the tool y axis.
GRIPPER_STROKE = 0.085
FINGER_TRAVEL = GRIPPER_STROKE / 2
FINGER_HALF = np.array([0.011, 0.006, 0.025])  # finger box half-sizes (x, y = closing axis, z)
FINGER_TOP_Z = 0.100  # finger top, from the flange along the tool z axis
TCP_Z = 0.135  # TCP from the flange: between the pads, 1.5 cm above the fingertip ends
GRIPPER_MASS = 0.9


@dataclass(frozen=True)
class GripperParams:
    """Actuation of the gripper fingers (per finger)."""

    kp: float = 1500.0  # N/m
    force_limit: float = 35.0  # N; the pads squeeze with at most this
    damping: float = 20.0


@dataclass(frozen=True)
class ArmParams:
    """Position servo gains per joint, reflected rotor inertia and viscous damping."""

    kp: tuple[float, ...] = (6000.0, 6000.0, 4000.0, 1500.0, 1500.0, 1000.0)
    kv: tuple[float, ...] = (300.0, 300.0, 200.0, 60.0, 60.0, 40.0)
    armature: tuple[float, ...] = (0.5, 0.5, 0.3, 0.1, 0.1, 0.1)
    damping: tuple[float, ...] = (2.0, 2.0, 1.5, 0.5, 0.5, 0.5)
    torque_limit: tuple[float, ...] = (150.0, 150.0, 150.0, 28.0, 28.0, 28.0)


def _quat_rx(angle: float) -> list[float]:
    return [float(np.cos(angle / 2)), float(np.sin(angle / 2)), 0.0, 0.0]


def _box_inertia(mass: float, half: np.ndarray) -> list[float]:
    x, y, z = 2 * np.asarray(half)
    return [mass / 12 * (y * y + z * z), mass / 12 * (x * x + z * z), mass / 12 * (x * x + y * y)]


def _set_inertial(body: mujoco.MjsBody, mass: float, com: list[float], half: np.ndarray) -> None:
    body.mass = mass
    body.ipos = com
    body.inertia = _box_inertia(mass, half)
    body.explicitinertial = True


def _geom(body, gtype, size, rgba, **kw):
    g = body.add_geom()
    g.type = gtype
    g.size = list(size) + [0.0] * (3 - len(size))
    g.rgba = rgba
    for k, v in kw.items():
        setattr(g, k, v)
    return g


ARM_RGBA = [0.62, 0.66, 0.72, 1.0]
JOINT_RGBA = [0.20, 0.45, 0.75, 1.0]
GRIPPER_RGBA = [0.15, 0.15, 0.17, 1.0]


def add_ur5e(parent: mujoco.MjsBody, arm: ArmParams = ArmParams(), gripper: GripperParams = GripperParams(),
             spec: mujoco.MjSpec | None = None, prefix: str = "") -> None:
    """Attach the arm and gripper to `parent` (whose frame becomes the robot base frame).

    `spec` receives the actuators; `prefix` is prepended to every name.
    """
    assert spec is not None, "the actuators need the spec"
    cap, cyl, box = mujoco.mjtGeom.mjGEOM_CAPSULE, mujoco.mjtGeom.mjGEOM_CYLINDER, mujoco.mjtGeom.mjGEOM_BOX
    # Collision groups: the arm collides with the world (contype 1) but not with itself.
    arm_col = {"contype": 2, "conaffinity": 1}
    base = parent.add_body(name=prefix + BASE_BODY)
    _geom(base, cyl, [0.075, 0.045], JOINT_RGBA, pos=[0, 0, 0.045], **arm_col)
    _set_inertial(base, 4.0, [0, 0, 0.045], np.array([0.075, 0.075, 0.045]))

    # Physical offsets of the links along the joint axes (they sum to d4): shoulder 0.138,
    # elbow -0.131, wrist 0.127. They only place geometry; kinematics is the DH chain.
    shoulder_off, elbow_off = 0.138, 0.138 - 0.131

    body = base
    placements = [([0, 0, 0], [1, 0, 0, 0])]
    for i in range(5):
        pos = [DH_A[i], 0.0, DH_D[i]]
        placements.append((pos, _quat_rx(DH_ALPHA[i])))
    links = []
    for i, (pos, quat) in enumerate(placements):
        body = body.add_body(name=prefix + ARM_BODIES[i], pos=pos, quat=quat)
        j = body.add_joint(name=prefix + ARM_JOINTS[i])
        j.type = mujoco.mjtJoint.mjJNT_HINGE
        j.axis = [0, 0, 1]
        j.range = [float(JOINT_LOWER[i]), float(JOINT_UPPER[i])]
        j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        j.armature = arm.armature[i]
        _set_damping(j, arm.damping[i])
        body.gravcomp = 1.0  # the real controller compensates gravity in its servo loop
        links.append(body)

    shoulder, upper, fore, w1, w2, w3 = links
    _geom(shoulder, cyl, [0.06, 0.075], JOINT_RGBA, pos=[0, 0, 0.09], **arm_col)
    _set_inertial(shoulder, LINK_MASSES[0], [0, 0, 0.1], np.array([0.06, 0.06, 0.07]))
    _geom(upper, cyl, [0.06, 0.07], JOINT_RGBA, pos=[0, 0, shoulder_off / 2], **arm_col)
    _geom(upper, cap, [0.054], ARM_RGBA, fromto=[-0.06, 0, shoulder_off, -0.37, 0, shoulder_off], **arm_col)
    _set_inertial(upper, LINK_MASSES[1], [-0.2125, 0, shoulder_off], np.array([0.24, 0.055, 0.055]))
    _geom(fore, cyl, [0.05, (shoulder_off - elbow_off) / 2 + 0.04], JOINT_RGBA,
          pos=[0, 0, (shoulder_off + elbow_off) / 2], **arm_col)
    _geom(fore, cap, [0.042], ARM_RGBA, fromto=[-0.06, 0, elbow_off, -0.34, 0, elbow_off], **arm_col)
    _set_inertial(fore, LINK_MASSES[2], [-0.2, 0, elbow_off], np.array([0.2, 0.04, 0.04]))
    _geom(w1, cyl, [0.042, 0.06], JOINT_RGBA, pos=[0, 0, 0.07], **arm_col)
    _set_inertial(w1, LINK_MASSES[3], [0, 0, 0.09], np.array([0.04, 0.04, 0.05]))
    _geom(w2, cyl, [0.042, 0.05], JOINT_RGBA, pos=[0, 0, 0.05], **arm_col)
    _set_inertial(w2, LINK_MASSES[4], [0, 0, 0.06], np.array([0.04, 0.04, 0.05]))
    _geom(w3, cyl, [0.042, 0.035], JOINT_RGBA, pos=[0, 0, 0.06], **arm_col)
    _set_inertial(w3, LINK_MASSES[5], [0, 0, 0.07], np.array([0.04, 0.04, 0.02]))

    # Tool flange: DH row 6 (d6 along z). The gripper hangs from it along the tool z axis.
    tool = w3.add_body(name=prefix + "gripper_base", pos=[0, 0, DH_D[5]])
    _geom(tool, cyl, [0.038, 0.02], GRIPPER_RGBA, pos=[0, 0, 0.02], **arm_col)
    _geom(tool, box, [0.022, 0.052, 0.03], GRIPPER_RGBA, pos=[0, 0, 0.07], **arm_col)
    _set_inertial(tool, GRIPPER_MASS - 0.2, [0, 0, 0.06], np.array([0.03, 0.05, 0.05]))
    tool.gravcomp = 1.0
    tcp = tool.add_site(name=prefix + TCP_SITE, pos=[0, 0, TCP_Z])
    tcp.size = [0.004, 0, 0]
    tcp.group = 4

    pad = {
        "contype": 2,
        "conaffinity": 1,
        "condim": 4,
        "friction": [1.6, 0.02, 0.002],
        "solref": [0.004, 1.0],
        "solimp": [0.95, 0.99, 0.001, 0.5, 2.0],
        "priority": 1,
    }
    for side, sign in (("left", 1.0), ("right", -1.0)):
        # Finger frame: its inner face lies on y = 0 of the finger body; open at +-travel.
        finger = tool.add_body(name=f"{prefix}{side}_finger", pos=[0, sign * FINGER_TRAVEL, 0])
        fj = finger.add_joint(name=f"{prefix}{side}_finger_joint")
        fj.type = mujoco.mjtJoint.mjJNT_SLIDE
        fj.axis = [0, -sign, 0]  # positive joint value closes the finger
        fj.range = [0.0, FINGER_TRAVEL]
        fj.limited = mujoco.mjtLimited.mjLIMITED_TRUE
        _set_damping(fj, gripper.damping)
        fj.armature = 0.01
        fz = FINGER_TOP_Z + FINGER_HALF[2]
        _geom(finger, box, FINGER_HALF, [0.3, 0.3, 0.32, 1], pos=[0, sign * FINGER_HALF[1], fz], **pad)
        # A slim link from the palm to the finger, visual only.
        _geom(finger, box, [0.008, 0.004, 0.006], GRIPPER_RGBA,
              pos=[0, sign * 0.004, FINGER_TOP_Z - 0.004], contype=0, conaffinity=0)
        _set_inertial(finger, 0.1, [0, sign * FINGER_HALF[1], fz], FINGER_HALF)
        finger.gravcomp = 1.0
        tip = finger.add_site(name=f"{prefix}{side}_fingertip", pos=[0, 0, TCP_Z])
        tip.size = [0.003, 0, 0]
        tip.group = 4

    for i, name in enumerate(ARM_JOINTS):
        act = spec.add_actuator()
        act.name = prefix + name.replace("_joint", "")
        act.target = prefix + name
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        _make_position_servo(act, arm.kp[i], arm.kv[i], (float(JOINT_LOWER[i]), float(JOINT_UPPER[i])),
                             arm.torque_limit[i])
    for name in FINGER_JOINTS:
        act = spec.add_actuator()
        act.name = prefix + name.replace("_joint", "")
        act.target = prefix + name
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        _make_position_servo(act, gripper.kp, 0.0, (0.0, FINGER_TRAVEL), gripper.force_limit)


def _set_damping(joint: mujoco.MjsJoint, value: float) -> None:
    """Linear joint damping: a scalar on MuJoCo 3.x, the first of three coefficients on 4.x."""
    current = joint.damping
    if np.ndim(current):
        joint.damping = [value, *list(current)[1:]]
    else:
        joint.damping = value


def _make_position_servo(act, kp: float, kv: float, ctrlrange: tuple[float, float], force_limit: float) -> None:
    """A PD position servo written through the raw gain/bias fields (same on MuJoCo 3.3 and 4.x)."""
    act.gaintype = mujoco.mjtGain.mjGAIN_FIXED
    act.biastype = mujoco.mjtBias.mjBIAS_AFFINE
    gain = np.zeros(10)
    gain[0] = kp
    bias = np.zeros(10)
    bias[1], bias[2] = -kp, -kv
    act.gainprm = gain
    act.biasprm = bias
    act.ctrlrange = list(ctrlrange)
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-force_limit, force_limit]
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE


def robot_spec() -> mujoco.MjSpec:
    """A spec holding only the arm and gripper on a fixed base at the world origin."""
    spec = mujoco.MjSpec()
    spec.modelname = "ur5e_gripper"
    spec.compiler.degree = False
    add_ur5e(spec.worldbody, spec=spec)
    return spec


def robot_mjcf() -> str:
    """MJCF text of the arm alone (what pinocchio loads)."""
    spec = robot_spec()
    spec.compile()
    return spec.to_xml()


def gripper_to_finger(position: float) -> float:
    """Gripper command in [0, 1] (1 closed) to one finger's joint travel (m)."""
    return float(np.clip(position, 0.0, 1.0)) * FINGER_TRAVEL


def finger_to_gripper(travel: float) -> float:
    """One finger's joint travel (m) to the gripper opening in [0, 1]. Read every servo cycle:
    min/max on a float is np.clip without its dispatch cost (the same value, NaN included)."""
    return float(min(max(travel / FINGER_TRAVEL, 0.0), 1.0))
