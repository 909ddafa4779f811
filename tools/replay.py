"""``fieldroll replay``: run vision and the four estimators over a field log, write the estimates beside it.

Output log = every input message (raw copy, topics after ``--remap``; whole input chunks are copied still
compressed when their channel ids can be kept, see :meth:`logs.writer.LogWriter.copy_chunk`) plus, for E in
vision, imu, fused, smoothed: ``/fieldroll/E/rpy`` and ``/fieldroll/E/sigma`` (``geometry_msgs/Vector3Stamped``:
x roll, y pitch, z yaw, rad) at ``output_hz`` (vision at its frame rate); ``/fieldroll/fused/imu``
(``sensor_msgs/Imu``, vibration-free orientation with covariance, bias-corrected rates, frame base_link);
``/fieldroll/fused/rpy_instantaneous`` (with vibration); ``/fieldroll/diagnostics`` (flags and counters, 1 Hz
and on change); ``/fieldroll/vision/quality`` (one status per frame). MCAP metadata ``fieldroll.config`` (the
resolved configuration as TOML, key ``toml``) and ``fieldroll.version``.

No NaN in any output. Vision: the tracker's one variance (of its rotation) is the sigma of roll and pitch; its
yaw (relative to the first keyframe) has sigma :data:`UNKNOWN_SIGMA_RAD`. The smoothed yaw is the fused
filter's yaw with its sigma (the smoother does not estimate yaw). A last-line guard: a non-finite pitch, yaw or
sigma is written as 0.0 with sigma :data:`UNKNOWN_SIGMA_RAD` (``fieldroll evaluate`` ignores components with a
sigma > pi), a message with a non-finite roll is not written; both are counted in the summary
(``nonfinite_replaced``, per topic) and warned about.

Degraded modes: without a ``base_link -> camera optical`` transform in ``/tf_static`` (e.g. its chunk was lost)
the replay warns and runs the IMU estimators only (frames are reported failed until a transform arrives); without
a ``base_link -> imu`` transform the IMU is taken as aligned with base_link (warning).

Clock steps (:class:`ClockStepRemap`): for each IMU sample the offset ``log_time - header.stamp`` is tracked;
when it moves by more than ``clock_step_min_s`` from its running baseline, the IMU clock stepped: from then on
the IMU stamps are re-mapped by the step (so the estimates stay on the camera's and the truth's clock), the step
is counted (``imu_clock_steps``) and warned about. The copied input messages keep their original stamps.

Vision re-anchoring: each frame gets the fused attitude (instantaneous roll and pitch at its capture time) as
the tracker's ``attitude_hint``. A failed frame on which the tracker re-anchored its keyframe (``extra
["reanchored"]``, or a keyframe id that changed on a failed frame) is marked ``extra["reanchored"] = 1.0``; the
estimator then treats the next keyframe's chain offset as unknown.

Timing model: vision measurements are delivered to the fused estimator ``estimator.vision.latency_s`` after
capture (the tracker's processing time on the machine) and fused at their capture time; the recorded fused
output at each step is what a controller had at that moment. The vision chain starts from the estimator's
levelled instantaneous attitude at the first frame after levelling (``estimator.timing.init_s``); earlier
frames are reported as failed ("before IMU levelling"). With ``estimator.vision.levelling_bias`` (the default) it
starts at the first frame after the first IMU sample instead, from the levelling's mean accelerometer attitude so
far (keyframe mode only): the frames registered during the levelling fit the roll-axis gyro bias the levelling
needs (:mod:`fusion.levelling`, from each frame's rotation from its keyframe), and at the levelling's end the chain
is tilted (``RollTracker.relevel``) to the levelled attitude at its last frame (extrapolated back with the rates),
its earlier measurements with it, so that the chain is levelled as when it started after the levelling.
"""

from __future__ import annotations

import argparse
import dataclasses
import heapq
import math
import time
from array import array
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fusion.config import EstimatorConfig
from fusion.conventions import NS_PER_S, R_from_quat_xyzw, R_world_from_body, euler_from_R, quat_xyzw_from_R
from fusion.estimator import MAX_SPEED_M_S, Estimator, EstimatorState, flag_names
from fusion.offline import vision_series
from fusion.types import RollMeasurement
from logs import contract as c
from vision.config import RegisterConfig, TrackerConfig

HELP = "run vision and the four estimators (vision, imu, fused, smoothed) over a log; write estimates"
EXAMPLE = "fieldroll replay field.mcap -o field.replay.mcap --config replay.toml --remap /imu0:=/imu/data_raw"

ESTIMATOR_NAMES = ("vision", "imu", "fused", "smoothed")
OUTPUT_PREFIX = c.OUTPUT_PREFIX
OWN_METADATA = frozenset({"fieldroll.config", "fieldroll.version", "fieldroll.chain_level"})
"""The metadata a replay writes; an input's records of these names (an earlier replay's), and its ``input.*`` ones,
are kept as ``input.NAME`` (``input.input.NAME`` after two replays), every other input record under its own name."""
TOPIC_DIAG = "/fieldroll/diagnostics"
TOPIC_VISION_QUALITY = "/fieldroll/vision/quality"
TOPIC_FUSED_IMU = "/fieldroll/fused/imu"
TOPIC_FUSED_INST = "/fieldroll/fused/rpy_instantaneous"


TAU = 2.0 * math.pi
UNKNOWN_SIGMA_RAD = 1.0e3
"""Sigma written for a component that is not estimated or not known (any sigma > pi means 'unknown'), rad."""
CLOCK_BASELINE_GAIN = 0.01
"""Per-sample gain of the running ``log_time - stamp`` baseline (follows slow drift, not steps)."""


@dataclass
class ClockStepRemap:
    """Detect steps of a sensor clock against the log (receive) clock and re-map the stamps across them.

    ``offset = log_time_ns - t_ns`` has a baseline (its first value, then following slow drift with gain
    :data:`CLOCK_BASELINE_GAIN`); a sample whose offset differs from ``baseline + shift`` by more than
    ``min_step_ns`` starts a new shift. The re-mapped stamp is ``t_ns + shift_ns``.
    """

    min_step_ns: int
    baseline_ns: float | None = None
    shift_ns: int = 0
    steps: list[tuple[int, int]] = field(default_factory=list)
    """(stamp ns as received, step of the sensor clock ns; negative = it jumped back) of every detected step."""

    def __call__(self, t_ns: int, log_time_ns: int) -> int:
        d = log_time_ns - t_ns
        if self.baseline_ns is None:
            self.baseline_ns = float(d)
            return t_ns
        r = d - self.baseline_ns - self.shift_ns
        if self.min_step_ns > 0 and abs(r) > self.min_step_ns:
            step = int(round(r))
            self.shift_ns += step
            self.steps.append((t_ns, -step))
        else:
            self.baseline_ns += CLOCK_BASELINE_GAIN * r
        return t_ns + self.shift_ns


