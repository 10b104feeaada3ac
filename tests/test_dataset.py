"""Dataset folder: index, lock, discard, validate, repair, labels, and bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from sgdapp.app.cli import main as cli
from sgdapp.recorder import channels as ch
from sgdapp.recorder import codec
from sgdapp.recorder.dataset import Dataset, DatasetError, DatasetLockedError, sha256_of
from sgdapp.recorder.reader import EpisodeError, EpisodeReader
from sgdapp.recorder.writer import WriterConfig
from test_recorder_support import H, K, W, fake_action, fake_obs, info, write_episode

PNG = WriterConfig(color_format="png")


def record(ds: Dataset, n: int, success: bool = True, labels: bool = True):
    w = ds.begin_episode(info(), PNG)
    for i in range(n):
        w.write(fake_obs(i, labels=labels), fake_action(i))
    return ds.finish_episode(w, success=success)


@pytest.fixture
def ds3(tmp_path):
    ds = Dataset.create(tmp_path / "data")
    with ds.lock():
        record(ds, 8)
        record(ds, 6, success=False)
        record(ds, 5)
    return Dataset.open(tmp_path / "data")


def hashes(ds: Dataset) -> dict[str, str]:
    return {p.name: sha256_of(p) for p in sorted(ds.episodes_dir.iterdir())}


def test_index_lists_episodes_with_hashes(ds3):
    es = ds3.episodes(include_failed=True, include_incomplete=True)
    assert [e.id for e in es] == [0, 1, 2]
    assert [e.frames for e in es] == [8, 6, 5]
    assert [e.success for e in es] == [True, False, True]
    assert [e.path.name for e in ds3.episodes()] == ["episode_000000.mcap", "episode_000002.mcap"]
    for e in es:
        assert e.sha256 == sha256_of(e.path) and e.complete
        assert e.duration == pytest.approx(0.1 * (e.frames - 1))
    t = ds3.totals()
    assert t["episodes"] == 3 and t["successful"] == 2 and t["frames"] == 19 and t["unindexed"] == 0
    assert ds3.validate() == []


def test_info_json_cli(ds3, capsys):
    assert cli(["dataset", "info", str(ds3.root), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["totals"]["episodes"] == 3 and out["totals"]["frames"] == 19
    assert [e["file"] for e in out["episodes"]][1] == "episodes/episode_000001.mcap"
    assert set(out["episodes"][0]) >= {"id", "task", "frames", "duration", "success", "complete", "sha256"}


def test_lock_stops_a_second_writer(tmp_path):
    ds = Dataset.create(tmp_path / "d")
    other = Dataset.open(tmp_path / "d")
    with ds.lock(), pytest.raises(DatasetLockedError, match="locked by pid"):
        other.lock().__enter__()
    with other.lock():  # released
        pass
    with pytest.raises(DatasetError, match="needs its lock"):
        ds.begin_episode(info())


def test_discard_last_moves_file_to_trash(ds3):
    before = hashes(ds3)
    with ds3.lock():
        gone = ds3.discard_last()
    assert gone.id == 2
    assert not gone.path.exists() and (ds3.root / "trash" / "episode_000002.mcap").exists()
    ds = Dataset.open(ds3.root)
    assert [e.id for e in ds.entries] == [0, 1]
    assert hashes(ds) == {k: v for k, v in before.items() if k != "episode_000002.mcap"}


def test_validate_finds_tampering_and_cli_exits_nonzero(ds3, capsys):
    p = ds3.root / "episodes" / "episode_000001.mcap"
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    problems = ds3.validate()
    assert {pr.file for pr in problems} == {"episodes/episode_000001.mcap"}
    assert any("sha256" in pr.message for pr in problems)
    assert cli(["dataset", "validate", str(ds3.root)]) == 1
    assert "episode_000001.mcap" in capsys.readouterr().err


def test_missing_episode_is_a_clear_error(ds3, capsys):
    (ds3.root / "episodes" / "episode_000001.mcap").unlink()
    with pytest.raises(DatasetError, match=r"missing episode file.*episode_000001\.mcap"):
        Dataset.open(ds3.root)
    assert cli(["dataset", "validate", str(ds3.root)]) == 1
    assert "episode_000001.mcap: missing" in capsys.readouterr().err
    assert cli(["replay", str(ds3.root), "--save", str(ds3.root / "x.rrd")]) == 2
    assert "episode_000001.mcap" in capsys.readouterr().err


def test_repair_keeps_every_intact_chunk_and_marks_incomplete(tmp_path):
    full = write_episode(tmp_path / "full.mcap", n=60, config=WriterConfig(color_format="png", flush_interval_s=0.5))
    ds = Dataset.create(tmp_path / "d")
    with ds.lock():
        record(ds, 4)
    before = hashes(ds)
    cut = ds.episodes_dir / "episode_000001.mcap"
    raw = full.read_bytes()
    cut.write_bytes(raw[: int(len(raw) * 0.7)])  # cut inside a chunk, as a SIGKILL would
    ds = Dataset.open(ds.root)
    assert ds.unindexed() == [cut]
    with EpisodeReader(cut) as ep:  # readable before repair, by streaming
        assert not ep.complete and 0 < len(ep) < 60
        n_before = len(ep)
    assert cli(["dataset", "repair", str(ds.root)]) == 0
    ds = Dataset.open(ds.root)
    e = ds.entries[-1]
    assert (e.id, e.complete, e.frames) == (1, False, n_before)
    assert ds.episodes() == ds.episodes()[:1]  # the incomplete one is left out by default
    assert e in ds.episodes(include_incomplete=True, include_failed=True)
    with open(cut, "rb") as f:  # now has a summary an ordinary reader can use
        s = make_reader(f).get_summary()
        assert s is not None and s.statistics.channel_message_counts
    with EpisodeReader(cut) as ep, EpisodeReader(full) as ref:
        assert ep.complete and len(ep) == n_before and ep.metadata["complete"] is False
        for i in (0, n_before - 1):
            np.testing.assert_array_equal(ep[i].depth, ref[i].depth)
            np.testing.assert_array_equal(ep[i].rgb, ref[i].rgb)
    assert (ds.root / "trash" / "episode_000001.crashed.mcap").read_bytes() == raw[: int(len(raw) * 0.7)]
    assert hashes(ds)["episode_000000.mcap"] == before["episode_000000.mcap"]
    assert ds.validate() == []


def test_not_mcap_file_is_reported_and_nothing_else_changes(ds3, capsys):
    before = hashes(ds3)
    bad = ds3.episodes_dir / "episode_000003.mcap"
    bad.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(EpisodeError, match=r"episode_000003.mcap: not an MCAP file"):
        EpisodeReader(bad)
    assert cli(["dataset", "repair", str(ds3.root)]) == 2
    assert "episode_000003.mcap: not an MCAP file" in capsys.readouterr().err
    after = hashes(ds3)
    assert after == {**before, "episode_000003.mcap": after["episode_000003.mcap"]}
    assert Dataset.open(ds3.root).entries == ds3.entries
    assert cli(["replay", str(bad), "--save", str(ds3.root / "x.rrd")]) == 2


def _raw_episode(path, sizes, depth_schema="foxglove.RawImage"):
    """An episode written with mcap's low-level writer and our codecs, with chosen defects."""
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="test")
        ids = {}
        for spec in ch.ALL:
            name = depth_schema if spec is ch.DEPTH else spec.schema
            data = ch.schema_bytes(ch.COLOR if name == "foxglove.CompressedImage" else spec)
            sid = w.register_schema(name, ch.schema_encoding(spec), data)
            ids[spec.topic] = w.register_channel(spec.topic, spec.encoding, sid)
        for i, (h, wd) in enumerate(sizes):
            o = fake_obs(i, h=h, w=wd)
            t = o.t
            ns = int(t * 1e9)
            msgs = {
                ch.CALIBRATION.topic: codec.encode_calibration(K, wd, h, t),
                ch.COLOR.topic: codec.encode_color(o.rgb, t, "png"),
                ch.DEPTH.topic: codec.encode_mono16(codec.depth_to_mm(o.depth), t),
                ch.TF.topic: codec.encode_tf(t, o.T_base_camera, o.tcp, o.h[3:].reshape(2, 3)),
                ch.JOINTS.topic: codec.encode_joints(o.q, t),
                ch.TCP.topic: codec.encode_tcp(o.tcp, t),
                ch.GRIPPER.topic: codec.encode_json({"position": o.gripper, "h": o.h.tolist()}),
            }
            for topic, data in msgs.items():
                w.add_message(ids[topic], log_time=ns, data=data, publish_time=ns, sequence=i)
        w.finish()
    return path


