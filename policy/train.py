"""Training loop: AdamW, cosine schedule with warm-up, EMA, periodic checkpoints, resume.

Works on arrays only (`Frames` + `Samples` from sgdapp.policy.data). Deterministic on a
CPU for a seed: weights are initialised from `torch.manual_seed(seed)` and every random draw
of the loop (epoch order, augmentation, noise, diffusion steps) comes from one CPU generator
whose state is saved with the checkpoint, so a resumed run continues the same sequence.

Under torchrun (`world` given) every rank trains the same model on its own slice of each
global batch: the epoch order comes from a generator seeded `seed` that all ranks share, rank r
takes the r-th `batch_size` of every `world.size * batch_size` indices, and its augmentation and
noise come from its own generator seeded `seed + r`. Gradients (and the logged loss) are
averaged over the ranks before the optimiser step, so weights, optimiser state and EMA stay
identical everywhere. Rank 0 writes the checkpoint, with every rank's generator state in it.
"""

from __future__ import annotations

import ctypes
import dataclasses
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from sgdapp.policy import checkpoint as ckpt
from sgdapp.policy.augment import augment
from sgdapp.policy.config import PolicyConfig
from sgdapp.policy.data import Frames, Samples, fit_normalizer, in_current_frame
from sgdapp.policy.distributed import World, average_, barrier, broadcast_, gather_bytes, rank_device
from sgdapp.policy.errors import CheckpointError, PolicyError
from sgdapp.policy.network.diffusion import PointCloudDiffusionNet
from sgdapp.policy.normalizer import Normalizer


@dataclass
class TrainConfig:
    """Optimisation settings (not needed to rebuild the policy, so kept apart from PolicyConfig)."""

    steps: int = 6000
    """6000 steps of 64: about 10 min on one core of this project's CPU; half of that left one
    training seed in three far behind on the stand-in push (docs/results.md, "Training length")."""
    batch_size: int = 64
    lr: float = 5e-4
    """DP3 uses 1e-4 over ~36k steps; for a CPU budget of a few thousand steps 5e-4 reached a
    lower loss (0.0096 vs 0.0144 after 1500 steps) and 12/20 vs 8/20 on the stand-in push."""
    weight_decay: float = 1e-6
    betas: tuple[float, float] = (0.95, 0.999)
    warmup_steps: int = 500
    """Linear warm-up, capped at a tenth of the run so short runs still train."""
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    checkpoint_every: int = 500
    seed: int = 0
    device: str = "auto"
    threads: int | None = None
    """torch CPU threads; None = all cores (training batches are large enough to scale)."""
    unet_precision: str = "float32"
    """`bfloat16`: the U-Net's forward (and so its backward) under torch.autocast in bfloat16;
    weights, gradients, AdamW, EMA and the point encoder stay float32. About 2x faster U-Net
    steps on a CPU with AVX512-BF16 (DP3's 255M shape: 2.4 -> 1.1 s), but not the same
    function: predictions move by ~1% of their scale. An option (`--set
    train.unet_precision=bfloat16`), not the default: its success rates are not measured."""

    def validate(self) -> TrainConfig:
        if self.steps < 1 or self.batch_size < 1 or self.lr <= 0:
            raise PolicyError("steps, batch size and learning rate must be positive")
        if self.unet_precision not in ("float32", "bfloat16"):
            raise PolicyError(f"unet_precision is float32 or bfloat16, not {self.unet_precision!r}")
        return self


