"""What the policy saw, in rollout logs: /policy/* channels through a second reader (mcap with
the Foxglove protobuf schemas, and `rerun mcap convert`), our reader, and the Rerun replay."""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from sgdapp.app.cli import main as cli
from sgdapp.app.rollout import PolicyView
from sgdapp.recorder import channels as ch
from sgdapp.recorder.reader import EpisodeReader
from sgdapp.recorder.writer import EpisodeWriter, PolicyRecord, WriterConfig
from test_recorder_interop import rerun_bin, rrd_rows
from test_recorder_support import fake_action, fake_obs, info

STEPS, EVERY, POINTS, HORIZON = 12, 3, 40, 4  # a chunk of 3 executed actions: a policy call every 3 steps


def fake_view(i: int) -> PolicyView:
    """A cloud around the gripper of frame i, in its gripper-centred frame, and a horizon."""
    rng = np.random.default_rng(i)
    o = fake_obs(i)
    T = np.eye(4)
    T[:3, 3] = o.h[:3]
    horizon = np.zeros((HORIZON, 5))
    horizon[:, :3] = [0.01, -0.005, 0.002]
    horizon[:, 3] = [0, 0, 1, 1]
    horizon[:, 4] = 0.1
    return PolicyView(points=rng.uniform(-0.2, 0.2, (POINTS, 3)).astype(np.float32),
                      categories=rng.integers(0, 3, POINTS), T_base_reference=T, horizon=horizon)


def target(i: int) -> np.ndarray:
    T = fake_obs(i).tcp.copy()
    T[:3, 3] += fake_action(i).delta_xyz
    return T


def policy_episode(path: Path) -> Path:
    """A rollout log as eval/deploy write it: a policy call every EVERY steps, a target per step."""
    w = EpisodeWriter(path, info(), WriterConfig(block_when_full=True))
    for i in range(STEPS):
        o = fake_obs(i)
        w.write(o, fake_action(i))
        if i % EVERY == 0:
            v = fake_view(i)
            assert w.write_policy(PolicyRecord(v.T_base_reference, v.points, v.categories, v.chunk_poses(o.tcp)))
        assert w.write_target(target(i))
    w.close(success=True)
    return path


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> Path:
    return policy_episode(tmp_path_factory.mktemp("pv") / "ep.mcap")


CALLS = len(range(0, STEPS, EVERY))


