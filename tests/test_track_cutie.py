"""Cutie wiring: a randomly initialised Cutie-small saved to a file, loaded back, tracking frames.

Shapes and wiring only. The checkpoint checks run without the package; the rest skips with the
reason when the optional `rf-cutie` (and its `omegaconf`) is not installed.
"""

import importlib.util

import numpy as np
import pytest
import torch
from sgdapp.policy.perception.cutie import size_of
from sgdapp.policy.perception.segment import Frame, SegmentError, Tracker

HAVE_CUTIE = all(importlib.util.find_spec(m) is not None for m in ("cutie", "omegaconf"))
needs_cutie = pytest.mark.skipif(not HAVE_CUTIE, reason="rf-cutie/omegaconf not installed "
                                                        "(optional extra: pip install 'sgdapp[cutie]')")


def test_a_checkpoint_of_another_model_is_refused(tmp_path):
    from sgdapp.policy.perception.cutie import CutieTracker

    path = tmp_path / "linear.pt"
    torch.save(torch.nn.Linear(3, 4).state_dict(), path)
    with pytest.raises(SegmentError, match="not a Cutie checkpoint"):
        CutieTracker.from_checkpoint(path)
    with pytest.raises(SegmentError, match="no such checkpoint"):
        CutieTracker.from_checkpoint(tmp_path / "missing.pt")
    assert size_of({"pixel_encoder.res2.0.conv3.weight": 0, "mask_encoder.a": 0, "key_proj.b": 0,
                    "mask_decoder.c": 0}) == "base"


def _frames():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    labels = np.zeros((120, 160), np.int32)
    labels[10:30, 10:30] = 1
    labels[60:90, 80:120] = 2
    labels[0, :] = 255  # a robot label from the stand-in is not an object
    frames = [Frame(np.roll(rgb, 2 * i, axis=1), np.ones((120, 160), np.float32), np.eye(3), np.eye(4))
              for i in range(3)]
    return frames, labels


@needs_cutie
def test_round_trip_and_tracking(tmp_path):
    from safetensors.torch import save_file
    from sgdapp.policy.perception.cutie import CutieTracker, build_cutie

    torch.manual_seed(0)
    net, conf = build_cutie("small")
    sd = net.state_dict()
    assert size_of(sd) == "small"
    path = tmp_path / "cutie-small.safetensors"
    save_file({k: v.contiguous() for k, v in sd.items()}, str(path))
    tracker = CutieTracker.from_checkpoint(path)
    assert isinstance(tracker, Tracker)
    for a, b in zip(tracker.network.state_dict().values(), sd.values(), strict=True):
        assert torch.equal(a, b)
    frames, labels = _frames()
    with pytest.raises(SegmentError, match="before"):
        tracker.track(frames[0])
    tracker.start(frames[0], labels)
    outs = [tracker.track(f) for f in frames[1:]]
    for out in outs:
        assert out.shape == (120, 160) and out.dtype == np.int32
        assert set(np.unique(out)) <= {0, 1, 2}
    reference = CutieTracker(net, conf)
    reference.start(frames[0], labels)
    assert np.array_equal(reference.track(frames[1]), outs[0])


@needs_cutie
def test_truncated_checkpoint_does_not_fit(tmp_path):
    from sgdapp.policy.perception.cutie import CutieTracker, build_cutie

    net, _ = build_cutie("small")
    sd = dict(net.state_dict())
    sd.pop(next(k for k in sd if k.startswith("mask_decoder.")))
    path = tmp_path / "cut.pt"
    torch.save(sd, path)
    with pytest.raises(SegmentError, match="does not fit Cutie-small"):
        CutieTracker.from_checkpoint(path)
