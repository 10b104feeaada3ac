"""`sgdapp sim ...`: check, render and list the stand-in's tasks."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from sgdapp.app.arg_types import camera_offset, region_scale
from sgdapp.app.errors import CliError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="the MuJoCo UR5e stand-in: check tasks, render the camera")
    ssub = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND", required=True)

    c = ssub.add_parser("check", help="run the scripted expert and report success and timings")
    c.add_argument("--task", required=True)
    c.add_argument("--episodes", type=int, default=10)
    c.add_argument("--region-scale", type=region_scale, default=1.0)
    c.add_argument("--seed", type=int, default=0, help="first seed; episode i uses seed + i")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.set_defaults(func=cmd_check)

    r = ssub.add_parser("render", help="write colour, depth and labels side by side to a PNG")
    r.add_argument("--task", required=True)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--region-scale", type=region_scale, default=1.0)
    r.add_argument("--camera-offset", type=camera_offset, default=(0.0,) * 6, metavar="tx,ty,tz,rx,ry,rz",
                   help="metres and degrees; rotations turn about the camera's look-at point")
    r.add_argument("--width", type=int, default=320)
    r.add_argument("--height", type=int, default=240)
    r.add_argument("--out", required=True, type=Path)
    r.set_defaults(func=cmd_render)

    t = ssub.add_parser("tasks", help="list the tasks")
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=cmd_tasks)


def _env(task: str, **config):
    from sgdapp.sim.camera import GL_HELP, GLBackendError, ensure_gl_backend

    ensure_gl_backend()
    try:
        from sgdapp.sim.env import SimConfig, SimEnv
        from sgdapp.sim.tasks import TASKS
    except (ImportError, RuntimeError) as exc:  # mujoco refuses to import with a bad MUJOCO_GL
        raise CliError(f"{GL_HELP} ({exc})") from None

    if task not in TASKS:
        raise CliError(f"unknown task {task!r}; known tasks: {', '.join(TASKS)}")
    try:
        return SimEnv(task, SimConfig(**config))
    except GLBackendError as exc:
        raise CliError(str(exc)) from None
    except ValueError as exc:  # a bad configuration (region scale, camera offset)
        raise CliError(str(exc)) from None


def cmd_check(args: argparse.Namespace) -> int:
    from sgdapp.sim.camera import GLBackendError
    from sgdapp.sim.experts import run_expert_episode

    if args.episodes <= 0:
        raise CliError("--episodes must be positive")
    env = _env(args.task, region_scale=args.region_scale, render=False)
    step_s: list[float] = []
    render_s: list[float] = []
    results = []
    last = [time.perf_counter()]

    def on_step(_prev, _action, _obs) -> None:
        now = time.perf_counter()
        step_s.append(now - last[0])
        t0 = time.perf_counter()
        env.camera.read()
        render_s.append(time.perf_counter() - t0)
        last[0] = time.perf_counter()

    try:
        for i in range(args.episodes):
            last[0] = time.perf_counter()
            results.append(run_expert_episode(env, args.seed + i, on_step=on_step))
            if not args.json:
                r = results[-1]
                print(f"seed {r.seed}: {'success' if r.success else 'FAIL'} in {r.steps} steps")
    except GLBackendError as exc:
        raise CliError(str(exc)) from None
    finally:
        env.close()
    successes = sum(r.success for r in results)
    report = {
        "task": args.task,
        "episodes": len(results),
        "successes": successes,
        "success_rate": successes / len(results),
        "mean_steps": sum(r.steps for r in results) / len(results),
        "step_ms": 1e3 * sum(step_s) / max(len(step_s), 1),
        "render_ms": 1e3 * sum(render_s) / max(len(render_s), 1),
        "region_scale": args.region_scale,
        "seeds": [r.seed for r in results],
        "failed_seeds": [r.seed for r in results if not r.success],
    }
    if args.json:
        print(json.dumps(report))
    else:
        print(f"{args.task}: {successes}/{len(results)} ({100 * report['success_rate']:.0f}%), "
              f"mean {report['mean_steps']:.1f} steps, step {report['step_ms']:.2f} ms, "
              f"render {report['render_ms']:.2f} ms")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    from sgdapp.sim.camera import GLBackendError
    from sgdapp.sim.images import colourise_depth, colourise_labels, save_png, side_by_side

    env = _env(args.task, region_scale=args.region_scale, camera_offset=args.camera_offset,
               width=args.width, height=args.height)
    try:
        obs = env.reset(args.seed)
    except GLBackendError as exc:
        raise CliError(str(exc)) from None
    finally:
        env.close()
    image = side_by_side(obs.rgb, colourise_depth(obs.depth), colourise_labels(obs.labels))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_png(str(args.out), image)
    print(f"wrote {args.out}")
    return 0


def cmd_tasks(args: argparse.Namespace) -> int:
    from sgdapp.sim.tasks import TASKS

    rows = []
    for name, cls in TASKS.items():
        goal = cls.goal_region
        rows.append({"name": name, "description": cls.description, "objects": list(cls.labelled_bodies),
                     "time_limit_s": cls.time_limit_s, "object_region": {"centre": cls.object_region.centre,
                                                                         "half": cls.object_region.half},
                     "goal_region": None if goal is None else {"centre": goal.centre, "half": goal.half}})
    if args.json:
        print(json.dumps(rows))
    else:
        for r in rows:
            print(f"{r['name']:<12} {r['description']}  (labels: {', '.join(r['objects'])}; "
                  f"{r['time_limit_s']:.0f} s)")
    return 0
