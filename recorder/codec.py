"""Numpy <-> message bytes for every channel in the episode file.

Encoding runs on the writer thread, decoding on the reader; both sides live here so a round
trip is tested in one place. Depth is stored as 16-bit millimetres (Foxglove's 16UC1), which
keeps 1 mm resolution up to 65.5 m and lets any MCAP tool show it.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from sgdapp.drivers.interfaces import SgdappError
from sgdapp.recorder import channels as ch


class DecodeError(SgdappError, ValueError):
    """A message could not be decoded as its channel's schema."""


# --- rotations -------------------------------------------------------------------------------

def quat_from_matrix(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix, stable for every angle."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return x / n, y / n, z / n, w / n


def matrix_from_quat(x: float, y: float, z: float, w: float) -> np.ndarray:
    n = math.sqrt(x * x + y * y + z * z + w * w) or 1.0
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _set_stamp(msg, t: float) -> None:
    sec = math.floor(t)
    msg.timestamp.seconds = int(sec)
    msg.timestamp.nanos = min(round((t - sec) * 1e9), 999_999_999)


def _set_pose(pose, T: np.ndarray) -> None:
    pose.position.x, pose.position.y, pose.position.z = (float(v) for v in T[:3, 3])
    q = quat_from_matrix(T[:3, :3])
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = q


def _pose_matrix(position, orientation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = matrix_from_quat(orientation.x, orientation.y, orientation.z, orientation.w)
    T[:3, 3] = (position.x, position.y, position.z)
    return T


# --- encoders --------------------------------------------------------------------------------

def encode_color(rgb: np.ndarray, t: float, fmt: str = "jpeg", quality: int = 90) -> bytes:
    bgr = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR)
    if fmt == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    else:
        raise ValueError(f"unknown colour format {fmt!r} (jpeg or png)")
    if not ok:
        raise ValueError("colour image could not be encoded")
    msg = CompressedImage(frame_id=ch.CAMERA_FRAME, data=buf.tobytes(), format=fmt)
    _set_stamp(msg, t)
    return msg.SerializeToString()


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    """float32 metres -> uint16 millimetres; NaN, inf, negative and out of range become 0."""
    d = np.asarray(depth, dtype=np.float32)
    mm = np.rint(d * 1000.0)
    mm[~np.isfinite(mm) | (mm < 0) | (mm > 65535)] = 0
    return mm.astype(np.uint16)


def encode_mono16(img16: np.ndarray, t: float) -> bytes:
    h, w = img16.shape
    msg = RawImage(frame_id=ch.CAMERA_FRAME, width=w, height=h, encoding="16UC1", step=2 * w,
                   data=np.ascontiguousarray(img16, dtype="<u2").tobytes())
    _set_stamp(msg, t)
    return msg.SerializeToString()


def encode_labels(labels: np.ndarray, t: float) -> bytes:
    lab = np.asarray(labels)
    if lab.min(initial=0) < 0 or lab.max(initial=0) > 65535:
        raise ValueError("labels must lie in 0..65535")
    return encode_mono16(lab.astype(np.uint16), t)


def encode_calibration(K: np.ndarray, width: int, height: int, t: float) -> bytes:
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    P = np.zeros((3, 4))
    P[:, :3] = K
    msg = CameraCalibration(frame_id=ch.CAMERA_FRAME, width=int(width), height=int(height),
                            distortion_model="plumb_bob", D=[0.0] * 5, K=K.ravel().tolist(),
                            R=np.eye(3).ravel().tolist(), P=P.ravel().tolist())
    _set_stamp(msg, t)
    return msg.SerializeToString()


def encode_tf(t: float, T_base_camera: np.ndarray, tcp: np.ndarray, fingertips: np.ndarray | None) -> bytes:
    msg = FrameTransforms()
    frames = [(ch.CAMERA_FRAME, T_base_camera), (ch.TCP_FRAME, tcp)]
    if fingertips is not None:
        for name, p in zip(ch.FINGER_FRAMES, np.asarray(fingertips).reshape(2, 3), strict=True):
            T = np.eye(4)
            T[:3, 3] = p
            frames.append((name, T))
    for child, T in frames:
        tr = msg.transforms.add(parent_frame_id=ch.BASE_FRAME, child_frame_id=child)
        _set_stamp(tr, t)
        tr.translation.x, tr.translation.y, tr.translation.z = (float(v) for v in T[:3, 3])
        q = quat_from_matrix(T[:3, :3])
        tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w = q
    return msg.SerializeToString()


def encode_joints(q: np.ndarray, t: float, qd: np.ndarray | None = None) -> bytes:
    msg = JointStates()
    _set_stamp(msg, t)
    qd_list = [None] * 6 if qd is None else [float(v) for v in qd]
    for name, pos, vel in zip(ch.JOINT_NAMES, np.asarray(q, dtype=np.float64), qd_list, strict=True):
        j = msg.joints.add(name=name, position=float(pos))
        if vel is not None:
            j.velocity = vel
    return msg.SerializeToString()


def encode_tcp(tcp: np.ndarray, t: float) -> bytes:
    msg = PoseInFrame(frame_id=ch.BASE_FRAME)
    _set_stamp(msg, t)
    _set_pose(msg.pose, np.asarray(tcp, dtype=np.float64))
    return msg.SerializeToString()


# The policy's cloud: x, y, z as float32 and the SGP category as uint8, packed (13 bytes a point).
# Foxglove colours a cloud by any named field; Rerun's MCAP importer reads the positions.
CLOUD_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("category", "u1")])
_CLOUD_FIELDS = (("x", 0, PackedElementField.FLOAT32), ("y", 4, PackedElementField.FLOAT32),
                 ("z", 8, PackedElementField.FLOAT32), ("category", 12, PackedElementField.UINT8))


