"""A markdown table from `sgdapp eval --out` reports, so published figures are generated, not typed.

    python benchmarks/eval_table.py LABEL=REPORT.json [LABEL=REPORT.json ...] [--out FILE.md]

One row per report: the label you give it, the task, the region scale, the camera offset, the
evaluation seed, successes / episodes with the Wilson 95% interval, and the failure classes.
The evaluation seed is read back from the report's scene seeds (app.seeds).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from sgdapp.app.seeds import EVAL_SEED_BASE, EVAL_SEED_STRIDE

HEADER = ("| run | task | k | camera offset | eval seed | success | 95% CI | failures |\n"
          "|---|---|---|---|---|---|---|---|")


def eval_seed(report: dict) -> int:
    return (int(report["seeds"][0]) - EVAL_SEED_BASE) // EVAL_SEED_STRIDE


def row(label: str, report: dict) -> str:
    offset = report.get("camera_offset") or [0.0] * 6
    cam = "-" if not any(offset) else ",".join(f"{v:g}" for v in offset)
    if not report.get("calibrated", True):
        cam += " (uncalibrated)"
    failures = ", ".join(f"{k} {v}" for k, v in (report.get("failures") or {}).items()) or "-"
    return (f"| {label} | {report['task']} | {report['region_scale']:g} | {cam} | {eval_seed(report)} | "
            f"{report['successes']}/{report['episodes']} = {100 * report['success_rate']:.0f}% | "
            f"{100 * report['ci95_low']:.0f}-{100 * report['ci95_high']:.0f} | {failures} |")


def table(pairs: list[tuple[str, dict]]) -> str:
    return "\n".join([HEADER, *(row(label, rep) for label, rep in pairs)]) + "\n"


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
