"""The MuJoCo UR5e stand-in: determinism, tasks, regions, camera geometry, grasping."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from sgdapp.drivers.interfaces import Action, Camera, Robot, RobotError
from sgdapp.drivers.kinematics import tool_down_pose
from sgdapp.sim.camera import CameraConfig, parse_offset
from sgdapp.sim.env import SimConfig, SimEnv
from sgdapp.sim.experts import PickPlaceExpert, make_expert, run_expert_episode
from sgdapp.sim.scene import ROBOT_LABEL
from sgdapp.sim.tasks import CUBE_HALF, TASKS, Region

TASK_NAMES = list(TASKS)


def backproject(depth, K, T):
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    pts = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    return pts @ T[:3, :3].T + T[:3, 3], v, u


@pytest.fixture(scope="module")
def pick_env():
    env = SimEnv("pick-place", SimConfig())
    yield env
    env.close()


def test_stand_in_implements_the_driver_interfaces(pick_env):
    assert isinstance(pick_env.robot, Robot)
    assert isinstance(pick_env.camera, Camera)


def test_same_seed_same_start_and_same_frames():
    a, b = SimEnv("push", SimConfig()), SimEnv("push", SimConfig())
    oa, ob = a.reset(7), b.reset(7)
    np.testing.assert_array_equal(oa.rgb, ob.rgb)
    np.testing.assert_array_equal(oa.depth, ob.depth)
    np.testing.assert_array_equal(oa.labels, ob.labels)
    np.testing.assert_array_equal(a.object_pos(), b.object_pos())
    for _ in range(5):
        act = Action(np.array([0.01, -0.01, -0.01]), 1.0)
        oa, ob = a.step(act), b.step(act)
    np.testing.assert_array_equal(oa.rgb, ob.rgb)
    np.testing.assert_array_equal(oa.q, ob.q)
    # and a different seed gives a different scene
    assert not np.allclose(a.reset(8).depth, ob.depth)
    a.close()
    b.close()


def test_label_image_has_objects_robot_and_background(pick_env):
    obs = pick_env.reset(0)
    present = set(np.unique(obs.labels).tolist())
    assert {0, 1, 2, ROBOT_LABEL} <= present
    assert obs.labels.shape == obs.depth.shape == obs.rgb.shape[:2]
    assert obs.rgb.dtype == np.uint8 and obs.depth.dtype == np.float32


@pytest.mark.parametrize("task", TASK_NAMES)
def test_success_false_at_start_true_at_expert_end(task):
    env = SimEnv(task, SimConfig(render=False))
    for seed in (11, 12):
        env.reset(seed)
        assert not env.success()
        result = run_expert_episode(env, seed)
        assert result.success and env.success(), f"{task} seed {seed}"
        assert result.steps < env.max_steps


@pytest.mark.parametrize("task", TASK_NAMES)
def test_region_scaling_covers_the_scaled_box_and_stays_reachable(task):
    env = SimEnv(task, SimConfig(render=False, region_scale=6.0))
    obj_region, _ = env.task.regions(6.0)
    base = env.task.object_region
    assert np.isclose(np.prod(2 * np.array(obj_region.half)), 6 * np.prod(2 * np.array(base.half)))
    starts = []
    for seed in range(150):
        env.reset(seed)
        starts.append(env.object_pos()[:2])
    starts = np.array(starts)
    assert all(obj_region.contains(s, tol=1e-3) for s in starts)
    span = (starts.max(0) - starts.min(0)) / (2 * np.array(obj_region.half))
    assert np.all(span > 0.85), span  # samples spread over the whole scaled box
    # every corner of the scaled start region can be grasped from above
    for corner in [obj_region.low, obj_region.high, [obj_region.low[0], obj_region.high[1]],
                   [obj_region.high[0], obj_region.low[1]]]:
        for z in (CUBE_HALF, 0.15):
            env.kinematics.ik(tool_down_pose(np.array([corner[0], corner[1], z]), env.home_yaw),
                              env.robot.joint_command)


def test_region_scale_must_be_positive():
    with pytest.raises(ValueError):
        Region((0, 0), (1, 1)).scaled(0)
    with pytest.raises(ValueError):
        SimConfig(region_scale=-1)


@pytest.mark.parametrize("offset", [(0.08, 0, 0, 0, 0, 0), (0, -0.07, 0.05, 0, 0, 0), (0, 0, 0, 12, 0, 0),
                                    (0, 0, 0, 0, -12, 0), (0, 0, 0, 0, 0, 15)])
def test_moved_camera_backprojects_to_the_same_world_points(offset):
    env = SimEnv("pick-place", SimConfig(camera_offset=offset))
    env.reset(3)
    cube = env.object_pos()
    nominal = SimEnv("pick-place", SimConfig())
    nominal.reset(3)
    clouds = []
    for e in (nominal, env):
        obs = e.observe()
        pts, v, u = backproject(obs.depth, obs.K, obs.T_base_camera)
        on_cube = obs.labels[v, u] == 1
        assert on_cube.sum() > 20
        # every cube pixel lands on the cube's surface (within 5 mm)
        inf_norm = np.abs(pts[on_cube] - cube).max(1)
        assert np.all(inf_norm < CUBE_HALF + 0.005)
        assert np.all(inf_norm > CUBE_HALF - 0.005)
        table = (obs.labels[v, u] == 0) & (np.abs(pts[:, 2]) < 0.02)
        clouds.append(pts[table])
        # table pixels lie on the plane z = 0
        assert np.median(np.abs(pts[table][:, 2])) < 0.002
    if offset != (0,) * 6:
        assert not np.allclose(nominal.camera_info.T_base_camera, env.camera_info.T_base_camera)
    env.close()
    nominal.close()


def test_camera_rotation_turns_about_the_look_at_point():
    cfg = CameraConfig(offset=(0, 0, 0, 0, 0, 30))
    nominal = CameraConfig()
    pivot = np.array(cfg.look_at)
    d_nom = np.linalg.norm(nominal.T_base_camera[:3, 3] - pivot)
    d_rot = np.linalg.norm(cfg.T_base_camera[:3, 3] - pivot)
    assert np.isclose(d_nom, d_rot)
    # the optical axis still points at the pivot
    ray = pivot - cfg.T_base_camera[:3, 3]
    assert np.allclose(ray / np.linalg.norm(ray), cfg.T_base_camera[:3, 2])


def test_parse_offset_rejects_bad_text():
    assert parse_offset("0.1,0,0,0,0,5") == (0.1, 0, 0, 0, 0, 5)
    for bad in ("1,2,3", "a,b,c,d,e,f", "nan,0,0,0,0,0"):
        with pytest.raises(ValueError):
            parse_offset(bad)


def test_grasp_and_lift_holds_for_two_seconds():
    env = SimEnv("pick-place", SimConfig(render=False))
    obs = env.reset(5)
    expert = make_expert(env)
    assert isinstance(expert, PickPlaceExpert)
    while expert.phase < 4:
        obs = env.step(expert.act(obs))
        assert not env.done
    tcp0 = obs.tcp[:3, 3].copy()
    offset0 = env.object_pos() - tcp0
    assert env.object_pos()[2] > 0.08  # lifted off the table
    for _ in range(20):  # 2 s at 10 Hz, holding still, gripper closed
        obs = env.step(Action(np.zeros(3), 1.0))
    slip = np.linalg.norm(env.object_pos() - obs.tcp[:3, 3] - offset0)
    assert slip < 0.005
    assert env.object_pos()[2] > 0.08
    # and a move with the object keeps it too
    for _ in range(10):
        obs = env.step(Action(np.array([0.0, 0.02, 0.0]), 1.0))
    assert np.linalg.norm(env.object_pos() - obs.tcp[:3, 3] - offset0) < 0.01


def test_nan_action_is_refused_and_the_arm_holds(pick_env):
    pick_env.reset(0)
    q_before = pick_env.robot.state().q
    with pytest.raises(ValueError):
        pick_env.step(Action(np.array([np.nan, 0, 0]), 0.0))
    np.testing.assert_allclose(pick_env.robot.joint_command, q_before, atol=1e-6)


def test_robot_refuses_bad_joint_targets(pick_env):
    pick_env.reset(0)
    with pytest.raises(RobotError):
        pick_env.robot.servo_joints(np.full(6, np.nan))
    with pytest.raises(RobotError):
        pick_env.robot.servo_joints(np.array([0, 0, 4.0, 0, 0, 0]))  # elbow past pi
    with pytest.raises(RobotError):
        pick_env.robot.servo_tcp(tool_down_pose(np.array([2.0, 0, 0.2])))


def test_servo_is_rate_limited_like_the_controller(pick_env):
    pick_env.reset(0)
    r = pick_env.robot
    q0 = r.state().q
    r.servo_joints(q0 + np.array([1.0, 0, 0, 0, 0, 0]))  # a 1 rad jump
    for _ in range(50):  # 0.1 s
        r.sync()
    moved = abs(r.state().q[0] - q0[0])
    assert 0.1 < moved < np.pi * 0.1 + 0.02  # at most 180 deg/s
    for _ in range(250):  # 0.5 s more: it gets there
        r.sync()
    assert abs(r.state().q[0] - q0[0] - 1.0) < 0.01


def run_cli(*args, env=None):
    e = dict(os.environ, **(env or {}))
    return subprocess.run([sys.executable, "-m", "sgdapp.app.cli", *args], capture_output=True, text=True,
                          env=e, timeout=240)


def test_cli_sim_check_prints_the_json_keys():
    # MUJOCO_GL unset, as in a user's shell: the CLI must choose a headless backend itself
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    r = subprocess.run([sys.executable, "-m", "sgdapp.app.cli", "sim", "check", "--task", "push", "--episodes", "2",
                        "--seed", "40", "--json"], capture_output=True, text=True, env=env, timeout=240)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert {"task", "episodes", "successes", "success_rate", "mean_steps", "step_ms", "render_ms"} <= set(report)
    assert report["episodes"] == 2 and report["task"] == "push"
    assert 0 <= report["success_rate"] <= 1 and report["render_ms"] > 0


def test_cli_sim_render_writes_three_panels(tmp_path):
    out = tmp_path / "view.png"
    r = run_cli("sim", "render", "--task", "sweep-into", "--camera-offset", "0,0,0.05,0,0,10", "--out", str(out))
    assert r.returncode == 0, r.stderr
    from PIL import Image

    img = Image.open(out)
    assert img.size == (3 * 320, 240)


@pytest.mark.parametrize("args, needle", [
    (("sim", "check", "--task", "fly", "--episodes", "1"), "unknown task"),
    (("sim", "check", "--task", "push", "--region-scale", "0"), "region scale"),
    (("sim", "render", "--task", "push", "--camera-offset", "1,2", "--out", "x.png"), "6 numbers"),
])
def test_cli_bad_input_exits_non_zero_with_a_clear_message(args, needle):
    r = run_cli(*args)
    assert r.returncode != 0
    assert needle in r.stderr


def test_cli_without_an_opengl_backend_says_what_to_install(tmp_path):
    r = run_cli("sim", "render", "--task", "push", "--out", str(tmp_path / "x.png"), env={"MUJOCO_GL": "bogus"})
    assert r.returncode == 2
    assert "MUJOCO_GL" in r.stderr and "apt-get install" in r.stderr
    assert "Traceback" not in r.stderr
