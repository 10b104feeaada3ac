"""Stand-in speed: physics step, RGB-D-label render, 10 Hz control step, whole episode.

    .venv/bin/python benchmarks/sim.py [--calls 300] [--task pick-place]

Prints medians (and p90) in milliseconds against the targets of the foundation issue:
colour + depth + labels at 240x320 within 10 ms, a control step (IK + 50 physics steps)
within 5 ms, a 200-step episode with rendering within 3 s.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def timeit(fn, calls: int) -> np.ndarray:
    out = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--task", default="pick-place")
    args = ap.parse_args()

    import mujoco
    from sgdapp.drivers.interfaces import Action
    from sgdapp.drivers.kinematics import tool_down_pose
    from sgdapp.sim.env import SimConfig, SimEnv

    rows = []
    env = SimEnv(args.task, SimConfig(render=False))
    env.reset(0)
    rows.append(("physics step (mj_step)", timeit(lambda: mujoco.mj_step(env.model, env.data), args.calls), None))
    env.reset(0)
    rng = np.random.default_rng(0)

    def ik_only():
        p = np.array([0.45, 0.0, 0.2]) + rng.uniform(-0.01, 0.01, 3)
        env.kinematics.ik(tool_down_pose(p, env.home_yaw), env.robot.joint_command)

    rows.append(("IK (from the current command)", timeit(ik_only, args.calls), None))
    sign = [1.0]

    def control_step():
        sign[0] = -sign[0]
        env.step(Action(np.array([0.01 * sign[0], 0.005, 0.0]), 0.0))

    rows.append(("control step: IK + 50 physics steps", timeit(control_step, args.calls), 5.0))
    for h, w, target in ((240, 320, 10.0), (480, 640, None)):
        renv = SimEnv(args.task, SimConfig(width=w, height=h))
        renv.reset(0)
        cam = renv.camera
        rows.append((f"render colour+depth+labels {h}x{w}", timeit(cam.read, args.calls), target))
        rows.append((f"render colour only {h}x{w}", timeit(lambda c=cam: c.read(labels=False), args.calls), None))
        renv.close()
    # A whole episode, 200 control steps with a frame each.
    renv = SimEnv(args.task, SimConfig())
    renv.reset(0)
    t0 = time.perf_counter()
    for i in range(200):
        renv.step(Action(np.array([0.004 * np.sin(i / 8), 0.004 * np.cos(i / 8), 0.0]), 0.0))
    episode_s = time.perf_counter() - t0
    renv.close()

    print(f"sgdapp stand-in benchmark: task {args.task}, {args.calls} calls each, "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, MUJOCO_GL={os.environ['MUJOCO_GL']}")
    print(f"{'measure':<42} {'median ms':>10} {'p90 ms':>8} {'target':>8}  ratio")
    for name, ms, target in rows:
        med = float(np.median(ms))
        ratio = f"{med / target:.2f}" if target else ""
        tgt = f"{target:.1f}" if target else ""
        print(f"{name:<42} {med:>10.3f} {np.percentile(ms, 90):>8.3f} {tgt:>8}  {ratio}")
    print(f"{'200-step episode with rendering (s)':<42} {episode_s:>10.2f} {'':>8} {3.0:>8.1f}  {episode_s / 3.0:.2f}")


if __name__ == "__main__":
    main()
