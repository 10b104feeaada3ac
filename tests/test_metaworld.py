"""The MetaWorld adapter, demos and evaluation (run in .venv-mw; skipped where MetaWorld is absent)."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("metaworld")
os.environ.setdefault("MUJOCO_GL", "egl")

from sgdapp.drivers.interfaces import Action
from sgdapp.policy.pointcloud import backproject
from sgdapp.sim.metaworld.env import (
    ROBOT_LABEL,
    TASKS,
    MetaWorldConfig,
    MetaWorldEnv,
    from_metaworld,
    to_metaworld,
)
from sgdapp.sim.scene import subtree_bodies


@pytest.fixture(scope="module")
def push():
    env = MetaWorldEnv("push")
    yield env
    env.close()


def geoms_of(env: MetaWorldEnv, bodies: set[int]) -> np.ndarray:
    m = env.model
    return np.array([g for g in range(m.ngeom) if int(m.geom_bodyid[g]) in bodies])


def distance_to_geoms(env: MetaWorldEnv, pts: np.ndarray, geoms: np.ndarray) -> np.ndarray:
    """Distance of each point outside the nearest geom's bounding sphere (0 inside): an
    independent reference from MuJoCo's own geom poses, not from our label lookup."""
    centres = env.data.geom_xpos[geoms]
    radii = env.model.geom_rbound[geoms]
    d = np.linalg.norm(pts[:, None, :] - centres[None], axis=2) - radii[None]
    return np.maximum(d.min(axis=1), 0.0)


@pytest.mark.parametrize("task", ["push", "coffee-pull"])
def test_object_points_land_on_the_objects(task):
    env = MetaWorldEnv(task)
    try:
        obs = env.reset(3)
        assert obs.depth.shape == (128, 128) and obs.rgb.shape == (128, 128, 3) and obs.depth.dtype == np.float32
        pts, lab = backproject(obs.depth, obs.K, obs.T_base_camera, obs.labels, 0.05, 3.0)
        for label, name in enumerate(TASKS[task].objects, start=1):
            mine = pts[lab == label]
            assert len(mine) >= 5, f"{name} not visible ({len(mine)} px; the puck is ~8 px at 128x128)"
            geoms = geoms_of(env, subtree_bodies(env.model, env.model.body(name).id))
            assert np.percentile(distance_to_geoms(env, mine, geoms), 95) < 0.005
        for label, name in enumerate(TASKS[task].goal_sites, start=len(TASKS[task].objects) + 1):
            mine = pts[lab == label]
            assert len(mine) >= 1, f"goal marker {name} not visible"
            site = env.model.site(name).id
            d = np.linalg.norm(mine - env.data.site_xpos[site], axis=1) - env.model.site_size[site][0]
            assert d.max() < 0.003  # on the marker sphere, from MuJoCo's own site pose
        robot = pts[lab == ROBOT_LABEL]
        assert len(robot) > 50
        robot_geoms = geoms_of(env, subtree_bodies(env.model, env.model.body("base").id))
        assert np.percentile(distance_to_geoms(env, robot, robot_geoms), 95) < 0.01
        assert set(np.unique(obs.labels)) <= {0, ROBOT_LABEL, *range(1, TASKS[task].n_labels + 1)}
    finally:
        env.close()


def test_h_is_tcp_and_finger_sites(push):
    obs = push.reset(0)
    for _ in range(5):
        obs = push.step(push.expert_action())
    right = push.data.site("rightEndEffector").xpos
    left = push.data.site("leftEndEffector").xpos
    np.testing.assert_allclose(obs.h[3:6], right, atol=1e-9)
    np.testing.assert_allclose(obs.h[6:9], left, atol=1e-9)
    np.testing.assert_allclose(obs.h[:3], push.env.tcp_center, atol=1e-9)
    np.testing.assert_allclose(obs.tcp[:3, 3], obs.h[:3])
    assert 0.0 <= obs.gripper <= 1.0


def test_gripper_state_follows_the_command(push):
    push.reset(1)
    for g in (1.0, 0.0):
        for _ in range(15):
            obs = push.step(Action(np.zeros(3), g))
        assert (obs.gripper > 0.8) if g else (obs.gripper < 0.2)


def test_action_conversion_round_trip_and_motion(push):
    rng = np.random.default_rng(0)
    for a in rng.uniform(-1, 1, (50, 4)):
        ours = from_metaworld(a, push.action_scale)
        assert np.all(np.abs(ours.delta_xyz) <= push.action_scale + 1e-12) and 0 <= ours.gripper <= 1
        np.testing.assert_allclose(to_metaworld(ours, push.action_scale), a, atol=1e-6)
    assert from_metaworld(np.array([0, 0, 0, 1.0]), 0.01).gripper == 1.0  # +1 grab effort = closed
    push.reset(2)
    before = push.data.mocap_pos[0].copy()
    delta = np.array([0.004, -0.003, 0.002])
    push.step(Action(delta, 0.0))
    np.testing.assert_allclose(push.data.mocap_pos[0] - before, delta, atol=1e-9)  # metres, MetaWorld world frame


