"""The paper's four experiments on the UR5e stand-in (and one of our own: click masks), as resumable cells.

    .venv/bin/python benchmarks/paper_tables.py [--experiments main,ablations,region,camera,uncalibrated,masks]
        [--tasks pick-place,push,sweep-into,shelf-place] [--seeds 0,1,2] [--episodes 50]
        [--steps 3000] [--batch 64] [--demos 10] [--workers 2] [--ray ADDRESS] [--results DIR] [--report-only]

1. main: success with 10 demos, presets `sgd` and `dp3`, and `dp3-crop`, every task (k = 1,
   nominal camera).
2. ablations: `no-cat`, `base-frame`, `no-aug` (k = 1 and k = 4).
3. region: object start region scale k = 1, 2, 4, 6 for every task (shelf-place since 2026-12-25),
   `sgd` against `dp3` and `dp3-crop` (demos always come from k = 1, the "demonstrated region").
4. camera: six offsets of the camera, `sgd` against `dp3` and `dp3-crop`. Both back-project with
   the moved camera's true extrinsics; `uncalibrated` runs the same offsets with the policy
   given the nominal camera pose, as after a bump nobody re-calibrated (`sgdapp eval
   --uncalibrated`).
5. masks: `sgd` with labels from the click segmenter and tracker (`sgdapp eval --masks click`,
   the first frame clicked once per object, then tracked) instead of the renderer's (k = 1).

`dp3-crop` is not a policy preset but a benchmark variant: preset `dp3` trained with
`--crop` set to the task's workspace in the base frame (`VARIANTS`), as DP3 crops its cloud;
plain `dp3` keeps the presets' +-1 m box, so most of its farthest-point sample lands on the table.

Every cell (task, preset, training seed, setting) is an independent job through the real
command line (`sgdapp record`, `sgdapp train`, `sgdapp eval`); its JSON lands in
`benchmarks/results/cells/BUDGET/` as soon as it is done and is skipped when the script runs
again, so the tables fill over several runs and survive interruptions; each training budget
keeps its own cells and table sections. Demos, checkpoints and evaluation runs are cached
under `benchmarks/results/work/` (not committed); an evaluation shared by two experiments
(main's and region's k = 1) runs once. Cells run in a local process pool, or
on a Ray cluster with `--ray ADDRESS` (the `ray` extra; docs/benchmarks.md): each cell is then
one Ray task that runs the same function on whichever node Ray picks, and the driver writes
the cell's JSON it gets back, so the cells land here even without a shared filesystem.
`--results DIR` puts cells, caches and tables under DIR instead of `benchmarks/results/`.
`--report-only` rebuilds `benchmarks/results/paper_tables.{json,md}` and the PNG plots from the
cells already present.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path

from sgdapp.policy import presets

ROOT = Path(__file__).resolve().parent
RESULTS = ROOT / "results"
CELLS = RESULTS / "cells"
WORK = RESULTS / "work"
DEFAULT_DEMOS = 10


def use_results(root: Path) -> None:
    """Put cells, caches and tables under `root` (a test's folder, or a shared disk on a cluster)."""
    global RESULTS, CELLS, WORK
    RESULTS = Path(root)
    CELLS, WORK = RESULTS / "cells", RESULTS / "work"


def sgdapp_cmd() -> list[str]:
    """`sgdapp` through the Python that runs the cell: on a Ray node that is the node's own
    interpreter, not the path the driver had."""
    return [sys.executable, "-m", "sgdapp.app.cli"]

# The paper's viewpoint changes: translations of 8 cm, rotations of 12-15 degrees about the
# camera's look-at point (see sim/camera.py).
CAMERA_OFFSETS = {
    "tx+8cm": (0.08, 0, 0, 0, 0, 0),
    "ty+8cm": (0, 0.08, 0, 0, 0, 0),
    "tz+8cm": (0, 0, 0.08, 0, 0, 0),
    "rx+12deg": (0, 0, 0, 12, 0, 0),
    "ry+12deg": (0, 0, 0, 0, 12, 0),
    "rz+15deg": (0, 0, 0, 0, 0, 15),
}
ALL_TASKS = ("pick-place", "push", "sweep-into", "shelf-place")
REGION_TASKS = ALL_TASKS  # the skill bar asks for every task at k = 6

# DP3's workspace crop on the stand-in, base frame, metres (x0, y0, z0, x1, y1, z1): the xy of
# sim/workspace.py's TABLE_WORKSPACE, z up to its 0.45. z starts at 1 mm: the table top renders
# at z = 0 (+-2e-7) and the goal discs' tops at z = 0.002, so the table goes and the discs stay;
# cubes, the puck and the 8 cm shelf lie inside the box at every region scale up to k = 6.
WORKSPACE_CROP = (0.22, -0.42, 0.001, 0.75, 0.42, 0.45)
# sweep-into's target is the hole's tray, below the table top (floor at z = -0.06): its box
# reaches down to it, so there the table inside the xy box stays in the cloud.
TASK_CROPS = {"sweep-into": (0.22, -0.42, -0.065, 0.75, 0.42, 0.45)}


@dataclass(frozen=True)
class Variant:
    """A benchmark-level name for a policy preset plus `sgdapp train` flags (presets stay configs)."""

    preset: str
    label: str
    crop_by_task: bool = False  # adds --crop with the task's box: crop_of(task), by default the stand-in's
    crop_of: Callable[[str], Sequence[float]] | None = None
    """Task -> workspace box for another benchmark's scene (MetaWorld's `workspace_crop`); None:
    this module's TASK_CROPS.get(task, WORKSPACE_CROP)."""
    flags: tuple[str, ...] = ()
    """Further `sgdapp train` flags, the same for every task (e.g. `--pixel-stride=1`)."""
    flags_of: Callable[[str], Sequence[str]] | None = None
    """Task -> further flags that depend on the task (e.g. which labels are background)."""

    def train_flags(self, task: str) -> tuple[str, ...]:
        by_task = tuple(self.flags_of(task)) if self.flags_of is not None else ()
        if not self.crop_by_task:
            return (*self.flags, *by_task)
        box = self.crop_of(task) if self.crop_of is not None else TASK_CROPS.get(task, WORKSPACE_CROP)
        return (f"--crop={','.join(f'{v:g}' for v in box)}", *self.flags, *by_task)


METRES = tuple(f"--set=model.{field}={value:g}" for field, value in presets.METRES.items())
"""`sgd`'s recipe before rule 4 (2026-12-25): the points enter the encoder in metres, no fall-off
(the same fields the base-frame presets keep)."""

VARIANTS = {
    "dp3-crop": Variant("dp3", "DP3 with a workspace crop", crop_by_task=True),
    "sgd-metres": Variant("sgd", "SGD, points in metres into the encoder", flags=METRES),
}
"""Names that cells, checkpoints and tables use like presets, each mapped to a preset and flags."""
ABLATIONS = ("no-cat", "base-frame", "no-aug")
ABLATION_SCALES = (1, 4)
"""The paper's single ablations, at k = 1 and k = 4 (inside and outside the demonstrated region)."""
BASELINES = ("sgd", "dp3", "dp3-crop")
"""What main and region compare."""
STUDIES = ("sgd-metres",)
"""Variants of our own method, scored in main and region beside `sgd`: `sgd-metres` is the recipe
before the default changed, trained from the same demos, so the change is measured on one set of
demos and scenes (`--presets sgd,sgd-metres`)."""


def train_preset_and_flags(
    name: str, task: str, variants: Mapping[str, Variant] | None = None
) -> tuple[str, tuple[str, ...]]:
    """The `--preset` and extra `sgdapp train` flags behind a cell's preset (or variant) name;
    `variants` is another benchmark's table (default: this module's VARIANTS)."""
    variant = (VARIANTS if variants is None else variants).get(name)
    return (variant.preset, variant.train_flags(task)) if variant else (name, ())


@dataclass(frozen=True)
class Budget:
    steps: int
    batch: int
    demos: int = DEFAULT_DEMOS
    train_args: tuple[str, ...] = ()  # extra `sgdapp train` flags, e.g. ("--lr", "5e-4")
    eval_set: tuple[str, ...] = ()
    """`sgdapp eval --set` values (n_action_steps=1, ...): how the checkpoints are used. Not in the
    tag, since training never reads them (tests/test_train.py): a checkpoint trained before a
    deploy-time default changed is scored at the new one with them. Cells scored another way
    are archived, not mixed: each cell keeps the use it was scored at (`policy_use`)."""

    @property
    def tag(self) -> str:
        """Names the budget in paths: cells of different budgets never mix or shadow each other."""
        extra = "_".join(a.strip("-").replace(".", "p") for a in self.train_args)
        demos = "" if self.demos == DEFAULT_DEMOS else f"_d{self.demos}"
        return f"{self.steps}x{self.batch}{demos}{'_' + extra if extra else ''}"


@dataclass(frozen=True)
class Cell:
    experiment: str
    task: str
    preset: str
    seed: int
    setting: str  # "k=1", "k=4", "camera:tx+8cm", ...
    region_scale: float = 1.0
    camera_offset: tuple[float, ...] = (0.0,) * 6
    masks: str = "oracle"  # labels from the renderer, or "click": the click segmenter + tracker
    calibrated: bool = True  # False: the policy is given the camera's nominal pose after the offset
    view: str = ""  # MetaWorld's camera set-up (`sgdapp metaworld --view`); "" is the default view

    @property
    def key(self) -> str:
        view = f"_{self.view}" if self.view else ""
        return f"{self.experiment}/{self.task}_{self.preset}_s{self.seed}_{self.setting.replace(':', '-')}{view}"

    def path(self, budget: Budget, root: Path | None = None) -> Path:
        return (CELLS if root is None else root) / budget.tag / f"{self.key}.json"


def write_json_atomic(path: Path, obj: dict) -> None:
    """A cell's JSON appears whole or not at all (an interrupted run leaves no half cell)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2))
    tmp.replace(path)


def plan(
    experiments: list[str], tasks: list[str], seeds: list[int], region_scales: Sequence[float] = (1.0, 2.0, 4.0, 6.0)
) -> list[Cell]:
    cells: list[Cell] = []
    for exp in experiments:
        for task in tasks:
            for seed in seeds:
                if exp == "main":
                    cells += [Cell(exp, task, p, seed, "k=1") for p in (*BASELINES, *STUDIES)]
                elif exp == "ablations":  # k = 4 too: outside the demonstrated region is where the parts matter
                    cells += [
                        Cell(exp, task, p, seed, f"k={k:g}", region_scale=float(k))
                        for p in ABLATIONS
                        for k in ABLATION_SCALES
                    ]
                elif exp == "region" and task in REGION_TASKS:
                    cells += [
                        Cell(exp, task, p, seed, f"k={k:g}", region_scale=float(k))
                        for p in (*BASELINES, *STUDIES)
                        for k in region_scales
                    ]
                elif exp == "camera":
                    cells += [
                        Cell(exp, task, p, seed, f"camera:{name}", camera_offset=off)
                        for p in BASELINES
                        for name, off in CAMERA_OFFSETS.items()
                    ]
                elif exp == "uncalibrated":
                    cells += [
                        Cell(exp, task, p, seed, f"uncalibrated:{name}", camera_offset=off, calibrated=False)
                        for p in BASELINES
                        for name, off in CAMERA_OFFSETS.items()
                    ]
                elif exp == "masks":
                    cells += [Cell(exp, task, "sgd", seed, "masks:click", masks="click")]
    return cells


def _run(cmd: list[str], log: Path) -> None:
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n")
        f.flush()
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=dict(os.environ, MUJOCO_GL="egl"))
    if proc.returncode != 0:
        raise RuntimeError(f"command failed ({proc.returncode}): {' '.join(cmd)}; see {log}")


def _locked(path: Path):
    """An exclusive marker so two workers never build the same dataset or checkpoint."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    f = open(path, "w")  # noqa: SIM115 - held for the caller's block
    fcntl.flock(f, fcntl.LOCK_EX)
    return f


def policy_recipe(ckpt: Path | None) -> dict:
    """The checkpoint's whole policy config, kept in the cell: defaults change between versions,
    and a table row has to say which recipe produced it."""
    config = None if ckpt is None else ckpt / "config.json"
    return {"policy": json.loads(config.read_text())} if config is not None and config.exists() else {}


def ensure_demos(task: str, budget: Budget) -> Path:
    name = task if budget.demos == DEFAULT_DEMOS else f"{task}_d{budget.demos}"
    data = WORK / "data" / name
    with _locked(WORK / "locks" / f"data_{name}.lock"):
        if not (data / "dataset.json").exists():
            _run(
                [
                    *sgdapp_cmd(),
                    "record",
                    "--robot",
                    "sim",
                    "--teleop",
                    "expert",
                    "--task",
                    task,
                    "--episodes",
                    str(budget.demos),
                    "--out",
                    str(data),
                    "--seed",
                    "0",
                    "--until-success",
                    "--headless",
                ],
                WORK / "logs" / f"record_{name}.log",
            )
    return data


def ensure_checkpoint(task: str, preset: str, seed: int, budget: Budget) -> tuple[Path, float]:
    """`preset` may be a variant name: the checkpoint folder is named after it, so never shared."""
    ckpt = WORK / "ckpt" / f"{task}_{preset}_s{seed}_{budget.tag}"
    train_preset, flags = train_preset_and_flags(preset, task)
    data = ensure_demos(task, budget)
    with _locked(WORK / "locks" / f"{ckpt.name}.lock"):
        stamp = ckpt / "train_wall_s.txt"
        if not stamp.exists():
            t0 = time.perf_counter()
            _run(
                [
                    *sgdapp_cmd(),
                    "train",
                    str(data),
                    "--out",
                    str(ckpt),
                    "--preset",
                    train_preset,
                    "--steps",
                    str(budget.steps),
                    "--batch",
                    str(budget.batch),
                    "--seed",
                    str(seed),
                    "--device",
                    "auto",
                    *budget.train_args,
                    *flags,
                ],
                WORK / "logs" / f"train_{ckpt.name}.log",
            )
            stamp.write_text(f"{time.perf_counter() - t0:.1f}\n")
        return ckpt, float(stamp.read_text())


def run_cell(cell: Cell, budget: Budget, episodes: int) -> dict:
    """Train (or reuse) the checkpoint, evaluate, write the cell's JSON; returns it."""
    path = cell.path(budget)
    if path.exists():
        return json.loads(path.read_text())
    import torch

    torch.set_num_threads(1)
    ckpt, train_s = ensure_checkpoint(cell.task, cell.preset, cell.seed, budget)
    offset = ",".join(f"{v:g}" for v in cell.camera_offset)
    # Keyed by what is evaluated, not by the cell: main's and region's k = 1 cells share one run.
    name = f"{cell.task}_k{cell.region_scale:g}_cam{offset}_n{episodes}_s{cell.seed}"
    if cell.masks != "oracle":
        name += f"_masks-{cell.masks}"
    if not cell.calibrated:
        name += "_uncalibrated"
    if budget.eval_set:
        name += "_set-" + "_".join(v.replace("=", "-") for v in budget.eval_set)
    out = WORK / "eval" / ckpt.name / f"{name}.json"
    with _locked(WORK / "locks" / f"eval_{ckpt.name}_{name}.lock"):
        if not out.exists():
            _run(
                [
                    *sgdapp_cmd(),
                    "eval",
                    "--ckpt",
                    str(ckpt),
                    "--task",
                    cell.task,
                    "--episodes",
                    str(episodes),
                    "--region-scale",
                    str(cell.region_scale),
                    f"--camera-offset={offset}",
                    "--seed",
                    str(cell.seed),
                    "--masks",
                    cell.masks,
                    *(() if cell.calibrated else ("--uncalibrated",)),
                    *(a for v in budget.eval_set for a in ("--set", v)),
                    "--out",
                    str(out),
                    "--json",
                ],
                WORK / "logs" / f"eval_{ckpt.name}_{name}.log",
            )
    report = json.loads(out.read_text())
    variant = {}
    if cell.preset in VARIANTS:
        preset, flags = train_preset_and_flags(cell.preset, cell.task)
        variant = {"variant": {"preset": preset, "train_flags": list(flags)}}
    result = {
        "cell": asdict(cell),
        "budget": asdict(budget),
        "train_wall_s": train_s,
        "checkpoint": str(ckpt),
        **variant,
        **policy_recipe(ckpt),
        "machine": machine(),
        "host": socket.gethostname(),
        **{
            k: report[k]
            for k in ("task", "episodes", "successes", "success_rate", "ci95_low", "ci95_high", "seeds", "wall_s")
        },
        "failures": report.get("failures", {}),  # why the failed episodes failed (app.failures)
        "policy_use": report.get("policy_use", {}),  # as scored, after any --eval-set
    }
    write_json_atomic(path, result)
    return result


def machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}"