def decoded_policy_channels(path: Path) -> dict[str, list]:
    """(sequence, decoded protobuf) per /policy/* topic, read by mcap with the Foxglove schemas
    the file itself carries (not our reader)."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, channel, message, proto in reader.iter_decoded_messages(topics=[s.topic for s in ch.POLICY]):
            out.setdefault(channel.topic, []).append((message.sequence, proto))
    return out


def test_chunk_poses_accumulate_the_horizon():
    v = fake_view(0)
    tcp = fake_obs(0).tcp
    poses = v.chunk_poses(tcp)
    assert poses.shape == (HORIZON, 4, 4)
    np.testing.assert_allclose(poses[-1, :3, 3], tcp[:3, 3] + HORIZON * np.array([0.01, -0.005, 0.002]))
    c, s = np.cos(0.4), np.sin(0.4)
    np.testing.assert_allclose(poses[-1, :3, :3], np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ tcp[:3, :3],
                               atol=1e-12)


def test_mcap_with_foxglove_schemas_decodes_every_policy_channel(episode):
    with open(episode, "rb") as f:
        summary = make_reader(f).get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    decoded = decoded_policy_channels(episode)
    assert {s.topic: s.schema for s in ch.POLICY}.items() <= schemas.items()
    assert {k: len(v) for k, v in decoded.items()} == {"/policy/cloud": CALLS, "/policy/tf": CALLS,
                                                      "/policy/chunk": CALLS, "/policy/target": STEPS}
    for (seq, cloud), (seq_tf, tf) in zip(decoded["/policy/cloud"], decoded["/policy/tf"], strict=True):
        assert seq == seq_tf and seq % EVERY == 0
        assert cloud.frame_id == ch.REFERENCE_FRAME and cloud.point_stride == 13
        assert [f.name for f in cloud.fields] == ["x", "y", "z", "category"]
        raw = np.frombuffer(cloud.data, np.uint8).reshape(-1, cloud.point_stride)
        assert len(raw) == POINTS
        v = fake_view(seq)
        np.testing.assert_array_equal(raw[:, 0:12].copy().view("<f4"), v.points)
        np.testing.assert_array_equal(raw[:, 12], v.categories)
        (tr,) = tf.transforms
        assert (tr.parent_frame_id, tr.child_frame_id) == (ch.BASE_FRAME, ch.REFERENCE_FRAME)
        np.testing.assert_allclose([tr.translation.x, tr.translation.y, tr.translation.z],
                                   v.T_base_reference[:3, 3])
        stamp = (cloud.timestamp.seconds, cloud.timestamp.nanos)
        assert stamp == (tr.timestamp.seconds, tr.timestamp.nanos)  # Foxglove looks the frame up at this time
    for seq, chunk in decoded["/policy/chunk"]:
        assert chunk.frame_id == ch.BASE_FRAME and len(chunk.poses) == HORIZON
        want = fake_view(seq).chunk_poses(fake_obs(seq).tcp)
        np.testing.assert_allclose([chunk.poses[-1].position.x, chunk.poses[-1].position.y,
                                    chunk.poses[-1].position.z], want[-1, :3, 3])
    assert [s for s, _ in decoded["/policy/target"]] == list(range(STEPS))
    for seq, pose in decoded["/policy/target"]:
        assert pose.frame_id == ch.BASE_FRAME
        np.testing.assert_allclose([pose.pose.position.x, pose.pose.position.y, pose.pose.position.z],
                                   target(seq)[:3, 3])


def test_rerun_mcap_convert_reads_the_policy_channels(episode, tmp_path):
    out = tmp_path / "converted.rrd"
    res = subprocess.run([rerun_bin(), "mcap", "convert", str(episode), "-o", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    rows = rrd_rows(out)
    # one row per message, plus at most one describing the channel
    for topic, n in (("/policy/cloud", CALLS), ("/policy/chunk", CALLS), ("/policy/tf", CALLS),
                     ("/policy/target", STEPS)):
        assert n <= rows.get(topic, 0) <= n + 1, (topic, rows)


def test_our_reader_gives_back_what_was_written(episode):
    with EpisodeReader(episode) as ep:
        assert len(ep) == STEPS and ep.has_policy_view
        steps = ep.policy_steps()
        assert [s.index for s in steps] == list(range(0, STEPS, EVERY))
        for s in steps:
            v = fake_view(s.index)
            np.testing.assert_array_equal(s.points, v.points)
            np.testing.assert_array_equal(s.categories, v.categories)
            np.testing.assert_allclose(s.T_base_reference, v.T_base_reference, atol=1e-12)
            np.testing.assert_allclose(s.chunk, v.chunk_poses(fake_obs(s.index).tcp), atol=1e-9)
            assert s.t == pytest.approx(fake_obs(s.index).t)
        idx, targets = ep.targets()
        assert idx.tolist() == list(range(STEPS))
        np.testing.assert_allclose(targets, np.stack([target(i) for i in range(STEPS)]), atol=1e-9)


def test_demos_carry_no_policy_channels_and_nothing_attaches_to_a_missing_step(tmp_path):
    w = EpisodeWriter(tmp_path / "demo.mcap", info(), WriterConfig(block_when_full=True))
    assert not w.write_target(np.eye(4))  # no step yet: left out, not put on frame -1
    w.write(fake_obs(0), fake_action(0))
    rep = w.close(success=True)
    assert rep.policy_dropped == 1
    with open(rep.path, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert topics == {s.topic for s in ch.RECORDED}
    with EpisodeReader(rep.path) as ep:
        assert not ep.has_policy_view and ep.policy_steps() == [] and len(ep.targets()[0]) == 0
        assert ep.metadata["dropped_policy_messages"] == 1


def test_replay_shows_cloud_chunk_and_targets(episode, tmp_path):
    out = tmp_path / "ep.rrd"
    assert cli(["replay", str(episode), "--save", str(out)]) == 0
    rows = rrd_rows(out)
    assert rows.get("/world/policy/reference/cloud") == CALLS
    assert rows.get("/world/policy/reference") == CALLS
    assert rows.get("/world/policy/chunk") == CALLS and rows.get("/world/policy/chunk/path") == CALLS
    assert rows.get("/world/policy/target") == STEPS and rows.get("/world/policy/target_path") == 1
    assert rows.get("/world/tcp_path") == 1
