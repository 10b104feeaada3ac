"""`sgdapp mask DATASET`: segment the task objects on the first frame, track them, write `/labels`.

Headless, the clicks come from `--points`: `x,y` starts a new object (objects are numbered in
click order), `x,y,K` adds a positive click to object K, `x,y,-K` a negative one ("not object
K"). The clicks apply to the first selected episode; later episodes are matched to it.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from pathlib import Path

from sgdapp.app.errors import CliError

_EPISODES_RE = re.compile(r"^\d+(-\d+)?$")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "mask", help="segment and track the task objects, writing each episode's /labels",
        description="Click the task objects on the first frame (or pass --points), track them through every "
                    "frame, and write the masks into each episode's /labels channel. Later episodes start from "
                    "the first one's objects by matching.",
        epilog="Examples: sgdapp mask data/pick --headless --points 240,160 330,115 | "
               "sgdapp mask data/pick --headless --segmenter oracle --tracker oracle")
    p.add_argument("dataset", type=Path, help="dataset folder (DATASET/dataset.json)")
    p.add_argument("--segmenter", default="click", choices=["click", "sam", "oracle"],
                   help="first-frame segmentation: click (default, offline, depth-aware), sam (SAM/MobileSAM "
                        "from --checkpoint), oracle (stand-in only: the renderer's labels)")
    p.add_argument("--tracker", default="reproject", choices=["reproject", "cutie", "oracle"],
                   help="tracking: reproject (default: known camera/gripper motion through depth), "
                        "cutie (from a checkpoint), oracle (stand-in only)")
    p.add_argument("--checkpoint", type=Path, help="weights for sam or cutie (a file you provide; nothing is "
                                                   "downloaded)")
    p.add_argument("--tracker-checkpoint", type=Path, help="cutie weights when --checkpoint holds SAM's")
    p.add_argument("--sam-model", choices=["vit_t", "vit_b", "vit_l", "vit_h"],
                   help="SAM variant (default: recognised from the checkpoint)")
    p.add_argument("--points", nargs="+", default=[], metavar="X,Y[,K]",
                   help="clicks on the first frame in pixels: x,y = a new object; x,y,K = object K; "
                        "x,y,-K = negative click for object K")
    p.add_argument("--episodes", default=None,
                   help="episode ids to mask, e.g. 0,2,5-7 (default: all); the first is the reference")
    p.add_argument("--compare-oracle", action="store_true",
                   help="stand-in datasets: also print IoU against the renderer's labels")
    p.add_argument("--headless", action="store_true", help="no TUI: needs --points (or --segmenter oracle)")
    p.set_defaults(func=run)


def parse_points(items: list[str]):
    """`x,y[,K]` strings to ClickPoints (see the module docstring for K)."""
    from sgdapp.policy.perception.segment import ClickPoint

    out: list[ClickPoint] = []
    next_obj = 1
    for text in items:
        parts = [s.strip() for s in text.split(",")]
        try:
            if len(parts) not in (2, 3):
                raise ValueError
            x, y = float(parts[0]), float(parts[1])
            k = int(parts[2]) if len(parts) == 3 else None
        except ValueError:
            raise CliError(f"--points {text!r}: expected x,y or x,y,K with numbers (K an object number, "
                           "negative for a negative click)") from None
        if k == 0:
            raise CliError(f"--points {text!r}: objects are numbered from 1 (use -K for a negative click)")
        if k is None:
            k = next_obj
        out.append(ClickPoint(x, y, positive=k > 0, obj=abs(k)))
        next_obj = max(next_obj, abs(k) + 1)
    return out


def parse_episodes(text: str | None) -> list[int] | None:
    if text is None:
        return None
    ids: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not _EPISODES_RE.match(part):
            raise CliError(f"--episodes {text!r}: expected ids and ranges like 0,2,5-7")
        a, _, b = part.partition("-")
        lo, hi = int(a), int(b or a)
        if hi < lo:
            raise CliError(f"--episodes {text!r}: range {part} runs backwards")
        ids.extend(i for i in range(lo, hi + 1) if i not in ids)
    return ids


def run(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")  # the oracle may replay the stand-in
    from sgdapp.app.masking import MaskingError, MaskOptions, MaskSession, mask_dataset

    points = parse_points(args.points)
    episodes = parse_episodes(args.episodes)
    for flag in ("checkpoint", "tracker_checkpoint"):
        path = getattr(args, flag)
        if path is not None and not path.is_file():
            raise CliError(f"--{flag.replace('_', '-')} {path}: no such file")
    opts = MaskOptions(segmenter=args.segmenter, tracker=args.tracker, checkpoint=args.checkpoint,
                       tracker_checkpoint=args.tracker_checkpoint, sam_model=args.sam_model)

    def progress(done: int, total: int) -> None:
        if sys.stderr.isatty():
            print(f"\r  frame {done}/{total}", end="" if done < total else "\n", file=sys.stderr, flush=True)

    try:
        if not args.headless:
            try:
                from sgdapp.app.tui.mask_screen import run_mask_tui
            except ImportError:
                raise CliError("the interactive mask screen is not available in this build; "
                               "pass --headless with --points") from None
            session = MaskSession.open(args.dataset, opts, episodes, args.compare_oracle)
            return int(run_mask_tui(session, points) or 0)
        results = mask_dataset(args.dataset, opts, points, episodes, args.compare_oracle, progress=progress)
    except MaskingError as exc:
        raise CliError(str(exc)) from exc
    print(f"masked {len(results)} episode(s) of {args.dataset} with {opts.source}")
    return 0
