"""benchmarks/paper_tables.py: the `dp3-crop` variant's plan, train flags, cells and report rows."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def pt():
    spec = importlib.util.spec_from_file_location("paper_tables", ROOT / "benchmarks" / "paper_tables.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["paper_tables"] = module
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop("paper_tables", None)


BUDGET_ARGS = ("--lr", "5e-4", "--points", "256")


@pytest.fixture(autouse=True)
def keep_torch_threads():
    """run_cell sets torch to one thread, process-wide: give the other tests theirs back."""
    import torch

    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def test_main_region_and_camera_plan_dp3_crop_beside_dp3(pt):
    cells = pt.plan(["main", "region", "camera"], ["pick-place", "shelf-place"], [0], [1.0, 4.0])
    keys = {c.key for c in cells}
    for preset in ("sgd", "dp3", "dp3-crop"):
        assert f"main/pick-place_{preset}_s0_k=1" in keys and f"main/shelf-place_{preset}_s0_k=1" in keys
        assert f"region/pick-place_{preset}_s0_k=4" in keys
        assert f"camera/pick-place_{preset}_s0_camera-tx+8cm" in keys
    assert "region/shelf-place_sgd_s0_k=4" in keys  # every task is scored outside the demonstrated region
    # the recipe before the default changed, scored beside it on the same demos and scenes
    assert {"main/pick-place_sgd-metres_s0_k=1", "region/pick-place_sgd-metres_s0_k=4"} <= keys
    assert not any("sgd-metres" in k for k in keys if k.startswith("camera/"))
    assert pt.train_preset_and_flags("sgd-metres", "push") == (
        "sgd", ("--set=model.point_scale=1", "--set=model.point_radius=0"))
    only = [c for c in cells if c.preset in ["dp3-crop"] and c.experiment != "camera"]  # --presets dp3-crop
    assert sorted(c.key for c in only) == [
        "main/pick-place_dp3-crop_s0_k=1",
        "main/shelf-place_dp3-crop_s0_k=1",
        "region/pick-place_dp3-crop_s0_k=1",
        "region/pick-place_dp3-crop_s0_k=4",
        "region/shelf-place_dp3-crop_s0_k=1",
        "region/shelf-place_dp3-crop_s0_k=4",
    ]
    budget = pt.Budget(3000, 64, train_args=BUDGET_ARGS)
    crop = pt.Cell("main", "push", "dp3-crop", 0, "k=1").path(budget, Path("/r"))
    plain = pt.Cell("main", "push", "dp3", 0, "k=1").path(budget, Path("/r"))
    assert crop != plain and crop.parent == plain.parent and "dp3-crop" in crop.name


def test_dp3_crop_trains_preset_dp3_with_the_workspace_crop(pt, tmp_path, monkeypatch):
    from sgdapp.app.arg_types import crop_box
    from sgdapp.sim.workspace import TABLE_WORKSPACE

    assert pt.train_preset_and_flags("dp3", "push") == ("dp3", ())
    assert pt.train_preset_and_flags("sgd", "push") == ("sgd", ())
    preset, flags = pt.train_preset_and_flags("dp3-crop", "push")
    assert preset == "dp3" and flags == ("--crop=0.22,-0.42,0.001,0.75,0.42,0.45",)
    lo, hi = crop_box(flags[0].split("=", 1)[1])  # what `sgdapp train` will parse
    assert lo[:2] == TABLE_WORKSPACE.lo[:2] and hi == TABLE_WORKSPACE.hi
    assert 0.0 < lo[2] < 0.002  # above the table top, below the goal discs' tops
    assert pt.train_preset_and_flags("dp3-crop", "sweep-into")[1][0].startswith("--crop=0.22,-0.42,-0.065,")

    runs = []
    real = pt.Cell("region", "push", "dp3-crop", 0, "k=4").path(pt.Budget(3000, 64, train_args=BUDGET_ARGS))
    real_before = real.read_text() if real.exists() else None
    monkeypatch.setattr(pt, "WORK", tmp_path)
    monkeypatch.setattr(pt, "CELLS", tmp_path / "cells")
    monkeypatch.setattr(pt, "ensure_demos", lambda task, budget: tmp_path / "data" / task)

    monkeypatch.setattr(pt, "_run", fake_sgdapp(runs))
    budget = pt.Budget(3000, 64, train_args=BUDGET_ARGS)
    result = pt.run_cell(pt.Cell("region", "push", "dp3-crop", 0, "k=4", region_scale=4.0), budget, 2)
    train, evaluation = runs
    assert train[train.index("--preset") + 1] == "dp3"
    assert train[-5:] == [*BUDGET_ARGS, "--crop=0.22,-0.42,0.001,0.75,0.42,0.45"]
    ckpt = Path(train[train.index("--out") + 1])
    assert ckpt.name == "push_dp3-crop_s0_3000x64_lr_5e-4_points_256"
    assert evaluation[evaluation.index("--ckpt") + 1] == str(ckpt)
    assert result["variant"] == {"preset": "dp3", "train_flags": ["--crop=0.22,-0.42,0.001,0.75,0.42,0.45"]}
    assert result["failures"] == {"closed_on_nothing": 1}  # the cell says why episodes failed
    cell_file = tmp_path / "cells" / budget.tag / "region" / "push_dp3-crop_s0_k=4.json"
    assert json.loads(cell_file.read_text()) == json.loads(json.dumps(result))
    assert (real.read_text() if real.exists() else None) == real_before  # the repository's cells untouched
    # plain dp3 trains without a crop, into its own checkpoint
    runs.clear()
    pt.run_cell(pt.Cell("region", "push", "dp3", 0, "k=4", region_scale=4.0), budget, 2)
    assert not any(a.startswith("--crop") for a in runs[0])
    assert Path(runs[0][runs[0].index("--out") + 1]).name == "push_dp3_s0_3000x64_lr_5e-4_points_256"


def cell(pt, preset, rate, **extra):
    return {
        "cell": {"experiment": "main", "task": "push", "preset": preset, "seed": 0, "setting": "k=1"},
        "budget": {"steps": 3000, "batch": 64, "demos": 10, "train_args": list(BUDGET_ARGS)},
        "train_wall_s": 600.0,
        "episodes": 50,
        "success_rate": rate,
        "ci95_low": 0.0,
        "ci95_high": 1.0,
        **extra,
    }


def test_the_report_labels_dp3_crop_and_keeps_the_other_rows(pt):
    plain = [cell(pt, "dp3", 0.28), cell(pt, "sgd", 1.0)]
    flags = ["--crop=0.22,-0.42,0.001,0.75,0.42,0.45"]
    crop = cell(pt, "dp3-crop", 0.5, variant={"preset": "dp3", "train_flags": flags})
    before = pt.markdown(pt.aggregate(plain)).splitlines()
    after = pt.markdown(pt.aggregate([*plain, crop])).splitlines()
    assert [line for line in after if "dp3-crop" not in line] == before
    (row,) = [line for line in after if "dp3-crop" in line]
    assert row.startswith("| push | dp3-crop: DP3 with a workspace crop (preset dp3, --crop=0.22,-0.42,0.001,")
    assert "| 50.0 |" in row
    presets = [line.split(" | ")[1].split(":")[0] for line in after if line.startswith("| push")]
    assert presets == ["dp3", "dp3-crop", "sgd"]  # beside dp3
    table = pt.aggregate([*plain, crop])
    assert [r.get("variant") for r in next(iter(table.values()))] == [None, crop["variant"], None]


@pytest.mark.parametrize("task", ["pick-place", "push", "sweep-into", "shelf-place"])
def test_every_object_lies_in_the_tasks_crop_and_the_table_does_not(pt, task):
    from sgdapp.policy.pointcloud import backproject
    from sgdapp.sim.env import SimConfig, SimEnv

    flag = pt.train_preset_and_flags("dp3-crop", task)[1][0]
    box = np.array([float(v) for v in flag.split("=", 1)[1].split(",")])
    for k in (1.0, 6.0):
        env = SimEnv(task, SimConfig(region_scale=k, width=160, height=120))
        try:
            for seed in (1_000_000, 1_000_001):
                o = env.reset(seed)
                pts, lab = backproject(o.depth, o.K, o.T_base_camera, o.labels.astype(np.int32))
                inside = np.all((pts >= box[:3]) & (pts <= box[3:]), axis=1)
                for label in (1, 2):  # the object and its target (disc, hole or shelf)
                    seen = lab == label
                    assert seen.sum() > 20, (task, k, label)
                    assert inside[seen].mean() > 0.95, (task, k, label, inside[seen].mean())
                table = inside & (lab == 0)
                if task != "sweep-into":  # its box reaches down into the hole, so the table stays there
                    assert table.sum() == 0, (task, k, int(table.sum()))
        finally:
            env.close()


def fake_sgdapp(calls: list, rate_of=lambda cmd: 0.5):
    """Stands in for `_run`, keeping every command in `calls`: `train` makes the checkpoint
    folder; `eval` writes a report whose success rate is `rate_of(cmd)`."""

    def run(cmd, log):
        calls.append(cmd)
        out = Path(cmd[cmd.index("--out") + 1])
        if "train" in cmd:
            out.mkdir(parents=True, exist_ok=True)
            return
        out.parent.mkdir(parents=True, exist_ok=True)
        rate = rate_of(cmd)
        keys = ("task", "episodes", "successes", "success_rate", "ci95_low", "ci95_high", "seeds", "wall_s")
        values = ("pick-place", 2, int(2 * rate), rate, 0.0, 1.0, [1, 2], 1.0)
        report = dict(zip(keys, values, strict=True))
        report["failures"] = {"closed_on_nothing": 2 - int(2 * rate)} if rate < 1 else {}
        out.write_text(json.dumps(report))

    return run


def test_masks_cell_evaluates_the_sgd_checkpoint_with_click_masks_in_its_own_run(pt, tmp_path, monkeypatch):
    """The masks experiment reuses main's sgd checkpoint but never its oracle-mask evaluation."""
    (masks_cell,) = pt.plan(["masks"], ["pick-place"], [0])
    assert (masks_cell.preset, masks_cell.setting, masks_cell.masks) == ("sgd", "masks:click", "click")
    assert all(c.masks == "oracle" for c in pt.plan(["main", "region", "camera"], ["pick-place"], [0]))
    monkeypatch.setattr(pt, "WORK", tmp_path)
    monkeypatch.setattr(pt, "CELLS", tmp_path / "cells")
    monkeypatch.setattr(pt, "ensure_demos", lambda task, budget: tmp_path / "data" / task)
    calls = []
    monkeypatch.setattr(pt, "_run", fake_sgdapp(calls, lambda cmd: float(cmd[cmd.index("--masks") + 1] == "click")))
    budget = pt.Budget(3000, 64, train_args=BUDGET_ARGS)
    oracle = pt.run_cell(pt.Cell("main", "pick-place", "sgd", 0, "k=1"), budget, 2)
    click = pt.run_cell(masks_cell, budget, 2)
    evals = [c for c in calls if "eval" in c]
    assert [c[c.index("--masks") + 1] for c in evals] == ["oracle", "click"]
    assert evals[0][evals[0].index("--ckpt") + 1] == evals[1][evals[1].index("--ckpt") + 1]  # one checkpoint
    assert (oracle["success_rate"], click["success_rate"]) == (0.0, 1.0)  # two evaluations, not one shared
    assert (tmp_path / "cells" / budget.tag / "masks" / "pick-place_sgd_s0_masks-click.json").exists()


