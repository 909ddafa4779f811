"""``fieldroll doctor LOG.mcap``: check a field log (or one of our outputs) against the input contract.

Per topic: message count, rate, gaps, backwards and duplicated stamps, undecodable messages, NaN/Inf fields;
for the IMU also samples at or beyond the sensor range; for cameras frames that do not decode or are black
or saturated; for the file truncation, bad chunks and bytes lost. Missing ``camera_info``/``tf_static`` are
reported. Every problem is one line naming the topic, field and time.

Severity rules (documented here and in ``--help``): a log is **not replayable** (exit 1) when it cannot be
opened, has no decodable IMU samples on the IMU topic, or more than ``max_nonfinite_fraction`` of them are
non-finite, or when one of our output topics (``/fieldroll/...``) carries a NaN/Inf roll (a NaN pitch/yaw
there is a warning; current replays write none: 'not estimated' is a sigma above pi). Everything else
(truncation, skipped chunks, gaps, clock steps, duplicates, bad frames, missing camera_info/tf_static) is a
warning: replay reads what is there, flags the rest, and runs IMU-only where vision cannot.
"""

from __future__ import annotations

import argparse
import math
import sys
import warnings
from array import array
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from logs import contract as c
from logs.errors import LogError

CLIP_MIN_REPEATS = 3
CLIP_MIN_GYRO_RAD_S = 2.0
CLIP_MIN_ACCEL_M_S2 = 1.5 * 9.80665

HELP = "check a log against the input contract: counts, rates, gaps, bad stamps/samples/frames, truncation"
EXAMPLE = "fieldroll doctor field.mcap --json"

G_M_S2 = 9.80665


@dataclass(frozen=True, slots=True)
class DoctorConfig:
    """Thresholds of the checks.

    gap_factor : a gap is an interval longer than ``gap_factor`` x the topic's median interval (default 5).
    min_gap_s : ... and longer than this (s, default 0.05), so jitter on fast topics is not a gap.
    gyro_range_rad_s : gyro full scale; a component at or beyond 99.9 % of it is saturated
        (default 2000 deg/s = 34.9 rad/s, the common MEMS maximum range).
    accel_range_m_s2 : accelerometer full scale (default 16 g = 156.9 m/s^2).
    max_nonfinite_fraction : above this fraction of NaN/Inf IMU samples the log is not replayable (0.5).
    min_imu_samples : fewer decodable IMU samples than this: not replayable (default 10).
    black_level : a frame whose mean grey value is below this is black (0-255, default 8).
    saturated_level : ... above this it is saturated (white, default 247).
    check_images : decode every camera frame (needs OpenCV; default True).
    """

    gap_factor: float = 5.0
    min_gap_s: float = 0.05
    gyro_range_rad_s: float = math.radians(2000.0)
    accel_range_m_s2: float = 16.0 * G_M_S2
    max_nonfinite_fraction: float = 0.5
    min_imu_samples: int = 10
    black_level: float = 8.0
    saturated_level: float = 247.0
    check_images: bool = True


@dataclass(frozen=True, slots=True)
class Problem:
    """One finding. ``severity``: ``error`` (the log is not replayable / the output is invalid) or ``warning``."""

    severity: str
    code: str
    message: str
    topic: str | None = None
    t_ns: int | None = None

    def line(self) -> str:
        where = f"{self.topic}: " if self.topic else ""
        when = f" (first at t={self.t_ns / 1e9:.3f} s)" if self.t_ns is not None else ""
        return f"{self.severity}: {where}{self.message}{when}"


@dataclass(frozen=True, slots=True)
class TopicReport:
    """Statistics of one topic (times in ns, rates in Hz, intervals in s)."""

    topic: str
    type_name: str
    count: int
    decode_errors: int
    first_t_ns: int | None
    last_t_ns: int | None
    rate_hz: float
    median_dt_s: float
    gaps: int
    max_gap_s: float
    backwards: int
    max_backwards_s: float
    duplicates: int
    nonfinite: int
    saturated: int = 0
    bad_frames: int = 0


@dataclass(frozen=True, slots=True)
class DoctorReport:
    """Everything the doctor found in one file."""

    path: str
    replayable: bool
    file_bytes: int
    complete: bool
    truncated: bool
    chunks_ok: int
    chunks_bad: int
    bytes_lost: int
    messages: int  # decoded
    messages_read: int  # found on known channels, decodable or not
    messages_expected: int | None
    topics: tuple[TopicReport, ...]
    problems: tuple[Problem, ...]
    is_output: bool = False
    reason: str = ""  # one line: why not replayable (empty when replayable)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["topics"] = {t.topic: {k: v for k, v in asdict(t).items() if k != "topic"} for t in self.topics}
        d["problems"] = [asdict(p) | {"line": p.line()} for p in self.problems]
        return d


