"""The control program template: numbers only, validated, and recognised by the mock."""

from __future__ import annotations

import math
import re

import pytest
from sgdapp.drivers.ur5e import urscript
from sgdapp.drivers.ur5e.urscript import ProgramConfig, Registers


def test_render_parse_round_trip() -> None:
    cfg = ProgramConfig(frequency=125.0, lookahead=0.05, gain=500.0, watchdog=0.2, stop_deceleration=8.0,
                        registers=Registers(30))
    text = urscript.render(cfg)
    assert text.startswith("def sgdapp_control():\n") and text.rstrip().endswith("end")
    back = urscript.parse(text)
    assert back is not None
    assert back.frequency == pytest.approx(125.0)
    assert back.watchdog == pytest.approx(0.2)
    assert back.registers.base == 30
    assert back.q_max[2] == pytest.approx(math.pi)


def test_only_numbers_reach_the_text() -> None:
    text = urscript.render(ProgramConfig())
    # Every assignment of a constant is a number or a list of numbers.
    for m in re.finditer(r"^  ([A-Z_0-9]+) = (.+)$", text, re.M):
        assert re.fullmatch(r"\[?[-0-9.e+, ]+\]?", m.group(2)), m.group(0)


@pytest.mark.parametrize("bad", [
    {"gain": "300); popup(\"x"},
    {"gain": float("nan")},
    {"lookahead": True},
    {"watchdog": 5.0},
    {"frequency": 1000.0},
    {"stop_deceleration": float("inf")},
    {"q_min": (0.0,) * 5},
    {"q_min": (1.0,) * 6, "q_max": (0.5,) * 6},
])
def test_validation_refuses_non_numbers_and_out_of_range(bad: dict) -> None:
    with pytest.raises(ValueError):
        urscript.render(ProgramConfig(**bad))


def test_register_base_validated() -> None:
    with pytest.raises(ValueError):
        Registers(45)
    with pytest.raises(ValueError):
        Registers("24")  # type: ignore[arg-type]


def test_foreign_programs_are_not_ours() -> None:
    assert urscript.parse("def prog():\n  movej([0,0,0,0,0,0])\nend\n") is None
    text = urscript.render(ProgramConfig()).replace("GAIN = 300.0", "GAIN = 99999.0")
    assert urscript.parse(text) is None  # out of range: not emulated