def test_ablations_run_inside_and_outside_the_demonstrated_region(pt):
    cells = pt.plan(["ablations"], ["pick-place"], [0])
    assert sorted((c.preset, c.setting, c.region_scale) for c in cells) == [
        (p, f"k={k}", float(k)) for p in sorted(("no-cat", "base-frame", "no-aug")) for k in (1, 4)
    ]
    # the k = 1 cells keep the names of the cells already on disk
    assert {c.key for c in cells if c.region_scale == 1} == {
        f"ablations/pick-place_{p}_s0_k=1" for p in ("no-cat", "base-frame", "no-aug")
    }


def test_region_plot_draws_success_against_k_per_task(pt, tmp_path, monkeypatch):
    """The region experiment is plotted as lines over k (one panel per task), the others as bars."""
    pytest.importorskip("matplotlib")
    import matplotlib.pyplot as plt

    monkeypatch.setattr(pt, "RESULTS", tmp_path)
    rows = []
    for task in ("pick-place", "push"):
        for preset, rates in (("sgd", (0.9, 0.8, 0.6)), ("dp3-crop", (0.7, 0.2, 0.1))):
            for k, rate in zip((1, 4, 6), rates, strict=True):
                c = cell(pt, preset, rate)
                c["cell"].update(experiment="region", task=task, setting=f"k={k}")
                rows.append(c)
    for k in (1, 4):  # a preset in the first panel only
        c = cell(pt, "dp3", 0.1)
        c["cell"].update(experiment="region", task="pick-place", setting=f"k={k}")
        rows.append(c)
    figures = []
    monkeypatch.setattr(plt.Figure, "savefig", lambda fig, path, **kw: figures.append((fig, Path(path))))
    table = pt.aggregate([*rows, cell(pt, "sgd", 1.0)])
    pt.plots(table)
    by_name = {path.name: fig for fig, path in figures}
    region = by_name["paper_region_3000x64_lr_5e-4_points_256.png"]
    panels = [ax for ax in region.axes if ax.get_title()]
    assert [ax.get_title() for ax in panels] == ["pick-place", "push"]
    sgd_line = next(line for line in panels[1].get_lines() if line.get_label() == "sgd")
    assert list(sgd_line.get_xdata()) == [1.0, 4.0, 6.0] and list(sgd_line.get_ydata()) == [90.0, 80.0, 60.0]
    assert sorted(t.get_text() for t in region.legends[0].get_texts()) == ["dp3", "dp3-crop", "sgd"]
    assert len(by_name["paper_main_3000x64_lr_5e-4_points_256.png"].axes[0].patches) == 1  # bars