def test_wrong_schema_on_known_channel_names_file_and_channel(tmp_path):
    p = _raw_episode(tmp_path / "ep.mcap", [(H, W)] * 3, depth_schema="foxglove.CompressedImage")
    want = r"ep.mcap: frame 0: channel /camera/depth carries 'foxglove.CompressedImage'"
    with pytest.raises(EpisodeError, match=want):
        EpisodeReader(p)


def test_resolution_change_in_a_file_names_the_frame(tmp_path, capsys):
    p = _raw_episode(tmp_path / "ep.mcap", [(H, W)] * 3 + [(24, 32)] * 2)
    with EpisodeReader(p) as ep:
        assert len(ep) == 5
        ep[2]
        with pytest.raises(EpisodeError, match=r"ep.mcap: frame 3: resolution changed mid-episode from 64x48 to 32x24"):
            ep[3]
        with pytest.raises(EpisodeError, match="frame 3: resolution changed"):
            ep.load_arrays()
    assert cli(["replay", str(p), "--save", str(tmp_path / "x.rrd")]) == 2
    assert "frame 3" in capsys.readouterr().err


def test_foreign_file_without_actions_still_reads(tmp_path):
    """Files from another writer (no /action, no metadata) read with actions None."""
    p = _raw_episode(tmp_path / "ep.mcap", [(H, W)] * 4)
    with EpisodeReader(p) as ep:
        assert len(ep) == 4 and ep[0].action is None and ep.metadata["success"] is None
        np.testing.assert_allclose(ep[3].tcp, fake_obs(3).tcp, atol=1e-12)


