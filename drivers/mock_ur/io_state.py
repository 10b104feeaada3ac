"""The mock controller's standard, configurable and tool outputs, as set through RTDE inputs.

A controller applies each input package to its outputs at once, bit by bit under the package's
mask: `standard_digital_output` only changes the pins whose bit is set in
`standard_digital_output_mask`, and likewise for the configurable and tool outputs and for the
two analog outputs. Masks and values are registers, so a mask written in one package still
applies to a value written in a later one. The results show up in the output fields clients
read back (`actual_digital_output_bits`, `standard_analog_output0`, ...), which is what lets a
client such as ur_rtde's `RTDEIOInterface` verify its own writes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

# (mask field, value field, bit offset in actual_digital_output_bits, number of pins)
DIGITAL_GROUPS: tuple[tuple[str, str, int, int], ...] = (
    ("standard_digital_output_mask", "standard_digital_output", 0, 8),
    ("configurable_digital_output_mask", "configurable_digital_output", 8, 8),
    ("tool_digital_output_mask", "tool_digital_output", 16, 2),
)
ANALOG_FIELDS = ("standard_analog_output_mask", "standard_analog_output_type",
                 "standard_analog_output_0", "standard_analog_output_1")
VOLTS_FULL_SCALE = 10.0  # 0-10 V in the voltage domain
AMPS_RANGE = (0.004, 0.020)  # 4-20 mA in the current domain


def masked(old: int, value: int, mask: int, width: int) -> int:
    """Bits of `value` under `mask` replace those of `old`; the rest of `old` stays."""
    full = (1 << width) - 1
    mask &= full
    return (old & ~mask & full) | (value & mask)


def analog_level(ratio: float, voltage: bool) -> float:
    """What an analog output reads back for a 0..1 ratio: volts or amperes, by its domain."""
    r = min(max(ratio, 0.0), 1.0) if math.isfinite(ratio) else 0.0
    if voltage:
        return VOLTS_FULL_SCALE * r
    lo, hi = AMPS_RANGE
    return lo + (hi - lo) * r


@dataclass
class OutputIO:
    """Digital and analog output state; `apply` one input package, `fields` to stream it."""

    digital: dict[str, int] = field(default_factory=lambda: {g[1]: 0 for g in DIGITAL_GROUPS})
    # analog_io_types bits: 0-1 analog inputs, 2-3 analog outputs; 1 = voltage, 0 = current.
    analog_types: int = 0b1111
    analog_ratio: list[float] = field(default_factory=lambda: [0.0, 0.0])

    def apply(self, package: Mapping[str, object], registers: Mapping[str, object]) -> None:
        """Apply one input package; `registers` holds every input's latest value (masks too)."""
        for mask_name, value_name, _, width in DIGITAL_GROUPS:
            if mask_name in package or value_name in package:
                self.digital[value_name] = masked(self.digital[value_name], _int(registers, value_name),
                                                  _int(registers, mask_name), width)
        if any(name in package for name in ANALOG_FIELDS):
            self._apply_analog(registers)

    def _apply_analog(self, registers: Mapping[str, object]) -> None:
        mask = _int(registers, "standard_analog_output_mask")
        domain = _int(registers, "standard_analog_output_type")
        for i in (0, 1):
            if mask >> i & 1:
                self.analog_types = masked(self.analog_types, (domain >> i & 1) << (2 + i), 1 << (2 + i), 4)
                value = registers.get(f"standard_analog_output_{i}", 0.0)
                self.analog_ratio[i] = float(value) if isinstance(value, int | float) else 0.0

    def fields(self) -> dict[str, object]:
        """The output fields this state determines, keyed as a client requests them."""
        bits = 0
        for _, value_name, offset, _ in DIGITAL_GROUPS:
            bits |= self.digital[value_name] << offset
        levels = [analog_level(self.analog_ratio[i], bool(self.analog_types >> (2 + i) & 1)) for i in (0, 1)]
        return {
            "actual_digital_output_bits": bits,
            "actual_configurable_digital_output_bits": self.digital["configurable_digital_output"],
            "analog_io_types": self.analog_types,
            "standard_analog_output0": levels[0],
            "standard_analog_output1": levels[1],
        }


def _int(registers: Mapping[str, object], name: str) -> int:
    value = registers.get(name, 0)
    return int(value) if isinstance(value, int | float) else 0
