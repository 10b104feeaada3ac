"""Segment Anything (SAM) and MobileSAM as a click segmenter, from a checkpoint the user provides.

The packages are optional extras (`pip install 'sgdapp[sam]'`) and the project never downloads
weights. Two things make the loading code stand on its own:

* Importing `segment_anything` runs its package `__init__`, which imports torchvision through the
  predictor's resize helper; torchvision is broken beside our CPU torch. The model classes
  themselves need only torch, so `segment_anything.modeling` is imported under a bare package
  when the normal import fails, and the small preprocessing step is done here.
* The ViT variant is read off the state dict's tensor shapes (width, depth, heads, image size,
  which blocks attend globally), so vit_b/l/h and any smaller test model load through one path,
  and a checkpoint of some other model is refused with a clear message instead of a shape dump.

State dicts are read with `torch.load(weights_only=True)` or safetensors: never unpickled.
"""

from __future__ import annotations

import importlib
import importlib.util
import re
import sys
import types
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from sgdapp.policy.perception.segment import (
    ClickPoint,
    Frame,
    SegmentError,
    check_frame,
    check_points,
    compose,
    load_tensors,
    objects_of,
)

SAM_MODELS = ("vit_t", "vit_b", "vit_l", "vit_h")
_PACKAGES = {"sam": "segment_anything", "mobile": "mobile_sam"}


def import_modeling(package: str) -> types.ModuleType:
    """`<package>.modeling`, importing the package's __init__ only if that works (torchvision)."""
    name = f"{package}.modeling"
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        first_error = exc
    spec = importlib.util.find_spec(package) if package not in sys.modules else None
    if package in sys.modules and not hasattr(sys.modules[package], "__path__"):
        raise SegmentError(f"{package} is shadowed by a non-package module") from first_error
    if spec is None and package not in sys.modules:
        extra = "sam" if package == "segment_anything" else "mobilesam"
        raise SegmentError(f"{package} is not installed (pip install 'sgdapp[{extra}]'); "
                           "the click segmenter needs no extra package") from first_error
    if spec is not None:
        # A bare package object: its submodules import, its __init__ (and torchvision) does not run.
        pkg = importlib.util.module_from_spec(spec)
        pkg.__path__ = list(spec.submodule_search_locations or [])
        sys.modules[package] = pkg
    for stale in [m for m in sys.modules if m.startswith(f"{package}.")]:
        del sys.modules[stale]
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise SegmentError(f"{name} cannot be imported: {exc}") from exc


@dataclass(frozen=True)
class SamSpec:
    """The shape of a SAM ViT model, as read from its state dict (vit_b: 768 wide, 12 deep, ...)."""

    embed_dim: int
    depth: int
    num_heads: int
    global_attn_indexes: tuple[int, ...]
    window_size: int
    image_size: int = 1024
    patch_size: int = 16
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    prompt_dim: int = 256
    mask_in_chans: int = 16
    decoder_depth: int = 2
    decoder_mlp_dim: int = 2048
    decoder_heads: int = 8  # not visible in tensor shapes; SAM and MobileSAM both use 8
    iou_head_depth: int = 3
    iou_head_hidden: int = 256
    multimask_outputs: int = 3

    @property
    def name(self) -> str:
        known = {(768, 12): "vit_b", (1024, 24): "vit_l", (1280, 32): "vit_h"}
        return known.get((self.embed_dim, self.depth), f"vit custom {self.embed_dim}x{self.depth}")


def _count(sd: dict[str, Any], pattern: str) -> int:
    rx = re.compile(pattern)
    return len({m.group(1) for k in sd if (m := rx.match(k))})


def _need(sd: dict[str, Any], key: str, path: Path | str) -> Any:
    if key not in sd:
        raise SegmentError(f"{path}: not a SAM checkpoint (no {key!r}); pass a SAM/MobileSAM state dict")
    return sd[key]


def model_type_of(sd: dict[str, Any]) -> str:
    """'vit_t' for MobileSAM's TinyViT encoder, 'vit' for SAM's ViT; SegmentError for anything else."""
    if any(k.startswith("image_encoder.patch_embed.seq") or k.startswith("image_encoder.layers.") for k in sd):
        return "vit_t"
    if "image_encoder.patch_embed.proj.weight" in sd:
        return "vit"
    sample = ", ".join(sorted(sd)[:3]) or "no tensors"
    raise SegmentError(f"not a SAM or MobileSAM checkpoint (its tensors start {sample}); "
                       "--checkpoint must be a SAM/MobileSAM state dict")


