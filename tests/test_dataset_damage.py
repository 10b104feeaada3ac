"""Damaged bytes inside a complete episode: found on every read, repaired without losing intact chunks.

The damage is what a bad disk or a careless copy does: bytes overwritten inside a file that was
closed properly. mcap's own reader (with its CRC check) is the independent witness that a chunk
really is damaged; the original file is the reference for what every surviving frame must hold.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from sgdapp.app.cli import main as cli
from sgdapp.app.errors import CliError
from sgdapp.app.training import load_episode
from sgdapp.recorder.dataset import Dataset, sha256_of
from sgdapp.recorder.mcapio import McapFile
from sgdapp.recorder.reader import DamagedEpisodeError, EpisodeError, EpisodeReader
from sgdapp.recorder.writer import WriterConfig
from test_recorder_support import fake_action, fake_obs, info

N = 60
CHUNKED = WriterConfig(color_format="png", flush_interval_s=0.5)  # a chunk every 5 frames


def _record(ds: Dataset, n: int = N, success: bool = True):
    w = ds.begin_episode(info(), CHUNKED)
    for i in range(n):
        w.write(fake_obs(i), fake_action(i))
    return ds.finish_episode(w, success=success)


@pytest.fixture
def ds2(tmp_path):
    ds = Dataset.create(tmp_path / "data")
    with ds.lock():
        _record(ds)
        _record(ds)
    return Dataset.open(tmp_path / "data")


def _overwrite(path, offset: int, data: bytes) -> None:
    raw = bytearray(path.read_bytes())
    raw[offset:offset + len(data)] = data
    path.write_bytes(bytes(raw))


def _chunks(path):
    with McapFile(path) as f:
        return list(f.scan.chunks)


def _frames_by_number(path, damaged: str = "skip") -> dict[int, tuple]:
    """Frame number -> (depth, rgb, tcp, action) of every frame the reader yields."""
    with EpisodeReader(path, damaged=damaged) as ep:
        return {ep._frames[i]: (s.depth, s.rgb, s.tcp, s.action.as_array()) for i, s in enumerate(ep)}


def _same(a: tuple, b: tuple) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def _mcap_reader_fails(path) -> bool:
    with open(path, "rb") as fh:
        try:
            for _ in make_reader(fh, validate_crcs=True).iter_messages():
                pass
        except (McapError, ValueError, EOFError, zstandard.ZstdError):
            return True
    return False


def test_a_damaged_chunk_is_an_error_that_names_its_frames(ds2):
    path = ds2.entries[0].path
    original = _frames_by_number(path)
    c = _chunks(path)[3]
    _overwrite(path, c.data_start + c.data_len // 2, bytes(16))
    assert _mcap_reader_fails(path)  # mcap's own reader agrees the file is damaged
    with pytest.raises(DamagedEpisodeError, match=r"frames damaged \(frames \d+-\d+\): chunk at byte \d+"):
        EpisodeReader(path)
    with EpisodeReader(path, damaged="skip") as ep:
        lost = ep.lost_frames
        assert lost == list(range(lost[0], lost[-1] + 1)) and lost[0] > 0 and lost[-1] < N - 1
        assert len(ep) == N - len(lost) and ep.recorded_frames == N
        assert ep.segments() == [(0, lost[0]), (lost[0], N - len(lost))]
    kept = _frames_by_number(path)
    assert set(kept) == set(range(N)) - set(lost)
    assert all(_same(kept[f], original[f]) for f in kept)  # nothing read is wrong


def test_repair_keeps_the_chunks_after_the_damage_and_says_which_frames_were_lost(ds2, capsys):
    bad, good = ds2.entries[0], ds2.entries[1]
    original = _frames_by_number(bad.path)
    good_hash = sha256_of(good.path)
    c = _chunks(bad.path)[2]
    _overwrite(bad.path, c.data_start + 10, b"\xff" * 16)
    problems = ds2.validate()
    assert any("frames damaged" in p.message for p in problems)
    assert cli(["dataset", "repair", str(ds2.root)]) == 0
    out = capsys.readouterr().out
    assert "repaired episode_000000.mcap" in out and "lost" in out and "nothing to repair" not in out
    ds = Dataset.open(ds2.root)
    e = ds.entries[0]
    assert e.success is True and e.complete is False  # still a success, no longer whole
    assert "frames" in e.note and "lost" in e.note
    assert ds.validate() == []
    with EpisodeReader(e.path) as ep:  # the repair is on record: no error, and the gap is kept
        lost = ep.lost_frames
        assert ep.unrepaired_lost_frames == [] and len(ep.segments()) == 2
        assert e.frames == len(ep) == N - len(lost) and lost[-1] < N - 5  # the chunks after it survive
    kept = _frames_by_number(e.path, damaged="error")
    assert set(kept) == set(range(N)) - set(lost) and all(_same(kept[f], original[f]) for f in kept)
    assert sha256_of(good.path) == good_hash and ds.entries[1] == good
    assert list((ds.root / "trash").glob("episode_000000.damaged*.mcap"))


def test_damage_outside_the_chunks_is_repaired_without_losing_a_frame(ds2, capsys):
    e = ds2.entries[0]
    original = _frames_by_number(e.path)
    with McapFile(e.path) as f:
        after_chunks = max(c.data_start + c.data_len for c in f.scan.chunks)
    size = e.path.stat().st_size
    _overwrite(e.path, (after_chunks + size) // 2, b"\x00" * 16)  # in the index records and summary
    assert ds2.validate()  # the index's sha256 no longer matches
    assert cli(["dataset", "repair", str(ds2.root)]) == 0
    assert "no frame lost" in capsys.readouterr().out
    ds = Dataset.open(ds2.root)
    assert (ds.entries[0].complete, ds.entries[0].success, ds.entries[0].frames) == (True, True, N)
    assert ds.validate() == []
    kept = _frames_by_number(e.path, damaged="error")
    assert set(kept) == set(range(N)) and all(_same(kept[f], original[f]) for f in kept)


def test_a_damaged_record_header_is_stepped_over_with_the_summary(ds2):
    """The length field of a chunk's record is what lets a scan walk on; when it is hit, the
    summary's chunk index says where the next chunk starts."""
    path = ds2.entries[0].path
    original = _frames_by_number(path)
    c = _chunks(path)[4]
    _overwrite(path, c.offset + 1, b"\xff" * 8)  # the record's length: far past the end of the file
    with EpisodeReader(path, damaged="skip") as ep:
        lost = ep.lost_frames
        assert 0 < len(lost) <= 10 and lost[-1] < N - 5  # one chunk's frames, the later ones kept
    kept = _frames_by_number(path)
    assert all(_same(kept[f], original[f]) for f in kept)


