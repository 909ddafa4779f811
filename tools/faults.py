"""Fault injection: faulty copies of a field log, for the reliability tests and ``fieldroll bench faults``.

Two kinds of fault:

* **byte level** (what a power cut or a bad card does to the file): :func:`truncate`, :func:`corrupt_chunk`,
  :func:`random_bytes`, :func:`empty`;
* **message level** (what a loose cable, a clock step or the sun does to the data): :func:`rewrite` copies a
  log message by message through a list of :class:`Fault` transforms, e.g. :func:`nan_imu`,
  :func:`clock_step`, :func:`imu_gap`, :func:`black_frames`, :func:`garbage_frames`, :func:`no_camera`,
  :func:`duplicate`. The copy keeps every schema, topic, stamp and log time it does not change.

Times given to the transforms (``at_s``, ``from_s``) are seconds after the first message of the log.
"""

from __future__ import annotations

import os
import random
import struct
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from logs import contract as c

# a fault sees each message as it is copied and returns the messages to write instead (none, one or more)
Fault = Callable[["Msg"], list["Msg"]]


@dataclass
class Msg:
    """One message being copied: ``value`` is the decoded ROS 2 message (mutable), times in ns.

    ``rel_s`` is the sensor time in seconds after the log's first log time (what the faults key on).
    """

    topic: str
    type_name: str
    value: Any
    log_time_ns: int
    t_ns: int
    rel_s: float


# -- byte level -----------------------------------------------------------------------------------------
def truncate(src: str | os.PathLike[str], dst: str | os.PathLike[str], fraction: float) -> int:
    """Copy the first ``fraction`` of the bytes of ``src`` (a power cut); returns the bytes written."""
    data = Path(src).read_bytes()
    n = int(len(data) * fraction)
    Path(dst).write_bytes(data[:n])
    return n


def chunk_offsets(path: str | os.PathLike[str]) -> list[tuple[int, int]]:
    """``(offset, length)`` of every Chunk record, found by walking the records of a valid file."""
    data = Path(path).read_bytes()
    pos, out = 8, []
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:
            out.append((pos, 9 + length))
        if opcode == 0x02:  # footer
            break
        pos += 9 + length
    return out


def corrupt_chunk(src: str | os.PathLike[str], dst: str | os.PathLike[str], index: int, *, seed: int = 0) -> tuple[
        int, int]:
    """Copy ``src`` with 16 bytes inside the payload of chunk ``index`` flipped (header intact, so the chunk's
    CRC or decompression fails); returns that chunk's ``(offset, length)``."""
    data = bytearray(Path(src).read_bytes())
    off, length = chunk_offsets(src)[index]
    rng = random.Random(seed)
    # chunk body: 9 record header + 8+8+8+4 + 4+len(compression) + 8, then the payload
    (clen,) = struct.unpack_from("<I", data, off + 9 + 28)
    payload = off + 9 + 32 + clen + 8
    for _ in range(16):
        i = rng.randrange(payload, off + length)
        data[i] ^= 0xFF
    Path(dst).write_bytes(bytes(data))
    return off, length


def random_bytes(src: str | os.PathLike[str], dst: str | os.PathLike[str], count: int, *, seed: int = 0,
                 keep_magic: bool = True) -> list[int]:
    """Copy ``src`` with ``count`` bytes at random positions replaced by random values; returns the positions."""
    data = bytearray(Path(src).read_bytes())
    rng = random.Random(seed)
    lo = 8 if keep_magic else 0
    where = sorted(rng.randrange(lo, len(data)) for _ in range(count))
    for i in where:
        data[i] = rng.randrange(256)
    Path(dst).write_bytes(bytes(data))
    return where


def empty(dst: str | os.PathLike[str]) -> None:
    """An empty file (a recorder that never got going)."""
    Path(dst).write_bytes(b"")


