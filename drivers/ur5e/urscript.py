"""The URScript control program the driver uploads, built from a numbers-only template.

The program loops once per controller cycle, reads a target (joints or TCP pose), a mode and a
sequence number from RTDE input registers, and servos. It halts the arm with a controlled
deceleration when the sequence number stops changing for longer than the watchdog time, on a
stop command, or on a target outside the joint limits, and reports its state through output
registers. Only validated numbers are ever substituted into the text: no string from a user, a
file or the network can reach the controller's interpreter through this module.

The register layout below is the contract between the driver and the program (and the mock
controller, which emulates the program's semantics).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from enum import IntEnum

PROGRAM_NAME = "sgdapp_control"
PROGRAM_MARKER = "# sgdapp control program"
PROGRAM_VERSION = 1

# UR5e joint position limits (rad): +-360 deg, the elbow +-180 deg.
UR5E_Q_MAX = (2 * math.pi, 2 * math.pi, math.pi, 2 * math.pi, 2 * math.pi, 2 * math.pi)
UR5E_Q_MIN = tuple(-v for v in UR5E_Q_MAX)


class Mode(IntEnum):
    """What the client asks for (input_int_register[base + 1])."""

    IDLE = 0  # hold still; also re-arms the program after a halt
    SERVO_JOINTS = 1
    SERVO_TCP = 2
    STOP = 3


class ProgramState(IntEnum):
    """What the program reports (output_int_register[base])."""

    NOT_RUNNING = 0  # register default: our program is not (or no longer) running
    READY = 1  # running, holding still
    SERVOING = 2
    HALT_WATCHDOG = 3
    HALT_STOP = 4
    HALT_LIMIT = 5
    HALT_IK = 6

    @property
    def halted(self) -> bool:
        return self >= ProgramState.HALT_WATCHDOG


@dataclass(frozen=True)
class Registers:
    """Register numbers used by the program; `base` picks the range (24 = upper range)."""

    base: int = 24

    def __post_init__(self) -> None:
        if not (isinstance(self.base, int) and 0 <= self.base <= 48 - 6):
            raise ValueError("register base must be an int in 0..42")

    @property
    def seq(self) -> int:
        return self.base

    @property
    def mode(self) -> int:
        return self.base + 1

    @property
    def targets(self) -> tuple[int, ...]:
        return tuple(range(self.base, self.base + 6))

    @property
    def state(self) -> int:
        return self.base

    @property
    def echo(self) -> int:
        return self.base + 1

    def input_names(self) -> list[str]:
        return ([f"input_int_register_{self.seq}", f"input_int_register_{self.mode}"]
                + [f"input_double_register_{i}" for i in self.targets])

    def output_names(self) -> list[str]:
        return [f"output_int_register_{self.state}", f"output_int_register_{self.echo}"]


@dataclass(frozen=True)
class ProgramConfig:
    """Tuning of the control program. All fields are numbers; `render` validates them."""

    frequency: float = 500.0  # controller cycle, Hz (125 on CB3)
    lookahead: float = 0.1  # servoj lookahead_time, s (0.03..0.2)
    gain: float = 300.0  # servoj gain (100..2000)
    watchdog: float = 0.1  # s without a new sequence number before halting
    stop_deceleration: float = 15.0  # rad/s^2 for stopj on a halt
    q_min: tuple[float, ...] = UR5E_Q_MIN
    q_max: tuple[float, ...] = UR5E_Q_MAX
    registers: Registers = field(default_factory=Registers)

    @property
    def dt(self) -> float:
        return 1.0 / self.frequency

    @property
    def watchdog_cycles(self) -> int:
        return max(1, round(self.watchdog * self.frequency))


def _num(value: object, name: str, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a number, got {type(value).__name__}")
    v = float(value)
    if not math.isfinite(v) or not lo <= v <= hi:
        raise ValueError(f"{name}={value!r} outside [{lo}, {hi}]")
    return v


def validate(config: ProgramConfig) -> None:
    """Raise ValueError unless every parameter is a finite number in its allowed range."""
    _num(config.frequency, "frequency", 1.0, 500.0)
    _num(config.lookahead, "lookahead", 0.03, 0.2)
    _num(config.gain, "gain", 100.0, 2000.0)
    _num(config.watchdog, "watchdog", 0.004, 1.0)
    _num(config.stop_deceleration, "stop_deceleration", 0.5, 40.0)
    if len(config.q_min) != 6 or len(config.q_max) != 6:
        raise ValueError("q_min and q_max need 6 values")
    for i, (lo, hi) in enumerate(zip(config.q_min, config.q_max, strict=True)):
        a = _num(lo, f"q_min[{i}]", -2 * math.pi - 1e-9, 2 * math.pi + 1e-9)
        b = _num(hi, f"q_max[{i}]", -2 * math.pi - 1e-9, 2 * math.pi + 1e-9)
        if a >= b:
            raise ValueError(f"q_min[{i}] must be below q_max[{i}]")
    if not isinstance(config.registers, Registers):
        raise ValueError("registers must be a Registers")


def _f(v: float) -> str:
    return repr(float(v))


def _vec(values: tuple[float, ...]) -> str:
    return "[" + ", ".join(_f(v) for v in values) + "]"


# `{name}` slots are filled with formatted numbers only (see render()).
_TEMPLATE = """\
def sgdapp_control():
  {marker} v{version}
  DT = {dt}
  LOOKAHEAD = {lookahead}
  GAIN = {gain}
  WATCHDOG_CYCLES = {watchdog_cycles}
  STOP_DECEL = {stop_deceleration}
  Q_MIN = {q_min}
  Q_MAX = {q_max}
  REG_SEQ = {reg_seq}
  REG_MODE = {reg_mode}
  REG_T0 = {reg_t0}
  REG_STATE = {reg_state}
  REG_ECHO = {reg_echo}
  def read_target():
    t = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    i = 0
    while i < 6:
      t[i] = read_input_float_register(REG_T0 + i)
      i = i + 1
    end
    return t
  end
  def within_limits(q):
    i = 0
    while i < 6:
      if q[i] < Q_MIN[i] or q[i] > Q_MAX[i]:
        return False
      end
      i = i + 1
    end
    return True
  end
  def halt(code):
    stopj(STOP_DECEL)
    write_output_integer_register(REG_STATE, code)
  end
  last_seq = read_input_integer_register(REG_SEQ)
  stale = 0
  state = 1
  write_output_integer_register(REG_STATE, 1)
  while True:
    seq = read_input_integer_register(REG_SEQ)
    mode = read_input_integer_register(REG_MODE)
    if seq != last_seq:
      stale = 0
      last_seq = seq
    else:
      stale = stale + 1
    end
    write_output_integer_register(REG_ECHO, seq)
    if state >= 3:
      if mode == 0 and stale == 0:
        state = 1
        write_output_integer_register(REG_STATE, 1)
      end
      sync()
    elif mode == 3:
      state = 4
      halt(4)
    elif mode == 0:
      if state == 2:
        stopj(STOP_DECEL)
      end
      state = 1
      write_output_integer_register(REG_STATE, 1)
      sync()
    elif stale > WATCHDOG_CYCLES:
      state = 3
      halt(3)
    else:
      target = read_target()
      q = target
      reachable = True
      if mode == 2:
        pose = p[target[0], target[1], target[2], target[3], target[4], target[5]]
        q_now = get_actual_joint_positions()
        reachable = get_inverse_kin_has_solution(pose, qnear=q_now)
        if reachable:
          q = get_inverse_kin(pose, qnear=q_now)
        end
      end
      if not reachable:
        state = 6
        halt(6)
      elif not within_limits(q):
        state = 5
        halt(5)
      else:
        state = 2
        write_output_integer_register(REG_STATE, 2)
        servoj(q, 0, 0, DT, LOOKAHEAD, GAIN)
      end
    end
  end
