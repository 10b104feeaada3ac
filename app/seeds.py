"""Seed ranges: demos and evaluations never share a scene.

Demos are recorded with seeds below `EVAL_SEED_BASE`; evaluation episode i of evaluation seed
s uses `EVAL_SEED_BASE + s * EVAL_SEED_STRIDE + i`, so no evaluation scene was ever a
demonstration, and different evaluation seeds give disjoint scene sets.
"""

from __future__ import annotations

EVAL_SEED_BASE = 1_000_000
EVAL_SEED_STRIDE = 10_000
DEV_EVAL_SEED = 99
"""The evaluation seed for looking at failures and trying changes (`sgdapp eval --seed 99`);
reported figures use evaluation seed 0 (or the benchmark's), which nothing is tuned on."""


def eval_seeds(seed: int, episodes: int) -> list[int]:
    if seed < 0:
        raise ValueError("evaluation seed must be >= 0")
    if not 0 < episodes <= EVAL_SEED_STRIDE:
        raise ValueError(f"episodes must be in 1..{EVAL_SEED_STRIDE}")
    start = EVAL_SEED_BASE + seed * EVAL_SEED_STRIDE
    return list(range(start, start + episodes))


def is_demo_seed(seed: int) -> bool:
    return 0 <= seed < EVAL_SEED_BASE


def check_disjoint(demo_seeds: list[int], evaluation: list[int]) -> None:
    overlap = sorted(set(demo_seeds) & set(evaluation))
    if overlap:
        raise ValueError(f"evaluation seeds overlap the demo seeds: {overlap[:5]}")
