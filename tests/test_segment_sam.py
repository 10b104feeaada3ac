"""SAM wiring: a small randomly initialised SAM saved to a file, loaded back, run on a frame.

Shapes and wiring only (random weights segment nothing in particular). Skips with the reason
when the optional `segment-anything` package is not installed.
"""

import importlib.util

import numpy as np
import pytest
import torch
from sgdapp.policy.perception.segment import ClickPoint, Frame, Segmenter, SegmentError

pytestmark = pytest.mark.skipif(importlib.util.find_spec("segment_anything") is None,
                                reason="segment-anything is not installed (optional extra: pip install 'sgdapp[sam]')")

from sgdapp.policy.perception.sam import (  # noqa: E402
    SamSegmenter,
    SamSpec,
    build_sam,
    model_type_of,
    spec_from_state_dict,
)

TINY = SamSpec(embed_dim=32, depth=2, num_heads=2, global_attn_indexes=(1,), window_size=4, image_size=128,
               prompt_dim=32, mask_in_chans=8, decoder_depth=1, decoder_mlp_dim=64, iou_head_depth=2,
               iou_head_hidden=32)


@pytest.fixture(scope="module")
def tiny_sam():
    torch.manual_seed(0)
    return build_sam(TINY)


def _frame():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (60, 80, 3), dtype=np.uint8)
    return Frame(rgb, np.ones((60, 80), np.float32), np.eye(3), np.eye(4))


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
def test_round_trip_through_a_file(tiny_sam, tmp_path, suffix):
    path = tmp_path / f"tiny{suffix}"
    sd = tiny_sam.state_dict()
    if suffix == ".pt":
        torch.save(sd, path)
    else:
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in sd.items()}, str(path))
    assert model_type_of(sd) == "vit"
    assert spec_from_state_dict(sd) == TINY  # the shape is read off the tensors
    seg = SamSegmenter.from_checkpoint(path)
    assert isinstance(seg, Segmenter) and seg.image_size == 128
    for a, b in zip(seg.model.state_dict().values(), sd.values(), strict=True):
        assert torch.equal(a, b)
    pts = [ClickPoint(10, 12, True, 1), ClickPoint(60, 40, True, 2), ClickPoint(62, 41, False, 2)]
    lab = seg.segment(_frame(), pts)
    assert lab.shape == (60, 80) and lab.dtype == np.int32
    assert set(np.unique(lab)) <= {0, 1, 2}
    same = SamSegmenter(tiny_sam).segment(_frame(), pts)  # the in-memory model decides identically
    assert np.array_equal(lab, same)


def test_embedding_is_cached_per_image(tiny_sam):
    seg = SamSegmenter(tiny_sam)
    f = _frame()
    seg.segment(f, [ClickPoint(5, 5)])
    emb = seg._embedding
    seg.segment(f, [ClickPoint(5, 5), ClickPoint(30, 30, obj=2)])
    assert seg._embedding is emb
    assert tuple(emb.shape) == (1, 32, 8, 8)


def test_wrong_checkpoints_are_refused_clearly(tmp_path, tiny_sam):
    other = tmp_path / "linear.pt"
    torch.save(torch.nn.Linear(3, 4).state_dict(), other)
    with pytest.raises(SegmentError, match="not a SAM or MobileSAM checkpoint"):
        SamSegmenter.from_checkpoint(other)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(SegmentError, match="cannot read the checkpoint"):
        SamSegmenter.from_checkpoint(junk)
    code = tmp_path / "pickled.pt"
    torch.save({"x": object()}, code)  # arbitrary pickled objects are never loaded
    with pytest.raises(SegmentError, match="cannot read the checkpoint"):
        SamSegmenter.from_checkpoint(code)
    cut = tmp_path / "cut.pt"
    sd = dict(tiny_sam.state_dict())
    sd.pop("mask_decoder.iou_token.weight")
    torch.save(sd, cut)
    with pytest.raises(SegmentError, match="does not fit"):
        SamSegmenter.from_checkpoint(cut)
    good = tmp_path / "good.pt"
    torch.save(tiny_sam.state_dict(), good)
    with pytest.raises(SegmentError, match="does not match"):
        SamSegmenter.from_checkpoint(good, model_type="vit_b")


def test_clicks_outside_are_refused(tiny_sam):
    with pytest.raises(SegmentError, match="outside"):
        SamSegmenter(tiny_sam).segment(_frame(), [ClickPoint(80, 3)])


def test_mobile_sam_wiring(tmp_path):
    """MobileSAM's TinyViT needs `mobile_sam` and timm (which imports torchvision): skip when absent."""
    from sgdapp.policy.perception.sam import build_mobile_sam

    try:
        model = build_mobile_sam()
    except SegmentError as exc:
        pytest.skip(f"MobileSAM unavailable: {exc}")
    path = tmp_path / "mobile.pt"
    torch.save(model.state_dict(), path)
    seg = SamSegmenter.from_checkpoint(path)
    assert seg.model_type == "vit_t"
    assert seg.segment(_frame(), [ClickPoint(10, 10)]).shape == (60, 80)