def test_write_labels_replaces_the_channel_atomically(ds3):
    e = ds3.entries[0]
    with EpisodeReader(e.path) as ep:
        ref = ep.load_arrays(rgb=True)
        n = len(ep)
    new = np.zeros((n, H, W), np.int32)
    new[:, 10:20, 10:30] = 3
    new[:, 0, 0] = np.arange(n)
    others = hashes(ds3)
    with ds3.lock():
        with pytest.raises(EpisodeError, match="3 label images for 8 frames"):
            ds3.write_labels(e, new[:3])
        assert sha256_of(e.path) == e.sha256  # failed call left the file alone
        ds3.write_labels(e, new, source="click+track", objects=["cube"])
    with EpisodeReader(e.path) as ep:
        arr = ep.load_arrays(rgb=True)
        np.testing.assert_array_equal(arr.labels, new)
        np.testing.assert_array_equal(arr.depth, ref.depth)
        np.testing.assert_array_equal(arr.rgb, ref.rgb)
        np.testing.assert_allclose(arr.action, ref.action)
        assert ep.metadata["labels"]["source"] == "click+track"
        assert ep.complete and ep.metadata["success"] is True
    ds = Dataset.open(ds3.root)
    assert ds.entries[0].sha256 == sha256_of(e.path) != others["episode_000000.mcap"]
    assert {k: v for k, v in hashes(ds).items() if k != "episode_000000.mcap"} == \
        {k: v for k, v in others.items() if k != "episode_000000.mcap"}
    assert ds.validate() == []
    assert not list(ds.episodes_dir.glob(".*tmp"))