def topic_rpy(name: str) -> str:
    return f"/fieldroll/{name}/rpy"


def topic_sigma(name: str) -> str:
    return f"/fieldroll/{name}/sigma"


@dataclass(frozen=True, slots=True)
class ReplayConfig:
    """Configuration of ``fieldroll replay`` (TOML: top-level keys and ``[estimator.*]``/``[tracker.*]`` tables)."""

    output_hz: float = 50.0
    """Rate of the imu/fused/smoothed outputs, Hz (at most the filter rate, 1/estimator.timing.filter_period_s; 0:
    every filter step)."""
    diagnostics_hz: float = 1.0
    """Rate of ``/fieldroll/diagnostics`` (plus one message at every flag change), Hz; 0: at flag changes only."""
    clock_step_min_s: float = 0.5
    """A change of the IMU's ``log_time - stamp`` offset larger than this is a clock step (re-mapped), s; 0 off."""
    relevel_chain: bool = True
    """The vision output (the paper's chain alone) takes its absolute level from the accelerometer over the whole
    log (:func:`fusion.offline.level_chain`) instead of the fused attitude at its first frame; offline only: the
    causal imu/fused outputs and the smoother over the fused filter do not use it."""
    imu_mount_rpy_deg: tuple[float, ...] = ()
    """The IMU's mount in ``base_link`` for a log whose ``/tf_static`` has none (many bags: the IMU driver publishes
    no static transform), deg: roll, pitch, yaw of the IMU frame (``R_base_from_imu = Rz(yaw) Ry(pitch) Rx(roll)``,
    as ``fieldroll import csv --mount-rpy-deg``); empty: none (the IMU taken as aligned with base_link, warned). A
    mount in ``/tf_static`` wins over it (warned when they differ)."""
    imu_mount_xyz_m: tuple[float, ...] = ()
    """... and its position in ``base_link`` (the lever arm), m; empty: at the origin."""
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)

    def __post_init__(self) -> None:
        """Checked when built (from TOML: the error names the file and the dotted key), before any work: every
        number finite and in range (``fusion.config.check_estimator_config``; the tracker checks its own)."""
        from fusion.config import MAX_SETTING, MIN_SETTING, check_estimator_config

        for key in ("output_hz", "diagnostics_hz", "clock_step_min_s"):  # 0: every step / flag changes only / off
            v = getattr(self, key)
            if not (math.isfinite(v) and (v == 0.0 or MIN_SETTING <= v <= MAX_SETTING)):
                raise ValueError(f"{key}: {v!r} is not 0 or a finite number within {MIN_SETTING:g}..{MAX_SETTING:g}")
        for key, limit in (("imu_mount_rpy_deg", 360.0), ("imu_mount_xyz_m", 100.0)):
            v = getattr(self, key)
            if len(v) not in (0, 3) or not all(math.isfinite(x) and abs(x) <= limit for x in v):
                raise ValueError(f"{key}: {list(v)!r} is not empty or three finite numbers within +-{limit:g}")
        check_estimator_config(self.estimator)
        det = self.tracker.register.detector
        if det != RegisterConfig().detector:  # (the default is always built; checking another imports OpenCV)
            from vision import detectors

            if det not in detectors.available():
                raise ValueError(f"tracker.register.detector: {det!r} is not one of {', '.join(detectors.available())}")


@dataclass
class ReplayResult:
    """What :func:`compute_estimates` produced (in memory)."""

    imu_states: list[EstimatorState]
    fused_states: list[EstimatorState]
    smoothed: Any  # fusion.offline.Series
    vision: list[RollMeasurement]
    vision_wall_s: list[float]
    n_imu: int
    n_images: int
    duration_s: float
    counters: dict[str, int]
    warnings: list[str] = field(default_factory=list)
    timing_s: dict[str, float] = field(default_factory=dict)
    """CPU time of parts of the run (thread CPU), s: ``vision_cpu_s`` decode + tracker, ``decode_cpu_s`` of it the
    image decoding, ``smoother_cpu_s`` the RTS smoother (the estimators' IMU steps are not timed one by one:
    a clock read per sample would cost ~5 % of their time)."""
    vision_series: Any = None
    """fusion.offline.Series written on the vision topic (None: ``vision_series(vision)``)."""
    chain_level: Any = None
    """fusion.offline.ChainLevel of the re-levelled chain, or None."""
    nonfinite_replaced: dict[str, int] = field(default_factory=dict)
    """Output messages per topic in which a non-finite value was replaced (filled by :func:`_write_estimates`)."""
    input_metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    """The input's MCAP metadata records (name -> key/value), copied into the output (see :data:`OWN_METADATA`)."""


def _mounts(transforms: list[Any]) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """(R_base_from_imu, p_imu_in_base_m, R_base_from_optical) from the /tf_static transforms."""
    R_imu = p_imu = R_cam = None
    for tr in transforms:
        if tr.parent != c.FRAME_BASE:
            continue
        if tr.child == c.FRAME_IMU or "imu" in tr.child:
            R_imu = R_from_quat_xyzw(tr.quat_xyzw)
            p_imu = np.asarray(tr.translation_m, dtype=float)
        elif tr.child == c.FRAME_CAMERA_OPTICAL or "optical" in tr.child:
            R_cam = R_from_quat_xyzw(tr.quat_xyzw)
    return R_imu, p_imu, R_cam


def _configured_imu_mount(cfg: ReplayConfig, R_imu: np.ndarray | None, p_imu: np.ndarray | None,
                          warnings_: list[str]) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The IMU mount to use: ``/tf_static``'s (``R_imu``, ``p_imu``; None when it has none), else the configuration's
    ``imu_mount_*`` (``ReplayConfig``), else none; what was chosen is said in ``warnings_`` when it is not the log's."""
    if not cfg.imu_mount_rpy_deg and not cfg.imu_mount_xyz_m:
        if R_imu is None:
            warnings_.append("no base_link -> imu transform in /tf_static: IMU taken as aligned with base_link (give "
                             "imu_mount_rpy_deg in the configuration)")
        return R_imu, p_imu
    R_cfg = R_world_from_body(*(math.radians(a) for a in (cfg.imu_mount_rpy_deg or (0.0, 0.0, 0.0))))
    p_cfg = np.array(cfg.imu_mount_xyz_m, float) if cfg.imu_mount_xyz_m else np.zeros(3)
    if R_imu is None:
        return R_cfg, p_cfg
    if not (np.allclose(R_imu, R_cfg, atol=1e-6) and np.allclose(p_imu if p_imu is not None else 0.0, p_cfg)):
        warnings_.append("imu_mount_* of the configuration ignored: /tf_static has the IMU's mount, and it differs")
    return R_imu, p_imu


