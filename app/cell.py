"""The robot cell: where the arm goes home and the box its TCP may be commanded into.

A real cell is not the stand-in's table, so both come from a small JSON file (`--cell FILE`):

    {"home_q": [2.84, -1.69, 1.94, -1.83, -1.57, -0.30],
     "workspace": {"min": [0.22, -0.42, 0.012], "max": [0.75, 0.42, 0.45]}}

`home_q` is in radians (base to wrist 3), the box in metres in the robot base frame. Every value
is checked before anything moves: six finite joint angles inside the UR5e's limits, a box with
min < max inside the arm's reach, and a home whose TCP lies inside the box (otherwise the first
reset would be clamped against the box). Unknown keys are refused, so a typo cannot silently
leave a default in place. Without a file the stand-in's values are used.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sgdapp.drivers.interfaces import SgdappError
from sgdapp.drivers.motion import WorkspaceBox

UR5E_REACH = 0.85
"""The UR5e's published reach (m). A box's corners may lie a little beyond it (a box is a clamp, and
an unreachable target stops the arm with an IK error), but not by more than `REACH_MARGIN`: that
catches boxes given in millimetres or centred on the wrong frame."""
REACH_MARGIN = 0.15


class CellError(SgdappError, ValueError):
    """A cell file that cannot be used, with the reason."""


@dataclass(frozen=True)
class CellConfig:
    home_q: tuple[float, ...]
    box: WorkspaceBox
    source: str = "the stand-in's table"

    def home_tcp(self) -> np.ndarray:
        """The home pose's TCP (4x4, base frame), from the same kinematics the stand-in uses."""
        from sgdapp.drivers.kinematics import UR5eKinematics

        return UR5eKinematics().fk(np.asarray(self.home_q, dtype=float))


def default_cell() -> CellConfig:
    """The stand-in's home (TCP at 0.45, 0, 0.25) and table workspace."""
    from sgdapp.sim.robot import HOME_Q
    from sgdapp.sim.workspace import TABLE_WORKSPACE

    return CellConfig(tuple(float(v) for v in HOME_Q), TABLE_WORKSPACE)


def _numbers(value: object, n: int, what: str) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != n:
        raise CellError(f"{what} must be a list of {n} numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise CellError(f"{what} must hold finite numbers, got {v!r}")
        out.append(float(v))
    return tuple(out)


def parse_cell(data: object, source: str = "cell file") -> CellConfig:
    """Validate a decoded cell file (see the module docstring) into a CellConfig."""
    from sgdapp.drivers.ur5e.model import JOINT_LOWER, JOINT_UPPER

    if not isinstance(data, dict):
        raise CellError(f"{source}: expected a JSON object with home_q and workspace")
    unknown = set(data) - {"home_q", "workspace", "note"}
    if unknown:
        raise CellError(f"{source}: unknown key(s) {', '.join(sorted(unknown))} (known: home_q, workspace, note)")
    missing = {"home_q", "workspace"} - set(data)
    if missing:
        raise CellError(f"{source}: missing {', '.join(sorted(missing))}")
    home = _numbers(data["home_q"], 6, f"{source}: home_q")
    for i, (q, lo, hi) in enumerate(zip(home, JOINT_LOWER, JOINT_UPPER, strict=True)):
        if not lo <= q <= hi:
            raise CellError(f"{source}: home_q[{i}] = {q:.4f} rad is outside the joint limits [{lo:.4f}, {hi:.4f}]")
    ws = data["workspace"]
    if not isinstance(ws, dict) or set(ws) != {"min", "max"}:
        raise CellError(f"{source}: workspace must be {{\"min\": [x, y, z], \"max\": [x, y, z]}}")
    lo = _numbers(ws["min"], 3, f"{source}: workspace.min")
    hi = _numbers(ws["max"], 3, f"{source}: workspace.max")
    if not all(a < b for a, b in zip(lo, hi, strict=True)):
        raise CellError(f"{source}: workspace.min {list(lo)} must be below workspace.max {list(hi)} on every axis")
    far = max(math.hypot(x, y) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]))
    limit = UR5E_REACH + REACH_MARGIN
    if far > limit or lo[2] < -limit or hi[2] > limit + 0.1625:  # 0.1625: the shoulder height
        raise CellError(f"{source}: the workspace box reaches far beyond the UR5e's {UR5E_REACH} m "
                        "(coordinates are metres in the robot base frame)")
    cell = CellConfig(home, WorkspaceBox(lo=lo, hi=hi), source=source)
    p = cell.home_tcp()[:3, 3]
    if not all(a <= v <= b for a, v, b in zip(lo, p, hi, strict=True)):
        raise CellError(f"{source}: the home pose puts the TCP at {np.round(p, 3).tolist()}, outside the workspace box")
    return cell


def load_cell(path: str | Path | None) -> CellConfig:
    """The cell of `--cell FILE`, or the stand-in's when no file is given."""
    if path is None:
        return default_cell()
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise CellError(f"cannot read the cell file {path}: {exc.strerror or exc}") from exc
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CellError(f"{path}: not a JSON cell file ({exc})") from exc
    return parse_cell(data, str(path))
