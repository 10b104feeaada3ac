"""The paper's MetaWorld benchmark (Table 1 and its region/camera studies) as resumable cells.

    .venv-mw/bin/python benchmarks/metaworld_tables.py [--experiments main,region,camera]
        [--tasks push,pick-place,coffee-pull] [--presets sgd,dp3,dp3-crop] [--seeds 0] [--episodes 20]
        [--steps 6000] [--batch 64] [--train-args '--lr 5e-4 --points 256 --threads 1'] [--report-only]

Set up the environment first: `bash scripts/setup_metaworld.sh` (MetaWorld pins mujoco 3.3.0,
so it lives in `.venv-mw`). Each cell (task, preset, training seed, setting) runs through the
real command line of that environment: `sgdapp metaworld record` (10 successful scripted demos,
seeds from 0), `sgdapp train` (unchanged) and `sgdapp metaworld eval` (200-step episodes on
evaluation seeds disjoint from the demo seeds). Its JSON lands in
`benchmarks/results/metaworld_cells/BUDGET/` and is skipped on the next run with that budget; demos, checkpoints and
logs stay under `benchmarks/results/work/metaworld/` (not committed). Cells run one at a time:
CPU training is the bottleneck and two trainings on two cores only slow each other down.
`--report-only` rebuilds `benchmarks/results/metaworld.{md,json}`.

main, region and camera compare `sgd`, `dp3`, `dp3-crop` and `dp3-crop-px1` (`--presets` picks). `dp3-crop` is
paper_tables' `Variant` mechanism with MetaWorld's boxes: preset `dp3` trained with `--crop` set
to the task's `sgdapp.sim.metaworld.workspace_crop` (MetaWorld world frame; the evidence is beside
`WORKSPACE_CROP` there, measured by `scripts/metaworld_workspace.py`), as DP3 crops its cloud to
the workspace. Plain `dp3` keeps the presets' +-1 m box, so table top, walls and part of the
floor fill most of its farthest-point sample.

This script never imports the `metaworld` package itself; only the subprocesses do.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

from paper_tables import (  # a sibling: `python benchmarks/metaworld_tables.py` puts benchmarks/ on the path
    CAMERA_OFFSETS,
    METRES,
    Budget,
    Cell,
    Variant,
    _locked,
    _run,
    machine,
    policy_recipe,
    preset_label,
    train_preset_and_flags,
    write_json_atomic,
)
from paper_tables import VARIANTS as STAND_IN_VARIANTS
from sgdapp.sim.metaworld.env import TASKS, workspace_crop  # the adapter module; it imports MetaWorld only when used

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
CELLS = RESULTS / "metaworld_cells"
WORK = RESULTS / "work" / "metaworld"
VENV_SGDAPP = ROOT.parent / ".venv-mw" / "bin" / "sgdapp"

PAPER_TASKS = ("dial-turn", "disassemble", "coffee-pull", "soccer", "sweep-into", "hand-insert", "pick-place",
               "push", "shelf-place", "stick-pull", "pick-place-wall")
REGION_TASKS = ("push", "coffee-pull", "pick-place")
PAPER_MEANS = {"dp3": 48.7, "sgd": 97.6}
"""Table 1 of the paper: mean success (%) over the 11 tasks with 10 demos. Per-task figures are
not reproduced here (we do not have them verified). The paper's DP3 crops its cloud to the
workspace, as our `dp3-crop` does."""
PAPER_REGION = {"pick-place": {"sgd": {"1x": 96, "6x": 44}, "dp3": {"1x": 56, "6x": 0}}}
"""The paper's object-region endpoints (success %, demos from the original region); the
figures between them are not in the paper's text."""
VARIANTS = {
    "dp3-crop": Variant("dp3", "DP3 with a workspace crop", crop_by_task=True, crop_of=workspace_crop),
    "dp3-crop-px1": Variant(
        "dp3",
        "DP3 with a workspace crop, every pixel",
        crop_by_task=True,
        crop_of=workspace_crop,
        flags=("--pixel-stride=1",),
    ),
    "sgd-fixed-bg": Variant(
        "sgd",
        "SGD in metres, fixed bodies as background",
        flags_of=lambda task: ((f"--background-labels={','.join(map(str, TASKS[task].fixed_labels))}", *METRES)
                               if TASKS[task].fixed else ()),
    ),
    "sgd-metres": STAND_IN_VARIANTS["sgd-metres"],  # no box: the same variant on both benchmarks
    "sgd-ps10": Variant("sgd", "SGD, points x10 into the encoder, one gain",
                        flags=("--set=model.point_scale=10", "--set=model.point_radius=0")),
}
"""paper_tables' variants with MetaWorld's workspace boxes: names used like presets."""
BASELINES = ("sgd", "dp3", "dp3-crop", "dp3-crop-px1")
"""What main, region and camera compare (`--presets` picks among them). dp3-crop-px1 is dp3-crop without sgdapp's
2-pixel stride, which under uniform sampling thins the 128x128 frame's few object pixels too."""
STUDIES = ("sgd-metres", "sgd-ps10", "sgd-fixed-bg")
"""Variants of our own method, in the main table and the region study, on the tasks they apply to.
`sgd` is the default: points x10 into the encoder with a gain that falls off beyond 0.1 m from the
gripper (`model.point_scale`, `model.point_radius`; rule 4). `sgd-metres` is the recipe before it, the
points in metres (at that scale the policy corrected a sideways offset with 1% of the expert's gain;
scripts/metaworld_sensitivity.py); `sgd-ps10` is x10 with one gain everywhere. `sgd-fixed-bg` trains
`sgd-metres` with the bodies that never move (`TaskSpec.fixed`: pick-place-wall's wall, stick-pull's
thermos, sweep-into's goal) as background, to test whether such a body's share of the points becomes
the landmark the policy steers by."""