MAX_DISTORTION_COEFF = 1e3
"""A camera_info distortion coefficient beyond this is refused as corrupt (real lenses: well below 100)."""


def _camera_info_problem(ci: Any) -> str | None:
    """Why a CameraInfo cannot calibrate the tracker (None when it can): a positive size and a finite K with
    positive focal lengths (an uncalibrated camera publishes K = 0)."""
    K = np.asarray(ci.K, dtype=float)
    if ci.width <= 0 or ci.height <= 0:
        return f"camera_info: size {ci.width}x{ci.height} is not an image size: skipped"
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or not (K[0, 0] > 0 and K[1, 1] > 0 and K[2, 2] > 0):
        return f"camera_info: K {K.reshape(-1).tolist()} is not a camera matrix (uncalibrated?): skipped"
    D = np.asarray(ci.D, dtype=float).reshape(-1)
    if not np.all(np.abs(D) <= MAX_DISTORTION_COEFF):  # (False for NaN) every frame had failed, silently
        return (f"camera_info: distortion D {D.tolist()} is not finite or beyond {MAX_DISTORTION_COEFF:g} (a corrupt "
                "calibration): skipped")
    return None


RawSink = Callable[[tuple[str, str, Any, Any]], None]
"""Receives every raw ``(topic, type_name, message, schema)`` of the input in file order (see ``iter_raw``)."""


class _PerMessage:
    """A :class:`logs.reader.RawCopier` handing every message to a :data:`RawSink` (never whole chunks)."""

    def __init__(self, sink: RawSink) -> None:
        self._sink = sink

    def chunk(self, *_args: Any) -> bool:
        return False

    def message(self, item: tuple[str, str, Any, Any]) -> None:
        self._sink(item)


class _InputCopy:
    """Copies the input into writer ``w`` while it is read (a :class:`logs.reader.RawCopier`): whole chunks as
    they are when :meth:`logs.writer.LogWriter.copy_chunk` can (same channel ids, no topic renamed), the others
    message by message (no re-encoding either way). Messages on :data:`OUTPUT_PREFIX` topics (the estimates of an
    earlier replay, when the input is a replay's output) are not copied: the output's are this replay's alone;
    ``dropped`` counts them. ``n`` counts the messages copied, ``chunks_verbatim`` the chunks copied whole."""

    def __init__(self, w: Any) -> None:
        self.w = w
        self.n = 0
        self.dropped = 0
        self.chunks_verbatim = 0
        self._channels: dict[tuple[str, int], int] = {}  # (topic, input channel id) -> output channel id

    def chunk(self, chunk: Any, records: list[Any], offsets: list[int], channels: dict[int, Any],
              schemas: dict[int, Any], remap: dict[str, str]) -> bool:
        from mcap.records import Message

        for r in records:  # a chunk holding earlier estimates goes message by message (they are dropped there)
            if isinstance(r, Message) and r.channel_id in channels:
                topic = channels[r.channel_id].topic
                if remap.get(topic, topic).startswith(OUTPUT_PREFIX):
                    return False
        if not self.w.copy_chunk(chunk, records, offsets, channels, schemas, remap):
            return False
        self.n += sum(1 for r in records if isinstance(r, Message))
        self.chunks_verbatim += 1
        return True

    def message(self, item: tuple[str, str, Any, Any]) -> None:
        topic, _type_name, msg, schema = item
        if topic.startswith(OUTPUT_PREFIX):
            self.dropped += 1
            return
        key = (topic, msg.channel_id)
        ch = self._channels.get(key)
        if ch is None:
            ch = self._channels[key] = (self.w.channel_id(topic, "", "", b"", "cdr") if schema is None else
                                        self.w.channel_id(topic, schema.name, schema.encoding, schema.data, "cdr"))
        self.w.write_channel(topic, ch, msg.data, msg.log_time, msg.publish_time)
        self.n += 1


def _reader(path: str, remap: dict[str, str] | None, raw_sink: RawSink | _InputCopy | None) -> Any:
    """A :class:`logs.reader.LogReader`; with ``raw_sink`` (a :data:`RawSink` or an :class:`_InputCopy`), its raw
    pass also hands the whole input to it, so that the input is copied in the same pass that is decoded (one
    read of the file)."""
    from logs.reader import LogReader

    if raw_sink is None:
        return LogReader(path, remap=remap)
    copy_to = raw_sink if isinstance(raw_sink, _InputCopy) else _PerMessage(raw_sink)

    class _TeeReader(LogReader):
        def iter_raw(self, topics: set[str] | None = None, *, copy_to: Any = copy_to) -> Any:
            return super().iter_raw(topics, copy_to=copy_to)

    return _TeeReader(path, remap=remap)