def test_uncalibrated_cells_reuse_the_checkpoint_but_run_their_own_evaluation(pt, tmp_path, monkeypatch):
    """Same offsets as the camera experiment, `--uncalibrated` passed, never the calibrated run's result."""
    cells = pt.plan(["camera", "uncalibrated"], ["pick-place"], [0])
    uncal = [c for c in cells if c.experiment == "uncalibrated"]
    cal = [c for c in cells if c.experiment == "camera"]
    assert len(uncal) == len(cal) == len(pt.CAMERA_OFFSETS) * len(pt.BASELINES)
    assert all(not c.calibrated for c in uncal) and all(c.calibrated for c in cal)
    assert {(c.preset, c.camera_offset) for c in uncal} == {(c.preset, c.camera_offset) for c in cal}
    monkeypatch.setattr(pt, "WORK", tmp_path)
    monkeypatch.setattr(pt, "CELLS", tmp_path / "cells")
    monkeypatch.setattr(pt, "ensure_demos", lambda task, budget: tmp_path / "data" / task)
    calls = []
    monkeypatch.setattr(pt, "_run", fake_sgdapp(calls, lambda cmd: float("--uncalibrated" not in cmd)))
    budget = pt.Budget(3000, 64, train_args=BUDGET_ARGS)
    pick = [c for c in cal + uncal if c.preset == "sgd" and c.setting.endswith("rz+15deg")]
    results = [pt.run_cell(c, budget, 2)["success_rate"] for c in pick]
    evals = [c for c in calls if "eval" in c]
    assert results == [1.0, 0.0]
    assert ["--uncalibrated" in c for c in evals] == [False, True]
    assert evals[0][evals[0].index("--ckpt") + 1] == evals[1][evals[1].index("--ckpt") + 1]