EXPERT = "expert"
"""Main-table row of MetaWorld's scripted policy on the same evaluation scenes (no training): the
demonstrator's own success, the ceiling of what its demos can teach."""


def applies(preset: str, task: str) -> bool:
    """A study runs only where it changes something: where its variant adds train flags."""
    return preset not in STUDIES or bool(VARIANTS[preset].train_flags(task))


def sgdapp() -> list[str]:
    """The benchmark environment's CLI (falls back to this interpreter's sgdapp)."""
    return [str(VENV_SGDAPP)] if VENV_SGDAPP.exists() else [sys.executable, "-m", "sgdapp.app.cli"]


def plan(experiments: list[str], tasks: list[str], seeds: list[int], region_scales: list[float],
         view: str = "corner2") -> list[Cell]:
    """Every cell of the experiments; `view` (`sgdapp metaworld --view`) applies to demos and rollouts alike."""
    cells = _plan(experiments, tasks, seeds, region_scales)
    return cells if view == "corner2" else [replace(c, view=view) for c in cells]


def _plan(experiments: list[str], tasks: list[str], seeds: list[int], region_scales: list[float]) -> list[Cell]:
    cells: list[Cell] = []
    for task in tasks:
        for exp in experiments:
            for seed in seeds:
                if exp == "main":
                    cells += [Cell(exp, task, p, seed, "k=1") for p in (EXPERT, *BASELINES, *STUDIES)
                              if applies(p, task)]
                elif exp == "region" and task in REGION_TASKS:
                    cells += [Cell(exp, task, p, seed, f"k={k:g}", region_scale=float(k))
                              for k in region_scales if k != 1.0 for p in (*BASELINES, *STUDIES) if applies(p, task)]
                elif exp == "camera" and task in REGION_TASKS:
                    cells += [Cell(exp, task, p, seed, f"camera:{name}", camera_offset=off)
                              for name, off in CAMERA_OFFSETS.items() for p in BASELINES]
    return cells


def data_name(task: str, view: str = "") -> str:
    return f"{task}_{view}" if view and view != "corner2" else task