# -- message level --------------------------------------------------------------------------------------
def rewrite(src: str | os.PathLike[str], dst: str | os.PathLike[str], faults: Sequence[Fault], *,
            force: bool = False) -> dict[str, int]:
    """Copy ``src`` to ``dst`` through ``faults`` (applied in order); returns messages written per topic.

    Messages are decoded with the log's own schemas and re-encoded, so a fault may change any field.
    """
    from mcap_ros2.decoder import DecoderFactory

    from logs.reader import LogReader
    from logs.writer import LogWriter

    rd = LogReader(src)
    factory = DecoderFactory()
    decoders: dict[int, Any] = {}
    first_ns: int | None = None
    with LogWriter(dst, force=force) as w:
        for topic, type_name, msg, schema in rd.iter_raw():
            if schema is None:
                continue
            sid = schema.id
            dec = decoders.get(sid)
            if dec is None:
                dec = decoders[sid] = factory.decoder_for("cdr", schema)
                w.register_msgdef(type_name, schema.data.decode())
            if dec is None:  # not a ROS 2 message definition (every schema of a fieldroll log is one)
                raise TypeError(f"{topic}: schema {schema.name!r} ({schema.encoding}) cannot be decoded as ROS 2 CDR")
            value = dec(msg.data)
            if first_ns is None:
                first_ns = msg.log_time
            h = getattr(value, "header", None)
            t_ns = c.stamp_to_ns(h.stamp) if h is not None else msg.log_time
            todo = [Msg(topic, type_name, value, msg.log_time, t_ns, (t_ns - first_ns) / 1e9)]
            for fault in faults:
                todo = [out for m in todo for out in fault(m)]
            for m in todo:
                w.write(m.topic, m.type_name, m.value, m.log_time_ns)
        for name, meta in rd.stats.metadata.items():
            w.add_metadata(name, meta)
        counts = dict(w.counts)
    return counts


def _set_stamp(m: Msg, t_ns: int) -> None:
    h = getattr(m.value, "header", None)
    if h is not None:
        sec, nanosec = divmod(int(t_ns), 1_000_000_000)
        h.stamp.sec, h.stamp.nanosec = sec, nanosec
    m.t_ns = int(t_ns)


def nan_imu(every: int = 300, *, topic: str = c.TOPIC_IMU) -> Fault:
    """Every ``every``-th IMU sample gets NaN (odd occurrences) or +Inf (even) in one gyro and one accel axis."""
    state = {"n": 0, "k": 0}

    def fault(m: Msg) -> list[Msg]:
        if m.topic == topic:
            state["n"] += 1
            if state["n"] % every == 0:
                state["k"] += 1
                bad = float("nan") if state["k"] % 2 else float("inf")
                axis = "xyz"[state["k"] % 3]
                setattr(m.value.angular_velocity, axis, bad)
                setattr(m.value.linear_acceleration, axis, bad)
        return [m]

    return fault


def clock_step(at_s: float, step_s: float = -2.0, *, topics: Iterable[str] = (c.TOPIC_IMU,)) -> Fault:
    """From ``at_s`` on, the sensor stamps of ``topics`` jump by ``step_s`` (negative: backwards)."""
    tset = set(topics)

    def fault(m: Msg) -> list[Msg]:
        if m.topic in tset and m.rel_s >= at_s:
            _set_stamp(m, m.t_ns + int(step_s * 1e9))
        return [m]

    return fault


def imu_gap(at_s: float, gap_s: float = 3.0, *, topic: str = c.TOPIC_IMU) -> Fault:
    """No IMU samples in ``[at_s, at_s + gap_s)`` (a loose connector)."""

    def fault(m: Msg) -> list[Msg]:
        if m.topic == topic and at_s <= m.rel_s < at_s + gap_s:
            return []
        return [m]

    return fault


_IMAGE_TOPICS = (c.TOPIC_IMAGE_COMPRESSED, c.TOPIC_IMAGE_RAW)


def _frame_window(from_s: float, duration_s: float, m: Msg) -> bool:
    return m.topic in _IMAGE_TOPICS and from_s <= m.rel_s < from_s + duration_s


def black_frames(from_s: float, duration_s: float) -> Fault:
    """Camera frames in the window become black (a covered lens / night), same size and format."""

    def fault(m: Msg) -> list[Msg]:
        if _frame_window(from_s, duration_s, m):
            import cv2
            import numpy as np

            if m.type_name == c.TYPE_IMAGE:
                m.value.data = bytes(len(m.value.data))
            else:
                img = cv2.imdecode(np.frombuffer(bytes(m.value.data), np.uint8), cv2.IMREAD_UNCHANGED)
                shape = img.shape if img is not None else (480, 640)
                ext = ".png" if "png" in str(m.value.format) else ".jpg"
                ok, buf = cv2.imencode(ext, np.zeros(shape, np.uint8))
                m.value.data = buf.tobytes()
        return [m]

    return fault