@dataclass
class _TopicAcc:
    type_name: str
    stamps: array = field(default_factory=lambda: array("q"))
    nonfinite: int = 0
    first_nonfinite_ns: int | None = None
    nonfinite_fields: set[str] = field(default_factory=set)
    saturated: int = 0
    first_saturated_ns: int | None = None
    bad_frames: int = 0
    bad_frame_reasons: dict[str, int] = field(default_factory=dict)
    first_bad_frame_ns: int | None = None
    extra: list[str] = field(default_factory=list)
    imu_values: array = field(default_factory=lambda: array("d"))  # gyro xyz, accel xyz per finite sample
    stamps_finite: array = field(default_factory=lambda: array("q"))
    saturation_note: str = ""
    frames: set[tuple[str, str]] = field(default_factory=set)  # (parent, child) of tf transforms

    def mark_nonfinite(self, t_ns: int, fields: Iterable[str]) -> None:
        self.nonfinite += 1
        self.nonfinite_fields.update(fields)
        if self.first_nonfinite_ns is None:
            self.first_nonfinite_ns = t_ns


def _nonfinite_fields(names_values: Iterable[tuple[str, Any]]) -> list[str]:
    return [n for n, v in names_values if not np.all(np.isfinite(np.asarray(v, dtype=float)))]


def _frame_problem(frame: Any, cfg: DoctorConfig) -> str:
    """Empty string when the frame decodes to a usable image, else why not."""
    import cv2

    img: np.ndarray | None
    if frame.format == "raw":
        channels = {"mono8": 1, "bgr8": 3, "rgb8": 3}.get(frame.encoding)
        if channels is None:
            return f"unsupported encoding {frame.encoding!r}"
        if frame.width <= 0 or frame.height <= 0 or len(frame.data) < frame.step * frame.height \
                or frame.step < frame.width * channels:
            return "raw image size does not match width/height/step"
        img = np.frombuffer(frame.data, np.uint8, frame.step * frame.height).reshape(frame.height, frame.step)
        img = img[:, : frame.width * channels]
    else:
        buf = np.frombuffer(frame.data, np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE) if buf.size else None
        if img is None:
            return "does not decode"
    mean = float(img.mean())
    if mean < cfg.black_level:
        return "black"
    if mean > cfg.saturated_level:
        return "saturated"
    return ""


def _check_record(acc: _TopicAcc, rec: Any, cfg: DoctorConfig, is_truth: bool) -> None:
    from fusion.types import ImuSample
    from logs.samples import CameraInfo, ImageFrame, OdometrySample, Transform, Vector3Sample

    v = rec.value
    t = rec.t_ns
    if isinstance(v, ImuSample):
        bad = _nonfinite_fields([("angular_velocity", v.gyro_rad_s), ("linear_acceleration", v.accel_m_s2)])
        if bad:
            acc.mark_nonfinite(t, bad)
        else:
            acc.imu_values.extend(v.gyro_rad_s.tolist() + v.accel_m_s2.tolist())
            acc.stamps_finite.append(t)
    elif isinstance(v, Vector3Sample):
        # the inclinometer truth may leave pitch (y) and z NaN by contract; its roll (x) must be finite
        names = [("x", v.x)] if is_truth else [("x", v.x), ("y", v.y), ("z", v.z)]
        bad = _nonfinite_fields(names)
        if bad:
            acc.mark_nonfinite(t, bad)
    elif isinstance(v, CameraInfo):
        bad = _nonfinite_fields([("k", v.K), ("d", v.D)])
        if bad:
            acc.mark_nonfinite(t, bad)
        elif v.K[0, 0] <= 0 or v.K[1, 1] <= 0 or v.width <= 0 or v.height <= 0:
            acc.extra.append(f"camera_info at t={t / 1e9:.3f} s has non-positive focal length or size")
    elif isinstance(v, OdometrySample):
        bad = _nonfinite_fields([("twist.linear.x", v.speed_m_s), ("twist.angular.z", v.yaw_rate_rad_s)])
        if bad:
            acc.mark_nonfinite(t, bad)
    elif isinstance(v, list) and v and isinstance(v[0], Transform):
        for tr in v:
            acc.frames.add((tr.parent, tr.child))
            bad = _nonfinite_fields([("translation", tr.translation_m), ("rotation", tr.quat_xyzw)])
            if bad:
                acc.mark_nonfinite(t, bad)
            elif abs(float(np.linalg.norm(tr.quat_xyzw)) - 1.0) > 1e-3:
                acc.extra.append(f"transform {tr.parent} -> {tr.child}: rotation quaternion is not unit")
    elif isinstance(v, ImageFrame) and cfg.check_images:
        why = _frame_problem(v, cfg)
        if why:
            acc.bad_frames += 1
            acc.bad_frame_reasons[why] = acc.bad_frame_reasons.get(why, 0) + 1
            if acc.first_bad_frame_ns is None:
                acc.first_bad_frame_ns = t


