"""Mask quality and speed on the stand-in: click segmenter, reprojection tracker, matching.

    .venv/bin/python benchmarks/segment.py [--seeds 5] [--tasks pick-place,push,sweep-into,shelf-place]
                                           [--as-recorded] [--frame 50]

Clicks go where a user would put them (the point deepest inside each object of the renderer's
labels); every IoU is against those labels. --as-recorded passes the frames through the
recorder's JPEG colour (q90) and millimetre depth first, as `sgdapp mask` sees them.
Targets (issue 7): click IoU >= 0.8, tracker IoU >= 0.7 after 50 frames, ~55 ms per click.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import cv2
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def interior(mask: np.ndarray) -> tuple[float, float]:
    d = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)
    y, x = np.unravel_index(int(d.argmax()), d.shape)
    return float(x), float(y)


def as_frame(obs, recorded: bool):
    from sgdapp.policy.perception.segment import Frame

    rgb, depth = obs.rgb, obs.depth
    if recorded:
        _, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 90])
        rgb = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
        depth = (np.round(depth * 1000.0) * 0.001).astype(np.float32)
    return Frame(rgb, depth, obs.K, obs.T_base_camera, obs.tcp, obs.gripper)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--tasks", default="pick-place,push,sweep-into,shelf-place")
    ap.add_argument("--as-recorded", action="store_true")
    ap.add_argument("--frame", type=int, default=50, help="frame at which the tracker's IoU is reported")
    args = ap.parse_args()

    from sgdapp.policy.perception.click import ClickSegmenter, analyse
    from sgdapp.policy.perception.match import describe, match_objects
    from sgdapp.policy.perception.segment import ClickPoint, label_ious
    from sgdapp.policy.perception.tracker import ReprojectTracker
    from sgdapp.sim.env import SimConfig, SimEnv
    from sgdapp.sim.experts import make_expert

    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, OpenCV threads "
          f"{cv2.getNumThreads()}, frames {'as recorded (JPEG q90, mm depth)' if args.as_recorded else 'rendered'}")
    header = (f"{'task':12s} {'seed':>4s} {'click IoU':>12s} {'ms/frame':>8s} {'ms/click':>8s} "
              f"{'match':>10s} {'ms':>5s} {'track@' + str(args.frame):>12s} {'mean':>11s} {'last':>11s} "
              f"{'ms/fr':>6s} {'frames':>6s}")
    print(header)
    print("-" * len(header))
    totals: dict[str, list] = {"click": [], "track": [], "ms_click": [], "ms_frame": [], "ms_track": []}
    for task in args.tasks.split(","):
        env = SimEnv(task, SimConfig(width=320, height=240))
        ref_models = None
        for seed in range(args.seeds):
            obs = env.reset(seed)
            f0 = as_frame(obs, args.as_recorded)
            clicks = [ClickPoint(*interior(obs.labels == k), True, k) for k in (1, 2)]
            seg = ClickSegmenter()
            t = time.perf_counter()
            lab0 = seg.segment(f0, clicks)
            ms_frame = (time.perf_counter() - t) * 1e3  # first click on a new frame: analysis + 2 objects
            t = time.perf_counter()
            seg.segment(f0, clicks)
            ms_click = (time.perf_counter() - t) * 1e3  # one more click: the frame's analysis is cached
            click_iou = label_ious(lab0, obs.labels, [1, 2])
            match_txt, ms_match = "ref", 0.0
            if ref_models is None:
                ref_models = describe(f0, lab0)
            else:
                t = time.perf_counter()
                ms = match_objects(ref_models, f0)
                ms_match = (time.perf_counter() - t) * 1e3
                pts = [m.click for m in ms if m.click is not None]
                mlab = seg.segment(f0, pts)
                match_txt = "/".join(f"{v:.2f}" for v in label_ious(mlab, obs.labels, [1, 2]).values())
            tracker = ReprojectTracker()
            tracker.start(f0, lab0)
            expert = make_expert(env)
            per, times, i, done_at = [], [], 0, None
            while not env.done:
                obs = env.step(expert.act(obs))
                i += 1
                t = time.perf_counter()
                lab = tracker.track(as_frame(obs, args.as_recorded))
                times.append(time.perf_counter() - t)
                per.append(label_ious(lab, obs.labels, [1, 2]))
                if done_at is None and env.success():
                    done_at = i
                if done_at is not None and i >= done_at + 3:
                    break
            at = per[min(args.frame, len(per)) - 1]
            mean = {k: float(np.mean([p[k] for p in per])) for k in (1, 2)}

            def f(d):
                return "/".join(f"{v:.2f}" for v in d.values())

            print(f"{task:12s} {seed:4d} {f(click_iou):>12s} {ms_frame:8.1f} {ms_click:8.1f} {match_txt:>10s} "
                  f"{ms_match:5.0f} {f(at):>12s} {f(mean):>11s} {f(per[-1]):>11s} "
                  f"{np.mean(times) * 1e3:6.1f} {len(per) + 1:6d}")
            totals["click"].extend(click_iou.values())
            totals["track"].extend(at.values())
            totals["ms_click"].append(ms_click)
            totals["ms_frame"].append(ms_frame)
            totals["ms_track"].extend(times)
        env.close()
    t = time.perf_counter()
    for _ in range(10):
        analyse(f0)
    print("-" * len(header))
    print(f"click IoU min {min(totals['click']):.3f} mean {np.mean(totals['click']):.3f} | tracker IoU at frame "
          f"{args.frame} min {min(totals['track']):.3f} mean {np.mean(totals['track']):.3f} | median ms: new frame "
          f"{np.median(totals['ms_frame']):.1f}, extra click {np.median(totals['ms_click']):.1f}, tracked frame "
          f"{np.median(totals['ms_track']) * 1e3:.1f}, frame analysis {(time.perf_counter() - t) * 100:.1f}")


if __name__ == "__main__":
    main()