# --- reporting ---------------------------------------------------------------------------------


def load_cells() -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(CELLS.rglob("*.json"))]


def action_steps(cell: dict) -> int:
    """How many actions of a chunk the cell's rollouts executed per policy call: as scored
    (`policy_use`), else the checkpoint's own config (cells from before `policy_use`), else 3,
    the default before there was either."""
    use = cell.get("policy_use") or {}
    return int(use.get("n_action_steps") or (cell.get("policy") or {}).get("n_action_steps") or 3)


def aggregate(results: list[dict]) -> dict:
    """Mean success over training seeds per (budget, experiment, task, preset, setting); the
    table's keys are "experiment, budget tag"."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        c, tag = r["cell"], Budget(**{**r["budget"], "train_args": tuple(r["budget"]["train_args"]),
                                       "eval_set": tuple(r["budget"].get("eval_set", ()))}).tag
        groups.setdefault((c["experiment"], tag, c["task"], c["preset"], c["setting"]), []).append(r)
    table: dict[str, list[dict]] = {}
    for (exp, tag, task, preset, setting), rs in sorted(groups.items()):
        rates = [r["success_rate"] for r in rs]
        table.setdefault(f"{exp}, {tag}", []).append(
            {
                "task": task,
                "preset": preset,
                "setting": setting,
                "seeds": sorted(r["cell"]["seed"] for r in rs),
                "episodes_per_seed": rs[0]["episodes"],
                "mean_success": sum(rates) / len(rates),
                "per_seed": rates,
                "ci95_per_seed": [[r["ci95_low"], r["ci95_high"]] for r in rs],
                "train_wall_s": [r["train_wall_s"] for r in rs],
                "budget": rs[0]["budget"],
                "actions_per_call": sorted({action_steps(r) for r in rs}),
                # a variant's preset and train flags, as its cells recorded them
                **({"variant": rs[0]["variant"]} if "variant" in rs[0] else {}),
            }
        )
    return table


def preset_label(row: dict, variants: Mapping[str, Variant] | None = None) -> str:
    """A plain preset as itself; a variant says what it is, e.g. `dp3-crop` with its crop box
    (`variants`: another benchmark's table, default this module's VARIANTS)."""
    variants = VARIANTS if variants is None else variants
    name = row["preset"]
    if name not in variants and "variant" not in row:
        return name
    label = variants[name].label if name in variants else "variant"
    recorded = row.get("variant") or {}
    preset, flags = recorded.get("preset"), recorded.get("train_flags")
    if preset is None:
        preset, flags = train_preset_and_flags(name, row["task"], variants)
    return f"{name}: {label} (preset {preset}{', ' if flags else ''}{' '.join(flags or ())})"


def markdown(table: dict) -> str:
    lines = [
        "# The paper's experiments on the UR5e stand-in",
        "",
        f"Machine: {machine()}. Success rates are means over the training seeds listed, "
        "each from the stated number of closed-loop evaluation episodes on evaluation seeds that "
        "never overlap the demo seeds (demos: 10 expert episodes, seeds from 0, k = 1).",
        "",
    ]
    for exp, rows in table.items():
        budget = rows[0]["budget"]
        extra = " ".join(budget.get("train_args", []))
        lines += [
            f"## {exp}",
            "",
            f"Budget: {budget['steps']} steps of batch {budget['batch']}"
            f"{' (' + extra + ')' if extra else ''}; preset defaults otherwise (small network, 3.62M). "
            f"Actions executed per policy call (n_action_steps): "
            f"{', '.join(str(n) for n in sorted({n for r in rows for n in r['actions_per_call']}))}.",
            "",
            "| task | preset | setting | success % | per seed | episodes/seed | train min |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            per = ", ".join(f"{100 * v:.0f}" for v in r["per_seed"])
            train_min = sum(r["train_wall_s"]) / len(r["train_wall_s"]) / 60
            lines.append(
                f"| {r['task']} | {preset_label(r)} | {r['setting']} | "
                f"{100 * r['mean_success']:.1f} | {per} (seeds {r['seeds']}) | {r['episodes_per_seed']} | "
                f"{train_min:.1f} |"
            )
        lines.append("")
    return "\n".join(lines)


def plots(table: dict) -> list[Path]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no PNG plots (pip install matplotlib)")
        return []
    written = []
    palette = {"sgd": "tab:blue", "dp3": "tab:orange", "dp3-crop": "tab:red"}
    for exp, rows in table.items():
        if exp.startswith("region,"):
            fig = _region_figure(plt, exp, rows, palette)
        else:
            fig, ax = plt.subplots(figsize=(max(6, 0.5 * len(rows)), 3.5))
            labels = [f"{r['task']}\n{r['preset']}\n{r['setting']}" for r in rows]
            colours = [palette.get(r["preset"], "tab:green") for r in rows]
            ax.bar(range(len(rows)), [100 * r["mean_success"] for r in rows], color=colours)
            ax.set_xticks(range(len(rows)), labels, fontsize=6)
            ax.set_ylabel("success %")
            ax.set_ylim(0, 100)
            ax.set_title(exp)
            fig.tight_layout()
        path = RESULTS / f"paper_{exp.replace(', ', '_')}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    return written


def _region_figure(plt, exp: str, rows: list[dict], palette: dict[str, str]):
    """Success against the start-region scale k, one panel per task, one line per preset; one
    legend for the figure, so a preset missing from the last panel is still named."""
    tasks = sorted({r["task"] for r in rows})
    scales = sorted({float(r["setting"].split("=")[1]) for r in rows})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 3.5), squeeze=False, sharey=True)
    lines = {}
    for ax, task in zip(axes[0], tasks, strict=True):
        for preset in sorted({r["preset"] for r in rows if r["task"] == task}):
            pts = sorted((float(r["setting"].split("=")[1]), 100 * r["mean_success"])
                         for r in rows if r["task"] == task and r["preset"] == preset)
            (lines[preset],) = ax.plot(*zip(*pts, strict=True), marker="o", label=preset,
                                       color=palette.get(preset, "tab:green"))
        ax.set_title(task)
        ax.set_xlabel("start region scale k (area)")
        ax.set_xticks(scales)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success %")
    fig.legend(list(lines.values()), list(lines), loc="upper right", fontsize=8)
    fig.suptitle(exp, fontsize=9)
    fig.tight_layout(rect=(0, 0, 0.92, 1))
    return fig


def report() -> None:
    results = load_cells()
    if not results:
        print("no cells yet")
        return
    table = aggregate(results)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "paper_tables.json").write_text(json.dumps({"machine": machine(), "tables": table}, indent=2))
    (RESULTS / "paper_tables.md").write_text(markdown(table))
    for p in plots(table):
        print(f"wrote {p}")
    print(markdown(table))


# --- execution ---------------------------------------------------------------------------------


def run_local(cells: list[Cell], budget: Budget, episodes: int, workers: int) -> None:
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = {pool.submit(run_cell, c, budget, episodes): c for c in cells}
        for fut in as_completed(futures):
            c = futures[fut]
            try:
                r = fut.result()
                print(f"[done] {c.key}: {100 * r['success_rate']:.0f}% of {r['episodes']}", flush=True)
            except Exception as exc:  # one failed cell does not stop the others
                print(f"[fail] {c.key}: {exc}", flush=True)


def ray_cell(cell: Cell, budget: Budget, episodes: int, results: str) -> dict:
    """One cell as a Ray task: the results folder travels as an argument, so the node's copy of
    this module writes where the driver asked, however Ray shipped the function."""
    use_results(Path(results))
    return run_cell(cell, budget, episodes)


def run_ray(cells: list[Cell], budget: Budget, episodes: int, address: str) -> None:
    """The same cells as `run_local`, one Ray task (one CPU) each; the driver keeps every
    returned cell, so a node's local disk need not be shared."""
    try:
        import ray
        import ray.cloudpickle
    except ImportError:
        raise SystemExit("--ray needs Ray: pip install -e '.[ray]' (here and on every node)") from None

    module = sys.modules[ray_cell.__module__]
    if module.__name__ != "__main__":  # imported, not run: ship its code, as Ray ships a script's
        ray.cloudpickle.register_pickle_by_value(module)
    ray.init(address=address, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(ray_cell)
        pending = {remote.remote(c, budget, episodes, str(RESULTS)): c for c in cells}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            c = pending.pop(done[0])
            try:
                r = ray.get(done[0])
            except Exception as exc:  # one failed cell does not stop the others
                print(f"[fail] {c.key}: {exc}", flush=True)
                continue
            if not c.path(budget).exists():
                write_json_atomic(c.path(budget), r)
            print(f"[done] {c.key}: {100 * r['success_rate']:.0f}% of {r['episodes']} on {r['host']}", flush=True)
    finally:
        ray.shutdown()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--experiments", default="main,ablations,region,camera,uncalibrated,masks")
    ap.add_argument("--tasks", default=",".join(ALL_TASKS))
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--steps", type=int, default=6000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--demos", type=int, default=DEFAULT_DEMOS, help="expert demos per task (default %(default)s)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--train-args", default="", help="extra sgdapp train flags, e.g. '--lr 5e-4 --points 256'")
    ap.add_argument("--eval-set", default="",
                    help="how the checkpoints are used when scored: sgdapp eval --set values, e.g. 'n_action_steps=1'")
    ap.add_argument("--region-scales", default="1,2,4,6")
    ap.add_argument("--presets", default=None, help="only cells of these presets, e.g. 'no-aug,sgd'")
    ap.add_argument("--ray", default=None, metavar="ADDRESS",
                    help="run the cells on this Ray cluster (host:port of its head, or 'auto')")
    ap.add_argument("--results", type=Path, default=None,
                    help="folder for cells, caches and tables (default benchmarks/results)")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    if args.results is not None:
        use_results(args.results.resolve())
    if not args.report_only:
        cells = plan(
            args.experiments.split(","),
            args.tasks.split(","),
            [int(s) for s in args.seeds.split(",")],
            [float(k) for k in args.region_scales.split(",")],
        )
        if args.presets:
            cells = [c for c in cells if c.preset in args.presets.split(",")]
        budget = Budget(steps=args.steps, batch=args.batch, demos=args.demos, train_args=tuple(args.train_args.split()),
                        eval_set=tuple(args.eval_set.split()))
        todo = [c for c in cells if not c.path(budget).exists()]
        print(
            f"{len(cells)} cells, {len(cells) - len(todo)} already done, {len(todo)} to run (budget {budget.tag})",
            flush=True,
        )
        if args.ray:
            run_ray(todo, budget, args.episodes, args.ray)
        else:
            run_local(todo, budget, args.episodes, args.workers)
    report()


if __name__ == "__main__":
    main()
