"""Timing statistics of the servo loop, kept where the loop runs and cheap enough for every cycle.

Fixed-bin histograms instead of lists of samples: a 10-minute soak at 500 Hz is 300,000 cycles,
and a percentile from 10 us bins is as exact as the clock's jitter makes it anyway. Everything
converts to plain dicts of numbers, which is what crosses the pipe to the app and into a
benchmark's JSON.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


class Histogram:
    """Durations (s) in `bin_s` bins up to `top_s`; longer ones land in the last bin, and the true
    maximum is kept apart."""

    def __init__(self, bin_s: float = 1e-5, top_s: float = 0.5) -> None:
        self.bin_s = bin_s
        self.counts = np.zeros(round(top_s / bin_s) + 1, dtype=np.int64)
        self.n = 0
        self.max = 0.0
        self.total = 0.0

    def add(self, value: float) -> None:
        i = int(value / self.bin_s)
        last = len(self.counts) - 1
        self.counts[0 if i < 0 else (i if i < last else last)] += 1
        self.n += 1
        self.total += value
        if value > self.max:
            self.max = value

    def percentile(self, p: float) -> float:
        """The bin centre where the cumulative count first reaches p percent (nan when empty)."""
        if self.n == 0:
            return float("nan")
        cum = np.cumsum(self.counts)
        i = int(np.searchsorted(cum, max(1.0, p / 100.0 * self.n)))
        return min((i + 0.5) * self.bin_s, self.max)

    def count_above(self, value: float) -> int:
        return int(self.counts[int(value / self.bin_s) + 1:].sum())

    def merge(self, other: Histogram) -> None:
        if other.bin_s != self.bin_s or len(other.counts) != len(self.counts):
            raise ValueError("histograms with different bins")
        self.counts += other.counts
        self.n += other.n
        self.total += other.total
        self.max = max(self.max, other.max)

    def to_dict(self) -> dict[str, Any]:
        nz = np.nonzero(self.counts)[0]
        return {"bin_s": self.bin_s, "size": len(self.counts), "n": self.n, "max": self.max, "total": self.total,
                "bins": {str(int(i)): int(self.counts[i]) for i in nz}}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Histogram:
        h = Histogram(float(d["bin_s"]), float(d["bin_s"]) * (int(d["size"]) - 1))
        for k, v in d["bins"].items():
            h.counts[int(k)] = int(v)
        h.n, h.max, h.total = int(d["n"]), float(d["max"]), float(d["total"])
        return h

    def summary(self, scale: float = 1e3) -> dict[str, float]:
        """p50, p99, max (and n), in ms by default."""
        return {"n": self.n, "p50": self.percentile(50) * scale, "p99": self.percentile(99) * scale,
                "max": self.max * scale}


@dataclass
class LoopStats:
    """What the servo loop measures about itself while it streams (Cartesian or joint moves).

    period: time between two servo writes; period_error: its distance from the nominal period,
    which is the sum of two parts: arrival_error (two state packages' arrival, as this loop saw
    them, against the nominal period: the controller's timing and this loop's wake-up) and
    react_jitter (the change in react from one cycle to the next: this loop's own work);
    react: state package received -> the next target written; missed: controller cycles the loop
    never saw a package of (timestamp gaps); target_latency: the app's target sent -> the first
    servo write towards it; echo_latency: servo write -> the controller's state package echoing
    its sequence number (an upper bound on write -> servo).
    """

    nominal: float
    period: Histogram = field(default_factory=Histogram)
    period_error: Histogram = field(default_factory=Histogram)
    react: Histogram = field(default_factory=Histogram)
    target_latency: Histogram = field(default_factory=Histogram)
    echo_latency: Histogram = field(default_factory=Histogram)
    arrival_error: Histogram = field(default_factory=Histogram)
    react_jitter: Histogram = field(default_factory=Histogram)
    cycles: int = 0  # packets seen while streaming
    missed: int = 0
    faults: dict[str, int] = field(default_factory=dict)
    watchdog_trips: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {"nominal": self.nominal, "period": self.period.to_dict(), "period_error": self.period_error.to_dict(),
                "react": self.react.to_dict(), "target_latency": self.target_latency.to_dict(),
                "echo_latency": self.echo_latency.to_dict(), "arrival_error": self.arrival_error.to_dict(),
                "react_jitter": self.react_jitter.to_dict(), "cycles": self.cycles, "missed": self.missed,
                "faults": dict(self.faults), "watchdog_trips": self.watchdog_trips}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> LoopStats:
        return LoopStats(nominal=float(d["nominal"]), period=Histogram.from_dict(d["period"]),
                         period_error=Histogram.from_dict(d["period_error"]), react=Histogram.from_dict(d["react"]),
                         target_latency=Histogram.from_dict(d["target_latency"]),
                         echo_latency=Histogram.from_dict(d["echo_latency"]),
                         arrival_error=Histogram.from_dict(d["arrival_error"]) if "arrival_error" in d else Histogram(),
                         react_jitter=Histogram.from_dict(d["react_jitter"]) if "react_jitter" in d else Histogram(),
                         cycles=int(d["cycles"]),
                         missed=int(d["missed"]), faults={str(k): int(v) for k, v in d["faults"].items()},
                         watchdog_trips=int(d["watchdog_trips"]))

    def merge(self, other: LoopStats) -> None:
        for name in ("period", "period_error", "react", "target_latency", "echo_latency", "arrival_error",
                     "react_jitter"):
            getattr(self, name).merge(getattr(other, name))
        self.cycles += other.cycles
        self.missed += other.missed
        self.watchdog_trips += other.watchdog_trips
        for k, v in other.faults.items():
            self.faults[k] = self.faults.get(k, 0) + v
