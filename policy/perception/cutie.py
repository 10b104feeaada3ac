"""Cutie (video object segmentation) as a tracker, from a checkpoint the user provides.

Optional extra: `pip install 'sgdapp[cutie]'` (the `rf-cutie` package and its `omegaconf`). The
project never downloads weights, and that includes the ImageNet ResNet that Cutie's constructor
would fetch for its encoders: it is built uninitialised here, since the checkpoint overwrites it.
Cutie-small and Cutie-base are told apart by the checkpoint's tensors; loading is strict (Cutie's
own loader silently skips tensors that do not fit, which would hide a wrong file).
"""

from __future__ import annotations

import contextlib
import importlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sgdapp.policy.perception.segment import ROBOT_LABEL, Frame, SegmentError, check_frame, load_tensors

CUTIE_SIZES = ("small", "base")


@dataclass(frozen=True)
class CutieConfig:
    """Inference settings (Cutie's "generic" video defaults, short-term memory only)."""

    mem_every: int = 5
    max_mem_frames: int = 5
    max_internal_size: int = 480  # Cutie resizes the short side down to this, -1: never
    top_k: int = 30


def _modules() -> dict[str, Any]:
    try:
        omegaconf = importlib.import_module("omegaconf")
        mods = {name: importlib.import_module(f"cutie.{name}") for name in
                ("model.cutie", "inference.inference_core", "model.utils.resnet", "config")}
    except ImportError as exc:
        raise SegmentError(f"Cutie is not installed ({exc}); pip install 'sgdapp[cutie]' "
                           "or use the reproject tracker, which needs no extra package") from exc
    mods["omegaconf"] = omegaconf
    return mods


def size_of(sd: dict[str, Any], path: Path | str = "checkpoint") -> str:
    """'base' (ResNet-50 pixel encoder) or 'small' (ResNet-18); SegmentError if not a Cutie checkpoint."""
    needed = ("pixel_encoder.", "mask_encoder.", "key_proj.", "mask_decoder.")
    if not all(any(k.startswith(p) for k in sd) for p in needed):
        sample = ", ".join(sorted(sd)[:3]) or "no tensors"
        raise SegmentError(f"{path}: not a Cutie checkpoint (its tensors start {sample}); "
                           "--checkpoint for the cutie tracker must be a Cutie state dict")
    return "base" if any(k.startswith("pixel_encoder.") and ".conv3." in k for k in sd) else "small"


def model_config(size: str, cfg: CutieConfig = CutieConfig()):
    """Cutie's own YAML (eval config + model/base + model/<size>) without hydra, as an OmegaConf config."""
    if size not in CUTIE_SIZES:
        raise SegmentError(f"unknown Cutie size {size!r}; choose one of {', '.join(CUTIE_SIZES)}")
    mods = _modules()
    oc = mods["omegaconf"].OmegaConf
    folder = Path(mods["config"].__file__).parent
    root = oc.load(folder / "eval_config.yaml")
    for key in ("defaults", "hydra", "datasets"):
        root.pop(key, None)
    model = oc.load(folder / "model" / "base.yaml")
    if size != "base":
        extra = oc.load(folder / "model" / f"{size}.yaml")
        extra.pop("defaults", None)
        model = oc.merge(model, extra)
    root.model = model
    root.merge_with({"mem_every": cfg.mem_every, "max_mem_frames": cfg.max_mem_frames, "use_long_term": False,
                     "max_internal_size": cfg.max_internal_size, "top_k": cfg.top_k, "amp": False,
                     "save_aux": False, "flip_aug": False, "chunk_size": -1})
    return root


@contextlib.contextmanager
def _no_pretrained(resnet_module) -> Iterator[None]:
    """Build Cutie's ResNets uninitialised (the constructor would download ImageNet weights)."""
    saved = {n: getattr(resnet_module, n) for n in ("resnet18", "resnet50")}
    try:
        for n, fn in saved.items():
            setattr(resnet_module, n, lambda *a, _fn=fn, **kw: _fn(*a, **{**kw, "pretrained": False}))
        yield
    finally:
        for n, fn in saved.items():
            setattr(resnet_module, n, fn)


def build_cutie(size: str, cfg: CutieConfig = CutieConfig()):
    """A randomly initialised Cutie network of the given size, in eval mode."""
    mods = _modules()
    conf = model_config(size, cfg)
    with _no_pretrained(mods["model.utils.resnet"]):
        net = mods["model.cutie"].CUTIE(conf).eval()
    return net, conf


class CutieTracker:
    """Cutie's memory-based propagation of the first mask; ~0.2 s per frame for Cutie-small on a CPU."""

    name = "cutie"

    def __init__(self, network: Any, config: Any) -> None:
        self.network = network
        self.config = config
        self._core: Any = None
        self._objects: list[int] = []

    @classmethod
    def from_checkpoint(cls, path: str | Path, cfg: CutieConfig = CutieConfig()) -> CutieTracker:
        sd = load_tensors(path)
        size = size_of(sd, path)
        net, conf = build_cutie(size, cfg)
        try:
            net.load_state_dict(sd, strict=True)
        except RuntimeError as exc:
            first = " ".join(str(exc).splitlines()[:2])
            raise SegmentError(f"{path}: the checkpoint does not fit Cutie-{size}: {first}") from exc
        return cls(net, conf)

    @staticmethod
    def _image(frame: Frame):
        import torch

        return torch.as_tensor(np.ascontiguousarray(frame.rgb), dtype=torch.float32).permute(2, 0, 1) / 255.0

    def start(self, frame: Frame, labels: np.ndarray) -> None:
        import torch

        check_frame(frame, need_depth=False)
        labels = np.asarray(labels)
        if labels.shape != frame.shape:
            raise SegmentError(f"label image {labels.shape} does not match the frame {frame.shape}")
        core_mod = importlib.import_module("cutie.inference.inference_core")
        self._core = core_mod.InferenceCore(self.network, self.config)
        self._objects = sorted(int(v) for v in np.unique(labels) if 0 < v < ROBOT_LABEL)
        mask = torch.as_tensor(np.where(labels < ROBOT_LABEL, labels, 0).astype(np.int64))
        with torch.inference_mode():
            self._core.step(self._image(frame), mask, objects=self._objects)

    def track(self, frame: Frame) -> np.ndarray:
        import torch

        if self._core is None:
            raise SegmentError("tracker.track() before tracker.start()")
        check_frame(frame, need_depth=False)
        with torch.inference_mode():
            prob = self._core.step(self._image(frame))
            mask = self._core.output_prob_to_mask(prob)
        return mask.numpy().astype(np.int32)
