"""Writing field logs: ROS 2 messages (``ros2msg`` schemas, ``cdr``) in MCAP with zstd chunks.

:class:`LogWriter` is a context manager. It writes to ``OUT.mcap.tmp-<pid>`` and renames to ``OUT.mcap`` only
when the block exits without an exception, so an interrupted run leaves either no output or a complete one.
Chunks are closed at least every ``flush_interval_ns`` of log time (default 1 s), so a power cut while
recording loses at most about a second.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Sequence
from types import TracebackType
from typing import Any

import numpy as np
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, ChunkIndex, Message, MessageIndex, Schema
from mcap.writer import CompressionType
from mcap_ros2.writer import Writer as Ros2Writer

from logs import contract as c
from logs.abort import abort_requested
from logs.errors import LogOpenError, LogWriteError

DEFAULT_CHUNK_BYTES = 512 * 1024
DEFAULT_FLUSH_INTERVAL_NS = 1_000_000_000


_MSG_HEAD = struct.Struct("<BQHIQQ")
"""MCAP Message record head: opcode, record length, channel id, sequence, log time, publish time."""
_MSG_FIXED_BYTES = 2 + 4 + 8 + 8  # the record body before the message data


class _FastMessages:
    """Adds messages to the open chunk of an ``mcap.writer.Writer`` with one ``struct`` call each.

    It does what ``Writer.add_message`` and ``ChunkBuilder.add_message`` (mcap 1.6) do per message: update the
    statistics, the chunk's time range and message index, append the Message record, close the chunk when it
    exceeds the chunk size; at about a fifth of their Python cost (they build a ``Message`` dataclass and write
    each field separately). The output is byte for byte that of ``add_message`` (tested in tests/test_logs.py).
    It reaches into the Writer's private state, so it is used only when that state looks as expected
    (:meth:`attach` returns None otherwise and the writer keeps calling ``add_message``).
    """

    __slots__ = ("_stats", "_chunk", "_chunk_size", "_finalize")

    def __init__(self, stats: Any, chunk: Any, chunk_size: int, finalize: Any) -> None:
        self._stats, self._chunk, self._chunk_size, self._finalize = stats, chunk, chunk_size, finalize

    @staticmethod
    def attach(mw: Any) -> _FastMessages | None:
        stats = getattr(mw, "_Writer__statistics", None)
        chunk = getattr(mw, "_Writer__chunk_builder", None)
        size = getattr(mw, "_Writer__chunk_size", None)
        finalize = getattr(mw, "_Writer__finalize_chunk", None)
        needed_chunk = ("message_indices", "record_writer", "num_messages", "message_start_time", "message_end_time")
        needed_stats = ("message_count", "message_start_time", "message_end_time", "channel_message_counts")
        if (chunk is None or stats is None or not isinstance(size, int) or finalize is None
                or not all(hasattr(chunk, a) for a in needed_chunk) or not all(hasattr(stats, a) for a in needed_stats)
                or not hasattr(chunk.record_writer, "_buffer")):
            return None
        return _FastMessages(stats, chunk, size, finalize)

    def add(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        st = self._stats
        if st.message_count == 0:
            st.message_start_time = log_time
        elif log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        cb = self._chunk
        if cb.num_messages == 0:
            cb.message_start_time = log_time
        elif log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        buf = cb.record_writer._buffer  # replaced by a new BytesIO whenever the chunk is closed
        idx = cb.message_indices.get(channel_id)
        if not idx:
            idx = cb.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        pos = buf.tell()
        idx.records.append((log_time, pos))
        cb.num_messages += 1
        buf.write(_MSG_HEAD.pack(Opcode.MESSAGE, _MSG_FIXED_BYTES + len(data), channel_id, sequence, log_time,
                                 publish_time))
        buf.write(data)
        if buf.tell() > self._chunk_size:  # as Writer.__maybe_finalize_chunk
            self._finalize()


_CDR_LE = b"\x00\x01\x00\x00"  # CDR encapsulation header: plain CDR, little endian


def _cdr_header(t_ns: int, frame_id: str) -> bytes:
    """Encapsulation + ``std_msgs/Header`` in CDR, padded so that a float64 can follow (8-byte alignment
    counted after the encapsulation header, as mcap_ros2 does)."""
    st = c.ns_to_stamp(t_ns)
    fid = frame_id.encode() + b"\x00"
    body = struct.pack("<iII", int(st["sec"]), int(st["nanosec"]), len(fid)) + fid
    return _CDR_LE + body + b"\x00" * (-len(body) % 8)


_VECTOR3_STRUCTS: dict[str, tuple[struct.Struct, bytes]] = {}


def _vector3_struct(frame_id: str) -> tuple[struct.Struct, bytes]:
    """One ``struct`` for a whole ``Vector3Stamped`` with this frame id (stamp, frame id, padding, x y z)."""
    got = _VECTOR3_STRUCTS.get(frame_id)
    if got is None:
        fid = frame_id.encode() + b"\x00"
        pad = -(12 + len(fid)) % 8
        got = _VECTOR3_STRUCTS[frame_id] = (struct.Struct(f"<4siII{len(fid)}s{pad}x3d"), fid)
    return got


def encode_vector3_stamped(t_ns: int, frame_id: str, xyz: Sequence[float]) -> bytes:
    """CDR bytes of a ``geometry_msgs/Vector3Stamped`` (the same bytes as mcap_ros2's dynamic encoder,
    about 20x faster; tested in tests/test_replay.py)."""
    st, fid = _vector3_struct(frame_id)
    sec, nanosec = divmod(int(t_ns), 1_000_000_000)
    return st.pack(_CDR_LE, sec, nanosec, len(fid), fid, float(xyz[0]), float(xyz[1]), float(xyz[2]))


def encode_imu(t_ns: int, frame_id: str, orientation_xyzw: Sequence[float], orientation_cov: Sequence[float],
               gyro_rad_s: Sequence[float], gyro_cov: Sequence[float], accel_m_s2: Sequence[float],
               accel_cov: Sequence[float]) -> bytes:
    """CDR bytes of a ``sensor_msgs/Imu`` (fixed-size arrays: 4 + 9 + 3 + 9 + 3 + 9 float64 after the header)."""
    vals = [*orientation_xyzw, *orientation_cov, *gyro_rad_s, *gyro_cov, *accel_m_s2, *accel_cov]
    if len(vals) != 37:
        raise ValueError(f"sensor_msgs/Imu at t={t_ns} ns: {len(vals)} floats, expected 37")
    return _cdr_header(t_ns, frame_id) + struct.pack("<37d", *map(float, vals))


def _cdr_string(buf: bytearray, text: str) -> None:
    """Append a CDR string (4-aligned uint32 length including the NUL, bytes, NUL) to ``buf`` (the body after
    the encapsulation header, so alignment is ``len(buf)``)."""
    buf += b"\x00" * (-len(buf) % 4)
    b = text.encode()
    buf += struct.pack("<I", len(b) + 1)
    buf += b
    buf += b"\x00"


def encode_diagnostic_array(t_ns: int, frame_id: str,
                            statuses: Sequence[tuple[int, str, str, str, Sequence[tuple[str, str]]]]) -> bytes:
    """CDR bytes of a ``diagnostic_msgs/DiagnosticArray`` of ``(level, name, message, hardware_id, [(key,
    value)])`` statuses (the same bytes as mcap_ros2's dynamic encoder; tested in tests/test_replay.py)."""
    st = c.ns_to_stamp(t_ns)
    buf = bytearray(struct.pack("<iI", int(st["sec"]), int(st["nanosec"])))
    _cdr_string(buf, frame_id)
    buf += b"\x00" * (-len(buf) % 4)
    buf += struct.pack("<I", len(statuses))
    for level, name, message, hardware_id, values in statuses:
        buf += struct.pack("<B", int(level) & 0xFF)
        _cdr_string(buf, name)
        _cdr_string(buf, message)
        _cdr_string(buf, hardware_id)
        buf += b"\x00" * (-len(buf) % 4)
        buf += struct.pack("<I", len(values))
        for k, v in values:
            _cdr_string(buf, k)
            _cdr_string(buf, v)
    return _CDR_LE + bytes(buf)


def _vec(v: Sequence[float] | np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _quat(q_xyzw: Sequence[float] | np.ndarray) -> dict[str, float]:
    return {"x": float(q_xyzw[0]), "y": float(q_xyzw[1]), "z": float(q_xyzw[2]), "w": float(q_xyzw[3])}


def check_output_path(out_path: str | os.PathLike[str], *, force: bool,
                      inputs: tuple[str | os.PathLike[str], ...] = ()) -> None:
    """Refuse an output path before any work (``LogWriteError``, one line): it is one of ``inputs`` (also through a
    link), it is a folder, it exists and ``force`` is not given, or its folder does not exist
    (:func:`check_output_folder`). Every command that writes a file uses it. A missing input is said first
    (``LogOpenError``): an error about the output would hide it."""
    p = os.fspath(out_path)
    for i in inputs:
        if not os.path.exists(os.fspath(i)):
            raise LogOpenError("no such file", path=os.fspath(i))
    for i in inputs:
        ip = os.fspath(i)
        if os.path.abspath(ip) == os.path.abspath(p) or (os.path.exists(ip) and os.path.exists(p)
                                                         and os.path.samefile(ip, p)):
            raise LogWriteError("output would overwrite the input", path=p)
    if os.path.isdir(p):
        raise LogWriteError("output is a folder; give a file name", path=p)
    if os.path.lexists(p) and not force:
        raise LogWriteError("output exists; pass --force to overwrite", path=p)
    check_output_folder(p)


def check_output_folder(out_path: str | os.PathLike[str]) -> None:
    """Refuse an output whose folder does not exist (``LogWriteError``, one line), before any work: a typo in the
    folder is not created, nor found only at the end (part of :func:`check_output_path`; a report folder, created
    itself, calls it alone for its parent)."""
    parent = os.path.dirname(os.path.abspath(out_path))
    if not os.path.isdir(parent):
        raise LogWriteError(f"output folder {parent} does not exist", path=os.fspath(out_path))


class LogWriter:
    """Write an MCAP field log atomically.

    Parameters
    ----------
    path : output ``.mcap``.
    force : overwrite an existing output (otherwise :class:`LogWriteError`).
    chunk_bytes : target uncompressed chunk size.
    flush_interval_ns : close a chunk at least this often in log time.
    compression : chunk compression, ``zstd`` (default), ``lz4`` or ``none``; chunks always carry a CRC.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        force: bool = False,
        chunk_bytes: int = DEFAULT_CHUNK_BYTES,
        flush_interval_ns: int = DEFAULT_FLUSH_INTERVAL_NS,
        compression: str = "zstd",
    ) -> None:
        self.path = os.fspath(path)
        kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in kinds:
            raise ValueError(f"compression {compression!r}: expected one of {sorted(kinds)}")
        self._compression = kinds[compression]
        check_output_path(self.path, force=force)
        self.tmp_path = f"{self.path}.tmp-{os.getpid()}"
        self._chunk_bytes = chunk_bytes
        self._flush_interval_ns = flush_interval_ns
        self._file: Any = None
        self._w: Ros2Writer | None = None
        self._schemas: dict[str, Any] = {}
        self._last_flush_ns: int | None = None
        self._raw_schemas: dict[tuple[str, str, bytes], int] = {}
        self._raw_channels: dict[tuple[str, int, str], int] = {}
        self._msgdef_bytes: dict[str, bytes] = {}
        self._fast: _FastMessages | None = None
        self._encoded_channels: dict[tuple[str, str], int] = {}  # (topic, contract type) -> channel id
        self._verbatim: dict[int, Channel] | None = None  # input channels adopted with their ids (copy_chunk)
        self._verbatim_schemas: dict[int, Schema] = {}
        self.counts: dict[str, int] = {}

    # -- lifecycle -----------------------------------------------------------------------------------
    def __enter__(self) -> LogWriter:
        try:
            self._file = open(self.tmp_path, "wb")
        except OSError as e:
            raise LogWriteError(f"cannot create temporary output: {e}", path=self.tmp_path) from e
        self._w = Ros2Writer(self._file, chunk_size=self._chunk_bytes, compression=self._compression)
        self._fast = _FastMessages.attach(self._w._writer)
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        done = False
        try:
            if exc_type is None and self._w is not None and not abort_requested():
                self._w.finish()
                self._file.flush()
                os.fsync(self._file.fileno())  # the renamed file must be complete on disk, not just in cache
                done = not abort_requested()  # (logs.abort: an interrupt discards the output)
        finally:
            if self._file is not None:
                self._file.close()
            if done:
                try:
                    os.replace(self.tmp_path, self.path)
                except OSError as e:  # e.g. the name became a folder meanwhile: no temporary file is left
                    left = ""
                    try:
                        os.remove(self.tmp_path)
                    except OSError as e2:
                        left = f"; the temporary file {self.tmp_path} is left ({e2.strerror})"
                    raise LogWriteError(f"cannot rename the finished output into place: {e.strerror}{left}",
                                        path=self.path) from e
            elif os.path.exists(self.tmp_path):
                # an exception in the block or while finishing: never leave a partial file under the name
                os.remove(self.tmp_path)

    # -- generic -------------------------------------------------------------------------------------
    def write(self, topic: str, type_name: str, message: dict[str, Any], log_time_ns: int) -> None:
        """Write one message dict of ``type_name`` on ``topic`` at receive time ``log_time_ns``."""
        if self._w is None:
            raise LogWriteError("writer used outside its with-block", path=self.path)
        schema = self._schemas.get(type_name)
        if schema is None:
            try:
                text = c.msgdef(type_name)
            except KeyError as e:
                raise LogWriteError(f"no message definition for {type_name}; call register_msgdef first",
                                    path=self.path, topic=topic) from e
            schema = self.register_msgdef(type_name, text)
        try:
            self._w.write_message(topic, schema, message, log_time=int(log_time_ns),
                                  publish_time=int(log_time_ns), sequence=self.counts.get(topic, 0))
        except Exception as e:
            raise LogWriteError(f"cannot encode {type_name}: {type(e).__name__}: {e}", path=self.path,
                                topic=topic, t_ns=int(log_time_ns)) from e
        self._written(topic, int(log_time_ns))

    def write_raw(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                  message_encoding: str, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """Copy one already-encoded message (e.g. from another log) without decoding it.

        Schemas and channels are registered once per distinct ``(name, encoding, data)`` and ``(topic,
        schema, message_encoding)``; an empty ``schema_name`` means a schemaless channel (schema id 0). The
        chunk-flush interval applies as for :meth:`write`.
        """
        ch = self._channel(topic, schema_name, schema_encoding, schema_data, message_encoding)
        self._add(topic, ch, data, int(log_time_ns), int(publish_time_ns))

    def channel_id(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                   message_encoding: str) -> int:
        """The output channel of ``topic`` with this schema (registered on first use; as :meth:`write_raw`),
        for :meth:`write_channel`."""
        return self._channel(topic, schema_name, schema_encoding, schema_data, message_encoding)

    def write_channel(self, topic: str, channel_id: int, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """:meth:`write_raw` to a channel from :meth:`channel_id` (``topic`` = that channel's topic): the copy
        loop's fast path, without the per-message schema and channel look-up."""
        if self._w is None:
            raise LogWriteError("writer used outside its with-block", path=self.path)
        self._add(topic, channel_id, data, int(log_time_ns), int(publish_time_ns))

    def _channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                 message_encoding: str) -> int:
        """The channel id of ``topic`` with this schema (registered on first use)."""
        if self._w is None:
            raise LogWriteError("writer used outside its with-block", path=self.path)
        mw = self._w._writer  # the mcap Writer behind mcap_ros2's (its public API encodes dicts only)
        key = (schema_name, schema_encoding, bytes(schema_data))
        sid = self._raw_schemas.get(key) if schema_name else 0
        if sid is None:
            sid = mw.register_schema(schema_name, schema_encoding, bytes(schema_data))
            self._raw_schemas[key] = sid
        ckey = (topic, sid, message_encoding)
        ch = self._raw_channels.get(ckey)
        if ch is None:
            ch = mw.register_channel(topic, message_encoding, sid)
            self._raw_channels[ckey] = ch
        return ch

    def _add(self, topic: str, ch: int, data: bytes, log_time_ns: int, publish_time_ns: int) -> None:
        """One encoded message on channel ``ch`` (sequence = messages written on the topic so far)."""
        if self._fast is not None:
            self._fast.add(ch, log_time_ns, data, publish_time_ns, self.counts.get(topic, 0))
        else:
            assert self._w is not None
            self._w._writer.add_message(ch, log_time=log_time_ns, data=data, publish_time=publish_time_ns,
                                        sequence=self.counts.get(topic, 0))
        self._written(topic, log_time_ns)

    # -- verbatim chunk copy ---------------------------------------------------------------------------------
    def copy_chunk(self, chunk: Chunk, records: list[Any], offsets: list[int], channels: dict[int, Channel],
                   schemas: dict[int, Schema], remap: dict[str, str] | None = None) -> bool:
        """Copy a chunk of another log as it is (still compressed; no message re-encoded or re-compressed), with
        message indexes, chunk index and statistics, when its channel and schema ids mean the same here.

        The first call adopts the input's schemas and channels with their ids (only into a writer that has none
        yet, ids 1..N in the input, and no topic renamed by ``remap``); a chunk whose messages or definitions are
        not all adopted ones is refused (False, nothing written) and the caller copies its messages one by one.
        ``records``/``offsets``: the chunk's records and their byte offsets (``logs.reader._chunk_records``).
        Messages keep their original sequence numbers.
        """
        if self._w is None:
            raise LogWriteError("writer used outside its with-block", path=self.path)
        if self._verbatim is None:
            self._verbatim = self._adopt(channels, schemas, remap or {})
        adopted, asch = self._verbatim, self._verbatim_schemas
        if not adopted or len(records) != len(offsets):
            return False
        per_channel: dict[int, list[int]] = {}
        for r, off in zip(records, offsets, strict=True):
            if isinstance(r, Message):
                if r.channel_id not in adopted:
                    return False
                lst = per_channel.get(r.channel_id)
                if lst is None:
                    lst = per_channel[r.channel_id] = []
                lst += (r.log_time, off)
            elif isinstance(r, Channel):
                if adopted.get(r.id) != r:
                    return False
            elif isinstance(r, Schema):
                if asch.get(r.id) != r:
                    return False
        if not per_channel:
            return False
        # mcap's Writer, by its private (name-mangled) state: not in its type hints (checked by _adopt)
        mw: Any = self._w._writer
        stats = mw._Writer__statistics
        mw._Writer__finalize_chunk()  # the open chunk (if it has messages) goes first
        rb = mw._Writer__record_builder
        mw._Writer__flush()
        stream = mw._Writer__stream
        start = stream.tell()
        chunk.write(rb)
        length = rb.count
        mw._Writer__flush()
        index_start = stream.tell()
        index_offsets: dict[int, int] = {}
        parts = []
        pos = 0
        for cid, flat in per_channel.items():
            n = len(flat) // 2
            index_offsets[cid] = index_start + pos
            body = struct.pack(f"<HI{2 * n}Q", cid, 16 * n, *flat)
            parts.append(struct.pack("<BQ", Opcode.MESSAGE_INDEX, len(body)) + body)
            pos += 9 + len(body)
        rb.write(b"".join(parts))
        mw._Writer__flush()
        mw._Writer__chunk_indices.append(ChunkIndex(
            message_start_time=chunk.message_start_time, message_end_time=chunk.message_end_time,
            chunk_start_offset=start, chunk_length=length, message_index_offsets=index_offsets,
            message_index_length=pos, compression=chunk.compression, compressed_size=len(chunk.data),
            uncompressed_size=chunk.uncompressed_size))
        stats.chunk_count += 1
        for cid, flat in per_channel.items():
            times = flat[0::2]
            n = len(times)
            lo, hi = min(times), max(times)
            stats.message_start_time = lo if stats.message_count == 0 else min(stats.message_start_time, lo)
            stats.message_end_time = max(stats.message_end_time, hi)
            stats.channel_message_counts[cid] += n
            stats.message_count += n
            topic = adopted[cid].topic
            self.counts[topic] = self.counts.get(topic, 0) + n
        return True

    def _adopt(self, channels: dict[int, Channel], schemas: dict[int, Schema],
               remap: dict[str, str]) -> dict[int, Channel]:
        """Register the input's schemas and channels here with the same ids (see :meth:`copy_chunk`); {} when
        that is not possible."""
        assert self._w is not None
        mw: Any = self._w._writer  # its private (name-mangled) state below is not in mcap's type hints
        needed = ("_Writer__statistics", "_Writer__record_builder", "_Writer__stream", "_Writer__chunk_indices",
                  "_Writer__flush", "_Writer__finalize_chunk", "_Writer__channels", "_Writer__schemas")
        if self._fast is None or not all(hasattr(mw, a) for a in needed):
            return {}
        if mw._Writer__channels or mw._Writer__schemas or self.counts:
            return {}
        if sorted(schemas) != list(range(1, len(schemas) + 1)) or sorted(channels) != list(range(1, len(channels) + 1)):
            return {}
        if any(remap.get(ch.topic, ch.topic) != ch.topic for ch in channels.values()):
            return {}
        if any(ch.schema_id != 0 and ch.schema_id not in schemas for ch in channels.values()):
            return {}
        for sid in sorted(schemas):
            sc = schemas[sid]
            if mw.register_schema(sc.name, sc.encoding, sc.data) != sid:
                raise LogWriteError("schema ids shifted while adopting an input log's schemas", path=self.path)
            self._raw_schemas.setdefault((sc.name, sc.encoding, bytes(sc.data)), sid)
        for cid in sorted(channels):
            ch = channels[cid]
            if mw.register_channel(ch.topic, ch.message_encoding, ch.schema_id, dict(ch.metadata)) != cid:
                raise LogWriteError("channel ids shifted while adopting an input log's channels", path=self.path)
            self._raw_channels.setdefault((ch.topic, ch.schema_id, ch.message_encoding), cid)
        self._verbatim_schemas = dict(schemas)
        return dict(channels)

    def _written(self, topic: str, log_time_ns: int) -> None:
        self.counts[topic] = self.counts.get(topic, 0) + 1
        if self._last_flush_ns is None or log_time_ns < self._last_flush_ns:
            # first message, or the log clock stepped back: restart the flush interval from here
            self._last_flush_ns = log_time_ns
        elif log_time_ns - self._last_flush_ns >= self._flush_interval_ns:
            assert self._w is not None
            self._w._writer.flush()  # close the chunk: bounds what a power cut can lose
            self._last_flush_ns = log_time_ns

    def register_msgdef(self, type_name: str, msgdef_text: str) -> Any:
        """Use ``msgdef_text`` (``ros2msg``) as the schema of ``type_name`` (for types outside the contract,
        e.g. when copying a log); contract types are registered automatically on first use."""
        if self._w is None:
            raise LogWriteError("writer used outside its with-block", path=self.path)
        schema = self._schemas.get(type_name)
        if schema is None:
            schema = self._w.register_msgdef(type_name, msgdef_text)
            self._schemas[type_name] = schema
        return schema

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """An MCAP metadata record (e.g. the resolved configuration)."""
        assert self._w is not None
        self._w.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    # -- typed helpers -------------------------------------------------------------------------------
    def write_imu(self, topic: str, t_ns: int, gyro_rad_s: Sequence[float] | np.ndarray,
                  accel_m_s2: Sequence[float] | np.ndarray, *, frame_id: str = c.FRAME_IMU,
                  log_time_ns: int | None = None,
                  orientation_xyzw: Sequence[float] | None = None,
                  orientation_cov: Sequence[float] | None = None,
                  gyro_cov: Sequence[float] | None = None, accel_cov: Sequence[float] | None = None) -> None:
        """``sensor_msgs/Imu``; without ``orientation_xyzw`` the orientation is marked unknown (cov[0]=-1)."""
        if orientation_xyzw is None:
            q, qcov = [0.0, 0.0, 0.0, 1.0], [-1.0] + [0.0] * 8
        else:
            q, qcov = list(orientation_xyzw), list(orientation_cov or [0.0] * 9)
        zero9 = [0.0] * 9
        data = encode_imu(t_ns, frame_id, q, qcov, list(gyro_rad_s)[:3], list(gyro_cov or zero9),
                          list(accel_m_s2)[:3], list(accel_cov or zero9))
        self._write_encoded(topic, c.TYPE_IMU, data, t_ns if log_time_ns is None else log_time_ns)

    def write_compressed_image(self, topic: str, t_ns: int, data: bytes, fmt: str, *,
                               frame_id: str = c.FRAME_CAMERA_OPTICAL, log_time_ns: int | None = None) -> None:
        """``sensor_msgs/CompressedImage`` (``fmt``: ``jpeg`` or ``png``)."""
        self.write(topic, c.TYPE_COMPRESSED_IMAGE, {"header": c.header(t_ns, frame_id), "format": fmt,
                                                    "data": bytes(data)},
                   t_ns if log_time_ns is None else log_time_ns)

    def write_raw_image(self, topic: str, t_ns: int, image: np.ndarray, encoding: str, *,
                        frame_id: str = c.FRAME_CAMERA_OPTICAL, log_time_ns: int | None = None) -> None:
        """``sensor_msgs/Image`` (mono8, bgr8, rgb8)."""
        img = np.ascontiguousarray(image, dtype=np.uint8)
        h, w = img.shape[:2]
        step = img.strides[0]
        self.write(topic, c.TYPE_IMAGE, {"header": c.header(t_ns, frame_id), "height": h, "width": w,
                                         "encoding": encoding, "is_bigendian": 0, "step": step,
                                         "data": img.tobytes()},
                   t_ns if log_time_ns is None else log_time_ns)

    def write_camera_info(self, topic: str, t_ns: int, width: int, height: int, K: np.ndarray,
                          D: Sequence[float] = (0.0, 0.0, 0.0, 0.0, 0.0), *,
                          frame_id: str = c.FRAME_CAMERA_OPTICAL, distortion_model: str = "plumb_bob") -> None:
        """``sensor_msgs/CameraInfo`` of a pinhole camera."""
        K = np.asarray(K, dtype=float).reshape(3, 3)
        P = np.hstack([K, np.zeros((3, 1))])
        self.write(topic, c.TYPE_CAMERA_INFO, {
            "header": c.header(t_ns, frame_id), "height": int(height), "width": int(width),
            "distortion_model": distortion_model, "d": [float(v) for v in D],
            "k": [float(v) for v in K.ravel()], "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
            "p": [float(v) for v in P.ravel()], "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
        }, t_ns)

    def write_tf_static(self, topic: str, t_ns: int,
                        transforms: Sequence[tuple[str, str, Sequence[float], Sequence[float]]]) -> None:
        """``tf2_msgs/TFMessage`` of ``(parent, child, translation_m, quat_xyzw)`` tuples."""
        self.write(topic, c.TYPE_TF, {"transforms": [
            {"header": c.header(t_ns, parent), "child_frame_id": child,
             "transform": {"translation": _vec(tr), "rotation": _quat(q)}}
            for parent, child, tr, q in transforms]}, t_ns)

    def write_vector3(self, topic: str, t_ns: int, xyz: Sequence[float], *, frame_id: str = c.FRAME_BASE,
                      log_time_ns: int | None = None) -> None:
        """``geometry_msgs/Vector3Stamped``."""
        self._write_encoded(topic, c.TYPE_VECTOR3_STAMPED, encode_vector3_stamped(t_ns, frame_id, xyz),
                            t_ns if log_time_ns is None else log_time_ns)

    def _write_encoded(self, topic: str, type_name: str, data: bytes, log_time_ns: int) -> None:
        """A contract message already encoded to CDR (the typed helpers' fast path), schema from the contract."""
        ch = self._encoded_channels.get((topic, type_name))
        if ch is None:
            text = self._msgdef_bytes.get(type_name)
            if text is None:
                text = self._msgdef_bytes[type_name] = c.msgdef(type_name).encode()
            ch = self._encoded_channels[(topic, type_name)] = self._channel(topic, type_name, "ros2msg", text, "cdr")
        t = int(log_time_ns)
        self._add(topic, ch, data, t, t)

    def write_odometry(self, topic: str, t_ns: int, speed_m_s: float, yaw_rate_rad_s: float, *,
                       frame_id: str = "odom", child_frame_id: str = c.FRAME_BASE) -> None:
        """``nav_msgs/Odometry`` carrying only the body twist (forward speed, yaw rate)."""
        zero36 = [0.0] * 36
        self.write(topic, c.TYPE_ODOMETRY, {
            "header": c.header(t_ns, frame_id), "child_frame_id": child_frame_id,
            "pose": {"pose": {"position": _vec((0, 0, 0)), "orientation": _quat((0, 0, 0, 1))},
                     "covariance": zero36},
            "twist": {"twist": {"linear": _vec((speed_m_s, 0, 0)), "angular": _vec((0, 0, yaw_rate_rad_s))},
                      "covariance": zero36},
        }, t_ns)

    def write_float64(self, topic: str, t_ns: int, value: float) -> None:
        """``std_msgs/Float64`` (no header: log time = sensor time)."""
        self.write(topic, c.TYPE_FLOAT64, {"data": float(value)}, t_ns)

    def write_diagnostics(self, topic: str, t_ns: int, name: str, level: int, message: str,
                          values: dict[str, Any], *, hardware_id: str = "fieldroll") -> None:
        """``diagnostic_msgs/DiagnosticArray`` with one status (level 0 OK, 1 WARN, 2 ERROR, 3 STALE)."""
        data = encode_diagnostic_array(t_ns, c.FRAME_BASE, [(int(level), name, message, hardware_id,
                                                             [(str(k), str(v)) for k, v in values.items()])])
        self._write_encoded(topic, c.TYPE_DIAGNOSTIC_ARRAY, data, t_ns)
