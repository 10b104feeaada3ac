"""Interoperability: our files through the `rerun` binary's MCAP reader and mcap's summary reader."""

from __future__ import annotations

import collections
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from sgdapp.recorder import channels as ch
from sgdapp.recorder.dataset import Dataset
from sgdapp.recorder.rewrite import repair_episode
from sgdapp.recorder.writer import WriterConfig
from test_recorder_support import H, W, write_episode

CHUNK_RE = re.compile(r"^Chunk\(\S+\) with (\d+) rows \(.*?\) - (\S+)")


def rerun_bin() -> str:
    exe = Path(sys.executable).with_name("rerun")
    if exe.exists():
        return str(exe)
    found = shutil.which("rerun")
    if not found:
        pytest.fail("the rerun binary that ships with rerun-sdk is missing")
    return found


def rrd_rows(path: Path) -> dict[str, int]:
    """Rows per entity path of an .rrd, as counted by `rerun rrd print` (an independent loader)."""
    out = subprocess.run([rerun_bin(), "rrd", "print", str(path)], capture_output=True, text=True, check=True)
    rows: dict[str, int] = collections.Counter()
    for line in out.stdout.splitlines():
        m = CHUNK_RE.match(line)
        if m:
            rows[m.group(2)] += int(m.group(1))
    return dict(rows)


@pytest.fixture(scope="module")
def episode(tmp_path_factory) -> Path:
    return write_episode(tmp_path_factory.mktemp("interop") / "ep.mcap", n=15,
                         config=WriterConfig(jpeg_quality=90))


def test_rerun_mcap_check_passes(episode):
    res = subprocess.run([rerun_bin(), "mcap", "check", str(episode)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    for spec in ch.RECORDED:  # a demo: the policy channels are registered only by rollouts
        assert re.search(rf"ok\s+\d+\s+\d+\s+{re.escape(spec.topic)}\b", res.stdout), spec.topic


def test_rerun_mcap_convert_reads_every_channel(episode, tmp_path):
    out = tmp_path / "converted.rrd"
    res = subprocess.run([rerun_bin(), "mcap", "convert", str(episode), "-o", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    verify = subprocess.run([rerun_bin(), "rrd", "verify", str(out)], capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0, verify.stderr
    rows = rrd_rows(out)
    for spec in (*ch.REQUIRED_PER_STEP, ch.ACTION, ch.LABELS):
        # one row per message (per transform for /tf), plus at most one describing the channel
        per_msg = 4 if spec is ch.TF else 1  # camera, TCP and two fingertips
        assert 15 * per_msg <= rows.get(spec.topic, 0) <= 15 * per_msg + 1, (spec.topic, rows)


def test_mcap_summary_reader_on_rewritten_files(episode, tmp_path):
    """Files from our other code paths (repair, relabel) carry a summary mcap itself accepts."""
    raw = episode.read_bytes()
    cut = tmp_path / "episode_000000.mcap"
    cut.write_bytes(raw[: len(raw) * 2 // 3])
    res = repair_episode(cut)
    with open(cut, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        counts = {c.topic: summary.statistics.channel_message_counts.get(i, 0) for i, c in summary.channels.items()}
        assert counts["/camera/depth"] >= res.frames
        n = 0
        for _s, _c, _m, proto in reader.iter_decoded_messages(topics=["/camera/depth"]):
            assert (proto.height, proto.width, proto.encoding) == (H, W, "16UC1")
            n += 1
        assert n == counts["/camera/depth"]


def test_recorded_dataset_episode_converts(tmp_path):
    """A dataset episode relabelled through the dataset API still converts with rerun."""
    ds = Dataset.create(tmp_path / "d")
    from test_recorder_support import fake_action, fake_obs, info

    with ds.lock():
        w = ds.begin_episode(info())
        for i in range(5):
            w.write(fake_obs(i, labels=False), fake_action(i))
        e = ds.finish_episode(w, success=True)
        ds.write_labels(e, np.ones((5, H, W), np.int32))
    out = tmp_path / "x.rrd"
    res = subprocess.run([rerun_bin(), "mcap", "convert", str(e.path), "-o", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert 5 <= rrd_rows(out).get("/labels", 0) <= 6