def compute_estimates(in_path: str, cfg: ReplayConfig, *, remap: dict[str, str] | None = None,
                      show_progress: bool = False, run_vision: bool = True,
                      raw_sink: RawSink | _InputCopy | None = None) -> ReplayResult:
    """Read a log and run the tracker and the four estimators (no output written; ``raw_sink`` gets every
    input message as it is read)."""
    from fusion.offline import smoothed_series
    from logs.errors import LogFormatError
    from tools.common import progress
    from vision.errors import ImageDecodeError
    from vision.images import decode_image
    from vision.tracker import RollTracker

    tp = c.InputTopics()
    reader = _reader(in_path, remap, raw_sink)
    wanted = {tp.imu, tp.image_compressed, tp.image_raw, tp.camera_info, tp.tf_static, tp.odom}
    ecfg = cfg.estimator
    lat_ns = int(round(ecfg.vision.latency_s * NS_PER_S))
    max_gap_ns = int(round(ecfg.timing.max_gap_s * NS_PER_S))
    transforms: list[Any] = []
    cam_info: Any = None
    imu_est: Estimator | None = None
    fused_est: Estimator | None = None
    R_imu: np.ndarray | None = None
    tracker: Any = None
    queue: deque[tuple[int, RollMeasurement]] = deque()
    imu_states: list[EstimatorState] = []
    fused_states: list[EstimatorState] = []
    vision: list[RollMeasurement] = []
    vision_wall: list[float] = []
    vision_cpu = [0.0, 0.0]  # thread CPU time of decoding + tracking, of decoding alone, s
    warnings_: list[str] = []
    n_imu = n_img = n_odom_bad = 0
    n_bad_size = [0]  # frames whose size is not camera_info's
    t_first = t_last = None
    clock = ClockStepRemap(int(round(cfg.clock_step_min_s * NS_PER_S)))
    last_kf: list[int | None] = [None]  # keyframe id of the last measurement (re-anchor detection)
    no_mount_warned = False
    # the IMU samples as flat arrays for the offline chain levelling (48 bytes a sample: an hour at 200 Hz is ~35 MB),
    # kept only when the levelling can run
    keep_imu = cfg.relevel_chain and run_vision
    imu_t = array("q")
    imu_g = array("d")
    imu_a = array("d")
    odom_l: list[tuple[int, float]] = []

    def hint_at(t_ns: int) -> tuple[float, float]:
        """The fused instantaneous (roll, pitch) extrapolated to ``t_ns`` with the last rates (while the fused
        estimator levels: its mean accelerometer attitude so far)."""
        if not fused_states:
            assert fused_est is not None
            st = fused_est.state
            return st.roll_inst_rad, st.pitch_inst_rad
        st = fused_states[-1]
        dt = (t_ns - st.t_ns) / NS_PER_S
        return st.roll_inst_rad + st.rate_rad_s[0] * dt, st.pitch_inst_rad + st.rate_rad_s[1] * dt

    def process_frame(fr: Any) -> None:
        t0, c0 = time.perf_counter(), time.thread_time()
        try:
            gray = decode_image(fr.data, fr.format, encoding=fr.encoding, width=fr.width, height=fr.height,
                                step=fr.step)
        except ImageDecodeError as e:
            m = RollMeasurement(t_ns=fr.t_ns, ok=False, reason=f"decode: {e}")
        else:
            vision_cpu[1] += time.thread_time() - c0
            if gray.shape[:2] != (cam_info.height, cam_info.width):  # one odd frame fails, the replay goes on
                m = RollMeasurement(t_ns=fr.t_ns, ok=False, reason=f"frame size {gray.shape[1]}x{gray.shape[0]} is "
                                    f"not camera_info's {cam_info.width}x{cam_info.height}")
                n_bad_size[0] += 1
            else:
                # compared with the registrations only when fresh: across an IMU gap or a re-levelling the hint is the
                # last state extrapolated with its last rate (a 6 s gap refused 18 good frames)
                fresh = bool(fused_states) and fr.t_ns - fused_states[-1].t_ns <= max_gap_ns
                m = tracker.feed(fr.t_ns, gray, attitude_hint=hint_at(fr.t_ns), hint_levelled=fresh)
            if not m.ok and (m.extra.get("reanchored") or "re-anchored" in (m.reason or "")
                             or (last_kf[0] is not None and m.keyframe_id != last_kf[0])):
                m.extra["reanchored"] = 1.0
            last_kf[0] = m.keyframe_id
        vision_wall.append(time.perf_counter() - t0)
        vision_cpu[0] += time.thread_time() - c0
        vision.append(m)
        queue.append((m.t_ns + lat_ns, m))

    def make_tracker(t_frame_ns: int) -> bool:
        nonlocal tracker, no_mount_warned
        _, _, R_cam = _mounts(transforms)
        if R_cam is None:
            if not no_mount_warned:
                warnings_.append(f"no base_link -> camera optical transform in {tp.tf_static}: vision off, "
                                 "IMU-only (fused = imu) until one arrives")
                no_mount_warned = True
            return False
        # the first keyframe's attitude: the IMU-levelled instantaneous attitude at the frame's capture time (or the
        # levelling's mean attitude so far)
        roll0, pitch0 = hint_at(t_frame_ns)
        tracker = RollTracker(cfg.tracker, K=cam_info.K, D=cam_info.D, image_size=(cam_info.width, cam_info.height),
                              R_base_from_optical=R_cam, initial_roll_rad=roll0, initial_pitch_rad=pitch0)
        return True

    def remapped() -> Any:
        """(effective sensor time, record) in sensor-time order, IMU stamps re-mapped across clock steps
        *before* the re-ordering buffer (the same bounded merge as ``LogReader.records``)."""
        heap: list[tuple[int, int, Any]] = []
        window = reader.reorder_window_ns
        watermark: int | None = None
        for k, r in enumerate(reader.records(wanted, sensor_order=False, imu_tuples=True)):
            t_eff = clock(r.t_ns, r.log_time_ns) if r.topic == tp.imu else r.t_ns
            watermark = t_eff if watermark is None else max(watermark, t_eff)
            heapq.heappush(heap, (t_eff, k, r))
            while heap and heap[0][0] <= watermark - window:
                t_out, _, r_out = heapq.heappop(heap)
                yield t_out, r_out
        while heap:
            t_out, _, r_out = heapq.heappop(heap)
            yield t_out, r_out

    unit_samples: list[tuple[float, ...]] | None = []  # the first finite IMU samples (unit check), then None

    def check_units(t_ns: int) -> None:
        """The IMU's units from its first samples (``logs.contract.imu_units_problems``): an accelerometer not in
        m/s^2 is an error (every attitude would be wrong: 54 deg mean in g), a gyro too fast for a vehicle a warning."""
        nonlocal unit_samples
        assert unit_samples is not None
        if unit_samples:
            err, warn = c.imu_units_problems(np.array(unit_samples))
            if err:
                raise LogFormatError(err, path=in_path, topic=tp.imu, t_ns=t_ns)
            if warn:
                warnings_.append(f"{tp.imu}: {warn}")
        unit_samples = None

    g2max, a2max = ecfg.imu.gyro_range_rad_s**2, ecfg.imu.accel_range_m_s2**2
    accepted = tp.types()
    respaced_n = [0, 0]  # IMU samples re-spaced (a batch-stamping driver), exact duplicates dropped

    def respaced(stream: Any) -> Any:
        """IMU samples sharing one stamp with different values (a driver stamping each FIFO or USB read with the read
        time) spread evenly over the interval since the previous stamp, the last at the stamp: the estimator drops
        a repeated stamp, and half or more of such an IMU's samples were lost. An exact duplicate (same stamp, same
        values: a message delivered twice) stays dropped. Other records pass through (a held batch is at most one
        stamp interval late)."""
        held: list[tuple[int, Any]] = []
        after: list[tuple[int, Any]] = []  # other records that came after the held samples (kept in order)
        last: int | None = None  # the stamp of the last IMU sample passed on
        per_sample: int | None = None  # the last batch's interval per sample, ns (for a batch after a gap)

        def flush() -> Any:
            nonlocal last, per_sample
            n, t_b = len(held), held[0][0]
            start = last
            if n > 1 and start is not None and t_b - start > max_gap_ns:
                # after a gap: over the interval such a batch takes (spread over the gap, the estimator saw several
                # short gaps instead of one, and no reset after a long one)
                start = t_b - n * per_sample if per_sample is not None else None
            if n == 1 or start is None or start >= t_b:
                yield from held
            else:
                respaced_n[0] += n - 1
                if last is not None and t_b - last <= max_gap_ns:
                    per_sample = (t_b - last) // n
                for i, (_, r) in enumerate(held):
                    yield start + (i + 1) * (t_b - start) // n, r
            last = t_b
            held.clear()
            yield from after
            after.clear()

        for t, r in stream:
            if r.topic != tp.imu:
                if held:
                    after.append((t, r))
                else:
                    yield t, r
                continue
            if held and t == held[0][0]:  # (records of the same stamp between its samples wait in after)
                v, h = r.value, held[-1][1].value
                if v.gyro_rad_s == h.gyro_rad_s and v.accel_m_s2 == h.accel_m_s2:
                    respaced_n[1] += 1
                    continue
                held.append((t, r))
                continue
            if held:
                yield from flush()
            held.append((t, r))
        if held:
            yield from flush()

    for t_eff, rec in progress(respaced(remapped()), desc="replay", enabled=show_progress, unit="msg"):
        topic = rec.topic
        if rec.type_name not in accepted[topic]:  # e.g. a wrong --remap
            raise LogFormatError(f"carries {rec.type_name or 'an unknown type'}, the contract's type is "
                                 f"{accepted[topic][0]}", path=in_path, topic=topic, t_ns=rec.t_ns)
        t_last = rec.t_ns if t_last is None else max(t_last, rec.t_ns)
        if t_first is None:
            t_first = rec.t_ns
        if topic == tp.imu:
            s = rec.value
            if imu_est is None:
                R_imu, p_imu, _ = _mounts(transforms)
                R_imu, p_imu = _configured_imu_mount(cfg, R_imu, p_imu, warnings_)
                imu_est = Estimator(ecfg, R_body_from_imu=R_imu, p_imu_in_body_m=p_imu, use_vision=False)
                fused_est = Estimator(ecfg, R_body_from_imu=R_imu, p_imu_in_body_m=p_imu, store_history=True)
            assert fused_est is not None
            n_imu += 1
            t = t_eff
            while queue and queue[0][0] <= t:
                fused_est.feed_roll(queue.popleft()[1])
            gyro, acc = s.gyro_rad_s, s.accel_m_s2  # float tuples (logs.reader.ImuTuple)
            if unit_samples is not None:
                if math.isfinite(sum(gyro) + sum(acc)):
                    unit_samples.append((*gyro, *acc))
                if len(unit_samples) >= c.UNIT_CHECK_SAMPLES:
                    check_units(rec.t_ns)
            # the offline levelling gets the samples the estimators accept (finite, within the sensor's range)
            if keep_imu and (gyro[0] * gyro[0] + gyro[1] * gyro[1] + gyro[2] * gyro[2] <= g2max
                             and acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2] <= a2max):
                imu_t.append(t)
                imu_g.extend(gyro)
                imu_a.extend(acc)
            st = imu_est.feed_imu(t, gyro, acc)
            if st is not None:
                imu_states.append(st)
            st = fused_est.feed_imu(t, gyro, acc)
            if st is not None:
                fused_states.append(st)
                if len(fused_states) == 1 and tracker is not None and tracker.chain_t_ns is not None:
                    # the chain started during the levelling from a rough attitude: level it at its last frame,
                    # and its measurements so far with it, back to the chain's start (a re-anchor starts a new chain;
                    # the vision output is the chains' measurements). Copies still queued for the estimator are
                    # captured before the levelling's end: it rejects them as stale.
                    Rc = tracker.relevel(*hint_at(tracker.chain_t_ns))
                    if Rc is not None:
                        for i in range(len(vision) - 1, -1, -1):
                            mv = vision[i]
                            if mv.ok and math.isfinite(mv.roll_rad + mv.pitch_rad + mv.yaw_rad):
                                r_, p_, y_ = euler_from_R(Rc @ R_world_from_body(mv.roll_rad, mv.pitch_rad,
                                                                                 mv.yaw_rad))
                                vision[i] = dataclasses.replace(mv, roll_rad=r_, pitch_rad=p_, yaw_rad=y_)
                            if mv.extra and mv.extra.get("reanchored"):
                                break
        elif topic in (tp.image_compressed, tp.image_raw):
            n_img += 1
            if not run_vision:
                continue
            fr = rec.value
            if tracker is None:
                early = (ecfg.vision.levelling_bias and cfg.tracker.mode == "keyframe" and fused_est is not None
                         and math.isfinite(fused_est.state.roll_inst_rad))
                if not (fused_states or early) or cam_info is None:
                    m = RollMeasurement(t_ns=fr.t_ns, ok=False, reason="before IMU levelling or camera_info")
                    vision.append(m)
                    vision_wall.append(0.0)
                    continue
                if not make_tracker(fr.t_ns):
                    vision.append(RollMeasurement(t_ns=fr.t_ns, ok=False, reason="no camera mount in /tf_static"))
                    vision_wall.append(0.0)
                    continue
            process_frame(fr)
        elif topic == tp.camera_info:
            if cam_info is None:
                bad_ci = _camera_info_problem(rec.value)
                if bad_ci is None:
                    cam_info = rec.value
                elif bad_ci not in warnings_:
                    warnings_.append(bad_ci)
        elif topic == tp.tf_static:
            transforms.extend(rec.value)
        elif topic == tp.odom:
            if not abs(rec.value.speed_m_s) <= MAX_SPEED_M_S:  # NaN or corrupt: the estimators ignore it too
                n_odom_bad += 1
                continue
            odom_l.append((rec.t_ns, rec.value.speed_m_s))
            if imu_est is not None and fused_est is not None:
                imu_est.feed_odom(rec.t_ns, rec.value.speed_m_s)
                fused_est.feed_odom(rec.t_ns, rec.value.speed_m_s)
    if respaced_n[0]:
        warnings_.append(f"{tp.imu}: {respaced_n[0]} samples shared a stamp with the one before (an IMU stamping its "
                         "samples in batches): spread evenly over the interval since the previous stamp")
    if respaced_n[1]:
        warnings_.append(f"{tp.imu}: {respaced_n[1]} exact duplicate samples (same stamp and values) dropped")
    if unit_samples:  # fewer samples than the check's count
        check_units(t_last or 0)
    if imu_est is None or fused_est is None:
        from logs.reader import remap_hint

        raise LogFormatError("no IMU samples" + remap_hint(tp.imu, reader.stats.topic_types, c.TYPE_IMU, remap),
                             path=in_path, topic=tp.imu)
    for t_step, step in clock.steps:
        warnings_.append(f"{tp.imu}: clock stepped {step / NS_PER_S:+.3f} s at stamp {t_step} ns (against the log "
                         "time): later IMU stamps re-mapped by the opposite amount")
    unused = sorted(set(remap or {}) - reader.stats.recorded_topics)
    if unused:  # a typo in --remap would otherwise go unnoticed until a topic is missing
        warnings_.append(f"--remap of {', '.join(unused)}: no such topic in the log")
    if n_bad_size[0]:
        warnings_.append(f"{n_bad_size[0]} camera frame(s) not of camera_info's size: not registered")
    if n_odom_bad:
        warnings_.append(f"{tp.odom}: {n_odom_bad} message(s) with a NaN/Inf speed or one above {MAX_SPEED_M_S:g} m/s "
                         "ignored")
    if run_vision and n_img and tracker is None and not no_mount_warned:
        why = (f"no usable {tp.camera_info} (the intrinsics)" if cam_info is None else
               "no frame after the IMU levelling (the log's first second)")
        warnings_.append(f"{n_img} camera frames but {why}: vision not run")
    while queue:
        fused_est.feed_roll(queue.popleft()[1])
    cs = time.thread_time()
    # the smoother runs over the fused filter's stored predictions (its definition); the vision output, the
    # paper's chain alone, takes its absolute level from the accelerometer over the whole log (offline: the
    # causal fused filter cannot wait for it, and with the heading-rotating chain offsets it does not need it)
    smoothed = smoothed_series(fused_est)
    cs = time.thread_time() - cs
    vis_series = level = None
    if keep_imu and any(m.ok for m in vision):
        from fusion.offline import ImuArrays, level_chain

        arr = ImuArrays(np.frombuffer(imu_t, dtype=np.int64), np.frombuffer(imu_g).reshape(-1, 3),
                        np.frombuffer(imu_a).reshape(-1, 3))
        lev, level = level_chain(arr, vision, cfg=ecfg, odom=odom_l, R_body_from_imu=R_imu, p_imu_in_body_m=p_imu)
        if level is not None:
            vis_series = vision_series(lev, ecfg, level_sigma_rad=level.sigma_rad)
        else:
            warnings_.append("vision chain not re-levelled against the accelerometer (too few usable gravity "
                             "windows overlap it): the vision output keeps the fused attitude at its first frame")
    fc = fused_est.counters
    if fc.accel_clipped:
        levels = ", ".join(f"{ax} +-{lv:.3f}" for ax, lv in zip("xyz", fused_est.accel_clip_levels_m_s2, strict=True)
                           if 0.0 < lv < math.inf)
        warnings_.append(f"{tp.imu}: the accelerometer clipped in {fc.accel_clipped} samples (at {levels} m/s^2): "
                         f"{fc.accel_clipped_windows} accelerometer windows held them, their clipped axis restored "
                         f"from gravity's norm ({fc.accel_rejected_clipped} not fused: more than one axis clipped, or "
                         "one that carries little of gravity); estimator.imu.accel_clip_m_s2 sets the full scale")
    if fc.accel_lowpass_windows and ecfg.accel.lowpass_mode == "auto" and odom_l:
        warnings_.append(f"{tp.imu}: the accelerometer's window path rejected so many windows that its low-pass path "
                         f"measured {fc.accel_lowpass_windows} of them (flag accel_lowpass; a vehicle with odometry "
                         "under heavy vibration, or a hand-held IMU), without the lateral constraint")
    dur = ((t_last or 0) - (t_first or 0)) / NS_PER_S
    counters = dict(fused_est.counters._asdict())
    counters["imu_clock_steps"] = len(clock.steps)
    timing = {"vision_cpu_s": vision_cpu[0], "decode_cpu_s": vision_cpu[1], "smoother_cpu_s": cs}
    return ReplayResult(imu_states, fused_states, smoothed, vision, vision_wall, n_imu, n_img, dur, counters,
                        warnings_, timing_s=timing, vision_series=vis_series, chain_level=level,
                        input_metadata=dict(reader.stats.metadata))


