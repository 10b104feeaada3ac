"""Menagerie mesh visuals: found by alignment, visual only, hidden primitives still collide."""

import numpy as np
import pytest
from sgdapp.sim.env import SimConfig, SimEnv
from sgdapp.sim.scene import ROBOT_LABEL

# A stand-in for a local Menagerie copy: the UR5e's published link layout (URDF-style frames,
# joint axes along y or z, its world turned by 90 degrees about z), each link drawn by a small
# tetrahedron mesh. Offsets are the rounded ones Menagerie's model uses.
LINKS = [  # name, parent, pos, quat, joint axis
    ("shoulder_link", "base", (0, 0, 0.163), (1, 0, 0, 0), (0, 0, 1)),
    ("upper_arm_link", "shoulder_link", (0, 0.138, 0), (1, 0, 1, 0), (0, 1, 0)),
    ("forearm_link", "upper_arm_link", (0, -0.131, 0.425), (1, 0, 0, 0), (0, 1, 0)),
    ("wrist_1_link", "forearm_link", (0, 0, 0.392), (1, 0, 1, 0), (0, 1, 0)),
    ("wrist_2_link", "wrist_1_link", (0, 0.127, 0), (1, 0, 0, 0), (0, 0, 1)),
    ("wrist_3_link", "wrist_2_link", (0, 0, 0.1), (1, 0, 0, 0), (0, 1, 0)),
]
JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
          "wrist_3_joint"]
TETRA = "v 0 0 0\nv 0.03 0 0\nv 0 0.03 0\nv 0 0 0.03\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"


def fake_menagerie(root, world_quat=(1, 0, 0, 1)):
    import mujoco

    folder = root / "universal_robots_ur5e"
    (folder / "assets").mkdir(parents=True)
    spec = mujoco.MjSpec()
    spec.meshdir = "assets"
    spec.modelfiledir = str(folder) + "/"
    bodies = {}
    base = spec.worldbody.add_body(name="base", quat=list(world_quat))
    bodies["base"] = base
    for i, (name, parent, pos, quat, axis) in enumerate([("base", None, None, None, None), *LINKS]):
        (folder / "assets" / f"{name}.obj").write_text(TETRA)
        m = spec.add_mesh(name=name)
        m.file = f"{name}.obj"
        if i > 0:
            b = bodies[parent].add_body(name=name, pos=list(pos), quat=list(quat))
            j = b.add_joint(name=JOINTS[i - 1])
            j.axis = list(axis)
            bodies[name] = b
        g = bodies[name].add_geom(meshname=name, type=mujoco.mjtGeom.mjGEOM_MESH, contype=0, conaffinity=0)
        g.group = 2
    (folder / "ur5e.xml").write_text(spec.to_xml())
    return root


def test_meshes_attach_to_the_right_links(tmp_path):
    root = fake_menagerie(tmp_path)
    env = SimEnv("pick-place", SimConfig(menagerie=str(root)))
    m = env.model
    mesh_geoms = [g for g in range(m.ngeom) if m.geom_type[g] == 7]  # mjGEOM_MESH
    assert len(mesh_geoms) == 7
    assert all(m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0 for g in mesh_geoms)
    # each mesh follows its link: its pose relative to the link body does not change with q
    env.reset(0)
    obs = env.observe()
    assert (obs.labels == ROBOT_LABEL).sum() > 0
    # the primitives of the arm are hidden from the camera but still collide
    arm_prims = [g for g in range(m.ngeom) if m.body(m.geom_bodyid[g]).name == "upper_arm_link"
                 and m.geom_type[g] != 7]
    assert arm_prims and all(m.geom_group[g] == 3 and m.geom_contype[g] for g in arm_prims)
    # every mesh is where the Menagerie model itself draws it, for any joint configuration
    import mujoco

    theirs = mujoco.MjModel.from_xml_path(str(root / "universal_robots_ur5e" / "ur5e.xml"))
    td = mujoco.MjData(theirs)
    # The DH base is the controller frame, 180 degrees from the URDF base_link that their world turns
    # by 90 degrees: a further +90 degrees about z maps their world onto ours.
    W = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(-2, 2, 6)
        env.robot.reset_to(q)
        td.qpos[:6] = q
        mujoco.mj_kinematics(theirs, td)
        for g in mesh_geoms:
            link = m.body(m.geom_bodyid[g]).name
            tg = next(k for k in range(theirs.ngeom) if theirs.body(theirs.geom_bodyid[k]).name == link)
            assert np.linalg.norm(env.data.geom_xpos[g] - W @ td.geom_xpos[tg]) < 0.004, link


def test_a_model_that_does_not_line_up_is_refused(tmp_path, caplog):
    root = fake_menagerie(tmp_path, world_quat=(0.9, 0.3, 0.1, 0.2))  # tilted: no quarter turn fits
    env = SimEnv("push", SimConfig(menagerie=str(root)))
    assert not any(env.model.geom_type == 7)
    assert "does not line up" in caplog.text


@pytest.mark.parametrize("value", ["", "/nonexistent/menagerie"])
def test_no_menagerie_means_primitives(value, monkeypatch):
    monkeypatch.setenv("SGDAPP_MENAGERIE", value)
    env = SimEnv("push", SimConfig())
    assert not any(env.model.geom_type == 7)
