"""`sgdapp eval`: closed-loop rollouts of a checkpoint in the stand-in."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sgdapp.app.arg_types import (
    add_inference_overrides,
    add_policy_view_flags,
    camera_offset,
    checkpoint_folder,
    region_scale,
)
from sgdapp.app.errors import CliError
from sgdapp.app.provenance import ANY_TASK_HELP, check_task


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluate a checkpoint with closed-loop rollouts in the stand-in",
                       description="Roll a policy out on fresh evaluation seeds (never demo seeds) through the "
                                   "deployment path (chunk, TCP targets, workspace clamp, Ruckig, servo).")
    p.add_argument("--ckpt", required=True, type=Path, help="checkpoint folder written by sgdapp train")
    p.add_argument("--task", required=True)
    p.add_argument("--any-task", action="store_true", help=ANY_TASK_HELP)
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--max-steps", type=int, default=None,
                   help="10 Hz steps per episode (default: the task's time limit)")
    p.add_argument("--region-scale", type=region_scale, default=1.0, help="object start region area scale k")
    p.add_argument("--camera-offset", type=camera_offset, default=(0.0,) * 6, metavar="tx,ty,tz,rx,ry,rz",
                   help="metres and degrees; rotations turn about the camera's look-at point")
    p.add_argument("--uncalibrated", action="store_true",
                   help="with --camera-offset: give the policy the camera's nominal pose, as after a bump nobody "
                        "re-calibrated (default: the moved camera's true extrinsics)")
    p.add_argument("--seed", type=int, default=0, help="evaluation seed (selects a disjoint set of scenes)")
    p.add_argument("--masks", choices=["oracle", "click"], default="oracle",
                   help="labels from the renderer (oracle) or the click segmenter + tracker")
    p.add_argument("--record", type=Path, default=None, help="also log every rollout as an MCAP episode here")
    add_policy_view_flags(p, "with --record: ")
    add_inference_overrides(p)
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.add_argument("--out", type=Path, default=None, help="write the JSON report to this file too")
    p.set_defaults(func=cmd_eval)


def cmd_eval(args: argparse.Namespace) -> int:
    from sgdapp.sim.camera import GL_HELP, ensure_gl_backend

    ensure_gl_backend()
    try:
        from sgdapp.app.evaluation import EvalSettings, errors_exit, evaluate, save_report, standin_env
        from sgdapp.app.rollout import EpisodeSettings, load_policy
        from sgdapp.sim.tasks import TASKS
    except (ImportError, RuntimeError) as exc:
        raise CliError(f"{GL_HELP} ({exc})") from None
    from sgdapp.policy.config import ConfigError
    from sgdapp.policy.errors import PolicyError

    if args.task not in TASKS:
        raise CliError(f"unknown task {args.task!r}; known tasks: {', '.join(TASKS)}")
    if args.episodes < 1:
        raise CliError("--episodes must be at least 1")
    if args.max_steps is not None and args.max_steps < 1:
        raise CliError("--max-steps must be at least 1")
    if args.uncalibrated and not any(args.camera_offset):
        raise CliError("--uncalibrated needs a --camera-offset: without one the calibration is right")
    checkpoint_folder(args.ckpt)
    check_task(args.ckpt, args.task, args.any_task)
    try:
        policy = load_policy(str(args.ckpt), device=args.device, overrides=args.overrides)
    except (PolicyError, ConfigError) as exc:
        raise CliError(f"cannot load checkpoint {args.ckpt}: {exc}") from None
    settings = EvalSettings(task=args.task, episodes=args.episodes, seed=args.seed, region_scale=args.region_scale,
                            camera_offset=args.camera_offset, masks=args.masks,
                            calibrated=not args.uncalibrated, loop=EpisodeSettings(max_steps=args.max_steps))
    hooks = {}
    if args.record is not None:
        from sgdapp.app.eval_logging import EpisodeLogger, PolicyViewLog

        logger = EpisodeLogger(args.record, task=args.task, checkpoint=str(args.ckpt),
                               policy_view=PolicyViewLog.from_flags(args.log_policy_view, args.log_policy_cloud))
        hooks = logger.hooks()

    def progress(rep) -> None:
        if not args.json:
            state = "success" if rep.success else ("FAIL: " + rep.error if rep.error else f"fail: {rep.failure}")
            print(f"seed {rep.seed}: {state} ({rep.steps} steps)", flush=True)

    env = standin_env(settings)
    try:
        report = evaluate(env, policy, settings, checkpoint=str(args.ckpt),
                          n_objects=len(TASKS[args.task].labelled_bodies), on_episode=progress, **hooks)
    finally:
        env.close()
    if args.out is not None:
        save_report(report, args.out)
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(f"{report.task}: {report.successes}/{report.episodes} = {100 * report.success_rate:.1f}% "
              f"(95% CI {100 * report.ci95_low:.1f}-{100 * report.ci95_high:.1f}), k={report.region_scale}, "
              f"camera offset {report.camera_offset}{'' if report.calibrated else ' (uncalibrated)'}, "
              f"{report.wall_s:.0f} s")
        if report.failures:
            print("failures: " + ", ".join(f"{name} {n}" for name, n in report.failures.items()))
        if report.by_distance:
            print("by start-to-goal distance: " + ", ".join(
                f"{b['from']:.1f}-{b['to']:.1f} m {b['successes']}/{b['episodes']}" for b in report.by_distance))
        if args.record is not None:
            print(f"episodes logged in {args.record}")
    return errors_exit(report)
