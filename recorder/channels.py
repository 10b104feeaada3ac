"""The episode file's channel table: one place that says which topic carries what.

Writer, reader, repair and replay all look topics and schemas up here, so a file written by one
is understood by the others and a wrong schema on a known topic is caught by name.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

PROFILE = "sgdapp"
FORMAT_VERSION = 1
METADATA_NAME = "sgdapp.episode"

BASE_FRAME = "base"
TCP_FRAME = "tcp"
CAMERA_FRAME = "camera_color_optical_frame"
FINGER_FRAMES = ("fingertip_left", "fingertip_right")
REFERENCE_FRAME = "sgp_reference"
"""The frame the policy's cloud is expressed in (SGP's gripper-centred reference frame of the
newest observation); /policy/tf places it in the base frame at every policy call."""
JOINT_NAMES = (
    "shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
    "wrist_1_joint", "wrist_2_joint", "wrist_3_joint",
)


@dataclass(frozen=True)
class ChannelSpec:
    """A topic, the schema it must carry, and whether every step has one."""

    topic: str
    schema: str  # protobuf full name, or the JSON schema's title
    encoding: str  # message encoding: "protobuf" or "json"
    per_step: bool  # one message per recorded step (sequence = frame index)
    proto: Any = None  # protobuf message class for protobuf channels
    json_schema: dict | None = None


def _obj(title: str, props: dict, required: list[str]) -> dict:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title, "type": "object",
            "properties": props, "required": required}


_VEC = {"type": "array", "items": {"type": "number"}}

GRIPPER_SCHEMA = _obj("sgdapp.Gripper", {
    "timestamp": {"type": "number", "description": "device time, s"},
    "position": {"type": "number", "minimum": 0, "maximum": 1, "description": "0 open, 1 closed"},
    "h": {**_VEC, "description": "9-D gripper points: TCP xyz, left and right fingertip xyz (base frame, m)"},
}, ["position", "h"])

ACTION_SCHEMA = _obj("sgdapp.Action", {
    "timestamp": {"type": "number"},
    "delta_xyz": {**_VEC, "description": "TCP translation, base frame, m"},
    "delta_yaw": {"type": "number", "description": "rad about base z"},
    "gripper": {"type": "number", "minimum": 0, "maximum": 1, "description": "1 = closed"},
    "source": {"type": "string", "enum": ["teleop", "expert", "policy"]},
}, ["delta_xyz", "gripper", "source"])

EVENT_SCHEMA = _obj("sgdapp.Event", {
    "timestamp": {"type": "number"},
    "event": {"type": "string", "enum": ["start", "stop", "discard", "success", "drop", "note"]},
    "frame": {"type": "integer"},
    "detail": {"type": "object"},
}, ["event"])

COLOR = ChannelSpec("/camera/color", "foxglove.CompressedImage", "protobuf", True, CompressedImage)
DEPTH = ChannelSpec("/camera/depth", "foxglove.RawImage", "protobuf", True, RawImage)
CALIBRATION = ChannelSpec("/camera/calibration", "foxglove.CameraCalibration", "protobuf", True,
                          CameraCalibration)
TF = ChannelSpec("/tf", "foxglove.FrameTransforms", "protobuf", True, FrameTransforms)
JOINTS = ChannelSpec("/robot/joints", "foxglove.JointStates", "protobuf", True, JointStates)
TCP = ChannelSpec("/robot/tcp", "foxglove.PoseInFrame", "protobuf", True, PoseInFrame)
GRIPPER = ChannelSpec("/gripper", "sgdapp.Gripper", "json", True, json_schema=GRIPPER_SCHEMA)
ACTION = ChannelSpec("/action", "sgdapp.Action", "json", True, json_schema=ACTION_SCHEMA)
EVENTS = ChannelSpec("/events", "sgdapp.Event", "json", False, json_schema=EVENT_SCHEMA)
LABELS = ChannelSpec("/labels", "foxglove.RawImage", "protobuf", True, RawImage)
# What the policy saw and chose (policy rollouts only). Messages carry the frame index of the
# step they belong to as their sequence, like the per-step channels, but the first three exist
# only on the steps where the policy was asked for a chunk.
POLICY_CLOUD = ChannelSpec("/policy/cloud", "foxglove.PointCloud", "protobuf", True, PointCloud)
POLICY_FRAME = ChannelSpec("/policy/tf", "foxglove.FrameTransforms", "protobuf", True, FrameTransforms)
POLICY_CHUNK = ChannelSpec("/policy/chunk", "foxglove.PosesInFrame", "protobuf", True, PosesInFrame)
POLICY_TARGET = ChannelSpec("/policy/target", "foxglove.PoseInFrame", "protobuf", True, PoseInFrame)

RECORDED = (COLOR, DEPTH, CALIBRATION, TF, JOINTS, TCP, GRIPPER, ACTION, EVENTS, LABELS)
"""Registered in every file when it is opened."""
POLICY = (POLICY_CLOUD, POLICY_FRAME, POLICY_CHUNK, POLICY_TARGET)
"""Registered on first use, so demos carry no empty policy channels."""
ALL = RECORDED + POLICY
BY_TOPIC = {c.topic: c for c in ALL}
# Channels a step must have to count as a frame; action and labels are optional.
REQUIRED_PER_STEP = (COLOR, DEPTH, CALIBRATION, TF, JOINTS, TCP, GRIPPER)


def schema_bytes(spec: ChannelSpec) -> bytes:
    """The MCAP schema record payload for a channel (FileDescriptorSet or JSON Schema)."""
    if spec.encoding == "protobuf":
        from mcap_protobuf.schema import build_file_descriptor_set

        return build_file_descriptor_set(spec.proto).SerializeToString()
    return json.dumps(spec.json_schema, separators=(",", ":")).encode()


def schema_encoding(spec: ChannelSpec) -> str:
    return "protobuf" if spec.encoding == "protobuf" else "jsonschema"
