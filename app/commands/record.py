"""`sgdapp record`: record demonstrations into a dataset folder.

The headless path (`--robot sim --teleop expert --headless`) drives the MuJoCo stand-in with
its scripted expert through the same recording loop and writer as the interactive recorder.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from sgdapp.app.errors import CliError
from sgdapp.drivers.interfaces import SgdappError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("record", help="record demonstrations (RGB-D, robot state, actions) to MCAP",
                       description="Record N episodes into DATASET/episodes/*.mcap and its index.")
    p.add_argument("--robot", default="sim", choices=["sim", "ur5e"],
                   help="robot to record from (sim: the MuJoCo stand-in; ur5e: interactive only)")
    p.add_argument("--teleop", default="expert", choices=["expert", "keyboard", "spacemouse"],
                   help="who operates the arm (expert: the scripted expert of the stand-in)")
    p.add_argument("--task", required=True, help="task name, e.g. pick-place")
    p.add_argument("--episodes", type=int, default=10, help="number of episodes to record (default 10)")
    p.add_argument("--out", required=True, type=Path, help="dataset folder (created if missing; appended to)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first episode; episode k uses seed+k")
    p.add_argument("--headless", action="store_true", help="no TUI (needed for --teleop expert)")
    p.add_argument("--until-success", action="store_true",
                   help="keep recording until N successful episodes (at most 3N attempts)")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--region-scale", type=float, default=1.0, help="object start region scale (stand-in)")
    p.add_argument("--color", choices=["jpeg", "png"], default="jpeg", help="colour encoding (png = lossless)")
    p.add_argument("--jpeg-quality", type=int, default=90)
    p.add_argument("--note", default="", help="operator note stored with each episode")
    p.add_argument("--progress", action="store_true", help="print one line per recorded frame to stderr")
    p.add_argument("--json", action="store_true", help="print the recorded index entries as JSON")
    from sgdapp.app import record_cli

    record_cli.add_args(p)  # the interactive recorder's flags (--host, --camera, ...)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from sgdapp.app.recording import RecordConfig, record_sim
    from sgdapp.recorder.writer import WriterConfig

    if args.episodes < 1:
        raise CliError("--episodes must be at least 1")
    if not 1 <= args.jpeg_quality <= 100:
        raise CliError("--jpeg-quality must be in 1..100")
    if args.width < 16 or args.height < 16:
        raise CliError("--width and --height must be at least 16")
    if not args.headless or args.robot != "sim":
        from sgdapp.app import record_cli

        return record_cli.run(args)  # the interactive recorder (record screen)
    if args.teleop != "expert":
        raise CliError(f"--teleop {args.teleop} needs the interactive recorder: drop --headless "
                       "(or use --teleop expert --headless)")
    if not args.headless:
        raise CliError("the interactive recorder is not available in this build; pass --headless")
    os.environ.setdefault("MUJOCO_GL", "egl")  # offscreen rendering; must precede `import mujoco`
    try:
        import sgdapp.sim.env  # noqa: F401
    except Exception as exc:
        raise CliError(f"the MuJoCo stand-in cannot start: {exc}") from exc
    from sgdapp.sim.tasks import TASKS

    if args.task not in TASKS:
        raise CliError(f"unknown task {args.task!r}; known tasks: {', '.join(TASKS)}")
    cfg = RecordConfig(task=args.task, episodes=args.episodes, out=args.out, seed=args.seed, robot=args.robot,
                       teleop=args.teleop, note=args.note, until_success=args.until_success,
                       writer=WriterConfig(color_format=args.color, jpeg_quality=args.jpeg_quality))

    def on_frame(ep_id: int, frame: int, obs) -> None:
        print(f"episode {ep_id} frame {frame} t={obs.t:.3f}", file=sys.stderr, flush=True)

    log = (lambda s: print(s, file=sys.stderr)) if args.json else print
    try:
        entries = record_sim(cfg, width=args.width, height=args.height, region_scale=args.region_scale,
                             log=log, on_frame=on_frame if args.progress else None)
    except SgdappError as exc:  # the recorder's, the dataset's, no offscreen OpenGL (GLBackendError), ...
        raise CliError(str(exc)) from exc
    except ValueError as exc:  # bad configuration of the stand-in (e.g. region scale)
        raise CliError(str(exc)) from exc
    ok = sum(e.success is True for e in entries)
    if args.json:
        print(json.dumps([e.to_json() for e in entries], indent=1))
    else:
        print(f"recorded {len(entries)} episode(s), {ok} successful, into {args.out}")
    dropped = sum(e.dropped for e in entries)
    if dropped:
        print(f"warning: {dropped} frame(s) were dropped by the writer (see the index)", file=sys.stderr)
    return 0
