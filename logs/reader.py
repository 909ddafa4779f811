"""Reading field logs: typed samples merged in sensor-time order, robust to truncation and bad chunks.

The reader wraps ``mcap``'s :class:`~mcap.stream_reader.StreamReader` (so a file without a summary, e.g.
one cut by a power failure, is read up to its last complete record) and ``mcap_ros2``'s decoder. Chunks are
broken up one by one so that a chunk whose CRC or compression is bad is skipped, not the file. A channel
whose schema cannot be decoded is skipped with one warning.

Ordering: MCAP files are written in receive (log) time; the reader re-orders to sensor time
(``header.stamp``) with a bounded buffer of ``reorder_window_ns``. Stamps that are older than the buffer
(a backwards clock step) are passed through as they come; the estimator flags them.
"""

from __future__ import annotations

import contextlib
import heapq
import io
import itertools
import os
import struct
import warnings
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol, cast

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import get_chunk_data_stream
from mcap_ros2.decoder import DecoderFactory

from fusion.types import ImuSample
from logs.contract import TYPE_COMPRESSED_IMAGE, TYPE_IMU, TYPE_ODOMETRY, TYPE_TF
from logs.errors import LogFormatError, LogOpenError, LogWarning
from logs.samples import ImageFrame, LogRecord, OdometrySample, normalize_type, to_typed

MCAP_MAGIC = b"\x89MCAP0\r\n"
DEFAULT_REORDER_WINDOW_NS = 2_000_000_000


@dataclass
class ReadStats:
    """What the reader saw; filled while iterating."""

    path: str
    file_bytes: int = 0
    bytes_read: int = 0
    messages: int = 0
    chunks_ok: int = 0
    chunks_bad: int = 0
    truncated: bool = False
    truncation_reason: str = ""
    complete: bool = False
    undecodable: dict[str, str] = field(default_factory=dict)  # topic -> reason
    decode_errors: dict[str, int] = field(default_factory=dict)  # topic -> count of bad messages
    bad_chunk_reasons: list[str] = field(default_factory=list)
    last_log_time_ns: int | None = None
    topic_types: dict[str, str] = field(default_factory=dict)  # (remapped) topic -> type
    recorded_topics: set[str] = field(default_factory=set)  # the channels' topics as recorded (before remapping)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    summary_ok: bool = False  # footer and summary section readable (schemas, channels, chunk index)
    summary_corrupt: bool = False  # damage found after the data section (data itself complete)
    summary_messages: int | None = None  # message count the summary's Statistics record promises
    resyncs: int = 0  # times the reader skipped forward to the next valid chunk after a corrupt record
    bytes_lost: int = 0  # bytes of bad chunks, skipped corrupt regions and a truncated tail
    lost_ranges_ns: list[tuple[int, int]] = field(default_factory=list)  # log-time spans of skipped data
    orphan_messages: int = 0  # messages whose channel definition was lost
    raw_messages: int = 0  # messages found on known channels (before topic filtering and decoding)

    def reset(self) -> None:
        """Forget what a previous pass saw (``path`` and ``file_bytes`` stay)."""
        fresh = ReadStats(self.path, file_bytes=self.file_bytes)
        for name in self.__dataclass_fields__:
            setattr(self, name, getattr(fresh, name))


def parse_remap(items: Iterable[str]) -> dict[str, str]:
    """``["/imu0:=/imu/data_raw", ...]`` -> ``{"/imu0": "/imu/data_raw"}``."""
    out: dict[str, str] = {}
    for item in items:
        if ":=" not in item:
            raise ValueError(f"bad remap {item!r}: expected OLD:=NEW")
        old, new = item.split(":=", 1)
        if not old or not new:
            raise ValueError(f"bad remap {item!r}: expected OLD:=NEW")
        out[old] = new
    return out


def check_mcap(path: str | os.PathLike[str]) -> int:
    """Raise :class:`LogOpenError` unless ``path`` is a non-empty MCAP file; return its size in bytes."""
    p = os.fspath(path)
    if not os.path.exists(p):
        raise LogOpenError("no such file", path=p)
    if os.path.isdir(p):
        raise LogOpenError("is a directory, expected an .mcap file", path=p)
    size = os.path.getsize(p)
    if size == 0:
        raise LogOpenError("empty file (0 bytes)", path=p)
    with open(p, "rb") as f:
        magic = f.read(len(MCAP_MAGIC))
    if magic != MCAP_MAGIC:
        raise LogOpenError("not an MCAP file (bad magic bytes)", path=p)
    return size