def garbage_frames(from_s: float, duration_s: float, *, seed: int = 0) -> Fault:
    """Camera frames in the window carry random bytes that do not decode (a broken cable / encoder)."""
    rng = random.Random(seed)

    def fault(m: Msg) -> list[Msg]:
        if _frame_window(from_s, duration_s, m):
            m.value.data = rng.randbytes(max(64, len(m.value.data) // 8))
        return [m]

    return fault


def no_camera() -> Fault:
    """Drop every camera frame and camera_info (an IMU-only log)."""
    drop = set(_IMAGE_TOPICS) | {c.TOPIC_CAMERA_INFO}

    def fault(m: Msg) -> list[Msg]:
        return [] if m.topic in drop else [m]

    return fault


def duplicate(every: int = 50, *, topics: Iterable[str] | None = None) -> Fault:
    """Every ``every``-th message (of ``topics``, default all) is written twice, same stamp and content."""
    tset = set(topics) if topics is not None else None
    state = {"n": 0}

    def fault(m: Msg) -> list[Msg]:
        if tset is None or m.topic in tset:
            state["n"] += 1
            if state["n"] % every == 0:
                return [m, m]
        return [m]

    return fault


# -- a minimal contract log (no physics) for fast tests ----------------------------------------------------
def small_log(path: str | os.PathLike[str], *, duration_s: float = 3.0, imu_hz: float = 200.0,
              camera_hz: float = 5.0, roll_rad: float = 0.02, seed: int = 0, force: bool = False) -> None:
    """Write a small log in the input contract: a level-ish vehicle at constant ``roll_rad`` with noisy IMU
    (specific force of gravity rotated by the roll), textured JPEG frames, camera_info (at start and every
    second), tf_static (once) and inclinometer truth once a second. For reader/doctor/fault tests; use
    ``tools.simulator`` for physics."""
    import math

    import cv2
    import numpy as np

    from logs.writer import LogWriter

    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    texture = cv2.GaussianBlur(rng.integers(0, 256, (480 + 64, 640 + 64), dtype=np.uint8), (0, 0), 2.0)
    t0 = 1_700_000_000_000_000_000
    n_imu = int(duration_s * imu_hz)
    f_body = 9.80665 * np.array([0.0, math.sin(roll_rad), math.cos(roll_rad)])  # + roll = right side down
    with LogWriter(path, force=force) as w:
        w.write_tf_static(c.TOPIC_TF_STATIC, t0, [
            (c.FRAME_BASE, c.FRAME_IMU, (0.0, 0.0, 1.2), (0.0, 0.0, 0.0, 1.0)),
            (c.FRAME_BASE, c.FRAME_CAMERA_OPTICAL, (0.5, 0.0, 1.5), (-0.5, 0.5, -0.5, 0.5)),
        ])
        w.write_camera_info(c.TOPIC_CAMERA_INFO, t0, 640, 480, K)
        next_cam = 0
        for i in range(n_imu):
            t = t0 + int(i * 1e9 / imu_hz)
            w.write_imu(c.TOPIC_IMU, t, rng.normal(0, 0.002, 3), f_body + rng.normal(0, 0.02, 3),
                        log_time_ns=t + 1_000_000)
            if t >= t0 + int(next_cam * 1e9 / camera_hz):
                dx, dy = next_cam % 64, (2 * next_cam) % 64
                ok, buf = cv2.imencode(".jpg", texture[dy:dy + 480, dx:dx + 640], [cv2.IMWRITE_JPEG_QUALITY, 85])
                w.write_compressed_image(c.TOPIC_IMAGE_COMPRESSED, t, buf.tobytes(), "jpeg",
                                         log_time_ns=t + 40_000_000)
                next_cam += 1
            if i % int(imu_hz) == 0:
                w.write_vector3(c.TOPIC_TRUTH, t, (roll_rad, math.nan, 0.0))
                if i:
                    w.write_camera_info(c.TOPIC_CAMERA_INFO, t, 640, 480, K)  # once a second, as recorders do