def resolve_device(name: str) -> torch.device:
    """`auto` picks CUDA when present; asking for CUDA without one is an error, not a fallback."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise PolicyError("--device cuda was asked for but torch sees no CUDA device")
    if name not in ("cpu", "cuda"):
        raise PolicyError(f"unknown device {name!r} (auto, cpu or cuda)")
    return torch.device(name)


def _adamw_impl(device: torch.device) -> dict[str, bool]:
    """The fused AdamW kernel: on a CPU the default per-tensor loop costs ~15% of a small step.
    torch < 2.4 has no fused CPU kernel; the multi-tensor (foreach) one is the next best."""
    major, minor = (int(x) for x in torch.__version__.split(".")[:2])
    if device.type == "cuda" or (major, minor) >= (2, 4):
        return {"fused": True}
    return {"foreach": True}


def keep_freed_memory() -> bool:
    """Let glibc keep the memory a training step frees, so the next step reuses it (Linux, glibc).

    A step allocates and frees the same activation and gradient buffers every time. By default
    glibc returns large freed blocks to the kernel (an mmap per allocation above an adaptive
    threshold, heap trimming below it), so each step faults every page back in: ~80k minor page
    faults per step at DP3's 18M shape, ~5% of its CPU time, and ~15% at 255M. The mmap
    threshold at glibc's maximum (32 MB) and no trimming keep those pages. The process stays at
    its peak memory, which a training run reaches every step anyway. Returns whether it applied.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    m_trim_threshold, m_top_pad, m_mmap_threshold = -1, -2, -3
    ok = mallopt(m_mmap_threshold, 32 << 20) == 1
    ok &= mallopt(m_trim_threshold, 2**31 - 1) == 1
    ok &= mallopt(m_top_pad, 64 << 20) == 1
    return bool(ok)


