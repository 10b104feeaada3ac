"""`sgdapp record` end to end in the MuJoCo stand-in, and its user errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sgdapp.app.cli import main as cli
from sgdapp.recorder.dataset import Dataset
from sgdapp.recorder.reader import EpisodeReader


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "data"
    rc = cli(["record", "--robot", "sim", "--teleop", "expert", "--task", "pick-place", "--episodes", "2",
              "--out", str(out), "--headless", "--seed", "3", "--width", "160", "--height", "120"])
    assert rc == 0
    return out


def test_record_two_sim_episodes(recorded):
    ds = Dataset.open(recorded)
    es = ds.episodes(include_failed=True)
    assert [e.id for e in es] == [0, 1] and [e.seed for e in es] == [3, 4]
    assert all(e.success for e in es), "the scripted expert should succeed on these seeds"
    assert ds.validate() == []
    with EpisodeReader(es[0].path) as ep:
        m = ep.metadata
        assert m["task"] == "pick-place" and m["robot"] == "sim" and m["teleop"] == "expert" and m["seed"] == 3
        assert (m["width"], m["height"]) == (160, 120) and m["success"] is True
        arr = ep.load_arrays()
        assert arr.depth.shape == (len(ep), 120, 160)
        assert arr.labels is not None and set(np.unique(arr.labels)) >= {0, 1}  # the sim's segmentation
        assert np.all(np.isfinite(arr.action)) and np.all(np.diff(arr.t) > 0)
        assert np.allclose(np.diff(arr.t), 0.1, atol=1e-6)  # 10 Hz control steps
        # The action at step i is the command issued after observing step i: it predicts the
        # TCP motion from step i to i+1 (the stand-in clamps it and tracks with some lag).
        moved = arr.tcp[1:, :3, 3] - arr.tcp[:-1, :3, 3]
        big = np.linalg.norm(arr.action[:-1, :3], axis=1) > 0.01
        assert big.sum() > 5
        cos = np.sum(moved[big] * arr.action[:-1][big, :3], axis=1) / (
            np.linalg.norm(moved[big], axis=1) * np.linalg.norm(arr.action[:-1][big, :3], axis=1))
        assert np.median(cos) > 0.9
        np.testing.assert_allclose(arr.h[:, :3], arr.tcp[:, :3, 3], atol=1e-9)
        assert arr.gripper.max() > 0.5 and arr.action[:, 3].max() == 1.0  # it grasped
        step = ep[0]
        assert step.rgb.shape == (120, 160, 3) and step.rgb.std() > 5


def test_record_appends_and_info_json(recorded, capsys):
    capsys.readouterr()
    assert cli(["record", "--task", "pick-place", "--episodes", "1", "--out", str(recorded), "--headless",
                "--seed", "3", "--width", "160", "--height", "120", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["id"] for r in rows] == [2]
    assert cli(["dataset", "info", str(recorded), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["totals"]["episodes"] == 3
    with EpisodeReader(Dataset.open(recorded).entries[0].path) as a, \
            EpisodeReader(Dataset.open(recorded).entries[2].path) as b:
        np.testing.assert_array_equal(a[0].depth, b[0].depth)  # same seed, same first frame


@pytest.mark.parametrize("args, message", [
    (["--task", "no-such-task"], "unknown task 'no-such-task'"),
    (["--task", "push", "--teleop", "keyboard"], "--teleop keyboard needs the interactive recorder"),
    (["--task", "push", "--episodes", "0"], "--episodes must be at least 1"),
    (["--task", "push", "--no-headless"], None),
])
def test_record_user_errors(tmp_path, capsys, args, message):
    base = ["record", "--out", str(tmp_path / "d")]
    if "--no-headless" in args:
        args = [a for a in args if a != "--no-headless"]
        message = "pass --headless"
    else:
        base.append("--headless")
    assert cli(base + args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "d" / "episodes").exists() or not any((tmp_path / "d" / "episodes").iterdir())


def test_record_refuses_a_locked_dataset(tmp_path, capsys):
    ds = Dataset.create(tmp_path / "d")
    with ds.lock():
        assert cli(["record", "--task", "push", "--episodes", "1", "--out", str(ds.root), "--headless",
                    "--width", "64", "--height", "48"]) == 2
    assert "locked" in capsys.readouterr().err
    assert Dataset.open(ds.root).entries == []
