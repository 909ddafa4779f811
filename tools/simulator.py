"""The field simulator: a tractor driving over a planar field, seen by a monocular camera and a MEMS IMU.

Everything here is deterministic per :attr:`SimConfig.seed`. The motion is a set of *analytic* functions of
time (terrain attitude as a function of distance travelled, steering, an optional headland turn, vibration as
sums of sinusoids), so that the IMU's angular rate and specific force are exact derivatives of the attitude and
position that the camera is rendered from. Frames, Euler order and signs are those of
:mod:`fusion.conventions`.

World model
-----------
* World frame: local level, z up; the visible ground is the plane ``z = 0`` (the large-scale field is planar
  and level; the vehicle's roll and pitch come from local unevenness under its wheels, as in the seed paper).
* ``base_link`` origin: on the ground at the roll centre; the vehicle drives along world +x along a crop row
  (rows run along x, 0.75 m apart), with small steering corrections, optionally a 180 deg headland turn
  centred in the run.
* Vehicle attitude (what a level ruler reads): ``R_world_from_body(roll, pitch, yaw)``; the instantaneous
  attitude adds vibration in the body frame: ``R_inst = R_vehicle @ R_world_from_body(d_roll, d_pitch, d_yaw)``.
* IMU and camera are rigidly mounted on the body; both see ``R_inst`` and the vibration translation.

Pure functions (:func:`camera_mount`, :func:`ground_to_image_homography`, :func:`plane_homography`,
:func:`render_ground_view`, :func:`procedural_texture`) are usable on their own, e.g. by vision tests that
need a frame at an exact pose; :func:`simulate` is the thin shell that writes a log.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from fusion import conventions as cv
from logs import contract as c

TOPIC_TRUTH_ATTITUDE = c.TOPIC_TRUTH_ATTITUDE
"""Vector3Stamped at ``truth_hz``: x roll, y pitch, z yaw (rad, yaw unwrapped), vehicle attitude without vibration."""
TOPIC_TRUTH_ATTITUDE_INST = c.TOPIC_TRUTH_ATTITUDE_INST
"""Vector3Stamped at ``truth_hz``: x roll, y pitch, z yaw (rad, yaw unwrapped), attitude with vibration."""
METADATA_NAME = "fieldroll.simulation"
"""MCAP metadata record holding every field of the resolved :class:`SimConfig` (JSON-encoded values)."""

DEFAULT_START_NS = 1_760_000_000 * cv.NS_PER_S
"""Sensor time of the first sample (2025-10-09 08:53:20 UTC), so that stamps look like a real recording."""

_TAU = 2.0 * math.pi


# ------------------------------------------------------------------------------------------------------------
# configuration
# ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class SimConfig:
    """Every parameter of a simulated field log (units in names; defaults follow the seed paper's set-up).

    Run
        ``duration_s`` (60) length of the log; ``seed`` (0) makes everything deterministic;
        ``start_ns`` (:data:`DEFAULT_START_NS`) sensor time of the first sample.
    Vehicle and trajectory
        ``speed_kmh`` (3.6, the paper's test speed) mean forward speed; ``speed_variation`` (0.02) relative
        amplitude of a slow speed oscillation of period ``speed_period_s`` (17);
        ``steering_amp_deg`` (0.8) amplitude of the small heading corrections along the row, periods
        ``steering_period_min_s``..``steering_period_max_s`` (6..20);
        ``headland_turn`` (False) adds a 180 deg U-turn centred in the run at ``turn_yaw_rate_deg_s`` (20,
        peak and plateau yaw rate) with ``turn_ramp_s`` (1.0) smooth ramps; the speed is kept constant, so the
        turn radius is speed / yaw rate (2.9 m at the defaults) and it takes pi / rate + ramp = 10 s.
    Terrain (vehicle attitude, vibration-free; functions of distance travelled)
        roll moves smoothly (C2, zero slope at knots) between random knot values in
        [``roll_min_deg``, ``roll_max_deg``] (-4.5, 4.0: the range of the paper's Table 1) with knots every
        ``roll_knot_min_m``..``roll_knot_max_m`` (3..8 m, i.e. several degrees within a few seconds at
        1 m/s), successive knots differing by at least ``roll_min_change_deg`` (1.0) when the range allows,
        plus a ``roll_roughness_deg`` (0.15) ripple of 1.3 m and 2.1 m wavelength; the knot range is shrunk by
        twice the ripple, so roll stays inside the range by construction. Pitch likewise in
        [``pitch_min_deg``, ``pitch_max_deg``] (-1.5, 1.5) with knots every ``pitch_knot_min_m``..
        ``pitch_knot_max_m`` (5..12 m) and no ripple.
    Vibration (``vibration`` scale, 1.0; 0 switches it off)
        three narrow-band modes, each a sum of 4 sinusoids spread over +-``*_bandwidth`` (relative) around a
        centre frequency drawn per seed: chassis roll/pitch mode in ``chassis_hz_min``..``chassis_hz_max``
        (1.5..3 Hz) with RMS ``chassis_roll_rms_deg`` (0.11), ``chassis_pitch_rms_deg`` (0.07),
        ``chassis_yaw_rms_deg`` (0.02), heave ``chassis_heave_rms_m`` (0.004); a structural mode in
        ``structure_hz_min``..``structure_hz_max`` (8..12 Hz) with RMS ``structure_rms_deg`` (0.008, roll and
        pitch) and ``structure_heave_rms_m`` (0.0001); the engine harmonic in ``engine_hz_min``..
        ``engine_hz_max`` (24..32 Hz) with RMS ``engine_rms_deg`` (0.001) and ``engine_heave_rms_m``
        (0.000015). Lateral/longitudinal translation is half the heave. At scale 1 the instantaneous minus
        vehicle roll is about 0.09 deg mean abs and 0.3 deg max.
    Mounting (base_link origin on the ground at the roll centre)
        camera at (``camera_forward_m`` 1.0, 0, ``camera_height_m`` 1.5), looking forward and
        ``mount_pitch_deg`` (15) below horizontal; IMU at (``imu_forward_m`` 0, 0, ``imu_height_m`` 1.2) with
        a mounting rotation ``imu_mount_{roll,pitch,yaw}_deg`` (0, 0, 0; Z-Y-X, R_base_from_imu).
    Camera
        ``camera_hz`` (5; 1..10), ``width_px`` x ``height_px`` (640 x 480), ``focal_px`` (500, fx = fy,
        principal point at the image centre, no distortion), ``jpeg_quality`` (85), ``exposure_drift``
        (0.12, relative amplitude of slow gain changes; the offset drifts by 40 x that in DN),
        ``read_noise_dn`` (1.5) and ``shot_noise_dn2_per_dn`` (0.02) sensor noise (variance = read^2 +
        shot * level), ``haze_m`` (250, distance at which the ground fades 63 % to the horizon colour),
        ``camera_delay_min_s``..``camera_delay_max_s`` (0.03..0.06, log time - stamp),
        ``camera_info_period_s`` (1.0); ``exposure_s`` (0: no motion blur; daylight exposures of 1-4 ms blur
        by well under a pixel) renders ``blur_samples`` (3) poses spread over the exposure, centred on the stamp,
        and averages them.
    Ground texture
        ``textures`` (empty: the embedded procedural soil/crop-row texture, generated from ``texture_seed``
        (0), independent of ``seed`` so that every run shares one field) or image files tiled over the ground
        at ``texture_m_per_px`` (0.002 m per texture pixel).
        ``canopy_height_m`` (0: a flat field) > 0 adds a crop canopy: a leaf layer ``canopy_height_m`` above the
        ground over the rows (the procedural rows' positions, 0.75 m apart), covering ``canopy_cover`` (0.45) of
        the row spacing with ragged edges and gaps, that hides the ground below it. Two planes at different
        depths move differently in the image, so no single homography fits a frame pair, as over real crops
        (the maize video keeps a median of 74 of 300 tracked corners as inliers on consecutive frames).
    IMU (MEMS, in the IMU frame; ``imu_error_scale`` 1.0 scales every error, 0 gives an ideal IMU)
        ``imu_hz`` (200; 100..400); gyro: initial bias of magnitude uniform in ``gyro_bias_min_deg_s``..
        ``gyro_bias_max_deg_s`` (0.2..0.5) per axis with random sign, bias random walk
        ``gyro_bias_rw_rad_s_rts`` (3e-5 rad/s/sqrt(s)), white noise ``gyro_noise_rad_s_rthz`` (2.4e-4
        rad/s/sqrt(Hz), 0.014 deg/s/sqrt(Hz)), scale factor error ``gyro_scale_error`` (0.005, 1 sigma);
        accelerometer: bias ``accel_bias_m_s2`` (0.04, 1 sigma per axis), bias random walk
        ``accel_bias_rw_m_s2_rts`` (1e-4 m/s^2/sqrt(s)), noise ``accel_noise_m_s2_rthz`` (1.5e-3
        m/s^2/sqrt(Hz), 150 ug/sqrt(Hz)), scale factor error ``accel_scale_error`` (0.003, 1 sigma);
        ``imu_delay_s`` (0.001) + uniform ``imu_delay_jitter_s`` (0.001) transport delay.
    Truth
        inclinometer every ``inclinometer_spacing_m`` (1.0) of travel with ``inclinometer_resolution_deg``
        (0.01) display resolution and ``inclinometer_accuracy_deg`` (0.05; error normal with sigma = half of
        it, clipped to +-it), reading the vibration-free vehicle attitude; ``truth_hz`` (100) exact attitude
        topics; ``odom`` (True) writes ``/odom`` at ``odom_hz`` (20) with speed noise ``odom_speed_noise_m_s``
        (0.01) and yaw-rate noise ``odom_yaw_rate_noise_rad_s`` (0.002).
    """

    duration_s: float = 60.0
    seed: int = 0
    start_ns: int = DEFAULT_START_NS
    # vehicle / trajectory
    speed_kmh: float = 3.6
    speed_variation: float = 0.02
    speed_period_s: float = 17.0
    steering_amp_deg: float = 0.8
    steering_period_min_s: float = 6.0
    steering_period_max_s: float = 20.0
    headland_turn: bool = False
    turn_yaw_rate_deg_s: float = 20.0
    turn_ramp_s: float = 1.0
    # terrain
    roll_min_deg: float = -4.5
    roll_max_deg: float = 4.0
    roll_knot_min_m: float = 3.0
    roll_knot_max_m: float = 8.0
    roll_min_change_deg: float = 1.0
    roll_roughness_deg: float = 0.15
    pitch_min_deg: float = -1.5
    pitch_max_deg: float = 1.5
    pitch_knot_min_m: float = 5.0
    pitch_knot_max_m: float = 12.0
    # vibration
    vibration: float = 1.0
    chassis_hz_min: float = 1.5
    chassis_hz_max: float = 3.0
    chassis_bandwidth: float = 0.12
    chassis_roll_rms_deg: float = 0.11
    chassis_pitch_rms_deg: float = 0.07
    chassis_yaw_rms_deg: float = 0.02
    chassis_heave_rms_m: float = 0.004
    structure_hz_min: float = 8.0
    structure_hz_max: float = 12.0
    structure_bandwidth: float = 0.08
    structure_rms_deg: float = 0.008
    structure_heave_rms_m: float = 0.0001
    engine_hz_min: float = 24.0
    engine_hz_max: float = 32.0
    engine_bandwidth: float = 0.02
    engine_rms_deg: float = 0.001
    engine_heave_rms_m: float = 0.000015
    # mounting
    mount_pitch_deg: float = 15.0
    camera_forward_m: float = 1.0
    camera_height_m: float = 1.5
    imu_forward_m: float = 0.0
    imu_height_m: float = 1.2
    imu_mount_roll_deg: float = 0.0
    imu_mount_pitch_deg: float = 0.0
    imu_mount_yaw_deg: float = 0.0
    # camera
    camera_hz: float = 5.0
    width_px: int = 640
    height_px: int = 480
    focal_px: float = 500.0
    jpeg_quality: int = 85
    exposure_drift: float = 0.12
    read_noise_dn: float = 1.5
    shot_noise_dn2_per_dn: float = 0.02
    haze_m: float = 250.0
    camera_delay_min_s: float = 0.03
    camera_delay_max_s: float = 0.06
    camera_info_period_s: float = 1.0
    exposure_s: float = 0.0
    blur_samples: int = 3
    # texture
    textures: tuple[str, ...] = ()
    texture_seed: int = 0
    texture_m_per_px: float = 0.002
    canopy_height_m: float = 0.0
    canopy_cover: float = 0.45
    # IMU
    imu_hz: float = 200.0
    imu_error_scale: float = 1.0
    gyro_bias_min_deg_s: float = 0.2
    gyro_bias_max_deg_s: float = 0.5
    gyro_bias_rw_rad_s_rts: float = 3e-5
    gyro_noise_rad_s_rthz: float = 2.4e-4
    gyro_scale_error: float = 0.005
    accel_bias_m_s2: float = 0.04
    accel_bias_rw_m_s2_rts: float = 1e-4
    accel_noise_m_s2_rthz: float = 1.5e-3
    accel_scale_error: float = 0.003
    imu_delay_s: float = 0.001
    imu_delay_jitter_s: float = 0.001
    # truth / odometry
    inclinometer_spacing_m: float = 1.0
    inclinometer_resolution_deg: float = 0.01
    inclinometer_accuracy_deg: float = 0.05
    truth_hz: float = 100.0
    odom: bool = True
    odom_hz: float = 20.0
    odom_speed_noise_m_s: float = 0.01
    odom_yaw_rate_noise_rad_s: float = 0.002

    def __post_init__(self) -> None:
        object.__setattr__(self, "textures", tuple(str(p) for p in self.textures))

        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise ValueError(f"SimConfig.{name} = {getattr(self, name)!r}: {what}")

        for f in dataclasses.fields(self):  # NaN/inf first, named: the checks below would pass a NaN or name another
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                need(False, f.name, "must be a finite number")
        need(0 < self.duration_s <= 86400.0, "duration_s", "must be within (0, 86400] s (a day)")
        need(100.0 <= self.imu_hz <= 400.0, "imu_hz", "must be within 100..400 Hz")
        need(1.0 <= self.camera_hz <= 10.0, "camera_hz", "must be within 1..10 Hz")
        need(0 <= self.speed_kmh <= 100.0, "speed_kmh", "must be within 0..100 km/h")
        need(0 <= self.speed_variation < 1, "speed_variation", "must be within [0, 1)")
        need(0 <= self.vibration <= 10.0, "vibration", "must be within 0..10 (x the default chassis vibration)")
        need(self.imu_error_scale >= 0, "imu_error_scale", "must be >= 0")
        need(-45.0 <= self.roll_min_deg, "roll_min_deg", "must be >= -45 deg")
        need(self.roll_max_deg <= 45.0, "roll_max_deg", "must be <= 45 deg")
        need(self.roll_min_deg <= self.roll_max_deg, "roll_max_deg", "must be >= roll_min_deg")
        need(-45.0 <= self.pitch_min_deg, "pitch_min_deg", "must be >= -45 deg")
        need(self.pitch_max_deg <= 45.0, "pitch_max_deg", "must be <= 45 deg")
        need(self.pitch_min_deg <= self.pitch_max_deg, "pitch_max_deg", "must be >= pitch_min_deg")
        need(2 * self.roll_roughness_deg <= self.roll_max_deg - self.roll_min_deg or self.roll_roughness_deg == 0,
             "roll_roughness_deg", "twice the ripple must fit in the roll range")
        need(0 < self.roll_knot_min_m <= self.roll_knot_max_m, "roll_knot_min_m", "need 0 < min <= max")
        need(0 < self.pitch_knot_min_m <= self.pitch_knot_max_m, "pitch_knot_min_m", "need 0 < min <= max")
        need(0 < self.mount_pitch_deg < 80, "mount_pitch_deg", "camera must look down: 0 < pitch < 80 deg")
        need(self.camera_height_m > 0.1, "camera_height_m", "must be > 0.1 m")
        need(self.exposure_s >= 0 and self.exposure_s < 1.0 / self.camera_hz, "exposure_s",
             "must be >= 0 and shorter than the frame period")
        need(self.blur_samples >= 1, "blur_samples", "must be >= 1")
        need(16 <= self.width_px <= 8192, "width_px", "must be within 16..8192 px")
        need(16 <= self.height_px <= 8192, "height_px", "must be within 16..8192 px")
        need(self.focal_px > 0, "focal_px", "must be > 0")
        need(1 <= self.jpeg_quality <= 100, "jpeg_quality", "must be within 1..100")
        need(self.texture_m_per_px > 0, "texture_m_per_px", "must be > 0")
        need(0 <= self.canopy_height_m <= self.camera_height_m - 0.5, "canopy_height_m",
             "must be >= 0 and at least 0.5 m below the camera (camera_height_m)")
        need(0 < self.canopy_cover <= 1, "canopy_cover", "must be within (0, 1] of the row spacing")
        need(0 <= self.camera_delay_min_s <= self.camera_delay_max_s, "camera_delay_max_s",
             "need 0 <= min <= max")
        need(self.imu_delay_s >= 0 and self.imu_delay_jitter_s >= 0, "imu_delay_s", "delays must be >= 0")
        need(self.imu_delay_jitter_s < 0.5 / self.imu_hz, "imu_delay_jitter_s", "must be < half the IMU period")
        need(self.camera_delay_max_s - self.camera_delay_min_s < 0.5 / self.camera_hz, "camera_delay_max_s",
             "delay spread must be < half the camera period")
        need(self.inclinometer_spacing_m > 0, "inclinometer_spacing_m", "must be > 0")
        need(self.truth_hz > 0 and self.odom_hz > 0 and self.camera_info_period_s > 0, "truth_hz",
             "rates must be > 0")
        need(self.turn_yaw_rate_deg_s > 0 and self.turn_ramp_s > 0, "turn_yaw_rate_deg_s", "must be > 0")
        if self.headland_turn:
            need(self.duration_s >= turn_duration_s(self) + 2.0, "duration_s",
                 f"too short for the headland turn ({turn_duration_s(self):.1f} s + 2 s)")

    @property
    def speed_m_s(self) -> float:
        """Mean forward speed, m/s."""
        return self.speed_kmh / 3.6

    def K(self) -> np.ndarray:
        """Pinhole intrinsics (3x3, px)."""
        return np.array([[self.focal_px, 0.0, (self.width_px - 1) / 2.0],
                         [0.0, self.focal_px, (self.height_px - 1) / 2.0],
                         [0.0, 0.0, 1.0]])

    def to_metadata(self) -> dict[str, str]:
        """Every field as a JSON-encoded string (the MCAP metadata record)."""
        return {f.name: json.dumps(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_metadata(cls, data: dict[str, str]) -> SimConfig:
        """Inverse of :meth:`to_metadata`; unknown keys are rejected."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"{METADATA_NAME}: unknown SimConfig keys {unknown}")
        kw: dict[str, Any] = {k: json.loads(v) for k, v in data.items()}
        if "textures" in kw:
            kw["textures"] = tuple(kw["textures"])
        return cls(**kw)


def turn_duration_s(cfg: SimConfig) -> float:
    """Duration of the 180 deg headland turn (ramps included), s."""
    r = math.radians(cfg.turn_yaw_rate_deg_s)
    return math.pi / r + cfg.turn_ramp_s


def turn_start_s(cfg: SimConfig) -> float:
    """Time at which the headland turn starts (the turn is centred in the run), s."""
    return 0.5 * (cfg.duration_s - turn_duration_s(cfg))


def _rng(cfg: SimConfig, stream: int) -> np.random.Generator:
    """An independent random stream per purpose, so changing e.g. the IMU rate does not change the terrain."""
    return np.random.default_rng(np.random.SeedSequence([int(cfg.seed) & 0xFFFFFFFF, stream]))


_STREAM_TERRAIN, _STREAM_STEER, _STREAM_VIB, _STREAM_IMU, _STREAM_CAMERA, _STREAM_DELAY = 1, 2, 3, 4, 5, 6
_STREAM_INCL, _STREAM_TEXTURE, _STREAM_ODOM, _STREAM_SPEED = 7, 8, 9, 10


# ------------------------------------------------------------------------------------------------------------
# rotation helpers, vectorised (checked against fusion.conventions in the tests)
# ------------------------------------------------------------------------------------------------------------
def R_world_from_body_batch(roll_rad: np.ndarray, pitch_rad: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations of Z-Y-X Euler angles; element-wise :func:`fusion.conventions.R_world_from_body`."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    R = np.empty(np.shape(roll_rad) + (3, 3))
    R[..., 0, 0] = cy * cp
    R[..., 0, 1] = cy * sp * sr - sy * cr
    R[..., 0, 2] = cy * sp * cr + sy * sr
    R[..., 1, 0] = sy * cp
    R[..., 1, 1] = sy * sp * sr + cy * cr
    R[..., 1, 2] = sy * sp * cr - cy * sr
    R[..., 2, 0] = -sp
    R[..., 2, 1] = cp * sr
    R[..., 2, 2] = cp * cr
    return R


def body_rate_from_euler_rates(roll_rad: np.ndarray, pitch_rad: np.ndarray, roll_dot: np.ndarray,
                               pitch_dot: np.ndarray, yaw_dot: np.ndarray) -> np.ndarray:
    """(N, 3) body angular velocity (rad/s) of Z-Y-X Euler angle rates; inverse of ``conventions.euler_rates``."""
    cr, sr = np.cos(roll_rad), np.sin(roll_rad)
    cp, sp = np.cos(pitch_rad), np.sin(pitch_rad)
    return np.stack([roll_dot - yaw_dot * sp,
                     pitch_dot * cr + yaw_dot * sr * cp,
                     -pitch_dot * sr + yaw_dot * cr * cp], axis=-1)


def euler_from_R_batch(R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, yaw) arrays of (N, 3, 3) rotations; element-wise ``conventions.euler_from_R``."""
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return roll, pitch, yaw


# ------------------------------------------------------------------------------------------------------------
# camera geometry
# ------------------------------------------------------------------------------------------------------------
def camera_mount(cfg: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(R_base_from_optical, p_cam_in_base_m)`` of the forward-looking camera pitched ``mount_pitch_deg`` down.

    The camera body frame (x forward, y left, z up) is pitched nose-down by ``mount_pitch_deg`` (positive pitch
    per :mod:`fusion.conventions`); the optical frame (z forward, x right, y down) follows from it.
    """
    R_base_from_cambody = cv.rot_y(math.radians(cfg.mount_pitch_deg))
    R_base_from_optical = R_base_from_cambody @ cv.R_CAMBODY_FROM_OPTICAL
    return R_base_from_optical, np.array([cfg.camera_forward_m, 0.0, cfg.camera_height_m])


def imu_mount(cfg: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """``(R_base_from_imu, p_imu_in_base_m)``: lever arm above the roll centre and the mounting rotation."""
    R = cv.R_world_from_body(math.radians(cfg.imu_mount_roll_deg), math.radians(cfg.imu_mount_pitch_deg),
                             math.radians(cfg.imu_mount_yaw_deg))
    return R, np.array([cfg.imu_forward_m, 0.0, cfg.imu_height_m])


def _write_truth_attitude(w: Any, t_ns: int, ktr: Any, i: int) -> None:
    """``/truth/attitude`` (vibration-free) and ``/truth/attitude_instantaneous`` of truth sample ``i``."""
    w.write_vector3(TOPIC_TRUTH_ATTITUDE, t_ns, (ktr.roll_rad[i], ktr.pitch_rad[i], ktr.yaw_rad[i]))
    w.write_vector3(TOPIC_TRUTH_ATTITUDE_INST, t_ns, (ktr.roll_inst_rad[i], ktr.pitch_inst_rad[i], ktr.yaw_inst_rad[i]))


def _write_mounts(w: Any, log_ns: int, p_ib: np.ndarray, R_bi: np.ndarray, p_cb: np.ndarray, R_bo: np.ndarray,
                  ) -> None:
    """``/tf_static``: base_link -> imu_link and base_link -> camera optical frame."""
    w.write_tf_static(c.TOPIC_TF_STATIC, log_ns, [
        (c.FRAME_BASE, c.FRAME_IMU, p_ib.tolist(), cv.quat_xyzw_from_R(R_bi).tolist()),
        (c.FRAME_BASE, c.FRAME_CAMERA_OPTICAL, p_cb.tolist(), cv.quat_xyzw_from_R(R_bo).tolist()),
    ])


def ground_to_image_homography(K: np.ndarray, R_world_from_cam: np.ndarray, p_cam_world_m: np.ndarray) -> np.ndarray:
    """Homography mapping ground-plane points ``(X_m, Y_m, 1)`` (world ``z = 0``) to pixels ``(u, v, 1)``.

    ``R_world_from_cam`` is the optical frame (z forward, x right, y down) in the world; ``p_cam_world_m`` is
    the camera centre. ``H = K [r1 r2 t]`` with ``[R | t]`` the world-to-camera transform.
    """
    R_cw = np.asarray(R_world_from_cam, dtype=float).T
    t = -R_cw @ np.asarray(p_cam_world_m, dtype=float)
    return np.asarray(K, dtype=float) @ np.column_stack([R_cw[:, 0], R_cw[:, 1], t])


def plane_homography(K: np.ndarray, R_world_from_camA: np.ndarray, p_camA_world_m: np.ndarray,
                     R_world_from_camB: np.ndarray, p_camB_world_m: np.ndarray) -> np.ndarray:
    """The exact ground-plane-induced homography from pixels of camera A to pixels of camera B (``H[2,2] = 1``).

    Both cameras share the intrinsics ``K``; the plane is the world ground ``z = 0``.
    """
    H_A = ground_to_image_homography(K, R_world_from_camA, p_camA_world_m)
    H_B = ground_to_image_homography(K, R_world_from_camB, p_camB_world_m)
    H = H_B @ np.linalg.inv(H_A)
    return H / H[2, 2]


# ------------------------------------------------------------------------------------------------------------
# ground texture
# ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class GroundTexture:
    """A tiled ground texture with its mip-map pyramid.

    ``levels[0]`` is the full-resolution BGR ``uint8`` image (rows = -Y, columns = +X, so that seen from above
    with x right and y up it is not mirrored); each further level halves the size (2x2 area average).
    ``m_per_px`` is the ground size of one level-0 pixel. World ``(X, Y) = (0, 0)`` is the centre of pixel
    (0, 0); the texture repeats with period ``(width * m_per_px, height * m_per_px)``.
    """

    levels: tuple[np.ndarray, ...]
    m_per_px: float
    name: str = ""

    @property
    def image(self) -> np.ndarray:
        return self.levels[0]

    @property
    def size_m(self) -> tuple[float, float]:
        """(along x, along y) period of the tiling, m."""
        h, w = self.levels[0].shape[:2]
        return w * self.m_per_px, h * self.m_per_px


def make_texture(image: np.ndarray, m_per_px: float, *, name: str = "", min_level_px: int = 8) -> GroundTexture:
    """Build a :class:`GroundTexture` from a BGR (or gray) image: crops it to a multiple of 2^levels and builds
    the pyramid. Cropping (not resizing) keeps ``m_per_px`` exact."""
    import cv2

    img = np.asarray(image)
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"texture {name or '<array>'}: need an 8-bit gray or BGR image, got {img.dtype} {img.shape}")
    h, w = img.shape[:2]
    n_levels = max(1, int(math.floor(math.log2(max(1, min(h, w) // min_level_px)))) + 1)
    q = 2 ** (n_levels - 1)
    h2, w2 = (h // q) * q, (w // q) * q
    if h2 < min_level_px or w2 < min_level_px:
        raise ValueError(f"texture {name or '<array>'}: image {w}x{h} px is too small")
    levels = [np.ascontiguousarray(img[:h2, :w2])]
    for _ in range(n_levels - 1):
        prev = levels[-1]
        levels.append(cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA))
    for lv in levels:
        lv.setflags(write=False)
    return GroundTexture(tuple(levels), float(m_per_px), name)


def load_texture(paths: Sequence[str | os.PathLike[str]], m_per_px: float) -> GroundTexture:
    """Real photos tiled over the ground: one image, or several laid out in a near-square grid (each cropped to
    the smallest common size, alternate tiles mirrored so that neighbouring seams match better)."""
    import cv2

    if not paths:
        raise ValueError("load_texture: no image given")
    imgs = []
    for p in paths:
        if not os.path.isfile(p):  # checked first: OpenCV would also print its own warning on stderr
            raise ValueError(f"texture {os.fspath(p)}: no such file")
        img = cv2.imread(os.fspath(p), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"texture {os.fspath(p)}: cannot read the image (not an image OpenCV reads)")
        imgs.append(img)
    h = min(i.shape[0] for i in imgs)
    w = min(i.shape[1] for i in imgs)
    imgs = [i[:h, :w] for i in imgs]
    n = len(imgs)
    cols = int(math.ceil(math.sqrt(n)))
    rows = int(math.ceil(n / cols))
    grid = []
    for r in range(rows):
        row = []
        for col in range(cols):
            img = imgs[(r * cols + col) % n]
            if col % 2:
                img = img[:, ::-1]
            if r % 2:
                img = img[::-1, :]
            row.append(img)
        grid.append(np.hstack(row))
    mosaic = np.vstack(grid) if rows > 1 else grid[0]
    name = ",".join(os.path.basename(os.fspath(p)) for p in paths)
    return make_texture(mosaic, m_per_px, name=name)


def _periodic_noise(rng: np.random.Generator, shape: tuple[int, int], lo_px: float, hi_px: float,
                    beta: float = 1.0) -> np.ndarray:
    """Zero-mean unit-variance noise that tiles seamlessly: white noise band-passed in the Fourier domain to
    wavelengths ``hi_px``..``lo_px`` with a power-law ``|k|^-beta`` amplitude spectrum."""
    from scipy import fft as sfft

    h, w = shape
    F = sfft.rfft2(rng.standard_normal(shape, dtype=np.float32))
    ky = np.fft.fftfreq(h).astype(np.float32)[:, None]
    kx = np.fft.rfftfreq(w).astype(np.float32)[None, :]
    k2 = kx * kx + ky * ky
    np.maximum(k2, np.float32(1e-18), out=k2)
    # band = exp(-(k_lo/k)^4 - (k/k_hi)^4) * k^-beta, computed in place (memory: this runs on 8 Mpx tiles)
    band = np.divide(np.float32(1.0 / lo_px**2), k2)
    band *= band
    tmp = k2 * np.float32(hi_px**2)
    tmp *= tmp
    band += tmp
    np.negative(band, out=band)
    np.exp(band, out=band)
    if beta:
        np.sqrt(k2, out=tmp)  # |k|
        if beta == 1.0:
            band /= tmp
        elif beta == 0.5:
            band /= np.sqrt(tmp, out=tmp)
        else:
            band *= np.power(tmp, np.float32(-beta), out=tmp)
    del tmp, k2
    F *= band
    del band
    F[0, 0] = 0
    out = sfft.irfft2(F, s=shape).astype(np.float32, copy=False)
    del F
    flat = out.ravel()
    out /= max(math.sqrt(float(np.dot(flat, flat)) / flat.size), 1e-12)  # zero mean by construction
    return out


def _smooth_periodic_noise(rng: np.random.Generator, shape: tuple[int, int], lo_px: float, hi_px: float,
                           beta: float, factor: int) -> np.ndarray:
    """:func:`_periodic_noise` for long wavelengths: generated ``factor`` times coarser and upsampled
    (bicubic over a wrapped border, so it still tiles seamlessly)."""
    import cv2

    h, w = shape
    if h % factor or w % factor:
        return _periodic_noise(rng, shape, lo_px, hi_px, beta)
    small = _periodic_noise(rng, (h // factor, w // factor), lo_px / factor, hi_px / factor, beta)
    pad = 3
    padded = np.pad(small, pad, mode="wrap")
    big = cv2.resize(padded, (padded.shape[1] * factor, padded.shape[0] * factor), interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(big[pad * factor:pad * factor + h, pad * factor:pad * factor + w])


def _wrapped_blur(img: np.ndarray, sigma_px: float) -> np.ndarray:
    import cv2

    pad = int(math.ceil(3 * sigma_px)) + 1
    padded = np.pad(img, ((pad, pad), (pad, pad)) + ((0, 0),) * (img.ndim - 2), mode="wrap")
    out = cv2.GaussianBlur(padded, (0, 0), sigma_px)
    return out[pad:-pad, pad:-pad]


def procedural_texture(seed: int = 0, *, width_px: int = 4096, height_px: int = 2048,
                       size_y_m: float = 9.0, row_spacing_m: float = 0.75) -> GroundTexture:
    """The embedded soil / crop-row ground texture, generated deterministically (no asset file).

    The tile is ``size_y_m`` across the rows (an integer number of rows ``row_spacing_m`` apart, so it tiles
    seamlessly) and ``width_px / height_px`` times that along them; ``m_per_px = size_y_m / height_px`` (4.4 mm
    at the defaults, 18 m x 9 m tile). Content: soil albedo at several scales (moisture patches ~1 m, clods
    2-8 cm shaded by a low sun, grain), small stones, slightly raised row ridges and plants (leaf clusters
    every ~12 cm along each row) plus scattered weeds, giving corners and blobs for FAST/ORB/SIFT at the
    camera's working distances (2-10 m).
    """
    import cv2

    n_rows = size_y_m / row_spacing_m
    if abs(n_rows - round(n_rows)) > 1e-6:
        raise ValueError(f"procedural_texture: size_y_m {size_y_m} must be a multiple of row_spacing_m")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, _STREAM_TEXTURE]))
    h, w = int(height_px), int(width_px)
    m = size_y_m / h
    # soil height field: clods (2-8 cm) over larger undulation; shaded by a low sun
    clods = _periodic_noise(rng, (h, w), 0.08 / m, 0.015 / m, beta=0.5)
    np.maximum(clods, np.float32(-0.5), out=clods)  # flat troughs between the clods
    height = _smooth_periodic_noise(rng, (h, w), 0.6 / m, 0.1 / m, 1.0, 4)  # undulation
    height *= np.float32(0.01)
    height += np.float32(0.012) * clods  # m
    # row ridges: raised by 3 cm along the rows (rows at Y = (k + 0.5) * spacing, texture row v = -Y/m)
    y_m = -np.arange(h, dtype=np.float64)[:, None] * m
    phase = np.mod(y_m / row_spacing_m, 1.0)
    height += (0.03 * np.exp(-(((phase - 0.5) / 0.18) ** 2))).astype(np.float32)
    # periodic central differences (the texture wraps), float32, in place
    inv2m = np.float32(0.5 / m)
    gx = np.empty_like(height)
    np.subtract(height[:, 2:], height[:, :-2], out=gx[:, 1:-1])
    gx[:, 0] = height[:, 1] - height[:, -1]
    gx[:, -1] = height[:, 0] - height[:, -2]
    gx *= inv2m
    gy = np.empty_like(height)
    np.subtract(height[2:], height[:-2], out=gy[1:-1])
    gy[0] = height[1] - height[-1]
    gy[-1] = height[0] - height[-2]
    gy *= inv2m
    del height
    ln = math.sqrt(0.55**2 + 0.35**2 + 0.76**2)
    lx, ly, lz = 0.55 / ln, -0.35 / ln, 0.76 / ln  # low sun from the front-left
    # shade = (-gx lx + gy ly + lz) / sqrt(gx^2 + gy^2 + 1)
    shade = gx * np.float32(-lx)
    shade += gy * np.float32(ly)
    shade += np.float32(lz)
    gx *= gx
    gy *= gy
    gx += gy
    del gy
    gx += np.float32(1)
    np.sqrt(gx, out=gx)
    shade /= gx
    del gx
    np.clip(shade, np.float32(0.15), np.float32(1.2), out=shade)
    # albedo: moisture patches (~1 m), mid-scale, grain; lum = albedo * shade
    lum = _smooth_periodic_noise(rng, (h, w), 2.0 / m, 0.3 / m, 1.0, 8)  # moisture
    lum *= np.float32(0.12)
    grain = _periodic_noise(rng, (h, w), 0.01 / m, 2.0, beta=0.0)
    grain *= np.float32(0.07)
    lum += grain
    del grain
    clods *= np.float32(0.06)
    lum += clods
    del clods
    lum += np.float32(1)
    lum *= shade
    del shade
    np.maximum(lum, np.float32(0), out=lum)
    soil_bgr = (62.0, 92.0, 124.0)  # dry brown soil
    img = cv2.merge([cv2.convertScaleAbs(lum, alpha=k) for k in soil_bgr])  # saturating to uint8
    del lum
    # stones: small pale ellipses
    margin = 64

    def draw_wrapped(draw: Any, cx: float, cy: float) -> None:
        xs = [cx] + ([cx + w] if cx < margin else []) + ([cx - w] if cx > w - margin else [])
        ys = [cy] + ([cy + h] if cy < margin else []) + ([cy - h] if cy > h - margin else [])
        for xx in xs:
            for yy in ys:
                draw(xx, yy)

    shift = 4  # sub-pixel drawing precision for cv2 (coordinates * 2^shift)
    n_stones = int(w * h * m * m * 25)  # ~25 per m^2
    st_xy = rng.uniform(0, 1, (n_stones, 2)) * [w, h]
    st_ax = rng.uniform([0.004, 0.003], [0.015, 0.01], (n_stones, 2)) / m
    st_ang = rng.uniform(0, 180, n_stones)
    st_col = np.clip(rng.normal([150, 165, 175], 15, (n_stones, 3)), 0, 255)
    for j in range(n_stones):
        cx, cy = float(st_xy[j, 0]), float(st_xy[j, 1])
        ax, ay = float(st_ax[j, 0]), float(st_ax[j, 1])
        ang = float(st_ang[j])
        col = tuple(float(x) for x in st_col[j])

        def stone(xx: float, yy: float, ax: float = ax, ay: float = ay, ang: float = ang,
                  col: tuple[float, ...] = col) -> None:
            cv2.ellipse(img, (int(xx * 16), int(yy * 16)), (int(ax * 16), int(ay * 16)), ang, 0, 360,
                        col, -1, cv2.LINE_AA, shift)

        draw_wrapped(stone, cx, cy)
    # plants along the rows and scattered weeds: clusters of leaves with dark outlines
    def plant(cx: float, cy: float, size_m: float) -> None:
        n_leaves = int(rng.integers(3, 7))
        base = rng.uniform(0, 360)
        leaves = []
        for k in range(n_leaves):
            ang = base + k * 360.0 / n_leaves + rng.normal(0, 15)
            length = size_m * rng.uniform(0.6, 1.0) / m
            width = length * rng.uniform(0.25, 0.45)
            off = 0.5 * length
            lx = cx + off * math.cos(math.radians(ang))
            ly = cy + off * math.sin(math.radians(ang))
            g = rng.uniform(0.8, 1.15)
            col = (min(255.0, 40 * g), min(255.0, 150 * g), min(255.0, 80 * g))
            leaves.append((lx, ly, length / 2, width / 2, ang, col))

        def draw(xx: float, yy: float) -> None:
            for lx, ly, a, b, ang, col in leaves:
                p = (int((lx - cx + xx) * 16), int((ly - cy + yy) * 16))
                ax_ = (int(a * 16), int(b * 16))
                cv2.ellipse(img, p, ax_, ang, 0, 360, (20.0, 60.0, 30.0), -1, cv2.LINE_AA, shift)
                cv2.ellipse(img, p, (max(1, ax_[0] - 16), max(1, ax_[1] - 16)), ang, 0, 360, col, -1,
                            cv2.LINE_AA, shift)

        draw_wrapped(draw, cx, cy)

    for k in range(int(round(n_rows))):
        y_row = (k + 0.5) * row_spacing_m
        cy_row = (y_row / m) % h  # texture row of -Y wraps to the same place (rows are symmetric)
        x = rng.uniform(0, 0.1)
        while x < w * m:
            if rng.uniform() > 0.08:  # a few gaps in the row
                plant(x / m, cy_row + rng.normal(0, 0.015 / m), rng.uniform(0.03, 0.07))
            x += rng.uniform(0.07, 0.17)
    n_weeds = int(w * h * m * m * 1.5)
    for _ in range(n_weeds):
        plant(rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.015, 0.04))
    img = _wrapped_blur(img, 0.6)
    return make_texture(img, m, name=f"procedural(seed={seed})")


@lru_cache(maxsize=4)
def _cached_procedural(seed: int) -> GroundTexture:
    return procedural_texture(seed)


CANOPY_ROW_SPACING_M = 0.75
"""Row spacing of the canopy: the procedural texture's (:func:`procedural_texture`'s default)."""


def canopy_textures(seed: int = 0, *, cover: float = 0.45, width_px: int = 2048, height_px: int = 1024,
                    size_y_m: float = 9.0) -> tuple[GroundTexture, GroundTexture]:
    """``(leaves, mask)`` of the crop canopy (``SimConfig.canopy_height_m``): a leafy green texture and its
    coverage (255 = leaf, 0 = gap), both tiling like :func:`procedural_texture` with rows at
    ``Y = (k + 0.5) * CANOPY_ROW_SPACING_M``. Each row covers ``cover`` of the spacing; its edge is ragged (leaf
    noise of 5-30 cm) and it has gaps between plants (a smooth along-row modulation)."""
    import cv2

    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, _STREAM_TEXTURE, 7]))
    h, w = int(height_px), int(width_px)
    m = size_y_m / h
    y_m = (np.arange(h, dtype=np.float32) * np.float32(m))[:, None]
    dist = np.abs(np.mod(y_m / CANOPY_ROW_SPACING_M, 1.0) - 0.5) * CANOPY_ROW_SPACING_M  # m from the row centre
    ragged = _periodic_noise(rng, (h, w), 0.3 / m, 0.05 / m, beta=0.5)
    plants = _smooth_periodic_noise(rng, (h, w), 0.5 / m, 0.2 / m, 1.0, 4)
    half = np.float32(0.5 * cover * CANOPY_ROW_SPACING_M) * (1.0 + np.float32(0.25) * ragged + np.float32(0.2) * plants)
    mask = np.where(dist < half, np.uint8(255), np.uint8(0))
    veins = _periodic_noise(rng, (h, w), 0.06 / m, 0.004 / m, beta=0.7)
    shade = _periodic_noise(rng, (h, w), 0.25 / m, 0.03 / m, beta=1.0)
    lum = np.clip(0.55 + 0.18 * veins + 0.15 * shade, 0.05, 1.0)
    leaves = np.stack([60.0 * lum, 150.0 * lum, 70.0 * lum], axis=-1)  # BGR leaf green
    leaves = np.clip(_wrapped_blur(leaves.astype(np.float32), 0.6) + 0.5, 0, 255).astype(np.uint8)
    mask3 = cv2.merge([mask, mask, mask])
    return (make_texture(leaves, m, name=f"canopy(seed={seed})"),
            make_texture(mask3, m, name=f"canopy-mask(seed={seed}, cover={cover:g})"))


@lru_cache(maxsize=2)
def _cached_canopy(seed: int, cover: float) -> tuple[GroundTexture, GroundTexture]:
    return canopy_textures(seed, cover=cover)


@lru_cache(maxsize=4)
def _cached_photo(paths: tuple[str, ...], m_per_px: float) -> GroundTexture:
    return load_texture(paths, m_per_px)


def texture_for(cfg: SimConfig) -> GroundTexture:
    """The ground texture of a configuration (procedural unless ``cfg.textures``); cached per process."""
    if cfg.textures:
        return _cached_photo(tuple(cfg.textures), float(cfg.texture_m_per_px))
    return _cached_procedural(int(cfg.texture_seed))


# ------------------------------------------------------------------------------------------------------------
# rendering
# ------------------------------------------------------------------------------------------------------------
SKY_HORIZON_BGR = np.array([215.0, 200.0, 185.0], dtype=np.float32)
SKY_ZENITH_BGR = np.array([200.0, 150.0, 105.0], dtype=np.float32)
_MAX_ANISO_TAPS = 4
_CHUNK_ROWS = 32


def render_ground_view(texture: GroundTexture, K: np.ndarray, R_world_from_cam: np.ndarray,
                       p_cam_world_m: np.ndarray, width: int, height: int, *, haze_m: float = 250.0,
                       sky: bool = True) -> np.ndarray:
    """Render the textured ground plane ``z = 0`` (and a featureless sky) seen by a pinhole camera.

    Parameters
    ----------
    texture : the tiled ground texture (:func:`procedural_texture`, :func:`load_texture`, :func:`make_texture`).
    K : 3x3 intrinsics, px (no distortion).
    R_world_from_cam : rotation of the camera *optical* frame (z forward, x right, y down) in the world.
    p_cam_world_m : camera centre in the world, m (z > 0).
    width, height : image size, px.
    haze_m : distance at which the ground fades 63 % towards the horizon colour (smooths the horizon).
    sky : draw the sky gradient above the horizon (otherwise black).

    Returns
    -------
    ``(height, width, 3)`` BGR ``uint8``, noise-free. Each ground pixel samples the texture at the exact
    plane-induced homography of the pose (see :func:`ground_to_image_homography`); aliasing at distance is
    avoided by trilinear mip-mapping with up to four taps along the long axis of the pixel footprint.
    """
    import cv2

    K = np.asarray(K, dtype=float)
    R = np.asarray(R_world_from_cam, dtype=float)
    p = np.asarray(p_cam_world_m, dtype=float).reshape(3).copy()
    if not p[2] > 0:
        raise ValueError(f"render_ground_view: camera height {p[2]:.3f} m must be above the ground (z > 0)")
    mpp = texture.m_per_px
    # the tiling is periodic: move the camera into the first period (exact) to keep coordinates small
    period_x_m, period_y_m = texture.size_m
    p[0] = math.fmod(p[0], period_x_m)
    p[1] = math.fmod(p[1], period_y_m)
    # image pixel -> level-0 texture pixel (columns +X, rows -Y): the exact inverse plane homography
    T0 = np.array([[mpp, 0.0, 0.0], [0.0, -mpp, 0.0], [0.0, 0.0, 1.0]])
    M0 = np.linalg.inv(ground_to_image_homography(K, R, p) @ T0)
    # per-pixel ray geometry (float32): ground mask, distance, footprint -> mip level and taps
    M = (R @ np.linalg.inv(K)).astype(np.float32)  # pixel (u, v, 1) -> world ray direction
    a, b, c0 = M[:, 0], M[:, 1], M[:, 2]
    f32 = np.float32
    u = np.arange(width, dtype=f32)[None, :]
    v = np.arange(height, dtype=f32)[:, None]
    dx = a[0] * u + (b[0] * v + c0[0])
    dy = a[1] * u + (b[1] * v + c0[1])
    dz = a[2] * u + (b[2] * v + c0[2])
    norm = np.sqrt(dx * dx + dy * dy + dz * dz)
    ground = dz < -1e-6 * norm
    dz_safe = np.where(ground, dz, f32(-1.0))
    lam = np.where(ground, f32(-p[2]) / dz_safe, f32(0.0))
    # footprint Jacobian d(X, Y)/d(u, v) = lam * (a - d * a_z / d_z), in texture px
    s_ = lam / f32(mpp)
    len_u = s_ * np.hypot(a[0] - dx * (a[2] / dz_safe), a[1] - dy * (a[2] / dz_safe))
    len_v = s_ * np.hypot(b[0] - dx * (b[2] / dz_safe), b[1] - dy * (b[2] / dz_safe))
    major = np.maximum(len_u, len_v)
    minor = np.minimum(len_u, len_v)
    n_taps = _MAX_ANISO_TAPS
    n_levels = len(texture.levels)
    level = np.log2(np.maximum(np.maximum(minor, major / f32(n_taps)), f32(1e-9)))
    level = np.clip(level, 0.0, n_levels - 1.0).astype(f32)
    level[~ground] = -10.0  # no weight anywhere off the ground
    # taps each pixel needs at its own level (1 where the footprint is isotropic, up to n_taps near the horizon)
    need = np.where(ground, major / np.exp2(level), 0.0)
    lv_rows = np.where(ground, level, np.inf).min(axis=1), np.where(ground, level, -np.inf).max(axis=1)
    acc = np.zeros((height, width, 3), dtype=f32)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    for lv in range(n_levels):
        rows = np.nonzero((lv_rows[0] < lv + 1) & (lv_rows[1] > lv - 1))[0]
        if rows.size == 0:
            continue
        img_l = texture.levels[lv]
        sc = 1.0 / 2**lv
        off = (2**lv - 1.0) / 2.0
        M_l = np.array([[sc, 0.0, -off * sc], [0.0, sc, -off * sc], [0.0, 0.0, 1.0]]) @ M0
        for r0 in range(int(rows[0]), int(rows[-1]) + 1, _CHUNK_ROWS):
            r1 = min(r0 + _CHUNK_ROWS, int(rows[-1]) + 1)
            wl = np.clip(1.0 - np.abs(level[r0:r1] - f32(lv)), 0.0, 1.0)
            if not wl.any():
                continue
            n_chunk = int(min(n_taps, max(1, math.ceil(float(need[r0:r1].max()) - 0.25))))
            along_u = float(len_u[r0:r1].sum()) > float(len_v[r0:r1].sum())
            sub = np.zeros((r1 - r0, width, 3), dtype=f32)
            for k in range(n_chunk):
                tap = (k + 0.5) / n_chunk - 0.5  # box filter over the pixel along its footprint's long axis
                shift = np.array([[1.0, 0.0, tap if along_u else 0.0], [0.0, 1.0, r0 + (0.0 if along_u else tap)],
                                  [0.0, 0.0, 1.0]])
                sub += cv2.warpPerspective(img_l, M_l @ shift, (width, r1 - r0), flags=flags,
                                           borderMode=cv2.BORDER_WRAP)
            acc[r0:r1] += sub * (wl * f32(1.0 / n_chunk))[..., None]
    out = acc
    if sky:
        # aerial perspective: the ground fades to the horizon colour with distance (smooth horizon)
        g_rows = np.nonzero(ground.any(axis=1))[0]
        if g_rows.size:
            r0, r1 = int(g_rows[0]), int(g_rows[-1]) + 1
            haze = -np.expm1(-(lam[r0:r1] * norm[r0:r1]) / f32(haze_m))[..., None]
            out[r0:r1] += (SKY_HORIZON_BGR - out[r0:r1]) * haze
        s_rows = np.nonzero((~ground).any(axis=1))[0]
        if s_rows.size:
            r0, r1 = int(s_rows[0]), int(s_rows[-1]) + 1
            elev = np.arcsin(np.clip(dz[r0:r1] / norm[r0:r1], -1.0, 1.0))
            t = np.clip(elev / f32(0.6), 0.0, 1.0)[..., None]
            sky_img = SKY_HORIZON_BGR + (SKY_ZENITH_BGR - SKY_HORIZON_BGR) * t
            np.copyto(out[r0:r1], sky_img, where=~ground[r0:r1, :, None])
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def exposure_drift(t_s: float, drift: float, phases_rad: Sequence[float] | np.ndarray) -> tuple[float, float]:
    """Slow auto-exposure wander: ``(gain, offset_dn)`` at ``t_s``; gain within ``1 +- drift``, offset within
    ``+-40 drift`` DN, periods 7-31 s."""
    ph = phases_rad
    gain = 1.0 + drift * (0.7 * math.sin(_TAU * t_s / 23.0 + ph[0]) + 0.3 * math.sin(_TAU * t_s / 7.3 + ph[1]))
    offset = 40.0 * drift * (0.6 * math.sin(_TAU * t_s / 31.0 + ph[2]) + 0.4 * math.sin(_TAU * t_s / 11.0 + ph[3]))
    return gain, offset


def apply_camera_effects(img: np.ndarray, gain: float, offset_dn: float, rng: np.random.Generator, *,
                         read_noise_dn: float, shot_noise_dn2_per_dn: float) -> np.ndarray:
    """Exposure (gain, offset) and sensor noise (variance ``read^2 + shot * level``) on a BGR ``uint8`` image."""
    x = img.astype(np.float32) * float(gain) + float(offset_dn)
    var = read_noise_dn**2 + shot_noise_dn2_per_dn * np.maximum(x, 0.0)
    x += np.sqrt(var) * rng.standard_normal(x.shape, dtype=np.float32)
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


# ------------------------------------------------------------------------------------------------------------
# trajectory (pure, analytic in time)
# ------------------------------------------------------------------------------------------------------------
def _smootherstep(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """C2 ramp 0 -> 1 on [0, 1] and its derivative."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6 * u - 15) + 10), 30 * u * u * (u - 1) ** 2


def _knots(rng: np.random.Generator, s_max_m: float, lo: float, hi: float, dmin_m: float, dmax_m: float,
           min_change: float) -> tuple[np.ndarray, np.ndarray]:
    """Knot positions (m) covering [0, s_max_m] and values in [lo, hi]; successive values differ by at least
    ``min_change`` when the range allows. Drawn sequentially, so a longer run keeps the same prefix."""
    s = [-rng.uniform(0.0, dmax_m)]
    vals = [rng.uniform(lo, hi)]
    while s[-1] <= s_max_m + dmax_m:
        s.append(s[-1] + rng.uniform(dmin_m, dmax_m))
        val = rng.uniform(lo, hi)
        if hi - lo > 2.5 * min_change:
            for _ in range(20):
                if abs(val - vals[-1]) >= min_change:
                    break
                val = rng.uniform(lo, hi)
        vals.append(val)
    return np.array(s), np.array(vals)


def _eval_knots(knots_s: np.ndarray, knots_v: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Value and d/ds of the smootherstep interpolation between knots."""
    i = np.clip(np.searchsorted(knots_s, s, side="right") - 1, 0, len(knots_s) - 2)
    s0, s1 = knots_s[i], knots_s[i + 1]
    v0, v1 = knots_v[i], knots_v[i + 1]
    L = s1 - s0
    S, dS = _smootherstep((s - s0) / L)
    return v0 + (v1 - v0) * S, (v1 - v0) * dS / L


@dataclass(frozen=True, slots=True)
class Kinematics:
    """The exact state of the vehicle at times ``t_s`` (arrays of length N; SI units; world frame z up).

    ``roll/pitch/yaw_rad``: vehicle attitude (vibration-free, what a level ruler reads; yaw continuous).
    ``roll/pitch/yaw_inst_rad``: instantaneous attitude with vibration (yaw continuous).
    ``R_world_from_body``: (N, 3, 3) instantaneous attitude. ``omega_body_rad_s`` / ``alpha_body_rad_s2``:
    instantaneous angular velocity / acceleration in the body frame. ``p_base_world_m`` / ``a_base_world_m_s2``:
    base_link origin position / acceleration (N, 3). ``speed_m_s``, ``yaw_rate_rad_s`` (vehicle, no vibration),
    ``distance_m`` travelled.
    """

    t_s: np.ndarray
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    roll_inst_rad: np.ndarray
    pitch_inst_rad: np.ndarray
    yaw_inst_rad: np.ndarray
    R_world_from_body: np.ndarray
    omega_body_rad_s: np.ndarray
    alpha_body_rad_s2: np.ndarray
    p_base_world_m: np.ndarray
    a_base_world_m_s2: np.ndarray
    speed_m_s: np.ndarray
    yaw_rate_rad_s: np.ndarray
    distance_m: np.ndarray


class Trajectory:
    """The analytic motion of one simulated run (deterministic per ``cfg.seed``).

    :meth:`sample` evaluates the exact state at any times within the run. Random parameters are drawn once
    in the constructor from independent streams.
    """

    _FINE_DT_S = 2e-3

    def __init__(self, cfg: SimConfig) -> None:
        self.cfg = cfg
        v0 = cfg.speed_m_s
        # speed: slow oscillation
        rs = _rng(cfg, _STREAM_SPEED)
        self._speed_phase = float(rs.uniform(0, _TAU))
        s_max = v0 * (1 + cfg.speed_variation) * cfg.duration_s + 1.0
        # terrain
        rt = _rng(cfg, _STREAM_TERRAIN)
        rough = math.radians(cfg.roll_roughness_deg)
        self._roll_knots = _knots(rt, s_max, math.radians(cfg.roll_min_deg) + rough,
                                  math.radians(cfg.roll_max_deg) - rough, cfg.roll_knot_min_m, cfg.roll_knot_max_m,
                                  math.radians(cfg.roll_min_change_deg))
        self._rough = [(rough / 2, 1.3, float(rt.uniform(0, _TAU))), (rough / 2, 2.1, float(rt.uniform(0, _TAU)))]
        self._pitch_knots = _knots(rt, s_max, math.radians(cfg.pitch_min_deg), math.radians(cfg.pitch_max_deg),
                                   cfg.pitch_knot_min_m, cfg.pitch_knot_max_m, 0.0)
        # steering: three sinusoids, amplitudes summing to steering_amp_deg
        rst = _rng(cfg, _STREAM_STEER)
        w = rst.uniform(0.5, 1.0, 3)
        amp = math.radians(cfg.steering_amp_deg) * w / w.sum()
        per = rst.uniform(cfg.steering_period_min_s, cfg.steering_period_max_s, 3)
        ph = rst.uniform(0, _TAU, 3)
        self._steer = list(zip(amp.tolist(), per.tolist(), ph.tolist(), strict=True))
        # vibration: per DOF (roll, pitch, yaw, x, y, z) sums of sinusoids
        rv = _rng(cfg, _STREAM_VIB)
        k = cfg.vibration
        modes = [
            (rv.uniform(cfg.chassis_hz_min, cfg.chassis_hz_max), cfg.chassis_bandwidth,
             [math.radians(cfg.chassis_roll_rms_deg), math.radians(cfg.chassis_pitch_rms_deg),
              math.radians(cfg.chassis_yaw_rms_deg), cfg.chassis_heave_rms_m / 2, cfg.chassis_heave_rms_m / 2,
              cfg.chassis_heave_rms_m]),
            (rv.uniform(cfg.structure_hz_min, cfg.structure_hz_max), cfg.structure_bandwidth,
             [math.radians(cfg.structure_rms_deg), math.radians(cfg.structure_rms_deg),
              math.radians(cfg.structure_rms_deg) / 2, cfg.structure_heave_rms_m / 2,
              cfg.structure_heave_rms_m / 2, cfg.structure_heave_rms_m]),
            (rv.uniform(cfg.engine_hz_min, cfg.engine_hz_max), cfg.engine_bandwidth,
             [math.radians(cfg.engine_rms_deg), math.radians(cfg.engine_rms_deg),
              math.radians(cfg.engine_rms_deg) / 2, cfg.engine_heave_rms_m / 2, cfg.engine_heave_rms_m / 2,
              cfg.engine_heave_rms_m]),
        ]
        n_sin = 4
        freqs, amps, phases = [], [], []
        for f_c, bw, rms in modes:
            f = f_c * (1.0 + bw * rv.uniform(-1.0, 1.0, (n_sin, 6)))
            a = k * np.asarray(rms)[None, :] * math.sqrt(2.0 / n_sin) * np.ones((n_sin, 6))
            freqs.append(f)
            amps.append(a)
            phases.append(rv.uniform(0, _TAU, (n_sin, 6)))
        self._vib_f = np.vstack(freqs)  # (K, 6) Hz
        self._vib_a = np.vstack(amps)  # (K, 6) rad or m
        self._vib_p = np.vstack(phases)
        self.vibration_hz = {"chassis": float(modes[0][0]), "structure": float(modes[1][0]),
                             "engine": float(modes[2][0])}
        # position: numerically integrated heading on a fine grid (the rest is analytic)
        t_end = cfg.duration_s + 1.0
        self._fine_t = np.arange(0.0, t_end + self._FINE_DT_S, self._FINE_DT_S)
        v = self._speed(self._fine_t)[0]
        yaw = self._yaw(self._fine_t)[0]
        vx, vy = v * np.cos(yaw), v * np.sin(yaw)
        dt = self._FINE_DT_S
        self._fine_x = np.concatenate([[0.0], np.cumsum(0.5 * (vx[1:] + vx[:-1]) * dt)])
        self._fine_y = np.concatenate([[0.0], np.cumsum(0.5 * (vy[1:] + vy[:-1]) * dt)])
        self._fine_vx, self._fine_vy = vx, vy

    def _position_xy(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ground-track position (m) by cubic Hermite interpolation of the fine grid with the exact velocities
        (C1, so that its second derivative matches the analytic acceleration to O(dt^2))."""
        dt = self._FINE_DT_S
        i = np.clip((t / dt).astype(np.int64), 0, len(self._fine_t) - 2)
        u = t / dt - i
        h00 = (1 + 2 * u) * (1 - u) ** 2
        h10 = u * (1 - u) ** 2
        h01 = u * u * (3 - 2 * u)
        h11 = u * u * (u - 1)
        x = h00 * self._fine_x[i] + h10 * dt * self._fine_vx[i] + h01 * self._fine_x[i + 1] \
            + h11 * dt * self._fine_vx[i + 1]
        y = h00 * self._fine_y[i] + h10 * dt * self._fine_vy[i] + h01 * self._fine_y[i + 1] \
            + h11 * dt * self._fine_vy[i + 1]
        return x, y

    # -- vehicle (vibration-free) ----------------------------------------------------------------------------
    def _speed(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """speed (m/s), its derivative (m/s^2) and distance travelled (m)."""
        cfg = self.cfg
        v0, av, w = cfg.speed_m_s, cfg.speed_variation, _TAU / cfg.speed_period_s
        ph = self._speed_phase
        v = v0 * (1.0 + av * np.sin(w * t + ph))
        dv = v0 * av * w * np.cos(w * t + ph)
        s = v0 * (t - av / w * (np.cos(w * t + ph) - math.cos(ph)))
        return v, dv, s

    def _yaw(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """vehicle heading (rad, continuous) and yaw rate (rad/s)."""
        yaw = np.zeros_like(t)
        rate = np.zeros_like(t)
        for a, per, ph in self._steer:
            w = _TAU / per
            yaw += a * np.sin(w * t + ph)
            rate += a * w * np.cos(w * t + ph)
        cfg = self.cfg
        if cfg.headland_turn:
            r = math.radians(cfg.turn_yaw_rate_deg_s)
            tr = cfg.turn_ramp_s
            t0 = turn_start_s(cfg)
            t_const = math.pi / r - tr
            t1 = t0 + tr  # ramp up ends
            t2 = t1 + t_const  # ramp down starts
            u1 = np.clip((t - t0) / tr, 0, 1)
            u2 = np.clip((t - t2) / tr, 0, 1)
            S1, _ = _smootherstep(u1)
            S2, _ = _smootherstep(u2)
            int1 = tr * (u1**6 - 3 * u1**5 + 2.5 * u1**4)  # integral of the ramp-up
            int2 = tr * (u2**6 - 3 * u2**5 + 2.5 * u2**4)
            yaw += r * (int1 + np.clip(t - t1, 0.0, t2 - t1) + np.clip(t - t2, 0.0, tr) - int2)
            rate += r * (S1 - S2)
        return yaw, rate

    def _vehicle(self, t: np.ndarray) -> dict[str, np.ndarray]:
        v, dv, s = self._speed(t)
        roll, droll_ds = _eval_knots(*self._roll_knots, s)
        for a, lam, ph in self._rough:
            roll = roll + a * np.sin(_TAU * s / lam + ph)
            droll_ds = droll_ds + a * _TAU / lam * np.cos(_TAU * s / lam + ph)
        pitch, dpitch_ds = _eval_knots(*self._pitch_knots, s)
        yaw, yaw_rate = self._yaw(t)
        return {"v": v, "dv": dv, "s": s, "roll": roll, "pitch": pitch, "yaw": yaw,
                "roll_dot": droll_ds * v, "pitch_dot": dpitch_ds * v, "yaw_dot": yaw_rate}

    # -- vibration -------------------------------------------------------------------------------------------
    def _vib(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 6) value, rate and second derivative of (d_roll, d_pitch, d_yaw, x, y, z)."""
        w = _TAU * self._vib_f  # (K, 6)
        arg = t[:, None, None] * w[None] + self._vib_p[None]
        s, co = np.sin(arg), np.cos(arg)
        a = self._vib_a[None]
        return (a * s).sum(axis=1), (a * w * co).sum(axis=1), (-a * w * w * s).sum(axis=1)

    def _omega(self, t: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
        veh = self._vehicle(t)
        vib, vib_rate, vib_acc = self._vib(t)
        w_veh = body_rate_from_euler_rates(veh["roll"], veh["pitch"], veh["roll_dot"], veh["pitch_dot"],
                                           veh["yaw_dot"])
        w_vib = body_rate_from_euler_rates(vib[:, 0], vib[:, 1], vib_rate[:, 0], vib_rate[:, 1], vib_rate[:, 2])
        R_vib = R_world_from_body_batch(vib[:, 0], vib[:, 1], vib[:, 2])
        w = np.einsum("nji,nj->ni", R_vib, w_veh) + w_vib  # R_vib^T w_veh + w_vib
        return veh, vib, vib_acc, w

    _SAMPLE_CHUNK = 16384

    def sample(self, t_s: np.ndarray | Sequence[float] | float) -> Kinematics:
        """Exact state at times ``t_s`` (s since the start of the run); evaluated in chunks to bound memory."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if len(t) <= self._SAMPLE_CHUNK:
            return self._sample(t)
        parts = [self._sample(t[i:i + self._SAMPLE_CHUNK]) for i in range(0, len(t), self._SAMPLE_CHUNK)]
        return Kinematics(**{f.name: np.concatenate([getattr(k, f.name) for k in parts])
                             for f in dataclasses.fields(Kinematics)})

    def _sample(self, t: np.ndarray) -> Kinematics:
        veh, vib, vib_acc, w = self._omega(t)
        h = 1e-5
        alpha = (self._omega(t + h)[3] - self._omega(t - h)[3]) / (2 * h)
        R_veh = R_world_from_body_batch(veh["roll"], veh["pitch"], veh["yaw"])
        R_vib = R_world_from_body_batch(vib[:, 0], vib[:, 1], vib[:, 2])
        R = R_veh @ R_vib
        r_i, p_i, y_i = euler_from_R_batch(R)
        # continuous instantaneous yaw: the vehicle yaw plus the wrapped difference
        y_i = veh["yaw"] + np.angle(np.exp(1j * (y_i - veh["yaw"])))
        x, y = self._position_xy(t)
        p = np.stack([x, y, np.zeros_like(t)], axis=-1) + vib[:, 3:6]
        v, dv, yaw, yr = veh["v"], veh["dv"], veh["yaw"], veh["yaw_dot"]
        a_veh = np.stack([dv * np.cos(yaw) - v * yr * np.sin(yaw), dv * np.sin(yaw) + v * yr * np.cos(yaw),
                          np.zeros_like(t)], axis=-1)
        return Kinematics(t_s=t, roll_rad=veh["roll"], pitch_rad=veh["pitch"], yaw_rad=yaw, roll_inst_rad=r_i,
                          pitch_inst_rad=p_i, yaw_inst_rad=y_i, R_world_from_body=R, omega_body_rad_s=w,
                          alpha_body_rad_s2=alpha, p_base_world_m=p, a_base_world_m_s2=a_veh + vib_acc[:, 3:6],
                          speed_m_s=v, yaw_rate_rad_s=yr, distance_m=veh["s"])

    def distance_at(self, t_s: np.ndarray | Sequence[float]) -> np.ndarray:
        """Distance travelled (m) at times ``t_s`` (exact)."""
        return self._speed(np.asarray(t_s, dtype=float))[2]

    def time_at_distance(self, s_m: np.ndarray) -> np.ndarray:
        """Times (s) at which the vehicle has travelled ``s_m`` (monotonic speed > 0 required)."""
        s_m = np.asarray(s_m, dtype=float)
        s_fine = self._speed(self._fine_t)[2]
        t = np.interp(s_m, s_fine, self._fine_t)
        for _ in range(3):  # Newton refinement on the analytic distance
            v, _, s = self._speed(t)
            t = t - (s - s_m) / np.maximum(v, 1e-9)
        return t

    def camera_pose(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(R_world_from_cam, p_cam_world_m)`` of the optical frame at time ``t_s`` (vibration included)."""
        kin = self.sample([t_s])
        R_bo, p_cb = camera_mount(self.cfg)
        R_wb = kin.R_world_from_body[0]
        return R_wb @ R_bo, kin.p_base_world_m[0] + R_wb @ p_cb


# ------------------------------------------------------------------------------------------------------------
# IMU model (pure)
# ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ImuErrors:
    """The drawn MEMS errors of one run (IMU frame). Biases are per-sample arrays (N, 3)."""

    gyro_bias_rad_s: np.ndarray
    gyro_scale: np.ndarray
    gyro_noise_rad_s: np.ndarray
    accel_bias_m_s2: np.ndarray
    accel_scale: np.ndarray
    accel_noise_m_s2: np.ndarray


def draw_imu_errors(cfg: SimConfig, n: int) -> ImuErrors:
    """Biases with random walk, scale factors and white noise for ``n`` samples at ``cfg.imu_hz``."""
    rng = _rng(cfg, _STREAM_IMU)
    k = cfg.imu_error_scale
    dt = 1.0 / cfg.imu_hz
    mag = np.radians(rng.uniform(cfg.gyro_bias_min_deg_s, cfg.gyro_bias_max_deg_s, 3))
    b0 = k * mag * rng.choice([-1.0, 1.0], 3)
    g_rw = k * cfg.gyro_bias_rw_rad_s_rts * math.sqrt(dt) * np.cumsum(rng.standard_normal((n, 3)), axis=0)
    g_scale = 1.0 + k * cfg.gyro_scale_error * rng.standard_normal(3)
    g_noise = k * cfg.gyro_noise_rad_s_rthz * math.sqrt(cfg.imu_hz) * rng.standard_normal((n, 3))
    a0 = k * cfg.accel_bias_m_s2 * rng.standard_normal(3)
    a_rw = k * cfg.accel_bias_rw_m_s2_rts * math.sqrt(dt) * np.cumsum(rng.standard_normal((n, 3)), axis=0)
    a_scale = 1.0 + k * cfg.accel_scale_error * rng.standard_normal(3)
    a_noise = k * cfg.accel_noise_m_s2_rthz * math.sqrt(cfg.imu_hz) * rng.standard_normal((n, 3))
    return ImuErrors(b0[None, :] + g_rw, g_scale, g_noise, a0[None, :] + a_rw, a_scale, a_noise)


def imu_true(cfg: SimConfig, kin: Kinematics) -> tuple[np.ndarray, np.ndarray]:
    """Exact gyro (rad/s) and specific force (m/s^2) in the IMU frame, (N, 3) each.

    Specific force ``f = R_imu_from_world (a_imu - g)`` with the IMU point's acceleration
    ``a_imu = a_base + R (alpha x r + omega x (omega x r))`` (lever arm ``r``: vibration, turning), per
    :mod:`fusion.conventions`.
    """
    R_bi, r = imu_mount(cfg)
    w, al = kin.omega_body_rad_s, kin.alpha_body_rad_s2
    rr = np.broadcast_to(r, w.shape)
    lever_body = np.cross(al, rr) + np.cross(w, np.cross(w, rr))
    a_imu_world = kin.a_base_world_m_s2 + np.einsum("nij,nj->ni", kin.R_world_from_body, lever_body)
    f_body = np.einsum("nji,nj->ni", kin.R_world_from_body, a_imu_world - cv.G_WORLD_M_S2[None, :])
    return w @ R_bi, f_body @ R_bi  # (R_bi^T x) row-wise


def imu_measured(gyro_true: np.ndarray, accel_true: np.ndarray, err: ImuErrors) -> tuple[np.ndarray, np.ndarray]:
    """MEMS outputs: ``scale * true + bias + noise`` per axis."""
    return (gyro_true * err.gyro_scale + err.gyro_bias_rad_s + err.gyro_noise_rad_s,
            accel_true * err.accel_scale + err.accel_bias_m_s2 + err.accel_noise_m_s2)


def inclinometer_readings(cfg: SimConfig, roll_rad: np.ndarray, pitch_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Level-ruler display: true + error (normal, sigma = accuracy/2, clipped to +-accuracy), rounded to the
    display resolution; rad in, rad out."""
    rng = _rng(cfg, _STREAM_INCL)
    acc = cfg.inclinometer_accuracy_deg
    res = cfg.inclinometer_resolution_deg
    out = []
    for x in (roll_rad, pitch_rad):
        e = np.clip(rng.normal(0.0, acc / 2.0, np.shape(x)), -acc, acc)
        d = np.degrees(x) + e
        if res > 0:
            d = np.round(d / res) * res
        out.append(np.radians(d))
    return out[0], out[1]


# ------------------------------------------------------------------------------------------------------------
# the shell: write a log
# ------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class SimSummary:
    """What :func:`simulate` wrote."""

    path: str
    truth_csv: str
    duration_s: float
    bytes: int
    messages: dict[str, int] = field(default_factory=dict)
    wall_time_s: float = 0.0
    frames: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {"path": self.path, "truth_csv": self.truth_csv, "duration_s": self.duration_s,
                "bytes": self.bytes, "messages": dict(self.messages), "wall_time_s": self.wall_time_s,
                "frames": self.frames}


def truth_csv_path(out_path: str | os.PathLike[str]) -> str:
    """``OUT.mcap`` -> ``OUT.truth.csv`` (beside the log)."""
    p = os.fspath(out_path)
    base = p[:-5] if p.endswith(".mcap") else p
    return base + ".truth.csv"


def _stamps_ns(cfg: SimConfig, rate_hz: float) -> np.ndarray:
    n = int(math.floor(cfg.duration_s * rate_hz + 1e-9))
    return np.round(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)


CSV_COLUMNS = ("t_ns", "roll_rad", "pitch_rad", "yaw_rad", "roll_inst_rad", "pitch_inst_rad", "yaw_inst_rad",
               "x_m", "y_m", "speed_m_s")


def simulate(cfg: SimConfig, out_path: str | Path, *, force: bool = False, progress: bool = False) -> SimSummary:
    """Simulate a field log per ``cfg`` and write it to ``out_path`` (MCAP) plus the truth sidecar CSV.

    Messages are written in receive-time order (as a recorder would). Raises
    :class:`logs.errors.LogWriteError` when an output exists without ``force``, ``ValueError`` on a bad
    texture.
    """
    import cv2

    from logs.errors import LogWriteError
    from logs.writer import LogWriter
    from tools.common import progress as progress_bar

    wall0 = time.perf_counter()
    out = os.fspath(out_path)
    csv_path = truth_csv_path(out)
    if os.path.exists(out) and not force:
        raise LogWriteError("output exists; pass --force to overwrite", path=out)
    if os.path.exists(csv_path) and not force:
        raise LogWriteError("truth sidecar exists; pass --force to overwrite", path=csv_path)
    texture = texture_for(cfg)
    traj = Trajectory(cfg)
    t0 = int(cfg.start_ns)
    K = cfg.K()
    R_bo, p_cb = camera_mount(cfg)
    R_bi, p_ib = imu_mount(cfg)

    # IMU at its rate (also the truth CSV rate)
    imu_rel_ns = _stamps_ns(cfg, cfg.imu_hz)
    kin = traj.sample(imu_rel_ns / 1e9)
    g_true, a_true = imu_true(cfg, kin)
    g_meas, a_meas = imu_measured(g_true, a_true, draw_imu_errors(cfg, len(imu_rel_ns)))
    rd = _rng(cfg, _STREAM_DELAY)
    imu_log_ns = imu_rel_ns + np.round(1e9 * (cfg.imu_delay_s + rd.uniform(0, cfg.imu_delay_jitter_s,
                                                                              len(imu_rel_ns)))).astype(np.int64)
    # truth at truth_hz
    tr_rel_ns = _stamps_ns(cfg, cfg.truth_hz)
    ktr = traj.sample(tr_rel_ns / 1e9)
    # camera
    cam_rel_ns = _stamps_ns(cfg, cfg.camera_hz)
    cam_log_ns = cam_rel_ns + np.round(1e9 * rd.uniform(cfg.camera_delay_min_s, cfg.camera_delay_max_s,
                                                        len(cam_rel_ns))).astype(np.int64)
    info_rel_ns = _stamps_ns(cfg, 1.0 / cfg.camera_info_period_s)
    # inclinometer at every spacing of travel
    s_end = float(traj.distance_at([cfg.duration_s])[0])
    n_marks = int(math.floor(s_end / cfg.inclinometer_spacing_m + 1e-9))
    marks_m = cfg.inclinometer_spacing_m * np.arange(1, n_marks + 1)
    incl_rel_ns = np.round(traj.time_at_distance(marks_m) * 1e9).astype(np.int64) if n_marks else \
        np.zeros(0, dtype=np.int64)
    incl_rel_ns = incl_rel_ns[incl_rel_ns < round(cfg.duration_s * 1e9)]
    kin_incl = traj.sample(incl_rel_ns / 1e9) if len(incl_rel_ns) else None
    if kin_incl is not None:
        incl_roll, incl_pitch = inclinometer_readings(cfg, kin_incl.roll_rad, kin_incl.pitch_rad)
    # odometry
    od_rel_ns = _stamps_ns(cfg, cfg.odom_hz) if cfg.odom else np.zeros(0, dtype=np.int64)
    if cfg.odom:
        ko = traj.sample(od_rel_ns / 1e9)
        ro = _rng(cfg, _STREAM_ODOM)
        od_speed = ko.speed_m_s + cfg.odom_speed_noise_m_s * ro.standard_normal(len(od_rel_ns))
        od_yaw_rate = ko.yaw_rate_rad_s + cfg.odom_yaw_rate_noise_rad_s * ro.standard_normal(len(od_rel_ns))

    # events in receive-time order: (log_time_ns, order, kind, index)
    events: list[tuple[int, int, str, int]] = [(t0, 0, "tf", 0)]
    events += [(t0 + int(t), 1, "info", i) for i, t in enumerate(info_rel_ns)]
    events += [(t0 + int(t), 2, "imu", i) for i, t in enumerate(imu_log_ns)]
    events += [(t0 + int(t), 3, "truth", i) for i, t in enumerate(tr_rel_ns)]
    events += [(t0 + int(t), 4, "incl", i) for i, t in enumerate(incl_rel_ns)]
    events += [(t0 + int(t), 5, "odom", i) for i, t in enumerate(od_rel_ns)]
    events += [(t0 + int(t), 6, "image", i) for i, t in enumerate(cam_log_ns)]
    events.sort()

    rc = _rng(cfg, _STREAM_CAMERA)
    drift_ph = rc.uniform(0, _TAU, 4)
    frame_seeds = rc.integers(0, 2**63 - 1, len(cam_rel_ns))
    cam_t = cam_rel_ns / 1e9
    kcam = traj.sample(cam_t)
    checks = (("gyro", g_meas), ("accel", a_meas), ("truth", ktr.roll_inst_rad), ("camera", kcam.p_base_world_m))
    for name, arr in checks:
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"simulate {out}: non-finite {name} values; check the SimConfig")

    with LogWriter(out, force=force) as w:
        w.add_metadata(METADATA_NAME, cfg.to_metadata())
        w.add_metadata("fieldroll.simulation.derived", {
            "texture": texture.name, "texture_m_per_px": repr(texture.m_per_px),
            "vibration_hz": json.dumps(traj.vibration_hz),
            "turn_start_s": repr(turn_start_s(cfg)) if cfg.headland_turn else "",
        })
        for log_ns, _, kind, i in progress_bar(events, total=len(events), desc="simulate", enabled=progress,
                                               unit="msg"):
            if kind == "imu":
                w.write_imu(c.TOPIC_IMU, t0 + int(imu_rel_ns[i]), g_meas[i], a_meas[i], log_time_ns=log_ns)
            elif kind == "truth":
                _write_truth_attitude(w, t0 + int(tr_rel_ns[i]), ktr, i)
            elif kind == "image":
                img = _render_exposure(cfg, traj, texture, float(cam_t[i]), kcam, i)
                gain, offset = exposure_drift(float(cam_t[i]), cfg.exposure_drift, drift_ph)
                img = apply_camera_effects(img, gain, offset, np.random.default_rng(int(frame_seeds[i])),
                                           read_noise_dn=cfg.read_noise_dn,
                                           shot_noise_dn2_per_dn=cfg.shot_noise_dn2_per_dn)
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(cfg.jpeg_quality)])
                if not ok:
                    raise LogWriteError("JPEG encoding failed", path=out, topic=c.TOPIC_IMAGE_COMPRESSED,
                                        t_ns=t0 + int(cam_rel_ns[i]))
                w.write_compressed_image(c.TOPIC_IMAGE_COMPRESSED, t0 + int(cam_rel_ns[i]), buf.tobytes(), "jpeg",
                                         log_time_ns=log_ns)
            elif kind == "info":
                w.write_camera_info(c.TOPIC_CAMERA_INFO, log_ns, cfg.width_px, cfg.height_px, K)
            elif kind == "incl":
                w.write_vector3(c.TOPIC_TRUTH, log_ns, (float(incl_roll[i]), float(incl_pitch[i]), 0.0))
            elif kind == "odom":
                w.write_odometry(c.TOPIC_ODOM, log_ns, float(od_speed[i]), float(od_yaw_rate[i]))
            elif kind == "tf":
                _write_mounts(w, log_ns, p_ib, R_bi, p_cb, R_bo)
        counts = dict(w.counts)
    _write_truth_csv(csv_path, t0 + imu_rel_ns, kin)
    return SimSummary(path=out, truth_csv=csv_path, duration_s=float(cfg.duration_s), bytes=os.path.getsize(out),
                      messages=counts, wall_time_s=time.perf_counter() - wall0, frames=len(cam_rel_ns))


def _render_exposure(cfg: SimConfig, traj: Trajectory, texture: GroundTexture, t_s: float, kcam: Kinematics,
                     i: int) -> np.ndarray:
    """The noise-free frame at ``t_s``: one render at the stamp, or the mean over the exposure (motion blur)."""
    K = cfg.K()
    R_bo, p_cb = camera_mount(cfg)
    if cfg.exposure_s > 0 and cfg.blur_samples > 1:
        ts = t_s + cfg.exposure_s * (np.arange(cfg.blur_samples) / (cfg.blur_samples - 1) - 0.5)
        kin = traj.sample(ts)
    else:
        kin, ts = kcam, np.array([t_s])
    acc = None
    for j in range(len(ts)):
        jj = i if kin is kcam else j
        R_wb = kin.R_world_from_body[jj]
        R_wc, p_wc = R_wb @ R_bo, kin.p_base_world_m[jj] + R_wb @ p_cb
        img = render_ground_view(texture, K, R_wc, p_wc, cfg.width_px, cfg.height_px, haze_m=cfg.haze_m)
        if cfg.canopy_height_m > 0:
            img = _with_canopy(cfg, img, K, R_wc, p_wc)
        acc = img.astype(np.float32) if acc is None else acc + img
    assert acc is not None
    return np.clip(acc / len(ts) + 0.5, 0, 255).astype(np.uint8) if len(ts) > 1 else img


def _with_canopy(cfg: SimConfig, ground_img: np.ndarray, K: np.ndarray, R_wc: np.ndarray,
                 p_wc: np.ndarray) -> np.ndarray:
    """``ground_img`` with the canopy layer (``cfg.canopy_height_m`` above the ground) in front of it: the leaf
    plane rendered as a ground ``canopy_height_m`` nearer to the camera, blended by its coverage mask (the mask
    rendered the same way, so that its edges are anti-aliased like the texture)."""
    leaves, mask = _cached_canopy(int(cfg.texture_seed), float(cfg.canopy_cover))
    p_c = np.asarray(p_wc, dtype=float) - np.array([0.0, 0.0, cfg.canopy_height_m])  # camera above the leaf plane
    top = render_ground_view(leaves, K, R_wc, p_c, cfg.width_px, cfg.height_px, haze_m=cfg.haze_m)
    alpha = render_ground_view(mask, K, R_wc, p_c, cfg.width_px, cfg.height_px, sky=False)  # (no haze without sky)
    a = alpha[..., :1].astype(np.float32) * np.float32(1.0 / 255.0)
    out = ground_img.astype(np.float32) * (1.0 - a) + top.astype(np.float32) * a
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _write_truth_csv(path: str, t_ns: np.ndarray, kin: Kinematics) -> None:
    tmp = f"{path}.tmp-{os.getpid()}"
    cols = [kin.roll_rad, kin.pitch_rad, kin.yaw_rad, kin.roll_inst_rad, kin.pitch_inst_rad, kin.yaw_inst_rad,
            kin.p_base_world_m[:, 0], kin.p_base_world_m[:, 1], kin.speed_m_s]
    try:
        with open(tmp, "w", newline="") as f:
            wr = csv.writer(f)
            wr.writerow(CSV_COLUMNS)
            for j in range(len(t_ns)):
                wr.writerow([int(t_ns[j])] + [repr(float(col[j])) for col in cols])
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def read_truth_csv(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The truth sidecar as arrays by column name (``t_ns`` as int64)."""
    with open(os.fspath(path), newline="") as f:
        rd = csv.reader(f)
        head = next(rd)
        rows = list(rd)
    if tuple(head) != CSV_COLUMNS:
        raise ValueError(f"{os.fspath(path)}: unexpected truth CSV columns {head}")
    out: dict[str, np.ndarray] = {"t_ns": np.array([int(r[0]) for r in rows], dtype=np.int64)}
    for j, name in enumerate(head[1:], start=1):
        out[name] = np.array([float(r[j]) for r in rows])
    return out


# ------------------------------------------------------------------------------------------------------------
# installation calibration scenario (two-position accelerometer calibration)
# ------------------------------------------------------------------------------------------------------------
METADATA_CALIBRATION = "fieldroll.simulation.calibration"
"""MCAP metadata record of a calibration log: the scenario's times and the pad's tilt (JSON-encoded values)."""

_STREAM_CALIB = 11


@dataclass(frozen=True, slots=True)
class CalibrationScenario:
    """The standard two-position inclinometer mount calibration, as a field engineer does it: the machine stands
    still with the engine idling on a (not necessarily level) pad, turns 180 deg on the spot, and stands still
    again. Used by :func:`simulate_calibration` with the *same* :class:`SimConfig` as a field log, so that the
    MEMS errors (drawn per seed, duration and IMU rate) are those of that log.

    ``turn_s`` (12) duration of the turn (C2 smootherstep in heading, peak rate 1.875 * 180 / turn_s deg/s);
    the two stands share the rest of ``SimConfig.duration_s`` equally and must each last ``min_still_s`` (5).
    The pad's tilt is drawn per seed within +-``pad_roll_max_deg`` (2) and +-``pad_pitch_max_deg`` (1.5);
    ``idle_roll_vibration_deg`` (0.03 x ``SimConfig.vibration``) is a roll oscillation at the chassis mode's
    lower frequency bound (engine idling).
    """

    turn_s: float = 12.0
    min_still_s: float = 5.0
    pad_roll_max_deg: float = 2.0
    pad_pitch_max_deg: float = 1.5
    idle_roll_vibration_deg: float = 0.03

    def still_s(self, cfg: SimConfig) -> float:
        """Length of each stand, s."""
        return 0.5 * (cfg.duration_s - self.turn_s)


def calibration_kinematics(cfg: SimConfig, scen: CalibrationScenario, t_s: np.ndarray) -> tuple[Kinematics,
                                                                                                   dict[str, float]]:
    """Exact state of the calibration run at ``t_s``: ``R = R_pad Rz(psi(t)) Rx(a(t))`` (turn about the body z
    axis, the pad's normal; idle vibration ``a`` about body x), base_link origin fixed. Returns the kinematics and
    the scenario's drawn values (pad roll/pitch, rad; stand and turn times, s)."""
    if scen.turn_s <= 0 or scen.still_s(cfg) < scen.min_still_s:
        raise ValueError(f"calibration scenario: duration_s {cfg.duration_s:g} s is too short for a {scen.turn_s:g} s "
                         f"turn between two stands of >= {scen.min_still_s:g} s")
    rng = _rng(cfg, _STREAM_CALIB)
    pad_roll = math.radians(scen.pad_roll_max_deg) * float(rng.uniform(-1.0, 1.0))
    pad_pitch = math.radians(scen.pad_pitch_max_deg) * float(rng.uniform(-1.0, 1.0))
    vib_phase = float(rng.uniform(0.0, _TAU))
    t = np.asarray(t_s, dtype=float)
    t1 = scen.still_s(cfg)
    T = scen.turn_s
    u = np.clip((t - t1) / T, 0.0, 1.0)
    inside = (t > t1) & (t < t1 + T)
    psi = math.pi * u * u * u * (u * (6 * u - 15) + 10)
    psi_d = np.where(inside, math.pi * 30 * u * u * (u - 1) ** 2 / T, 0.0)
    psi_dd = np.where(inside, math.pi * 60 * u * (2 * u - 1) * (u - 1) / (T * T), 0.0)
    A = math.radians(scen.idle_roll_vibration_deg) * cfg.vibration
    w = _TAU * cfg.chassis_hz_min
    a = A * np.sin(w * t + vib_phase)
    a_d = A * w * np.cos(w * t + vib_phase)
    a_dd = -A * w * w * np.sin(w * t + vib_phase)
    R_pad = cv.R_world_from_body(pad_roll, pad_pitch, 0.0)
    zeros = np.zeros_like(t)
    R_veh = np.einsum("ij,njk->nik", R_pad, R_world_from_body_batch(zeros, zeros, psi))
    R_inst = np.einsum("nij,njk->nik", R_veh, R_world_from_body_batch(a, zeros, zeros))
    roll, pitch, yaw = euler_from_R_batch(R_veh)
    roll_i, pitch_i, yaw_i = euler_from_R_batch(R_inst)
    s, cs = np.sin(a), np.cos(a)
    # R^T dR/dt = Rx^T [psi_d z]x Rx + [a_d x]x  ->  omega = (a_d, psi_d sin a, psi_d cos a)
    omega = np.stack([a_d, psi_d * s, psi_d * cs], axis=1)
    alpha = np.stack([a_dd, psi_dd * s + psi_d * a_d * cs, psi_dd * cs - psi_d * a_d * s], axis=1)
    n = len(t)
    kin = Kinematics(t_s=t, roll_rad=roll, pitch_rad=pitch, yaw_rad=np.unwrap(yaw), roll_inst_rad=roll_i,
                     pitch_inst_rad=pitch_i, yaw_inst_rad=np.unwrap(yaw_i), R_world_from_body=R_inst,
                     omega_body_rad_s=omega, alpha_body_rad_s2=alpha, p_base_world_m=np.zeros((n, 3)),
                     a_base_world_m_s2=np.zeros((n, 3)), speed_m_s=zeros.copy(), yaw_rate_rad_s=psi_d,
                     distance_m=zeros.copy())
    info = {"pad_roll_rad": pad_roll, "pad_pitch_rad": pad_pitch, "still1_end_s": t1, "turn_end_s": t1 + T,
            "turn_s": T}
    return kin, info


def simulate_calibration(cfg: SimConfig, out_path: str | Path, *, scenario: CalibrationScenario | None = None,
                         force: bool = False) -> SimSummary:
    """Write the calibration log of :class:`CalibrationScenario` for the IMU of ``cfg`` (same seed, duration and
    IMU rate give the same MEMS errors as ``simulate(cfg)``): ``/tf_static``, ``/imu/data_raw``, ``/odom``
    (speed 0) and the exact attitude on the truth topics; no camera. Plus the truth sidecar CSV."""
    from logs.errors import LogWriteError
    from logs.writer import LogWriter

    scen = scenario or CalibrationScenario()
    wall0 = time.perf_counter()
    out = os.fspath(out_path)
    csv_path = truth_csv_path(out)
    for p in (out, csv_path):
        if os.path.exists(p) and not force:
            raise LogWriteError("output exists; pass --force to overwrite", path=p)
    t0 = int(cfg.start_ns)
    R_bo, p_cb = camera_mount(cfg)
    R_bi, p_ib = imu_mount(cfg)
    imu_rel_ns = _stamps_ns(cfg, cfg.imu_hz)
    kin, info = calibration_kinematics(cfg, scen, imu_rel_ns / 1e9)
    g_true, a_true = imu_true(cfg, kin)
    g_meas, a_meas = imu_measured(g_true, a_true, draw_imu_errors(cfg, len(imu_rel_ns)))
    rd = _rng(cfg, _STREAM_DELAY)
    imu_log_ns = imu_rel_ns + np.round(1e9 * (cfg.imu_delay_s + rd.uniform(0, cfg.imu_delay_jitter_s,
                                                                              len(imu_rel_ns)))).astype(np.int64)
    tr_rel_ns = _stamps_ns(cfg, cfg.truth_hz)
    ktr, _ = calibration_kinematics(cfg, scen, tr_rel_ns / 1e9)
    od_rel_ns = _stamps_ns(cfg, cfg.odom_hz) if cfg.odom else np.zeros(0, dtype=np.int64)
    ro = _rng(cfg, _STREAM_ODOM)
    od_speed = cfg.odom_speed_noise_m_s * ro.standard_normal(len(od_rel_ns))
    ko, _ = calibration_kinematics(cfg, scen, od_rel_ns / 1e9)
    od_yaw_rate = ko.yaw_rate_rad_s + cfg.odom_yaw_rate_noise_rad_s * ro.standard_normal(len(od_rel_ns))
    events: list[tuple[int, int, str, int]] = [(t0, 0, "tf", 0)]
    events += [(t0 + int(t), 2, "imu", i) for i, t in enumerate(imu_log_ns)]
    events += [(t0 + int(t), 3, "truth", i) for i, t in enumerate(tr_rel_ns)]
    events += [(t0 + int(t), 5, "odom", i) for i, t in enumerate(od_rel_ns)]
    events.sort()
    with LogWriter(out, force=force) as w:
        w.add_metadata(METADATA_NAME, cfg.to_metadata())
        meta = {f.name: json.dumps(getattr(scen, f.name)) for f in dataclasses.fields(scen)}
        meta.update({k: repr(v) for k, v in info.items()})
        w.add_metadata(METADATA_CALIBRATION, meta)
        for log_ns, _, kind, i in events:
            if kind == "imu":
                w.write_imu(c.TOPIC_IMU, t0 + int(imu_rel_ns[i]), g_meas[i], a_meas[i], log_time_ns=log_ns)
            elif kind == "truth":
                _write_truth_attitude(w, t0 + int(tr_rel_ns[i]), ktr, i)
            elif kind == "odom":
                w.write_odometry(c.TOPIC_ODOM, log_ns, float(od_speed[i]), float(od_yaw_rate[i]))
            elif kind == "tf":
                _write_mounts(w, log_ns, p_ib, R_bi, p_cb, R_bo)
        counts = dict(w.counts)
    _write_truth_csv(csv_path, t0 + imu_rel_ns, kin)
    return SimSummary(path=out, truth_csv=csv_path, duration_s=float(cfg.duration_s), bytes=os.path.getsize(out),
                      messages=counts, wall_time_s=time.perf_counter() - wall0, frames=0)
