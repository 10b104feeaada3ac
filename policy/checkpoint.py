"""Checkpoint folders: safetensors weights, JSON config, normaliser statistics. Never pickle.

Layout of a checkpoint directory:
  config.json            PolicyConfig (model + SGP + diffusion + augmentation), format_version
  model.safetensors      raw weights
  ema.safetensors        EMA weights (what inference uses)
  normalizer.safetensors min/max of h and actions
  optimizer.safetensors  AdamW moments, torch RNG, epoch order   (for --resume)
  trainer.json           step, train settings, optimizer param groups (for --resume)
  provenance.json        what it was trained on: task(s), dataset, episodes (optional; absent in old ones)
  manifest.json          written last: file names, sizes and sha256; its absence = partial checkpoint
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.numpy import load_file as load_np
from safetensors.numpy import save_file as save_np
from safetensors.torch import load_file, save_file
from sgdapp.policy.config import ConfigError, PolicyConfig
from sgdapp.policy.errors import CheckpointError
from sgdapp.policy.normalizer import Normalizer

MANIFEST = "manifest.json"
PROVENANCE = "provenance.json"
REQUIRED = ("config.json", "model.safetensors", "ema.safetensors", "normalizer.safetensors")


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    os.replace(tmp, path)


def _tensors(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: v.detach().to("cpu").contiguous() for k, v in state.items()}


def save_checkpoint(
    directory: str | Path,
    cfg: PolicyConfig,
    model_state: Mapping[str, torch.Tensor],
    ema_state: Mapping[str, torch.Tensor],
    normalizer: Normalizer,
    trainer: dict[str, Any] | None = None,
    trainer_tensors: Mapping[str, torch.Tensor] | None = None,
    provenance: Mapping[str, Any] | None = None,
) -> Path:
    """Write a checkpoint; the manifest goes last, so a crash leaves a detectably partial one."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    manifest = d / MANIFEST
    if manifest.exists():
        manifest.unlink()
    files = {
        "config.json": lambda p: p.write_text(cfg.to_json()),
        "model.safetensors": lambda p: save_file(_tensors(model_state), str(p)),
        "ema.safetensors": lambda p: save_file(_tensors(ema_state), str(p)),
        "normalizer.safetensors": lambda p: save_np(
            {k: np.ascontiguousarray(v, np.float32) for k, v in normalizer.state().items()}, str(p)
        ),
    }
    if trainer is not None:
        files["trainer.json"] = lambda p: p.write_text(json.dumps(trainer, indent=2))
        files["optimizer.safetensors"] = lambda p: save_file(_tensors(trainer_tensors or {}), str(p))
    if provenance is not None:
        files[PROVENANCE] = lambda p: p.write_text(json.dumps(dict(provenance), indent=2))
    for name, write in files.items():
        _atomic_write(d / name, write)
    sizes = {name: (d / name).stat().st_size for name in files}
    digests = {name: _sha256(d / name) for name in files}
    _atomic_write(manifest, lambda p: p.write_text(json.dumps({"files": sizes, "sha256": digests}, indent=2)))
    return d


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _manifest(d: Path) -> dict[str, Any]:
    try:
        data = json.loads((d / MANIFEST).read_text())
        if not isinstance(data, dict) or not isinstance(data["files"], dict):
            raise ValueError("no files table")
        return data
    except (ValueError, KeyError) as exc:
        raise CheckpointError(f"{d}/{MANIFEST} is unreadable: {exc}") from exc


def verified(directory: Path, name: str) -> Path:
    """The path of one checkpoint file after checking it against the manifest's sha256, so a
    same-size corruption (a flipped byte in the weights) is refused at load instead of turning
    every action into NaN. Checkpoints written before digests were recorded are not checked."""
    path = directory / name
    want = _manifest(directory).get("sha256", {}).get(name)
    if want is not None and _sha256(path) != want:
        raise CheckpointError(f"checkpoint {directory}: {name} does not match its sha256 in {MANIFEST} "
                              "(the file was damaged or changed after saving)")
    return path


