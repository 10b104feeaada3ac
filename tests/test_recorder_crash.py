"""Crash safety for real: `sgdapp record` in a subprocess, SIGKILLed mid-episode, then repaired."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
from sgdapp.app.cli import main as cli
from sgdapp.recorder.dataset import Dataset, DatasetLockedError, sha256_of
from sgdapp.recorder.reader import EpisodeReader

FRAME_RE = re.compile(r"^episode (\d+) frame (\d+) t=([0-9.]+)$")


def test_sigkill_mid_episode_then_repair(tmp_path, capsys):
    out = tmp_path / "data"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "sgdapp.app.cli", "record", "--robot", "sim", "--teleop", "expert",
         "--task", "pick-place", "--episodes", "5", "--out", str(out), "--headless", "--seed", "0",
         "--width", "160", "--height", "120", "--progress"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    first_t = last_t = None
    locked_while_recording = False
    deadline = time.monotonic() + 120
    try:
        for line in proc.stderr:
            m = FRAME_RE.match(line.strip())
            if not m:
                continue
            ep, frame, t = int(m.group(1)), int(m.group(2)), float(m.group(3))
            if ep == 2 and frame == 0:
                first_t = t
                try:
                    with Dataset.open(out).lock():
                        pass
                except DatasetLockedError:
                    locked_while_recording = True
            if ep == 2 and frame >= 40:
                last_t = t
                os.kill(proc.pid, signal.SIGKILL)
                break
            assert time.monotonic() < deadline, "recording too slow"
    finally:
        proc.kill()
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert locked_while_recording
    assert first_t is not None and last_t is not None

    ds = Dataset.open(out)
    assert [e.id for e in ds.entries] == [0, 1]  # the cut episode never reached the index
    cut = ds.episodes_dir / "episode_000002.mcap"
    assert ds.unindexed() == [cut]
    earlier = {e.file: e.sha256 for e in ds.entries}
    for e in ds.entries:  # byte for byte what was hashed when each episode was closed
        assert sha256_of(e.path) == e.sha256

    assert cli(["dataset", "repair", str(out)]) == 0
    capsys.readouterr()
    ds = Dataset.open(out)
    assert [e.id for e in ds.entries] == [0, 1, 2]
    rep = ds.entries[2]
    assert rep.complete is False and rep.success is None
    assert {e.file: sha256_of(e.path) for e in ds.entries[:2]} == earlier
    with EpisodeReader(cut) as ep:
        assert ep.complete  # a proper summary now
        n, dt = len(ep), ep[1].t - ep[0].t
        assert ep[0].t == pytest.approx(first_t, abs=1e-6)
        kept_until = ep[n - 1].t
    duration = last_t - first_t
    with capsys.disabled():  # the measured figures, for the notes (visible with -s)
        print(f"\ncut after {duration:.2f} s of episode time; repaired file keeps {kept_until - first_t:.2f} s, "
              f"{n} frames")
    assert kept_until - first_t >= duration - 1.5, (n, duration, kept_until)
    assert n >= (duration - 1.5) / dt
    assert rep.frames == n
    assert cli(["dataset", "validate", str(out)]) == 0
    capsys.readouterr()
    assert cli(["dataset", "info", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["totals"]["complete"] == 2 and info["totals"]["episodes"] == 3
