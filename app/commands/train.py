"""`sgdapp train DATASET --out CKPT_DIR`: SGP point clouds + SGD training, headless progress."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from typing import TYPE_CHECKING

from sgdapp.app.cpu_load import busy_cores
from sgdapp.app.errors import CliError

if TYPE_CHECKING:
    from sgdapp.policy.distributed import World

DEFAULT_STEPS = 6000
"""`TrainConfig.steps` (kept here too so the parser does not import torch). 6000 rather than
3000: on the stand-in push, training seeds 0/1/2, 94/98/90% against 52/100/92% (docs/results.md)."""


def register(subparsers: argparse._SubParsersAction) -> None:
    from sgdapp.app.arg_types import crop_box, label_list
    from sgdapp.policy.presets import DEFAULT_PRESET, DEFAULT_SIZE, METHOD_PRESETS, SIZES

    p = subparsers.add_parser(
        "train",
        help="train a policy from a dataset of demonstrations",
        description="Build the task-focused point clouds (SGP) once, then train the diffusion policy (SGD).",
    )
    p.add_argument("dataset", help="dataset folder (from `sgdapp record`)")
    p.add_argument("--out", required=True, help="checkpoint folder to write (and to resume from)")
    p.add_argument(
        "--preset",
        default=DEFAULT_PRESET,
        choices=sorted(METHOD_PRESETS),
        help="method: sgd (the paper), dp3 (baseline), or an ablation (default %(default)s)",
    )
    p.add_argument(
        "--size",
        default=DEFAULT_SIZE,
        choices=sorted(SIZES),
        help="network size: small (CPU default) or paper (default %(default)s)",
    )
    length = p.add_mutually_exclusive_group()
    length.add_argument("--steps", type=int, help=f"optimiser steps (default {DEFAULT_STEPS})")
    length.add_argument("--epochs", type=int, help="passes over the training samples instead of --steps")
    p.add_argument("--batch", type=int, default=64, help="batch size (default %(default)s)")
    p.add_argument("--lr", type=float, help="peak learning rate (default: the trainer's)")
    p.add_argument("--points", type=int, help="points per cloud (default: the size's)")
    p.add_argument("--objects", type=int, help="number of masked objects (default: from the masks)")
    p.add_argument(
        "--crop",
        type=crop_box,
        metavar="X0,Y0,Z0,X1,Y1,Z1",
        help="workspace box in the policy's reference frame (metres; relative to the gripper for sgd, "
        "in the robot base frame for dp3): points outside it are dropped; stored in the checkpoint, so "
        "eval and deploy crop the same (default: +-1 m about the origin; write --crop=-0.1,... "
        "when it starts with a minus)",
    )
    p.add_argument(
        "--pixel-stride",
        type=int,
        help="use every k-th background pixel in both directions before sampling (default: the preset's, 2; "
        "object pixels are all kept with category sampling, but uniform sampling thins them too: use 1 for "
        "small frames such as MetaWorld's 128x128); stored in the checkpoint",
    )
    p.add_argument(
        "--background-labels",
        type=label_list,
        metavar="L[,L...]",
        help="object labels to treat as background, e.g. a fixed wall that carries no information about "
        "where to go but would take an object's share of the points (default: none); stored in the checkpoint",
    )
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="set any policy or trainer field (repeatable): e.g. history_frame=current, "
                        "n_action_steps=2, sgp.n_points=512, diffusion.inference_steps=5, train.ema_power=0.8; "
                        "stored in the checkpoint like every other setting")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, help="torch CPU threads (default: all cores; 1 is faster on a busy machine)")
    p.add_argument("--checkpoint-every", type=int, default=500, help="steps between checkpoints")
    p.add_argument("--resume", action="store_true", help="continue the run saved in --out")
    p.add_argument("--include-incomplete", action="store_true", help="also train on incomplete episodes")
    p.add_argument("--include-failed", action="store_true", help="also train on episodes marked failed")
    p.add_argument("--skip-damaged", action="store_true",
                   help="train on the intact frames of damaged episodes, with a warning (default: refuse them; "
                        "`sgdapp dataset repair` keeps the intact frames for good)")
    p.add_argument(
        "--headless",
        action="store_true",
        help="progress lines instead of the train screen (automatic when stdout is not a terminal)",
    )
    p.set_defaults(func=run)


def _fmt_time(s: float) -> str:
    if s != s or s == float("inf"):
        return "--:--"
    m, sec = divmod(int(s), 60)
    h, m = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


def choose_threads(requested: int | None, processes: int = 1) -> int | None:
    """All cores when the machine is idle; otherwise the cores left free, at least one (torch's
    threads wait on each other when one of them shares a core with another job). `processes`
    training processes on this machine (torchrun) share those cores evenly."""
    if requested is not None:
        return requested
    cores = os.cpu_count() or 1
    if cores == 1:
        return None
    busy = busy_cores()
    free = cores - busy
    if free >= cores - 0.5:
        return None if processes == 1 else max(1, cores // processes)
    threads = max(1, int(free + 0.5) // processes)
    print(f"machine busy ({busy:.1f} of {cores} cores in use): training with {threads} thread(s) "
          "(--threads to override)")
    return threads


def join_world(device: str) -> World | None:
    """Under torchrun, join the job's process group (NCCL for CUDA, gloo on CPUs); None otherwise."""
    from sgdapp.policy.distributed import start, world_from_env
    from sgdapp.policy.errors import PolicyError
    from sgdapp.policy.train import resolve_device

    world = world_from_env()
    if world is not None:
        try:
            start(world, resolve_device(device))
        except PolicyError as exc:
            raise CliError(str(exc)) from exc
    return world