end
"""


def render(config: ProgramConfig = ProgramConfig()) -> str:
    """The program text for `config`, after validating every number."""
    validate(config)
    regs = config.registers
    return _TEMPLATE.format(
        marker=PROGRAM_MARKER, version=int(PROGRAM_VERSION), dt=_f(config.dt),
        lookahead=_f(config.lookahead), gain=_f(config.gain),
        watchdog_cycles=int(config.watchdog_cycles), stop_deceleration=_f(config.stop_deceleration),
        q_min=_vec(config.q_min), q_max=_vec(config.q_max), reg_seq=int(regs.seq),
        reg_mode=int(regs.mode), reg_t0=int(regs.targets[0]), reg_state=int(regs.state),
        reg_echo=int(regs.echo),
    )


_NUM = r"(-?[0-9.eE+-]+)"
_VEC = r"\[([^\]]*)\]"


def parse(text: str) -> ProgramConfig | None:
    """Recover the config from a program text (the mock controller's recogniser).

    Returns None for anything that is not our program, so the mock can treat foreign scripts as
    a real controller would (run something it does not emulate).
    """
    if PROGRAM_MARKER not in text or f"def {PROGRAM_NAME}():" not in text:
        return None

    def num(name: str) -> float:
        m = re.search(rf"^\s*{name} = {_NUM}\s*$", text, re.M)
        if not m:
            raise ValueError(f"program lacks {name}")
        return float(m.group(1))

    def vec(name: str) -> tuple[float, ...]:
        m = re.search(rf"^\s*{name} = {_VEC}\s*$", text, re.M)
        if not m:
            raise ValueError(f"program lacks {name}")
        return tuple(float(x) for x in m.group(1).split(","))

    try:
        dt = num("DT")
        cfg = ProgramConfig(
            frequency=1.0 / dt, lookahead=num("LOOKAHEAD"), gain=num("GAIN"),
            watchdog=num("WATCHDOG_CYCLES") * dt, stop_deceleration=num("STOP_DECEL"),
            q_min=vec("Q_MIN"), q_max=vec("Q_MAX"), registers=Registers(int(num("REG_SEQ"))),
        )
        validate(cfg)
    except (ValueError, ZeroDivisionError):
        return None
    return cfg
