"""Recorder benchmark: real-time RGB-D recording (drops, writer CPU, size) and training decode rate.

    python benchmarks/recorder.py                 # 640x480 @ 30 Hz for 60 s, then decode rates
    python benchmarks/recorder.py --seconds 10    # quicker
    python benchmarks/recorder.py --policy-view   # only: what the policy-view channels add to a rollout log
    python benchmarks/recorder.py --read          # only: what checking chunk CRCs costs the reader

The stand-in renders 640x480 at about 40 ms a frame on a 2-core CPU, slower than 30 Hz, so the
source is a pool of frames the stand-in rendered beforehand while its scripted expert worked,
replayed at exactly `--fps` in real time with fresh timestamps. What is measured is the
recorder's cost: the control-loop side of `write()`, the writer thread's CPU per frame, frames
dropped by the bounded queue, and the file size per minute.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
from sgdapp.recorder.reader import EpisodeReader
from sgdapp.recorder.writer import EpisodeInfo, EpisodeWriter, WriterConfig


def sim_pool(task: str, width: int, height: int, n: int, seed: int = 0):
    """n observations (and the expert's actions) rendered by the stand-in."""
    from sgdapp.sim.env import SimConfig, SimEnv
    from sgdapp.sim.experts import make_expert

    env = SimEnv(task, SimConfig(width=width, height=height))
    obs = env.reset(seed)
    expert = make_expert(env)
    pool = []
    while len(pool) < n:
        a = expert.act(obs)
        pool.append((obs, a))
        obs = env.step(a)
        if env.done or env.success():
            obs = env.reset(seed + len(pool))
            expert = make_expert(env)
    return env.camera_info, pool


class ServoTicker:
    """A stand-in for a 500 Hz servo loop in the same process: how late does each tick wake up?

    The writer thread shares the GIL with such a loop; this measures what that costs it.
    """

    def __init__(self, hz: float) -> None:
        self.period = 1.0 / hz
        self.late: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        nxt = time.perf_counter() + self.period
        while not self._stop.is_set():
            now = time.perf_counter()
            if nxt > now:
                time.sleep(nxt - now)
            self.late.append(time.perf_counter() - nxt)
            nxt += self.period
            if time.perf_counter() > nxt + self.period:  # fell behind by more than a tick: resync
                nxt = time.perf_counter() + self.period

    def __enter__(self) -> ServoTicker:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def summary(self) -> str:
        a = 1e3 * np.asarray(self.late)
        return f"{np.percentile(a, 50):.2f} / {np.percentile(a, 99):.2f} / {a.max():.1f}"


def record_realtime(path: Path, camera, pool, fps: float, seconds: float, config: WriterConfig) -> dict:
    info = EpisodeInfo(task="benchmark", robot="sim", camera=camera, teleop="expert")
    n = round(fps * seconds)
    period = 1.0 / fps
    write_s = []
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    w = EpisodeWriter(path, info, config)
    start = time.perf_counter()
    late = 0
    for k in range(n):
        due = start + k * period
        now = time.perf_counter()
        if due > now:
            time.sleep(due - now)
        elif now - due > period:
            late += 1
        obs, act = pool[k % len(pool)]
        obs = replace(obs, t=k * period)
        c0 = time.perf_counter()
        w.write(obs, act)
        write_s.append(time.perf_counter() - c0)
    rep = w.close(success=True)
    wall = time.perf_counter() - start
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    return {"frames": n, "written": rep.frames, "dropped": rep.dropped, "late_ticks": late, "wall_s": wall,
            "writer_cpu_ms_per_frame": 1e3 * rep.writer_cpu_s / max(rep.frames, 1),
            "write_call_ms_median": 1e3 * statistics.median(write_s),
            "write_call_ms_p99": 1e3 * float(np.percentile(write_s, 99)),
            "process_cpu_pct": 100 * cpu / wall, "mb": rep.bytes / 1e6,
            "mb_per_min": rep.bytes / 1e6 * 60.0 / seconds}


def policy_view_cost(tmp: Path, task: str, width: int, height: int, steps: int, n_points: int,
                     fps: float = 10.0) -> list[dict]:
    """A rollout log written as `sgdapp eval --record` writes it, without and with the policy's
    channels (SGP clouds of `n_points` from the stand-in's own frames, a 4-step horizon every 3
    steps, a target per step), paced at `fps`: bytes, control-loop ms per step, writer CPU."""
    from sgdapp.app.eval_logging import PolicyViewLog, log_step, log_target
    from sgdapp.app.rollout import PolicyView, StepRecord
    from sgdapp.policy.presets import make_config
    from sgdapp.policy.sgp import observation_cloud
    from sgdapp.sim.env import SimConfig, SimEnv
    from sgdapp.sim.experts import make_expert
    from sgdapp.sim.tasks import TASKS

    env = SimEnv(task, SimConfig(width=width, height=height))
    cfg = make_config("sgd")
    cfg.sgp.n_points, cfg.sgp.n_objects = n_points, len(TASKS[task].labelled_bodies)
    rng = np.random.default_rng(0)
    obs = env.reset(0)
    expert = make_expert(env)
    records = []
    for k in range(steps):  # the expert stands in for the policy; the clouds are real SGP clouds
        a = expert.act(obs)
        view = None
        if k % 3 == 0:
            c = observation_cloud(obs.depth, obs.labels, obs.K, obs.T_base_camera, obs.h, cfg.sgp, rng)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = c.rotation, c.origin
            horizon = np.tile([*a.delta_xyz, a.gripper], (4, 1))
            view = PolicyView(c.points, c.labels, T, horizon)
        rec = StepRecord(k, replace(obs, t=k / fps), replace(a, source="policy"), view)
        obs = env.step(a)
        rec.target = env.last_target
        records.append(rec)
    camera = env.camera_info
    env.close()
    rows = []
    configs = {"without the policy view": PolicyViewLog.off(), "chunks and targets only": PolicyViewLog(cloud=False),
               "with it all": PolicyViewLog()}
    for name, view_log in configs.items():
        path = tmp / f"policy_view_{len(rows)}.mcap"
        path.unlink(missing_ok=True)
        w = EpisodeWriter(path, EpisodeInfo(task=task, robot="sim", camera=camera, teleop="policy"), WriterConfig())
        call_s, step_s = [], []
        start = time.perf_counter()
        for k, rec in enumerate(records):
            due = start + k / fps
            if due > time.perf_counter():
                time.sleep(due - time.perf_counter())
            c0 = time.perf_counter()
            log_step(w, rec, view_log)
            log_target(w, rec, view_log)
            (call_s if rec.view is not None else step_s).append(time.perf_counter() - c0)
        rep = w.close(success=True)
        every = call_s + step_s
        rows.append({"name": name, "frames": rep.frames, "dropped": rep.dropped + rep.policy_dropped,
                     "bytes": rep.bytes, "loop_ms_per_step": 1e3 * statistics.mean(every),
                     "loop_ms_call_step": 1e3 * statistics.median(call_s),
                     "writer_cpu_ms_per_step": 1e3 * rep.writer_cpu_s / max(rep.frames, 1)})
    return rows


def print_policy_view_cost(rows: list[dict], n_points: int, width: int, height: int) -> None:
    off = rows[0]
    print(f"\n| rollout log, {off['frames']} steps at {width}x{height}, {n_points}-point clouds every 3 steps | "
          "bytes (added) | control loop ms/step, mean (median on policy steps) | writer CPU ms/step | dropped |")
    print("|---|---|---|---|---|")
    for r in rows:
        added = "" if r is off else f" ({r['bytes'] - off['bytes']:+,}, {100 * (r['bytes'] / off['bytes'] - 1):+.1f}%)"
        print(f"| {r['name']} | {r['bytes']:,}{added} | {r['loop_ms_per_step']:.3f} ({r['loop_ms_call_step']:.3f}) "
              f"| {r['writer_cpu_ms_per_step']:.2f} | {r['dropped']} |")


def decode_rate(path: Path, rgb: bool, repeats: int = 3, verify_crc: bool = True) -> tuple[float, int]:
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        with EpisodeReader(path, verify_crc=verify_crc) as ep:
            arr = ep.load_arrays(rgb=rgb)
        rates.append(len(arr) / (time.perf_counter() - t0))
    return statistics.median(rates), len(arr)


def read_cost(tmp: Path, task: str, repeats: int) -> int:
    """What checking every chunk's CRC costs the reader: decode rates of one 320x240 stand-in
    episode with the check and without it, interleaved, `repeats` times each."""
    camera, pool = sim_pool(task, 320, 240, 100)
    path = tmp / "read_320x240.mcap"
    path.unlink(missing_ok=True)
    with EpisodeWriter(path, EpisodeInfo(task=task, robot="sim", camera=camera, teleop="expert"),
                       WriterConfig(block_when_full=True)) as w:
        for k, (obs, act) in enumerate(pool):
            w.write(replace(obs, t=0.1 * k), act)
        w.close(success=True)
    rates: dict[tuple[bool, bool], list[float]] = {}
    for _ in range(repeats):
        for rgb in (False, True):
            for crc in (True, False):
                rates.setdefault((rgb, crc), []).append(decode_rate(path, rgb, repeats=1, verify_crc=crc)[0])
    print(f"| read, 320x240 stand-in episode, {len(pool)} frames, median of {repeats} | CRC checked fps | "
          "unchecked fps | checked / unchecked |")
    print("|---|---|---|---|")
    worst = float("inf")
    for rgb in (False, True):
        on, off = statistics.median(rates[(rgb, True)]), statistics.median(rates[(rgb, False)])
        worst = min(worst, on)
        print(f"| {'with colour' if rgb else 'depth only (training)'} | {on:.0f} | {off:.0f} | {on / off:.3f} |")
    la = os.getloadavg()
    print(f"\nmachine: {os.cpu_count()} CPUs, load average {la[0]:.1f} (1 min) at the end")
    return 0 if worst >= 300 else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--pool", type=int, default=90, help="distinct stand-in frames to cycle through")
    ap.add_argument("--task", default="pick-place")
    ap.add_argument("--jpeg-quality", type=int, default=90)
    ap.add_argument("--chunk-mb", type=float, default=WriterConfig.chunk_bytes / 2**20,
                    help="close a chunk when it grows past this (MiB)")
    ap.add_argument("--formats", default="jpeg,png", help="colour encodings to run, comma-separated")
    ap.add_argument("--servo-hz", type=float, default=500.0,
                    help="also tick a loop at this rate in-process and report its lateness (0: off)")
    ap.add_argument("--out", type=Path, default=None, help="keep the recorded files here")
    ap.add_argument("--policy-view", action="store_true",
                    help="only measure what the policy-view channels add to a rollout log (eval/deploy)")
    ap.add_argument("--policy-steps", type=int, default=200, help="steps of that rollout (the task's 20 s)")
    ap.add_argument("--policy-points", type=int, default=1024, help="points per cloud (the sgd preset's)")
    ap.add_argument("--read", action="store_true", help="only: what the reader's CRC check costs its frames/s")
    ap.add_argument("--repeats", type=int, default=7, help="with --read: runs per setting")
    args = ap.parse_args(argv)
    tmp = Path(args.out or tempfile.mkdtemp(prefix="sgdapp-bench-"))
    tmp.mkdir(parents=True, exist_ok=True)
    if args.read:
        return read_cost(tmp, args.task, args.repeats)
    if args.policy_view:  # the rollout's own resolution: eval's default 320x240
        rows = policy_view_cost(tmp, args.task, 320, 240, args.policy_steps, args.policy_points)
        print_policy_view_cost(rows, args.policy_points, 320, 240)
        la = os.getloadavg()
        print(f"\nmachine: {os.cpu_count()} CPUs, load average {la[0]:.1f} (1 min) at the end")
        return 0 if not any(r["dropped"] for r in rows) else 1

    t0 = time.perf_counter()
    camera, pool = sim_pool(args.task, args.width, args.height, args.pool)
    print(f"stand-in rendered {len(pool)} frames at {args.width}x{args.height} "
          f"({1e3 * (time.perf_counter() - t0) / len(pool):.0f} ms/frame incl. physics)", file=sys.stderr)
    rows = []
    servo = {}
    if args.servo_hz:
        with ServoTicker(args.servo_hz) as tick:
            time.sleep(min(10.0, args.seconds / 2))
        servo["idle (no recording)"] = tick.summary()
    for fmt in args.formats.split(","):
        path = tmp / f"realtime_{fmt}.mcap"
        path.unlink(missing_ok=True)
        cfg = WriterConfig(color_format=fmt, jpeg_quality=args.jpeg_quality,
                           chunk_bytes=int(args.chunk_mb * 2**20))
        if args.servo_hz:
            with ServoTicker(args.servo_hz) as tick:
                r = record_realtime(path, camera, pool, args.fps, args.seconds, cfg)
            servo[f"while recording, colour {fmt}"] = tick.summary()
        else:
            r = record_realtime(path, camera, pool, args.fps, args.seconds, cfg)
        rgb_rate, _ = decode_rate(path, rgb=True, repeats=1)
        depth_rate, _ = decode_rate(path, rgb=False, repeats=1)
        rows.append((f"{args.width}x{args.height} @{args.fps:g} Hz, {args.seconds:g} s, colour {fmt}, "
                     f"chunks <= {args.chunk_mb:g} MiB", r,
                     depth_rate, rgb_rate))

    # Training decode rate at the policy's resolution, on a real stand-in episode.
    camera_s, pool_s = sim_pool(args.task, 320, 240, 100)
    small = tmp / "decode_320x240.mcap"
    small.unlink(missing_ok=True)
    with EpisodeWriter(small, EpisodeInfo(task=args.task, robot="sim", camera=camera_s, teleop="expert"),
                       WriterConfig(block_when_full=True)) as w:
        for k, (obs, act) in enumerate(pool_s):
            w.write(replace(obs, t=0.1 * k), act)
        w.close(success=True)
    d_rate, n_small = decode_rate(small, rgb=False)
    r_rate, _ = decode_rate(small, rgb=True)

    print()
    print("| run | frames | dropped | writer CPU ms/frame | write() ms median / p99 | process CPU % | "
          "MB/min | decode fps depth-only / with colour |")
    print("|---|---|---|---|---|---|---|---|")
    for name, r, dr, rr in rows:
        print(f"| {name} | {r['written']}/{r['frames']} | {r['dropped']} | {r['writer_cpu_ms_per_frame']:.1f} | "
              f"{r['write_call_ms_median']:.2f} / {r['write_call_ms_p99']:.2f} | {r['process_cpu_pct']:.0f} | "
              f"{r['mb_per_min']:.0f} | {dr:.0f} / {rr:.0f} |")
    print(f"| decode for training, 320x240 stand-in episode, {n_small} frames, median of 3 | | | | | | | "
          f"{d_rate:.0f} / {r_rate:.0f} |")
    if servo:
        print(f"\n| {args.servo_hz:g} Hz loop in the same process | tick lateness ms median / p99 / max |")
        print("|---|---|")
        for name, v in servo.items():
            print(f"| {name} | {v} |")
    la = os.getloadavg()
    print(f"\nmachine: {os.cpu_count()} CPUs, load average {la[0]:.1f} / {la[1]:.1f} / {la[2]:.1f} "
          "(1/5/15 min) at the end; files in {tmp}".replace("{tmp}", str(tmp)))
    worst = max(r["dropped"] for _, r, _, _ in rows)
    return 0 if worst == 0 and d_rate >= 300 else 1


if __name__ == "__main__":
    sys.exit(main())