def spec_from_state_dict(sd: dict[str, Any], path: Path | str = "checkpoint") -> SamSpec:
    """Read the ViT variant off the tensor shapes (see the module docstring)."""
    pw = _need(sd, "image_encoder.patch_embed.proj.weight", path)
    embed, patch = int(pw.shape[0]), int(pw.shape[2])
    grid = int(_need(sd, "image_encoder.pos_embed", path).shape[1])
    depth = _count(sd, r"image_encoder\.blocks\.(\d+)\.norm1\.weight")
    if depth == 0 or "image_encoder.blocks.0.attn.rel_pos_h" not in sd:
        raise SegmentError(f"{path}: a ViT without relative positions is not a SAM image encoder")
    head_dim = int(sd["image_encoder.blocks.0.attn.rel_pos_h"].shape[1])
    spans = [int(sd[f"image_encoder.blocks.{i}.attn.rel_pos_h"].shape[0]) for i in range(depth)]
    global_idx = tuple(i for i, s in enumerate(spans) if s == 2 * grid - 1)
    windowed = [s for s in spans if s != 2 * grid - 1]
    ln = _need(sd, "mask_decoder.transformer.layers.0.mlp.lin1.weight", path)
    return SamSpec(
        embed_dim=embed, depth=depth, num_heads=embed // head_dim, global_attn_indexes=global_idx,
        window_size=(windowed[0] + 1) // 2 if windowed else 0, image_size=grid * patch, patch_size=patch,
        mlp_ratio=int(sd["image_encoder.blocks.0.mlp.lin1.weight"].shape[0]) / embed,
        qkv_bias="image_encoder.blocks.0.attn.qkv.bias" in sd,
        prompt_dim=int(_need(sd, "image_encoder.neck.0.weight", path).shape[0]),
        mask_in_chans=int(_need(sd, "prompt_encoder.mask_downscaling.3.weight", path).shape[0]),
        decoder_depth=_count(sd, r"mask_decoder\.transformer\.layers\.(\d+)\.norm1\.weight"),
        decoder_mlp_dim=int(ln.shape[0]),
        iou_head_depth=_count(sd, r"mask_decoder\.iou_prediction_head\.layers\.(\d+)\.weight"),
        iou_head_hidden=int(_need(sd, "mask_decoder.iou_prediction_head.layers.0.weight", path).shape[0]),
        multimask_outputs=int(_need(sd, "mask_decoder.mask_tokens.weight", path).shape[0]) - 1,
    )


def build_sam(spec: SamSpec):
    """A randomly initialised SAM of the given shape (segment_anything's own classes)."""
    from functools import partial

    import torch

    m = import_modeling(_PACKAGES["sam"])
    grid = spec.image_size // spec.patch_size
    model = m.Sam(
        image_encoder=m.ImageEncoderViT(
            depth=spec.depth, embed_dim=spec.embed_dim, img_size=spec.image_size, mlp_ratio=spec.mlp_ratio,
            norm_layer=partial(torch.nn.LayerNorm, eps=1e-6), num_heads=spec.num_heads,
            patch_size=spec.patch_size, qkv_bias=spec.qkv_bias, use_rel_pos=True,
            global_attn_indexes=spec.global_attn_indexes, window_size=spec.window_size, out_chans=spec.prompt_dim),
        prompt_encoder=m.PromptEncoder(embed_dim=spec.prompt_dim, image_embedding_size=(grid, grid),
                                       input_image_size=(spec.image_size, spec.image_size),
                                       mask_in_chans=spec.mask_in_chans),
        mask_decoder=m.MaskDecoder(
            num_multimask_outputs=spec.multimask_outputs,
            transformer=m.TwoWayTransformer(depth=spec.decoder_depth, embedding_dim=spec.prompt_dim,
                                            mlp_dim=spec.decoder_mlp_dim, num_heads=spec.decoder_heads),
            transformer_dim=spec.prompt_dim, iou_head_depth=spec.iou_head_depth,
            iou_head_hidden_dim=spec.iou_head_hidden),
        pixel_mean=[123.675, 116.28, 103.53], pixel_std=[58.395, 57.12, 57.375])
    return model.eval()


