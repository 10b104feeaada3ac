"""Optional Menagerie UR5e meshes as visuals on the stand-in's arm.

When a local copy of MuJoCo Menagerie is given (`SGDAPP_MENAGERIE=/path/to/mujoco_menagerie`
or `SimConfig(menagerie=...)`), the UR5e's meshes are attached to our DH-exact links as
visual-only geoms and our primitive geoms are hidden from the camera (they still collide), so
pictures look like the real arm while kinematics and physics stay ours. Nothing is downloaded.

Menagerie's link frames differ from the DH frames, and its world frame is turned about z.
The alignment is found, not assumed: for each quarter turn W about z, the wrist-3 origins of
both models (the same physical point, the wrist centre) are compared over random joint
configurations; the W that makes them agree within 3 mm is used, and the per-link offsets
C_i = T_ours_i^-1 W T_menagerie_i follow at q = 0. If no W agrees, the meshes are not used and
a warning says why. The gripper keeps its primitive geometry (the 2F-85's linkage differs
from our slide fingers).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import mujoco
import numpy as np
from sgdapp.drivers.ur5e.model import ARM_BODIES, ARM_JOINTS, BASE_BODY, robot_mjcf

log = logging.getLogger(__name__)
ENV_VAR = "SGDAPP_MENAGERIE"
UR5E_XML = Path("universal_robots_ur5e") / "ur5e.xml"
HIDDEN_GROUP = 3  # not drawn by the renderer's default geom groups (0, 1, 2)
LINKS = (BASE_BODY, *ARM_BODIES)


def menagerie_root(explicit: str | None = None) -> Path | None:
    value = explicit or os.environ.get(ENV_VAR)
    if not value:
        return None
    root = Path(value).expanduser()
    return root if (root / UR5E_XML).is_file() else None


def _pose(data: mujoco.MjData, body: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = data.xmat[body].reshape(3, 3)
    T[:3, 3] = data.xpos[body]
    return T


def _rz(quarter: int) -> np.ndarray:
    a = quarter * np.pi / 2
    T = np.eye(4)
    T[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return T


def _set_q(model, data, q) -> None:
    for name, v in zip(ARM_JOINTS, q, strict=True):
        data.qpos[model.jnt_qposadr[model.joint(name).id]] = v
    mujoco.mj_kinematics(model, data)


def find_alignment(ours: mujoco.MjModel, theirs: mujoco.MjModel, samples: int = 12,
                   tolerance: float = 0.003) -> np.ndarray | None:
    """The quarter turn W (4x4) mapping their world to ours, or None if none fits."""
    rng = np.random.default_rng(0)
    qs = [np.zeros(6)] + [rng.uniform(-np.pi, np.pi, 6) for _ in range(samples)]
    d_ours, d_theirs = mujoco.MjData(ours), mujoco.MjData(theirs)
    w_ours, w_theirs = ours.body(ARM_BODIES[-1]).id, theirs.body(ARM_BODIES[-1]).id
    best, best_err = None, np.inf
    for k in range(4):
        W = _rz(k)
        err = 0.0
        for q in qs:
            _set_q(ours, d_ours, q)
            _set_q(theirs, d_theirs, q)
            p_theirs = W[:3, :3] @ d_theirs.xpos[w_theirs] + W[:3, 3]
            err = max(err, float(np.linalg.norm(d_ours.xpos[w_ours] - p_theirs)))
        if err < best_err:
            best, best_err = W, err
    if best_err > tolerance:
        log.warning("Menagerie UR5e does not line up with the DH model (%.1f mm off): meshes not used",
                    1e3 * best_err)
        return None
    return best


def attach_visuals(spec: mujoco.MjSpec, root: Path) -> bool:
    """Add Menagerie's arm meshes to `spec` (which holds our arm); True when attached."""
    xml = root / UR5E_XML
    try:
        their_spec = mujoco.MjSpec.from_file(str(xml))
        theirs = their_spec.compile()
    except Exception as exc:  # a broken or partial local copy: keep the primitives
        log.warning("cannot load %s (%s): meshes not used", xml, exc)
        return False
    ours = mujoco.MjModel.from_xml_string(robot_mjcf())
    W = find_alignment(ours, theirs)
    if W is None:
        return False
    d_ours, d_theirs = mujoco.MjData(ours), mujoco.MjData(theirs)
    _set_q(ours, d_ours, np.zeros(6))
    _set_q(theirs, d_theirs, np.zeros(6))
    mesh_dir = xml.parent / (their_spec.meshdir or "")
    added = set()
    for link in LINKS:
        try:
            tb = theirs.body(link).id
        except KeyError:
            continue
        C = np.linalg.inv(_pose(d_ours, ours.body(link).id)) @ W @ _pose(d_theirs, tb)
        target = spec.body(link)
        for g in range(theirs.ngeom):
            if theirs.geom_bodyid[g] != tb or theirs.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
                continue
            if theirs.geom_contype[g] or theirs.geom_conaffinity[g]:
                continue  # visuals only
            mesh_id = int(theirs.geom_dataid[g])
            mesh_name = f"menagerie_{theirs.mesh(mesh_id).name}"
            if mesh_name not in added:
                m = spec.add_mesh(name=mesh_name)
                m.file = str((mesh_dir / their_spec.meshes[mesh_id].file).resolve())
                added.add(mesh_name)
            # geom pose in their body -> in our body
            Tg = np.eye(4)
            R = np.zeros(9)
            mujoco.mju_quat2Mat(R, theirs.geom_quat[g])
            Tg[:3, :3], Tg[:3, 3] = R.reshape(3, 3), theirs.geom_pos[g]
            # MuJoCo re-centres a mesh on its inertial frame and folds that offset into the compiled
            # geom pose; take it back out, since our compiler will fold it in again.
            Tm = np.eye(4)
            Rm = np.zeros(9)
            mujoco.mju_quat2Mat(Rm, theirs.mesh_quat[mesh_id])
            Tm[:3, :3], Tm[:3, 3] = Rm.reshape(3, 3), theirs.mesh_pos[mesh_id]
            Tn = C @ Tg @ np.linalg.inv(Tm)
            quat = np.zeros(4)
            mujoco.mju_mat2Quat(quat, Tn[:3, :3].reshape(-1))
            geom = target.add_geom(name=f"{link}_mesh_{g}")
            geom.type = mujoco.mjtGeom.mjGEOM_MESH
            geom.meshname = mesh_name
            geom.pos, geom.quat = Tn[:3, 3].tolist(), quat.tolist()
            geom.rgba = theirs.geom_rgba[g].tolist() if theirs.geom_matid[g] < 0 else \
                theirs.mat_rgba[theirs.geom_matid[g]].tolist()
            geom.contype, geom.conaffinity, geom.group = 0, 0, 2
            geom.mass = 0.0
    if not added:
        return False
    # Hide the primitives of the links that now have meshes (they keep colliding).
    for link in LINKS:
        body = spec.body(link)
        for geom in body.geoms:
            if geom.type != mujoco.mjtGeom.mjGEOM_MESH:
                geom.group = HIDDEN_GROUP
    return True