# -- record level: parse one record at a file offset, find the next valid chunk, read the summary ---------
_RECORD_TYPES: dict[int, Any] = {
    Opcode.ATTACHMENT: Attachment, Opcode.ATTACHMENT_INDEX: AttachmentIndex, Opcode.CHANNEL: Channel,
    Opcode.CHUNK: Chunk, Opcode.CHUNK_INDEX: ChunkIndex, Opcode.DATA_END: DataEnd, Opcode.FOOTER: Footer,
    Opcode.HEADER: Header, Opcode.MESSAGE_INDEX: MessageIndex, Opcode.METADATA: Metadata,
    Opcode.METADATA_INDEX: MetadataIndex, Opcode.SCHEMA: Schema, Opcode.STATISTICS: Statistics,
    Opcode.SUMMARY_OFFSET: SummaryOffset,
}
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, uncompressed crc, compression length
_MAX_RECORD_BYTES = 1 << 28  # 256 MiB: any non-chunk record longer than this is taken as corrupt
_MAX_CHUNK_BYTES = 1 << 31
_SCAN_BLOCK_BYTES = 1 << 20
_FOOTER_BYTES = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc


class _StrictStream(ReadDataStream):
    """mcap's stream, but a short read is an error (the stock one returns fewer bytes silently)."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


@dataclass(frozen=True, slots=True)
class _Eof:
    reason: str


@dataclass(frozen=True, slots=True)
class _Bad:
    reason: str
    cut: bool = False  # the record runs past the end of the file (truncation, unless data follows)


def _read_record_at(f: Any, pos: int, size: int) -> tuple[Any, int] | _Eof | _Bad:
    """The record at byte ``pos`` and its total length, or why there is none."""
    if pos >= size:
        return _Eof(f"file ends at byte {size} without a footer")
    if pos + _RECORD_HEAD.size > size:
        return _Eof(f"partial record header at byte {pos}")
    f.seek(pos)
    opcode, length = _RECORD_HEAD.unpack(f.read(_RECORD_HEAD.size))
    known = opcode in _RECORD_TYPES or opcode == Opcode.MESSAGE
    if not known and opcode < 0x80:
        return _Bad(f"unknown opcode 0x{opcode:02x}")
    limit = _MAX_CHUNK_BYTES if opcode in (Opcode.CHUNK, Opcode.ATTACHMENT) else _MAX_RECORD_BYTES
    if length > limit:
        return _Bad(f"record length {length} implausible (opcode 0x{opcode:02x})")
    end = pos + _RECORD_HEAD.size + length
    if end > size:
        return _Bad(f"record at byte {pos} (opcode 0x{opcode:02x}, {length} bytes) is cut by the end of the file",
                    cut=True)
    if not known:
        f.seek(end)
        return None, end - pos  # private record types (0x80-0xff) are skipped, as the MCAP spec says
    if opcode == Opcode.MESSAGE_INDEX:
        # the reader walks the chunks themselves; an index body (16 bytes per message) is never used
        f.seek(end)
        return _SKIPPED_INDEX, end - pos
    body = f.read(length)
    try:
        stream = _StrictStream(io.BytesIO(body))
        rec = Message.read(stream, length) if opcode == Opcode.MESSAGE else _RECORD_TYPES[opcode].read(stream)
    except Exception as e:  # EndOfFile, struct.error, UnicodeDecodeError, ...: the record is garbage
        return _Bad(f"{Opcode(opcode).name} record at byte {pos} does not parse ({type(e).__name__})")
    return rec, end - pos


_SKIPPED_INDEX = object()
"""Stands for a Message Index record whose body was not parsed."""
_INNER_HEAD = struct.Struct("<BQ")
_INNER_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


def _chunk_records(chunk: Chunk, offsets: list[int] | None = None) -> list[Any]:
    """The Schema, Channel and Message records of a chunk (decompressed and CRC-checked by mcap's
    ``get_chunk_data_stream``), as ``mcap.stream_reader.breakup_chunk`` returns them; ``offsets`` (when given)
    receives the byte offset of each returned record in the uncompressed chunk (for message indexes).

    Message records, nearly all of a chunk, are unpacked with one ``struct`` call each instead of mcap's
    field-by-field stream reads; Schema and Channel records are parsed by mcap's own record classes. A record
    that runs past the end of the chunk raises ``ValueError`` (the chunk is then skipped as bad).
    """
    stream, n = get_chunk_data_stream(chunk, validate_crc=True)
    data = stream.read(n)
    if len(data) != n:
        raise ValueError("chunk data shorter than its uncompressed size")
    out: list[Any] = []
    pos = 0
    head, msg_head = _INNER_HEAD, _INNER_MESSAGE
    while pos < n:
        if pos + 9 > n:
            raise ValueError(f"partial record header at chunk byte {pos}")
        opcode, length = head.unpack_from(data, pos)
        start, end = pos + 9, pos + 9 + length
        if end > n:
            raise ValueError(f"record at chunk byte {pos} (opcode 0x{opcode:02x}) runs past the chunk end")
        if opcode == Opcode.MESSAGE:
            if length < 22:
                raise ValueError(f"message record at chunk byte {pos} is too short ({length} bytes)")
            cid, seq, log_time, pub_time = msg_head.unpack_from(data, start)
            out.append(Message(channel_id=cid, log_time=log_time, data=data[start + 22:end],
                               publish_time=pub_time, sequence=seq))
            if offsets is not None:
                offsets.append(pos)
        elif opcode in (Opcode.CHANNEL, Opcode.SCHEMA):
            rs = _StrictStream(io.BytesIO(data[start:end]))
            out.append(Channel.read(rs) if opcode == Opcode.CHANNEL else Schema.read(rs))
            if offsets is not None:
                offsets.append(pos)
        pos = end
    return out


def _chunk_header_ok(f: Any, p: int, size: int) -> bool:
    """Cheap test that a consistent Chunk record header starts at byte ``p``."""
    f.seek(p)
    head = f.read(_RECORD_HEAD.size + _CHUNK_HEAD.size)
    if len(head) < _RECORD_HEAD.size + _CHUNK_HEAD.size:
        return False
    opcode, length = _RECORD_HEAD.unpack_from(head)
    if opcode != Opcode.CHUNK or length > _MAX_CHUNK_BYTES or p + _RECORD_HEAD.size + length > size:
        return False
    start, end, usize, _crc, clen = _CHUNK_HEAD.unpack_from(head, _RECORD_HEAD.size)
    if clen > 16 or start > end or usize > _MAX_CHUNK_BYTES * 8:
        return False
    tail = f.read(clen + 8)
    if len(tail) < clen + 8 or tail[:clen] not in (b"", b"zstd", b"lz4"):
        return False
    (data_len,) = struct.unpack_from("<Q", tail, clen)
    return data_len == length - (_CHUNK_HEAD.size + clen + 8)


def _valid_chunk_at(f: Any, p: int, size: int) -> bool:
    if not _chunk_header_ok(f, p, size):
        return False
    got = _read_record_at(f, p, size)
    if not isinstance(got, tuple) or not isinstance(got[0], Chunk):
        return False
    try:
        _chunk_records(got[0])
    except Exception:  # a false candidate: keep scanning
        return False
    return True


def _resync(f: Any, start: int, size: int, chunk_offsets: list[int]) -> int | None:
    """Offset of the next valid chunk at or after ``start`` (summary chunk index first, then a scan)."""
    for off in chunk_offsets:
        if off >= start and _valid_chunk_at(f, off, size):
            return off
    block_start = start
    while block_start < size:
        f.seek(block_start)
        block = f.read(_SCAN_BLOCK_BYTES)
        i = block.find(b"\x06")
        while i >= 0:
            p = block_start + i
            if _valid_chunk_at(f, p, size):
                return p
            i = block.find(b"\x06", i + 1)
        block_start += len(block)
    return None


def _chunk_start_ns(f: Any, p: int) -> int:
    f.seek(p + _RECORD_HEAD.size)
    return int(struct.unpack("<Q", f.read(8))[0])


@dataclass
class _Summary:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    chunk_offsets: list[int]
    message_count: int | None


def _read_summary(f: Any, size: int) -> _Summary | None:
    """Schemas, channels, chunk offsets and message count from an intact footer + summary, else None."""
    tail_len = _FOOTER_BYTES + len(MCAP_MAGIC)
    if size < len(MCAP_MAGIC) + tail_len:
        return None
    f.seek(size - tail_len)
    tail = f.read(tail_len)
    if tail[-len(MCAP_MAGIC):] != MCAP_MAGIC:
        return None
    opcode, length = _RECORD_HEAD.unpack_from(tail)
    if opcode != Opcode.FOOTER or length != 20:
        return None
    summary_start, _offset_start, summary_crc = struct.unpack_from("<QQI", tail, _RECORD_HEAD.size)
    footer_pos = size - tail_len
    if summary_start == 0 or not len(MCAP_MAGIC) <= summary_start < footer_pos:
        return None
    if summary_crc != 0:
        f.seek(summary_start)
        covered = f.read(footer_pos - summary_start) + tail[: _RECORD_HEAD.size + 16]
        if zlib.crc32(covered) != summary_crc:
            return None
    out = _Summary({}, {}, [], None)
    pos = summary_start
    while pos < footer_pos:
        got = _read_record_at(f, pos, footer_pos)
        if not isinstance(got, tuple):
            return None
        rec, n = got
        pos += n
        if isinstance(rec, Schema):
            out.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            out.channels[rec.id] = rec
        elif isinstance(rec, ChunkIndex):
            out.chunk_offsets.append(rec.chunk_start_offset)
        elif isinstance(rec, Statistics):
            out.message_count = rec.message_count
    out.chunk_offsets.sort()
    return out


# -- fast paths for the bulk of a field log: fixed CDR layouts read with struct -------------------------------
# Each is used on a channel only after it gave exactly mcap_ros2's result for that channel's first message.
_IMU_DOUBLES = struct.Struct("<37d")  # orientation 4, covariance 9, angular velocity 3, cov 9, accel 3, cov 9
_HEADER_HEAD = struct.Struct("<iII")  # stamp sec, nanosec, frame_id length (with its NUL)
_U32 = struct.Struct("<I")
_F64 = struct.Struct("<d")
_ODOM_TWIST_X, _ODOM_TWIST_WZ, _ODOM_DOUBLES = 43, 48, 85  # pose 3+4+36 doubles, then twist 3+3+36


def _header(data: bytes) -> tuple[int, str, int] | None:
    """``(stamp ns, frame_id, offset after the header)`` of little-endian CDR bytes, or None."""
    if len(data) < 16 or data[1] != 1:  # encapsulation: 0x0001 = CDR little endian
        return None
    sec, nanosec, n = _HEADER_HEAD.unpack_from(data, 4)
    end = 16 + n
    if n == 0 or end > len(data):
        return None
    return sec * 1_000_000_000 + nanosec, data[16:end - 1].decode(), end


def _string(data: bytes, o: int) -> tuple[str, int] | None:
    """A CDR string at body offset ``o`` (4-aligned after the 4-byte encapsulation): (text, offset after)."""
    o = 4 + ((o - 4 + 3) & ~3)
    if o + 4 > len(data):
        return None
    (n,) = _U32.unpack_from(data, o)
    end = o + 4 + n
    if n == 0 or end > len(data):
        return None
    return data[o + 4:end - 1].decode(), end


def _imu_fields(data: bytes) -> tuple[int, tuple[float, ...]] | None:
    """``(t_ns, doubles)`` of little-endian CDR bytes of a standard ``sensor_msgs/Imu`` (orientation, its
    covariance, angular velocity, ...), or None."""
    if len(data) < 16 or data[1] != 1:
        return None
    sec, nanosec, n = _HEADER_HEAD.unpack_from(data, 4)
    o = 4 + ((12 + n + 7) & ~7)
    if o + _IMU_DOUBLES.size > len(data):
        return None
    return sec * 1_000_000_000 + nanosec, _IMU_DOUBLES.unpack_from(data, o)


def _fast_imu(data: bytes) -> tuple[int, ImuSample] | None:
    """``(t_ns, ImuSample)`` from little-endian CDR bytes of a standard ``sensor_msgs/Imu``, or None."""
    f = _imu_fields(data)
    if f is None:
        return None
    t_ns, v = f
    # ImuSample.__post_init__ makes read-only float arrays of any 3-sequences (the dataclass's generated __init__
    # is typed by the fields, the arrays)
    return t_ns, ImuSample(t_ns, cast(np.ndarray, v[13:16]), cast(np.ndarray, v[25:28]))


class ImuTuple(NamedTuple):
    """An IMU sample as plain floats (``LogReader.records(imu_tuples=True)``): the values of
    :class:`fusion.types.ImuSample` without building its two read-only arrays, for a streaming consumer such as
    ``fusion.estimator.Estimator.feed_imu``."""

    t_ns: int
    gyro_rad_s: tuple[float, float, float]
    accel_m_s2: tuple[float, float, float]


def _fast_imu_tuple(data: bytes) -> tuple[int, ImuTuple] | None:
    """:func:`_fast_imu` as an :class:`ImuTuple`."""
    f = _imu_fields(data)
    if f is None:
        return None
    t_ns, v = f
    return t_ns, ImuTuple(t_ns, (v[13], v[14], v[15]), (v[25], v[26], v[27]))


def _fast_odometry(data: bytes) -> tuple[int, OdometrySample] | None:
    """``(t_ns, OdometrySample)`` from little-endian CDR bytes of a ``nav_msgs/Odometry``, or None."""
    h = _header(data)
    if h is None:
        return None
    t_ns, _frame, o = h
    child = _string(data, o)
    if child is None:
        return None
    o = 4 + ((child[1] - 4 + 7) & ~7)
    if o + 8 * _ODOM_DOUBLES > len(data):
        return None
    vx = _F64.unpack_from(data, o + 8 * _ODOM_TWIST_X)[0]
    wz = _F64.unpack_from(data, o + 8 * _ODOM_TWIST_WZ)[0]
    return t_ns, OdometrySample(t_ns, vx, wz)


def _fast_compressed_image(data: bytes) -> tuple[int, ImageFrame] | None:
    """``(t_ns, ImageFrame)`` from little-endian CDR bytes of a ``sensor_msgs/CompressedImage``, or None."""
    h = _header(data)
    if h is None:
        return None
    t_ns, frame, o = h
    fmt = _string(data, o)
    if fmt is None:
        return None
    o = 4 + ((fmt[1] - 4 + 3) & ~3)
    if o + 4 > len(data):
        return None
    (n,) = _U32.unpack_from(data, o)
    if o + 4 + n > len(data):
        return None
    return t_ns, ImageFrame(t_ns, frame, fmt[0], data[o + 4:o + 4 + n])


_FAST_DECODERS: dict[str, Any] = {TYPE_IMU: _fast_imu, TYPE_ODOMETRY: _fast_odometry,
                                  TYPE_COMPRESSED_IMAGE: _fast_compressed_image}
"""type name -> fast decoder ``(bytes) -> (t_ns, typed value) | None`` (checked per channel, see ``_same``)."""


def _same(a: Any, b: Any) -> bool:
    """The fast decoder's typed value equals the generic one (arrays compared bytewise)."""
    if isinstance(a, ImuTuple):
        return (isinstance(b, ImuSample) and np.array(a.gyro_rad_s).tobytes() == b.gyro_rad_s.tobytes()
                and np.array(a.accel_m_s2).tobytes() == b.accel_m_s2.tobytes())
    if isinstance(a, ImuSample):
        return (isinstance(b, ImuSample) and a.gyro_rad_s.tobytes() == b.gyro_rad_s.tobytes()
                and a.accel_m_s2.tobytes() == b.accel_m_s2.tobytes())
    return type(a) is type(b) and bool(a == b)