def check_checkpoint(directory: str | Path, need_trainer: bool = False) -> Path:
    """Raise CheckpointError unless `directory` holds a complete checkpoint."""
    d = Path(directory)
    if not d.is_dir():
        raise CheckpointError(f"no checkpoint folder at {d}")
    if not (d / MANIFEST).is_file():
        raise CheckpointError(f"{d} is not a complete checkpoint (no {MANIFEST}: interrupted while saving?)")
    sizes = _manifest(d)["files"]
    needed = list(REQUIRED) + (["trainer.json", "optimizer.safetensors"] if need_trainer else [])
    for name in needed:
        p = d / name
        if not p.is_file():
            raise CheckpointError(f"checkpoint {d} lacks {name}")
        if name in sizes and p.stat().st_size != sizes[name]:
            raise CheckpointError(f"checkpoint {d}: {name} has the wrong size (partial or overwritten)")
    return d


def load_provenance(directory: str | Path) -> dict[str, Any]:
    """What the checkpoint was trained on (`tasks`, `dataset`, `episodes`, `frames`); {} for a
    checkpoint written before provenance was recorded."""
    d = check_checkpoint(directory)
    p = d / PROVENANCE
    if not p.is_file():
        return {}
    try:
        data = json.loads(p.read_text())
    except ValueError as exc:
        raise CheckpointError(f"{p} is unreadable: {exc}") from exc
    if not isinstance(data, dict) or not all(isinstance(t, str) for t in data.get("tasks", [])):
        raise CheckpointError(f"{p} is not a provenance record (expected an object with a list of task names)")
    return data


def load_config(directory: str | Path) -> PolicyConfig:
    d = check_checkpoint(directory)
    try:
        return PolicyConfig.from_json(verified(d, "config.json").read_text())
    except ConfigError as exc:
        raise CheckpointError(f"checkpoint {d}: {exc}") from exc


def load_weights(directory: str | Path, ema: bool = True) -> dict[str, torch.Tensor]:
    d = check_checkpoint(directory)
    name = "ema.safetensors" if ema else "model.safetensors"
    path = verified(d, name)
    try:
        return load_file(str(path))
    except Exception as exc:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(f"checkpoint {d}: cannot read {name}: {exc}") from exc


def load_normalizer(directory: str | Path, cfg: PolicyConfig) -> Normalizer:
    d = check_checkpoint(directory)
    path = verified(d, "normalizer.safetensors")
    try:
        return Normalizer.from_state(load_np(str(path)), cfg.h_dim, cfg.action_dim)
    except Exception as exc:
        raise CheckpointError(f"checkpoint {d}: bad normaliser statistics: {exc}") from exc


def load_trainer(directory: str | Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    d = check_checkpoint(directory, need_trainer=True)
    trainer, tensors = verified(d, "trainer.json"), verified(d, "optimizer.safetensors")
    try:
        return json.loads(trainer.read_text()), load_file(str(tensors))
    except Exception as exc:
        raise CheckpointError(f"checkpoint {d}: cannot read the training state: {exc}") from exc


def load_model_state(model: torch.nn.Module, state: Mapping[str, torch.Tensor], where: str) -> None:
    """load_state_dict with a readable error for a checkpoint that does not fit the config."""
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0:3]
        raise CheckpointError(f"checkpoint {where}: weights do not match its config: {' '.join(first)}") from exc


def optimizer_to_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], list[dict[str, Any]]]:
    """AdamW state as flat tensors plus JSON-able param groups."""
    sd = opt.state_dict()
    tensors = {}
    for idx, st in sd["state"].items():
        for k, v in st.items():
            tensors[f"opt.{idx}.{k}"] = v if isinstance(v, torch.Tensor) else torch.tensor(v)
    return tensors, sd["param_groups"]


def optimizer_from_tensors(
    opt: torch.optim.Optimizer, tensors: Mapping[str, torch.Tensor], groups: list[dict[str, Any]]
) -> None:
    state: dict[int, dict[str, torch.Tensor]] = {}
    for key, v in tensors.items():
        if key.startswith("opt."):
            _, idx, name = key.split(".", 2)
            state.setdefault(int(idx), {})[name] = v
    opt.load_state_dict({"state": state, "param_groups": groups})