def test_create_on_a_file_fails(tmp_path):
    f = tmp_path / "f"
    f.write_text("x")
    with pytest.raises(DatasetError, match="not a folder"):
        Dataset.create(f)
    with pytest.raises(DatasetError, match="no dataset index"):
        Dataset.open(tmp_path)


def test_copy_of_dataset_is_self_contained(ds3, tmp_path):
    dst = tmp_path / "copy"
    shutil.copytree(ds3.root, dst)
    ds = Dataset.open(dst)
    assert [e.path.parent for e in ds.entries] == [dst.resolve() / "episodes"] * 3
    assert ds.validate() == []


def test_complete_but_unindexed_file_is_indexed_unchanged(ds3):
    """A kill between closing an episode and saving the index loses nothing."""
    src = ds3.entries[2].path
    extra = ds3.episodes_dir / "episode_000003.mcap"
    shutil.copy(src, extra)
    digest = sha256_of(extra)
    with ds3.lock():
        assert ds3.repair() == []
    ds = Dataset.open(ds3.root)
    e = ds.entries[-1]
    assert (e.id, e.complete, e.success, e.frames, e.sha256) == (3, True, True, 5, digest)
    assert sha256_of(extra) == digest


def test_discard_while_recording_keeps_the_index(ds3):
    with ds3.lock():
        w = ds3.begin_episode(info(), PNG)
        w.write(fake_obs(0), fake_action(0))
        moved = ds3.discard(w)
    assert moved.parent.name == "trash" and moved.exists()
    with EpisodeReader(moved) as ep:
        assert [e["event"] for e in ep.events()][-2:] == ["discard", "stop"]
    assert [e.id for e in Dataset.open(ds3.root).entries] == [0, 1, 2]
    assert Dataset.open(ds3.root).unindexed() == []


def test_update_entry_marks_in_the_index(ds3):
    handed_out = next(e for e in ds3.entries if e.id == 1)
    was = handed_out.success
    with ds3.lock():
        new = ds3.update_entry(1, success=True, note="operator says fine")
        # another thread holding the old entry never sees a mark before it is on disk
        assert handed_out.success == was and new.success is True and new in ds3.entries
        with pytest.raises(DatasetError, match="cannot change sha256"):
            ds3.update_entry(1, sha256="0" * 64)
        with pytest.raises(DatasetError, match="no episode 9"):
            ds3.update_entry(9, success=False)
    ds = Dataset.open(ds3.root)
    assert [e.id for e in ds.episodes()] == [0, 1, 2] and ds.entries[1].note == "operator says fine"
    assert ds.validate() == []


def test_a_cut_at_any_byte_reads_a_prefix(tmp_path):
    """Wherever a crash cuts the file, the reader returns a prefix of the frames (never garbage)."""
    full = write_episode(tmp_path / "full.mcap", n=30, config=WriterConfig(color_format="png", flush_interval_s=0.3))
    raw = full.read_bytes()
    with EpisodeReader(full) as ref:
        want = [ref[i].depth for i in range(len(ref))]
    cut = tmp_path / "cut.mcap"
    counts = []
    for k in np.linspace(8, len(raw) - 1, 40).astype(int):
        cut.write_bytes(raw[:k])
        with EpisodeReader(cut) as ep:
            assert not ep.complete and ep.scan_problem
            n = len(ep)
            if n:
                np.testing.assert_array_equal(ep[n - 1].depth, want[n - 1])
        counts.append(n)
    assert counts == sorted(counts) and counts[-1] >= 24  # monotone in the cut; the end keeps nearly all
    cut.write_bytes(raw[:5])
    with pytest.raises(EpisodeError, match="not an MCAP file"):
        EpisodeReader(cut)
