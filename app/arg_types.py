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