def ensure_demos(task: str, budget: Budget, view: str = "") -> Path:
    name = data_name(task, view)
    data = WORK / "data" / name
    with _locked(WORK / "locks" / f"data_{name}.lock"):
        if not (data / "dataset.json").exists() or not (WORK / "data" / f"{name}.done").exists():
            _run([*sgdapp(), "metaworld", "record", "--task", task, "--out", str(data), "--demos", str(budget.demos),
                  "--view", view or "corner2"], WORK / "logs" / f"record_{name}.log")
            (WORK / "data" / f"{name}.done").write_text("ok\n")
    return data


def train_stats(log: Path) -> dict:
    """Parameters and the last reported steps/s, read from `sgdapp train`'s progress lines."""
    text = log.read_text() if log.exists() else ""
    params = re.findall(r"model: ([0-9.]+)M parameters", text)
    rates = re.findall(r"([0-9.]+) steps/s", text)
    return {"params_M": float(params[-1]) if params else None, "steps_per_s": float(rates[-1]) if rates else None}


def n_labels(task: str) -> int:
    """Object categories of a task (bodies and goal markers), passed to `sgdapp train --objects` so a
    marker hidden in the first demo's frames cannot shrink the label space."""
    from sgdapp.sim.metaworld.env import TASKS  # the adapter module; it imports MetaWorld only when used

    return TASKS[task].n_labels


def ensure_checkpoint(task: str, preset: str, seed: int, budget: Budget, view: str = "") -> tuple[Path, float, dict]:
    """`preset` may be a variant name: the checkpoint folder is named after it, so never shared."""
    ckpt = WORK / "ckpt" / f"{data_name(task, view)}_{preset}_s{seed}_{budget.tag}"
    log = WORK / "logs" / f"train_{ckpt.name}.log"
    train_preset, flags = train_preset_and_flags(preset, task, VARIANTS)
    data = ensure_demos(task, budget, view)
    with _locked(WORK / "locks" / f"{ckpt.name}.lock"):
        stamp = ckpt / "train_wall_s.txt"
        if not stamp.exists():
            t0 = time.perf_counter()
            _run([*sgdapp(), "train", str(data), "--out", str(ckpt), "--preset", train_preset, "--steps",
                  str(budget.steps), "--batch", str(budget.batch), "--seed", str(seed), "--device", "auto",
                  "--headless", "--objects", str(n_labels(task)), *budget.train_args, *flags], log)
            stamp.write_text(f"{time.perf_counter() - t0:.1f}\n")
        return ckpt, float(stamp.read_text()), train_stats(log)


def run_cell(cell: Cell, budget: Budget, episodes: int) -> dict:
    """Train (or reuse) the checkpoint, evaluate, write the cell's JSON; returns it."""
    path = cell.path(budget, CELLS)
    if path.exists():
        return json.loads(path.read_text())
    if cell.preset == EXPERT:
        ensure_demos(cell.task, budget, cell.view)  # its seeds are checked disjoint from the evaluation's
        ckpt, train_s, stats, who = None, 0.0, {"params_M": None, "steps_per_s": None}, ["--expert"]
    else:
        ckpt, train_s, stats = ensure_checkpoint(cell.task, cell.preset, cell.seed, budget, cell.view)
        who = ["--ckpt", str(ckpt)]
    out = WORK / "eval" / f"{cell.key}.json"
    offset = ",".join(f"{v:g}" for v in cell.camera_offset)
    _run([*sgdapp(), "metaworld", "eval", *who, "--task", cell.task, "--episodes", str(episodes),
          "--region-scale", str(cell.region_scale), f"--camera-offset={offset}", "--seed", str(cell.seed),
          "--demos", str(WORK / "data" / data_name(cell.task, cell.view)), "--view", cell.view or "corner2",
          *(a for v in budget.eval_set for a in ("--set", v)), "--out", str(out)],
         WORK / "logs" / f"eval_{cell.key.replace('/', '_')}.log")
    report = json.loads(out.read_text())
    variant = {}
    if cell.preset in VARIANTS:
        preset, flags = train_preset_and_flags(cell.preset, cell.task, VARIANTS)
        variant = {"variant": {"preset": preset, "train_flags": list(flags)}}
    result = {"cell": asdict(cell), "budget": asdict(budget), "train_wall_s": train_s, **stats,
              "checkpoint": str(ckpt) if ckpt else report["checkpoint"], **variant, **policy_recipe(ckpt),
              "machine": machine(),
              **{k: report[k] for k in ("task", "episodes", "successes", "success_rate", "ci95_low", "ci95_high",
                                        "seeds", "max_steps", "wall_s")},
              "failures": report.get("failures", {}), "policy_use": report.get("policy_use", {})}
    write_json_atomic(path, result)
    return result


