"""benchmarks/eval_table.py: the published rows come from the reports, field by field."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from sgdapp.app.seeds import eval_seeds

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "eval_table.py"


def report(**kw):
    base = {"task": "pick-place", "region_scale": 6.0, "camera_offset": [0.0] * 6, "calibrated": True,
            "seeds": eval_seeds(11, 30), "successes": 24, "episodes": 30, "success_rate": 0.8,
            "ci95_low": 0.627, "ci95_high": 0.905, "failures": {"never_closed": 4, "dropped": 2}}
    return base | kw


def test_rows_are_read_from_the_reports(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(report()))
    b.write_text(json.dumps(report(camera_offset=[0, 0, 0, 0, 0, 15], calibrated=False, failures={},
                                   region_scale=1.0, seeds=eval_seeds(0, 5))))
    out = subprocess.run([sys.executable, str(SCRIPT), f"new={a}", f"old={b}", "--out", str(tmp_path / "t.md")],
                         capture_output=True, text=True, check=True).stdout
    lines = out.splitlines()
    assert lines[2] == "| new | pick-place | 6 | - | 11 | 24/30 = 80% | 63-90 | - | never_closed 4, dropped 2 |"
    assert lines[3].startswith("| old | pick-place | 1 | 0,0,0,0,0,15 (uncalibrated) | 0 |")
    assert lines[3].endswith("| - | - |")
    assert (tmp_path / "t.md").read_text() == out


def test_a_missing_report_is_a_usage_error(tmp_path):
    r = subprocess.run([sys.executable, str(SCRIPT), f"x={tmp_path / 'none.json'}"], capture_output=True, text=True)
    assert r.returncode == 2 and "cannot read" in r.stderr


def test_reports_of_one_label_are_pooled_with_each_training_seed_shown(tmp_path):
    paths = []
    for i, (wins, fails) in enumerate([(24, {"dropped": 6}), (30, {}), (27, {"dropped": 1, "never_closed": 2})]):
        paths.append(tmp_path / f"s{i}.json")
        paths[-1].write_text(json.dumps(report(successes=wins, success_rate=wins / 30, failures=fails)))
    out = subprocess.run([sys.executable, str(SCRIPT), *(f"sgd={p}" for p in paths)],
                         capture_output=True, text=True, check=True).stdout
    assert out.splitlines()[2] == ("| sgd | pick-place | 6 | - | 11 | 81/90 = 90% | 82-95 | 24/30, 30/30, 27/30 | "
                                   "dropped 7, never_closed 2 |")


def test_one_label_on_other_scenes_stays_a_row_of_its_own(tmp_path):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(report()))
    b.write_text(json.dumps(report(region_scale=1.0, successes=30, success_rate=1.0)))
    out = subprocess.run([sys.executable, str(SCRIPT), f"x={a}", f"x={b}"], capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert len(out) == 4
    assert out[2].startswith("| x | pick-place | 6 | - | 11 | 24/30 = 80% |")
    assert out[3].startswith("| x | pick-place | 1 | - | 11 | 30/30 = 100% |")