def lr_factor(step: int, total: int, warmup: int) -> float:
    """Linear warm-up then cosine decay to 0 (the schedule of DP3/Diffusion Policy)."""
    warmup = min(warmup, max(total // 10, 1))
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


class EMA:
    """Exponential moving average of the weights with the warm-up decay 1 - (1 + step)^-power."""

    def __init__(self, model: torch.nn.Module, power: float, max_decay: float):
        self.params = [p.detach().clone() for p in model.parameters()]
        self.names = [n for n, _ in model.named_parameters()]
        self.power, self.max_decay = power, max_decay

    def update(self, model: torch.nn.Module, step: int) -> None:
        decay = min(self.max_decay, max(0.0, 1.0 - (1.0 + step) ** -self.power))
        with torch.no_grad():
            torch._foreach_lerp_(self.params, [p.detach() for p in model.parameters()], 1.0 - decay)

    def state_dict(self) -> dict[str, torch.Tensor]:
        return dict(zip(self.names, self.params, strict=True))

    def load(self, state: dict[str, torch.Tensor]) -> None:
        for p, n in zip(self.params, self.names, strict=True):
            p.copy_(state[n])


@dataclass
class Progress:
    step: int
    total: int
    loss: float
    steps_per_s: float
    eta_s: float


class Trainer:
    """Owns model, optimiser, EMA and data tensors; `run()` trains to `train.steps`."""

    def __init__(
        self,
        cfg: PolicyConfig,
        train: TrainConfig,
        frames: Frames,
        samples: Samples,
        out_dir: str | Path,
        normalizer: Normalizer | None = None,
        provenance: dict[str, Any] | None = None,
        world: World | None = None,
    ):
        self.cfg, self.train = cfg.validate(), train.validate()
        self.out_dir = Path(out_dir)
        self.provenance = provenance
        self.world = world
        self.device = rank_device(resolve_device(train.device), world)
        if train.threads:
            torch.set_num_threads(train.threads)
        if self.device.type == "cpu":
            keep_freed_memory()
        if len(samples.obs_index) == 0:
            raise PolicyError("no training samples")
        if world is not None and train.batch_size * world.size > len(samples.obs_index):
            # an epoch shorter than one global batch would leave the last ranks empty slices
            raise PolicyError(
                f"{world.size} processes x batch {train.batch_size} is more than the {len(samples.obs_index)} "
                "training samples: use a smaller --batch or fewer processes"
            )
        if int(frames.labels.max(initial=0)) >= cfg.sgp.n_categories:
            raise PolicyError("frame labels exceed the config's categories: rebuild the point-cloud cache")
        self.normalizer = normalizer or fit_normalizer(frames, samples, cfg.augment, history_frame=cfg.history_frame)
        torch.manual_seed(train.seed)
        self.model = PointCloudDiffusionNet(cfg).to(self.device)
        if world is not None:
            broadcast_([*self.model.parameters(), *self.model.buffers()])
        self.ema = EMA(self.model, train.ema_power, train.ema_max_decay)
        self.opt = torch.optim.AdamW(
            self.model.parameters(), lr=train.lr, betas=train.betas, weight_decay=train.weight_decay,
            **_adamw_impl(self.device),
        )
        self.gen = torch.Generator().manual_seed(train.seed + self.rank)
        # One process: one stream for everything, as it always was. Several: the epoch order is
        # shared (a generator seeded alike on every rank), augmentation and noise are per rank.
        self.order_gen = self.gen if world is None else torch.Generator().manual_seed(train.seed)
        dev = self.device
        self.points = torch.from_numpy(frames.points).to(dev)
        self.labels = torch.from_numpy(frames.labels.astype("int64")).to(dev)
        self.h = torch.from_numpy(frames.h).to(dev)
        self.rotation = torch.from_numpy(frames.rotation).to(dev)
        self.origin = torch.from_numpy(frames.origin).to(dev)
        self.obs_index = torch.from_numpy(samples.obs_index).to(dev)
        self.action = torch.from_numpy(samples.action).to(dev)
        self.step = 0
        self.order = torch.randperm(len(samples.obs_index), generator=self.order_gen)
        self.pos = 0

    @property
    def n_samples(self) -> int:
        return len(self.obs_index)

    @property
    def rank(self) -> int:
        return 0 if self.world is None else self.world.rank

    @property
    def world_size(self) -> int:
        return 1 if self.world is None else self.world.size

    @property
    def is_main(self) -> bool:
        """The process that writes checkpoints and reports progress."""
        return self.world is None or self.world.is_main

    @property
    def global_batch(self) -> int:
        """Samples per optimiser step over all ranks."""
        return self.train.batch_size * self.world_size

    def steps_per_epoch(self) -> int:
        return math.ceil(self.n_samples / self.global_batch)

    def next_global_batch(self) -> torch.Tensor:
        """Sample indices of the next batch of all ranks: shuffled epochs, a new order each epoch."""
        b = self.global_batch
        if self.pos + b > len(self.order):
            rest = self.order[self.pos :]
            self.order = torch.randperm(self.n_samples, generator=self.order_gen)
            self.pos = b - len(rest)
            return torch.cat([rest, self.order[: self.pos]])
        idx = self.order[self.pos : self.pos + b]
        self.pos += b
        return idx

    def next_batch(self) -> torch.Tensor:
        """This rank's share of the next global batch (all of it in a single process)."""
        b = self.train.batch_size
        return self.next_global_batch()[self.rank * b : (self.rank + 1) * b].to(self.device)

    def batch_tensors(self, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Gather, augment (metric space) and normalise one batch."""
        obs = self.obs_index[idx]
        pts, lab, h, act = self.points[obs], self.labels[obs], self.h[obs], self.action[idx]
        if self.cfg.history_frame == "current":
            pts, h = in_current_frame(pts, h, self.rotation[obs], self.origin[obs])
        pts, h, act = augment(pts, h, act, self.cfg.augment, self.gen)
        return pts, lab, self.normalizer.h.normalize(h), self.normalizer.action.normalize(act)

    def train_step(self) -> float:
        for g in self.opt.param_groups:
            g["lr"] = self.train.lr * lr_factor(self.step, self.train.steps, self.train.warmup_steps)
        self.model.train()
        pts, lab, h, act = self.batch_tensors(self.next_batch())
        unet_dtype = torch.bfloat16 if self.train.unet_precision == "bfloat16" else None
        loss = self.model.loss(pts, lab, h, act, self.gen, unet_dtype=unet_dtype)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        loss = loss.detach()
        if self.world is not None:
            loss = loss.clone()
            average_([*(p.grad for p in self.model.parameters() if p.grad is not None), loss], self.world)
        self.opt.step()
        self.ema.update(self.model, self.step)
        self.step += 1
        return float(loss)

    def run(
        self, callback: Callable[[Progress], None] | None = None, every: int = 10, stop_at: int | None = None
    ) -> list[float]:
        """Train to `train.steps` (or pause at `stop_at`, same schedule), checkpointing every
        `checkpoint_every` steps and at the end."""
        losses: list[float] = []
        t0, s0 = time.perf_counter(), self.step
        end = self.train.steps if stop_at is None else min(stop_at, self.train.steps)
        while self.step < end:
            loss = self.train_step()
            if not math.isfinite(loss):
                raise PolicyError(f"training diverged: loss is {loss} at step {self.step}")
            losses.append(loss)
            if self.train.checkpoint_every and self.step % self.train.checkpoint_every == 0:
                self.save()
            if callback is not None and (self.step % every == 0 or self.step == self.train.steps):
                dt = time.perf_counter() - t0
                rate = (self.step - s0) / dt if dt > 0 else 0.0
                eta = (self.train.steps - self.step) / rate if rate > 0 else float("inf")
                recent = losses[-every:]
                callback(Progress(self.step, self.train.steps, sum(recent) / len(recent), rate, eta))
        self.save()
        return losses

    def save(self) -> Path:
        """Write the checkpoint (rank 0 only; every rank must call it, since it gathers the
        ranks' generator states, and returns once the files are complete)."""
        states = [] if self.world is None else gather_bytes(self.gen.get_state(), self.world)
        if not self.is_main:
            barrier()
            return self.out_dir
        tensors, groups = ckpt.optimizer_to_tensors(self.opt)
        trainer: dict[str, Any] = {"step": self.step, "pos": self.pos}
        if self.world is None:
            tensors["rng.torch"] = self.gen.get_state()
        else:
            tensors |= {f"rng.torch.rank{r}": s for r, s in enumerate(states)}
            tensors["rng.order"] = self.order_gen.get_state()
            trainer["world_size"] = self.world.size
        tensors["data.order"] = self.order
        trainer |= {"param_groups": groups, "train": dataclasses.asdict(self.train)}
        path = ckpt.save_checkpoint(
            self.out_dir, self.cfg, self.model.state_dict(), self.ema.state_dict(), self.normalizer,
            trainer, tensors, provenance=self.provenance,
        )
        barrier()
        return path

    def resume(self, directory: str | Path | None = None) -> None:
        """Continue from a checkpoint written by `save()` (same config, same data)."""
        d = Path(directory or self.out_dir)
        saved = ckpt.load_config(d)
        if saved.to_dict() != self.cfg.to_dict():
            raise CheckpointError(f"checkpoint {d} was trained with a different config; cannot resume")
        trainer, tensors = ckpt.load_trainer(d)
        saved_world = int(trainer.get("world_size", 1))
        if saved_world != self.world_size:
            raise CheckpointError(
                f"checkpoint {d} was trained by {saved_world} process(es), this run has {self.world_size}; "
                "resume with the same number (torchrun --nproc-per-node) so every rank's batches continue"
            )
        ckpt.load_model_state(self.model, ckpt.load_weights(d, ema=False), str(d))
        self.ema.load(ckpt.load_weights(d, ema=True))
        self.normalizer = ckpt.load_normalizer(d, self.cfg)
        ckpt.optimizer_from_tensors(self.opt, tensors, trainer["param_groups"])
        if self.world is None:
            self.gen.set_state(tensors["rng.torch"])
        else:
            self.gen.set_state(tensors[f"rng.torch.rank{self.rank}"])
            self.order_gen.set_state(tensors["rng.order"])
        self.order = tensors["data.order"].to(torch.int64)
        if len(self.order) != self.n_samples:
            raise CheckpointError(f"checkpoint {d} was trained on a different number of samples; cannot resume")
        self.step, self.pos = int(trainer["step"]), int(trainer["pos"])
