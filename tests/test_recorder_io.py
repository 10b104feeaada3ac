"""Episode writer and reader: round trips, alignment, drops, flushing, and bad input."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from sgdapp.drivers.interfaces import Action
from sgdapp.recorder import channels as ch
from sgdapp.recorder import codec
from sgdapp.recorder.reader import EpisodeReader
from sgdapp.recorder.writer import EpisodeWriter, RecorderError, WriterConfig
from test_recorder_support import CAMERA, H, K, W, fake_action, fake_obs, info, write_episode


def test_quaternion_round_trip_covers_all_branches():
    rng = np.random.default_rng(0)
    mats = [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    for _ in range(50):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        mats.append(q * np.sign(np.linalg.det(q)))
    for R in mats:
        q = codec.quat_from_matrix(R)
        assert abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(codec.matrix_from_quat(*q), R, atol=1e-12)


def test_depth_millimetres_handles_invalid_values():
    d = np.array([[0.0, 0.0004, 0.0006, 1.2345], [np.nan, np.inf, -1.0, 70.0]], np.float32)
    mm = codec.depth_to_mm(d)
    assert mm.tolist() == [[0, 0, 1, 1234], [0, 0, 0, 0]] or mm.tolist() == [[0, 0, 1, 1235], [0, 0, 0, 0]]


def test_round_trip_every_field(tmp_path):
    path = write_episode(tmp_path / "ep.mcap", n=25)
    with EpisodeReader(path) as ep:
        assert len(ep) == 25
        assert ep.complete
        m = ep.metadata
        assert m["task"] == "pick-place" and m["seed"] == 7 and m["success"] is True
        assert m["frames"] == 25 and m["dropped_frames"] == 0 and m["complete"] is True
        np.testing.assert_allclose(m["K"], K)
        for i in (0, 7, 24, -1):
            want = fake_obs(i % 25)
            s = ep[i]
            assert s.index == i % 25
            assert s.t == pytest.approx(want.t, abs=1e-9)
            np.testing.assert_array_equal(s.rgb, want.rgb)  # PNG is lossless
            np.testing.assert_allclose(s.depth, want.depth, atol=0.0005 + 1e-6)
            assert s.depth.dtype == np.float32
            assert np.all(s.depth[: H // 4, : W // 4] == 0)
            np.testing.assert_array_equal(s.labels, want.labels)
            np.testing.assert_allclose(s.K, K)
            np.testing.assert_allclose(s.T_base_camera, want.T_base_camera, atol=1e-12)
            np.testing.assert_allclose(s.tcp, want.tcp, atol=1e-12)
            np.testing.assert_allclose(s.q, want.q)
            np.testing.assert_allclose(s.h, want.h)
            assert s.gripper == pytest.approx(want.gripper)
            a = fake_action(i % 25)
            np.testing.assert_allclose(s.action.delta_xyz, a.delta_xyz)
            assert s.action.gripper == a.gripper and s.action.delta_yaw == a.delta_yaw
            assert s.action.source == "expert"
        with pytest.raises(IndexError, match="frame 25 out of range"):
            ep[25]


def test_load_arrays_matches_steps(tmp_path):
    path = write_episode(tmp_path / "ep.mcap", n=12)
    with EpisodeReader(path) as ep:
        arr = ep.load_arrays(rgb=False)
        assert arr.rgb is None
        assert arr.depth.shape == (12, H, W) and arr.depth.dtype == np.float32
        assert arr.labels.shape == (12, H, W) and arr.labels.dtype == np.int32
        assert arr.K.shape == (3, 3) and arr.T_base_camera.shape == (12, 4, 4)
        assert arr.q.shape == (12, 6) and arr.tcp.shape == (12, 4, 4) and arr.h.shape == (12, 9)
        assert arr.action.shape == (12, 4) and arr.delta_yaw.shape == (12,)
        for i in (0, 5, 11):
            s = ep[i]
            np.testing.assert_array_equal(arr.depth[i], s.depth)
            np.testing.assert_array_equal(arr.labels[i], s.labels)
            np.testing.assert_allclose(arr.action[i], s.action.as_array())
            assert arr.delta_yaw[i] == s.action.delta_yaw
            np.testing.assert_allclose(arr.tcp[i], s.tcp)
        assert np.all(np.diff(arr.t) > 0)
        full = ep.load_arrays(rgb=True)
        assert full.rgb.shape == (12, H, W, 3) and full.rgb.dtype == np.uint8
        np.testing.assert_array_equal(full.rgb[3], fake_obs(3).rgb)


def test_jpeg_colour_is_close_and_missing_action_is_nan(tmp_path):
    path = tmp_path / "ep.mcap"
    with EpisodeWriter(path, info(), WriterConfig(jpeg_quality=95)) as w:
        for i in range(5):
            w.write(fake_obs(i, labels=False), fake_action(i) if i < 4 else None)
        w.close(success=False)
    with EpisodeReader(path) as ep:
        s = ep[2]
        assert s.labels is None
        assert np.abs(s.rgb.astype(int) - fake_obs(2).rgb).mean() < 4
        assert ep[4].action is None
        arr = ep.load_arrays()
        assert arr.labels is None
        assert np.all(np.isnan(arr.action[4])) and np.all(np.isfinite(arr.action[:4]))
        assert ep.metadata["success"] is False


def test_independent_reader_sees_the_same_data(tmp_path):
    """mcap's own seeking reader + mcap_protobuf's decoder agree with ours."""
    path = write_episode(tmp_path / "ep.mcap", n=10)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {c.topic: summary.statistics.channel_message_counts.get(cid, 0)
                  for cid, c in summary.channels.items()}
        for spec in (*ch.REQUIRED_PER_STEP, ch.ACTION, ch.LABELS):
            assert topics[spec.topic] == 10, spec.topic
        assert topics[ch.EVENTS.topic] == 3  # start, success, stop
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        assert schemas["/camera/depth"] == "foxglove.RawImage"
        assert schemas["/camera/color"] == "foxglove.CompressedImage"
        assert schemas["/robot/tcp"] == "foxglove.PoseInFrame"
        assert schemas["/action"] == "sgdapp.Action"
        depth = {}
        tcp = {}
        for _schema, channel, message, proto in reader.iter_decoded_messages(topics=["/camera/depth", "/robot/tcp"]):
            if channel.topic == "/camera/depth":
                assert proto.encoding == "16UC1" and proto.width == W and proto.height == H
                depth[message.sequence] = np.frombuffer(proto.data, "<u2").reshape(H, W)
            else:
                tcp[message.sequence] = proto.pose.position.x
        actions = {}
        for _s, _channel, message in reader.iter_messages(topics=["/action"]):
            actions[message.sequence] = json.loads(message.data)
        metas = {m.name: m.metadata for m in reader.iter_metadata()}
    assert json.loads(metas[ch.METADATA_NAME]["success"]) is True
    with EpisodeReader(path) as ep:
        for i in range(10):
            np.testing.assert_allclose(depth[i] / 1000.0, ep[i].depth, atol=1e-6)
            assert tcp[i] == pytest.approx(ep[i].tcp[0, 3])
            assert actions[i]["delta_xyz"] == pytest.approx(list(ep[i].action.delta_xyz))


def test_drops_are_counted_and_reported(tmp_path, monkeypatch, caplog):
    path = tmp_path / "ep.mcap"
    w = EpisodeWriter(path, info(), WriterConfig(queue_size=2, color_format="png"))
    slow = w._handle

    def slow_handle(item):
        time.sleep(0.05)
        slow(item)

    monkeypatch.setattr(w, "_handle", slow_handle)
    accepted = sum(w.write(fake_obs(i), fake_action(i)) for i in range(30))
    report = w.close(success=True)
    assert report.dropped == 30 - accepted > 0
    assert report.frames == accepted
    assert any("dropped" in r.message for r in caplog.records)
    with EpisodeReader(path) as ep:
        assert len(ep) == accepted
        assert ep.metadata["dropped_frames"] == report.dropped
        events = ep.events()
        assert events[-1]["detail"]["dropped"] == report.dropped
        drops = [e for e in events if e["event"] == "drop"]
        assert drops and drops[-1]["detail"]["total"] <= report.dropped
        assert sum(e["detail"]["count"] for e in drops) <= report.dropped


def test_chunks_are_flushed_by_device_time_while_open(tmp_path):
    """With the writer still open, a reader of the file already sees all but the last < 1 s."""
    path = tmp_path / "ep.mcap"
    w = EpisodeWriter(path, info(), WriterConfig(flush_interval_s=0.5, color_format="png"))
    for i in range(40):  # 4 s of device time, written much faster than real time
        w.write(fake_obs(i), fake_action(i))
    deadline = time.monotonic() + 10
    while w._q.qsize() and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.1)
    with EpisodeReader(path) as ep:
        assert not ep.complete
        assert len(ep) >= 40 - 6  # at most 0.5 s (5 frames) + the frame in flight unflushed
    w.close(success=True)
    with EpisodeReader(path) as ep:
        assert ep.complete and len(ep) == 40


def test_resolution_change_mid_episode_is_refused(tmp_path):
    path = tmp_path / "ep.mcap"
    w = EpisodeWriter(path, info())
    w.write(fake_obs(0), fake_action(0))
    w.write(fake_obs(1), fake_action(1))
    with pytest.raises(RecorderError, match=r"ep\.mcap: frame 2: colour image is 32x24 but the episode is 64x48"):
        w.write(fake_obs(2, h=24, w=32), fake_action(2))
    w.close(success=False)
    with EpisodeReader(path) as ep:  # what was written before is intact
        assert len(ep) == 2


@pytest.mark.parametrize("bad, match", [
    (lambda o: o.__class__(**{**o.__dict__, "t": o.t - 10}), "not monotonic"),
    (lambda o: o.__class__(**{**o.__dict__, "q": np.zeros(5)}), "q has shape"),
    (lambda o: o.__class__(**{**o.__dict__, "tcp": np.full((4, 4), np.nan)}), "tcp is not finite"),
    (lambda o: o.__class__(**{**o.__dict__, "rgb": o.rgb.astype(np.float32)}), "uint8"),
    (lambda o: o.__class__(**{**o.__dict__, "gripper": float("nan")}), "gripper position nan"),
])
def test_bad_observations_name_file_and_frame(tmp_path, bad, match):
    w = EpisodeWriter(tmp_path / "ep.mcap", info())
    w.write(fake_obs(0))
    with pytest.raises(RecorderError, match=f"ep.mcap: frame 1: .*{match}"):
        w.write(bad(fake_obs(1)))
    w.close()


def test_bad_action_names_file_and_frame(tmp_path):
    w = EpisodeWriter(tmp_path / "ep.mcap", info())
    with pytest.raises(RecorderError, match="frame 0: action gripper/delta_yaw must be finite"):
        w.write(fake_obs(0), Action(np.zeros(3), gripper=float("nan"), source="teleop"))
    with pytest.raises(RecorderError, match="frame 0: action source 'joystick'"):
        w.write(fake_obs(0), Action(np.zeros(3), gripper=0.0, source="joystick"))
    w.write(fake_obs(0), Action(np.zeros(3), gripper=0.0, source="teleop"))
    w.close()
    with EpisodeReader(tmp_path / "ep.mcap") as ep:
        assert len(ep) == 1 and ep[0].action.source == "teleop"


def test_refuses_to_overwrite_an_episode(tmp_path):
    path = write_episode(tmp_path / "ep.mcap", n=2)
    before = path.read_bytes()
    with pytest.raises(FileExistsError):
        EpisodeWriter(path, info())
    assert path.read_bytes() == before


def test_camera_info_defines_the_resolution(tmp_path):
    assert (CAMERA.height, CAMERA.width) == (H, W)
    w = EpisodeWriter(tmp_path / "ep.mcap", info())
    with pytest.raises(RecorderError, match="frame 0: colour image is 32x24"):
        w.write(fake_obs(0, h=24, w=32))
    w.close()


def test_writer_thread_failure_is_raised_with_the_file_name(tmp_path, monkeypatch):
    """An I/O error on the writer thread (disk full) reaches the caller; earlier chunks stay readable."""
    path = tmp_path / "ep.mcap"
    w = EpisodeWriter(path, info(), WriterConfig(color_format="png", flush_interval_s=0.2))
    for i in range(10):
        w.write(fake_obs(i), fake_action(i))
    while w._q.qsize():
        time.sleep(0.01)
    real = w._handle

    def full_disk(item):
        if item[0] == "step":
            raise OSError(28, "No space left on device")
        real(item)

    monkeypatch.setattr(w, "_handle", full_disk)
    w.write(fake_obs(10), fake_action(10))
    deadline = time.monotonic() + 10
    with pytest.raises(RecorderError, match=r"ep\.mcap: writing failed: .*No space left"):
        while time.monotonic() < deadline:
            w.write(fake_obs(11), fake_action(11))
            time.sleep(0.02)
    assert not w._thread.is_alive() and w._fh.closed  # nothing left running after the error
    with EpisodeReader(path) as ep:
        assert len(ep) == 10