def build_mobile_sam():
    """MobileSAM (TinyViT encoder, the public vit_t shape), randomly initialised; needs mobile_sam + timm."""
    m = import_modeling(_PACKAGES["mobile"])
    try:
        build = importlib.import_module(f"{_PACKAGES['mobile']}.build_sam")
    except ImportError as exc:
        raise SegmentError(f"MobileSAM cannot be built: {exc}") from exc
    del m
    return build.build_sam_vit_t(checkpoint=None).eval()


class SamSegmenter:
    """Clicks to masks with SAM/MobileSAM: one image encoding per frame (cached), one decode per object."""

    name = "sam"

    def __init__(self, model: Any, model_type: str = "vit") -> None:
        self.model = model
        self.model_type = model_type
        self._key: bytes | None = None
        self._embedding: Any = None
        self._input_size: tuple[int, int] = (0, 0)

    @classmethod
    def from_checkpoint(cls, path: str | Path, model_type: str | None = None) -> SamSegmenter:
        """Build the architecture the checkpoint describes and load it (strictly: every tensor must fit)."""
        sd = load_tensors(path)
        kind = model_type_of(sd)
        if model_type is not None and model_type not in SAM_MODELS:
            raise SegmentError(f"unknown SAM model {model_type!r}; choose one of {', '.join(SAM_MODELS)}")
        if model_type is not None and (model_type == "vit_t") != (kind == "vit_t"):
            raise SegmentError(f"{path}: --sam-model {model_type} does not match the checkpoint, which holds a "
                               f"{'MobileSAM (vit_t)' if kind == 'vit_t' else 'SAM ViT'} model")
        if kind == "vit_t":
            model = build_mobile_sam()
        else:
            spec = spec_from_state_dict(sd, path)
            if model_type is not None and spec.name != model_type:
                raise SegmentError(f"{path}: --sam-model {model_type} does not match the checkpoint ({spec.name})")
            model = build_sam(spec)
        try:
            model.load_state_dict(sd, strict=True)
        except RuntimeError as exc:
            first = str(exc).splitlines()[0:2]
            raise SegmentError(f"{path}: the checkpoint does not fit the SAM model it claims to be: "
                               f"{' '.join(first)}") from exc
        return cls(model.eval(), kind)

    @property
    def image_size(self) -> int:
        return int(self.model.image_encoder.img_size)

    def _encode(self, rgb: np.ndarray) -> None:
        """Resize the long side to the encoder's size, normalise and pad (the model's own preprocess)."""
        import torch
        from sgdapp.policy.perception.click import frame_key

        key = frame_key(Frame(rgb, np.zeros(1, np.float32), np.eye(3), np.eye(4)))
        if key == self._key:
            return
        h, w = rgb.shape[:2]
        s = self.image_size / max(h, w)
        nh, nw = int(h * s + 0.5), int(w * s + 0.5)
        img = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR)
        x = torch.as_tensor(np.ascontiguousarray(img), dtype=torch.float32).permute(2, 0, 1)[None]
        with torch.inference_mode():
            self._embedding = self.model.image_encoder(self.model.preprocess(x))
        self._input_size = (nh, nw)
        self._key = key

    def _decode(self, points: Sequence[ClickPoint], shape: tuple[int, int]) -> np.ndarray:
        import torch

        h, w = shape
        nh, nw = self._input_size
        xy = np.array([[p.x * nw / w, p.y * nh / h] for p in points], np.float32)
        lab = np.array([1 if p.positive else 0 for p in points], np.int64)
        coords = torch.as_tensor(xy)[None]
        labels = torch.as_tensor(lab)[None]
        multi = len(points) == 1  # one click is ambiguous: let SAM offer several and take the best
        with torch.inference_mode():
            sparse, dense = self.model.prompt_encoder(points=(coords, labels), boxes=None, masks=None)
            low, quality = self.model.mask_decoder(
                image_embeddings=self._embedding, image_pe=self.model.prompt_encoder.get_dense_pe(),
                sparse_prompt_embeddings=sparse, dense_prompt_embeddings=dense, multimask_output=multi)
            masks = self.model.postprocess_masks(low, (nh, nw), (h, w))
        best = int(torch.argmax(quality[0]))
        return (masks[0, best] > self.model.mask_threshold).numpy()

    def segment(self, frame: Frame, points: Sequence[ClickPoint]) -> np.ndarray:
        check_frame(frame, need_depth=False)
        check_points(points, frame.shape)
        self._encode(np.asarray(frame.rgb))
        masks = {k: self._decode([p for p in points if p.obj == k], frame.shape) for k in objects_of(points)}
        return compose(masks, frame.shape)
