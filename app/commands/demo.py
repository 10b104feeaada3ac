"""`sgdapp demo`: the whole pipeline on the stand-in, the README's main job.

Ten expert demos are recorded to MCAP, a policy is trained on a small CPU budget, evaluated
in closed loop on fresh scenes, and the evaluation is written as MCAP episodes plus a Rerun
recording. Each stage is the very subcommand a user would type (`record`, `train`, `eval`,
`replay`), so the demo exercises the real paths. Stages whose outputs already exist are
reused, so an interrupted demo continues where it stopped.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from sgdapp.app.errors import CliError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="record 10 expert demos, train, evaluate and replay, on the stand-in",
                       description="The whole pipeline in one command on the MuJoCo stand-in.")
    p.add_argument("--task", default="pick-place")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="folder for demos, checkpoint and results")
    p.add_argument("--demos", type=int, default=10)
    p.add_argument("--preset", default="sgd")
    p.add_argument("--steps", type=int, default=3000,
                   help="training steps (default %(default)s: ~8 min on 2 quiet cores)")
    p.add_argument("--points", type=int, default=256, help="points per cloud (default %(default)s)")
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--threads", type=int, default=2,
                   help="training threads (default %(default)s). A fixed count makes the run repeatable: with the "
                        "same count, training is bit-for-bit the same on a busy or an idle machine")
    p.add_argument("--episodes", type=int, default=20, help="evaluation episodes")
    p.add_argument("--region-scale", type=float, default=1.0, help="evaluate with the start region scaled by k")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fresh", action="store_true", help="ignore outputs of an earlier run")
    p.set_defaults(func=cmd_demo)


def _stage(name: str, argv: list[str]) -> None:
    from sgdapp.app.cli import main

    print(f"\n== {name}: sgdapp {' '.join(argv)}", flush=True)
    t0 = time.perf_counter()
    rc = main(argv)
    if rc != 0:
        raise CliError(f"the {name} stage failed (exit {rc})")
    print(f"== {name} done in {time.perf_counter() - t0:.0f} s", flush=True)


def cmd_demo(args: argparse.Namespace) -> int:
    import shutil

    out: Path = args.out
    if args.fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    demos, ckpt, evals = out / "demos", out / "checkpoint", out / "eval"
    report_path, rrd = out / "eval.json", out / "eval.rrd"
    timings: dict[str, float] = {}

    t0 = time.perf_counter()
    if not (demos / "dataset.json").exists():
        _stage("record", ["record", "--robot", "sim", "--teleop", "expert", "--task", args.task, "--episodes",
                          str(args.demos), "--out", str(demos), "--seed", str(args.seed), "--until-success",
                          "--headless"])
    timings["record_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    trained = out / "checkpoint.done"  # written only after the train stage finished
    if not trained.exists():
        train = ["train", str(demos), "--out", str(ckpt), "--preset", args.preset, "--seed", str(args.seed),
                 "--points", str(args.points), "--threads", str(args.threads), "--headless"]
        train += ["--steps", str(args.steps)]
        if args.batch is not None:
            train += ["--batch", str(args.batch)]
        _stage("train", train)
        trained.write_text(f"{args.preset}\n")
    timings["train_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    if evals.exists():
        shutil.rmtree(evals)
    _stage("eval", ["eval", "--ckpt", str(ckpt), "--task", args.task, "--episodes", str(args.episodes),
                    "--region-scale", str(args.region_scale), "--seed", str(args.seed), "--record", str(evals),
                    "--out", str(report_path)])
    timings["eval_s"] = time.perf_counter() - t0
    _stage("replay", ["replay", str(evals), "--all", "--save", str(rrd)])

    report = json.loads(report_path.read_text())
    summary = {"task": args.task, "preset": args.preset, "demos": str(demos), "checkpoint": str(ckpt),
               "eval_episodes": str(evals), "rerun": str(rrd), "success_rate": report["success_rate"],
               "successes": report["successes"], "episodes": report["episodes"],
               "ci95": [report["ci95_low"], report["ci95_high"]], **timings}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print("\n" + "=" * 72)
    print(f"{args.task}: {report['successes']}/{report['episodes']} successful "
          f"({100 * report['success_rate']:.0f}%, 95% CI {100 * report['ci95_low']:.0f}-"
          f"{100 * report['ci95_high']:.0f}%) on fresh scenes")
    print(f"demos (MCAP):           {demos}/episodes")
    print(f"checkpoint:             {ckpt}")
    print(f"evaluation (MCAP):      {evals}/episodes")
    print(f"Rerun recording:        {rrd}   (view it: sgdapp replay {evals} --all)")
    print(f"time: record {timings['record_s']:.0f} s, train {timings['train_s']:.0f} s, "
          f"eval {timings['eval_s']:.0f} s")
    return 0