# --- reporting ---------------------------------------------------------------------------------

def load_cells() -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(CELLS.rglob("*.json"))]


def aggregate(results: list[dict]) -> dict:
    """Mean success over training seeds per (experiment, task, preset, setting, budget): cells of
    another training budget are rows of their own, never averaged in as if they were seeds."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        c, b = r["cell"], r["budget"]
        budget = (b["steps"], b["batch"], tuple(b.get("train_args", ())), tuple(b.get("eval_set", ())))
        view = c.get("view") or "corner2"
        groups.setdefault((c["experiment"], c["task"], c["preset"], c["setting"], view, budget), []).append(r)
    table: dict[str, list[dict]] = {}
    for (exp, task, preset, setting, view, _), rs in sorted(groups.items()):
        rates = [r["success_rate"] for r in rs]
        table.setdefault(exp, []).append({
            "task": task, "preset": preset, "setting": setting, "view": view,
            "seeds": sorted(r["cell"]["seed"] for r in rs),
            "episodes_per_seed": rs[0]["episodes"], "successes": [r["successes"] for r in rs],
            "mean_success": sum(rates) / len(rates), "per_seed": rates,
            "ci95_per_seed": [[r["ci95_low"], r["ci95_high"]] for r in rs],
            "train_wall_s": [r["train_wall_s"] for r in rs], "steps_per_s": [r.get("steps_per_s") for r in rs],
            "params_M": rs[0].get("params_M"), "budget": rs[0]["budget"], "max_steps": rs[0].get("max_steps"),
            # a variant's preset and train flags, as its cells recorded them
            **({"variant": rs[0]["variant"]} if "variant" in rs[0] else {}),
        })
    return table


def markdown(table: dict) -> str:
    lines = ["# MetaWorld (the paper's Table 1 setting) with sgdapp's SGP/SGD", "",
             f"Machine: {machine()} (shared with another training job: wall times are upper bounds). "
             "Each cell: 10 successful scripted-expert demos (`metaworld.policies`, demo seeds from 0, "
             "k = 1, camera `corner2` 128x128, or the `near` view where the view column says so: corner2 "
             "moved near the table as the paper's code does, 256x256), one training run, closed-loop episodes "
             "of 200 steps on "
             "evaluation seeds from 1,000,000 (never a demo seed); success is MetaWorld's `info['success']`; "
             "95% Wilson intervals.", "",
             f"Paper (Table 1, 10 demos, mean over 11 tasks, 3000 epochs, 255M-parameter DP3 network): "
             f"DP3 {PAPER_MEANS['dp3']}%, the method {PAPER_MEANS['sgd']}%.", "",
             "Not the paper's setting: a 3.6M-parameter network instead of 255M, minutes of CPU training instead "
             "of 3000 epochs, 256 points per cloud, training seed 0 unless the seeds column lists more. "
             "Labels are MetaWorld's segmentation render "
             "(task bodies and the goal marker; robot and scene are background). sgd and dp3 keep sgdapp's "
             "default +-1 m crop: about the gripper for sgd (its category sampling gives the objects their share "
             "anyway), in the world frame for dp3, where the table top (25% of corner2's points), the retaining "
             "walls (12%), table sides (9%) and part of the floor (8%) stay in its farthest-point sample beside "
             "the robot (32%) and the task objects (0.1% in push and pick-place, at most 9%). dp3-crop is dp3 "
             "cropped to the workspace, as DP3 does, with a box derived for our frame: `--crop` set to "
             "`sgdapp.sim.metaworld.workspace_crop(task)` (world frame; x -0.65..0.65, y 0.25..0.975, "
             "z 0.001..0.45 m for most tasks: no floor, table top or walls, every hand and finger point, 5-8% of "
             "the arm; the row shows each task's box). At 128x128 the puck covers ~6 pixels and the goal "
             "marker 1-4; dp3's 2-pixel stride (`SGPConfig.pixel_stride`) thins every pixel under uniform "
             "sampling, so dp3-crop's push cloud holds ~22 distinct points (0-1 on the puck, 0-1 on the goal; "
             "~94 at full resolution), repeated up to 256.", "",
             "`expert` is MetaWorld's scripted policy on the same evaluation scenes, through the same rollout "
             "(no training): the demonstrator whose successful runs are the demos, so the ceiling of what they "
             "show. `sgd` is the default recipe (points x10 into the encoder, the gain falling off beyond 0.1 m "
             "from the gripper); the studies `sgd-metres` and `sgd-ps10` are the recipes before it (metres; x10 "
             "with one gain). `sgd-fixed-bg` (a study, not a baseline) is `sgd-metres` with the bodies that never "
             "move between scenes (`TaskSpec.fixed`) trained as background (`--background-labels`).", ""]
    for exp, rows in table.items():
        params = rows[0].get("params_M")
        extras = sorted({" ".join(r["budget"].get("train_args", [])) for r in rows})
        flags = "; ".join(f"`{e}`" for e in extras if e) or "none"
        lines += [f"## {exp}", "", f"Small network{f' ({params:.2f}M parameters)' if params else ''}; "
                  f"`sgdapp train` flags besides steps and batch: {flags}. Training steps and batch are per row.", "",
                  "| task | preset | setting | view | success % | successes | 95% CI | seeds | steps x batch "
                  "| train min | steps/s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            ci = "; ".join(f"{100 * lo:.0f}-{100 * hi:.0f}" for lo, hi in r["ci95_per_seed"])
            succ = ", ".join(f"{k}/{r['episodes_per_seed']}" for k in r["successes"])
            train_min = sum(r["train_wall_s"]) / len(r["train_wall_s"]) / 60
            rates = [s for s in r["steps_per_s"] if s]
            sps = f"{sum(rates) / len(rates):.2f}" if rates else "?"
            uses = "".join(f", {v}" for v in r["budget"].get("eval_set", []))
            training = (f"{r['budget']['steps']} x {r['budget']['batch']}{uses} | {train_min:.1f} | {sps}"
                        if r["preset"] != EXPERT else "scripted, no training | - | -")
            lines.append(f"| {r['task']} | {preset_label(r, VARIANTS)} | {r['setting']} | {r.get('view', 'corner2')} | "
                         f"{100 * r['mean_success']:.1f} | {succ} | {ci} | {r['seeds']} | {training} |")
        lines.append("")
        if exp == "main":
            lines += mean_lines(rows)
        if exp == "region":
            lines += [f"Paper ({task}, original region -> 6x): " + "; ".join(
                f"{'the method' if p == 'sgd' else 'DP3'} {v['1x']}% -> {v['6x']}%" for p, v in by.items()) + "."
                for task, by in PAPER_REGION.items()] + [""]
    return "\n".join(lines)


def budget_text(b: dict) -> str:
    """Steps x batch and train flags, then how the checkpoints were scored where `--eval-set` said."""
    return " ".join([f"{b['steps']} x {b['batch']}", *b.get("train_args", []),
                     *(f"--set {v}" for v in b.get("eval_set", []))])


def mean_lines(rows: list[dict]) -> list[str]:
    """The main table's means, per training budget: each preset over the tasks it ran, beside sgd
    on the same tasks (the paired comparison), and the paper's figure where it has one."""
    by_budget: dict[str, list[dict]] = {}
    for r in rows:
        view = r.get("view", "corner2")
        by_budget.setdefault(budget_text(r["budget"]) + ("" if view == "corner2" else f", view {view}"), []).append(r)
    lines: list[str] = []
    for budget, rs in by_budget.items():
        if len(by_budget) > 1:
            lines.append(f"Budget {budget}:")
        rate = {(r["preset"], r["task"]): r["mean_success"] for r in rs}
        sgd = {t: v for (p, t), v in rate.items() if p == "sgd"}
        for preset in (EXPERT, *BASELINES, *STUDIES):
            mine = {t: v for (p, t), v in rate.items() if p == preset}
            if not mine:
                continue
            name = ("expert (MetaWorld's scripted policy, the demonstrator, on the same scenes)"
                    if preset == EXPERT else preset)
            text = f"- {name}: mean {100 * sum(mine.values()) / len(mine):.1f}% over {len(mine)} of 11 tasks"
            both = [t for t in mine if t in sgd]
            if preset != "sgd" and both:
                text += (f"; on those {len(both)} sgd has {100 * sum(sgd[t] for t in both) / len(both):.1f}% "
                         f"against {100 * sum(mine[t] for t in both) / len(both):.1f}%")
            if preset == "sgd":
                text += f" (paper: {PAPER_MEANS['sgd']}% over all 11)"
            elif preset in ("dp3-crop", "dp3-crop-px1"):
                text += f" (the paper's DP3, which crops: {PAPER_MEANS['dp3']}% over all 11)"
            lines.append(text + ".")
        lines.append("")
    return lines