def test_training_refuses_a_damaged_episode_or_trains_on_its_intact_runs(ds2):
    e = ds2.entries[0]
    c = _chunks(e.path)[5]
    _overwrite(e.path, c.data_start + 4, b"\x01" * 16)
    with pytest.raises(CliError, match=r"episode 0 .*frames damaged.*--skip-damaged"):
        load_episode(e)
    said: list[str] = []
    runs = load_episode(e, skip_damaged=True, log=said.append)
    assert len(runs) == 2 and sum(len(r["t"]) for r in runs) < N
    assert np.all(np.diff(runs[0]["t"]) < 0.15) and np.all(np.diff(runs[1]["t"]) < 0.15)  # no run spans the gap
    assert any("damaged" in s for s in said)


def test_replay_refuses_a_damaged_episode_and_leaves_its_output_alone(ds2, tmp_path, capsys):
    path = ds2.entries[0].path
    c = _chunks(path)[1]
    _overwrite(path, c.data_start + 7, b"\x02" * 16)
    out = tmp_path / "view.rrd"
    out.write_bytes(b"an earlier recording")
    assert cli(["replay", str(path), "--save", str(out)]) == 2
    assert "frames damaged" in capsys.readouterr().err
    assert out.read_bytes() == b"an earlier recording" and not list(tmp_path.glob(".view.rrd*"))
    assert cli(["replay", str(path), "--save", str(out), "--skip-damaged"]) == 0
    assert out.stat().st_size > 1000


@pytest.mark.parametrize("seed", range(30))
def test_sixteen_damaged_bytes_anywhere_are_never_read_as_data(ds2, tmp_path, seed):
    """The hostile pass's case: 16 bytes overwritten at a random place in a complete episode.
    Every frame any reader yields equals the original; the damage is reported unless it hit
    nothing a reader uses; `dataset repair` then leaves a dataset `validate` accepts, with every
    intact frame kept."""
    rng = np.random.default_rng(seed)
    e = ds2.entries[0]
    original = _frames_by_number(e.path)
    size = e.path.stat().st_size
    offset = int(rng.integers(0, size - 16))
    _overwrite(e.path, offset, rng.integers(0, 256, 16, dtype=np.uint8).tobytes())
    try:
        kept = _frames_by_number(e.path, damaged="error")
        assert set(kept) == set(range(N))  # read without a word: then every frame is whole
    except EpisodeError:
        try:
            kept = _frames_by_number(e.path)
        except EpisodeError:
            kept = {}
    assert all(_same(kept[f], original[f]) for f in kept), offset
    copy = tmp_path / f"copy{seed}"
    shutil.copytree(ds2.root, copy)
    ds = Dataset.open(copy)
    try:
        with ds.lock():
            results = ds.repair()
    except Exception as exc:  # an unreadable file is reported, and the other episode is untouched
        assert "episode_000000" in str(exc), offset
        assert sha256_of(Dataset.open(copy).entries[1].path) == ds2.entries[1].sha256
        return
    ds = Dataset.open(copy)
    assert ds.validate() == [], (offset, results)
    repaired = _frames_by_number(ds.entries[0].path, damaged="error")
    assert all(_same(repaired[f], original[f]) for f in repaired), offset
    assert len(repaired) >= len(kept)  # the repair kept at least what a reader could read