def _decimate(states: list[EstimatorState], hz: float) -> list[EstimatorState]:
    if hz <= 0 or not states:
        return states
    period = int(round(NS_PER_S / hz))
    out = []
    next_t = states[0].t_ns
    for s in states:
        if s.t_ns >= next_t - period // 100:
            out.append(s)
            next_t = s.t_ns + period
    return out


def _diag_values(st: EstimatorState) -> dict[str, Any]:
    d: dict[str, Any] = {"flags": ",".join(flag_names(st.flags)) or "none",
                         "roll_deg": f"{math.degrees(st.roll_rad):.4f}",
                         "sigma_roll_deg": f"{math.degrees(st.sigma_roll_rad):.4f}",
                         "gyro_bias_deg_s": ",".join(f"{math.degrees(b):.4f}" for b in st.gyro_bias_rad_s)}
    d.update(st.counters._asdict())
    return d


def _write_estimates(w: Any, res: ReplayResult, cfg: ReplayConfig) -> dict[str, int]:
    """Metadata and every estimate topic into the open writer ``w``; returns messages per topic written so far."""
    from tools import __version__
    from tools.config_io import to_toml

    fused = _decimate(res.fused_states, cfg.output_hz)
    imu = _decimate(res.imu_states, cfg.output_hz)
    sm = res.smoothed
    keep = _decimate_idx(sm.t_ns, cfg.output_hz)
    replaced: dict[str, int] = {}

    def checked(topic: str, angles: tuple[float, ...], sigmas: tuple[float, ...]) -> tuple[tuple[float, ...],
                                                                                            tuple[float, ...]] | None:
        """Angles and sigmas with every non-finite pitch/yaw/sigma replaced (0.0 / UNKNOWN_SIGMA_RAD); None
        (message not written) for a non-finite roll. Both counted in ``replaced``."""
        fin = math.isfinite
        if (fin(angles[0]) and fin(angles[1]) and fin(angles[2]) and fin(sigmas[0]) and fin(sigmas[1])
                and fin(sigmas[2])):
            return angles, sigmas  # the common case, as given (the writer converts to float)
        a = tuple(float(v) for v in angles)
        sg = tuple(float(v) for v in sigmas)
        if all(map(math.isfinite, a)) and all(map(math.isfinite, sg)):
            return a, sg
        replaced[topic] = replaced.get(topic, 0) + 1
        if not math.isfinite(a[0]):
            return None
        bad = [k for k in range(3) if not (math.isfinite(a[k]) and math.isfinite(sg[k]))]
        a = tuple(0.0 if k in bad else a[k] for k in range(3))
        sg = tuple(UNKNOWN_SIGMA_RAD if k in bad else sg[k] for k in range(3))
        return a, sg

    def finite(topic: str, angles: tuple[float, ...], sigmas: tuple[float, ...]) -> tuple[tuple[float, ...],
                                                                                           tuple[float, ...]] | None:
        """:func:`checked`, with roll and yaw wrapped to [-pi, pi] (``math.remainder``: exactly the value given
        within that range, where ``fusion.conventions.wrap_angle_rad``'s atan2 may move the last bit)."""
        f = checked(topic, angles, sigmas)
        if f is None:
            return None
        a, sg = f
        return (math.remainder(a[0], TAU), a[1], math.remainder(a[2], TAU)), sg

    for name, data in res.input_metadata.items():  # provenance (simulation, import); an earlier replay's as input.*
        w.add_metadata(f"input.{name}" if name in OWN_METADATA or name.startswith("input.") else name, data)
    w.add_metadata("fieldroll.config", {"toml": to_toml(cfg)})
    w.add_metadata("fieldroll.version", {"version": __version__})
    for name, states in (("imu", imu), ("fused", fused)):
        for s in states:
            f = finite(topic_rpy(name), (s.roll_rad, s.pitch_rad, s.yaw_rad),
                       (s.sigma_roll_rad, s.sigma_pitch_rad, s.sigma_yaw_rad))
            if f is None:
                continue
            a, sg = f
            w.write_vector3(topic_rpy(name), s.t_ns, a)
            w.write_vector3(topic_sigma(name), s.t_ns, sg)
    # the step's mean rate: the gyro's white noise over one filter step (its bias uncertainty, small once the filter
    # has converged, is not in it); all zeros would read as 'unknown' in sensor_msgs/Imu
    rate_var = cfg.estimator.imu.gyro_noise_rad_s_rthz**2 / cfg.estimator.timing.filter_period_s
    rate_cov = [rate_var, 0.0, 0.0, 0.0, rate_var, 0.0, 0.0, 0.0, rate_var]
    for s in fused:
        f = finite(TOPIC_FUSED_INST, (s.roll_inst_rad, s.pitch_inst_rad, s.yaw_rad),
                   (s.sigma_roll_rad, s.sigma_pitch_rad, s.sigma_yaw_rad))
        if f is not None:
            w.write_vector3(TOPIC_FUSED_INST, s.t_ns, f[0])
        f = finite(TOPIC_FUSED_IMU, (s.roll_rad, s.pitch_rad, s.yaw_rad),
                   (s.sigma_roll_rad, s.sigma_pitch_rad, s.sigma_yaw_rad))
        if f is None:
            continue
        a, sg = f
        q = quat_xyzw_from_R(R_world_from_body(*a))
        # the yaw is relative to the start (gyro-integrated, no absolute heading): 'not estimated' for a consumer of
        # the orientation (robot_localization would take a small variance as a world-frame heading)
        cov = [sg[0]**2, 0, 0, 0, sg[1]**2, 0, 0, 0, UNKNOWN_SIGMA_RAD**2]
        rate = [float(v) if math.isfinite(v) else 0.0 for v in s.rate_rad_s]
        w.write_imu(TOPIC_FUSED_IMU, s.t_ns, rate, (0.0, 0.0, 0.0), frame_id=c.FRAME_BASE,
                    orientation_xyzw=q, orientation_cov=cov, gyro_cov=rate_cov, accel_cov=[-1.0] + [0.0] * 8)
    # the smoother does not estimate yaw: the smoothed yaw is the fused filter's (gyro-integrated) yaw
    if fused and len(keep):
        ft = np.array([s.t_ns for s in res.fused_states], dtype=np.int64)
        fy = np.unwrap([s.yaw_rad for s in res.fused_states])
        fsy = np.array([s.sigma_yaw_rad for s in res.fused_states])
        idx = np.clip(np.searchsorted(ft, sm.t_ns[keep]), 0, len(ft) - 1)
        sm_yaw = np.angle(np.exp(1j * np.interp(sm.t_ns[keep].astype(float), ft.astype(float), fy)))
        sm_sigma_yaw = fsy[idx]
    else:
        sm_yaw = sm_sigma_yaw = np.full(len(keep), math.nan)
    for j, i in enumerate(keep):
        t = int(sm.t_ns[i])
        f = finite(topic_rpy("smoothed"), (sm.roll_rad[i], sm.pitch_rad[i], sm_yaw[j]),
                   (sm.sigma_roll_rad[i], sm.sigma_pitch_rad[i], sm_sigma_yaw[j]))
        if f is None:
            continue
        a, sg = f
        w.write_vector3(topic_rpy("smoothed"), t, a)
        w.write_vector3(topic_sigma("smoothed"), t, sg)
    vs = res.vision_series if res.vision_series is not None else vision_series(res.vision, cfg.estimator)
    if res.chain_level is not None:
        w.add_metadata("fieldroll.chain_level", {"tilt_x_rad": repr(res.chain_level.tilt_x_rad),
                                                 "tilt_y_rad": repr(res.chain_level.tilt_y_rad),
                                                 "n_windows": str(res.chain_level.n_windows)})
    for i in range(len(vs)):
        t = int(vs.t_ns[i])
        # the tracker gives one variance for its rotation: used for pitch too; its yaw is relative to the first
        # keyframe (no absolute reference), so the yaw sigma is 'unknown'
        f = finite(topic_rpy("vision"), (vs.roll_rad[i], vs.pitch_rad[i], vs.yaw_rad[i]),
                   (vs.sigma_roll_rad[i], vs.sigma_roll_rad[i], UNKNOWN_SIGMA_RAD))
        if f is None:
            continue
        a, sg = f
        w.write_vector3(topic_rpy("vision"), t, a)
        w.write_vector3(topic_sigma("vision"), t, sg)
    for m in res.vision:
        w.write_diagnostics(TOPIC_VISION_QUALITY, m.t_ns, "fieldroll/vision", 0 if m.ok else 1,
                            "ok" if m.ok else (m.reason or "failed"),
                            {"ok": m.ok, "reason": m.reason, "matches": m.matches, "inliers": m.inliers,
                             "rms_px": f"{m.reprojection_rms_px:.4f}", "keyframe_id": m.keyframe_id,
                             "var_rad2": f"{m.var_rad2:.6g}", "method": m.method})
    last_flags: int | None = None
    next_t = None
    period = int(round(NS_PER_S / cfg.diagnostics_hz)) if cfg.diagnostics_hz > 0 else None
    for s in res.fused_states:
        due = next_t is None or (period is not None and s.t_ns >= next_t)
        if due or s.flags != last_flags:
            names = flag_names(s.flags)
            bad = [n for n in names if n in ("vision_rejected", "accel_rejected", "input_rejected", "gap")]
            level = 1 if (bad or s.initialising) else 0
            w.write_diagnostics(TOPIC_DIAG, s.t_ns, "fieldroll/estimator", level, ",".join(names) or "ok",
                                _diag_values(s))
            last_flags = s.flags
            if due:
                next_t = s.t_ns + (period or 0)
    counts = dict(w.counts)
    for topic, n in replaced.items():
        res.warnings.append(f"{topic}: {n} messages had a non-finite angle or sigma (written as 0.0 / "
                            f"{UNKNOWN_SIGMA_RAD:g} rad 'unknown')")
    res.nonfinite_replaced.update(replaced)
    return counts


