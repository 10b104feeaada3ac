"""A tolerant, indexing MCAP scanner: the one read path for complete and crash-cut files.

mcap's own readers either need the summary (seeking) or stop with an exception somewhere in
a cut record (streaming). Recovery needs to know exactly which chunks are complete, and the
training loader wants random access without re-parsing, so this walks the records once,
verifies each chunk's CRC, and keeps a (chunk, offset) reference per message. Record layouts
follow the MCAP specification; small records are parsed with the mcap library's classes.
"""

from __future__ import annotations

import mmap
import struct
import zlib
from collections import OrderedDict
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Footer, Header, Metadata, Schema
from sgdapp.drivers.interfaces import SgdappError

MAGIC = b"\x89MCAP0\r\n"
_U64 = struct.Struct("<Q")
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQI")


class McapFormatError(SgdappError, ValueError):
    """The file is not MCAP, or a record in it is malformed."""


class _DamagedChunkError(McapFormatError):
    """A chunk whose record framing is intact but whose content is not (CRC, compression)."""


@dataclass(frozen=True)
class MessageRef:
    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    chunk: int  # index into Scan.chunks, -1 for a message outside any chunk
    start: int  # payload offset inside the chunk's uncompressed records (or the file)
    end: int


@dataclass(frozen=True)
class ChunkRef:
    offset: int  # file offset of the record
    data_start: int  # file offset of the compressed records
    data_len: int
    compression: str
    uncompressed_size: int
    crc: int


@dataclass(frozen=True)
class Damage:
    """Bytes the scan could not use: a chunk that fails its check, or a stretch it skipped."""

    start: int  # file offset
    end: int
    reason: str


@dataclass
class Scan:
    """Everything found in a file, in file order, up to its last intact record."""

    path: Path
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[MessageRef] = field(default_factory=list)
    chunks: list[ChunkRef] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    complete: bool = False  # footer and closing magic present
    intact_bytes: int = 0  # file offset after the last intact record
    problem: str | None = None  # why the scan stopped early, when it did
    damaged: list[Damage] = field(default_factory=list)
    """Damage the scan stepped over (its messages are missing); empty in a sound file."""

    def topic_channels(self) -> dict[str, Channel]:
        return {c.topic: c for c in self.channels.values()}