def test_seeding_is_deterministic(push):
    a = push.reset(11).h, push.object_positions()["obj"]
    b = push.reset(12).h, push.object_positions()["obj"]
    c = push.reset(11).h, push.object_positions()["obj"]
    np.testing.assert_allclose(a[1], c[1])
    np.testing.assert_allclose(a[0], c[0])
    assert np.linalg.norm(a[1] - b[1]) > 1e-4


@pytest.mark.parametrize("task", ["pick-place-wall", "stick-pull", "sweep-into", "shelf-place", "coffee-pull"])
def test_fixed_bodies_are_the_ones_that_never_move(task):
    """TaskSpec.fixed is what the simulator does: those bodies stay put between scenes, the rest move."""
    from sgdapp.sim.metaworld.env import TASKS

    env = MetaWorldEnv(task)
    try:
        scenes = []
        for s in range(4):
            env.reset(s)
            scenes.append(env.object_positions())
    finally:
        env.close()
    spec = TASKS[task]
    for name in scenes[0]:
        spread = np.ptp(np.stack([p[name] for p in scenes]), axis=0).max()
        assert (spread < 1e-6) == (name in spec.fixed), (name, spread)
    names = (*spec.objects, *spec.goal_sites)
    assert [names[i - 1] for i in spec.fixed_labels] == list(spec.fixed)


def start_xy(env: MetaWorldEnv, seed: int) -> np.ndarray:
    env.reset(seed)
    return env.object_positions()["obj"][:2].copy()


def test_region_scale_widens_the_starts():
    starts = {}
    for k in (1.0, 4.0):
        env = MetaWorldEnv("push", MetaWorldConfig(region_scale=k))
        try:
            starts[k] = np.array([start_xy(env, s) for s in range(40)])
            lo, hi = env.nominal_region
        finally:
            env.close()
    span1 = np.ptp(starts[1.0], axis=0)
    span4 = np.ptp(starts[4.0], axis=0)
    assert np.all(starts[1.0] >= lo[:2] - 1e-9) and np.all(starts[1.0] <= hi[:2] + 1e-9)
    assert np.all(span4 > 1.5 * span1)  # sides grow by sqrt(4) = 2
    outside = (starts[4.0] < lo[:2]) | (starts[4.0] > hi[:2])
    assert outside.any(axis=1).mean() > 0.3


def test_the_near_view_moves_corner2_and_sees_ten_times_the_object():
    """`--view near` puts corner2 where the paper's code does (its orientation kept) at 256x256:
    the puck and goal marker get about ten times the pixels, and they still back-project onto
    the puck; camera offsets then apply about the moved camera."""
    from sgdapp.sim.metaworld.env import view_config

    cfg = view_config("near", "push")
    assert (cfg.width, cfg.height, cfg.camera_position) == (256, 256, (1.0, 0.195, 0.8))
    assert view_config("near", "pick-place").camera_position == (0.6, 0.295, 0.8)
    assert view_config("corner2", "push") == MetaWorldConfig()
    with pytest.raises(ValueError, match="unknown view"):
        view_config("top", "push")
    far, near = MetaWorldEnv("push"), MetaWorldEnv("push", cfg)
    moved = MetaWorldEnv("push", view_config("near", "push", camera_offset=(0.05, 0, 0, 0, 0, 0)))
    try:
        assert np.allclose(near.camera_info().T_base_camera[:3, 3], (1.0, 0.195, 0.8))
        assert np.allclose(near.camera_info().T_base_camera[:3, :3], far.camera_info().T_base_camera[:3, :3])
        assert np.allclose(moved.camera_info().T_base_camera[:3, 3], (1.05, 0.195, 0.8))
        a, b = far.reset(3), near.reset(3)
        for label in (1, 2):
            assert (b.labels == label).sum() >= 5 * (a.labels == label).sum() > 0
        pts, lab = backproject(b.depth, b.K, b.T_base_camera, b.labels, 0.05, 3.0)
        geoms = geoms_of(near, subtree_bodies(near.model, near.model.body("obj").id))
        assert np.percentile(distance_to_geoms(near, pts[lab == 1], geoms), 95) < 0.005
    finally:
        for env in (far, near, moved):
            env.close()