def run(args: argparse.Namespace) -> int:
    """Train in this process, or as one rank of a torchrun job: every rank trains, rank 0 alone
    prints (the other ranks' stdout goes nowhere; their errors still reach stderr)."""
    from sgdapp.policy.distributed import stop

    world = join_world(args.device)
    try:
        if world is None or world.is_main:
            return train(args, world)
        with open(os.devnull, "w") as quiet, contextlib.redirect_stdout(quiet):
            return train(args, world)
    finally:
        stop()


def train(args: argparse.Namespace, world: World | None) -> int:
    from sgdapp.app.provenance import training_provenance
    from sgdapp.app.training import crop_text, prepare_frames, usable_entries
    from sgdapp.policy.config import ConfigError, apply_overrides
    from sgdapp.policy.data import make_samples
    from sgdapp.policy.distributed import barrier
    from sgdapp.policy.errors import PolicyError
    from sgdapp.policy.network.diffusion import count_parameters
    from sgdapp.policy.presets import make_config
    from sgdapp.policy.train import Progress, TrainConfig, Trainer

    for name in ("batch", "steps", "epochs", "points", "pixel_stride", "checkpoint_every", "threads"):
        value = getattr(args, name)
        if value is not None and value < (0 if name == "checkpoint_every" else 1):
            raise CliError(f"--{name.replace('_', '-')} must be positive")
    try:
        cfg = make_config(args.preset, args.size)
        if args.points:
            cfg.sgp.n_points = args.points
        if args.crop:
            cfg.sgp.crop_min, cfg.sgp.crop_max = args.crop
        if args.pixel_stride:
            cfg.sgp.pixel_stride = args.pixel_stride
        if args.background_labels:
            cfg.sgp.background_labels = args.background_labels
        apply_overrides(cfg, [o for o in args.overrides if not o.startswith("train.")],
                        sections=("sgp", "model", "diffusion", "augment"))
        cfg.validate()
    except ConfigError as exc:
        raise CliError(str(exc)) from exc
    entries = usable_entries(args.dataset, args.include_incomplete, args.include_failed)
    print(
        f"dataset: {len(entries)} episodes, {sum(e.frames for e in entries)} frames; preset {args.preset}, "
        f"size {args.size}, crop {crop_text(cfg)}, pixel stride {cfg.sgp.pixel_stride}"
        + (f", labels {list(cfg.sgp.background_labels)} as background" if cfg.sgp.background_labels else "")
    )
    if world is not None and not world.is_main:
        barrier()  # rank 0 builds the point-cloud cache once; the others then read it
    frames = prepare_frames(args.dataset, entries, cfg, args.seed, n_objects=args.objects,
                            skip_damaged=args.skip_damaged)
    if world is not None and world.is_main:
        barrier()
    samples = make_samples(frames, cfg)
    processes = 1 if world is None else world.size
    steps = args.steps or DEFAULT_STEPS
    if args.epochs:
        steps = args.epochs * -(-len(samples.obs_index) // (args.batch * processes))
    train = TrainConfig(
        steps=steps,
        batch_size=args.batch,
        seed=args.seed,
        device=args.device,
        checkpoint_every=args.checkpoint_every,
        threads=choose_threads(args.threads, 1 if world is None else world.local_size),
    )
    if args.lr:
        train.lr = args.lr
    try:
        apply_overrides(train, [o[len("train."):] for o in args.overrides if o.startswith("train.")])
    except ConfigError as exc:
        raise CliError(str(exc)) from exc
    try:
        trainer = Trainer(cfg, train, frames, samples, args.out, provenance=training_provenance(args.dataset, entries),
                          world=world)
        if args.resume:
            trainer.resume()
            print(f"resuming at step {trainer.step}")
    except PolicyError as exc:
        raise CliError(str(exc)) from exc
    ranks = "" if world is None else f" x {world.size} processes (batch {args.batch} each)"
    print(
        f"model: {count_parameters(trainer.model) / 1e6:.2f}M parameters on {trainer.device}{ranks}; "
        f"{len(samples.obs_index)} samples, {steps} steps of batch {trainer.global_batch} "
        f"({steps / trainer.steps_per_epoch():.0f} epochs)"
    )
    tty = sys.stdout.isatty()
    if tty and not args.headless and world is None:
        from sgdapp.app.tui.train_screen import TrainerJob, run_train_tui

        return run_train_tui(TrainerJob(trainer, f"{args.preset} on {args.dataset}"))
    start = time.perf_counter()

    def show(p: Progress) -> None:
        width = 30
        done = int(width * p.step / p.total)
        line = (
            f"[{'#' * done}{'.' * (width - done)}] {p.step}/{p.total} loss {p.loss:.4f} "
            f"{p.steps_per_s:.2f} steps/s ETA {_fmt_time(p.eta_s)}"
        )
        if tty:
            print("\r" + line, end="" if p.step < p.total else "\n", flush=True)
        else:
            print(line, flush=True)

    every = 10 if tty else max(1, steps // 50)
    try:
        trainer.run(callback=show if trainer.is_main else None, every=every)
    except PolicyError as exc:
        raise CliError(str(exc)) from exc
    except KeyboardInterrupt:
        if world is not None:  # the other ranks are being stopped too: no collective save now
            print(f"\ninterrupted at step {trainer.step}; the last periodic checkpoint in {args.out} "
                  "can be resumed (--resume, same number of processes)")
            return 130
        trainer.save()
        print(f"\ninterrupted at step {trainer.step}; saved to {args.out} (continue with --resume)")
        return 130
    print(f"done in {_fmt_time(time.perf_counter() - start)}; checkpoint in {args.out}")
    return 0