def _decimate_idx(t_ns: np.ndarray, hz: float) -> list[int]:
    if len(t_ns) == 0:
        return []
    if hz <= 0:
        return list(range(len(t_ns)))
    period = int(round(NS_PER_S / hz))
    out = []
    next_t = int(t_ns[0])
    for i, t in enumerate(t_ns.tolist()):
        if t >= next_t - period // 100:
            out.append(i)
            next_t = t + period
    return out


def replay(in_path: str, out_path: str, cfg: ReplayConfig | None = None, *, remap: dict[str, str] | None = None,
           force: bool = False, show_progress: bool = False) -> dict[str, Any]:
    """Run a replay end to end; returns a summary dict (what ``--json`` prints)."""
    from logs.writer import check_output_path

    cfg = cfg or ReplayConfig()
    check_output_path(out_path, force=force, inputs=(in_path,))
    from logs.writer import LogWriter

    t0, c0 = time.perf_counter(), time.thread_time()
    with LogWriter(out_path, force=force) as w:
        copier = _InputCopy(w)  # the input is copied while it is read (one pass over the file)
        try:
            res = compute_estimates(in_path, cfg, remap=remap, show_progress=show_progress, raw_sink=copier)
        except (np.linalg.LinAlgError, ArithmeticError) as e:  # one line naming the log, not numpy's bare words
            raise ValueError(f"{in_path}: the estimators failed on this log ({type(e).__name__}: {e}); a "
                             "configuration value far from its documented range?") from e
        t1, c1 = time.perf_counter(), time.thread_time()
        counts = _write_estimates(w, res, cfg)
        counts["input_messages"] = copier.n
        counts["input_chunks_copied_whole"] = copier.chunks_verbatim
        counts["input_estimates_dropped"] = copier.dropped
    t2, c2 = time.perf_counter(), time.thread_time()
    warnings_ = list(res.warnings)
    if copier.dropped:
        warnings_.append(f"the input already carries {copier.dropped} estimate messages on {OUTPUT_PREFIX}* topics "
                         "(an earlier replay's output?): not copied; the output's estimates are this replay's alone")
    n_ok = sum(1 for m in res.vision if m.ok)
    return {"input": in_path, "output": out_path, "duration_s": res.duration_s, "imu_samples": res.n_imu,
            "images": res.n_images, "vision_ok": n_ok, "vision_failed": len(res.vision) - n_ok,
            "wall_s": t2 - t0, "compute_wall_s": t1 - t0, "write_wall_s": t2 - t1,
            "cpu_s": {"read_copy_estimate_track": c1 - c0, "vision_decode_track": res.timing_s["vision_cpu_s"],
                      "vision_decode": res.timing_s["decode_cpu_s"], "smoother": res.timing_s["smoother_cpu_s"],
                      "write_estimates": c2 - c1, "total": c2 - c0},
            "realtime_factor": res.duration_s / (t2 - t0) if t2 > t0 else math.nan,
            "vision_wall_s_mean": float(np.mean(res.vision_wall_s)) if res.vision_wall_s else math.nan,
            "counters": res.counters, "messages_written": counts, "warnings": warnings_,
            "nonfinite_replaced": res.nonfinite_replaced}