def _saturation(acc: _TopicAcc, cfg: DoctorConfig) -> None:
    """Count IMU samples at the sensor range or at a clip level.

    A clipped axis repeats its full-scale value: an axis whose largest magnitude occurs in at least
    ``CLIP_MIN_REPEATS`` samples, and is large enough that no vehicle reaches it by chance at rest
    (gyro >= ``CLIP_MIN_GYRO_RAD_S``, accel >= ``CLIP_MIN_ACCEL_M_S2``), is taken as clipped there (this finds
    e.g. the 2 g accelerometer clip at 19.64 m/s^2 of the real sparkfun_razor sample).
    """
    if not acc.imu_values:
        return
    v = np.frombuffer(acc.imu_values, dtype=float).reshape(-1, 6)
    a = np.abs(v)
    sat = np.zeros(len(v), dtype=bool)
    sat |= a[:, :3].max(axis=1) >= 0.999 * cfg.gyro_range_rad_s
    sat |= a[:, 3:].max(axis=1) >= 0.999 * cfg.accel_range_m_s2
    notes = []
    for axis in range(6):
        m = float(a[:, axis].max())
        floor = CLIP_MIN_GYRO_RAD_S if axis < 3 else CLIP_MIN_ACCEL_M_S2
        at = a[:, axis] >= m * (1 - 1e-9)
        if m >= floor and int(at.sum()) >= CLIP_MIN_REPEATS:
            sat |= at
            name = ("gyro", "accel")[axis // 3] + "xyz"[axis % 3]
            unit = "rad/s" if axis < 3 else "m/s^2"
            notes.append(f"{name} clips at +-{m:.3f} {unit} ({int(at.sum())} samples)")
    acc.saturated = int(sat.sum())
    if acc.saturated:
        acc.first_saturated_ns = int(np.frombuffer(acc.stamps_finite, dtype=np.int64)[np.argmax(sat)])
    acc.saturation_note = "; ".join(notes)


def _stamp_stats(topic: str, acc: _TopicAcc, cfg: DoctorConfig) -> tuple[dict[str, Any], list[Problem]]:
    s = np.frombuffer(acc.stamps, dtype=np.int64) if len(acc.stamps) else np.zeros(0, np.int64)
    out: dict[str, Any] = dict(first_t_ns=int(s[0]) if s.size else None, last_t_ns=int(s[-1]) if s.size else None,
                               rate_hz=math.nan, median_dt_s=math.nan, gaps=0, max_gap_s=0.0, backwards=0,
                               max_backwards_s=0.0, duplicates=0)
    probs: list[Problem] = []
    if s.size < 2:
        return out, probs
    event_driven = acc.type_name == c.TYPE_DIAGNOSTIC_ARRAY  # published on change: gaps are normal
    dt = np.diff(s)
    pos = dt[dt > 0]
    if pos.size:
        med = float(np.median(pos)) / 1e9
        out["median_dt_s"] = med
        out["rate_hz"] = 1.0 / med
        gap_ns = max(cfg.gap_factor * med, cfg.min_gap_s) * 1e9
        gap_idx = np.nonzero(dt > gap_ns)[0]
        if event_driven:
            gap_idx = gap_idx[:0]
        out["gaps"] = int(gap_idx.size)
        if gap_idx.size:
            out["max_gap_s"] = float(dt[gap_idx].max()) / 1e9
            probs.append(Problem("warning", "gap", f"{gap_idx.size} gap(s) longer than {gap_ns / 1e9:.3f} s, "
                                 f"longest {out['max_gap_s']:.3f} s", topic, int(s[gap_idx[0]])))
    back = np.nonzero(dt < 0)[0]
    out["backwards"] = int(back.size)
    if back.size:
        out["max_backwards_s"] = float(-dt[back].min()) / 1e9
        probs.append(Problem("warning", "backwards", f"{back.size} stamp(s) go backwards (in file order), "
                             f"largest step {out['max_backwards_s']:.3f} s", topic, int(s[back[0] + 1])))
    dup = np.nonzero(dt == 0)[0]
    out["duplicates"] = int(dup.size)
    if dup.size:
        probs.append(Problem("warning", "duplicate", f"{dup.size} duplicated stamp(s)", topic, int(s[dup[0]])))
    return out, probs


def diagnose(path: str, *, remap: dict[str, str] | None = None, config: DoctorConfig = DoctorConfig()) -> DoctorReport:
    """Read every message of ``path`` once and report what is wrong with it (never raises on bad content)."""
    from logs.reader import LogReader, remap_hint

    cfg = config
    topics_in = c.InputTopics()
    try:
        rd = LogReader(path, remap=remap)
    except LogError as e:
        p = Problem("error", "open", str(e))
        return DoctorReport(str(path), False, 0, False, False, 0, 0, 0, 0, 0, None, (), (p,), reason=str(e))
    accs: dict[str, _TopicAcc] = {}
    reader_warnings: list[str] = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for rec in rd.records(sensor_order=False):
            acc = accs.get(rec.topic)
            if acc is None:
                acc = accs[rec.topic] = _TopicAcc(rec.type_name)
            acc.stamps.append(rec.t_ns)
            _check_record(acc, rec, cfg, rec.topic == topics_in.truth)
    reader_warnings = [str(w.message) for w in caught]
    st = rd.stats
    problems: list[Problem] = []
    reports: list[TopicReport] = []
    all_topics = sorted(set(st.topic_types) | set(accs))
    for topic in all_topics:
        acc = accs.get(topic) or _TopicAcc(st.topic_types.get(topic, ""))
        _saturation(acc, cfg)
        stamp_stats, probs = _stamp_stats(topic, acc, cfg)
        is_out = topic.startswith(c.OUTPUT_PREFIX)
        derr = st.decode_errors.get(topic, 0)
        if topic in st.undecodable:
            problems.append(Problem("warning", "undecodable_channel",
                                    f"channel cannot be decoded, skipped ({st.undecodable[topic]})", topic))
        if derr:
            problems.append(Problem("warning", "undecodable", f"{derr} message(s) do not decode", topic))
        if acc.nonfinite:
            fields = ", ".join(sorted(acc.nonfinite_fields))
            # our outputs: a NaN roll is a broken estimate; a NaN pitch/yaw is a warning (older replays wrote them)
            sev = "error" if is_out and "x" in acc.nonfinite_fields else "warning"
            problems.append(Problem(sev, "nonfinite", f"{acc.nonfinite} of {len(acc.stamps)} message(s) with NaN/Inf "
                                    f"in field {fields}", topic, acc.first_nonfinite_ns))
        if acc.saturated:
            where = acc.saturation_note or (f"range gyro {math.degrees(cfg.gyro_range_rad_s):.0f} deg/s, "
                                            f"accel {cfg.accel_range_m_s2 / G_M_S2:.0f} g")
            problems.append(Problem("warning", "saturated", f"{acc.saturated} saturated sample(s) ({where}); "
                                    "such samples are not trustworthy", topic, acc.first_saturated_ns))
        if acc.bad_frames:
            why = ", ".join(f"{n} {r}" for r, n in sorted(acc.bad_frame_reasons.items()))
            problems.append(Problem("warning", "bad_frames", f"{acc.bad_frames} of {len(acc.stamps)} frame(s) "
                                    f"unusable ({why}); vision gives failed measurements there", topic,
                                    acc.first_bad_frame_ns))
        for line in acc.extra[:3]:
            problems.append(Problem("warning", "contract", line, topic))
        problems.extend(probs)
        reports.append(TopicReport(topic, acc.type_name or st.topic_types.get(topic, ""), len(acc.stamps), derr,
                                   nonfinite=acc.nonfinite, saturated=acc.saturated, bad_frames=acc.bad_frames,
                                   **stamp_stats))
    # file level
    if st.truncated:
        problems.append(Problem("warning", "truncated",
                                f"file truncated or corrupt ({st.truncation_reason}); {st.bytes_lost} of "
                                f"{st.file_bytes} bytes lost; {st.chunks_ok} complete chunk(s) recovered"))
    for reason in st.bad_chunk_reasons:
        problems.append(Problem("warning", "bad_chunk", reason))
    if st.orphan_messages:
        problems.append(Problem("warning", "orphans", f"{st.orphan_messages} message(s) on channels whose "
                                "definition was lost"))
    expected = st.summary_messages
    if expected is not None and st.raw_messages < expected:
        problems.append(Problem("warning", "missing_messages",
                                f"{expected - st.raw_messages} of {expected} messages listed in the summary not read"))
    if not all_topics and not st.truncated:
        problems.append(Problem("warning", "empty", "no messages"))
    # contract level
    is_output = any(t.startswith(c.OUTPUT_PREFIX) for t in all_topics)
    by_topic = {r.topic: r for r in reports}
    imu = by_topic.get(topics_in.imu)
    reason = ""
    if (imu is None or imu.count == 0) and st.truncated and not all_topics:
        reason = f"{topics_in.imu}: no message recovered: the file is cut before its first complete chunk"
    elif imu is None or imu.count == 0:
        why = "undecodable" if topics_in.imu in st.undecodable else "missing"
        reason = f"{topics_in.imu}: IMU topic {why}" + remap_hint(topics_in.imu, st.topic_types, c.TYPE_IMU, remap)
    elif imu.count < cfg.min_imu_samples:
        reason = f"{topics_in.imu}: only {imu.count} decodable IMU samples"
    elif imu.nonfinite > cfg.max_nonfinite_fraction * imu.count:
        reason = f"{topics_in.imu}: {imu.nonfinite} of {imu.count} IMU samples are NaN/Inf"
    imu_acc = accs.get(topics_in.imu)
    if not reason and imu_acc is not None and len(imu_acc.imu_values):
        unit_err, unit_warn = c.imu_units_problems(np.frombuffer(imu_acc.imu_values, dtype=float))
        if unit_err:
            reason = f"{topics_in.imu}: {unit_err}"
        elif unit_warn:
            problems.append(Problem("warning", "units", unit_warn, topics_in.imu))
    if reason:
        problems.insert(0, Problem("error", "imu", reason.split(": ", 1)[1], topics_in.imu))
    for topic, accepted in topics_in.types().items():  # a contract topic carrying another type (a wrong --remap)
        got = st.topic_types.get(topic)
        if got and got not in accepted:
            problems.insert(0, Problem("error", "type", f"carries {got}, the contract's type is {accepted[0]}", topic))
    if is_output:
        n_out = sum(r.count for r in reports if r.topic.startswith(c.OUTPUT_PREFIX))
        problems.append(Problem("warning", "replay_output", f"a fieldroll replay output ({n_out} messages on "
                                f"{c.OUTPUT_PREFIX}* topics): a replay of it drops them and writes its own estimates"))
    cams = [t for t in (topics_in.image_compressed, topics_in.image_raw) if by_topic.get(t) and by_topic[t].count]
    if not cams:
        hint = ""
        for cam_topic, cam_type in ((topics_in.image_compressed, c.TYPE_COMPRESSED_IMAGE),
                                    (topics_in.image_raw, c.TYPE_IMAGE)):
            if any(ty == cam_type and t != cam_topic for t, ty in st.topic_types.items()):
                hint = remap_hint(cam_topic, st.topic_types, cam_type, remap)
                break
        problems.append(Problem("warning", "no_camera", "no camera frames: replay runs IMU-only (no vision)" + hint))
    elif topics_in.camera_info not in by_topic or by_topic[topics_in.camera_info].count == 0:
        problems.append(Problem("warning", "no_camera_info", "missing: vision needs the camera intrinsics on this "
                                "topic, replay runs IMU-only (no vision)", topics_in.camera_info))
    tf = by_topic.get(topics_in.tf_static)
    if tf is None or tf.count == 0:
        problems.append(Problem("warning", "no_tf_static", "missing: sensor frames are taken as aligned with "
                                f"{c.FRAME_BASE}", topics_in.tf_static))
    frames = accs[topics_in.tf_static].frames if topics_in.tf_static in accs else set()
    has_cam_tf = any(p == c.FRAME_BASE and (ch == c.FRAME_CAMERA_OPTICAL or "optical" in ch) for p, ch in frames)
    has_info = topics_in.camera_info in by_topic and by_topic[topics_in.camera_info].count > 0
    if cams and has_info and not has_cam_tf:
        # replay (tools/replay.py) cannot place the camera: it warns and runs the IMU estimators only
        problems.append(Problem("warning", "no_camera_tf", f"no {c.FRAME_BASE} -> camera optical transform: replay "
                                "cannot place the camera and runs IMU-only (no vision)", topics_in.tf_static))
    errors = [p for p in problems if p.severity == "error"]
    if not reason and errors:
        reason = errors[0].line().removeprefix("error: ")
    if reader_warnings and not problems:  # pragma: no cover - every reader warning maps to a problem above
        problems.append(Problem("warning", "reader", reader_warnings[0]))
    return DoctorReport(
        path=str(path), replayable=not errors, file_bytes=st.file_bytes, complete=st.complete,
        truncated=st.truncated, chunks_ok=st.chunks_ok, chunks_bad=st.chunks_bad, bytes_lost=st.bytes_lost,
        messages=sum(r.count for r in reports), messages_read=st.raw_messages, messages_expected=expected,
        topics=tuple(reports),
        problems=tuple(problems), is_output=is_output, reason=reason,
    )


def format_report(rep: DoctorReport) -> str:
    """The human-readable text of a report."""
    lines = [f"{rep.path}: {rep.file_bytes} bytes, {rep.messages_read} messages read ({rep.messages} decoded)"
             + (f" of {rep.messages_expected} in the summary" if rep.messages_expected is not None else "")
             + ("" if rep.complete else ", NO FOOTER (incomplete file)")
             + (f", chunks ok {rep.chunks_ok} bad {rep.chunks_bad}, bytes lost {rep.bytes_lost}")]
    if rep.topics:
        w = max(len(t.topic) for t in rep.topics)
        tw = max(32, *(len(t.type_name) for t in rep.topics))
        lines.append(f"{'topic':<{w}}  {'type':<{tw}} {'count':>7} {'rate_hz':>8} {'gaps':>5} {'max_gap_s':>9} "
                     f"{'back':>5} {'dup':>5} {'nan':>5} {'sat':>5} {'badfr':>5} {'undec':>5}")
        for t in rep.topics:
            rate = f"{t.rate_hz:8.2f}" if math.isfinite(t.rate_hz) else f"{'-':>8}"
            lines.append(f"{t.topic:<{w}}  {t.type_name:<{tw}} {t.count:>7} {rate} {t.gaps:>5} {t.max_gap_s:>9.3f} "
                         f"{t.backwards:>5} {t.duplicates:>5} {t.nonfinite:>5} {t.saturated:>5} {t.bad_frames:>5} "
                         f"{t.decode_errors:>5}")
    lines.extend(p.line() for p in rep.problems)
    lines.append("replayable: yes" if rep.replayable else f"replayable: NO ({rep.reason})")
    return "\n".join(lines)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", help="the .mcap file (a field log or a replay output)")
    from tools.common import add_remap_option, positive_float

    add_remap_option(parser)
    parser.add_argument("--gyro-range-deg-s", "--gyro-range-dps", dest="gyro_range_dps", metavar="DEG_S",
                        type=positive_float,
                        default=2000.0,
                        help="gyro full scale in deg/s; samples at it count as saturated (default 2000)")
    parser.add_argument("--accel-range-g", type=positive_float, default=16.0,
                        help="accelerometer full scale in g (default 16)")
    parser.add_argument("--no-images", action="store_true", help="do not decode camera frames (faster)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.epilog = ("exit status: 0 replayable (warnings allowed), 1 not replayable or an output with NaN "
                     "estimates, 2 bad usage")


def run(args: argparse.Namespace) -> int:
    from logs.reader import parse_remap
    from tools.common import print_json

    cfg = DoctorConfig(gyro_range_rad_s=math.radians(args.gyro_range_dps),
                       accel_range_m_s2=args.accel_range_g * G_M_S2, check_images=not args.no_images)
    rep = diagnose(args.log, remap=parse_remap(args.remap), config=cfg)
    unopened = any(p.code == "open" for p in rep.problems)
    if args.json:
        print_json(rep.to_dict())  # the report object either way (replayable false, the reason)
    elif not unopened:
        print(format_report(rep))
    if unopened:  # not a log at all: no report to show, the one-line error of every command
        print(f"fieldroll: error: {rep.reason}", file=sys.stderr)
    return 0 if rep.replayable else 1

