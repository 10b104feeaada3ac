"""`sgdapp mask --headless` on a recorded stand-in dataset: labels written through the recorder."""

import shutil

import cv2
import numpy as np
import pytest
from sgdapp.app.cli import main
from sgdapp.app.commands.mask import parse_episodes, parse_points
from sgdapp.app.errors import CliError
from sgdapp.app.masking import EpisodeFrames, MaskOptions, MaskSession
from sgdapp.app.recording import RecordConfig, record_sim
from sgdapp.policy.perception.segment import ClickPoint, label_ious
from sgdapp.recorder.dataset import Dataset
from sgdapp.recorder.reader import EpisodeReader


def interior(mask):
    d = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
    y, x = np.unravel_index(int(d.argmax()), d.shape)
    return int(x), int(y)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    root = tmp_path_factory.mktemp("mask") / "pick"
    record_sim(RecordConfig(task="pick-place", episodes=2, out=root, seed=0), log=lambda s: None)
    return root


@pytest.fixture
def ds(recorded, tmp_path):
    dst = tmp_path / "pick"
    shutil.copytree(recorded, dst)
    return dst


def first_clicks(path) -> list[str]:
    """What a user would type: the middle of the cube, then of the target, on episode 0's first frame."""
    with EpisodeReader(sorted((path / "episodes").glob("*.mcap"))[0]) as ep:
        lab = ep[0].labels
    return [",".join(map(str, interior(lab == k))) for k in (1, 2)]


def test_headless_click_masks_every_episode(ds, capsys):
    rc = main(["mask", str(ds), "--headless", "--points", *first_clicks(ds), "--compare-oracle"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "masked 2 episode(s)" in out and "matched 1:" in out
    d = Dataset.open(ds)
    assert d.validate() == []  # the index's sha256 follows the rewritten files
    for e in d.episodes():
        with EpisodeReader(e.path) as ep:
            assert ep.metadata["labels"]["source"] == "click+reproject"
            assert ep.metadata["labels"]["objects"] == ["cube", "target"]
            arr = ep.load_arrays()
        assert arr.labels.shape[0] == e.frames
        assert set(np.unique(arr.labels)) <= {0, 1, 2} and (arr.labels[0] == 1).any()
        # Scored against the renderer's labels, replayed from the episode's seed and actions.
        truth = EpisodeFrames(e.path, want_renderer=True)
        assert truth.renderer_source == "replayed"
        ious = [label_ious(arr.labels[i], truth.renderer_labels(i), [1, 2]) for i in range(len(arr))]
        assert min(ious[0].values()) >= 0.8
        assert np.mean([min(v.values()) for v in ious]) >= 0.7


def test_oracle_writes_the_renderer_labels(ds, capsys):
    assert main(["mask", str(ds), "--headless", "--segmenter", "oracle", "--tracker", "oracle"]) == 0
    for e in Dataset.open(ds).episodes():
        truth = EpisodeFrames(e.path, want_renderer=True)
        with EpisodeReader(e.path) as ep:
            labels = ep.load_arrays().labels
        ren = np.stack([truth.renderer_labels(i) for i in range(len(truth))])
        ren[ren == 255] = 0
        assert np.array_equal(labels, ren)


def test_session_api_for_the_mask_screen(ds):
    session = MaskSession.open(ds, MaskOptions(), episodes=[1, 0])
    ref = session.episodes[0]
    assert ref.id == 1
    frame = session.frame(ref)
    with EpisodeReader(ref.path) as ep:
        truth = ep[0].labels
    pts = [ClickPoint(*interior(truth == 1), True, 1)]
    one = session.segment(frame, pts)
    assert set(np.unique(one)) == {0, 1}
    pts.append(ClickPoint(*interior(truth == 2), True, 2))
    labels = session.segment(frame, pts)
    session.set_reference(frame, labels, pts)
    res = session.mask_episode(ref, labels)
    assert res.frames == ref.frames and res.objects == 2
    prop = session.propose(session.episodes[1])
    assert not prop.needs_review and len(prop.points) == 2
    assert set(np.unique(prop.labels)) == {0, 1, 2}


@pytest.mark.parametrize("argv,message", [
    (["--points", "400,10"], "lies outside the 320x240 image"),
    (["--points", "12;40"], "expected x,y or x,y,K"),
    (["--points", "12,40,0"], "numbered from 1"),
    ([], "needs clicks"),
    (["--points", "10,10", "--episodes", "7"], "no episode(s) 7"),
    (["--segmenter", "sam", "--points", "10,10"], "needs --checkpoint"),
    (["--tracker", "cutie", "--points", "10,10"], "needs a checkpoint"),
    (["--segmenter", "sam", "--checkpoint", "/nonexistent/sam.pt"], "no such file"),
])
def test_bad_input_is_one_clear_line(ds, capsys, argv, message):
    before = {p.name: p.read_bytes() for p in (ds / "episodes").iterdir()}
    assert main(["mask", str(ds), "--headless", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
    assert {p.name: p.read_bytes() for p in (ds / "episodes").iterdir()} == before  # nothing touched


def test_not_a_dataset(tmp_path, capsys):
    assert main(["mask", str(tmp_path), "--headless", "--points", "1,1"]) == 2
    assert "no dataset index" in capsys.readouterr().err


def test_parse_points_numbers_objects_in_click_order():
    pts = parse_points(["10,20", "30,40", "11,21,1", "50,60,-2"])
    assert [(p.x, p.y, p.positive, p.obj) for p in pts] == [
        (10, 20, True, 1), (30, 40, True, 2), (11, 21, True, 1), (50, 60, False, 2)]
    assert parse_episodes("0,2,5-7,2") == [0, 2, 5, 6, 7]
    with pytest.raises(CliError):
        parse_episodes("3-1")


@pytest.mark.parametrize("argv,message", [
    (["--segmenter", "sam"], "not a SAM or MobileSAM checkpoint"),
    (["--tracker", "cutie"], "not a Cutie checkpoint"),
])
def test_checkpoint_of_the_wrong_model(ds, tmp_path, capsys, argv, message):
    import torch

    wrong = tmp_path / "wrong.pt"
    torch.save(torch.nn.Linear(2, 2).state_dict(), wrong)
    assert main(["mask", str(ds), "--headless", "--points", "10,10", *argv, "--checkpoint", str(wrong)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err