def configure(p: argparse.ArgumentParser) -> None:
    from tools.common import add_remap_option, mcap_path

    p.add_argument("input", metavar="IN.mcap", help="field log (input contract, see logs/contract.py)")
    p.add_argument("-o", "--output", required=True, type=mcap_path, metavar="OUT.mcap",
                   help="output log (written atomically)")
    p.add_argument("--config", metavar="FILE.toml", help="replay configuration (unknown keys are errors)")
    add_remap_option(p)
    p.add_argument("--force", action="store_true", help="overwrite an existing output")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from logs.reader import parse_remap
    from tools.common import print_json
    from tools.config_io import load_config

    cfg = load_config(args.config, ReplayConfig) if args.config else ReplayConfig()
    remap = parse_remap(args.remap)
    summary = replay(args.input, args.output, cfg, remap=remap, force=args.force, show_progress=not args.json)
    if args.json:
        print_json(summary)
    else:
        print(f"wrote {summary['output']}: {summary['duration_s']:.1f} s of log in {summary['wall_s']:.1f} s "
              f"({summary['realtime_factor']:.1f}x real time); {summary['imu_samples']} IMU samples, "
              f"{summary['images']} images ({summary['vision_ok']} registered)")
        cnt = summary["counters"]
        print("fused: " + ", ".join(f"{k}={v}" for k, v in cnt.items() if v))
        for wmsg in summary["warnings"]:
            print(f"warning: {wmsg}")
    return 0
