"""A markdown table from `sgdapp eval --out` reports, so published figures are generated, not typed.

    python benchmarks/eval_table.py LABEL=REPORT.json [LABEL=REPORT.json ...] [--out FILE.md]

One row per label: the label you give it, the task, the region scale, the camera offset, the
evaluation seed, successes / episodes with the Wilson 95% interval, and the failure classes.
The evaluation seed is read back from the report's scene seeds (app.seeds). Reports given the
same label and scored on the same scenes (one per training seed) are pooled into one row, with
each training seed's own figure beside the pooled one, so a mean never hides a bad seed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sgdapp.app.evaluation import wilson_interval
from sgdapp.app.seeds import EVAL_SEED_BASE, EVAL_SEED_STRIDE

HEADER = ("| run | task | k | camera offset | eval seed | success | 95% CI | per training seed | failures |\n"
          "|---|---|---|---|---|---|---|---|---|")
SCENE_KEYS = ("task", "region_scale", "camera_offset", "calibrated")


def eval_seed(report: dict) -> int:
    return (int(report["seeds"][0]) - EVAL_SEED_BASE) // EVAL_SEED_STRIDE


def row(label: str, reports: list[dict]) -> str:
    """One table row for the reports of one label (pooled when there are several)."""
    first = reports[0]
    offset = first.get("camera_offset") or [0.0] * 6
    cam = "-" if not any(offset) else ",".join(f"{v:g}" for v in offset)
    if not first.get("calibrated", True):
        cam += " (uncalibrated)"
    wins, n = sum(int(r["successes"]) for r in reports), sum(int(r["episodes"]) for r in reports)
    lo, hi = (first["ci95_low"], first["ci95_high"]) if len(reports) == 1 else wilson_interval(wins, n)
    per_seed = "-" if len(reports) == 1 else ", ".join(f"{r['successes']}/{r['episodes']}" for r in reports)
    failures: dict[str, int] = {}
    for r in reports:
        for name, count in (r.get("failures") or {}).items():
            failures[name] = failures.get(name, 0) + int(count)
    fail_text = ", ".join(f"{k} {v}" for k, v in failures.items()) or "-"
    return (f"| {label} | {first['task']} | {first['region_scale']:g} | {cam} | {eval_seed(first)} | "
            f"{wins}/{n} = {100 * wins / n:.0f}% | {100 * lo:.0f}-{100 * hi:.0f} | {per_seed} | {fail_text} |")


def group(pairs: list[tuple[str, dict]]) -> list[tuple[str, list[dict]]]:
    """Reports by label and scenes, in first-seen order: one label's reports on the same scenes
    (task, region, camera, evaluation seed, episode count) are pooled; on other scenes they
    stay rows of their own."""
    groups: dict[tuple, tuple[str, list[dict]]] = {}
    for label, rep in pairs:
        scenes = (*(json.dumps(rep.get(k)) for k in SCENE_KEYS), eval_seed(rep), rep["episodes"])
        groups.setdefault((label, *scenes), (label, []))[1].append(rep)
    return list(groups.values())


def table(pairs: list[tuple[str, dict]]) -> str:
    return "\n".join([HEADER, *(row(label, reps) for label, reps in group(pairs))]) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("reports", nargs="+", metavar="LABEL=REPORT.json")
    p.add_argument("--out", type=Path, default=None, help="also write the table to this file")
    args = p.parse_args(argv)
    pairs = []
    for item in args.reports:
        label, sep, path = item.partition("=")
        if not sep:
            p.error(f"expected LABEL=REPORT.json, got {item!r}")
        try:
            pairs.append((label, json.loads(Path(path).read_text())))
        except (OSError, ValueError) as exc:
            p.error(f"cannot read {path}: {exc}")
    text = table(pairs)
    sys.stdout.write(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
