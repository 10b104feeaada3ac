"""Policy speed on this machine: training steps/s and peak memory, inference latency, SGP time.

    python benchmarks/policy.py                 # small default and the paper's size, batch 128, 1024 points
    python benchmarks/policy.py --quick         # small default only
    python benchmarks/policy.py --batch 64 --points 512 --sizes small

Each configuration runs in its own process (so peak RSS is its own). Timings are the median
and the minimum over repeated steps; on a shared machine the minimum is the better estimate
of what the code costs, the median of what a user sees. The load average is printed.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import statistics
import tempfile
import time

CPU_TIMES: list[float] = []
"""Process CPU time of each timed call (with 1 thread, a load-robust cost; see the docstring)."""


def _timed(fn, reps: int, warmup: int = 2) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    CPU_TIMES.clear()
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        out.append(time.perf_counter() - t0)
        CPU_TIMES.append(time.process_time() - c0)
    return out


def _train_case(size: str, batch: int, points: int, reps: int, threads: int, q) -> None:
    import torch
    from sgdapp.policy.data import Frames, make_samples
    from sgdapp.policy.network.diffusion import count_parameters
    from sgdapp.policy.presets import make_config
    from sgdapp.policy.train import TrainConfig, Trainer

    torch.set_num_threads(threads)
    cfg = make_config("sgd", size)
    cfg.sgp.n_points, cfg.sgp.n_objects = points, 2
    rng = torch.Generator().manual_seed(0)
    F = 400  # ~ 8 demos of 50 steps
    frames = Frames(
        points=(torch.rand(F, points, 3, generator=rng) - 0.5).numpy(),
        labels=torch.randint(0, 3, (F, points), generator=rng).to(torch.uint8).numpy(),
        h=(torch.rand(F, 9, generator=rng) * 0.1).numpy(),
        rotation=torch.eye(3).expand(F, 3, 3).contiguous().numpy(),
        origin=torch.zeros(F, 3).numpy(),
        action=(torch.rand(F, 4, generator=rng) * 0.04 - 0.02).numpy(),
        episode_start=torch.tensor([0, 100, 200, 300, 400]).numpy(),
    )
    tr = Trainer(cfg, TrainConfig(steps=10**6, batch_size=batch, checkpoint_every=0, device="cpu"), frames,
                 make_samples(frames, cfg), os.path.join(tempfile.gettempdir(), "sgdapp-bench-unused"))
    steps = _timed(tr.train_step, reps)
    step_cpu = min(CPU_TIMES)
    # parts of a step, measured apart
    pts, lab, _, act = tr.batch_tensors(tr.next_batch())
    enc = tr.model.points
    flat_p, flat_l = pts.reshape(-1, points, 3), lab.reshape(-1, points)
    winners = _timed(lambda: enc.winners(flat_p, flat_l), reps)

    def unet_step():
        cond = torch.randn(batch, _cond_dim(cfg))
        out = tr.model.unet(act, torch.zeros(batch, dtype=torch.long), cond)
        out.pow(2).mean().backward()

    unet = _timed(unet_step, reps)
    q.put({
        "kind": "train", "size": size, "batch": batch, "points": points, "threads": threads,
        "params_M": count_parameters(tr.model) / 1e6,
        "step_median_s": statistics.median(steps), "step_min_s": min(steps), "step_cpu_min_s": step_cpu,
        "winners_min_s": min(winners), "unet_fwd_bwd_min_s": min(unet),
        "peak_rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    })


def _cond_dim(cfg) -> int:
    return cfg.n_obs_steps * (cfg.model.encoder_out + cfg.model.h_dims[-1])


def _infer_case(size: str, points: int, reps: int, threads: int, preset: str, q) -> None:
    import numpy as np
    import torch
    from sgdapp.policy.inference import Policy
    from sgdapp.policy.network.diffusion import PointCloudDiffusionNet
    from sgdapp.policy.normalizer import MinMax, Normalizer
    from sgdapp.policy.presets import make_config
    from sgdapp.policy.sgp import observation_cloud
    from sgdapp.policy.synthetic import camera, gripper_h, render

    torch.set_num_threads(threads)
    cfg = make_config(preset, size)
    cfg.sgp.n_points, cfg.sgp.n_objects = points, 1
    K, T = camera(w=320, hgt=240, f=280.0)
    tcp = np.array([0.02, 0.01, 0.3])
    depth, labels = render(K, T, (240, 320), np.array([0.1, 0.0]), 0.06, 0.05, tcp)
    obs = {"depth": depth, "labels": labels, "K": K, "T_base_camera": T, "h": gripper_h(tcp, 0.0)}
    norm = Normalizer(MinMax(-np.ones(9, np.float32), np.ones(9, np.float32)),
                      MinMax(-np.ones(4, np.float32), np.ones(4, np.float32)))
    model = PointCloudDiffusionNet(cfg)
    policy = Policy(cfg, model, norm, torch.device("cpu"))  # the sampling chain through ONNX Runtime where present
    plain = Policy(cfg, model, norm, torch.device("cpu"), fast_cpu=False)  # the same chain in torch
    lat, lat_torch, cpu, cpu_torch = [], [], [], []

    def step(p: Policy, history: list) -> None:
        """One control-loop call: a new observation (a new object) arrives, the last one ages."""
        history[:] = [history[-1], dict(obs)]
        p.act(history)

    hist, hist_torch = [obs, obs], [obs, obs]
    for _ in range(reps):  # interleaved, so load changes hit both alike
        lat += _timed(lambda: step(policy, hist), 1, warmup=0 if lat else 3)
        cpu += CPU_TIMES
        lat_torch += _timed(lambda: step(plain, hist_torch), 1, warmup=0 if lat_torch else 3)
        cpu_torch += CPU_TIMES
    rng = np.random.default_rng(0)
    sgp = _timed(lambda: observation_cloud(depth, labels, K, T, obs["h"], cfg.sgp, rng), reps * 3, warmup=3)
    cfg.sgp.sampling = "uniform"
    fps = _timed(lambda: observation_cloud(depth, labels, K, T, obs["h"], cfg.sgp, rng), reps, warmup=2)
    lat_sorted = sorted(lat)
    q.put({
        "kind": "infer", "size": size, "points": points, "threads": threads, "preset": preset,
        "head": cfg.diffusion.head, "sampler_steps": cfg.diffusion.inference_steps,
        "act_median_ms": 1000 * statistics.median(lat), "act_p95_ms": 1000 * lat_sorted[int(0.95 * (len(lat) - 1))],
        "onnx": policy.sampler is not None, "act_torch_median_ms": 1000 * statistics.median(lat_torch),
        "act_cpu_median_ms": 1000 * statistics.median(cpu),
        "act_torch_cpu_median_ms": 1000 * statistics.median(cpu_torch),
        "sgp_category_median_ms": 1000 * statistics.median(sgp), "sgp_uniform_median_ms": 1000 * statistics.median(fps),
    })


def _run(target, *args) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=target, args=(*args, q))
    p.start()
    result = q.get()
    p.join()
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="small,paper")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="training threads")
    ap.add_argument("--presets", default="sgd,sgd-flow",
                    help="presets whose act latency is measured (sgd: the paper's 10-step DDIM head; "
                         "sgd-flow: the one-step flow head)")
    ap.add_argument("--quick", action="store_true", help="small size only, 5 repetitions")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    sizes = ["small"] if args.quick else args.sizes.split(",")
    reps = 5 if args.quick else args.reps
    print(f"load average before: {os.getloadavg()[0]:.2f} (cores: {os.cpu_count()})")
    rows = []
    for size in sizes:
        rows.append(_run(_train_case, size, args.batch, args.points, reps, args.threads))
        for preset in args.presets.split(","):
            for th in sorted({1, args.threads}):
                rows.append(_run(_infer_case, size, args.points, reps * 4, th, preset))
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    print("\ntraining (one AdamW step incl. EMA; synthetic clouds)")
    print(f"{'size':6} {'params':>8} {'batch':>5} {'points':>6} {'thr':>3} {'step med':>9} {'step min':>9} "
          f"{'cpu min':>8} {'steps/s':>8} {'winners':>8} {'unet':>7} {'peak RSS':>9}")
    for r in rows:
        if r["kind"] == "train":
            ms = {k: r[k] * 1000 for k in ("step_median_s", "step_min_s", "step_cpu_min_s", "winners_min_s",
                                          "unet_fwd_bwd_min_s")}
            print(f"{r['size']:6} {r['params_M']:7.2f}M {r['batch']:5d} {r['points']:6d} {r['threads']:3d} "
                  f"{ms['step_median_s']:7.0f}ms {ms['step_min_s']:7.0f}ms {ms['step_cpu_min_s']:6.0f}ms "
                  f"{1 / r['step_median_s']:8.2f} {ms['winners_min_s']:6.0f}ms {ms['unet_fwd_bwd_min_s']:5.0f}ms "
                  f"{r['peak_rss_MB']:7.0f}MB")
    print("\ninference (act: 2 observations -> SGP -> the head's sampling steps, batch 1; SGP on 240x320)")
    print("act: the sampling chain through ONNX Runtime (onnx = yes) as deployed; torch: the same model in torch;")
    print("wall and CPU-time medians (with one thread, CPU time is the load-robust cost)")
    print(f"{'size':6} {'head':>9} {'points':>6} {'thr':>3} {'onnx':>4} {'act med':>8} {'act p95':>8} {'act cpu':>8} "
          f"{'torch med':>9} {'torch cpu':>9} {'ratio':>6} {'SGP cat':>8} {'SGP fps':>8}")
    for r in rows:
        if r["kind"] == "infer":
            head = f"{r['head']}x{r['sampler_steps']}"
            print(f"{r['size']:6} {head:>9} {r['points']:6d} {r['threads']:3d} {'yes' if r['onnx'] else 'no':>4} "
                  f"{r['act_median_ms']:6.1f}ms {r['act_p95_ms']:6.1f}ms {r['act_cpu_median_ms']:6.1f}ms "
                  f"{r['act_torch_median_ms']:7.1f}ms {r['act_torch_cpu_median_ms']:7.1f}ms "
                  f"{r['act_torch_median_ms'] / r['act_median_ms']:5.2f}x "
                  f"{r['sgp_category_median_ms']:6.2f}ms {r['sgp_uniform_median_ms']:6.2f}ms")


if __name__ == "__main__":
    main()