def encode_point_cloud(points: np.ndarray, categories: np.ndarray, t: float, frame_id: str) -> bytes:
    """A foxglove.PointCloud of (N, 3) points in `frame_id` with a `category` field per point."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    cats = np.asarray(categories).reshape(-1)
    if len(cats) != len(pts):
        raise ValueError(f"{len(pts)} points but {len(cats)} categories")
    if cats.size and (cats.min() < 0 or cats.max() > 255):
        raise ValueError("categories must lie in 0..255")
    packed = np.empty(len(pts), CLOUD_DTYPE)
    packed["x"], packed["y"], packed["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    packed["category"] = cats
    msg = PointCloud(frame_id=frame_id, point_stride=CLOUD_DTYPE.itemsize, data=packed.tobytes())
    for name, offset, kind in _CLOUD_FIELDS:
        msg.fields.add(name=name, offset=offset, type=kind)
    msg.pose.orientation.w = 1.0
    _set_stamp(msg, t)
    return msg.SerializeToString()


def encode_frame(t: float, parent: str, child: str, T_parent_child: np.ndarray) -> bytes:
    """foxglove.FrameTransforms with one transform: where `child` sits in `parent`."""
    msg = FrameTransforms()
    tr = msg.transforms.add(parent_frame_id=parent, child_frame_id=child)
    _set_stamp(tr, t)
    T = np.asarray(T_parent_child, dtype=np.float64)
    tr.translation.x, tr.translation.y, tr.translation.z = (float(v) for v in T[:3, 3])
    tr.rotation.x, tr.rotation.y, tr.rotation.z, tr.rotation.w = quat_from_matrix(T[:3, :3])
    return msg.SerializeToString()


def encode_poses(poses: np.ndarray, t: float, frame_id: str = ch.BASE_FRAME) -> bytes:
    """foxglove.PosesInFrame of (N, 4, 4) poses."""
    msg = PosesInFrame(frame_id=frame_id)
    _set_stamp(msg, t)
    for T in np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4):
        _set_pose(msg.poses.add(), T)
    return msg.SerializeToString()


def encode_json(obj: dict) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


# --- decoders --------------------------------------------------------------------------------

def _parse(cls, data: bytes):
    try:
        return cls.FromString(data)
    except Exception as exc:  # protobuf raises its own DecodeError type
        raise DecodeError(f"not a valid {cls.DESCRIPTOR.full_name} message: {exc}") from exc


def decode_color(data: bytes) -> np.ndarray:
    msg = _parse(CompressedImage, data)
    img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DecodeError(f"colour image ({msg.format or 'unknown format'}) could not be decoded")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def decode_mono16(data: bytes) -> np.ndarray:
    msg = _parse(RawImage, data)
    if msg.encoding not in ("16UC1", "mono16"):
        raise DecodeError(f"image encoding is {msg.encoding!r}, expected 16UC1")
    if msg.step != 2 * msg.width or len(msg.data) != msg.step * msg.height:
        raise DecodeError(f"image data is {len(msg.data)} bytes, expected {msg.height}x{msg.width}x2")
    return np.frombuffer(msg.data, dtype="<u2").reshape(msg.height, msg.width)


def decode_depth(data: bytes) -> np.ndarray:
    """16UC1 millimetres -> float32 metres (0 stays 0 = no reading)."""
    return decode_mono16(data).astype(np.float32) * np.float32(0.001)


def decode_calibration(data: bytes) -> tuple[np.ndarray, int, int]:
    msg = _parse(CameraCalibration, data)
    if len(msg.K) != 9:
        raise DecodeError("camera calibration has no 3x3 K")
    return np.array(msg.K, dtype=np.float64).reshape(3, 3), int(msg.width), int(msg.height)


def decode_tf(data: bytes) -> dict[str, np.ndarray]:
    msg = _parse(FrameTransforms, data)
    out = {}
    for tr in msg.transforms:
        out[tr.child_frame_id] = _pose_matrix(tr.translation, tr.rotation)
    return out


def decode_joints(data: bytes) -> np.ndarray:
    msg = _parse(JointStates, data)
    if len(msg.joints) != 6:
        raise DecodeError(f"joint state has {len(msg.joints)} joints, expected 6")
    return np.array([j.position for j in msg.joints], dtype=np.float64)


def decode_tcp(data: bytes) -> np.ndarray:
    msg = _parse(PoseInFrame, data)
    return _pose_matrix(msg.pose.position, msg.pose.orientation)


def decode_point_cloud(data: bytes) -> tuple[np.ndarray, np.ndarray | None, str]:
    """(points (N, 3) float32, categories (N,) or None, frame_id) of a foxglove.PointCloud;
    any field layout with float32 x, y, z is read, as written by other tools too."""
    msg = _parse(PointCloud, data)
    stride = int(msg.point_stride)
    fields = {f.name: f for f in msg.fields}
    if stride <= 0 or len(msg.data) % stride:
        raise DecodeError(f"point cloud data is {len(msg.data)} bytes, not a multiple of its stride {stride}")
    if any(fields.get(k) is None or fields[k].type != PackedElementField.FLOAT32 for k in "xyz"):
        raise DecodeError("point cloud has no float32 x, y, z fields")
    raw = np.frombuffer(msg.data, np.uint8).reshape(-1, stride)
    pts = np.stack([raw[:, fields[k].offset:fields[k].offset + 4].copy().view("<f4")[:, 0] for k in "xyz"], axis=1)
    cat = fields.get("category")
    cats = None if cat is None or cat.type != PackedElementField.UINT8 else raw[:, cat.offset].astype(np.int64)
    return pts, cats, msg.frame_id


def decode_frame(data: bytes) -> tuple[str, str, np.ndarray]:
    """(parent, child, 4x4) of the first transform of a foxglove.FrameTransforms."""
    msg = _parse(FrameTransforms, data)
    if not msg.transforms:
        raise DecodeError("frame transforms message has no transform")
    tr = msg.transforms[0]
    return tr.parent_frame_id, tr.child_frame_id, _pose_matrix(tr.translation, tr.rotation)


def decode_poses(data: bytes) -> np.ndarray:
    """(N, 4, 4) poses of a foxglove.PosesInFrame."""
    msg = _parse(PosesInFrame, data)
    return np.array([_pose_matrix(p.position, p.orientation) for p in msg.poses]).reshape(-1, 4, 4)


def decode_json(data: bytes) -> dict:
    try:
        obj = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DecodeError(f"not valid JSON: {exc}") from exc
    if not isinstance(obj, dict):
        raise DecodeError("JSON message is not an object")
    return obj
