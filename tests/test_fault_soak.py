"""benchmarks/fault_soak.py (issue 16, section 2): every fault kind once (then one clean episode),
against mock-ur in its own process, the deploy session in a child process; what the soak measured
is asserted here, fault by fault, not only its exit status."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest
from sgdapp.recorder.dataset import Dataset

pytestmark = pytest.mark.timeout(600)

ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "tests" / "data" / "ckpt_before_live_taps"  # tiny: it acts (and moves the arm), fast
EXPECTED = {  # what ended the faulted episode, as the session said it
    "drop_rtde": "RTDEConnectionError",
    "protective_stop": "ProtectiveStopError",
    "program_stop": "ControlProgramError: the control program is not running",
    "gripper_fault": "GripperFaultError: gripper fault 0x0e (overcurrent)",
    "camera_stall": "CameraStallError: the camera delivered no frame within 2.0 s",
    "nan_policy": "non-finite action (NaN or inf); refused before it reached the robot",
    "sigkill": "",
}


def _soak() -> ModuleType:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        spec = importlib.util.spec_from_file_location("fault_soak", ROOT / "benchmarks" / "fault_soak.py")
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules["fault_soak"] = mod  # its dataclasses look their module up while they are made
        spec.loader.exec_module(mod)
        return mod
    finally:
        sys.path.remove(str(ROOT / "benchmarks"))


def test_the_schedule_comes_from_the_seed_and_can_cover_every_kind() -> None:
    fs = _soak()
    a = fs.schedule(3, 100, 0.33, 20)
    assert a == fs.schedule(3, 100, 0.33, 20) and a != fs.schedule(4, 100, 0.33, 20)
    faulted = [p for p in a if p is not None]
    assert 20 <= len(faulted) <= 46 and {p.kind for p in faulted} <= set(fs.KINDS)
    assert all(3 <= p.at_step <= 17 for p in faulted)
    cover = fs.schedule(0, 8, 0.0, 8, every_kind=True)
    assert sorted(p.kind for p in cover[:7] if p is not None) == sorted(fs.KINDS) and cover[7] is None


def test_the_summary_fails_on_a_violated_assertion() -> None:
    fs = _soak()
    rec = fs.FaultRecord(0, "program_stop", 5, injected=True, stop_s=0.2, bound_s=0.07, at_rest=False,
                         earlier_intact=True, faulted_logged=True, index_valid=True, recovered=True)
    result = {"config": {"kinds": fs.KINDS}, "faults": [{**vars(rec), "ok": rec.ok}],
              "clean": {"episodes": 0, "errors": [], "steps": 0}, "wall_s": 1.0, "load": [1.0], "cpus": 2,
              "dataset": {"episodes": 1, "complete": 1, "problems": []}}
    lines, ok = fs.summarise(result)
    assert not ok and any(line.startswith("FAILED episode 0 program_stop") for line in lines)
    rec.at_rest = True
    result["faults"] = [{**vars(rec), "ok": rec.ok}]
    assert fs.summarise(result)[1]


def test_every_fault_kind_once_loses_nothing(tmp_path) -> None:
    out = tmp_path / "soak"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    proc = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "fault_soak.py"), "--ckpt", str(CKPT),
                           "--out", str(out), "--episodes", "8", "--fault-rate", "0", "--every-kind",
                           "--max-steps", "8", "--unlock-delay", "0.2", "--seed", "0"],
                          capture_output=True, text=True, env=env, timeout=540)
    report = proc.stdout + proc.stderr[-3000:]
    assert proc.returncode == 0, report
    assert "Traceback" not in proc.stdout, report
    result = json.loads((out / "fault_soak.json").read_text())
    faults = result["faults"]
    assert sorted(f["kind"] for f in faults) == sorted(EXPECTED), report
    moving = 0
    for i, f in enumerate(faults):
        assert f["ok"] and f["injected"] and not f["problems"], f
        # At rest within the stated bound, and it stayed at rest until the recovery began.
        assert f["at_rest"] and 0.0 <= f["stop_s"] <= f["bound_s"], f
        assert f["trace"] and f["trace"][-1][1] < 1e-3, f
        moving += f["speed"] > 0.01
        # Nothing earlier was lost, the faulted episode itself was logged, the index stayed valid.
        assert f["earlier"] == i and f["earlier_intact"] and f["faulted_logged"] and f["index_valid"], f
        assert EXPECTED[f["kind"]] in f["episode_error"], f
        assert "Traceback" not in f["episode_error"] and "\n" not in f["episode_error"]
        assert f["recovered"] and f["reason"], f
        assert f["next_ok"] is True, f  # the next episode ran (after the kill: in a new session)
    # The rest checks are not vacuous: faults land while the step's motion is under way (on a loaded
    # machine the 10 Hz loop is slow and the arm often already at its target, hence only 3 of 7).
    assert moving >= 3, [(f["kind"], f["speed"]) for f in faults]
    camera = next(f for f in faults if f["kind"] == "camera_stall")
    assert "still stalled" in camera["clear_refusal"]  # recovery while stalled said why not
    ds = Dataset.open(out / "log")
    assert ds.validate() == []
    assert len(ds.entries) == 8 and result["clean"] == {"episodes": 1, "errors": [], "steps": 8}
    cut = [e for e in ds.entries if not e.complete]
    assert len(cut) == 1 and cut[0].note.startswith("repaired")  # the SIGKILLed episode, repaired
    assert all(e.note for e in ds.entries[:7]) and not ds.entries[7].note  # each fault said which