def test_camera_offset_moves_the_extrinsics_and_points_still_land():
    nominal = MetaWorldEnv("push")
    moved = MetaWorldEnv("push", MetaWorldConfig(camera_offset=(0.05, 0.0, 0.0, 0.0, 0.0, 10.0)))
    try:
        T0, T1 = nominal.camera_info().T_base_camera, moved.camera_info().T_base_camera
        assert np.linalg.norm(T1[:3, 3] - T0[:3, 3]) > 0.05
        obs = moved.reset(4)
        pts, lab = backproject(obs.depth, obs.K, obs.T_base_camera, obs.labels, 0.05, 3.0)
        geoms = geoms_of(moved, subtree_bodies(moved.model, moved.model.body("obj").id))
        assert np.percentile(distance_to_geoms(moved, pts[lab == 1], geoms), 95) < 0.005
    finally:
        nominal.close()
        moved.close()


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    from sgdapp.app.metaworld_run import record_demos

    out = tmp_path_factory.mktemp("mw") / "push"
    return out, record_demos("push", out, n=2)


def test_demos_are_successful_mcap_episodes(demos):
    from mcap.reader import make_reader
    from sgdapp.app.seeds import is_demo_seed
    from sgdapp.recorder.dataset import Dataset
    from sgdapp.recorder.reader import EpisodeReader

    out, rep = demos
    assert rep.successful == 2 and all(is_demo_seed(s) for s in rep.seeds)
    entries = Dataset.open(out).episodes()
    assert len(entries) == 2 and all(e.success for e in entries)
    for e in entries:
        with open(e.path, "rb") as f:  # the mcap package's own reader, not ours
            reader = make_reader(f)
            topics = {c.topic for c in reader.get_summary().channels.values()}
            counts = reader.get_summary().statistics.channel_message_counts
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert any("depth" in t for t in topics) and any("label" in t or "mask" in t for t in topics)
        assert max(counts.values()) >= e.frames
        assert any(json.loads(md.get("task", "null")) == "metaworld/push" for md in meta.values())
        with EpisodeReader(e.path) as ep:
            arr = ep.load_arrays()
            assert ep.metadata["extra"]["view"] == "corner2"  # what `metaworld eval --demos` checks
        assert len(arr) == e.frames and arr.labels is not None and (arr.labels == 1).any()
        assert np.all(np.abs(arr.action[:, :3]) <= 0.01 + 1e-9)
        assert np.all((arr.action[:, 3] >= 0) & (arr.action[:, 3] <= 1))
        assert np.linalg.norm(arr.h[:, 3:6] - arr.h[:, 6:9], axis=1).min() > 0.01  # two distinct fingertips


def test_hold_keeps_the_expert_recording_past_the_first_success(demos, tmp_path):
    from sgdapp.app.metaworld_run import DemoError, record_demos
    from sgdapp.recorder.dataset import Dataset
    from sgdapp.recorder.reader import EpisodeReader

    out, _ = demos
    cut = Dataset.open(out).episodes()[0]
    held_rep = record_demos("push", tmp_path / "held", n=1, first_seed=cut.seed, hold=7)
    held = Dataset.open(tmp_path / "held").episodes()[0]
    assert held.seed == cut.seed and held.success
    assert held.frames == cut.frames + 7  # the same demo, seven expert steps longer
    assert held_rep.mean_steps == cut.frames  # steps to the first success, as before
    with EpisodeReader(cut.path) as a, EpisodeReader(held.path) as b:
        first, longer = a.load_arrays(), b.load_arrays()
        assert b.metadata["extra"]["hold_steps"] == 7
    np.testing.assert_allclose(longer.action[: cut.frames], first.action)  # the expert is seeded: same start
    assert np.abs(longer.action[cut.frames:, :3]).sum() > 0  # it went on acting, not standing still
    with pytest.raises(DemoError, match="hold"):
        record_demos("push", tmp_path / "bad", n=1, hold=-1)


@pytest.fixture(scope="module")
def checkpoint(demos, tmp_path_factory):
    from sgdapp.app.cli import main

    ckpt = tmp_path_factory.mktemp("mwckpt") / "ckpt"
    rc = main(["train", str(demos[0]), "--out", str(ckpt), "--steps", "3", "--batch", "8", "--points", "64",
               "--threads", "1", "--headless"])
    assert rc == 0
    return ckpt


def test_demos_train_and_evaluate_on_disjoint_seeds(demos, checkpoint):
    from sgdapp.app.metaworld_run import evaluate

    rep = evaluate(checkpoint, "push", episodes=1, config=MetaWorldConfig(max_steps=6), demo_seeds=demos[1].seeds,
                   log=lambda _: None)
    assert rep.episodes == 1 and rep.per_episode[0]["steps"] == 6 and rep.per_episode[0]["error"] is None
    assert not set(rep.seeds) & set(demos[1].seeds)
    assert 0.0 <= rep.ci95_low <= rep.success_rate <= rep.ci95_high <= 1.0
    with pytest.raises(ValueError):
        evaluate(checkpoint, "push", episodes=1, config=MetaWorldConfig(max_steps=2), demo_seeds=rep.seeds)


