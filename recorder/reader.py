"""Read an episode as aligned steps, or as stacked arrays for training.

Steps are aligned by the MCAP message `sequence`, which the writer sets to the frame index on
every per-step channel, so nothing depends on clocks agreeing. A step counts only when every
required channel has it (a crash-cut last step is left out). Files from other writers that do
not number their messages are aligned by order on each channel.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sgdapp.drivers.interfaces import Action, SgdappError
from sgdapp.recorder import channels as ch
from sgdapp.recorder import codec
from sgdapp.recorder.mcapio import McapFile, McapFormatError, MessageRef


class EpisodeError(SgdappError, ValueError):
    """An episode file cannot be read as an episode; the message names the file (and frame)."""


class DamagedEpisodeError(EpisodeError):
    """Bytes inside the file are damaged (a chunk fails its CRC), so some frames cannot be read."""


def frame_ranges(frames: list[int]) -> str:
    """'3-6, 9' for [3, 4, 5, 6, 9]: lost frames as a person reads them."""
    out: list[str] = []
    i = 0
    while i < len(frames):
        j = i
        while j + 1 < len(frames) and frames[j + 1] == frames[j] + 1:
            j += 1
        out.append(str(frames[i]) if i == j else f"{frames[i]}-{frames[j]}")
        i = j + 1
    return ", ".join(out)


@dataclass(frozen=True)
class Step:
    index: int
    t: float
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 m, 0 = no reading
    K: np.ndarray  # (3, 3)
    T_base_camera: np.ndarray  # (4, 4)
    q: np.ndarray  # (6,)
    tcp: np.ndarray  # (4, 4)
    gripper: float
    h: np.ndarray  # (9,)
    labels: np.ndarray | None  # (H, W) int32
    action: Action | None  # the command issued after observing this step


@dataclass(frozen=True)
class EpisodeArrays:
    """A whole episode as stacked arrays (the training loader's view). Missing actions are NaN."""

    t: np.ndarray  # (T,)
    depth: np.ndarray  # (T, H, W) float32 m
    labels: np.ndarray | None  # (T, H, W) int32
    K: np.ndarray  # (3, 3)
    T_base_camera: np.ndarray  # (T, 4, 4)
    q: np.ndarray  # (T, 6)
    tcp: np.ndarray  # (T, 4, 4)
    gripper: np.ndarray  # (T,)
    h: np.ndarray  # (T, 9)
    action: np.ndarray  # (T, 4) [dx, dy, dz, gripper]
    delta_yaw: np.ndarray  # (T,)
    rgb: np.ndarray | None = None  # (T, H, W, 3) uint8 when asked for

    def __len__(self) -> int:
        return len(self.t)


@dataclass(frozen=True)
class PolicyStep:
    """One policy call as logged: the cloud in the reference frame, where that frame sat, and the
    predicted horizon as TCP poses (None where that part was not logged)."""

    index: int  # the frame (step) it belongs to
    t: float
    T_base_reference: np.ndarray  # (4, 4)
    points: np.ndarray | None  # (N, 3) in the reference frame
    categories: np.ndarray | None  # (N,)
    chunk: np.ndarray | None  # (H, 4, 4), base frame


def _json_value(text: str) -> Any:
    try:
        return json.loads(text)
    except (json.JSONDecodeError, TypeError):
        return text


class EpisodeReader:
    """Random access to one episode file (complete or crash-cut).

    Every chunk's CRC is checked on opening. Frames lost to damage (a chunk that fails its check,
    or a gap in the frame numbers) are an error by default (`DamagedEpisodeError`, naming the
    frames); with `damaged="skip"` the reader keeps the intact frames, says which were lost in
    `lost_frames`, and `segments()` gives the runs of consecutive frames, so nothing downstream
    joins two frames that were not neighbours.
    """

    def __init__(self, path: str | Path, damaged: str = "error", verify_crc: bool = True) -> None:
        """verify_crc=False skips the CRC check (only to measure what it costs: benchmarks/recorder.py --read)."""
        if damaged not in ("error", "skip"):
            raise ValueError(f"damaged must be 'error' or 'skip', got {damaged!r}")
        self.path = Path(path)
        try:
            self._file = McapFile(self.path, verify_crc=verify_crc)
        except McapFormatError as exc:
            raise EpisodeError(str(exc)) from exc
        try:
            self._index()
            if self.unrepaired_lost_frames and damaged == "error":
                raise DamagedEpisodeError(self.damage_text() + "; `sgdapp dataset repair` keeps the intact "
                                          "frames, or skip the damaged ones (--skip-damaged)")
        except BaseException:
            self._file.close()
            raise

    @property
    def damage(self) -> list[str]:
        """What the scan stepped over, one line each (empty for a sound file)."""
        return [d.reason for d in self._file.scan.damaged]

    def damage_text(self) -> str:
        """One line: which frames are lost and why."""
        why = "; ".join(self.damage) or "frames missing from the file"
        lost = self.unrepaired_lost_frames
        return (f"{self.path}: {len(lost)} of {self.recorded_frames} frames damaged "
                f"(frames {frame_ranges(lost)}): {why}")

    def segments(self) -> list[tuple[int, int]]:
        """(start, stop) frame-index ranges of consecutive recorded frames: one for a sound episode."""
        out: list[tuple[int, int]] = []
        start = 0
        for i in range(1, len(self._frames) + 1):
            if i == len(self._frames) or self._frames[i] != self._frames[i - 1] + 1:
                out.append((start, i))
                start = i
        return out if self._frames else []

    # -- opening ---------------------------------------------------------------------------
    def _index(self) -> None:
        scan = self._file.scan
        by_topic: dict[str, list[MessageRef]] = {}
        topic_of = {}
        for cid, c in scan.channels.items():
            spec = ch.BY_TOPIC.get(c.topic)
            schema = scan.schemas.get(c.schema_id)
            if spec is not None:
                got = schema.name if schema else "(none)"
                if got != spec.schema or c.message_encoding != spec.encoding:
                    first = next((m.sequence for m in scan.messages if m.channel_id == cid), 0)
                    raise EpisodeError(
                        f"{self.path}: frame {first}: channel {c.topic} carries {got!r} "
                        f"({c.message_encoding}), expected {spec.schema!r} ({spec.encoding})")
            topic_of[cid] = c.topic
        for m in scan.messages:
            topic = topic_of.get(m.channel_id)
            if topic is not None:
                by_topic.setdefault(topic, []).append(m)
        self._events = [m for m in by_topic.pop(ch.EVENTS.topic, [])]
        self._per_step: dict[str, dict[int, MessageRef]] = {}
        numbered = True
        for spec in ch.ALL:
            if not spec.per_step:
                continue
            msgs = by_topic.get(spec.topic, [])
            seqs = {m.sequence for m in msgs}
            if len(seqs) == len(msgs):
                self._per_step[spec.topic] = {m.sequence: m for m in msgs}
            else:  # not numbered by a sgdapp writer: align by order
                self._per_step[spec.topic] = dict(enumerate(sorted(msgs, key=lambda m: m.log_time)))
                numbered = False
        missing = [s.topic for s in ch.REQUIRED_PER_STEP if not self._per_step[s.topic]]
        if missing and scan.messages and (scan.complete or len(missing) < len(ch.REQUIRED_PER_STEP)):
            raise EpisodeError(f"{self.path}: no messages on required channel(s) {', '.join(missing)}")
        common = None
        for spec in ch.REQUIRED_PER_STEP:
            keys = set(self._per_step[spec.topic])
            common = keys if common is None else common & keys
        self._frames = sorted(common or ())
        self.metadata = self._read_metadata()
        # The writer numbers frames 0, 1, 2, ... and says at closing how many it wrote, so a gap
        # (or a shortfall) is frames lost after recording. A crash-cut file says nothing at
        # closing; its cut-off end is the crash's, not damage.
        written = self.metadata.get("recorded_frames")
        expected = int(written) if isinstance(written, int) and scan.complete else (
            self._frames[-1] + 1 if self._frames else 0)
        have = set(self._frames)
        self.lost_frames: list[int] = [f for f in range(expected) if f not in have] if numbered else []
        """Frame numbers the writer wrote that this file no longer holds (damage, or a repair)."""
        self.recorded_frames = max(expected, len(self._frames))
        repaired = self.metadata.get("lost_frames")  # `dataset repair` wrote down what it lost
        known = {int(f) for f in repaired} if isinstance(repaired, list) else set()
        self.unrepaired_lost_frames = [f for f in self.lost_frames if f not in known]
        """Lost frames no repair has accounted for: damage since the file was last written."""

    def _read_metadata(self) -> dict[str, Any]:
        scan = self._file.scan
        meta: dict[str, Any] = {}
        for ev in self._events[:1]:
            try:
                first = codec.decode_json(self._file.payload(ev))
                meta.update(first.get("detail", {}).get("meta", {}))
            except codec.DecodeError:
                pass
        for name in ("sgdapp.recording", ch.METADATA_NAME):
            for rec in scan.metadata:
                if rec.name == name:
                    meta.update({k: _json_value(v) for k, v in rec.metadata.items()})
        meta["complete"] = bool(scan.complete and meta.get("complete", False))
        meta.setdefault("success", None)
        meta["recorded_frames"] = meta.get("frames")  # what the writer said it wrote, if it closed
        meta["frames"] = len(self._frames)
        if self._frames:
            t0 = self._time(self._frames[0])
            meta["duration"] = self._time(self._frames[-1]) - t0
        else:
            meta["duration"] = 0.0
        return meta

    # -- basic access ----------------------------------------------------------------------
    @property
    def complete(self) -> bool:
        """The file has its summary (it was closed, not cut off)."""
        return self._file.scan.complete

    @property
    def scan_problem(self) -> str | None:
        return self._file.scan.problem

    def __len__(self) -> int:
        return len(self._frames)

    def _time(self, seq: int) -> float:
        return self._per_step[ch.COLOR.topic][seq].log_time * 1e-9

    def _payload(self, topic: str, seq: int) -> bytes | None:
        ref = self._per_step[topic].get(seq)
        return None if ref is None else self._file.payload(ref)

    def _decode(self, i: int, topic: str, fn, data: bytes):
        try:
            return fn(data)
        except codec.DecodeError as exc:
            raise EpisodeError(f"{self.path}: frame {i}: {topic}: {exc}") from exc

    def events(self) -> list[dict]:
        out = []
        for m in self._events:
            try:
                out.append(codec.decode_json(self._file.payload(m)))
            except codec.DecodeError as exc:
                raise EpisodeError(f"{self.path}: /events message at {m.log_time} ns: {exc}") from exc
        return out

    def _frame_id(self, i: int) -> int:
        n = len(self._frames)
        if not -n <= i < n:
            raise IndexError(f"{self.path}: frame {i} out of range (episode has {n} frames)")
        return self._frames[i % n]

    def _common(self, i: int, seq: int) -> dict[str, Any]:
        K, w, h = self._decode(i, ch.CALIBRATION.topic, codec.decode_calibration,
                               self._payload(ch.CALIBRATION.topic, seq))
        tf = self._decode(i, ch.TF.topic, codec.decode_tf, self._payload(ch.TF.topic, seq))
        if ch.CAMERA_FRAME not in tf:
            raise EpisodeError(f"{self.path}: frame {i}: /tf has no {ch.CAMERA_FRAME} transform")
        g = self._decode(i, ch.GRIPPER.topic, codec.decode_json, self._payload(ch.GRIPPER.topic, seq))
        try:
            grip, hvec = float(g["position"]), np.asarray(g["h"], dtype=np.float64).reshape(9)
        except (KeyError, TypeError, ValueError) as exc:
            raise EpisodeError(f"{self.path}: frame {i}: /gripper: malformed ({exc})") from exc
        return {
            "t": self._time(seq), "K": K, "size": (h, w), "T_base_camera": tf[ch.CAMERA_FRAME],
            "q": self._decode(i, ch.JOINTS.topic, codec.decode_joints, self._payload(ch.JOINTS.topic, seq)),
            "tcp": self._decode(i, ch.TCP.topic, codec.decode_tcp, self._payload(ch.TCP.topic, seq)),
            "gripper": grip, "h": hvec, "action": self._action(i, seq),
        }

    def _action(self, i: int, seq: int) -> Action | None:
        data = self._payload(ch.ACTION.topic, seq)
        if data is None:
            return None
        a = self._decode(i, ch.ACTION.topic, codec.decode_json, data)
        try:
            return Action(delta_xyz=np.asarray(a["delta_xyz"], dtype=np.float64).reshape(3),
                          gripper=float(a["gripper"]), delta_yaw=float(a.get("delta_yaw", 0.0)),
                          source=str(a.get("source", "policy")))
        except (KeyError, TypeError, ValueError) as exc:
            raise EpisodeError(f"{self.path}: frame {i}: /action: malformed ({exc})") from exc

    def _image(self, i: int, topic: str, fn, seq: int, size: tuple[int, int]) -> np.ndarray | None:
        data = self._payload(topic, seq)
        if data is None:
            return None
        img = self._decode(i, topic, fn, data)
        if img.shape[:2] != size:
            raise EpisodeError(f"{self.path}: frame {i}: {topic} is {img.shape[1]}x{img.shape[0]}, "
                               f"the calibration says {size[1]}x{size[0]}")
        return img

    def __getitem__(self, i: int) -> Step:
        seq = self._frame_id(i)
        i = i % len(self._frames)
        c = self._common(i, seq)
        self._check_size(i, c["size"])
        rgb = self._image(i, ch.COLOR.topic, codec.decode_color, seq, c["size"])
        depth = self._image(i, ch.DEPTH.topic, codec.decode_depth, seq, c["size"])
        labels = self._image(i, ch.LABELS.topic, codec.decode_mono16, seq, c["size"])
        return Step(index=i, t=c["t"], rgb=rgb, depth=depth, K=c["K"], T_base_camera=c["T_base_camera"],
                    q=c["q"], tcp=c["tcp"], gripper=c["gripper"], h=c["h"],
                    labels=None if labels is None else labels.astype(np.int32), action=c["action"])

    # -- what the policy saw (policy rollouts) ---------------------------------------------
    @property
    def has_policy_view(self) -> bool:
        return any(self._per_step[s.topic] for s in ch.POLICY)

    def frame_times(self) -> np.ndarray:
        """(T,) device time of every frame, s."""
        return np.array([self._time(seq) for seq in self._frames])

    def _frame_index(self) -> dict[int, int]:
        return {seq: i for i, seq in enumerate(self._frames)}

    def policy_steps(self) -> list[PolicyStep]:
        """Every logged policy call on a complete frame, in order (empty for demos)."""
        index = self._frame_index()
        out = []
        for seq in sorted(self._per_step[ch.POLICY_FRAME.topic]):
            i = index.get(seq)
            if i is None:
                continue
            data = self._payload(ch.POLICY_FRAME.topic, seq)
            _, _, T = self._decode(i, ch.POLICY_FRAME.topic, codec.decode_frame, data)
            points = cats = chunk = None
            cloud = self._payload(ch.POLICY_CLOUD.topic, seq)
            if cloud is not None:
                points, cats, _ = self._decode(i, ch.POLICY_CLOUD.topic, codec.decode_point_cloud, cloud)
            poses = self._payload(ch.POLICY_CHUNK.topic, seq)
            if poses is not None:
                chunk = self._decode(i, ch.POLICY_CHUNK.topic, codec.decode_poses, poses)
            t = self._per_step[ch.POLICY_FRAME.topic][seq].log_time * 1e-9
            out.append(PolicyStep(i, t, T, points, cats, chunk))
        return out

    def targets(self) -> tuple[np.ndarray, np.ndarray]:
        """(frame indices (M,), TCP targets (M, 4, 4)) executed after those frames."""
        index = self._frame_index()
        idx, poses = [], []
        for seq in sorted(self._per_step[ch.POLICY_TARGET.topic]):
            i = index.get(seq)
            if i is not None:
                idx.append(i)
                poses.append(self._decode(i, ch.POLICY_TARGET.topic, codec.decode_tcp,
                                          self._payload(ch.POLICY_TARGET.topic, seq)))
        return np.asarray(idx, dtype=np.int64), np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)

    def color_encoded(self, i: int) -> tuple[str, bytes]:
        """(format, bytes) of frame i's compressed colour image, undecoded (for viewers)."""
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

        seq = self._frame_id(i)
        msg = self._decode(i, ch.COLOR.topic, lambda d: codec._parse(CompressedImage, d),
                           self._payload(ch.COLOR.topic, seq))
        return msg.format, msg.data

    def __iter__(self) -> Iterator[Step]:
        for i in range(len(self)):
            yield self[i]

    def _check_size(self, i: int, size: tuple[int, int]) -> None:
        first = self._first_size()
        if size != first:
            raise EpisodeError(f"{self.path}: frame {i}: resolution changed mid-episode from "
                               f"{first[1]}x{first[0]} to {size[1]}x{size[0]}")

    def _first_size(self) -> tuple[int, int]:
        if not hasattr(self, "_size0"):
            _, w, h = self._decode(0, ch.CALIBRATION.topic, codec.decode_calibration,
                                   self._payload(ch.CALIBRATION.topic, self._frames[0]))
            self._size0 = (h, w)
        return self._size0

    # -- fast path -------------------------------------------------------------------------
    def load_arrays(self, rgb: bool = False, labels: bool = True) -> EpisodeArrays:
        """Decode the whole episode into stacked arrays; colour only when asked (it is the slow part)."""
        T = len(self._frames)
        if T == 0:
            raise EpisodeError(f"{self.path}: episode has no complete frames")
        H, W = self._first_size()
        has_labels = labels and bool(self._per_step[ch.LABELS.topic])
        out = {
            "t": np.empty(T), "depth": np.empty((T, H, W), np.float32),
            "labels": np.zeros((T, H, W), np.int32) if has_labels else None,
            "T_base_camera": np.empty((T, 4, 4)), "q": np.empty((T, 6)), "tcp": np.empty((T, 4, 4)),
            "gripper": np.empty(T), "h": np.empty((T, 9)), "action": np.full((T, 4), np.nan),
            "delta_yaw": np.zeros(T), "rgb": np.empty((T, H, W, 3), np.uint8) if rgb else None,
        }
        K0 = None
        for i, seq in enumerate(self._frames):
            c = self._common(i, seq)
            self._check_size(i, c["size"])
            if K0 is None:
                K0 = c["K"]
            elif not np.allclose(c["K"], K0):
                raise EpisodeError(f"{self.path}: frame {i}: camera intrinsics changed mid-episode")
            mm = self._image(i, ch.DEPTH.topic, codec.decode_mono16, seq, (H, W))
            np.multiply(mm, np.float32(0.001), out=out["depth"][i], casting="unsafe")
            if has_labels:
                lab = self._image(i, ch.LABELS.topic, codec.decode_mono16, seq, (H, W))
                if lab is not None:
                    out["labels"][i] = lab
            if rgb:
                out["rgb"][i] = self._image(i, ch.COLOR.topic, codec.decode_color, seq, (H, W))
            out["t"][i] = c["t"]
            out["T_base_camera"][i] = c["T_base_camera"]
            out["q"][i], out["tcp"][i], out["gripper"][i], out["h"][i] = c["q"], c["tcp"], c["gripper"], c["h"]
            a = c["action"]
            if a is not None:
                out["action"][i] = a.as_array()
                out["delta_yaw"][i] = a.delta_yaw
        return EpisodeArrays(K=K0, **out)

    # -- lifetime --------------------------------------------------------------------------
    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> EpisodeReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