class RawCopier(Protocol):
    """Receives a log as :meth:`LogReader.iter_raw` reads it (see its ``copy_to``)."""

    def chunk(self, chunk: Chunk, records: list[Any], offsets: list[int], channels: dict[int, Channel],
              schemas: dict[int, Schema], remap: dict[str, str]) -> bool:
        """Take a whole good chunk (``records`` parsed from it, ``offsets`` their byte offsets in it; the
        channels and schemas known so far, its own included); False: send its messages one by one."""
        ...

    def message(self, item: tuple[str, str, Message, Schema | None]) -> None:
        """One ``(topic, type_name, message, schema)`` of any topic."""
        ...


class LogReader:
    """Iterate the messages of one MCAP field log.

    Parameters
    ----------
    path : the ``.mcap`` file.
    remap : recorded topic -> contract topic (``{"/imu0": "/imu/data_raw"}``).
    reorder_window_ns : sensor-time re-ordering buffer (ns).

    ``stats`` is filled as records are read; warnings are issued as :class:`LogWarning`.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        remap: dict[str, str] | None = None,
        reorder_window_ns: int = DEFAULT_REORDER_WINDOW_NS,
    ) -> None:
        self.path = os.fspath(path)
        self.remap = dict(remap or {})
        self.reorder_window_ns = int(reorder_window_ns)
        self.stats = ReadStats(self.path, file_bytes=check_mcap(self.path))

    # -- raw level -----------------------------------------------------------------------------------
    def _warn(self, msg: str) -> None:
        warnings.warn(LogWarning(f"{self.path}: {msg}"), stacklevel=3)

    def iter_raw(self, topics: set[str] | None = None, *,
                 copy_to: RawCopier | None = None) -> Iterator[tuple[str, str, Message, Schema | None]]:
        """Yield ``(topic, type_name, message, schema)`` in file order (topics after remapping).

        ``copy_to`` receives the whole input in the same pass (e.g. to copy it into another log): each good chunk
        is offered whole to ``copy_to.chunk(...)``; when that returns False (or outside chunks), every message
        on a known channel of every topic goes to ``copy_to.message(item)``.

        Recovery rules (each counted in :attr:`stats` and reported by one :class:`LogWarning`):

        * a chunk that does not decompress or fails its CRC is skipped, the next record is read;
        * a record that does not parse (bad opcode or length) makes the reader search forward for the
          next valid chunk (from the summary's chunk index when the footer is intact, else by scanning
          for a chunk record whose header is consistent and whose contents decompress and pass the CRC);
        * a file that ends without a footer, or in the middle of a record, is truncated: every complete
          record before the cut is returned;
        * schemas and channels are also taken from the summary section, so messages survive the loss of
          the chunk that first defined their channel.
        """
        st = self.stats
        st.reset()
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        size = st.file_bytes
        with open(self.path, "rb") as f:
            summary = _read_summary(f, size)
            st.summary_ok = summary is not None
            chunk_offsets: list[int] = []
            if summary is not None:
                schemas.update(summary.schemas)
                channels.update(summary.channels)
                chunk_offsets = summary.chunk_offsets
                st.summary_messages = summary.message_count
                for chan in channels.values():
                    self._note_channel(chan, schemas)
            pos = len(MCAP_MAGIC)
            data_end_seen = False
            orphan_warned = False
            while True:
                rec_or_err = _read_record_at(f, pos, size)
                if isinstance(rec_or_err, _Eof):
                    st.truncated = True
                    st.truncation_reason = rec_or_err.reason
                    st.bytes_lost += 0 if data_end_seen else size - pos
                    break
                if isinstance(rec_or_err, _Bad):
                    if data_end_seen:
                        # damage after the data section: every message is in; only the index is lost
                        st.summary_corrupt = True
                        st.truncated = rec_or_err.cut
                        st.truncation_reason = f"summary section damaged ({rec_or_err.reason}); all data present"
                        break
                    nxt = _resync(f, pos + 1, size, chunk_offsets)
                    if nxt is None:
                        st.truncated = True
                        st.truncation_reason = (rec_or_err.reason if rec_or_err.cut
                                                else f"corrupt record at byte {pos}: {rec_or_err.reason}")
                        st.bytes_lost += size - pos
                        break
                    st.resyncs += 1
                    st.bytes_lost += nxt - pos
                    msg = (f"corrupt record at byte {pos} ({rec_or_err.reason}); skipped {nxt - pos} bytes "
                           f"to the next valid chunk at byte {nxt}")
                    st.bad_chunk_reasons.append(msg)
                    last = st.last_log_time_ns
                    st.lost_ranges_ns.append((last if last is not None else 0, _chunk_start_ns(f, nxt)))
                    self._warn(msg)
                    pos = nxt
                    continue
                rec, nbytes = rec_or_err
                rec_pos, pos = pos, pos + nbytes
                st.bytes_read = pos
                copied = False
                if isinstance(rec, Chunk):
                    try:
                        offsets: list[int] = []
                        inner: list[Any] = _chunk_records(rec, offsets)
                    except Exception as e:  # zstd/lz4/CRC/struct errors all mean: this chunk is unusable
                        st.chunks_bad += 1
                        st.bytes_lost += nbytes
                        st.lost_ranges_ns.append((rec.message_start_time, rec.message_end_time))
                        reason = (f"chunk at byte {rec_pos} (log time {rec.message_start_time / 1e9:.3f}-"
                                  f"{rec.message_end_time / 1e9:.3f} s) skipped: {type(e).__name__}: {e}")
                        st.bad_chunk_reasons.append(reason)
                        self._warn(reason)
                        continue
                    st.chunks_ok += 1
                    records: list[Any] = inner
                    if copy_to is not None:
                        for r in inner:  # the chunk's own definitions, before it is offered
                            if isinstance(r, Schema):
                                schemas[r.id] = r
                            elif isinstance(r, Channel):
                                channels[r.id] = r
                                self._note_channel(r, schemas)
                        copied = copy_to.chunk(rec, inner, offsets, channels, schemas, self.remap)
                else:
                    records = [rec]
                for r in records:
                    if isinstance(r, Schema):
                        schemas[r.id] = r
                    elif isinstance(r, Channel):
                        channels[r.id] = r
                        self._note_channel(r, schemas)
                    elif isinstance(r, Message):
                        ch = channels.get(r.channel_id)
                        if ch is None:
                            st.orphan_messages += 1
                            if not orphan_warned:
                                orphan_warned = True
                                self._warn(f"message at log time {r.log_time / 1e9:.3f} s on channel {r.channel_id} "
                                           "whose definition was lost; such messages are skipped and counted")
                            continue
                        topic = self.remap.get(ch.topic, ch.topic)
                        st.last_log_time_ns = r.log_time
                        st.raw_messages += 1
                        if copy_to is not None and not copied:
                            sch = schemas.get(ch.schema_id)
                            copy_to.message((topic, normalize_type(sch.name) if sch else "", r, sch))
                        if topics is not None and topic not in topics:
                            continue
                        sch = schemas.get(ch.schema_id)
                        yield topic, (normalize_type(sch.name) if sch else ""), r, sch
                    elif isinstance(r, Metadata):
                        st.metadata[r.name] = dict(r.metadata)
                    elif isinstance(r, DataEnd):
                        data_end_seen = True
                    elif isinstance(r, Footer):
                        st.complete = True
                if isinstance(rec, Footer):
                    f.seek(pos)
                    if f.read(len(MCAP_MAGIC) + 1) != MCAP_MAGIC:  # cut (or extended) after the footer
                        self._warn(f"the file does not end with the MCAP end marker after its footer (byte {pos} of "
                                   f"{size}): cut or appended to after it was written; every record was read")
                    break
        if st.truncated:
            last_s = f"{st.last_log_time_ns / 1e9:.3f} s" if st.last_log_time_ns is not None else "start"
            self._warn(
                f"truncated or corrupt after {st.bytes_read} of {st.file_bytes} bytes "
                f"({st.truncation_reason}); recovered {st.chunks_ok} complete chunks up to log time {last_s}"
            )

    def _note_channel(self, ch: Channel, schemas: dict[int, Schema]) -> None:
        sch = schemas.get(ch.schema_id)
        self.stats.recorded_topics.add(ch.topic)
        topic = self.remap.get(ch.topic, ch.topic)
        if topic not in self.stats.topic_types or sch is not None:
            self.stats.topic_types[topic] = normalize_type(sch.name) if sch else ""

    # -- decoded level -------------------------------------------------------------------------------
    def _decoded(self, topics: set[str] | None, imu_tuples: bool = False) -> Iterator[LogRecord]:
        fast_decoders = dict(_FAST_DECODERS)
        if imu_tuples and TYPE_IMU in fast_decoders:
            fast_decoders[TYPE_IMU] = _fast_imu_tuple
        factory = DecoderFactory()
        decoders: dict[int, Any] = {}
        fast: dict[int, bool] = {}  # channel -> its struct-based decoder agrees with mcap_ros2's
        dead: set[int] = set()
        st = self.stats
        for topic, type_name, msg, schema in self.iter_raw(topics):
            cid = msg.channel_id
            if cid in dead:
                continue
            dec = decoders.get(cid)
            if dec is None:
                noise = io.StringIO()
                try:
                    with contextlib.redirect_stderr(noise):  # mcap_ros2's schema parser prints to stderr
                        dec = factory.decoder_for("cdr", schema) if schema is not None else None
                except Exception as e:  # mcap_ros2 raises several types for unparsable schemas
                    dec = None
                    said = " ".join(noise.getvalue().split())
                    reason = f"{type(e).__name__}: {e}" + (f" [{said}]" if said else "")
                else:
                    reason = "no ros2msg/cdr decoder for this channel"
                if dec is None:
                    dead.add(cid)
                    st.undecodable[topic] = reason
                    self._warn(f"topic {topic} ({type_name}): cannot decode, skipped ({reason})")
                    continue
                decoders[cid] = dec
            try:
                fast_ok = fast.get(cid)
                got = fast_decoders[type_name](msg.data) if fast_ok else None
                if got is not None:
                    t_ns, value = got
                else:
                    decoded = dec(msg.data)
                    if type_name == TYPE_TF:  # (rare) a dropped transform is said with the file and topic
                        with warnings.catch_warnings(record=True) as dropped:
                            warnings.simplefilter("always", LogWarning)
                            t_ns, value = to_typed(type_name, decoded, msg.log_time)
                        for w in dropped:
                            self._warn(f"topic {topic}: {w.message}")
                    else:
                        t_ns, value = to_typed(type_name, decoded, msg.log_time)
                    if fast_ok is None:
                        # use a fast path on this channel only if it gives exactly the generic result
                        fd = fast_decoders.get(type_name)
                        alt = fd(msg.data) if fd is not None else None
                        fast[cid] = alt is not None and alt[0] == t_ns and _same(alt[1], value)
            except Exception as e:  # a single corrupt message: count it, keep going
                n = st.decode_errors.get(topic, 0)
                st.decode_errors[topic] = n + 1
                if n == 0:
                    self._warn(f"topic {topic}: undecodable message at log time {msg.log_time / 1e9:.3f} s "
                               f"({type(e).__name__}: {e}); further ones counted silently in stats")
                continue
            if imu_tuples and isinstance(value, ImuSample):  # a message the fast path did not read
                value = ImuTuple(t_ns, tuple(value.gyro_rad_s.tolist()), tuple(value.accel_m_s2.tolist()))
            st.messages += 1
            yield LogRecord(t_ns, msg.log_time, topic, type_name, value)

    def records(
        self,
        topics: Iterable[str] | None = None,
        *,
        start_ns: int | None = None,
        end_ns: int | None = None,
        sensor_order: bool = True,
        imu_tuples: bool = False,
    ) -> Iterator[LogRecord]:
        """Typed records, filtered by (remapped) topic and sensor-time window ``[start_ns, end_ns)``,
        merged in sensor-time order unless ``sensor_order`` is False (then file order). ``imu_tuples``: IMU
        values as :class:`ImuTuple` (plain floats) instead of :class:`fusion.types.ImuSample`."""
        tset = set(topics) if topics is not None else None

        def in_window(r: LogRecord) -> bool:
            return (start_ns is None or r.t_ns >= start_ns) and (end_ns is None or r.t_ns < end_ns)

        if not sensor_order:
            yield from (r for r in self._decoded(tset, imu_tuples) if in_window(r))
            return
        heap: list[tuple[int, int, LogRecord]] = []
        counter = itertools.count()
        watermark: int | None = None
        for r in self._decoded(tset, imu_tuples):
            watermark = r.t_ns if watermark is None else max(watermark, r.t_ns)
            heapq.heappush(heap, (r.t_ns, next(counter), r))
            while heap and heap[0][0] <= watermark - self.reorder_window_ns:
                out = heapq.heappop(heap)[2]
                if in_window(out):
                    yield out
        while heap:
            out = heapq.heappop(heap)[2]
            if in_window(out):
                yield out


def read_records(path: str | os.PathLike[str], topics: Iterable[str] | None = None, **kw: Any) -> list[LogRecord]:
    """Convenience: all records of ``topics`` as a list (sensor-time order)."""
    remap = kw.pop("remap", None)
    return list(LogReader(path, remap=remap).records(topics, **kw))


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """MCAP metadata records of a file (e.g. ``fieldroll.config``)."""
    rd = LogReader(path)
    for _ in rd.iter_raw(topics=set()):
        pass
    return rd.stats.metadata


def topic_summary(path: str | os.PathLike[str], remap: dict[str, str] | None = None) -> dict[str, tuple[str, int]]:
    """``topic -> (type, message count)`` without decoding."""
    rd = LogReader(path, remap=remap)
    counts: dict[str, int] = {}
    for topic, _t, _m, _s in rd.iter_raw():
        counts[topic] = counts.get(topic, 0) + 1
    return {t: (rd.stats.topic_types.get(t, ""), counts.get(t, 0)) for t in rd.stats.topic_types}


def remap_hint(topic: str, topic_types: dict[str, str], type_name: str, remap: dict[str, str] | None = None) -> str:
    """The end of a "topic has no samples" error: the log's other topics of ``type_name`` (``topic_types`` as in
    :attr:`ReadStats.topic_types`) as the ``--remap`` that would use them, e.g. ``"; the log's
    sensor_msgs/msg/Imu topic is /imu0: use --remap /imu0:=/imu/data_raw"``, else the generic advice.
    ``remap``: the ``--remap`` already given (``topic_types`` then has the renamed topics); a remap applies to the
    log's own names, so the hint names the log's topic and the remap it replaces."""
    others = sorted(t for t, ty in topic_types.items() if ty == type_name and t != topic)
    if not others:
        seen = ", ".join(sorted(topic_types)) or "none"
        return f" (topics in the log: {seen}; none is a {type_name}); use --remap OLD:=NEW"
    source = {new: old for old, new in (remap or {}).items()}
    shown = [f"{source[t]} (renamed {t})" if t in source else t for t in others]
    which = f"topic is {shown[0]}" if len(shown) == 1 else f"topics are {', '.join(shown)}"
    first = source.get(others[0], others[0])
    instead = f" instead of --remap {first}:={others[0]}" if others[0] in source else ""
    return f"; the log's {type_name} {which}: use --remap {first}:={topic}{instead}"


def require_topic(path: str, topic: str, present: dict[str, Any]) -> None:
    """Raise a one-line :class:`LogFormatError` when a required topic is absent."""
    if topic not in present:
        raise LogFormatError(f"required topic missing (present: {', '.join(sorted(present)) or 'none'}); "
                             "use --remap OLD:=NEW", path=path, topic=topic)
