"""argparse value types shared by the subcommands."""

from __future__ import annotations

import argparse
from pathlib import Path

MAX_REGION_SCALE = 16.0
"""The paper's study goes to 6; 16 already spreads the starts over most of the reachable table."""
MAX_CAMERA_SHIFT = 0.5  # m per axis: a bumped or re-mounted camera, not one in another room
MAX_CAMERA_TURN = 90.0  # degrees per axis: beyond it the camera no longer looks at the table


def camera_offset(text: str) -> tuple[float, ...]:
    """'tx,ty,tz,rx,ry,rz' in metres and degrees, within a bump's reach."""
    from sgdapp.sim.camera import parse_offset

    try:
        values = parse_offset(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    if max(abs(v) for v in values[:3]) > MAX_CAMERA_SHIFT or max(abs(v) for v in values[3:]) > MAX_CAMERA_TURN:
        raise argparse.ArgumentTypeError(
            f"camera offset {text!r} is out of range: at most {MAX_CAMERA_SHIFT} m and {MAX_CAMERA_TURN:.0f} "
            "degrees per axis")
    return values


def region_scale(text: str) -> float:
    """A region scale k in (0, MAX_REGION_SCALE] (the start region's area times k)."""
    import math

    try:
        k = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"region scale must be a number, got {text!r}") from None
    if not (math.isfinite(k) and 0 < k <= MAX_REGION_SCALE):
        raise argparse.ArgumentTypeError(f"region scale must be in (0, {MAX_REGION_SCALE:g}], got {text}")
    return k


def crop_box(text: str) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """'x0,y0,z0,x1,y1,z1' (metres): a workspace box as (min corner, max corner)."""
    import math

    parts = [p for p in text.replace(" ", "").split(",") if p != ""]
    if len(parts) != 6:
        raise argparse.ArgumentTypeError(
            f"crop needs 6 numbers x0,y0,z0,x1,y1,z1 (metres: the box's min then max corner), got {text!r}"
        )
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"crop {text!r} is not 6 numbers x0,y0,z0,x1,y1,z1") from None
    if not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"crop {text!r} is not finite")
    lo, hi = tuple(values[:3]), tuple(values[3:])
    bad = [axis for axis, a, b in zip("xyz", lo, hi, strict=True) if not a < b]
    if bad:
        raise argparse.ArgumentTypeError(
            f"crop {text!r}: the min corner must be below the max corner on every axis (not on {', '.join(bad)}); "
            "give x0,y0,z0 then x1,y1,z1"
        )
    return lo, hi


def label_list(text: str) -> tuple[int, ...]:
    """'2' or '2,3': object labels (positive integers), sorted, without repeats."""
    try:
        labels = {int(p) for p in text.replace(" ", "").split(",") if p != ""}
    except ValueError:
        raise argparse.ArgumentTypeError(f"labels must be integers such as 2 or 2,3, got {text!r}") from None
    if not labels or min(labels) < 1:
        raise argparse.ArgumentTypeError(f"labels must be object labels (1 and up), got {text!r}")
    return tuple(sorted(labels))


def checkpoint_folder(path: Path) -> Path:
    """The --ckpt folder, or a CliError saying what is wrong with the path (missing, a file)."""
    from sgdapp.app.errors import CliError

    if path.is_file():
        raise CliError(f"--ckpt {path} is a file; give the checkpoint folder that `sgdapp train --out` wrote")
    if not path.is_dir():
        raise CliError(f"checkpoint folder {path} does not exist")
    return path


def add_policy_view_flags(p: argparse.ArgumentParser, when: str = "") -> None:
    """`--log-policy-view` and `--log-policy-cloud`, the same on every command that logs rollouts;
    `when` prefixes the first help (e.g. "with --record: ")."""
    p.add_argument("--log-policy-view", action=argparse.BooleanOptionalAction, default=True,
                   help=f"{when}keep what the policy saw and chose in the log: its SGP cloud and predicted "
                        "chunk at each call, the TCP target of each step (default on; see docs/evaluation.md "
                        "for the cost)")
    p.add_argument("--log-policy-cloud", action=argparse.BooleanOptionalAction, default=True,
                   help="with the policy view: also its SGP clouds, the bulk of its cost (about 30%% of a rollout "
                        "log at 320x240 and 1024 points; the chunks and targets alone about 2%%)")


def add_inference_overrides(p: argparse.ArgumentParser) -> None:
    """`--set FIELD=VALUE` for the fields a checkpoint may change after training (checked on load)."""
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
                   help="change how the trained network is used: n_action_steps=N (actions executed per "
                        "chunk before the policy is asked again), action_ensemble=off|gripper|all (with "
                        "n_action_steps=1), diffusion.inference_steps=N (DDIM steps) or sgp.remember_occluded=true "
                        "(keep an object the arm hides where it was last seen; sgp.hidden_below, "
                        "sgp.carry_radius tune it)")