def test_a_checkpoint_of_another_task_is_refused(checkpoint, capsys):
    """Its demos were MetaWorld push: pick-place, or the stand-in's push, is a mistake to say."""
    from sgdapp.app.cli import main

    assert json.loads((checkpoint / "provenance.json").read_text())["tasks"] == ["metaworld/push"]
    assert main(["metaworld", "eval", "--ckpt", str(checkpoint), "--task", "pick-place", "--episodes", "1"]) == 2
    assert "trained on metaworld/push demos, not metaworld/pick-place" in capsys.readouterr().err
    assert main(["eval", "--ckpt", str(checkpoint), "--task", "push", "--episodes", "1"]) == 2
    assert "trained on metaworld/push demos, not push" in capsys.readouterr().err


def test_the_expert_evaluates_on_the_same_scenes_through_the_cli(tmp_path, capsys):
    """`--expert` rolls MetaWorld's scripted policy through our rollout and action conversion: it
    solves push (its demos always do), on the evaluation seeds a checkpoint gets."""
    from sgdapp.app.cli import main
    from sgdapp.app.seeds import eval_seeds
    from sgdapp.sim.metaworld.expert import EXPERT

    out = tmp_path / "expert.json"
    assert main(["metaworld", "eval", "--expert", "--task", "push", "--episodes", "2", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["checkpoint"] == EXPERT and rep["seeds"] == eval_seeds(0, 2)
    assert rep["successes"] == 2 and all(e["steps"] < 200 for e in rep["per_episode"])
    with pytest.raises(SystemExit):
        main(["metaworld", "eval", "--expert", "--ckpt", str(tmp_path), "--task", "push"])
    assert "not allowed with" in capsys.readouterr().err


def in_box(pts: np.ndarray, box) -> np.ndarray:
    box = np.asarray(box, np.float32)
    return np.all((pts >= box[:3]) & (pts <= box[3:]), axis=1)


def hand_points(env: MetaWorldEnv, pts: np.ndarray, lab: np.ndarray) -> np.ndarray:
    """Robot points on the hand and fingers (inside their geoms' bounding spheres, from MuJoCo's poses)."""
    hand = geoms_of(env, subtree_bodies(env.model, env.model.body("hand").id))
    robot = lab == ROBOT_LABEL
    on_hand = np.zeros(len(pts), bool)
    on_hand[robot] = distance_to_geoms(env, pts[robot], hand) == 0.0
    return on_hand


def table_top_and_floor(env: MetaWorldEnv) -> tuple[float, float]:
    """z of the table top (the highest face of `tablelink`'s boxes) and of the floor plane, from the model."""
    m, d = env.model, env.data
    body = m.body("tablelink").id
    top = max(d.geom_xpos[g][2] + m.geom_size[g][2] for g in range(m.ngeom)
              if m.geom_bodyid[g] == body and m.geom_type[g] == 6)  # boxes
    return float(top), float(d.geom("floor").xpos[2])


@pytest.mark.parametrize("task", ["push", "pick-place"])
def test_the_workspace_crop_keeps_objects_goal_and_hand_and_drops_floor_and_table(task):
    from sgdapp.sim.metaworld.env import TASK_CROPS, WORKSPACE_CROP, workspace_crop

    box = workspace_crop(task)
    assert box == WORKSPACE_CROP and task not in TASK_CROPS
    spec = TASKS[task]
    for k in (1.0, 4.0):
        env = MetaWorldEnv(task, MetaWorldConfig(region_scale=k))
        try:
            top, floor_z = table_top_and_floor(env)
            assert top == pytest.approx(0.0, abs=1e-9) and floor_z < -0.9
            for seed in (1_000_000, 1_000_001, 1_000_002):
                obs = env.reset(seed)
                pts, lab = backproject(obs.depth, obs.K, obs.T_base_camera, obs.labels, 0.05, 3.0)
                inside = in_box(pts, box)
                for label in range(1, spec.n_labels + 1):  # the object, then its goal marker
                    seen = lab == label
                    assert seen.sum() >= 1, (task, k, seed, label)
                    # all of it but, at most, the lowest millimetre of the puck's rim
                    assert inside[seen].mean() >= 0.8 and (inside[seen] | (pts[seen, 2] < 0.0011)).all()
                floor = (lab == 0) & (np.abs(pts[:, 2] - floor_z) < 0.01)
                table = (lab == 0) & (np.abs(pts[:, 2] - top) < 1e-4)
                assert floor.sum() > 1000 and table.sum() > 1000  # both fill much of corner2's view
                assert not inside[floor].any() and not inside[table].any()
                assert not inside[lab == 0].any()  # nor the walls or anything else of the scene
                hand = hand_points(env, pts, lab)
                assert hand.sum() >= 5 and inside[hand].all()
                assert inside.sum() < 0.05 * len(pts)  # what is left is the task and the hand (and a bit of arm)
        finally:
            env.close()


def test_the_workspace_crop_follows_the_carried_object_and_the_hand():
    from sgdapp.sim.metaworld.env import workspace_crop

    env = MetaWorldEnv("pick-place")
    try:
        box = workspace_crop("pick-place")
        seed = 1_000_003
        obs = env.reset(seed)
        while env.object_positions()["goal"][2] < 0.15:  # a goal high in the air (its z is 0.05..0.30)
            seed += 1
            obs = env.reset(seed)
        lifted = 0.0
        while not env.done and not env.success():
            pts, lab = backproject(obs.depth, obs.K, obs.T_base_camera, obs.labels, 0.05, 3.0)
            inside = in_box(pts, box)
            obj = lab == 1
            assert (inside[obj] | (pts[obj, 2] < 0.0011)).all()
            assert inside[hand_points(env, pts, lab)].all()
            lifted = max(lifted, float(env.object_positions()["obj"][2]))
            obs = env.step(env.expert_action())
        assert env.success() and lifted > 0.1  # it was carried up to the goal inside the box
    finally:
        env.close()


def test_the_table_with_a_hole_keeps_the_goal_marker_below_its_top():
    from sgdapp.sim.metaworld.env import workspace_crop

    env = MetaWorldEnv("hand-insert")
    try:
        top, _ = table_top_and_floor(env)
        box = workspace_crop("hand-insert")
        obs = env.reset(1_000_000)
        pts, lab = backproject(obs.depth, obs.K, obs.T_base_camera, obs.labels, 0.05, 3.0)
        inside = in_box(pts, box)
        goal = lab == 2
        assert top == pytest.approx(0.05) and goal.any() and (pts[goal, 2] < top).all() and inside[goal].all()
        assert inside[lab == 1].all()
        floor = (lab == 0) & (pts[:, 2] < -0.85)
        hole_floor = (lab == 0) & (np.abs(pts[:, 2] + 0.05) < 1e-4)
        assert floor.any() and not inside[floor].any() and not inside[hole_floor].any()
    finally:
        env.close()


def test_the_failure_diagnostics_measure_the_policy_against_the_expert(push, monkeypatch):
    """scripts/metaworld_failures.py against policies whose answer is known: one that echoes the
    expert's next action (0 degrees off), one that reverses its motion (180 degrees off)."""
    import importlib.util

    from sgdapp.app.seeds import eval_seeds
    from sgdapp.drivers.interfaces import Action
    from sgdapp.sim.metaworld.expert import ExpertPolicy

    path = Path(__file__).resolve().parents[1] / "scripts" / "metaworld_failures.py"
    spec = importlib.util.spec_from_file_location("mw_failures", path)
    failures = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, "mw_failures", failures)  # its dataclass looks itself up there
    spec.loader.exec_module(failures)

    class Reversed(ExpertPolicy):
        def act(self, history):
            return [Action(-a.delta_xyz, a.gripper, source=a.source) for a in super().act(history)]

    seed = eval_seeds(0, 1)[0]
    echo, reverse = ExpertPolicy(push), Reversed(push)
    assert failures.heading_error_deg(echo, push, seed, 3) < 15
    assert failures.heading_error_deg(reverse, push, seed, 3) > 165
    rows = failures.along_expert(echo, push, seed, every=5)
    assert len(rows) > 3 and max(r[1] for r in rows) < 0.1 and max(r[2] for r in rows) < 1e-9
    assert min(r[1] for r in failures.along_expert(reverse, push, seed, every=5)) > 179
    trace = failures.Trace()
    episode = failures.rollout(push, echo, seed, trace)
    assert episode.success and trace.near_step is not None and trace.min_obj_to_target < 0.07
    assert np.linalg.norm(trace.obj_end[:2] - trace.goal[:2]) < 0.07
    assert failures.describe("expert", episode, trace).split()[1] == "ok"


@pytest.fixture
def bench(monkeypatch):
    """benchmarks/metaworld_tables.py with its sibling paper_tables, as `python benchmarks/...` would import them."""
    import importlib.util

    root = Path(__file__).resolve().parents[1] / "benchmarks"
    for name in ("paper_tables", "metaworld_tables"):
        spec = importlib.util.spec_from_file_location(name, root / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        monkeypatch.setitem(sys.modules, name, module)
        spec.loader.exec_module(module)
    return sys.modules["metaworld_tables"]


def test_the_benchmarks_dp3_crop_trains_dp3_with_metaworlds_box(bench):
    from sgdapp.app.arg_types import crop_box
    from sgdapp.sim.metaworld.env import workspace_crop

    keys = {c.key for c in bench.plan(["main", "region", "camera"], ["push", "hand-insert"], [0], [4.0])}
    assert {"main/push_dp3-crop_s0_k=1", "main/hand-insert_dp3-crop_s0_k=1", "region/push_dp3-crop_s0_k=4"} <= keys
    assert {"main/push_dp3_s0_k=1", "main/push_sgd_s0_k=1", "region/push_dp3_s0_k=4"} <= keys
    assert "region/push_sgd-ps10_s0_k=4" in keys  # a study of our method is scored outside the region too
    # the camera study compares the same baselines, the paper's cropped DP3 among them
    assert {"camera/push_sgd_s0_camera-tx+8cm", "camera/push_dp3-crop-px1_s0_camera-tx+8cm"} <= keys
    assert not any(k.startswith(("camera/hand-insert", "region/hand-insert")) for k in keys)
    for task in ("push", "hand-insert", "shelf-place"):
        preset, flags = bench.train_preset_and_flags("dp3-crop", task, bench.VARIANTS)
        lo, hi = crop_box(flags[0].split("=", 1)[1])  # what `sgdapp train` parses
        assert preset == "dp3" and len(flags) == 1 and (*lo, *hi) == workspace_crop(task)
    assert bench.train_preset_and_flags("dp3", "push", bench.VARIANTS) == ("dp3", ())
    # dp3-crop-px1: the same box, and every pixel (the stride would thin the few object pixels)
    preset, flags = bench.train_preset_and_flags("dp3-crop-px1", "push", bench.VARIANTS)
    assert preset == "dp3" and flags == (bench.train_preset_and_flags("dp3-crop", "push", bench.VARIANTS)[1][0],
                                         "--pixel-stride=1")
    # sgd-fixed-bg: sgd in metres with the fixed bodies' labels as background, only where a task has one
    assert bench.train_preset_and_flags("sgd-fixed-bg", "pick-place-wall", bench.VARIANTS) == (
        "sgd", ("--background-labels=2", "--set=model.point_scale=1", "--set=model.point_radius=0"))
    # the recipes before rule 4, spelt out so their cells reproduce under the new default
    assert bench.train_preset_and_flags("sgd-metres", "push", bench.VARIANTS) == (
        "sgd", ("--set=model.point_scale=1", "--set=model.point_radius=0"))
    assert bench.train_preset_and_flags("sgd-ps10", "push", bench.VARIANTS) == (
        "sgd", ("--set=model.point_scale=10", "--set=model.point_radius=0"))
    assert bench.train_preset_and_flags("sgd", "push", bench.VARIANTS) == ("sgd", ())
    main_keys = {c.key for c in bench.plan(["main"], ["pick-place-wall", "push"], [0], [4.0])}
    assert "main/pick-place-wall_sgd-fixed-bg_s0_k=1" in main_keys
    assert {"main/push_expert_s0_k=1", "main/pick-place-wall_expert_s0_k=1"} <= main_keys  # no other study has one
    assert not any("_expert_" in k for k in keys if not k.startswith("main/"))
    assert not any("fixed-bg" in k for k in main_keys if "/push_" in k)
    # the stand-in's own dp3-crop keeps its box
    stand_in = sys.modules["paper_tables"]  # the module benchmarks/metaworld_tables.py reuses
    assert stand_in.train_preset_and_flags("dp3-crop", "push")[1] == ("--crop=0.22,-0.42,0.001,0.75,0.42,0.45",)
    row = {"task": "push", "preset": "dp3-crop", "setting": "k=1", "seeds": [0], "episodes_per_seed": 20,
           "successes": [5], "mean_success": 0.25, "per_seed": [0.25], "ci95_per_seed": [[0.1, 0.5]],
           "train_wall_s": [60.0], "steps_per_s": [4.0], "params_M": 3.62, "max_steps": 200,
           "budget": {"steps": 1500, "batch": 64, "train_args": ["--lr", "5e-4"]}}
    plain = {**row, "preset": "dp3", "successes": [1], "mean_success": 0.05, "per_seed": [0.05]}
    md = bench.markdown({"main": [plain, row]})
    assert "| push | dp3 | k=1 | corner2 | 5.0 | 1/20 |" in md
    assert "| push | dp3-crop: DP3 with a workspace crop (preset dp3, --crop=-0.65,0.25,0.001,0.65,0.975,0.45) |" in md
    assert "- dp3-crop: mean 25.0% over 1 of 11 tasks (the paper's DP3, which crops: 48.7% over all 11)." in md
    expert = {**row, "preset": "expert", "successes": [19], "mean_success": 0.95, "train_wall_s": [0.0],
              "steps_per_s": [None], "params_M": None}
    md = bench.markdown({"main": [expert, row]})
    assert "| push | expert | k=1 | corner2 | 95.0 | 19/20 | 10-50 | [0] | scripted, no training | - | - |" in md
    assert "- expert (MetaWorld's scripted policy, the demonstrator, on the same scenes): mean 95.0% over 1" in md
    region = bench.markdown({"region": [{**row, "setting": "k=6"}]})
    assert "Paper (pick-place, original region -> 6x): the method 96% -> 44%; DP3 56% -> 0%." in region
    assert "original region -> 6x" not in md  # the region line goes under the region table only


def test_the_near_view_gets_its_own_demos_checkpoints_cells_and_rows(bench, tmp_path, monkeypatch):
    near = bench.plan(["main"], ["push"], [0], [4.0], view="near")
    assert {c.key for c in near} >= {"main/push_sgd_s0_k=1_near", "main/push_expert_s0_k=1_near"}
    assert {c.key for c in bench.plan(["main"], ["push"], [0], [4.0])} >= {"main/push_sgd_s0_k=1"}  # unchanged
    runs = []

    def fake_run(cmd, log):
        runs.append(cmd)
        out = Path(cmd[cmd.index("--out") + 1])
        if "eval" in cmd:
            keys = ("task", "episodes", "successes", "success_rate", "ci95_low", "ci95_high", "seeds", "max_steps",
                    "wall_s", "checkpoint")
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(dict(zip(keys, ("push", 2, 1, 0.5, 0.0, 1.0, [1, 2], 200, 1.0, "c"),
                                               strict=True))))
        else:
            out.mkdir(parents=True, exist_ok=True)
            (out / "dataset.json").write_text("{}")

    monkeypatch.setattr(bench, "WORK", tmp_path)
    monkeypatch.setattr(bench, "CELLS", tmp_path / "cells")
    monkeypatch.setattr(bench, "_run", fake_run)
    cell = next(c for c in near if c.preset == "sgd")
    result = bench.run_cell(cell, bench.Budget(10, 8), 2)
    record, train, evaluation = runs
    assert record[record.index("--view") + 1] == "near" and record[record.index("--out") + 1].endswith("push_near")
    assert train[train.index("--out") + 1].endswith("push_near_sgd_s0_10x8")
    assert evaluation[evaluation.index("--view") + 1] == "near"
    assert evaluation[evaluation.index("--demos") + 1].endswith("push_near")
    plain = {**result, "cell": {**result["cell"], "view": ""}, "success_rate": 1.0}
    rows = bench.aggregate([result, plain])["main"]
    assert sorted((r["view"], r["mean_success"]) for r in rows) == [("corner2", 1.0), ("near", 0.5)]
    assert "| near | 50.0 |" in bench.markdown({"main": rows})


def test_metaworld_eval_refuses_a_view_other_than_the_demos(demos, capsys):
    from sgdapp.app.cli import main

    rc = main(["metaworld", "eval", "--expert", "--task", "push", "--episodes", "1", "--demos", str(demos[0]),
               "--view", "near"])
    assert rc == 2
    assert "recorded with view corner2, not near: pass --view corner2" in capsys.readouterr().err


def test_the_report_keeps_budgets_apart_and_pairs_the_means(bench):
    def cell(task, preset, seed, rate, steps=1500):
        return {"cell": {"experiment": "main", "task": task, "preset": preset, "setting": "k=1", "seed": seed},
                "budget": {"steps": steps, "batch": 64, "train_args": ["--lr", "5e-4"]}, "episodes": 20,
                "successes": int(20 * rate), "success_rate": rate, "ci95_low": 0.0, "ci95_high": 1.0,
                "train_wall_s": 60.0, "steps_per_s": 2.0, "params_M": 3.62, "max_steps": 200}

    results = [cell("push", "sgd", 0, 0.9), cell("push", "sgd", 1, 0.7), cell("push", "sgd", 0, 1.0, steps=3000),
               cell("soccer", "sgd", 0, 0.5), cell("push", "dp3-crop-px1", 0, 0.4)]
    rows = bench.aggregate(results)["main"]
    push = sorted((r["budget"]["steps"], r["seeds"], r["mean_success"]) for r in rows
                  if r["task"] == "push" and r["preset"] == "sgd")
    assert push == [(1500, [0, 1], 0.8), (3000, [0], 1.0)]  # seeds averaged, budgets not
    md = bench.markdown({"main": rows})
    assert "Budget 1500 x 64 --lr 5e-4:" in md and "Budget 3000 x 64 --lr 5e-4:" in md
    assert "- sgd: mean 65.0% over 2 of 11 tasks (paper: 97.6% over all 11)." in md
    assert "- dp3-crop-px1: mean 40.0% over 1 of 11 tasks; on those 1 sgd has 80.0% against 40.0%" in md


def test_metaworld_eval_exits_non_zero_on_episode_errors(tmp_path, capsys, monkeypatch):
    import sgdapp.app.metaworld_run as run
    from sgdapp.app.cli import main

    class Faulty:
        n_obs_steps = 1

        def reset(self):
            pass

        def act(self, history):
            raise RuntimeError("kernel exploded")

    monkeypatch.setattr(run, "load_policy", lambda *a, **kw: Faulty())
    monkeypatch.setattr("sgdapp.app.provenance.trained_tasks", lambda ckpt: [])  # no weights needed
    monkeypatch.setattr("sgdapp.app.commands.metaworld_bench.trained_view", lambda ckpt: None)
    ckpt, out = tmp_path / "ckpt", tmp_path / "report.json"
    ckpt.mkdir()
    assert main(["metaworld", "eval", "--ckpt", str(ckpt), "--task", "push", "--episodes", "1",
                 "--out", str(out)]) == 1
    assert "1 of 1 episodes ended on an error" in capsys.readouterr().err
    assert json.loads(out.read_text())["errors"] == 1


def test_eval_defaults_to_the_view_the_checkpoint_was_trained_in(demos, checkpoint, capsys, tmp_path):
    """The checkpoint keeps its demos' view, and `metaworld eval` without --view uses it: a
    near-view policy is never scored through corner2 by omission. Another view is allowed (a
    camera-change experiment) and said so."""
    import shutil

    from sgdapp.app.cli import main
    from sgdapp.app.provenance import trained_view
    from sgdapp.policy.checkpoint import load_provenance

    assert load_provenance(checkpoint)["view"] == "corner2" == trained_view(checkpoint)
    near = tmp_path / "near"
    shutil.copytree(checkpoint, near)
    record = json.loads((near / "provenance.json").read_text())
    (near / "provenance.json").write_text(json.dumps({**record, "view": "near"}))
    out = tmp_path / "report.json"
    assert main(["metaworld", "eval", "--ckpt", str(near), "--task", "push", "--episodes", "1", "--steps", "2",
                 "--out", str(out)]) == 0
    assert json.loads(out.read_text())["extra"]["view"] == "near"
    assert "view near" in capsys.readouterr().out
    assert main(["metaworld", "eval", "--ckpt", str(near), "--task", "push", "--episodes", "1", "--steps", "2",
                 "--view", "corner2", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["extra"]["view"] == "corner2"
    assert "trained on demos recorded in view near; evaluating in view corner2" in capsys.readouterr().err
    older = tmp_path / "older"  # trained before provenance kept the view: its dataset answers
    shutil.copytree(checkpoint, older)
    (older / "provenance.json").write_text(json.dumps({k: v for k, v in record.items() if k != "view"}))
    assert trained_view(older) == "corner2"
    (older / "provenance.json").write_text(json.dumps({**record, "view": None, "dataset": str(tmp_path / "gone")}))
    assert trained_view(older) is None  # nothing says: the only view of that time, and a note
    assert main(["metaworld", "eval", "--ckpt", str(older), "--task", "push", "--episodes", "1", "--steps", "2",
                 "--out", str(out)]) == 0
    assert json.loads(out.read_text())["extra"]["view"] == "corner2"
    assert "does not say which view" in capsys.readouterr().err


def test_the_sensitivity_probe_moves_the_object_the_expert_sees(checkpoint, capsys):
    """scripts/metaworld_sensitivity.py: the object really moves in the scene (MetaWorld's expert,
    a P-controller with gain 10 at action scale 0.01, answers a 1-2 cm shift with 0.1 m/m), and
    every figure of the checkpoint's is finite."""
    import importlib.util

    from sgdapp.app.seeds import eval_seeds
    from sgdapp.policy.inference import Policy

    path = Path(__file__).resolve().parents[1] / "scripts" / "metaworld_sensitivity.py"
    spec = importlib.util.spec_from_file_location("mw_sensitivity", path)
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    env = MetaWorldEnv("push", MetaWorldConfig())
    try:
        row = probe.probe_scene(env, Policy.from_checkpoint(checkpoint, device="cpu"), eval_seeds(0, 1)[0], 0.05)
    finally:
        env.close()
    assert row is not None and abs(row["expert_gain"] - 0.1) < 0.005
    assert all(np.isfinite(v) for v in row.values()) and row["shift2"] > 0 and row["resample"] >= 0
    assert probe.main(["--ckpt", str(checkpoint), "--task", "push", "--episodes", "1", "--seed", "0"]) == 0
    assert "of the expert's gain" in capsys.readouterr().out
