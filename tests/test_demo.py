"""`sgdapp demo` wires record -> train -> eval -> replay (a tiny budget; the real one is the README's job)."""

import json
import os
import subprocess
import sys


def test_demo_runs_every_stage_and_writes_its_outputs(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "sgdapp.app.cli", "demo", "--task", "push", "--out", str(out),
                        "--demos", "2", "--steps", "4", "--episodes", "1", "--points", "64"],
                       capture_output=True, text=True, env=dict(os.environ), timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 1 and 0.0 <= summary["success_rate"] <= 1.0
    assert (out / "eval.rrd").stat().st_size > 0
    assert len(list((out / "demos" / "episodes").glob("*.mcap"))) >= 2
    assert len(list((out / "eval" / "episodes").glob("*.mcap"))) == 1
    assert "Rerun recording" in r.stdout
    # a second run reuses the demos and the checkpoint
    r2 = subprocess.run([sys.executable, "-m", "sgdapp.app.cli", "demo", "--task", "push", "--out", str(out),
                         "--demos", "2", "--steps", "4", "--episodes", "1", "--points", "64"],
                        capture_output=True, text=True, env=dict(os.environ), timeout=600)
    assert r2.returncode == 0, r2.stderr[-2000:]
    assert "== record" not in r2.stdout and "== train" not in r2.stdout
