"""The stand-in's world: a table with the UR5e mounted on it, a camera, lights and a floor.

The world frame *is* the robot base frame (the arm is mounted at the origin with no rotation),
so every pose the stand-in reports is already in the base frame, as on the real arm. The
table top is the plane z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from sgdapp.drivers.ur5e.model import add_ur5e
from sgdapp.sim.camera import CameraConfig, mujoco_camera_pose
from sgdapp.sim.menagerie import attach_visuals, menagerie_root

ROBOT_LABEL = 255  # label-image value of the arm and gripper
TABLE_HALF = (0.55, 0.65, 0.03)  # table half-sizes (x, y, thickness)
TABLE_CENTRE = (0.35, 0.0)
PHYSICS_TIMESTEP = 0.002  # 500 Hz, the UR e-Series controller rate


@dataclass(frozen=True)
class Hole:
    """A square opening in the table top (sweep-into), with a catch tray below it."""

    centre: tuple[float, float]
    half: float


def _box(body, name, half, pos, rgba, **kw):
    g = body.add_geom(name=name)
    g.type = mujoco.mjtGeom.mjGEOM_BOX
    g.size = list(half)
    g.pos = list(pos)
    g.rgba = rgba
    for k, v in kw.items():
        setattr(g, k, v)
    return g


TABLE_RGBA = [0.72, 0.62, 0.50, 1.0]


def add_table(spec: mujoco.MjSpec, hole: Hole | None = None) -> None:
    """The table top as one box, or as four boxes around `hole`."""
    wb = spec.worldbody
    hx, hy, ht = TABLE_HALF
    cx, cy = TABLE_CENTRE
    z = -ht
    if hole is None:
        _box(wb, "table", [hx, hy, ht], [cx, cy, z], TABLE_RGBA)
        return
    (ox, oy), h = hole.centre, hole.half
    x0, x1, y0, y1 = cx - hx, cx + hx, cy - hy, cy + hy
    pieces = {
        "table_left": (x0, x1, y0, oy - h),
        "table_right": (x0, x1, oy + h, y1),
        "table_near": (x0, ox - h, oy - h, oy + h),
        "table_far": (ox + h, x1, oy - h, oy + h),
    }
    for name, (a, b, c, d) in pieces.items():
        _box(wb, name, [(b - a) / 2, (d - c) / 2, ht], [(a + b) / 2, (c + d) / 2, z], TABLE_RGBA)


def add_floor(spec: mujoco.MjSpec) -> None:
    g = spec.worldbody.add_geom(name="floor")
    g.type = mujoco.mjtGeom.mjGEOM_PLANE
    g.size = [3, 3, 0.1]
    g.pos = [0, 0, -0.75]
    g.rgba = [0.35, 0.37, 0.40, 1]


def new_spec(camera: CameraConfig, name: str, menagerie: str | None = None) -> mujoco.MjSpec:
    """A spec with physics options, the floor, lights, the robot and the camera; no table.

    `menagerie` (or $SGDAPP_MENAGERIE) points at a local MuJoCo Menagerie for mesh visuals.
    """
    spec = mujoco.MjSpec()
    spec.modelname = name
    spec.compiler.degree = False
    opt = spec.option
    opt.timestep = PHYSICS_TIMESTEP
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = 10.0  # stiff friction for reliable grasps
    vis = spec.visual
    vis.global_.offwidth = max(640, camera.width)
    vis.global_.offheight = max(480, camera.height)
    # MuJoCo's clip planes are fractions of the model extent: fix the extent so they are metres.
    spec.stat.extent = 1.0
    vis.map.znear = camera.near
    vis.map.zfar = camera.far
    # Software rendering: no multisampling and coarse tessellation keep a frame to a few ms.
    vis.quality.offsamples = 0
    vis.quality.numslices = 16
    vis.quality.numstacks = 8
    vis.quality.numquads = 1
    vis.headlight.ambient = [0.35, 0.35, 0.35]
    vis.headlight.diffuse = [0.45, 0.45, 0.45]
    add_floor(spec)
    light = spec.worldbody.add_light(name="key")
    light.pos = [0.6, -0.6, 2.0]
    light.dir = [-0.2, 0.3, -1.0]
    light.diffuse = [0.6, 0.6, 0.6]
    add_ur5e(spec.worldbody, spec=spec)
    root = menagerie_root(menagerie)
    if root is not None:
        attach_visuals(spec, root)
    pos, quat = mujoco_camera_pose(camera.nominal_pose)
    cam = spec.worldbody.add_camera(name=camera.name, pos=pos.tolist(), quat=quat.tolist())
    cam.fovy = camera.fovy_deg
    return spec


def subtree_bodies(model: mujoco.MjModel, root: int) -> set[int]:
    out = {root}
    for b in range(model.nbody):
        p = b
        while p != 0:
            if p == root:
                out.add(b)
                break
            p = int(model.body_parentid[p])
    return out


def geom_labels(model: mujoco.MjModel, labelled_bodies: list[str]) -> np.ndarray:
    """Per-geom label lookup (ngeom + 1 entries; the last one, for "no geom", is 0).

    Task bodies get 1..N in the order given; every geom of the robot gets ROBOT_LABEL.
    """
    lut = np.zeros(model.ngeom + 1, dtype=np.int32)
    robot = subtree_bodies(model, model.body("base").id)
    label_of_body = {}
    for label, name in enumerate(labelled_bodies, start=1):
        for b in subtree_bodies(model, model.body(name).id):
            label_of_body[b] = label
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        if b in robot:
            lut[g] = ROBOT_LABEL
        elif b in label_of_body:
            lut[g] = label_of_body[b]
    return lut
