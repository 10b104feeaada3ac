"""`sgdapp dataset`: inspect, validate, repair, edit and export a dataset folder."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sgdapp.app.errors import CliError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help="inspect, validate and repair dataset folders",
                       description="Work with a dataset folder (DATASET/dataset.json + DATASET/episodes/).")
    ds_sub = p.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    info = ds_sub.add_parser("info", help="print the index with totals")
    info.add_argument("dataset", type=Path)
    info.add_argument("--json", action="store_true", help="machine-readable output")
    info.set_defaults(func=run_info)
    ls = ds_sub.add_parser("list", help="one line per episode")
    ls.add_argument("dataset", type=Path)
    ls.set_defaults(func=run_list)
    val = ds_sub.add_parser("validate", help="check every episode's sha256 and readability")
    val.add_argument("dataset", type=Path)
    val.add_argument("--json", action="store_true")
    val.set_defaults(func=run_validate)
    rep = ds_sub.add_parser("repair", help="rewrite crash-cut and damaged episodes from every intact chunk")
    rep.add_argument("dataset", type=Path)
    rep.set_defaults(func=run_repair)
    dis = ds_sub.add_parser("discard-last", help="remove the last episode (its file goes to DATASET/trash/)")
    dis.add_argument("dataset", type=Path)
    dis.set_defaults(func=run_discard_last)
    exp = ds_sub.add_parser("export", help="write the dataset in another format (LeRobotDataset v3)",
                            description="Write the complete, successful episodes as a LeRobotDataset (v3 layout) "
                                        "through LeRobot's own API, in its own environment (set up with "
                                        "`bash scripts/setup_lerobot.sh`). See docs/lerobot.md.")
    exp.add_argument("dataset", type=Path)
    exp.add_argument("--format", required=True, choices=["lerobot"], help="the output format")
    exp.add_argument("--out", required=True, type=Path, help="a new (or empty) folder for the LeRobotDataset")
    exp.add_argument("--repo-id", default=None, help="the dataset's LeRobot repo id (default: local/<dataset folder>)")
    exp.add_argument("--task", default=None,
                     help="a language instruction to store as every episode's task (default: its task name)")
    exp.set_defaults(func=run_export)
    imp = ds_sub.add_parser("import", help="make a dataset folder from another format (LeRobotDataset v3)",
                            description="Read a LeRobotDataset (v3 layout) with depth and calibration, as "
                                        "`sgdapp dataset export` writes it, into a new dataset folder that "
                                        "`sgdapp train` reads. Runs in the LeRobot environment. See docs/lerobot.md.")
    imp.add_argument("source", type=Path, help="the LeRobotDataset folder (holding meta/info.json)")
    imp.add_argument("--format", required=True, choices=["lerobot"], help="the input format")
    imp.add_argument("--out", required=True, type=Path, help="a new (or empty) folder for the sgdapp dataset")
    imp.add_argument("--repo-id", default=None, help="the LeRobot repo id to open it as (default: local/<folder>)")
    imp.add_argument("--color-format", default="jpeg", choices=["jpeg", "png"],
                     help="how the episode files store colour (default jpeg, as recorded demos)")
    imp.set_defaults(func=run_import)


def _open(path: Path, strict: bool = False):
    from sgdapp.recorder.dataset import Dataset, DatasetError

    try:
        return Dataset.open(path, strict=strict)
    except DatasetError as exc:
        raise CliError(str(exc)) from exc


def run_info(args: argparse.Namespace) -> int:
    ds = _open(args.dataset)
    info = ds.info()
    if args.json:
        print(json.dumps(info, indent=1))
        return 0
    t = info["totals"]
    print(f"{info['root']}: {t['episodes']} episode(s), {t['successful']} successful, {t['complete']} complete, "
          f"{t['frames']} frames, {t['duration']:.1f} s, {t['bytes'] / 1e6:.1f} MB")
    _print_rows(ds)
    if info["unindexed"]:
        print(f"not in the index (run `sgdapp dataset repair`): {', '.join(info['unindexed'])}")
    return 0


def _print_rows(ds) -> None:
    for e in sorted(ds.entries, key=lambda e: e.id):
        flag = "ok " if e.success else ("FAIL" if e.success is False else "?   ")
        print(f"{e.id:6d}  {e.task:12s}  {e.frames:5d} fr  {e.duration:7.1f} s  {flag}  "
              f"{'complete' if e.complete else 'INCOMPLETE'}  {e.file}")


def run_list(args: argparse.Namespace) -> int:
    _print_rows(_open(args.dataset))
    return 0


def run_validate(args: argparse.Namespace) -> int:
    ds = _open(args.dataset)
    problems = ds.validate()
    if args.json:
        print(json.dumps([p.__dict__ for p in problems], indent=1))
    else:
        for p in problems:
            print(f"{p.file}: {p.message}", file=sys.stderr)
        print(f"{len(ds.entries)} episode(s) checked, {len(problems)} problem(s)")
    return 1 if problems else 0


def run_repair(args: argparse.Namespace) -> int:
    from sgdapp.recorder.dataset import DatasetError

    ds = _open(args.dataset)
    try:
        with ds.lock():
            results = ds.repair()
    except DatasetError as exc:
        raise CliError(str(exc)) from exc
    for r in results:
        print(r.describe())
    if not results:
        print("nothing to repair")
    return 0


def run_export(args: argparse.Namespace) -> int:
    from sgdapp.app.dataset_lerobot import export_lerobot

    return export_lerobot(_open(args.dataset), args.out, args.repo_id, args.task)


def run_import(args: argparse.Namespace) -> int:
    from sgdapp.app.dataset_lerobot import import_lerobot

    return import_lerobot(args.source, args.out, args.repo_id, args.color_format)


def run_discard_last(args: argparse.Namespace) -> int:
    from sgdapp.recorder.dataset import DatasetError

    ds = _open(args.dataset)
    try:
        with ds.lock():
            e = ds.discard_last()
    except DatasetError as exc:
        raise CliError(str(exc)) from exc
    print(f"discarded episode {e.id} ({e.file}); the file is in {ds.root / 'trash'}")
    return 0
