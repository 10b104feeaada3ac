"""The MetaWorld adapter, demos and evaluation (run in .venv-mw; skipped where MetaWorld is absent)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

pytest.importorskip("metaworld")
os.environ.setdefault("MUJOCO_GL", "egl")

from sgdapp.drivers.interfaces import Action
from sgdapp.policy.pointcloud import backproject
from sgdapp.sim.metaworld import (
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
        obs, _ = push.step(push.expert_action())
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
            obs, _ = push.step(Action(np.zeros(3), g))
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
        assert len(arr) == e.frames and arr.labels is not None and (arr.labels == 1).any()
        assert np.all(np.abs(arr.action[:, :3]) <= 0.01 + 1e-9)
        assert np.all((arr.action[:, 3] >= 0) & (arr.action[:, 3] <= 1))
        assert np.linalg.norm(arr.h[:, 3:6] - arr.h[:, 6:9], axis=1).min() > 0.01  # two distinct fingertips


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
