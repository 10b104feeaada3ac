"""`sgdapp deploy --ckpt CKPT`: run a trained policy on the stand-in or a UR5e.

By default the deploy screen opens (first-frame mask by clicks, live view, stop key). With
`--headless` the same engine runs without a screen: the first-frame mask comes from the
oracle (stand-in) or from `--points`. Every run is logged as an MCAP episode in `--log`.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from sgdapp.app.arg_types import add_inference_overrides, add_policy_view_flags, checkpoint_folder
from sgdapp.app.errors import CliError
from sgdapp.app.provenance import ANY_TASK_HELP, check_task, trained_tasks


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("deploy", help="run a trained policy on the arm (stand-in or UR5e), logged to MCAP",
                       description="Mask the first frame, then run the closed loop: tracked labels, SGP, policy, "
                                   "action chunk, motion streamer, robot. Space stops the arm.")
    p.add_argument("--ckpt", required=True, type=Path, help="checkpoint folder written by sgdapp train")
    p.add_argument("--task", default=None,
                   help="the task (the stand-in's scene and success check; the log's label on a real cell); "
                        "default: the checkpoint's own, else pick-place")
    p.add_argument("--any-task", action="store_true", help=ANY_TASK_HELP)
    from sgdapp.app.hardware import add_hardware_args

    add_hardware_args(p)
    p.add_argument("--mask", choices=["click", "oracle"], default="click",
                   help="first-frame mask: clicks (click segmenter) or the stand-in's renderer (oracle)")
    p.add_argument("--tracker", choices=["reproject", "oracle"], default="reproject",
                   help="how the click mask follows the scene (with --mask click)")
    p.add_argument("--points", nargs="+", default=[], metavar="X,Y[,K]",
                   help="headless click mask: pixel clicks on the first frame (K: object, negative = negative click)")
    p.add_argument("--episodes", type=int, default=1, help="headless: episodes to run (default 1)")
    p.add_argument("--max-steps", type=int, default=200, help="10 Hz steps per episode (default 200)")
    p.add_argument("--seed", type=int, default=1000, help="stand-in scene seed of the first episode")
    p.add_argument("--dry-run", action="store_true", help="observe and plan, move nothing")
    p.add_argument("--log", type=Path, default=None,
                   help="dataset folder for the MCAP logs (default: CKPT-deploy next to the checkpoint)")
    add_policy_view_flags(p)
    add_inference_overrides(p)
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--headless", action="store_true", help="no screen (scripts, CI)")
    p.set_defaults(func=run)


def _check(args: argparse.Namespace) -> None:
    if args.episodes < 1 or args.max_steps < 1:
        raise CliError("--episodes and --max-steps must be at least 1")
    checkpoint_folder(args.ckpt)
    if args.mask == "oracle" and args.robot != "sim":
        raise CliError("--mask oracle needs the stand-in's renderer (--robot sim); use --mask click")
    if args.headless and args.mask == "click" and not args.points:
        raise CliError("headless deploy with --mask click needs --points x,y ... (or --mask oracle in the stand-in)")
    if args.width < 16 or args.height < 16:
        raise CliError("--width and --height must be at least 16")


def run(args: argparse.Namespace) -> int:
    _check(args)
    if args.task is None:
        tasks = trained_tasks(args.ckpt)
        args.task = tasks[0] if len(tasks) == 1 else "pick-place"
    else:
        check_task(args.ckpt, args.task, args.any_task)
    os.environ.setdefault("MUJOCO_GL", "egl")
    from sgdapp.app.deploy_session import DeployOptions, DeploySession
    from sgdapp.app.hardware import RigSpec, build_rig_or_exit
    from sgdapp.app.rollout import load_policy
    from sgdapp.policy.config import ConfigError
    from sgdapp.policy.errors import PolicyError

    points = []
    if args.points:
        from sgdapp.app.commands.mask import parse_points

        points = parse_points(args.points)
    try:
        policy = load_policy(str(args.ckpt), device=args.device, overrides=args.overrides)
    except (PolicyError, ConfigError, OSError, ValueError, KeyError) as exc:
        raise CliError(f"cannot load checkpoint {args.ckpt}: {exc}") from None
    log_dir = args.log or args.ckpt.resolve().parent / f"{args.ckpt.resolve().name}-deploy"
    opts = DeployOptions(task=args.task, checkpoint=str(args.ckpt), mask=args.mask, tracker=args.tracker,
                         max_steps=args.max_steps, dry_run=args.dry_run, seed=args.seed, log_dir=log_dir,
                         log_policy_view=args.log_policy_view, log_policy_cloud=args.log_policy_cloud)
    if not args.headless and not (sys.stdin.isatty() and sys.stdout.isatty()):
        raise CliError("the deploy screen needs a terminal (stdin/stdout are not a TTY); pass --headless")
    rig = build_rig_or_exit(RigSpec.from_args(args, realtime=not args.headless))
    try:
        from sgdapp.recorder.dataset import DatasetError

        try:
            session = DeploySession(rig, policy, opts)
        except DatasetError as exc:
            raise CliError(str(exc)) from exc
        if not args.headless:
            from sgdapp.app.tui.deploy_screen import run_deploy_tui

            return run_deploy_tui(session)
        return run_headless(session, points, args.episodes)
    finally:
        rig.close()


def run_headless(session, points, episodes: int) -> int:
    """The deploy engine in this thread: prepare, mask, run, report; one line per episode."""
    from sgdapp.drivers.interfaces import RobotError

    failures = 0
    for _ in range(episodes):
        try:
            session._handle("prepare", None)
        except RobotError as exc:  # e.g. the way home refused: one line, the arm already stopped
            session.rig.robot.stop()
            raise CliError(f"cannot prepare the episode (going home): {type(exc).__name__}: {exc}") from None
        snap = session.snapshot
        if snap.mode == "error":
            raise CliError(snap.message)
        try:
            labels = session.segment(snap.obs, points)
        except Exception as exc:
            raise CliError(f"first-frame mask failed: {exc}") from exc
        if not labels.any():
            raise CliError("the first-frame mask is empty: check --points against the first frame")
        session._handle("run", None if session.options.mask == "oracle" else labels)
        snap = session.snapshot
        r = snap.result
        if r is None:
            raise CliError(snap.message)
        failures += not r.success
        log = f" -> {snap.logged[-1]}" if snap.logged else ""
        print(f"seed {snap.seed}: {'success' if r.success else 'fail'} after {r.steps} steps"
              f"{' (' + r.error + ')' if r.error else ''}{log}", flush=True)
    print(f"{episodes - failures}/{episodes} successful")
    return 0
