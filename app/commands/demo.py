"""`sgdapp demo`: the README's main job.

Runs the scripted expert through one episode of every task in the stand-in and saves the
first and last camera frames of each, so a newcomer sees the whole simulated set-up work.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from sgdapp.app.errors import CliError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the stand-in end to end and save pictures")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="folder for pictures and the summary")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=cmd_demo)


def cmd_demo(args: argparse.Namespace) -> int:
    from sgdapp.sim.camera import GL_HELP, GLBackendError, ensure_gl_backend

    ensure_gl_backend()
    try:
        from sgdapp.sim.env import SimConfig, SimEnv
        from sgdapp.sim.experts import run_expert_episode
        from sgdapp.sim.images import colourise_depth, colourise_labels, save_png, side_by_side
        from sgdapp.sim.tasks import TASKS
    except (ImportError, RuntimeError) as exc:
        raise CliError(f"{GL_HELP} ({exc})") from None

    args.out.mkdir(parents=True, exist_ok=True)
    summary = []
    for name in TASKS:
        env = SimEnv(name, SimConfig())
        frames = []
        try:
            first = env.reset(args.seed)
            frames.append(first)
            result = run_expert_episode(env, args.seed)
            frames.append(env.observe())
        except GLBackendError as exc:
            raise CliError(str(exc)) from None
        finally:
            env.close()
        rows = [side_by_side(f.rgb, colourise_depth(f.depth), colourise_labels(f.labels)) for f in frames]
        import numpy as np

        path = args.out / f"{name}.png"
        save_png(str(path), np.concatenate(rows, axis=0))
        summary.append({"task": name, "seed": args.seed, "success": result.success, "steps": result.steps,
                        "picture": str(path)})
        print(f"{name:<12} expert {'succeeded' if result.success else 'FAILED'} in {result.steps} steps -> {path}")
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    return 0 if all(s["success"] for s in summary) else 1
