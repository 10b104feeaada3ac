"""RTDE protocol v2: packet framing, the field type table and value (de)serialisation.

Pure functions and a tiny incremental parser, shared by our client and the mock controller, so
both ends agree byte for byte. Every malformed input raises `RTDEProtocolError` and nothing else:
callers close the connection on it instead of guessing.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

from sgdapp.drivers.interfaces import SgdappError

PROTOCOL_VERSION = 2
HEADER = struct.Struct(">HB")
MAX_PACKET = 65535

# Packet types (ASCII letters on the wire).
REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
CONTROL_PACKAGE_START = ord("S")
CONTROL_PACKAGE_PAUSE = ord("P")
KNOWN_TYPES = frozenset({
    REQUEST_PROTOCOL_VERSION, GET_URCONTROL_VERSION, TEXT_MESSAGE, DATA_PACKAGE,
    CONTROL_PACKAGE_SETUP_OUTPUTS, CONTROL_PACKAGE_SETUP_INPUTS, CONTROL_PACKAGE_START,
    CONTROL_PACKAGE_PAUSE,
})

# Message levels of a text message.
LEVEL_EXCEPTION, LEVEL_ERROR, LEVEL_WARNING, LEVEL_INFO = 0, 1, 2, 3


class RTDEProtocolError(SgdappError):
    """The peer sent bytes that are not valid RTDE; the connection must be closed."""


# struct format per RTDE type; VECTOR types are flattened into several scalars.
TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?",
    "UINT8": "B",
    "UINT32": "I",
    "UINT64": "Q",
    "INT32": "i",
    "DOUBLE": "d",
    "VECTOR3D": "3d",
    "VECTOR6D": "6d",
    "VECTOR6INT32": "6i",
    "VECTOR6UINT32": "6I",
}
VECTOR_LENGTHS = {"VECTOR3D": 3, "VECTOR6D": 6, "VECTOR6INT32": 6, "VECTOR6UINT32": 6}
NOT_FOUND = "NOT_FOUND"
# Recipe ids are one byte and 0 means "refused", so a connection has at most 255 of each kind.
MAX_RECIPE_ID = 255
IN_USE = "IN_USE"


def _register_types() -> dict[str, str]:
    types: dict[str, str] = {}
    for i in range(48):
        types[f"output_int_register_{i}"] = "INT32"
        types[f"output_double_register_{i}"] = "DOUBLE"
        types[f"input_int_register_{i}"] = "INT32"
        types[f"input_double_register_{i}"] = "DOUBLE"
    for i in range(64, 128):
        types[f"output_bit_register_{i}"] = "BOOL"
        types[f"input_bit_register_{i}"] = "BOOL"
    return types


# Controller outputs with their official types (what real clients compare against).
OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE",
    "target_q": "VECTOR6D", "target_qd": "VECTOR6D", "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D", "target_moment": "VECTOR6D",
    "actual_q": "VECTOR6D", "actual_qd": "VECTOR6D", "actual_current": "VECTOR6D",
    "actual_current_window": "VECTOR6D", "joint_control_output": "VECTOR6D",
    "actual_TCP_pose": "VECTOR6D", "actual_TCP_speed": "VECTOR6D", "actual_TCP_force": "VECTOR6D",
    "target_TCP_pose": "VECTOR6D", "target_TCP_speed": "VECTOR6D",
    "actual_digital_input_bits": "UINT64", "actual_digital_output_bits": "UINT64",
    "joint_temperatures": "VECTOR6D", "actual_execution_time": "DOUBLE",
    "robot_mode": "INT32", "joint_mode": "VECTOR6INT32", "safety_mode": "INT32",
    "safety_status": "INT32", "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE", "actual_joint_voltage": "VECTOR6D",
    "runtime_state": "UINT32", "elbow_position": "VECTOR3D", "elbow_velocity": "VECTOR3D",
    "robot_status_bits": "UINT32", "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32", "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE", "standard_analog_output0": "DOUBLE",
    "standard_analog_output1": "DOUBLE", "io_current": "DOUBLE",
    "euromap67_input_bits": "UINT32", "euromap67_output_bits": "UINT32",
    "euromap67_24V_voltage": "DOUBLE", "euromap67_24V_current": "DOUBLE",
    "tool_mode": "UINT32", "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE", "tool_analog_input1": "DOUBLE",
    "tool_output_voltage": "INT32", "tool_output_current": "DOUBLE", "tool_temperature": "DOUBLE",
    "tcp_force_scalar": "DOUBLE", "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32", "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32", "ft_raw_wrench": "VECTOR6D",
    "payload": "DOUBLE", "payload_cog": "VECTOR3D", "payload_inertia": "VECTOR6D",
    "script_control_line": "UINT32", "tool_output_mode": "UINT8",
    "tool_digital_output0_mode": "UINT8", "tool_digital_output1_mode": "UINT8",
    "actual_current_as_torque": "VECTOR6D",
    # Later additions to the published e-Series list (5.x releases up to 5.2x).
    "tcp_offset": "VECTOR6D", "actual_TCP_acceleration": "VECTOR6D",
    "target_TCP_acceleration": "VECTOR6D", "target_execution_time": "DOUBLE",
    "actual_configurable_digital_input_bits": "UINT64",
    "actual_configurable_digital_output_bits": "UINT64",
    "actual_robot_energy_consumed": "DOUBLE", "actual_robot_braking_energy_dissipated": "DOUBLE",
    "encoder0_raw": "INT32", "encoder1_raw": "INT32",
    "joint_position_deviation_ratio": "DOUBLE", "collision_detection_ratio": "DOUBLE",
    "wrench_calc_from_currents": "VECTOR6D", "time_scale_source": "INT32",
    "target_gravity": "VECTOR3D", "target_base_acceleration": "VECTOR6D",
    "target_base_wrench": "VECTOR6D", "control_step": "UINT64",
    **_register_types(),
}

# Fields a client may write.
INPUT_TYPES: dict[str, str] = {
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "external_force_torque": "VECTOR6D",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    **{f"input_int_register_{i}": "INT32" for i in range(48)},
    **{f"input_double_register_{i}": "DOUBLE" for i in range(48)},
    **{f"input_bit_register_{i}": "BOOL" for i in range(64, 128)},
}


# ---------------------------------------------------------------------------------------------
# Framing

def pack_packet(ptype: int, payload: bytes = b"") -> bytes:
    """Frame one packet: size (header included), type, payload."""
    size = HEADER.size + len(payload)
    if size > MAX_PACKET:
        raise RTDEProtocolError(f"packet too large ({size} bytes)")
    return HEADER.pack(size, ptype) + payload


@dataclass(frozen=True)
class Packet:
    ptype: int
    payload: bytes


class PacketParser:
    """Incremental framer: feed bytes as they arrive, get whole packets out."""

    def __init__(self, known_types: Iterable[int] = KNOWN_TYPES) -> None:
        self._buf = bytearray()
        self._known = frozenset(known_types)

    def feed(self, data: bytes) -> list[Packet]:
        self._buf += data
        out: list[Packet] = []
        while len(self._buf) >= HEADER.size:
            size, ptype = HEADER.unpack_from(self._buf)
            if size < HEADER.size:
                raise RTDEProtocolError(f"packet size {size} smaller than its header")
            if ptype not in self._known:
                raise RTDEProtocolError(f"unknown packet type {ptype}")
            if len(self._buf) < size:
                break
            out.append(Packet(ptype, bytes(self._buf[HEADER.size:size])))
            del self._buf[:size]
        return out

    @property
    def pending(self) -> int:
        return len(self._buf)


# ---------------------------------------------------------------------------------------------
# Payloads

def _need(payload: bytes, n: int, what: str) -> None:
    if len(payload) < n:
        raise RTDEProtocolError(f"{what}: payload of {len(payload)} bytes, need {n}")


def unpack_uint8(payload: bytes, what: str = "reply") -> int:
    _need(payload, 1, what)
    return payload[0]


def pack_version_request(version: int = PROTOCOL_VERSION) -> bytes:
    return pack_packet(REQUEST_PROTOCOL_VERSION, struct.pack(">H", version))


def unpack_version_request(payload: bytes) -> int:
    if len(payload) != 2:
        raise RTDEProtocolError("protocol version request must carry 2 bytes")
    return struct.unpack(">H", payload)[0]


def pack_controller_version(major: int, minor: int, bugfix: int, build: int) -> bytes:
    return pack_packet(GET_URCONTROL_VERSION, struct.pack(">IIII", major, minor, bugfix, build))


def unpack_controller_version(payload: bytes) -> tuple[int, int, int, int]:
    if len(payload) != 16:
        raise RTDEProtocolError("controller version reply must carry 16 bytes")
    return struct.unpack(">IIII", payload)


def _pstr(text: str) -> bytes:
    raw = text.encode("utf-8", "replace")[:255]
    return bytes([len(raw)]) + raw


def pack_text_message(message: str, source: str = "sgdapp", level: int = LEVEL_INFO) -> bytes:
    return pack_packet(TEXT_MESSAGE, _pstr(message) + _pstr(source) + bytes([level & 0xFF]))


def unpack_text_message(payload: bytes) -> tuple[str, str, int]:
    """v2 layout: len + message, len + source, level."""
    try:
        n = payload[0]
        message = payload[1:1 + n]
        m = payload[1 + n]
        source = payload[2 + n:2 + n + m]
        level = payload[2 + n + m]
    except IndexError as exc:
        raise RTDEProtocolError("truncated text message") from exc
    if len(message) != n or len(source) != m:
        raise RTDEProtocolError("truncated text message")
    return message.decode("utf-8", "replace"), source.decode("utf-8", "replace"), level


def split_names(text: bytes | str) -> list[str]:
    """Comma-separated names; empty entries (a trailing comma) are ignored."""
    if isinstance(text, bytes):
        try:
            text = text.decode("ascii")
        except UnicodeDecodeError as exc:
            raise RTDEProtocolError("variable names must be ASCII") from exc
    return [n.strip() for n in text.split(",") if n.strip()]


def pack_setup_outputs(frequency: float, names: Sequence[str]) -> bytes:
    return pack_packet(CONTROL_PACKAGE_SETUP_OUTPUTS,
                       struct.pack(">d", frequency) + ",".join(names).encode("ascii"))


def unpack_setup_outputs_request(payload: bytes) -> tuple[float, list[str]]:
    _need(payload, 8, "output setup")
    (freq,) = struct.unpack_from(">d", payload)
    if not math.isfinite(freq):
        raise RTDEProtocolError("output frequency is not finite")
    return freq, split_names(payload[8:])


def pack_setup_inputs(names: Sequence[str]) -> bytes:
    return pack_packet(CONTROL_PACKAGE_SETUP_INPUTS, ",".join(names).encode("ascii"))


def pack_setup_reply(ptype: int, recipe_id: int, types: Sequence[str]) -> bytes:
    _check_recipe_id(recipe_id)
    return pack_packet(ptype, bytes([recipe_id]) + ",".join(types).encode("ascii"))


def _check_recipe_id(recipe_id: int) -> None:
    """Ids travel as one byte; masking a larger one would alias another recipe (or 0, "refused")."""
    if not 0 <= recipe_id <= MAX_RECIPE_ID:
        raise RTDEProtocolError(f"recipe id {recipe_id} does not fit in one byte")


def unpack_setup_reply(payload: bytes) -> tuple[int, list[str]]:
    _need(payload, 1, "setup reply")
    return payload[0], split_names(payload[1:])


# ---------------------------------------------------------------------------------------------
# Recipes: an ordered list of typed fields packed into one struct.

@dataclass(frozen=True)
class Recipe:
    """A negotiated recipe: its id, field names and types, and the packing struct."""

    recipe_id: int
    names: tuple[str, ...]
    types: tuple[str, ...]

    def __post_init__(self) -> None:
        _check_recipe_id(self.recipe_id)
        if len(self.names) != len(self.types):
            raise RTDEProtocolError("recipe has different numbers of names and types")
        for t in self.types:
            if t not in TYPE_FORMATS:
                raise RTDEProtocolError(f"unsupported field type {t!r}")
        # Built once: packing runs 500 times a second per client.
        object.__setattr__(self, "_struct", struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in self.types)))

    @property
    def struct(self) -> struct.Struct:
        return self._struct  # type: ignore[attr-defined]

    def pack(self, values: Mapping[str, object]) -> bytes:
        """Payload of a data package (recipe id first)."""
        flat: list[object] = []
        for name, t in zip(self.names, self.types, strict=True):
            v = values[name]
            if t in VECTOR_LENGTHS:
                seq = list(v)  # type: ignore[call-overload]
                if len(seq) != VECTOR_LENGTHS[t]:
                    raise RTDEProtocolError(f"{name}: expected {VECTOR_LENGTHS[t]} values")
                flat.extend(seq)
            else:
                flat.append(v)
        try:
            return bytes([self.recipe_id]) + self.struct.pack(*flat)
        except struct.error as exc:
            raise RTDEProtocolError(f"cannot pack recipe {self.recipe_id}: {exc}") from exc

    def unpack(self, payload: bytes) -> dict[str, object]:
        """Values of a data package, keyed by name (vectors as tuples)."""
        st = self.struct
        if len(payload) != 1 + st.size:
            raise RTDEProtocolError(
                f"data package for recipe {self.recipe_id}: {len(payload) - 1} bytes, need {st.size}")
        if payload[0] != self.recipe_id:
            raise RTDEProtocolError(f"data package for recipe {payload[0]}, expected {self.recipe_id}")
        flat = st.unpack_from(payload, 1)
        out: dict[str, object] = {}
        i = 0
        for name, t in zip(self.names, self.types, strict=True):
            n = VECTOR_LENGTHS.get(t, 0)
            if n:
                out[name] = tuple(flat[i:i + n])
                i += n
            else:
                out[name] = flat[i]
                i += 1
        return out


def pack_data(recipe: Recipe, values: Mapping[str, object]) -> bytes:
    return pack_packet(DATA_PACKAGE, recipe.pack(values))
