"""Recorder benchmark: real-time RGB-D recording (drops, writer CPU, size) and training decode rate.

    python benchmarks/recorder.py                 # 640x480 @ 30 Hz for 60 s, then decode rates
    python benchmarks/recorder.py --seconds 10    # quicker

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


def decode_rate(path: Path, rgb: bool, repeats: int = 3) -> tuple[float, int]:
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        with EpisodeReader(path) as ep:
            arr = ep.load_arrays(rgb=rgb)
        rates.append(len(arr) / (time.perf_counter() - t0))
    return statistics.median(rates), len(arr)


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
    args = ap.parse_args(argv)
    tmp = Path(args.out or tempfile.mkdtemp(prefix="sgdapp-bench-"))
    tmp.mkdir(parents=True, exist_ok=True)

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
