"""Stand-in speed: physics step, RGB-D-label render, 10 Hz control step, whole episode.

    .venv/bin/python benchmarks/sim.py [--calls 300] [--task pick-place] [--episodes 3]

Prints, per measure, the median and minimum CPU time of this process (`time.process_time`) and
the median wall time, in milliseconds, against the targets of the foundation issue: colour +
depth + labels at 240x320 within 10 ms, a control step (Ruckig stream + 50 cycles of IK and
physics) within 5 ms, a 200-step episode with rendering within 3 s. CPU time is the figure to
compare on a shared machine: wall time also counts the time other processes hold the cores.
The ratio column is the CPU median (for the episode, the best of `--episodes`) over the target.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def timeit(fn: Callable[[], object], calls: int) -> tuple[np.ndarray, np.ndarray]:
    """CPU and wall milliseconds of each of `calls` calls."""
    cpu, wall = np.empty(calls), np.empty(calls)
    for i in range(calls):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        cpu[i], wall[i] = time.process_time() - c0, time.perf_counter() - w0
    return cpu * 1e3, wall * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--task", default="pick-place")
    ap.add_argument("--episodes", type=int, default=3, help="200-step episodes; the best one is reported")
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

    def ik_only() -> None:
        p = np.array([0.45, 0.0, 0.2]) + rng.uniform(-0.01, 0.01, 3)
        env.kinematics.ik(tool_down_pose(p, env.home_yaw), env.robot.joint_command)

    rows.append(("IK (from the current command)", timeit(ik_only, args.calls), None))
    sign = [1.0]

    def control_step() -> None:
        sign[0] = -sign[0]
        env.step(Action(np.array([0.01 * sign[0], 0.005, 0.0]), 0.0))

    rows.append(("control step: stream + 50 x (IK + physics)", timeit(control_step, args.calls), 5.0))
    for h, w, target in ((240, 320, 10.0), (480, 640, None)):
        renv = SimEnv(args.task, SimConfig(width=w, height=h))
        renv.reset(0)
        cam = renv.camera
        rows.append((f"render colour+depth+labels {h}x{w}", timeit(cam.read, args.calls), target))
        rows.append((f"render colour only {h}x{w}", timeit(lambda c=cam: c.read(labels=False), args.calls), None))
        renv.close()
    # Whole episodes, 200 control steps with a frame each.
    renv = SimEnv(args.task, SimConfig())
    episode_cpu, episode_wall = [], []
    for _ in range(max(1, args.episodes)):
        renv.reset(0)
        c0, w0 = time.process_time(), time.perf_counter()
        for i in range(200):
            renv.step(Action(np.array([0.004 * np.sin(i / 8), 0.004 * np.cos(i / 8), 0.0]), 0.0))
        episode_cpu.append(time.process_time() - c0)
        episode_wall.append(time.perf_counter() - w0)
    renv.close()

    print(f"sgdapp stand-in benchmark: task {args.task}, {args.calls} calls each, "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}, "
          f"MUJOCO_GL={os.environ['MUJOCO_GL']}")
    print(f"{'measure (ms)':<44} {'cpu med':>8} {'cpu min':>8} {'wall med':>9} {'target':>7}  ratio")
    for name, (cpu, wall), target in rows:
        med = float(np.median(cpu))
        ratio = f"{med / target:.2f}" if target else ""
        tgt = f"{target:.1f}" if target else ""
        print(f"{name:<44} {med:>8.3f} {cpu.min():>8.3f} {np.median(wall):>9.3f} {tgt:>7}  {ratio}")
    best = min(episode_cpu)
    print(f"{'200-step episode with rendering (s)':<44} {np.median(episode_cpu):>8.2f} {best:>8.2f} "
          f"{np.median(episode_wall):>9.2f} {3.0:>7.1f}  {best / 3.0:.2f}")


if __name__ == "__main__":
    main()