def report() -> None:
    results = load_cells()
    if not results:
        print("no cells yet")
        return
    table = aggregate(results)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "metaworld.json").write_text(json.dumps(
        {"machine": machine(), "paper_means_11_tasks": PAPER_MEANS, "paper_region": PAPER_REGION,
         "tables": table}, indent=2))
    (RESULTS / "metaworld.md").write_text(markdown(table))
    print(markdown(table))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--experiments", default="main")
    ap.add_argument("--tasks", default="push,pick-place,coffee-pull")
    ap.add_argument("--seeds", default="0")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--train-args", default="--lr 5e-4 --points 256 --threads 1",
                    help="extra sgdapp train flags (default %(default)r)")
    ap.add_argument("--region-scales", default="2,4,6")
    ap.add_argument("--presets", default=",".join((*BASELINES, *STUDIES)),
                    help="run only these presets' (or variants') cells (default %(default)s)")
    ap.add_argument("--view", choices=("corner2", "near"), default="near",
                    help="camera set-up for demos and rollouts (`sgdapp metaworld record --view`; default %(default)s)")
    ap.add_argument("--eval-set", default="",
                    help="how the checkpoints are used when scored: sgdapp metaworld eval --set values")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    if not args.report_only:
        cells = plan(args.experiments.split(","), args.tasks.split(","), [int(s) for s in args.seeds.split(",")],
                     [float(k) for k in args.region_scales.split(",")], args.view)
        cells = [c for c in cells if c.preset in args.presets.split(",")]
        budget = Budget(steps=args.steps, batch=args.batch, train_args=tuple(args.train_args.split()),
                        eval_set=tuple(args.eval_set.split()))
        todo = [c for c in cells if not c.path(budget, CELLS).exists()]
        print(f"{len(cells)} cells, {len(cells) - len(todo)} already done, {len(todo)} to run "
              f"(budget {budget.tag})", flush=True)
        for c in todo:  # one at a time (see the module docstring)
            try:
                r = run_cell(c, budget, args.episodes)
                print(f"[done] {c.key}: {r['successes']}/{r['episodes']}", flush=True)
            except Exception as exc:  # one failed cell does not stop the others
                print(f"[fail] {c.key}: {exc}", flush=True)
            report()
    report()


if __name__ == "__main__":
    main()
