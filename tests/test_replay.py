"""Replay in Rerun: the saved .rrd loads back (via the rerun binary) with the expected entities."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import numpy as np
from sgdapp.app.cli import main as cli
from sgdapp.recorder.dataset import Dataset
from sgdapp.recorder.replay import backproject
from sgdapp.recorder.writer import WriterConfig
from test_recorder_interop import rerun_bin, rrd_rows
from test_recorder_support import CAMERA, fake_action, fake_obs, info, write_episode

FRAME_ENTITIES = ["world/camera", "world/camera/image/color", "world/camera/image/depth",
                  "world/camera/image/labels", "world/points", "world/tcp", "robot/gripper",
                  "robot/joints/shoulder_pan_joint", "robot/joints/wrist_3_joint", "action/dx", "action/gripper"]


def test_backproject_inverts_the_pinhole():
    K, T = CAMERA.K, CAMERA.T_base_camera
    depth = np.zeros((CAMERA.height, CAMERA.width), np.float32)
    depth[10, 20] = 0.5
    pts, pix = backproject(depth, K, T)
    assert pix.tolist() == [[10, 20]]
    pc = np.linalg.inv(T) @ np.append(pts[0], 1.0)
    assert np.allclose(K @ pc[:3] / pc[2], [20, 10, 1])


def test_replay_episode_to_rrd(tmp_path, capsys):
    ep = write_episode(tmp_path / "ep.mcap", n=9, config=WriterConfig())
    out = tmp_path / "ep.rrd"
    assert cli(["replay", str(ep), "--save", str(out)]) == 0
    assert "9 frames" in capsys.readouterr().err
    verify = subprocess.run([rerun_bin(), "rrd", "verify", str(out)], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    rows = rrd_rows(out)
    for ent in FRAME_ENTITIES:
        assert rows.get("/" + ent) == 9, (ent, rows.get("/" + ent))
    assert rows.get("/world/tcp_path") == 1 and rows.get("/world/camera/image") == 1  # static pinhole, path
    assert rows.get("/events") == 3  # start, success, stop


def test_replay_dataset_puts_episodes_side_by_side(tmp_path):
    ds = Dataset.create(tmp_path / "d")
    with ds.lock():
        for n, ok in ((4, True), (6, False), (3, True)):
            w = ds.begin_episode(info(), WriterConfig())
            for i in range(n):
                w.write(fake_obs(i, labels=False), fake_action(i))
            ds.finish_episode(w, success=ok)
    out = tmp_path / "all.rrd"
    assert cli(["replay", str(ds.root), "--save", str(out)]) == 0
    rows = rrd_rows(out)
    assert rows["/episodes/episode_000000/world/camera/image/depth"] == 4
    assert rows["/episodes/episode_000002/world/points"] == 3
    assert not any(k.startswith("/episodes/episode_000001") for k in rows)  # failed: left out by default
    assert not any("labels" in k for k in rows)
    assert cli(["replay", str(ds.root), "--all", "--save", str(out)]) == 0
    assert rrd_rows(out)["/episodes/episode_000001/world/camera/image/color"] == 6


def _listening_addresses(port: int) -> set[str]:
    found = set()
    for table, fam in (("/proc/net/tcp", 4), ("/proc/net/tcp6", 6)):
        try:
            with open(table) as fh:
                lines = fh.read().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            parts = ln.split()
            addr, p = parts[1].split(":")
            if int(p, 16) == port and parts[3] == "0A":  # LISTEN
                if fam == 4:
                    found.add(socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr)[::-1]))
                else:
                    raw = bytes.fromhex(addr)
                    found.add(socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))))
    return found


def test_serve_binds_loopback_only(tmp_path):
    ep = write_episode(tmp_path / "ep.mcap", n=3, config=WriterConfig())
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tmp = tmp_path / "tmp"  # the command's temporary folder, to see what it leaves behind
    tmp.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "sgdapp.app.cli", "replay", str(ep), "--serve", "--port", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ, "TMPDIR": str(tmp)})
    try:
        addrs: set[str] = set()
        deadline = time.monotonic() + 60
        while not addrs and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
            addrs = _listening_addresses(port)
        assert addrs, f"nothing listened on port {port}: {proc.stderr.read() if proc.poll() is not None else ''}"
        assert addrs <= {"127.0.0.1", "::1", "::ffff:127.0.0.1"}, addrs
        assert list(tmp.glob("sgdapp-replay-*/*.rrd")), "the recording is not in the temporary folder"
        proc.terminate()  # stopping the command stops the server it started
        assert proc.wait(timeout=20) is not None
        deadline = time.monotonic() + 20
        while _listening_addresses(port) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _listening_addresses(port), "the rerun server outlived `sgdapp replay --serve`"
        assert not list(tmp.iterdir()), f"left behind: {list(tmp.rglob('*'))}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