def _decompress(raw: bytes | memoryview, compression: str, size: int) -> bytes:
    if compression == "":
        return bytes(raw)
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(raw, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(raw)
    raise McapFormatError(f"unsupported chunk compression {compression!r}")


def _small_record(cls, body: bytes):
    return cls.read(ReadDataStream(BytesIO(body)))


class McapFile:
    """An open MCAP file: the scan plus payload access with a small decompressed-chunk cache."""

    def __init__(self, path: str | Path, cache_bytes: int = 256 << 20, verify_crc: bool = True) -> None:
        """verify_crc: check each chunk's CRC (the scan decompresses every chunk anyway; the check
        costs the reader about a fifth of its frames/s, benchmarks/recorder.py --read). A chunk that fails it
        is stepped over and listed in `scan.damaged`, so a damaged byte never reads as data."""
        self.path = Path(path)
        try:
            self._fh = open(self.path, "rb")  # noqa: SIM115 - held open for the mmap; closed in close()
        except OSError as exc:
            raise McapFormatError(f"{self.path}: cannot open: {exc.strerror}") from exc
        size = self.path.stat().st_size
        self._mm = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
        self._cache: OrderedDict[int, bytes] = OrderedDict()
        self._cache_bytes = cache_bytes
        self._cached = 0
        self._verify_crc = verify_crc
        try:
            self.scan = self._scan()
        except BaseException:
            self.close()
            raise

    # -- payload access ------------------------------------------------------------------
    def chunk_data(self, index: int) -> bytes:
        data = self._cache.get(index)
        if data is not None:
            self._cache.move_to_end(index)
            return data
        c = self.scan.chunks[index]
        data = _decompress(self._mm[c.data_start:c.data_start + c.data_len], c.compression,
                           c.uncompressed_size)
        self._remember(index, data)
        return data

    def _remember(self, index: int, data: bytes) -> None:
        """Keep decompressed chunks up to cache_bytes (a whole 10 Hz demo fits), oldest out first."""
        self._cache[index] = data
        self._cached += len(data)
        while self._cached > self._cache_bytes and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cached -= len(old)

    def payload(self, ref: MessageRef) -> bytes:
        if ref.chunk < 0:
            return bytes(self._mm[ref.start:ref.end])
        return self.chunk_data(ref.chunk)[ref.start:ref.end]

    def close(self) -> None:
        if isinstance(self._mm, mmap.mmap):
            self._mm.close()
        self._fh.close()

    def __enter__(self) -> McapFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- scanning ------------------------------------------------------------------------
    def _scan(self) -> Scan:
        mm, n = self._mm, len(self._mm)
        s = Scan(path=self.path)
        if n < len(MAGIC) or mm[: len(MAGIC)] != MAGIC:
            raise McapFormatError(f"{self.path}: not an MCAP file (bad magic)")
        pos = len(MAGIC)
        s.intact_bytes = pos
        resume: list[int] | None = None  # chunk offsets from the summary, read once if needed
        while pos < n:
            if pos + 9 > n:
                problem = f"cut inside a record header at byte {pos}"
            else:
                opcode, length = _REC.unpack_from(mm, pos)
                body_start, body_end = pos + 9, pos + 9 + length
                problem = None
                if body_end > n:
                    problem = f"cut inside a record (opcode 0x{opcode:02x}) at byte {pos}"
                else:
                    try:
                        done = self._record(s, opcode, body_start, body_end, pos)
                    except _DamagedChunkError as exc:  # framing intact: step over it, keep what follows
                        s.damaged.append(Damage(pos, body_end, f"chunk at byte {pos}: {exc}"))
                        done = False
                    except McapFormatError as exc:
                        problem = f"bad record at byte {pos}: {exc}"
                    except Exception as exc:  # a malformed small record
                        problem = f"bad record (opcode 0x{opcode:02x}) at byte {pos}: {exc}"
            if problem is not None:
                # A file with its footer was closed properly, so a broken record inside it is damage,
                # not a crash: its summary says where the later chunks start.
                if resume is None:
                    resume = self._summary_chunk_offsets()
                after = [o for o in resume if o > pos]
                if not after:
                    s.problem = problem
                    break
                s.damaged.append(Damage(pos, after[0], problem))
                pos = after[0]
                continue
            pos = body_end
            s.intact_bytes = pos
            if done:
                s.complete = mm[pos:pos + len(MAGIC)] == MAGIC
                if not s.complete:
                    s.problem = "footer without closing magic"
                break
        if not s.complete and s.problem is None:
            s.problem = "file ends without a footer (recording was cut off)"
        return s

    def _summary_chunk_offsets(self) -> list[int]:
        """Chunk start offsets from the summary's chunk indexes, for a file that ends in a sound
        footer and closing magic; [] otherwise (a crash-cut file has no summary)."""
        mm, n = self._mm, len(self._mm)
        foot = n - len(MAGIC) - 9 - 20
        if foot < len(MAGIC) or mm[n - len(MAGIC):] != MAGIC:
            return []
        opcode, length = _REC.unpack_from(mm, foot)
        if opcode != Opcode.FOOTER or length != 20:
            return []
        (summary_start,) = _U64.unpack_from(mm, foot + 9)
        offsets: list[int] = []
        pos = summary_start
        if not len(MAGIC) <= pos < foot:
            return []
        while pos + 9 <= foot:
            opcode, length = _REC.unpack_from(mm, pos)
            end = pos + 9 + length
            if end > foot:
                break
            if opcode == Opcode.CHUNK_INDEX and length >= 24:
                (offset,) = _U64.unpack_from(mm, pos + 9 + 16)  # after message start and end times
                if len(MAGIC) <= offset < summary_start:
                    offsets.append(offset)
            pos = end
        return sorted(set(offsets))

    def _record(self, s: Scan, opcode: int, a: int, b: int, rec_pos: int) -> bool:
        mm = self._mm
        if opcode == Opcode.HEADER:
            s.header = _small_record(Header, bytes(mm[a:b]))
        elif opcode == Opcode.SCHEMA:
            sc = _small_record(Schema, bytes(mm[a:b]))
            s.schemas.setdefault(sc.id, sc)
        elif opcode == Opcode.CHANNEL:
            c = _small_record(Channel, bytes(mm[a:b]))
            s.channels.setdefault(c.id, c)
        elif opcode == Opcode.MESSAGE:
            cid, seq, lt, pt = _MSG.unpack_from(mm, a)
            s.messages.append(MessageRef(cid, seq, lt, pt, -1, a + _MSG.size, b))
        elif opcode == Opcode.METADATA:
            s.metadata.append(_small_record(Metadata, bytes(mm[a:b])))
        elif opcode == Opcode.CHUNK:
            try:
                self._chunk(s, a, b, rec_pos)
            except _DamagedChunkError:
                raise
            except Exception as exc:  # a damaged chunk header (its compression name, its lengths)
                raise _DamagedChunkError(f"malformed ({exc})") from exc
        elif opcode == Opcode.FOOTER:
            _small_record(Footer, bytes(mm[a:b]))
            return True
        # data end, indexes, statistics, summary offsets, attachments: not needed to read
        return False

    def _chunk(self, s: Scan, a: int, b: int, rec_pos: int) -> None:
        mm = self._mm
        _start, _end, usize, crc = _CHUNK_HEAD.unpack_from(mm, a)
        p = a + _CHUNK_HEAD.size
        (clen,) = struct.unpack_from("<I", mm, p)
        compression = bytes(mm[p + 4:p + 4 + clen]).decode()
        p += 4 + clen
        (rlen,) = _U64.unpack_from(mm, p)
        p += 8
        if p + rlen > b:
            raise _DamagedChunkError("its records overrun it")
        ref = ChunkRef(rec_pos, p, rlen, compression, usize, crc)
        try:
            data = _decompress(mm[p:p + rlen], compression, usize)
        except McapFormatError:
            raise
        except Exception as exc:  # zstd/lz4 errors on damaged bytes
            raise _DamagedChunkError(f"does not decompress ({exc})") from exc
        if len(data) != usize:
            raise _DamagedChunkError(f"decompressed to {len(data)} bytes, expected {usize}")
        if self._verify_crc and crc and zlib.crc32(data) != crc:
            raise _DamagedChunkError("CRC mismatch")
        index = len(s.chunks)
        refs: list[MessageRef] = []
        q, m = 0, len(data)
        while q < m:
            if q + 9 > m:
                raise _DamagedChunkError("ends inside a record")
            op, ln = _REC.unpack_from(data, q)
            qa, qb = q + 9, q + 9 + ln
            if qb > m:
                raise _DamagedChunkError("a record overruns its chunk")
            if op == Opcode.MESSAGE:
                cid, seq, lt, pt = _MSG.unpack_from(data, qa)
                refs.append(MessageRef(cid, seq, lt, pt, index, qa + _MSG.size, qb))
            elif op == Opcode.SCHEMA:
                sc = _small_record(Schema, data[qa:qb])
                s.schemas.setdefault(sc.id, sc)
            elif op == Opcode.CHANNEL:
                c = _small_record(Channel, data[qa:qb])
                s.channels.setdefault(c.id, c)
            q = qb
        # Only a fully verified chunk is added, so a cut chunk contributes nothing half-read.
        s.chunks.append(ref)
        s.messages.extend(refs)
        self._remember(index, data)
