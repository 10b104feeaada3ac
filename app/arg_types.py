"""argparse value types shared by the subcommands."""

from __future__ import annotations

import argparse


def camera_offset(text: str) -> tuple[float, ...]:
    """'tx,ty,tz,rx,ry,rz' in metres and degrees."""
    from sgdapp.sim.camera import parse_offset

    try:
        return parse_offset(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def region_scale(text: str) -> float:
    """A region scale k > 0 (the start region's area times k)."""
    try:
        k = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"region scale must be a number, got {text!r}") from None
    if not k > 0:
        raise argparse.ArgumentTypeError(f"region scale must be > 0, got {text}")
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
