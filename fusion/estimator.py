"""The streaming attitude estimator: a thin stateful shell around the pure steps of :mod:`fusion.ekf`.

Data flow of :class:`Estimator`
-------------------------------
* ``feed_imu(t_ns, gyro_rad_s, accel_m_s2)``: one raw IMU sample (IMU frame). It is validated (finite, in
  range), rotated into base_link and accumulated; every ``timing.filter_period_s`` of sensor time a *filter
  step* runs: EKF prediction with the step's rotation vector (sum of the angle increments plus the
  second-order coning term; PX4 EKF2-style down-sampling), the updates that became due (accelerometer
  tilt, zero rate, vision), the vibration band model, an output. Returns the new
  :class:`EstimatorState` when a step completed, else ``None``.
* ``feed_roll(measurement)``: a vision :class:`~fusion.types.RollMeasurement`, *whenever it arrives*. It is
  fused at its capture time ``t_ns``: if that lies in a step already run, the filter goes back to the step
  before it in the state history (``timing.history_s`` long), adds the measurement to that step and re-runs
  every later step with its stored inputs and updates (the delayed horizon of PX4 EKF2, with the whole
  horizon re-propagated). Within a step the measurement is moved to the step's end with the step's Euler
  roll rate. Two frames of the same keyframe also give a heading-rate measurement: the chain's heading change
  against the raw gyro's over the same interval observes the vertical gyro bias (``vision.yaw_sigma_rad``;
  otherwise unobserved while driving, and the relative heading ``yaw_rad`` drifts with it). Frames captured while
  the filter still levels (its first ``timing.init_s``) are kept instead: their rotations from their keyframe
  against the raw gyro fit the roll-axis gyro bias the levelling needs (``vision.levelling_bias``,
  :mod:`fusion.levelling`); the filter then starts with that bias.
* ``feed_odom(t_ns, speed_m_s)``: optional forward speed for centripetal compensation of the accelerometer and,
  while it is fresh, the non-holonomic constraint (:class:`fusion.config.NhcUpdate`).

The accelerometer update (see :class:`fusion.config.AccelUpdate`) has two measurements: the window mean of the
specific force with hard gates (a vehicle), and its low-pass in a gyro-propagated frame with soft weights and a
bias-coupled Jacobian (a handheld or drone IMU), used automatically while the window path rejects many windows.
With fresh odometry on the window path the specific force is also integrated into the lateral velocity state
``v_y`` (with an accelerometer y-bias state), measured as zero at each window's end; the window's roll is then not
fused (its pitch is). The vibration band model's validity test switches it off (``vibration_model_off``) where
the rates are not a vehicle's vibration (:class:`fusion.config.Vibration` ``validity_*``).

Rules for bad input (each counted in :class:`Counters` and flagged in the step's ``flags``)
-----------------------------------------------------------------------------------------------
* NaN/Inf or out-of-range IMU samples are dropped before they touch the state (``input rejected``); the next
  accepted sample (not across a gap or a backwards stamp) first feeds stand-ins on the line from the last used
  sample (``Estimator._bridge``).
* A stamp that does not increase is dropped (``imu_backwards``); ``timing.backwards_reset_count``
  consecutive ones are a clock reset and re-initialise the filter.
* A stamp step above ``timing.max_gap_s`` is a gap (counted in ``gaps``, flag ``gap`` on the next output). Up to
  ``timing.bridge_gap_s`` it is bridged (``gaps_bridged``): stand-in samples (the running mean of the roll- and
  pitch-axis rates, the yaw-axis rate and the specific force on the line between the samples on either side)
  integrate the rotation across it, and roll/pitch variance grows by the rate change they may miss
  (``(max(s_rate, timing.bridge_rate_floor_rad_s) * gap)^2``, ``s_rate`` the recent spread of the step rates);
  the accelerometer windows, the standstill test, the low-pass, the vibration model and the lateral velocity
  restart after it. A longer gap is not integrated (the rate is unknown),
  roll/pitch variance grows by ``(timing.gap_rate_sigma_rad_s * gap)^2``, the same models restart, and vision
  frames captured inside it (more than ``max_gap_s`` before its end) are stale: the attitude at their capture
  time is not modelled. Above ``timing.reset_gap_s`` the filter re-initialises.
  During the start-up levelling both are handled alike (dropped and flagged; a run of backwards stamps levels
  again), and a gap starts the levelling again from the sample after it (flag ``gap`` on the first output).
* The streaming estimator never raises on numbers and never emits NaN: an update whose innovation covariance
  is not positive definite is skipped (``numeric_rejected``), P is kept symmetric positive definite
  (``covariance_repairs``), and ``accel.relevel_after_rejections`` consecutive gated-out accelerometer
  updates inflate the attitude variance (``accel_relevels``) so that a drifted attitude re-levels; as many
  consecutive gated-out constraint updates restart ``v_y`` and inflate it (``nhc_restarts``).
* Vision measurements that are not ``ok``, non-finite, too uncertain, out of order, or older than the history
  are rejected (counted by reason); fused ones pass a chi-square gate. The levelling's bias fit uses only frames
  with a finite rotation from their keyframe and a variance > 0, and is not used when its residuals fail their
  99.9 % chi-square gate or it is not finite (``levelling_bias_rejected``).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from fusion import ekf
from fusion.config import EstimatorConfig, check_estimator_config
from fusion.conventions import (
    GRAVITY_M_S2,
    NS_PER_S,
    R_world_from_body,
    euler_from_R,
    roll_pitch_from_accel,
    wrap_angle_rad,
)
from fusion.levelling import (
    chain_gyro_bias,
    chi2_quantile,
    euler_roll_rate,
    levelling_weight,
    move_to_end_rad,
)
from fusion.models import (
    BAY,
    BX,
    BY,
    BZ,
    CP,
    N_STATE,
    PITCH,
    ROLL,
    VY,
    C,
    accel_pitch,
    accel_tilt,
    accel_tilt_lowpassed,
    lever_arm_accel_m_s2,
    tilt_jacobian,
    vision_pitch,
    vision_roll,
    zero_rate,
)
from fusion.types import RollMeasurement

FLAG_INITIALISING = 1
FLAG_VISION_REJECTED = 2
FLAG_ACCEL_REJECTED = 4
FLAG_INPUT_REJECTED = 8
FLAG_GAP = 16
FLAG_STANDSTILL = 32
"""A zero-rate update on all three axes: standing still, odometry at zero speed (without odometry only the rates
across gravity are fused, unflagged: ``zero_rate.speed_max_m_s``)."""
FLAG_VISION_FUSED = 64
FLAG_VIBRATION_OFF = 128
"""The band model's validity test says the rates are not a vehicle's vibration: the vibration-free output is the
instantaneous one (``vibration.validity_*``)."""
FLAG_ACCEL_LOWPASS = 256
"""The accelerometer is measured by its low-pass path (``accel.lowpass_mode``: ``always``, or ``auto`` while the
window path rejects many windows: a hand-held IMU, or a vehicle under heavy vibration; counted in
``accel_lowpass_windows``), not by the window means with their hard gates."""
FLAG_NAMES = {FLAG_INITIALISING: "initialising", FLAG_VISION_REJECTED: "vision_rejected",
              FLAG_ACCEL_REJECTED: "accel_rejected", FLAG_INPUT_REJECTED: "input_rejected", FLAG_GAP: "gap",
              FLAG_STANDSTILL: "standstill", FLAG_VISION_FUSED: "vision_fused",
              FLAG_VIBRATION_OFF: "vibration_model_off", FLAG_ACCEL_LOWPASS: "accel_lowpass"}


CLIP_MIN_ACCEL_M_S2 = 1.5 * GRAVITY_M_S2
"""Below this an axis's repeated largest magnitude is not taken as a clip level (a still or slow vehicle repeats its
values), m/s^2 (the same as ``fieldroll doctor``'s)."""
CLIP_MIN_REPEATS = 3
"""An axis's largest magnitude seen in this many samples ..."""
CLIP_PLATEAU = 0.98
"""... and in more samples than lie within this fraction below it since it was first seen, is its clip level
(``imu.accel_clip_m_s2`` = 0): a clipped signal piles up at its level, an unclipped peak (a pure sinusoid's too, or
a coarse ADC's largest step) has more samples just below its largest value than at it."""
CLIP_LEVELLING_SIGMA_RAD = math.radians(5.0)
"""Added (in quadrature) to the levelled roll and pitch sigma when the levelling's samples clipped on more than one
axis (``Estimator._unclip`` cannot restore them; a reviewer's case levelled 1.8 deg off), rad. Chosen, not tuned: a
few degrees, so that the first windows and frames that can be fused re-level it."""
BRIDGE_RATE_TAU_S = 1.0
"""Time constant of the running spread of the step rates that sizes a bridged gap's variance (``Estimator._bridge_gap``,
``timing.bridge_rate_floor_rad_s``), s."""
_ACC_ROT_MIN2 = math.radians(0.25) ** 2
"""Squared rotation per filter step (rad^2) below which the accelerometer window is summed without rotating."""
_EYE9 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)
_ZERO9 = (0.0,) * 9
_BW_ENBW = math.pi / (2.0 * math.sqrt(2.0))
"""Noise-equivalent bandwidth of a second-order Butterworth low-pass per unit cut-off frequency (pi / (2 sqrt 2))."""
_LP_WARM_FRACTION = 0.03
"""``auto``: the low-pass runs (started from the estimated gravity) once this fraction of windows is rejected by
the window path (low-passed), ..."""
_LP_COLD_FRACTION = 0.01
"""... and stops below this one while not in use (it costs ~10 % of the estimator's time)."""
_LP_HISTORY_TAUS = 5.0
"""``auto``: the windows kept for the low-pass's warm-up, in time constants (the Butterworth forgets its start as
exp(-t / tau): 0.7 % after five)."""
_LP_SWITCH_BACK = 2.0 / 3.0
"""The second-order output stays the measurement until the rms linear acceleration falls below this fraction
of ``accel.lowpass_switch_m_s2`` (hysteresis)."""


def _compose_exp(Q: tuple[float, ...], tx: float, ty: float, tz: float) -> tuple[float, ...]:
    """Row-major ``Q @ exp([t]x)`` in plain floats (Rodrigues)."""
    a2 = tx * tx + ty * ty + tz * tz
    if a2 < 1e-12:
        c1, c2 = 1.0 - a2 / 6.0, 0.5 - a2 / 24.0
    else:
        a = math.sqrt(a2)
        c1, c2 = math.sin(a) / a, (1.0 - math.cos(a)) / a2
    e = 1.0 - c2 * a2
    r = (e + c2 * tx * tx, c2 * tx * ty - c1 * tz, c2 * tx * tz + c1 * ty,
         c2 * ty * tx + c1 * tz, e + c2 * ty * ty, c2 * ty * tz - c1 * tx,
         c2 * tz * tx - c1 * ty, c2 * tz * ty + c1 * tx, e + c2 * tz * tz)
    r0, r1, r2, r3, r4, r5, r6, r7, r8 = r
    q0, q1, q2, q3, q4, q5, q6, q7, q8 = Q
    return (q0 * r0 + q1 * r3 + q2 * r6, q0 * r1 + q1 * r4 + q2 * r7, q0 * r2 + q1 * r5 + q2 * r8,
            q3 * r0 + q4 * r3 + q5 * r6, q3 * r1 + q4 * r4 + q5 * r7, q3 * r2 + q4 * r5 + q5 * r8,
            q6 * r0 + q7 * r3 + q8 * r6, q6 * r1 + q7 * r4 + q8 * r7, q6 * r2 + q7 * r5 + q8 * r8)


def _lp_stage(L: tuple[float, float, float], D: tuple[float, ...], f: tuple[float, float, float],
              Df: tuple[float, ...], R: tuple[float, ...], a: float, T: float, e: tuple[float, float, float],
              ) -> tuple[tuple[float, float, float], tuple[float, ...], tuple[float, float, float]]:
    """One first-order low-pass stage in the gyro-propagated frame, plain floats.

    ``L`` (body frame of the previous window's end) with its bias sensitivity ``D`` (row-major 3x3) is first
    moved to the current bias estimate (``L + D e``, ``e`` the change of the estimate since), then rotated into
    this window's end (``v = R^T L``, ``R`` = previous <- current, propagated with the bias-corrected gyro over
    ``T`` s) and mixed with the input ``f`` (sensitivity ``Df``) with weight ``a``. ``R^T L = L - theta x L``
    with ``d theta / d b = -T I``, so ``D <- (1 - a) (R^T D - T [v]x) + a Df``. Returns (new L, new D, v).
    """
    (vx, vy, vz), Dc = _lp_carry(L, D, R, T, e)
    k = 1.0 - a
    Ln = (vx + a * (f[0] - vx), vy + a * (f[1] - vy), vz + a * (f[2] - vz))
    Dn = tuple(k * dc + a * df for dc, df in zip(Dc, Df, strict=True))
    return Ln, Dn, (vx, vy, vz)


def _lp_carry(L: tuple[float, float, float], D: tuple[float, ...], R: tuple[float, ...], T: float,
              e: tuple[float, float, float]) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    """A low-pass memory vector carried into this window: moved to the current bias estimate (``L + D e``),
    rotated into the current body frame (``v = R^T L``); returns ``v`` and its bias sensitivity
    ``R^T D - T [v]x`` (see :func:`_lp_stage`)."""
    ex, ey, ez = e
    lx = L[0] + D[0] * ex + D[1] * ey + D[2] * ez
    ly = L[1] + D[3] * ex + D[4] * ey + D[5] * ez
    lz = L[2] + D[6] * ex + D[7] * ey + D[8] * ez
    vx = R[0] * lx + R[3] * ly + R[6] * lz
    vy = R[1] * lx + R[4] * ly + R[7] * lz
    vz = R[2] * lx + R[5] * ly + R[8] * lz
    RD = [R[i] * D[j] + R[3 + i] * D[3 + j] + R[6 + i] * D[6 + j] for i in range(3) for j in range(3)]
    return (vx, vy, vz), (RD[0], RD[1] + T * vz, RD[2] - T * vy, RD[3] - T * vz, RD[4], RD[5] + T * vx,
                          RD[6] + T * vy, RD[7] - T * vx, RD[8])


def _butterworth_coefficients(tau_s: float, period_s: float) -> tuple[float, float, float, float, float]:
    """``(b0, b1, b2, a1, a2)`` of a second-order Butterworth low-pass with cut-off ``sqrt(2) / (2 pi tau)`` Hz
    at the window rate ``1 / period_s`` (bilinear transform with pre-warping)."""
    fc = math.sqrt(2.0) / (2.0 * math.pi * tau_s)
    k = math.tan(math.pi * fc * period_s)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = k * k * norm
    return b0, 2.0 * b0, b0, 2.0 * (k * k - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k * k) * norm


def _butterworth_step(stages: list[tuple[tuple[float, float, float], tuple[float, ...]]],
                      x: tuple[float, float, float], R: tuple[float, ...], T: float, e: tuple[float, float, float],
                      bw: tuple[float, float, float, float, float],
                      ) -> list[tuple[tuple[float, float, float], tuple[float, ...]]]:
    """One window of the second-order Butterworth low-pass (transposed direct form II) in the gyro-propagated
    frame: its two state vectors are carried into the current body frame (:func:`_lp_carry`) and the input
    ``x`` (no bias sensitivity) enters. ``stages`` = [(s1, D1), (s2, D2), (output, D_output)]; returns the new
    ones (the output's D is that of the carried ``s1``: ``x`` has none)."""
    b0, b1, b2, a1, a2 = bw
    (v1, E1), (v2, E2) = _lp_carry(*stages[0], R, T, e), _lp_carry(*stages[1], R, T, e)
    y = (b0 * x[0] + v1[0], b0 * x[1] + v1[1], b0 * x[2] + v1[2])
    s1 = (b1 * x[0] - a1 * y[0] + v2[0], b1 * x[1] - a1 * y[1] + v2[1], b1 * x[2] - a1 * y[2] + v2[2])
    s2 = (b2 * x[0] - a2 * y[0], b2 * x[1] - a2 * y[1], b2 * x[2] - a2 * y[2])
    D1 = tuple(-a1 * dy + d2 for dy, d2 in zip(E1, E2, strict=True))
    D2 = tuple(-a2 * dy for dy in E1)
    return [(s1, D1), (s2, D2), (y, E1)]


def _window_rotation(px: float, py: float, pz: float, Q: tuple[float, ...] | None) -> tuple[float, ...]:
    """An accelerometer window's rotation (start <- end): the small-rotation start exp([p]x) times ``Q`` (the
    rotating part, row-major; None: none)."""
    E = _compose_exp(_EYE9, px, py, pz) if px or py or pz else _EYE9
    if Q is None:
        return E
    return tuple(E[3 * i] * Q[j] + E[3 * i + 1] * Q[3 + j] + E[3 * i + 2] * Q[6 + j]
                 for i in range(3) for j in range(3))


def _gravity_rotated(roll_rad: float, pitch_rad: float, tx: float, ty: float, tz: float) -> tuple[float, float, float]:
    """Gravity (specific force at rest, m/s^2) of an attitude, in the body frame after a further small rotation
    ``(tx, ty, tz)`` rad (first order: ``v - theta x v``)."""
    cp = math.cos(pitch_rad)
    vx, vy, vz = (-math.sin(pitch_rad) * GRAVITY_M_S2, cp * math.sin(roll_rad) * GRAVITY_M_S2,
                  cp * math.cos(roll_rad) * GRAVITY_M_S2)
    return (vx - ty * vz + tz * vy, vy - tz * vx + tx * vz, vz - tx * vy + ty * vx)


_wrap_angle = ekf.compiled(wrap_angle_rad, namespace=globals(), name="_wrap_angle")
_band_check = ekf.compiled(ekf.band_validity_step, namespace=globals(), name="_band_check")


@ekf.compiled
def _output_kernel(t_ns: int, x: np.ndarray, P: np.ndarray, gx: float, gy: float, gz: float, dt_s: float,
                   yaw_rad: float, yaw_var_rad2: float, yaw_q: float, band_s: np.ndarray, band_M: np.ndarray,
                   band_var_rad2: float, rate_roll: float, rate_pitch: float, advance: bool, band_step: bool,
                   flags: int, band_HA: np.ndarray, band_par: np.ndarray, band_chk: np.ndarray,
                   ) -> tuple:  # type: ignore[type-arg]
    """The numbers of one output (compiled with :mod:`fusion.ekf`'s kernels when numba is available).

    With ``advance`` the relative yaw is integrated over the step (``dt_s``, mean body rate ``g - b`` with the
    posterior bias) and its variance grows by the z-bias uncertainty and the gyro noise (``yaw_q``); with
    ``band_step`` the band model runs one step in place on ``band_s`` (``[s; z] <- M_step [s; z]``, the last
    row: the step's Euler roll/pitch rates in, the vibration angles out). The vibration is the last row of
    ``band_s`` (zero after a gap or when the band model is off). Before the band step, the validity test
    (:func:`fusion.ekf.band_validity_step`) runs in place on ``band_chk`` = (running means of roll and pitch, off
    0/1) with the step's innovations ``z - band_HA @ s`` and ``band_par`` = (1 / S, weight, off level, on level);
    while it says off, the vibration is 0 and ``FLAG_VIBRATION_OFF`` is set. Returns the first 15 fields of
    :class:`EstimatorState` (``t_ns`` .. ``flags``) and the yaw variance."""
    roll, pitch = x[ROLL], x[PITCH]
    bx, by, bz = x[BX], x[BY], x[BZ]
    p, q, r = gx - bx, gy - by, gz - bz
    if advance:
        cr, sr = math.cos(roll), math.sin(roll)
        cp = math.cos(pitch)
        yaw_rad = _wrap_angle(yaw_rad + dt_s * (q * sr + r * cr) / max(cp, 1e-3))
        yaw_var_rad2 += P[BZ, BZ] * dt_s * dt_s + yaw_q * dt_s
    last = band_s.shape[0] - 1
    if band_step:
        nu_r, nu_p = rate_roll, rate_pitch
        for k in range(last):
            nu_r -= band_HA[k] * band_s[k, 0]
            nu_p -= band_HA[k] * band_s[k, 1]
        m_r, m_p, off = _band_check(band_chk[0], band_chk[1], band_chk[2] > 0.5, nu_r * nu_r * band_par[0],
                                    nu_p * nu_p * band_par[0], band_par[1], band_par[2], band_par[3])
        band_chk[0] = m_r
        band_chk[1] = m_p
        band_chk[2] = 1.0 if off else 0.0
        band_s[last, 0] = rate_roll
        band_s[last, 1] = rate_pitch
        s_new = np.empty_like(band_s)
        for i in range(last + 1):
            for j in range(2):
                acc = 0.0
                for k in range(last + 1):
                    acc += band_M[i, k] * band_s[k, j]
                s_new[i, j] = acc
        band_s[:, :] = s_new
    vr, vp = band_s[last, 0], band_s[last, 1]
    if band_chk[2] > 0.5:
        vr = vp = 0.0
        flags |= FLAG_VIBRATION_OFF
    var_r, var_p = P[ROLL, ROLL], P[PITCH, PITCH]
    return (t_ns, roll - vr, pitch - vp, yaw_rad, math.sqrt(var_r + band_var_rad2), math.sqrt(var_p + band_var_rad2),
            math.sqrt(yaw_var_rad2), roll, pitch, math.sqrt(var_r), math.sqrt(var_p), (bx, by, bz), x[C],
            (p, q, r), flags, yaw_var_rad2)


def _to_imu(R: tuple[float, ...] | None, v: Sequence[float]) -> tuple[float, float, float]:
    """``v`` from the body frame into the IMU frame: ``R^T v`` for ``R`` = R_body_from_imu row-major (None: aligned)."""
    if R is None:
        return (v[0], v[1], v[2])
    return (R[0] * v[0] + R[3] * v[1] + R[6] * v[2], R[1] * v[0] + R[4] * v[1] + R[7] * v[2],
            R[2] * v[0] + R[5] * v[1] + R[8] * v[2])


def _to_body(R: tuple[float, ...] | None, v: Sequence[float]) -> tuple[float, float, float]:
    """``v`` from the IMU frame into the body frame: ``R v`` (see :func:`_to_imu`)."""
    if R is None:
        return (v[0], v[1], v[2])
    return (R[0] * v[0] + R[1] * v[1] + R[2] * v[2], R[3] * v[0] + R[4] * v[1] + R[5] * v[2],
            R[6] * v[0] + R[7] * v[1] + R[8] * v[2])


def _across(u: tuple[float, float, float]) -> np.ndarray:
    """Two orthonormal rows spanning the plane across the unit vector ``u`` (2, 3)."""
    a = np.array(u, dtype=float)
    e1 = np.cross(a, np.eye(3)[int(np.argmin(np.abs(a)))])
    e1 /= np.linalg.norm(e1)
    return np.vstack([e1, np.cross(a, e1)])


def flag_names(flags: int) -> list[str]:
    """Names of the bits set in ``flags``."""
    return [name for bit, name in FLAG_NAMES.items() if flags & bit]


class Counters(NamedTuple):
    """Event counters since construction (all plain counts). A NamedTuple, not a frozen dataclass: it is
    built at every filter step and a frozen dataclass's ``__init__`` costs several times more."""

    imu_accepted: int = 0
    imu_nonfinite: int = 0
    imu_out_of_range: int = 0
    imu_backwards: int = 0
    accel_clipped: int = 0
    """Samples with an accelerometer axis at its clip level (``imu.accel_clip_m_s2``) ..."""
    accel_clipped_windows: int = 0
    """... accelerometer windows that held them (their clipped axis restored from gravity's norm, ``_unclip``) ..."""
    accel_rejected_clipped: int = 0
    """... and those of them not fused (more than one axis clipped, or one that carries little of gravity)."""
    gaps: int = 0
    gaps_bridged: int = 0
    """Gaps (of ``gaps``) up to ``timing.bridge_gap_s`` bridged with stand-in samples (not in ``imu_accepted``)."""
    resets: int = 0
    steps: int = 0
    accel_fused: int = 0
    accel_lowpass_windows: int = 0
    """Accelerometer windows measured by the low-pass path (flag ``accel_lowpass``): the window path's gates and their
    rejection counters below do not apply to them."""
    accel_rejected_norm: int = 0
    accel_rejected_turn: int = 0
    accel_rejected_gate: int = 0
    zero_rate_updates: int = 0
    vision_fused: int = 0
    vision_delayed: int = 0
    vision_rejected_gate: int = 0
    vision_rejected_invalid: int = 0
    vision_rejected_stale: int = 0
    vision_failed: int = 0
    vision_levelling: int = 0
    """Frames taken during a start-up levelling for its gyro-bias fit (``vision.levelling_bias``) ..."""
    levelling_bias_fits: int = 0
    """... levellings that used the fit ..."""
    levelling_bias_rejected: int = 0
    """... and fits not used because their residuals failed the chi-square gate."""
    vision_resets: int = 0
    keyframe_changes: int = 0
    repropagated_steps: int = 0
    numeric_rejected: int = 0
    """Updates not applied because their innovation covariance was not positive definite or not finite."""
    covariance_repairs: int = 0
    """Steps whose covariance had to be made positive definite again (eigenvalues floored) or re-initialised."""
    accel_relevels: int = 0
    """Times the attitude variance was inflated after ``accel.relevel_after_rejections`` gated-out updates."""
    nhc_fused: int = 0
    """Non-holonomic constraint updates (``v_y = 0``, :class:`fusion.config.NhcUpdate`) applied ..."""
    nhc_rejected_gate: int = 0
    """... and rejected by their chi-square gate."""
    nhc_restarts: int = 0
    """Times the lateral velocity was restarted (0, uncorrelated) and the attitude variance inflated by the window
    roll's innovation squared after ``accel.relevel_after_rejections`` consecutive gated-out constraint updates (a
    drifted roll makes the predicted ``v_y`` grow as ``g e t``: without the restart the gate would never pass
    again and the roll, not fused from the windows while the constraint is active, would stay drifted)."""


_COUNTER_NAMES = Counters._fields
_tuple_new = tuple.__new__


class EstimatorState(NamedTuple):
    """Output of one filter step (or a snapshot).

    ``roll_rad``/``pitch_rad``: vibration-free vehicle attitude (what a level ruler reads), with 1-sigma
    ``sigma_roll_rad``/``sigma_pitch_rad``; ``roll_inst_rad``/``pitch_inst_rad``: instantaneous attitude
    (with vibration); ``yaw_rad``: gyro-integrated heading relative to the start (unobserved, drifts; its
    sigma grows with the bias uncertainty); ``rate_rad_s``: bias-corrected mean body rate of the step;
    ``flags``: bit set of ``FLAG_*``; ``counters``: totals so far. Immutable (a NamedTuple for the same
    reason as :class:`Counters`).
    """

    t_ns: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    sigma_roll_rad: float
    sigma_pitch_rad: float
    sigma_yaw_rad: float
    roll_inst_rad: float
    pitch_inst_rad: float
    sigma_roll_inst_rad: float
    sigma_pitch_inst_rad: float
    gyro_bias_rad_s: tuple[float, float, float]
    vision_offset_rad: float
    rate_rad_s: tuple[float, float, float]
    flags: int
    counters: Counters

    @property
    def initialising(self) -> bool:
        return bool(self.flags & FLAG_INITIALISING)

    @property
    def vision_rejected(self) -> bool:
        return bool(self.flags & FLAG_VISION_REJECTED)

    @property
    def accel_rejected(self) -> bool:
        return bool(self.flags & FLAG_ACCEL_REJECTED)

    @property
    def input_rejected(self) -> bool:
        return bool(self.flags & FLAG_INPUT_REJECTED)


class _VisionPayload:
    __slots__ = ("t_ns", "z_rad", "zp_rad", "var_rad2", "jump_var_rad2", "first", "reset", "nis", "fused",
                 "keyframe_id", "yaw_rad", "bias_rate", "bias_nis")

    def __init__(self, t_ns: int, z_rad: float, var_rad2: float, jump_var_rad2: float, first: bool,
                 zp_rad: float = math.nan, keyframe_id: int = 0, yaw_rad: float = math.nan) -> None:
        self.t_ns, self.z_rad, self.zp_rad, self.var_rad2 = t_ns, z_rad, zp_rad, var_rad2
        self.jump_var_rad2, self.first, self.reset = jump_var_rad2, first, False
        self.nis = math.nan
        self.fused = False
        self.keyframe_id, self.yaw_rad = keyframe_id, yaw_rad
        # heading-rate measurement against the previous frame of the same keyframe (see _heading_pair):
        # (measured mean vertical-axis bias rate, rad/s; its variance, rad^2/s^2) or None
        self.bias_rate: tuple[float, float] | None = None
        self.bias_nis = math.nan


ODOM_INTERVALS = 5
"""The odometry's interval is the median of its last this many intervals (its freshness limit follows it)."""
ODOM_MAX_AGE_NS = 3 * NS_PER_S
"""No speed is fresh for longer than this, however slow the odometry."""


class _Step:
    """One filter step's inputs and (after running) its posterior."""

    __slots__ = ("idx", "t_ns", "dt_s", "gyro", "extra_var", "accel", "zupt", "visions", "x", "P",
                 "x_pred", "P_pred", "F", "flags", "rate_roll", "rate_pitch", "accel_gated_innov2", "psi_raw", "vel",
                 "nhc", "pitch_only", "nhc_gated_innov2", "zupt_across")
    # set by run_step (the prior and posterior state and covariance, the transition Jacobian)
    x: np.ndarray
    P: np.ndarray
    x_pred: np.ndarray
    P_pred: np.ndarray
    F: np.ndarray

    def __init__(self, idx: int, t_ns: int, dt_s: float, gyro: tuple[float, float, float]) -> None:
        self.idx, self.t_ns, self.dt_s, self.gyro = idx, t_ns, dt_s, gyro
        self.extra_var = 0.0
        # (compensated low-passed specific force, sigma_rad, its tilt's bias sensitivity (2, 3) or None)
        self.accel: tuple[np.ndarray, float, np.ndarray | None] | None = None
        self.zupt: tuple[float, float, float] | None = None
        # without odometry: rows spanning the plane across the zero-rate window's gravity (2, 3); only the rate
        # across gravity is fused
        self.zupt_across: np.ndarray | None = None
        self.visions: list[_VisionPayload] = []
        self.flags = 0
        self.rate_roll = 0.0
        self.rate_pitch = 0.0
        self.accel_gated_innov2 = 0.0  # squared tilt innovation when the accelerometer update was gated out
        # raw-gyro heading (no bias removed) at the step's start and end, and its epoch (see _heading_pair)
        self.psi_raw: tuple[float, float, int] | None = None
        # the lateral velocity's inputs (lever-arm compensated mean f_y m/s^2, odometry speed m/s) while the
        # non-holonomic constraint is active, else None; a v_y = 0 update in this step; the window's pitch only
        self.vel: tuple[float, float] | None = None
        self.nhc = False
        self.pitch_only = False
        # when the v_y = 0 update was gated out: the squared roll innovation of the window's specific force (-1: not
        # gated out; see Counters.nhc_restarts)
        self.nhc_gated_innov2 = -1.0


def initial_state(roll_rad: float, pitch_rad: float, cfg: EstimatorConfig) -> tuple[np.ndarray, np.ndarray]:
    """State and covariance after levelling: attitude from the accelerometer, zero biases, no chain offset."""
    x = np.zeros(N_STATE)
    x[ROLL], x[PITCH] = roll_rad, pitch_rad
    P = np.zeros((N_STATE, N_STATE))
    P[ROLL, ROLL] = P[PITCH, PITCH] = cfg.attitude_sigma0_rad**2
    P[BX, BX] = P[BY, BY] = P[BZ, BZ] = cfg.imu.gyro_bias_sigma0_rad_s**2
    P[C, C] = P[CP, CP] = cfg.vision.offset_sigma0_rad**2
    P[VY, VY] = cfg.nhc.velocity_sigma0_m_s**2
    calibrated = any(cfg.imu.accel_bias_m_s2)
    P[BAY, BAY] = (cfg.nhc.accel_bias_calibrated_sigma_m_s2 if calibrated else cfg.nhc.accel_bias_sigma0_m_s2) ** 2
    return x, P


def levelled_covariance(P: np.ndarray, T_s: float, cfg: EstimatorConfig, *, weighted: bool = True) -> np.ndarray:
    """The levelling's roll covariance from its physics, for a start with the non-holonomic constraint active (a copy
    of ``P`` from :func:`initial_state`). The levelled roll errs by ``b_x T/2`` (the raw gyro, bias unknown, moves the
    mean attitude to the end; the Hann window's centroid is the middle too), ``b_ay / g`` (the accelerometer's y bias)
    and the mean lateral acceleration of a chassis whose vibration velocity changed over the window, divided by ``g``:
    with the plain mean (``timing.levelling_window = "boxcar"``, or ``weighted`` False: the estimator's fallback to it)
    exactly ``(v_y(T) - v_y(0)) / (g T)``, a known function of the velocity state's error at the end (``v_y = 0`` at
    ``T``): roll variance ``(s_bg T/2)^2 + (s_ba/g)^2 + 2 (s_v/(g T))^2`` with ``cov(roll, b_x) = -s_bg^2 T/2``,
    ``cov(roll, b_ay) = -s_ba^2/g``, ``cov(roll, v_y) = -s_v^2/(g T)`` (``s_bg`` ``imu.gyro_bias_sigma0_rad_s``,
    ``s_ba`` the bias state's prior, ``s_v`` ``nhc.sigma_m_s``). The Hann-weighted mean's part is
    ``-(1 / (g W)) int w'(t) v_y(t) dt`` (``W`` the weights' integral): its weight and slope vanish at ``T``, so it does
    not depend on ``v_y(T)``: ``cov(roll, v_y) = 0``, and the plain mean's ``2 (s_v/(g T))^2`` is kept as a
    conservative variance (a Monte Carlo of a 1.5-3 Hz sway gave the Hann part 0.39 of that sigma). The generic
    ``attitude_sigma0_rad`` (1.34 deg) is wider than this (0.56 deg at the defaults, ``timing.init_s`` 1 s): with it the
    constraint's first updates took the first fractions of a second's velocity as the roll, so a single sample mattered
    twice as much as in the levelling. Pitch keeps ``attitude_sigma0_rad`` (the x bias is not a state)."""
    P = P.copy()
    sbg2 = P[BX, BX]
    sba2 = P[BAY, BAY]
    sv2 = cfg.nhc.sigma_m_s**2
    g = GRAVITY_M_S2
    T = max(T_s, cfg.accel.period_s)
    half = 0.5 * T
    P[ROLL, :] = 0.0
    P[:, ROLL] = 0.0
    P[ROLL, ROLL] = sbg2 * half * half + sba2 / (g * g) + 2.0 * sv2 / (g * g * T * T)
    P[ROLL, BX] = P[BX, ROLL] = -sbg2 * half
    P[ROLL, BAY] = P[BAY, ROLL] = -sba2 / g
    if not weighted or cfg.timing.levelling_window == "boxcar":
        P[ROLL, VY] = P[VY, ROLL] = -sv2 / (g * T)
    return P


def run_step(x: np.ndarray, P: np.ndarray, step: _Step, cfg: EstimatorConfig,
             count: dict[str, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Run one filter step (pure apart from writing results into ``step``): predict, then zero-rate,
    non-holonomic constraint, accelerometer and vision updates. ``count`` (first run only) receives counter
    increments."""
    # = ekf.predict (the same kernel), plus the step's roll/pitch rates
    x_pred, P_pred, F, step.rate_roll, step.rate_pitch = ekf._predict_step(x, P, step.gyro, step.dt_s, cfg,
                                                                            step.vel)
    if step.extra_var == 0.0 and step.zupt is None and step.accel is None and not step.visions and not step.nhc:
        # prediction only (most steps): nothing below applies; the prediction of an SPD P is SPD
        step.x_pred, step.P_pred, step.F = x_pred, P_pred, F
        step.x, step.P = x_pred, P_pred
        return x_pred, P_pred
    if step.extra_var > 0.0:
        P_pred = P_pred.copy()
        P_pred[ROLL, ROLL] += step.extra_var
        P_pred[PITCH, PITCH] += step.extra_var
    # keyframe changes and chain re-acquisitions are process noise of the chain offset: they belong to the
    # prediction (so that the RTS smoother sees them), not to the update
    for v in step.visions:
        if v.first or v.reset:
            z = v.z_rad + step.rate_roll * (step.t_ns - v.t_ns) * 1e-9
            zp = v.zp_rad + step.rate_pitch * (step.t_ns - v.t_ns) * 1e-9
            x_pred = x_pred.copy()
            P_pred = P_pred.copy()
            x_pred[C] = wrap_angle_rad(z - x_pred[ROLL])
            x_pred[CP] = wrap_angle_rad(zp - x_pred[PITCH]) if math.isfinite(zp) else 0.0
            for i in (C, CP):
                P_pred[i, :] = 0.0
                P_pred[:, i] = 0.0
                P_pred[i, i] = cfg.vision.offset_sigma0_rad**2
        elif v.jump_var_rad2 > 0.0:
            P_pred = P_pred.copy()
            P_pred[C, C] += v.jump_var_rad2
            P_pred[CP, CP] += v.jump_var_rad2
    step.x_pred, step.P_pred, step.F = x_pred, P_pred, F
    xs, Ps = x_pred, P_pred
    flags = step.flags
    if step.zupt is not None:
        y, H = zero_rate(xs, np.array(step.zupt))
        E = step.zupt_across
        if E is None:  # still at zero speed (odometry): every axis
            xs, Ps, nis_z = ekf.update(xs, Ps, y, H, np.eye(3) * cfg.zero_rate.sigma_rad_s**2)
            flags |= FLAG_STANDSTILL
        else:  # gravity held, speed unknown: only the rate across gravity is known to be 0 (not flagged standstill)
            xs, Ps, nis_z = ekf.update(xs, Ps, E @ y, E @ H, np.eye(2) * cfg.zero_rate.sigma_rad_s**2)
        if count is not None:
            count["zero_rate_updates" if math.isfinite(nis_z) else "numeric_rejected"] += 1
    if step.nhc:
        # non-holonomic constraint: base_link's lateral velocity is zero (the vibration velocity is its noise)
        r_nhc = cfg.nhc.sigma_m_s**2
        y_n = -float(xs[VY])  # = models.nhc(xs)[0]: H selects v_y
        S = float(Ps[VY, VY]) + r_nhc
        if S > 0.0 and y_n * y_n / S <= cfg.nhc.gate_chi2:
            # = ekf.update(xs, Ps, y, H, r I) for models.nhc's H
            xs, Ps, nis_n = ekf._update_unit(xs, Ps, VY, y_n, r_nhc)
            if count is not None:
                count["nhc_fused" if math.isfinite(nis_n) else "numeric_rejected"] += 1
        else:
            step.nhc_gated_innov2 = float(accel_tilt(xs, step.accel[0])[0][0]) ** 2 if step.accel is not None else 0.0
            if count is not None:
                count["nhc_rejected_gate"] += 1
    if step.accel is not None and step.pitch_only:
        # the window's pitch alone (its roll is the constraint's: the same specific force)
        f, sigma, _ = step.accel
        y, _ = accel_pitch(xs, f)
        S = float(Ps[PITCH, PITCH]) + sigma * sigma
        if S > 0.0 and float(y[0]) ** 2 / S <= cfg.nhc.gate_chi2:
            # = ekf.update(xs, Ps, y, H, sigma^2) for models.accel_pitch's H
            xs, Ps, nis_u = ekf._update_unit(xs, Ps, PITCH, float(y[0]), sigma * sigma)
            if count is not None:
                count["accel_fused" if math.isfinite(nis_u) else "numeric_rejected"] += 1
        else:
            flags |= FLAG_ACCEL_REJECTED
            step.accel_gated_innov2 = float(y[0]) ** 2
            if count is not None:
                count["accel_rejected_gate"] += 1
    elif step.accel is not None:
        f, sigma, J_bias = step.accel
        if J_bias is None:
            y, _ = accel_tilt(xs, f)
            s00, s01, s11 = float(Ps[0, 0]) + sigma * sigma, float(Ps[0, 1]), float(Ps[1, 1]) + sigma * sigma
            H_acc = None
        else:
            y, H_acc = accel_tilt_lowpassed(xs, f, J_bias)
            S_acc = ekf.innovation_cov(Ps, H_acc, np.eye(2) * (sigma * sigma))
            s00, s01, s11 = float(S_acc[0, 0]), float(S_acc[0, 1]), float(S_acc[1, 1])
        det = s00 * s11 - s01 * s01
        y0, y1 = float(y[0]), float(y[1])
        nis = (s11 * y0 * y0 - 2.0 * s01 * y0 * y1 + s00 * y1 * y1) / det if det > 0.0 else math.nan
        if not math.isfinite(nis):
            if count is not None:
                count["numeric_rejected"] += 1
        elif nis <= cfg.accel.gate_chi2:
            if H_acc is None:
                # = ekf.update(xs, Ps, y, H, sigma^2 I) for H = models accel_tilt's (roll, pitch) selection
                xs, Ps, nis_u = ekf._update_roll_pitch(xs, Ps, y0, y1, sigma * sigma)
            else:
                xs, Ps, nis_u = ekf.update(xs, Ps, y, H_acc, np.eye(2) * (sigma * sigma))
            if count is not None:
                count["accel_fused" if math.isfinite(nis_u) else "numeric_rejected"] += 1
        else:
            flags |= FLAG_ACCEL_REJECTED
            step.accel_gated_innov2 = y0 * y0 + y1 * y1
            if count is not None:
                count["accel_rejected_gate"] += 1
    for v in step.visions:
        if v.bias_rate is not None:
            xs, Ps = _heading_rate_update(xs, Ps, v, cfg)
        z = v.z_rad + step.rate_roll * (step.t_ns - v.t_ns) * 1e-9  # move to the step's end
        y, H = vision_roll(xs, z)
        S = Ps[ROLL, ROLL] + 2 * Ps[ROLL, C] + Ps[C, C] + v.var_rad2
        nis = float(y[0] * y[0] / S) if S > 0.0 else math.nan
        v.nis = nis
        if nis <= cfg.vision.gate_chi2:
            xs, Ps, nis_u = ekf.update(xs, Ps, y, H, np.array([[v.var_rad2]]))
            if not math.isfinite(nis_u):
                if count is not None:
                    count["numeric_rejected"] += 1
                v.fused = False
                flags |= FLAG_VISION_REJECTED
                continue
            v.fused = True
            flags |= FLAG_VISION_FUSED
            if cfg.vision.use_pitch and math.isfinite(v.zp_rad):
                zp = v.zp_rad + step.rate_pitch * (step.t_ns - v.t_ns) * 1e-9
                yp, Hp = vision_pitch(xs, zp)
                Sp = Ps[PITCH, PITCH] + 2 * Ps[PITCH, CP] + Ps[CP, CP] + v.var_rad2
                if yp[0] * yp[0] / Sp <= cfg.vision.gate_chi2:
                    xs, Ps, _ = ekf.update(xs, Ps, yp, Hp, np.array([[v.var_rad2]]))
        else:
            v.fused = False
            flags |= FLAG_VISION_REJECTED
    # keep P symmetric positive definite (the Joseph form does, up to rounding; a long gap's inflation or a
    # pitch near 90 deg can still leave a non-positive eigenvalue)
    # (checked after updates and inflations only: a prediction F P F^T + Q of an SPD P with finite F is SPD)
    if (Ps is not P_pred or step.extra_var > 0.0) and not (
            float(Ps.diagonal().min()) > 0.0 and math.isfinite(float(Ps.sum()))) or step.extra_var > 0.0:
        Pr = ekf.repair_covariance(Ps)
        if Pr is None:  # cannot happen with finite inputs; never let it into the state
            Pr = initial_state(float(xs[ROLL]), float(xs[PITCH]), cfg)[1]
        if Pr is not Ps and count is not None:
            count["covariance_repairs"] += 1
        Ps = Pr
    step.flags = flags
    step.x, step.P = xs, Ps
    return xs, Ps


def _heading_rate_update(x: np.ndarray, P: np.ndarray, v: _VisionPayload, cfg: EstimatorConfig,
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The vision chain's heading change against the raw gyro's over the same interval (``v.bias_rate``, see
    :meth:`Estimator._heading_pair`): ``z = (psi_gyro_raw - psi_vision) / dt`` is the mean of the bias's Euler
    yaw rate, ``h(x) = (b_y sin roll + b_z cos roll) / cos pitch``; chi-square gated like the roll. Writes
    ``v.bias_nis``; returns the (updated or unchanged) state."""
    z, var = v.bias_rate  # type: ignore[misc]
    sr, cr = math.sin(float(x[ROLL])), math.cos(float(x[ROLL]))
    cp = max(math.cos(float(x[PITCH])), 1e-3)
    H = np.zeros((1, N_STATE))
    H[0, BY], H[0, BZ] = sr / cp, cr / cp
    y = z - (H[0, BY] * float(x[BY]) + H[0, BZ] * float(x[BZ]))
    S = float(H[0] @ P @ H[0]) + var
    v.bias_nis = y * y / S if S > 0.0 else math.nan
    if not v.bias_nis <= cfg.vision.gate_chi2:
        return x, P
    xn, Pn, nis = ekf.update(x, P, np.array([y]), H, np.array([[var]]))
    return (xn, Pn) if math.isfinite(nis) else (x, P)


MAX_SPEED_M_S = 100.0
"""Odometry speeds above this (360 km/h) are not a field machine's: ignored as corrupt input."""


class Estimator:
    """Streaming roll/pitch estimator (see the module docstring).

    Parameters
    ----------
    config : the estimator configuration.
    R_body_from_imu : 3x3 rotation of the IMU frame into base_link (from ``/tf_static``); identity if None.
    p_imu_in_body_m : IMU position in base_link, m (lever arm of the accelerometer); zero if None.
    use_vision, use_accel : switch measurement types off (the ``imu`` estimator has no vision).
    store_history : keep every step (prior, posterior, Jacobian) for :meth:`history` (offline smoothing).
    """

    def __init__(self, config: EstimatorConfig | None = None, *, R_body_from_imu: np.ndarray | None = None,
                 p_imu_in_body_m: np.ndarray | None = None, use_vision: bool = True, use_accel: bool = True,
                 store_history: bool = False) -> None:
        self.cfg = cfg = config or EstimatorConfig()
        check_estimator_config(cfg)
        Rm = np.eye(3) if R_body_from_imu is None else np.asarray(R_body_from_imu, dtype=float)
        if Rm.shape != (3, 3) or not np.all(np.isfinite(Rm)) or not np.allclose(Rm @ Rm.T, np.eye(3), atol=1e-6):
            raise ValueError(f"R_body_from_imu: not a finite 3x3 rotation matrix ({Rm.tolist()!r})")
        r = np.zeros(3) if p_imu_in_body_m is None else np.asarray(p_imu_in_body_m, dtype=float).reshape(3)
        if not np.all(np.isfinite(r)):
            raise ValueError(f"p_imu_in_body_m: {r.tolist()!r} is not finite")
        self._R: tuple[float, ...] | None = (None if np.allclose(Rm, np.eye(3), atol=1e-12)
                                             else tuple(float(v) for v in Rm.reshape(9)))
        self._lever = (float(r[0]), float(r[1]), float(r[2]))  # IMU position in base_link, m
        self._has_lever = any(self._lever)
        self.use_vision = use_vision and cfg.vision.enabled
        self.use_accel = use_accel and cfg.accel.enabled
        self.store_history = store_history
        t = cfg.timing
        self._period_ns = int(round(t.filter_period_s * NS_PER_S))
        self._gap_ns = int(round(t.max_gap_s * NS_PER_S))
        self._reset_gap_ns = int(round(t.reset_gap_s * NS_PER_S))
        self._bridge_gap_ns = int(round(t.bridge_gap_s * NS_PER_S))
        self._rate_ema_a = min(t.filter_period_s / BRIDGE_RATE_TAU_S, 1.0)
        self._history_ns = int(round(t.history_s * NS_PER_S))
        self._ab = tuple(float(v) for v in cfg.imu.accel_bias_m_s2) if any(cfg.imu.accel_bias_m_s2) else None
        self._g2max = cfg.imu.gyro_range_rad_s**2
        self._a2max = cfg.imu.accel_range_m_s2**2
        clip = cfg.imu.accel_clip_m_s2
        self._clip_on = clip != math.inf and self.use_accel
        self._clip_level = [clip] * 3  # per IMU axis, m/s^2 (0: not found yet)
        self._clip_max = [0.0] * 3  # while finding it: the largest magnitude so far ...
        self._clip_rep = [0] * 3  # ... in how many samples, and in how many just below it (CLIP_PLATEAU) since
        self._clip_near = [0] * 3
        # a sample is looked at (_clip_sample) when |a|^2 exceeds this: the slow path runs only near a clip level
        self._clip_a2 = min(CLIP_MIN_ACCEL_M_S2, 0.999 * clip if clip > 0 else math.inf) ** 2
        self._band = ekf.band_model(cfg.vibration, t.filter_period_s) if cfg.vibration.enabled else None
        self._band_var = self._band.vibration_var_rad2() if self._band is not None else 0.0
        # the kernel takes arrays either way: without the band model a zero state whose vibration stays 0
        self._band_on = self._band is not None
        self._band_M = self._band.M_step if self._band is not None else np.zeros((1, 1))
        self._band_M.setflags(write=False)  # (M_step is read-only: one compiled signature)
        vb = cfg.vibration
        if self._band is not None:
            self._band_HA = self._band.HA
            self._band_par = np.array([1.0 / self._band.S, t.filter_period_s / vb.validity_tau_s,
                                       vb.validity_off_nis, vb.validity_on_nis])
        else:
            self._band_HA = np.zeros(1)
            self._band_par = np.zeros(4)
        self._band_HA.setflags(write=False)
        self._band_par.setflags(write=False)
        self._yaw_q = cfg.imu.gyro_noise_rad_s_rthz**2
        self._acc_period_s = cfg.accel.period_s
        mode = cfg.accel.lowpass_mode
        self._nhc_on = self.use_accel and cfg.nhc.enabled
        self._odom_age_cfg_ns = self._odom_age_ns = int(round(cfg.accel.odom_max_age_s * NS_PER_S))
        self._odom_dts: deque[int] = deque(maxlen=ODOM_INTERVALS)  # the last odometry intervals, ns
        self._lp_on = cfg.accel.lowpass_tau_s > 0.0 and mode != "never"
        self._lp_always = mode == "always" and self._lp_on
        self._lp_fill = max(math.ceil(cfg.accel.lowpass_tau_s / max(cfg.accel.period_s, 1e-9)), 1)
        """Windows of data the low-pass needs after a (re)start before it is a measurement (one time constant)."""
        self._lp_hist_len = max(math.ceil(_LP_HISTORY_TAUS * self._lp_fill), 1)
        self._lp_mode_a = 1.0 - math.exp(-cfg.accel.period_s / max(cfg.accel.lowpass_mode_tau_s, 1e-9))
        tau = cfg.accel.lowpass_tau_s if self._lp_on else 1.0
        self._bw = _butterworth_coefficients(tau, cfg.accel.period_s)
        self._bw_fc_hz = math.sqrt(2.0) / (2.0 * math.pi * tau)
        self._count = dict.fromkeys(_COUNTER_NAMES, 0)
        self.nis: dict[str, list[float]] = {"vision": [], "vision_heading": []}
        """Normalised innovation squared of every vision measurement at its (final) fusion, for consistency
        checks (1 dof each); ``vision_heading``: of the heading-rate updates (:meth:`_heading_pair`)."""
        self._yaw_sigma2 = cfg.vision.yaw_sigma_rad**2
        self._heading_on = self.use_vision and cfg.vision.yaw_sigma_rad > 0.0
        self._lvl_on = self.use_vision and cfg.vision.levelling_bias
        self._pending_flags = 0
        self._hist_x: list[np.ndarray] = []
        self._hist_P: list[np.ndarray] = []
        self._hist_xp: list[np.ndarray] = []
        self._hist_Pp: list[np.ndarray] = []
        self._hist_F: list[np.ndarray] = []
        self._hist_t: list[int] = []
        self._hist_rates: list[tuple[float, float]] = []
        self._hist_yaw: list[tuple[float, float]] = []
        self._odom: tuple[int, float] | None = None
        self._odom_prev: tuple[int, float] | None = None
        self._last_state: EstimatorState | None = None
        self._raw_in: tuple[float, ...] = (0.0,) * 6  # the sample being fed, as given (see _raw_last; kept by _reset)
        self._reset()

    # ------------------------------------------------------------------------------------------------------
    def _reset(self) -> None:
        self._t_last_ns: int | None = None
        self._initialising = True
        self._init_sum = [0.0, 0.0, 0.0]  # plain sum of the levelling's specific force (the snapshot's attitude)
        self._init_n = 0
        self._init_wsum = [0.0, 0.0, 0.0, 0.0]  # weighted (timing.levelling_window) sum of the specific force, weights
        self._init_walpha = [0.0, 0.0, 0.0, 0.0]  # sum of w * rate change (3), of w * dt: the mean angular acceleration
        self._init_wom = [0.0, 0.0, 0.0]  # sum of w * rate * dt: the weighted mean rate (centripetal)
        self._init_thz = 0.0  # integral of the z rate over the levelling, rad
        self._init_g0 = (0.0, 0.0, 0.0)  # rate of the first levelling sample, rad/s (the plain mean's lever arm)
        self._init_t0: int | None = None
        self._init_u0: tuple[int, float] | None = None  # odometry (t_ns, speed) at the levelling's start, or its first
        self._init_tg: list[tuple[int, float, float, float, float]] = []  # with vision: levelling samples (t_ns, body
        # rates, weight)
        # levelling frames (t_ns, delta roll, delta pitch, delta yaw from their keyframe, variance, keyframe id)
        self._init_vis: list[tuple[int, float, float, float, float, int]] = []
        self._x: np.ndarray | None = None
        self._P: np.ndarray | None = None
        self._steps: deque[_Step] = deque()
        self._step_idx = len(self._hist_t)
        self._t_step_start_ns = 0
        self._t_step_end_ns = 0
        self._sgx = self._sgy = self._sgz = 0.0
        self._cgx = self._cgy = self._cgz = 0.0
        self._sax = self._say = self._saz = 0.0
        self._scx = self._scy = self._scz = 0.0
        self._sdt = 0.0
        self._acc_window = [0.0] * 25
        # f*dt (3), g*dt (3), dt, max|g|, |f_step|^2*dt, rotation while Q is None (3); for the low-pass path the
        # sums with the rotation within steps and within the small-rotation start (see _complete_step) (3 + 3),
        # the same weighted by each step's mid-time in the window (3 + 3) and the sum of those times dt (1)
        self._acc_Q: tuple[float, ...] | None = None  # window start <- current body rotation (row-major)
        self._bias = (0.0, 0.0, 0.0)  # gyro bias of the latest step, plain floats
        self._g_last = (0.0, 0.0, 0.0)
        self._raw_last: tuple[float, ...] | None = None  # the sample at _t_last_ns as given (gyro, accel)
        self._bridge_n = 0  # samples rejected since the last accepted one (see _bridge)
        self._standin = False  # a stand-in is being fed (_bridge, _bridge_gap): not a sample (clipping, counts)
        self._dtn_last = 0  # the last accepted sample interval, ns (a bridged gap's stand-in spacing)
        self._rate_ema = [0.0, 0.0, 0.0, 0.0]  # running means of the step rates p, q and of p^2, q^2 (_bridge_gap) ...
        self._rate_w = 0.0  # ... and the weight they have so far (1 - (1 - a)^steps)
        self._win_clip = [0, 0, 0]  # clipped samples per IMU axis in the accelerometer window (_clip_sample)
        self._bridge_var_left = 0.0  # a bridged gap's roll/pitch variance not yet added, rad^2 ...
        self._bridge_var_rate = 0.0  # ... and its rate over the gap, rad^2/s
        self._acc_g_start = (0.0, 0.0, 0.0)
        self._g_step_end = (0.0, 0.0, 0.0)  # mean gyro rate of the last step (the lateral velocity's lever arm)
        self._init_theta = [0.0] * 8  # integral of p, q; weighted sums of those integrals; their plain sums; the
        # weighted and plain sums of the r integral (_init_thz)
        self._acc_t_ns = 0
        # standstill test (_standstill_rate): windows (t_ns, unit mean force, mean rate or None), the last one tested
        self._hold: deque[tuple[int, float, float, float, tuple[float, float, float] | None, bool]] = deque()
        self._zupt_last_ns = -1
        self._lp_reset()
        self._lp_measuring = False  # the low-pass path measured the last window (flag accel_lowpass)
        # automatic low-pass mode (kept across IMU gaps, which only restart the low-pass itself)
        self._lp_rej_frac = 0.0  # low-passed fraction of windows the window path rejects
        self._lp_mode = False  # the low-pass is the measurement
        self._lp_warm = self._lp_always  # the low-pass runs (always; auto: once the window path rejects some)
        self._lp_seed_ok = False  # the low-pass may start from the state's gravity (auto warm-up, no gap since)
        self._backwards_run = 0
        self._accel_gated_run = 0
        self._nhc_gated_run = 0  # consecutive gated-out v_y = 0 updates ...
        self._nhc_restart = False  # ... and the lateral velocity restarts at the next step (Counters.nhc_restarts)
        self._next_extra_var = 0.0
        self._pending: list[_VisionPayload] = []
        self._last_vision_t_ns: int | None = None
        self._last_keyframe: int | None = None
        self._reanchor_pending = False  # a failed measurement said the tracker re-anchored its keyframe
        self._last_vision_var = 0.0
        self._vision_rejections = 0
        self._yaw = 0.0
        self._yaw_var = 0.0
        self._psi_raw = 0.0  # raw-gyro heading since the last (re)start, rad (only with the heading update)
        self._psi_epoch = 0  # incremented at IMU gaps: raw headings of different epochs are not comparable
        self._heading_ref: tuple[int, int, float, float, int] | None = None
        """(keyframe id, capture t_ns, raw-gyro heading, chain heading, epoch) of the last attached frame."""
        # band model state with the vibration angles in its last row (see _output_kernel)
        self._band_s = np.zeros((self._band.n + 1 if self._band is not None else 1, 2))
        self._band_chk = np.zeros(3)  # validity test: running means (roll, pitch), off (see _output_kernel)

    # -- inputs ----------------------------------------------------------------------------------------------
    def feed_imu(self, t_ns: int, gyro_rad_s: Sequence[float] | np.ndarray, accel_m_s2: Sequence[float] | np.ndarray,
                 ) -> EstimatorState | None:
        """One IMU sample in the IMU frame; returns the step output when a filter step completed."""
        gx, gy, gz = gyro_rad_s
        ax, ay, az = accel_m_s2
        g2 = gx * gx + gy * gy + gz * gz
        a2 = ax * ax + ay * ay + az * az
        if not (g2 <= self._g2max and a2 <= self._a2max):
            if math.isfinite(g2) and math.isfinite(a2):
                self._count["imu_out_of_range"] += 1
            else:
                self._count["imu_nonfinite"] += 1
            self._pending_flags |= FLAG_INPUT_REJECTED
            self._bridge_n += 1
            return None
        if self._bridge_n:
            out = self._bridge(t_ns, gyro_rad_s, accel_m_s2)
            if out is not None:  # a step completed at a stand-in: at most one output per call (the latest)
                st = self.feed_imu(t_ns, gyro_rad_s, accel_m_s2)
                return st if st is not None else out
        raw = (gx, gy, gz, ax, ay, az)
        ab = self._ab
        if ab is not None:
            ax, ay, az = ax - ab[0], ay - ab[1], az - ab[2]
        R = self._R
        if R is not None:
            gx, gy, gz = (R[0] * gx + R[1] * gy + R[2] * gz, R[3] * gx + R[4] * gy + R[5] * gz,
                          R[6] * gx + R[7] * gy + R[8] * gz)
            ax, ay, az = (R[0] * ax + R[1] * ay + R[2] * az, R[3] * ax + R[4] * ay + R[5] * az,
                          R[6] * ax + R[7] * ay + R[8] * az)
        last = self._t_last_ns
        if last is None or self._initialising:
            self._raw_in = raw  # (_raw_last only where a sample becomes _t_last_ns: not a dropped backwards one)
            if a2 > self._clip_a2 and self._clip_on and not self._standin:
                self._clip_sample(raw[3], raw[4], raw[5])
            return self._feed_init(int(t_ns), float(gx), float(gy), float(gz), float(ax), float(ay), float(az))
        dtn = t_ns - last
        if dtn <= 0 or dtn > self._gap_ns:
            # (not looked at for clipping: a backwards sample is dropped; the one that ends a gap is not summed, or,
            # bridged, is fed again after the stand-ins)
            self._raw_in = raw
            return self._feed_irregular(int(t_ns), dtn, float(gx), float(gy), float(gz), float(ax), float(ay),
                                        float(az))
        if a2 > self._clip_a2 and self._clip_on and not self._standin:  # (stand-ins are not samples)
            self._clip_sample(raw[3], raw[4], raw[5])
        self._backwards_run = 0
        self._t_last_ns = t_ns
        self._raw_last = raw
        self._g_last = (gx, gy, gz)
        self._dtn_last = dtn
        dt = dtn * 1e-9
        # rotation vector of the step to second order (Bortz: + 1/2 sum of (angle so far) x (this increment));
        # the non-commutativity of fast rotations about changing axes (coning) that a mean rate misses
        sx, sy, sz = self._sgx, self._sgy, self._sgz
        dx, dy, dz = gx * dt, gy * dt, gz * dt
        self._cgx += sy * dz - sz * dy
        self._cgy += sz * dx - sx * dz
        self._cgz += sx * dy - sy * dx
        self._sgx = sx + dx
        self._sgy = sy + dy
        self._sgz = sz + dz
        # specific force in the body frame of the step's start, to first order in the angle turned so far
        self._sax += ax * dt
        self._say += ay * dt
        self._saz += az * dt
        # (angle turned in the step before this sample's gyro increment) x f: the sample's specific force in the
        # step start's frame, to first order (for the low-pass path; the window path sums the samples as measured).
        # The sample is taken in the frame at the start of its gyro interval, a convention chosen on BROAD. With
        # the BROAD importer's gyro re-alignment (its gyro lags by 1.25 samples; the log pairs accel k with gyro
        # k + 1) it is about neutral on trials 07 / 16 (imu_inst 0.612 / 0.387 deg vs 0.612 / 0.382 at the
        # interval's end) and much better on 21 (1.29 vs 1.93). That is not a timing effect: the accelerometer
        # then lags the gyro by a fraction of a sample, which favours the end, and the accelerometer low-pass
        # alone on 21 keeps improving as the frame is taken earlier even beyond one sample (1.80 / 1.14 / 0.83 deg
        # at the end / start / one sample before the start; 07 and 16 prefer the end): taking the sample in a
        # frame rotated back by omega dt adds a term in omega x f, which on 21 partly cancels a systematic
        # correlation of rotation and linear acceleration (a hand-held IMU's lever arm, presumably). End and start:
        # `fieldroll bench anchors --diagnose-lp` (rows diag_lp_our_bias, diag_lp_our_bias_start); one sample
        # earlier: the same low-pass with the frame rotated back by one more gyro increment (an offline check).
        if self._lp_warm:
            self._scx += (sy * az - sz * ay) * dt
            self._scy += (sz * ax - sx * az) * dt
            self._scz += (sx * ay - sy * ax) * dt
        self._sdt += dt
        self._count["imu_accepted"] += 1
        if t_ns >= self._t_step_end_ns:
            return self._complete_step()
        return None

    @property
    def accel_clip_levels_m_s2(self) -> tuple[float, float, float]:
        """The accelerometer's clip level per IMU axis (``imu.accel_clip_m_s2``, or found in the data; 0: none found,
        ``inf``: no clipping)."""
        c = self._clip_level
        return (c[0], c[1], c[2])

    def _clip_sample(self, ax: float, ay: float, az: float) -> None:
        """A sample (IMU frame, as given) large enough to be at a clip level: count its clipped axes into the window
        (``_win_clip``), or, where the level is not known yet, look for it (see ``imu.accel_clip_m_s2``)."""
        for i, v in enumerate((ax, ay, az)):
            a = abs(v)
            c = self._clip_level[i]
            if c == 0.0 and a < CLIP_MIN_ACCEL_M_S2:
                continue
            if c == 0.0:
                mx = self._clip_max[i]
                if a == mx:
                    self._clip_rep[i] += 1
                    if self._clip_rep[i] >= CLIP_MIN_REPEATS and self._clip_rep[i] > self._clip_near[i]:
                        self._clip_level[i] = a
                        self._clip_a2 = min(self._clip_a2, (0.999 * a) ** 2)
                        self._win_clip[i] += 1
                        self._count["accel_clipped"] += 1
                elif a > mx:
                    self._clip_max[i] = a
                    self._clip_rep[i] = 1
                    self._clip_near[i] = 0
                elif a >= CLIP_PLATEAU * mx:
                    self._clip_near[i] += 1
            elif a >= 0.999 * c:
                self._win_clip[i] += 1
                self._count["accel_clipped"] += 1

    def _unclip(self, f_body: tuple[float, float, float]) -> tuple[float, float, float] | None:
        """The window mean ``f_body`` (compensated: gravity alone, body frame) with its one clipped IMU axis
        (``_win_clip``) replaced by the value that gives it gravity's norm, its sign kept: clipping cuts the
        vibration's peaks on that axis and biases its mean (a 2 g part under 15 m/s^2 of engine heave at 5 deg of
        roll: +0.5 deg of roll without odometry), while the other two axes are whole. None when more than one axis
        clipped, when the restored axis would carry less than half of gravity (the root is ill-conditioned there),
        or when the clipped mean is too close to 0 for its sign (5 % of g)."""
        wc = self._win_clip
        axes = [i for i in range(3) if wc[i]]
        if len(axes) != 1:
            return None
        k = axes[0]
        f = list(_to_imu(self._R, f_body))
        rest2 = sum(f[i] * f[i] for i in range(3) if i != k)
        if rest2 > 0.75 * GRAVITY_M_S2 * GRAVITY_M_S2 or abs(f[k]) < 0.05 * GRAVITY_M_S2:
            return None
        f[k] = math.copysign(math.sqrt(GRAVITY_M_S2 * GRAVITY_M_S2 - rest2), f[k])
        return _to_body(self._R, f)

    def _bridge(self, t_ns: int, gyro_rad_s: Sequence[float] | np.ndarray, accel_m_s2: Sequence[float] | np.ndarray,
                ) -> EstimatorState | None:
        """Stand-ins for the samples rejected since the last accepted one: on the line between the two accepted
        samples (as given, IMU frame) at equally spaced stamps, fed as samples. A rejected sample then neither
        moves a step's end nor hands its interval to the next sample (a zero-order hold weighs that sample twice:
        under vibration a measurable change of the window means). Not across a gap or a backwards stamp (those
        rules apply to the accepted sample). Returns the output of a step that completed at a stand-in."""
        n = self._bridge_n + 1
        self._bridge_n = 0
        last, raw = self._t_last_ns, self._raw_last
        if last is None or raw is None or not 0 < t_ns - last <= self._gap_ns:
            return None
        g0x, g0y, g0z, a0x, a0y, a0z = raw
        g1x, g1y, g1z = gyro_rad_s
        a1x, a1y, a1z = accel_m_s2
        out = None
        self._standin = True
        for j in range(1, n):
            k = j / n
            st = self.feed_imu(last + ((t_ns - last) * j) // n,
                               (g0x + k * (g1x - g0x), g0y + k * (g1y - g0y), g0z + k * (g1z - g0z)),
                               (a0x + k * (a1x - a0x), a0y + k * (a1y - a0y), a0z + k * (a1z - a0z)))
            if st is not None:
                out = st
        self._standin = False
        return out

    def feed_odom(self, t_ns: int, speed_m_s: float) -> None:
        """Forward speed of base_link (m/s) for centripetal/longitudinal compensation; a non-finite speed or one
        above :data:`MAX_SPEED_M_S` (no field machine; a corrupt value) is ignored."""
        if abs(speed_m_s) <= MAX_SPEED_M_S:  # (False for NaN)
            self._odom_prev = self._odom
            self._odom = (int(t_ns), float(speed_m_s))
            if self._odom_prev is not None and self._odom[0] > self._odom_prev[0]:
                # a speed stays fresh for accel.odom_max_age_s, or 1.5 of the odometry's own (median) interval when
                # it is slower (1 Hz odometry was stale half the time: the centripetal compensation and the lateral
                # constraint switched off in every turn), up to ODOM_MAX_AGE_NS
                self._odom_dts.append(self._odom[0] - self._odom_prev[0])
                med = sorted(self._odom_dts)[len(self._odom_dts) // 2]
                self._odom_age_ns = max(self._odom_age_cfg_ns, min(int(1.5 * med), ODOM_MAX_AGE_NS))
            if self._initialising and self._init_t0 is not None and self._init_u0 is None:
                self._init_u0 = self._odom  # the levelling's first speed (its mean longitudinal acceleration)

    def _fresh_odom(self, t_ns: int) -> tuple[int, float] | None:
        """The last odometry (t_ns, speed) when it is fresh at ``t_ns`` (``_odom_age_ns``, see :meth:`feed_odom`)."""
        od = self._odom
        return od if od is not None and abs(t_ns - od[0]) <= self._odom_age_ns else None

    def feed_roll(self, m: RollMeasurement) -> bool:
        """A vision measurement (any time after its capture). True when it was queued for fusion, or kept for the
        start-up levelling's gyro-bias fit (``vision_levelling``); False when rejected before fusion (failed,
        invalid, stale, out of order; counted). Gating happens in the step."""
        cnt = self._count
        if not self.use_vision:
            return False
        reanchored = bool(m.extra.get("reanchored", 0.0)) if m.extra else False
        if not m.ok:
            # the tracker lost its chain and re-anchored a new keyframe at a guessed attitude: the offset of
            # the next keyframe's chain is unknown (see the jump below)
            self._reanchor_pending = self._reanchor_pending or reanchored
            cnt["vision_failed"] += 1
            return False
        var = float(m.var_rad2)
        smin, smax = self.cfg.vision.sigma_min_rad, self.cfg.vision.sigma_max_rad
        if not (math.isfinite(m.roll_rad) and math.isfinite(var) and var >= 0.0) or var > smax * smax:
            cnt["vision_rejected_invalid"] += 1
            self._pending_flags |= FLAG_VISION_REJECTED
            return False
        if self._initialising or self._x is None:
            d = (float(m.delta_roll_rad), float(m.delta_pitch_rad), float(m.delta_yaw_rad))
            if (self._lvl_on and self._initialising and self._init_t0 is not None and m.t_ns >= self._init_t0
                    and math.isfinite(d[0] + d[1] + d[2])):
                if self._init_vis and m.t_ns <= self._init_vis[-1][0]:
                    cnt["vision_rejected_invalid"] += 1  # out of order, as after the levelling
                    self._pending_flags |= FLAG_VISION_REJECTED
                    return False
                # kept for the levelling's gyro-bias fit (see _levelling_bias): the rotation from its keyframe, which
                # does not depend on the attitude the chain was anchored at
                self._init_vis.append((int(m.t_ns), *d, max(var, smin * smin), int(m.keyframe_id)))
                cnt["vision_levelling"] += 1
                return True
            cnt["vision_rejected_stale"] += 1
            return False
        if self._last_vision_t_ns is not None and m.t_ns <= self._last_vision_t_ns:
            cnt["vision_rejected_invalid"] += 1
            self._pending_flags |= FLAG_VISION_REJECTED
            return False
        var = max(var, smin * smin)
        first = self._last_keyframe is None
        jump = 0.0
        if not first and m.keyframe_id != self._last_keyframe:
            jump = self._last_vision_var + self.cfg.vision.keyframe_jump_sigma_rad**2
            if reanchored or self._reanchor_pending:
                # re-anchored keyframe: its attitude was a guess, so the chain offset is unknown again
                jump = max(jump, self.cfg.vision.offset_sigma0_rad**2)
            self._reanchor_pending = False
            cnt["keyframe_changes"] += 1
        elif first:
            self._reanchor_pending = False  # a re-anchor before the offset is first acquired changes nothing
        payload = _VisionPayload(int(m.t_ns), float(m.roll_rad), var, jump, first, float(m.pitch_rad),
                                 int(m.keyframe_id), float(m.yaw_rad))
        t_done = self._steps[-1].t_ns if self._steps else self._t_step_start_ns
        if m.t_ns > t_done:
            self._pending.append(payload)
        else:
            # delayed: find the step whose interval (t_prev, t] holds the capture time
            steps = self._steps
            if len(steps) < 2 or m.t_ns <= steps[0].t_ns:
                cnt["vision_rejected_stale"] += 1
                self._pending_flags |= FLAG_VISION_REJECTED
                return False
            k = len(steps) - 1
            while k > 0 and steps[k - 1].t_ns >= m.t_ns:
                k -= 1
            if steps[k].flags & FLAG_GAP and m.t_ns < steps[k].t_ns - self._gap_ns:
                cnt["vision_rejected_stale"] += 1  # captured inside an IMU gap (see _finish_step)
                self._pending_flags |= FLAG_VISION_REJECTED
                return False
            if self._heading_on:
                self._heading_pair(payload, steps[k])
            steps[k].visions.append(payload)
            cnt["vision_delayed"] += 1
            self._rerun_from(k, payload)
        self._last_vision_t_ns = int(m.t_ns)
        self._last_keyframe = int(m.keyframe_id)
        self._last_vision_var = var
        return True

    # -- internals ---------------------------------------------------------------------------------------
    def _feed_init(self, t_ns: int, gx: float, gy: float, gz: float, ax: float, ay: float, az: float,
                   ) -> EstimatorState | None:
        last = self._t_last_ns
        if last is not None and t_ns <= last:
            # as after the levelling: dropped and flagged; a run of them is a clock reset: level again
            self._count["imu_backwards"] += 1
            self._pending_flags |= FLAG_INPUT_REJECTED
            self._backwards_run += 1
            if self._backwards_run >= self.cfg.timing.backwards_reset_count:
                self._count["resets"] += 1
                self._reset()
            return None
        self._backwards_run = 0
        if last is not None and t_ns - last > self._gap_ns:
            # a gap inside the levelling: the rotation across it is unknown, so the samples before it cannot be moved
            # to the end; level again from this sample (flagged on the first output)
            self._count["gaps"] += 1
            self._pending_flags |= FLAG_GAP
            self._reset()
        self._count["imu_accepted"] += 1
        th = self._init_theta
        tcfg = self.cfg.timing
        if self._init_t0 is None:
            self._init_t0 = t_ns
            self._init_g0 = (gx, gy, gz)
            self._init_u0 = self._fresh_odom(t_ns)  # the speed at the start (1 Hz odometry may have none inside)
            wt = levelling_weight(tcfg.levelling_window, 0.0, tcfg.init_s)
        else:
            dt = (t_ns - self._t_last_ns) * 1e-9  # type: ignore[operator]
            th[0] += gx * dt
            th[1] += gy * dt
            self._init_thz += gz * dt
            t_rel_s = (t_ns - self._init_t0) * 1e-9
            wt = levelling_weight(tcfg.levelling_window, t_rel_s, tcfg.init_s)
            # the rate change over this sample interval and the rate held over it, weighted at the interval's middle
            wm = levelling_weight(tcfg.levelling_window, t_rel_s - 0.5 * dt, tcfg.init_s)
            g0, wa, wo = self._g_last, self._init_walpha, self._init_wom
            wa[0] += wm * (gx - g0[0])
            wa[1] += wm * (gy - g0[1])
            wa[2] += wm * (gz - g0[2])
            wa[3] += wm * dt
            wo[0] += wm * gx * dt
            wo[1] += wm * gy * dt
            wo[2] += wm * gz * dt
        # weighted and plain sums of the rate integrals (the mean attitude's move to the end)
        th[2] += wt * th[0]
        th[3] += wt * th[1]
        th[4] += th[0]
        th[5] += th[1]
        th[6] += wt * self._init_thz
        th[7] += self._init_thz
        self._t_last_ns = t_ns
        self._raw_last = self._raw_in
        self._g_last = (gx, gy, gz)
        if self._lvl_on:
            self._init_tg.append((t_ns, gx, gy, gz, wt))
        s = self._init_sum
        s[0] += ax
        s[1] += ay
        s[2] += az
        ws = self._init_wsum
        ws[0] += wt * ax
        ws[1] += wt * ay
        ws[2] += wt * az
        ws[3] += wt
        self._init_n += 1
        if t_ns - self._init_t0 < int(tcfg.init_s * NS_PER_S):
            return None
        T_s = (t_ns - self._init_t0) * 1e-9
        wa, wo = self._init_walpha, self._init_wom
        W = ws[3]
        # no sample inside the window (a levelling shorter than a sample interval: its first sample and the one that
        # ends it both have weight 0; a gap restarts the levelling above): the plain mean
        weighted = W > 0.0 and wa[3] > 0.0
        if weighted:
            f_mean = np.array(ws[:3]) / W
            alpha = (wa[0] / wa[3], wa[1] / wa[3], wa[2] / wa[3])
            omega = (wo[0] / wa[3], wo[1] / wa[3], wo[2] / wa[3])
            move_r, move_p, move_y = th[0] - th[2] / W, th[1] - th[3] / W, self._init_thz - th[6] / W
        else:
            n = self._init_n
            f_mean = np.array(s) / n
            g1, g0 = self._g_last, self._init_g0
            Ti = 1.0 / T_s if T_s > 0.0 else 0.0
            alpha = ((g1[0] - g0[0]) * Ti, (g1[1] - g0[1]) * Ti, (g1[2] - g0[2]) * Ti)
            omega = (th[0] * Ti, th[1] * Ti, self._init_thz * Ti)
            move_r, move_p, move_y = th[0] - th[4] / n, th[1] - th[5] / n, self._init_thz - th[7] / n
        if self._has_lever:
            # lever arm, as in the accelerometer windows: the weighted mean angular acceleration over the window is
            # the weighted sum of the rate changes over the weighted time (plain mean: the rate difference of its
            # ends over its length; the bias cancels either way); centripetal from the weighted mean rate (its bias
            # enters only times the rate: small on a vehicle)
            f_mean = f_mean - np.array(lever_arm_accel_m_s2(alpha, omega, self._lever))
        od = self._fresh_odom(t_ns)
        turn_var = 0.0
        if od is None:
            # no speed: a turn's centripetal acceleration stays in the mean; its roll variance, at a bounded speed
            turn_var = (omega[2] * tcfg.levelling_speed_bound_m_s / GRAVITY_M_S2) ** 2
        else:
            # a start while moving, as in the accelerometer windows: a_body = (du/dt, r u, -q u) with the window's mean
            # rates and the speed change over the levelling (a start in a 25 deg/s headland turn at 2 m/s levelled
            # 5.1 deg off without it, at a sigma of 0.58 deg)
            u, u0 = od[1], self._init_u0
            du = (u - u0[1]) / ((od[0] - u0[0]) * 1e-9) if u0 is not None and od[0] > u0[0] else 0.0
            f_mean = f_mean - np.array((du, omega[2] * u, -omega[1] * u))
        wc = self._win_clip
        clip_var = 0.0
        if wc[0] or wc[1] or wc[2]:  # clipped samples in the levelling: its clipped axis as in the windows
            self._count["accel_clipped_windows"] += 1
            fixed = self._unclip((float(f_mean[0]), float(f_mean[1]), float(f_mean[2])))
            if fixed is not None:
                f_mean = np.array(fixed)
            else:  # not restorable: the levelled tilt is off by what the clipping hid, unknown
                self._count["accel_rejected_clipped"] += 1
                clip_var = CLIP_LEVELLING_SIGMA_RAD ** 2
            self._win_clip = [0, 0, 0]
        roll0, pitch0 = roll_pitch_from_accel(f_mean)
        # the (weighted) mean specific force gives the mean attitude over the window; move it to the window's end
        # with the gyro (small-angle: the weighted mean over samples of the rate integral from each sample to the end),
        # body rates as Euler rates at the mean attitude: a turn while rolled puts r sin(roll) on the body y axis,
        # which is no pitch change (a start in a 25 deg/s turn on a 2 deg slope levelled pitch 0.44 deg off)
        sr, cr = math.sin(roll0), math.cos(roll0)
        move_r, move_p = move_r + math.tan(pitch0) * (sr * move_p + cr * move_y), cr * move_p - sr * move_y
        lev = self._levelling_bias(roll0, pitch0, weighted) if self._init_vis else None
        if lev is None:
            roll0 += move_r
        pitch0 += move_p
        self._x, self._P = initial_state(roll0, pitch0, self.cfg)
        if turn_var > 0.0:
            self._P[ROLL, ROLL] += turn_var
        if clip_var > 0.0:
            self._P[ROLL, ROLL] += clip_var
            self._P[PITCH, PITCH] += clip_var
        if lev is not None:
            # the move to the end with the Euler roll rate the fit used, minus its bias (h . b over the fitted biases)
            move_rad, b, Pb = lev
            self._x[ROLL] += move_rad
            self._x[BX:BZ + 1] = b
            self._P[BX:BZ + 1, BX:BZ + 1] = Pb
        self._init_tg = []
        self._init_vis = []
        if self._nhc_on and not self._lp_always and od is not None:
            self._P = levelled_covariance(self._P, T_s, self.cfg, weighted=weighted)
        self._initialising = False
        self._t_step_start_ns = t_ns
        self._t_step_end_ns = t_ns + self._period_ns
        self._acc_t_ns = t_ns
        self._acc_g_start = self._g_step_end = self._g_last
        return self._emit_initial(t_ns)

    def _levelling_bias(self, roll_rad: float, pitch_rad: float, weighted: bool = True,
                        ) -> tuple[float, np.ndarray, np.ndarray] | None:
        """The levelling frames' gyro-bias fit at the levelling's mean attitude ``(roll_rad, pitch_rad)``, when there
        is one and it passes its gate (counted): (the roll's move from the mean attitude to the end, rad; the body
        biases and their 3x3 covariance after the fit as a measurement of the Euler roll rate's bias ``h . b`` over
        the prior). The frames' rolls are their rotations from their keyframes composed
        onto the mean attitude (a chain anchored a few degrees off would mix its heading change into the roll)."""
        tg = self._init_tg
        t_ns0 = tg[0][0]
        t_s = np.array([r[0] - t_ns0 for r in tg], float) * 1e-9  # integer differences: ns exact
        rates = np.array([r[1:4] for r in tg], float)
        weights = np.array([r[4] for r in tg], float) if weighted else None
        w = euler_roll_rate(rates, roll_rad, pitch_rad)
        R0 = R_world_from_body(roll_rad, pitch_rad, 0.0)
        vis = self._init_vis
        vt = np.array([v[0] - t_ns0 for v in vis], float) * 1e-9
        vroll = np.array([euler_from_R(R0 @ R_world_from_body(v[1], v[2], v[3]))[0] for v in vis])
        s0 = self.cfg.imu.gyro_bias_sigma0_rad_s
        fit = chain_gyro_bias(t_s, w, vt, vroll, np.array([v[4] for v in vis]), np.array([v[5] for v in vis]),
                              prior_sigma_rad_s=s0, gyro_noise_rad_s_rthz=self.cfg.imu.gyro_noise_rad_s_rthz)
        if fit is None:
            return None
        if not fit.chi2 <= chi2_quantile(fit.dof):
            self._count["levelling_bias_rejected"] += 1
            return None
        # the fit measures h . b (the Euler roll rate's bias): an update of the three body biases' prior
        tp = math.tan(pitch_rad)
        h = np.array([1.0, tp * math.sin(roll_rad), tp * math.cos(roll_rad)])
        b, Pb, nis = ekf.update(np.zeros(3), np.eye(3) * s0 * s0, np.array([fit.bias_frames_rad_s]), h[None, :],
                                np.array([[fit.var_frames_rad2_s2]]))
        move = move_to_end_rad(t_s, w, float(h @ b), weights)
        if not (math.isfinite(nis) and math.isfinite(move)):
            return None
        self._count["levelling_bias_fits"] += 1
        return move, b, Pb

    def _emit_initial(self, t_ns: int) -> EstimatorState:
        assert self._x is not None and self._P is not None
        st = self._make_state(t_ns, FLAG_INITIALISING | self._pending_flags, (0.0, 0.0, 0.0))
        self._pending_flags = 0
        return st

    def _feed_irregular(self, t_ns: int, dtn: int, gx: float, gy: float, gz: float, ax: float, ay: float,
                        az: float) -> EstimatorState | None:
        cnt = self._count
        if dtn <= 0:
            cnt["imu_backwards"] += 1
            self._pending_flags |= FLAG_INPUT_REJECTED
            self._backwards_run += 1
            if self._backwards_run >= self.cfg.timing.backwards_reset_count:
                cnt["resets"] += 1
                self._reset()
            return None
        cnt["gaps"] += 1
        if dtn > self._reset_gap_ns:
            cnt["resets"] += 1
            self._reset()
            return self._feed_init(t_ns, gx, gy, gz, ax, ay, az)
        if dtn <= self._bridge_gap_ns and self._dtn_last > 0 and self._raw_last is not None:
            return self._bridge_gap(t_ns, dtn)
        # close the step in progress at the last good sample, then a gap step without integration
        out = self._complete_step() if self._sdt > 0.0 else None
        cnt["imu_accepted"] += 1  # (as a bridged gap's: its stamp and rates start what follows)
        assert self._x is not None
        gap_s = dtn * 1e-9
        step = self._new_step(t_ns, gap_s, (float(self._x[BX]), float(self._x[BY]), float(self._x[BZ])))
        step.extra_var = (self.cfg.timing.gap_rate_sigma_rad_s * gap_s) ** 2
        step.flags |= FLAG_GAP
        self._t_last_ns = t_ns
        self._raw_last = self._raw_in
        self._g_last = (gx, gy, gz)
        self._restart_after_gap(t_ns)
        out2 = self._finish_step(step, band=False)
        self._t_step_start_ns = t_ns
        self._t_step_end_ns = t_ns + self._period_ns
        return out2 if out2 is not None else out

    def _restart_after_gap(self, t_ns: int) -> None:
        """What an IMU gap leaves unknown starts again at ``t_ns``: the accelerometer window (its angular acceleration
        from the rate ``_g_last`` on: the one before the gap had put 3 deg into the first window), the standstill test,
        the low-passed gravity and the vibration model's state."""
        self._acc_g_start = self._g_step_end = self._g_last
        self._acc_window = [0.0] * 25
        self._acc_Q = None
        self._acc_t_ns = t_ns
        self._win_clip = [0, 0, 0]
        self._hold.clear()  # the attitude across the gap is unknown: the standstill test starts again
        self._lp_reset()  # the rotation across the gap is unknown: the low-passed gravity is lost
        self._lp_seed_ok = False
        if self._band_s is not None:
            self._band_s[:] = 0.0
            self._band_chk[:] = 0.0

    def _bridge_gap(self, t_ns: int, dtn: int) -> EstimatorState | None:
        """A gap of ``dtn`` ns up to ``timing.bridge_gap_s`` ending at the sample being fed (``_raw_in``, as given):
        stand-in samples at the last sample interval, then the sample. Their roll- and pitch-axis rates are the running
        means of the step rates (``BRIDGE_RATE_TAU_S``), their yaw-axis rate and their specific force on the line
        between the two samples. The variance added to roll and pitch covers a rate change of the size the rates
        have just shown; the models that the stand-ins' missing vibration would mislead restart after them
        (:meth:`_restart_after_gap`, and the lateral velocity)."""
        self._count["gaps_bridged"] += 1
        m = self._rate_ema
        w = self._rate_w  # the running means' weight so far (they start at 0 at every (re)start): their bias corrected
        if w > 0.0:
            p, q = m[0] / w, m[1] / w
            s2 = max(m[2] / w - p * p, m[3] / w - q * q, self.cfg.timing.bridge_rate_floor_rad_s ** 2)
        else:
            s2 = self.cfg.timing.bridge_rate_floor_rad_s ** 2
        gap_s = dtn * 1e-9
        # spread over the stand-in steps in proportion to their length (the stand-ins' error grows along the gap, and
        # a vision frame captured in it is fused against what has grown by then); what is left at the end (the step
        # in progress) goes to the next step
        self._bridge_var_left = s2 * gap_s * gap_s
        self._bridge_var_rate = s2 * gap_s
        raw = self._raw_in
        n_in = self._count["imu_accepted"]
        self._acc_t_ns = t_ns  # no accelerometer window ends on the line (its sums are dropped below)
        # spaced at the last sample interval, but not closer than a tenth of a filter step (a near-duplicate stamp
        # before the gap had asked for 5e8 stand-ins), nor further apart than max_gap_s
        spacing = min(max(self._dtn_last, self._period_ns // 10, 1), self._gap_ns)
        n = -(-dtn // spacing)
        last, r0 = self._t_last_ns, self._raw_last
        assert last is not None and r0 is not None
        R = self._R
        # body-frame stand-in rates: about the roll and pitch axes their running means (the line between the two
        # samples would carry their vibration through the gap: on the simulated tractor logs 0.3 s gaps came out
        # 0.1-0.5 deg further off than with the means), about the yaw axis the line (a turn's rate); to the IMU
        # frame with R^T
        z0, z1 = _to_body(R, r0[:3])[2], _to_body(R, raw[:3])[2]
        bx, by = (m[0] / w, m[1] / w) if w > 0.0 else (0.0, 0.0)
        out = None
        self._standin = True
        for j in range(1, n):
            k = j / n
            g = _to_imu(R, (bx, by, z0 + k * (z1 - z0)))
            st = self.feed_imu(last + (dtn * j) // n, g, (r0[3] + k * (raw[3] - r0[3]), r0[4] + k * (raw[4] - r0[4]),
                                                         r0[5] + k * (raw[5] - r0[5])))
            if st is not None:
                out = st
        self._standin = False
        self._count["imu_accepted"] = n_in  # stand-ins are not samples
        self._next_extra_var += self._bridge_var_left
        self._bridge_var_left = 0.0
        last = self._t_last_ns
        assert last is not None
        self._restart_after_gap(last)
        if self._nhc_on:
            self._nhc_restart = True
        self._pending_flags |= FLAG_GAP  # on the next output (a stand-in step's is not returned when a later one is)
        st = self.feed_imu(t_ns, raw[:3], raw[3:])
        return st if st is not None else out

    def _new_step(self, t_ns: int, dt_s: float, gyro: tuple[float, float, float]) -> _Step:
        step = _Step(self._step_idx, t_ns, dt_s, gyro)
        self._step_idx += 1
        return step

    def _complete_step(self) -> EstimatorState:
        dt = self._sdt
        inv = 1.0 / dt
        gyro = ((self._sgx + 0.5 * self._cgx) * inv, (self._sgy + 0.5 * self._cgy) * inv,
                (self._sgz + 0.5 * self._cgz) * inv)
        t_ns = self._t_last_ns
        assert t_ns is not None
        step = _Step(self._step_idx, t_ns, dt, gyro)  # = self._new_step, inlined (every filter step)
        self._step_idx += 1
        m, a = self._rate_ema, self._rate_ema_a
        self._rate_w += a * (1.0 - self._rate_w)
        m[0] += a * (gyro[0] - m[0])
        m[1] += a * (gyro[1] - m[1])
        m[2] += a * (gyro[0] * gyro[0] - m[2])
        m[3] += a * (gyro[1] * gyro[1] - m[3])
        if self._next_extra_var > 0.0:
            step.extra_var = self._next_extra_var
            self._next_extra_var = 0.0
        if self._bridge_var_left > 0.0:  # a stand-in step of a bridged gap (_bridge_gap)
            v = min(self._bridge_var_rate * dt, self._bridge_var_left)
            step.extra_var += v
            self._bridge_var_left -= v
        if self._nhc_on:
            od = self._fresh_odom(t_ns)
            if self._nhc_restart:  # (step.vel None: v_y restarts at 0, uncorrelated)
                self._nhc_restart = False
            elif od is not None and not self._lp_mode and not self._lp_always:
                step.vel = self._lateral_force(gyro, inv, od[1])
            self._g_step_end = gyro
        if self.use_accel:
            w = self._acc_window
            # the window mean of the specific force is taken in the body frame of the window's end: each
            # step's sum is rotated by the gyro-integrated rotation since the window start (Q, start <- current)
            # and the total back at the end (see _make_accel_payload). Otherwise a body turning through the
            # window blurs gravity (tens of degrees within 0.2 s on a handheld IMU) and the mean describes the
            # attitude at mid-window, not at its end. Skipped while the window has barely rotated (tractors).
            b = self._bias
            tx = (gyro[0] - b[0]) * dt
            ty = (gyro[1] - b[1]) * dt
            tz = (gyro[2] - b[2]) * dt
            Q = self._acc_Q
            lp = self._lp_warm
            if Q is None and tx * tx + ty * ty + tz * tz < _ACC_ROT_MIN2:
                # in the window start's frame to first order: the step's samples, taken on average at mid-step,
                # rotated by the angle turned since the window start (v + theta x v); moved to the window's end
                # in _make_accel_payload. Without it the mean describes the mid-window attitude
                px, py, pz = w[9], w[10], w[11]
                fx, fy, fz = self._sax, self._say, self._saz
                mx, my, mz = px + 0.5 * tx, py + 0.5 * ty, pz + 0.5 * tz
                w[0] += fx + my * fz - mz * fy
                w[1] += fy + mz * fx - mx * fz
                w[2] += fz + mx * fy - my * fx
                if lp:  # exact to first order: within the step (cross sums), then the window's angle so far
                    fx, fy, fz = self._sax + self._scx, self._say + self._scy, self._saz + self._scz
                    vx, vy, vz = fx + py * fz - pz * fy, fy + pz * fx - px * fz, fz + px * fy - py * fx
                    w[12] += vx
                    w[13] += vy
                    w[14] += vz
                    u = w[6] + 0.5 * dt  # the step's mid-time in the window (Bartlett weights, see _lp_bartlett)
                    w[18] += u * vx
                    w[19] += u * vy
                    w[20] += u * vz
                    w[24] += u * dt
                w[9] = px + tx
                w[10] = py + ty
                w[11] = pz + tz
            else:
                if Q is None:
                    Q = _EYE9
                    # the small-rotation start's sum into this step's start frame (v - theta0 x v)
                    px, py, pz = w[9], w[10], w[11]
                    vx, vy, vz = w[0], w[1], w[2]
                    w[0] = vx - py * vz + pz * vy
                    w[1] = vy - pz * vx + px * vz
                    w[2] = vz - px * vy + py * vx
                fx, fy, fz = self._sax, self._say, self._saz
                w[0] += Q[0] * fx + Q[1] * fy + Q[2] * fz
                w[1] += Q[3] * fx + Q[4] * fy + Q[5] * fz
                w[2] += Q[6] * fx + Q[7] * fy + Q[8] * fz
                if lp:  # in the frame of the first rotating step's start (the small rotations before: w[9:12])
                    fx, fy, fz = fx + self._scx, fy + self._scy, fz + self._scz
                    vx = Q[0] * fx + Q[1] * fy + Q[2] * fz
                    vy = Q[3] * fx + Q[4] * fy + Q[5] * fz
                    vz = Q[6] * fx + Q[7] * fy + Q[8] * fz
                    w[15] += vx
                    w[16] += vy
                    w[17] += vz
                    u = w[6] + 0.5 * dt
                    w[21] += u * vx
                    w[22] += u * vy
                    w[23] += u * vz
                    w[24] += u * dt
                self._acc_Q = _compose_exp(Q, tx, ty, tz)
            w[3] += self._sgx
            w[4] += self._sgy
            w[5] += self._sgz
            w[6] += dt
            gmax = math.sqrt(gyro[0] ** 2 + gyro[1] ** 2 + gyro[2] ** 2)
            if gmax > w[7]:
                w[7] = gmax
            w[8] += (self._sax * self._sax + self._say * self._say + self._saz * self._saz) * inv
            if (t_ns - self._acc_t_ns) * 1e-9 >= self._acc_period_s - 0.5 * dt:
                self._make_accel_payload(step, t_ns)
        if self._lp_measuring:
            step.flags |= FLAG_ACCEL_LOWPASS  # (a state: on every step since the low-pass path measured a window)
        self._sgx = self._sgy = self._sgz = 0.0
        self._cgx = self._cgy = self._cgz = 0.0
        self._sax = self._say = self._saz = 0.0
        self._scx = self._scy = self._scz = 0.0
        self._sdt = 0.0
        self._t_step_start_ns = t_ns
        self._t_step_end_ns += self._period_ns
        if self._t_step_end_ns <= t_ns:
            self._t_step_end_ns = t_ns + self._period_ns
        out = self._finish_step(step, band=True)
        assert out is not None
        return out

    def _lateral_force(self, gyro: tuple[float, float, float], inv: float, u: float) -> tuple[float, float]:
        """``(f_y, u)`` of the step ending now for the lateral velocity (:func:`fusion.ekf.transition`): the mean
        lateral specific force, compensated to base_link (``alpha x r`` with the angular acceleration from the mean
        rates of this step and the last, in which the bias cancels and whose sum over steps telescopes: the state is
        then base_link's velocity plus ``(omega - mean omega) x r`` at the step's end, the vibration's lever velocity:
        0.02 m/s rms at r = 1.2 m up on ``synthetic_scenario``'s vibration, 0.05 at 2.5 m, inside the constraint's
        sigma; the rates at the step's ends instead would remove it but carry a single sample's white noise, or a
        bridged stand-in, times r: worse with the simulated gyro noise; ``omega x (omega x r)`` with the step's
        bias-corrected mean rate), and the speed ``u``."""
        fy = self._say * inv
        if self._has_lever:
            g0, g1 = self._g_step_end, gyro
            b = self._bias
            fy -= lever_arm_accel_m_s2(((g1[0] - g0[0]) * inv, (g1[1] - g0[1]) * inv, (g1[2] - g0[2]) * inv),
                                       (gyro[0] - b[0], gyro[1] - b[1], gyro[2] - b[2]), self._lever)[1]
        return fy, u

    def _lp_start(self, f: tuple[float, float, float]) -> list[tuple[tuple[float, float, float], tuple[float, ...]]]:
        """Both low-passes in the steady state of a constant input ``f`` (zero bias sensitivity):
        [first-order output, Butterworth s1, s2, Butterworth output], each (vector, D)."""
        b0, _, b2, _, a2 = self._bw
        fx, fy, fz = f
        return [(f, _ZERO9), ((fx * (1.0 - b0), fy * (1.0 - b0), fz * (1.0 - b0)), _ZERO9),
                ((fx * (b2 - a2), fy * (b2 - a2), fz * (b2 - a2)), _ZERO9), (f, _ZERO9)]

    def _lp_reset(self) -> None:
        """Forget the low-passed specific force (start, reset, gap)."""
        # low-pass stages: (low-passed specific force in the current body frame, its bias sensitivity D =
        # d vector / d gyro bias that propagated it, row-major 3x3, s m/s^2); the last one is the measurement
        self._lp: list[tuple[tuple[float, float, float], tuple[float, ...]]] | None = None
        self._lp_n = 0  # windows of measured specific force in the low-pass since it (re)started (running
        # mean until 1 / n < its weight; a measurement from lowpass_tau_s worth of windows on)
        self._lp_var = 0.0  # low-passed |window mean - low-passed vector|^2, m^2/s^4
        self._lp_rate_up = 0.0  # low-passed body rate about the up direction, rad/s
        self._lp_rate_h2 = 0.0  # low-passed squared body rate about horizontal axes, rad^2/s^2
        self._lp_use2 = False  # the second-order output is the measurement (large linear accelerations)
        self._lp_a = 1.0  # the first-order low-pass weight of the last window
        self._lp_b = (0.0, 0.0, 0.0)  # the gyro bias estimate when the low-passed vector was last formed
        self._lp_tri: tuple[tuple[float, float, float], float] | None = None  # see _lp_bartlett
        self._lp_seed: tuple[tuple[float, float, float], bool] | None = None
        """Start from this gravity (in this window's end frame: True) (see _make_accel_payload)."""
        self._lp_replay: list[tuple[tuple[float, float, float], tuple[float, ...]]] = []  # windows fed after it
        self._lp_hist: deque[tuple] = deque(maxlen=self._lp_hist_len)  # type: ignore[type-arg]
        """While the low-pass is not running (auto): per window since the last still one, its mean specific force
        (end frame), its rotation's parts (``w[9:12]``, ``Q``: :func:`_window_rotation`), the state's roll and
        pitch one step before its end and that step's rotation (:func:`_gravity_rotated`)."""

    def _standstill_rate(self, t_ns: int, f: tuple[float, float, float], rate: tuple[float, float, float] | None,
                         speed_known: bool = False) -> tuple[tuple[float, float, float],
                                                             tuple[float, float, float] | None] | None:
        """The standstill test over time: this window (ending at ``t_ns``, mean specific force ``f``, mean rate
        ``rate`` when it passed the instantaneous tests, else None) joins the history, and the window of
        ``zero_rate.hold_s`` ago is standstill when it passed those tests and the mean direction of the specific
        force over the ``hold_s`` before it is within ``zero_rate.hold_tilt_max_rad`` of the mean over the ``hold_s``
        after it. Returns that
        window's mean rate (a bias measurement, fused ``hold_s`` late: the bias does not change meanwhile), or None.
        A window within a roll faster than ``hold_tilt_max_rad / hold_s`` is never standstill (the two means are
        ``rate * hold_s`` apart), nor one where a roll of twice that starts. After a gap the history starts again.
        Returned with it: None when the window's stillness included a zero speed (``speed_known``), else the
        window's gravity direction (unit, body frame). A rotation about that direction keeps it (a slow curve on a
        constant grade passes the test while driving): without odometry only the rate across it is known to be 0."""
        zr = self.cfg.zero_rate
        hold = self._hold
        n = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2])
        if not n > 0.0:
            hold.clear()
            return None
        hold.append((t_ns, f[0] / n, f[1] / n, f[2] / n, rate, speed_known))
        half_ns = int(0.5 * self._acc_period_s * 1e9)
        span_ns = int(zr.hold_s * 1e9)
        while hold[0][0] < t_ns - 2 * span_ns - half_ns:
            hold.popleft()
        if hold[0][0] > t_ns - 2 * span_ns + half_ns:  # not yet hold_s of history before the candidate
            return None
        cand = None
        for e in hold:  # the window of hold_s ago (the one in that period-wide slot)
            if t_ns - span_ns - half_ns <= e[0] < t_ns - span_ns + half_ns:
                cand = e
                break
        if cand is None or cand[4] is None or cand[0] <= self._zupt_last_ns:
            return None
        self._zupt_last_ns = cand[0]
        # the mean directions over hold_s before and after it (means: an idle engine's vibration leaves a residual of a
        # few tenths of a degree in each 0.2 s window mean, which failed a test on the windows one by one)
        t_c = cand[0]
        bx = by = bz = ax = ay = az = 0.0
        for e in hold:
            if e[0] <= t_c:
                bx, by, bz = bx + e[1], by + e[2], bz + e[3]
            if e[0] >= t_c:
                ax, ay, az = ax + e[1], ay + e[2], az + e[3]
        nb = math.sqrt(bx * bx + by * by + bz * bz)
        na = math.sqrt(ax * ax + ay * ay + az * az)
        if nb > 0.0 and na > 0.0 and (bx * ax + by * ay + bz * az) / (nb * na) >= math.cos(zr.hold_tilt_max_rad):
            return cand[4], (None if cand[5] else (cand[1], cand[2], cand[3]))
        return None

    def _make_accel_payload(self, step: _Step, t_ns: int) -> None:
        w = self._acc_window
        cfg = self.cfg.accel
        cnt = self._count
        T = w[6]
        x = self._x
        assert x is not None
        b = (float(x[BX]), float(x[BY]), float(x[BZ]))
        Q = self._acc_Q
        # plain floats (this runs at the accelerometer rate; small numpy arrays cost more than the arithmetic)
        if Q is None:  # from the window start's frame to its end: R^T v = v - theta x v
            px, py, pz = w[9], w[10], w[11]
            fx = (w[0] - py * w[2] + pz * w[1]) / T
            fy = (w[1] - pz * w[0] + px * w[2]) / T
            fz = (w[2] - px * w[1] + py * w[0]) / T
        else:  # back into the current body frame: Q^T
            fx = (Q[0] * w[0] + Q[3] * w[1] + Q[6] * w[2]) / T
            fy = (Q[1] * w[0] + Q[4] * w[1] + Q[7] * w[2]) / T
            fz = (Q[2] * w[0] + Q[5] * w[1] + Q[8] * w[2]) / T
        R_win = f_lp = None
        if self._lp_warm:
            R_win = _window_rotation(w[9], w[10], w[11], Q)
            f_lp = self._lp_bartlett(w, Q, T, R_win)
        f0 = (fx, fy, fz)
        ox, oy, oz = w[3] / T - b[0], w[4] / T - b[1], w[5] / T - b[2]
        # lever arm: the mean angular acceleration over the window is exactly the difference of the rates at
        # its ends over its length (bias cancels); plus the centripetal omega x (omega x r)
        if self._has_lever:
            g1, g0 = self._g_last, self._acc_g_start
            lx, ly, lz = lever_arm_accel_m_s2(((g1[0] - g0[0]) / T, (g1[1] - g0[1]) / T, (g1[2] - g0[2]) / T),
                                              (ox, oy, oz), self._lever)
            fx, fy, fz = fx - lx, fy - ly, fz - lz
        speed_known = False
        od = self._fresh_odom(t_ns)
        if od is not None:
            speed_known = True
            u = od[1]
            du = 0.0
            if self._odom_prev is not None and od[0] > self._odom_prev[0]:
                du = (od[1] - self._odom_prev[1]) / ((od[0] - self._odom_prev[0]) * 1e-9)
            # a_body = du/dt x_hat + omega x (u x_hat) = (du, r u, -q u)
            fx, fy, fz = fx - du, fy - oz * u, fz - -oy * u
        win_norm_dev = abs(math.sqrt(fx * fx + fy * fy + fz * fz) - GRAVITY_M_S2)
        wc = self._win_clip
        clipped = bool(wc[0] or wc[1] or wc[2])
        unclipped = None
        if clipped:
            # the window path with the clipped axis restored from gravity's norm (its norm gate then has nothing to
            # test), or rejected where that is not possible; the low-pass neither takes the window nor counts it as a
            # rejection (a clipping accelerometer is not a hand-held one), and restarts (its memory would skip one)
            cnt["accel_clipped_windows"] += 1
            unclipped = self._unclip((fx, fy, fz))
            self._win_clip = [0, 0, 0]
            if unclipped is not None:
                fx, fy, fz = unclipped
                win_norm_dev = 0.0
            if self._lp is not None:
                self._lp_reset()
                self._lp_seed_ok = False
            f_lp = None
        if f_lp is not None:  # the same compensations
            f = (f_lp[0] + fx - f0[0], f_lp[1] + fy - f0[1], f_lp[2] + fz - f0[2])
        self._acc_window = [0.0] * 25
        self._acc_Q = None
        self._acc_t_ns = t_ns
        self._acc_g_start = self._g_last
        zr = self.cfg.zero_rate
        if zr.enabled:  # every window: the test needs the history
            still = (w[7] <= zr.gyro_max_rad_s and win_norm_dev <= zr.accel_dev_max_m_s2
                     and (not speed_known or abs(od[1]) <= zr.speed_max_m_s))  # type: ignore[index]
            z = self._standstill_rate(t_ns, f0, (w[3] / T, w[4] / T, w[5] / T) if still else None, speed_known)
            if z is not None:
                step.zupt = z[0]
                step.zupt_across = None if z[1] is None else _across(z[1])
        if step.vel is not None:  # the constraint is active: v_y = 0 at the window's end, the window's pitch only
            step.nhc = True
            step.pitch_only = True
        # the window path's hard gates (also the evidence for the automatic low-pass mode)
        win_reject = None
        if clipped and unclipped is None:
            win_reject = "accel_rejected_clipped"
        elif win_norm_dev > cfg.norm_gate_m_s2:
            win_reject = "accel_rejected_norm"
        elif not speed_known and abs(oz) > cfg.turn_gate_rad_s:
            win_reject = "accel_rejected_turn"
        if f_lp is not None:
            assert R_win is not None
            if self._lp is None and self._lp_seed_ok:
                # auto warm-up (no gap, no reset since the window path measured): the memory starts from the
                # state's gravity at the last still window, with the windows since (_lp_hist) fed as if it had
                # run; without a still window in the history, from the oldest one's (or this one's)
                hist = self._lp_hist
                # (the seed in the previous window's end frame; without history, in this one's)
                if hist:
                    h0 = hist[0]
                    self._lp_seed = (_gravity_rotated(h0[5], h0[6], h0[7], h0[8], h0[9]), False)
                else:
                    g = step.gyro
                    self._lp_seed = (_gravity_rotated(float(x[ROLL]), float(x[PITCH]), (g[0] - b[0]) * step.dt_s,
                                                      (g[1] - b[1]) * step.dt_s, (g[2] - b[2]) * step.dt_s), True)
                self._lp_replay = [(h[0], _window_rotation(h[1], h[2], h[3], h[4])) for h in list(hist)[1:]]
                hist.clear()
            self._lp_update(f, R_win, T, b, ox, oy, oz)
        elif self._lp_on and not self._lp_always:
            # not running: the windows since the last still one (the mean linear acceleration from rest on is
            # what a low-pass started later would miss: it only cancels over the whole motion, dv / T)
            still = w[7] <= zr.gyro_max_rad_s and win_norm_dev <= zr.accel_dev_max_m_s2
            if still:
                self._lp_hist.clear()
            # (raw numbers only: their rotation and gravity are formed at a warm-up; this runs at every window)
            g = step.gyro
            self._lp_hist.append(((fx, fy, fz), w[9], w[10], w[11], Q, float(x[ROLL]), float(x[PITCH]),
                                  (g[0] - b[0]) * step.dt_s, (g[1] - b[1]) * step.dt_s, (g[2] - b[2]) * step.dt_s))
        use_lp = self._lp_always and not clipped
        if self._lp_on and not use_lp and not clipped:
            # auto: the low-pass while the window path rejects a large fraction of the windows; it runs (warm)
            # from a small fraction on, started from the estimated gravity, and stops when hardly any is rejected
            rf = self._lp_rej_frac
            rf += self._lp_mode_a * ((1.0 if win_reject else 0.0) - rf)
            self._lp_rej_frac = rf
            self._lp_mode = self._lp is not None and rf > (
                cfg.lowpass_exit_fraction if self._lp_mode else cfg.lowpass_enter_fraction)
            if not self._lp_warm and rf > _LP_WARM_FRACTION:
                self._lp_warm = True
                self._lp_seed_ok = True
            elif self._lp_warm and not self._lp_mode and rf < _LP_COLD_FRACTION:
                self._lp_warm = False
                self._lp = None
                self._lp_tri = None
            use_lp = self._lp_mode
        if use_lp and self._lp_n >= self._lp_fill:
            step.pitch_only = False  # (the window when the low-pass path takes over: its measurement is 2-dof)
            cnt["accel_lowpass_windows"] += 1
            self._lp_measuring = True
            self._lp_measurement(step, speed_known)
            return
        # (while the low-pass is filling after a start, reset or gap, the window path measures)
        self._lp_measuring = False
        if win_reject is not None:
            cnt[win_reject] += 1
            step.flags |= FLAG_ACCEL_REJECTED
            return
        # adaptive: the spread of the step means of f within the window measures the vibration and
        # manoeuvre accelerations that the window mean does not average out
        f_raw_mean2 = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]) / (T * T)
        spread_m_s2 = math.sqrt(max(w[8] / T - f_raw_mean2, 0.0))
        s_adapt = cfg.spread_weight * spread_m_s2 / GRAVITY_M_S2
        sigma = math.sqrt(cfg.sigma_rad**2 + s_adapt * s_adapt) * (1.0 + cfg.norm_weight_per_m_s2 * win_norm_dev)
        if not speed_known:
            sigma *= 1.0 + cfg.turn_weight_per_rad_s * abs(oz)
        step.accel = (np.array([fx, fy, fz]), sigma, None)

    @staticmethod
    def _lp_window_sum(w: list[float], Q: tuple[float, ...] | None, i: int, j: int) -> tuple[float, float, float]:
        """A window sum of the low-pass path (``w[i:i+3]`` small-rotation start, ``w[j:j+3]`` rotating part) in the
        body frame of the window's end, with the rotation within steps and within the window's small-rotation
        start (first order) taken into account."""
        px, py, pz = w[9], w[10], w[11]
        sx, sy, sz = w[i], w[i + 1], w[i + 2]
        if Q is None:  # R^T v = v - theta x v
            return (sx - py * sz + pz * sy, sy - pz * sx + px * sz, sz - px * sy + py * sx)
        # the small-rotation part into the first rotating step's start frame (exp(-theta0) v), then Q^T
        vx = sx - py * sz + pz * sy + w[j]
        vy = sy - pz * sx + px * sz + w[j + 1]
        vz = sz - px * sy + py * sx + w[j + 2]
        return (Q[0] * vx + Q[3] * vy + Q[6] * vz, Q[1] * vx + Q[4] * vy + Q[7] * vz,
                Q[2] * vx + Q[5] * vy + Q[8] * vz)

    def _lp_bartlett(self, w: list[float], Q: tuple[float, ...] | None, T: float, R: tuple[float, ...],
                     ) -> tuple[float, float, float]:
        """The low-pass path's input for this window: the specific force under a triangular (Bartlett) window
        rising over the previous window and falling over this one, in the body frame of this window's end.

        The low-pass runs at the window rate (``accel.period_s``): a plain window mean (a boxcar) followed by that
        sampling folds linear accelerations near multiples of the window rate (5, 10 Hz) into the low-pass's
        pass band with the boxcar's gain there, sinc(1 +- f_c T) ~ f_c T (1.5 % for tau 3 s); a hand-held
        IMU shaken at tens of m/s^2 then leaks tenths of a m/s^2 into the low-passed gravity. The triangle (two
        boxcars convolved) squares that gain. Weights are per filter step (its mid-time in the window); the
        rising half is kept in the window's end frame (``_lp_tri``) and rotated on with the next window by its
        rotation ``R`` (start <- end, :func:`_window_rotation`)."""
        # plain sum S and the sum U weighted by (mid-time in the window) / T, both in the window's end frame
        S = self._lp_window_sum(w, Q, 12, 15)
        U = self._lp_window_sum(w, Q, 18, 21)
        U = (U[0] / T, U[1] / T, U[2] / T)
        wu = w[24] / T  # sum of the rising weights times dt, s
        prev = self._lp_tri
        self._lp_tri = (U, wu)
        if prev is None:  # (re)start: the plain window mean
            return (S[0] / T, S[1] / T, S[2] / T)
        (ux, uy, uz), wp = prev
        k = 1.0 / (wp + T - wu)
        return ((R[0] * ux + R[3] * uy + R[6] * uz + S[0] - U[0]) * k,
                (R[1] * ux + R[4] * uy + R[7] * uz + S[1] - U[1]) * k,
                (R[2] * ux + R[5] * uy + R[8] * uz + S[2] - U[2]) * k)

    def _lp_update(self, f: tuple[float, float, float], R: tuple[float, ...], T: float,
                   b: tuple[float, float, float], ox: float, oy: float, oz: float) -> None:
        """One window of both low-passes in the gyro-propagated frame (their memories, in the body frame of the
        previous window's end, are rotated into this window's end and the window mean ``f`` mixes in), the rms
        linear acceleration and the low-passed rates that weight the measurement."""
        cfg = self.cfg.accel
        lp = self._lp
        n = self._lp_n + 1
        if lp is None and self._lp_seed is not None:
            # warm-up: the memory holds the state's gravity (what a low-pass that had run all along would hold)
            # and the windows since it (their bias sensitivity is left out: a few windows, bias hardly changed)
            seed, here = self._lp_seed
            lp = self._lp_start(seed)
            if here:
                R = _EYE9
            self._lp_seed = None
            self._lp_seed_ok = False
            a_lp = 1.0 - math.exp(-T / cfg.lowpass_tau_s)
            n = self._lp_fill
            z3 = (0.0, 0.0, 0.0)
            for hf, hR in self._lp_replay:
                L1, D1, _ = _lp_stage(lp[0][0], lp[0][1], hf, _ZERO9, hR, a_lp, T, z3)
                lp = [(L1, D1), *_butterworth_step(lp[1:], hf, hR, T, z3, self._bw)]
            self._lp_replay = []
            L1, D1, v0 = _lp_stage(lp[0][0], lp[0][1], f, _ZERO9, R, a_lp, T, (0.0, 0.0, 0.0))
            lp = [(L1, D1), *_butterworth_step(lp[1:], f, R, T, (0.0, 0.0, 0.0), self._bw)]
            dx, dy, dz = f[0] - v0[0], f[1] - v0[1], f[2] - v0[2]
            var_lin = a_lp * (dx * dx + dy * dy + dz * dz)
        elif lp is None:
            # (re)start from this window's measured specific force: starting from the state's own gravity would
            # feed the prediction back as a measurement (after a gap, the state is what is uncertain)
            lp = self._lp_start(f)
            n = 1
            a_lp = 1.0
            var_lin = 0.0
        else:
            pb = self._lp_b
            e = (b[0] - pb[0], b[1] - pb[1], b[2] - pb[2])
            a_lp = max(1.0 - math.exp(-T / cfg.lowpass_tau_s), 1.0 / n)
            L1, D1, v0 = _lp_stage(lp[0][0], lp[0][1], f, _ZERO9, R, a_lp, T, e)
            lp = [(L1, D1), *_butterworth_step(lp[1:], f, R, T, e, self._bw)]
            dx, dy, dz = f[0] - v0[0], f[1] - v0[1], f[2] - v0[2]
            var_lin = self._lp_var + a_lp * (dx * dx + dy * dy + dz * dz - self._lp_var)
            # the second-order output is the measurement while the linear acceleration is large (hysteresis)
            self._lp_use2 = math.sqrt(var_lin) > cfg.lowpass_switch_m_s2 * (_LP_SWITCH_BACK if self._lp_use2 else 1.0)
        lx, ly, lz = lp[0][0]
        ln = math.sqrt(lx * lx + ly * ly + lz * lz)
        rate_up = (ox * lx + oy * ly + oz * lz) / ln if ln > 0.0 else oz
        rate_h2 = max(ox * ox + oy * oy + oz * oz - rate_up * rate_up, 0.0)
        self._lp_rate_up += a_lp * (rate_up - self._lp_rate_up)
        self._lp_rate_h2 += a_lp * (rate_h2 - self._lp_rate_h2)
        self._lp, self._lp_n, self._lp_var, self._lp_b, self._lp_a = lp, n, var_lin, b, a_lp

    def _lp_measurement(self, step: _Step, speed_known: bool) -> None:
        """The tilt measurement from the low-passed specific force (first-order output, or the Butterworth's
        while the linear acceleration is large), adaptively weighted, with its bias sensitivity."""
        cfg = self.cfg.accel
        cnt = self._count
        lp = self._lp
        assert lp is not None
        a_lp = self._lp_a
        use2 = self._lp_use2 and a_lp < 1.0
        L, D = lp[3] if use2 else lp[0]
        lx, ly, lz = L
        norm_dev = abs(math.sqrt(lx * lx + ly * ly + lz * lz) - GRAVITY_M_S2)
        if norm_dev > cfg.lowpass_norm_gate_m_s2:
            cnt["accel_rejected_norm"] += 1
            step.flags |= FLAG_ACCEL_REJECTED
            return
        s_adapt = cfg.spread_weight * math.sqrt(self._lp_var) / GRAVITY_M_S2
        k_norm = 1.0 + cfg.lowpass_norm_weight_per_m_s2 * norm_dev
        # a vehicle's turn: a sustained rate about the vertical while it hardly rotates about the horizontal
        # axes (a tumbling handheld IMU: no forward speed to make centripetal acceleration from)
        turn_rate = max(abs(self._lp_rate_up) - math.sqrt(self._lp_rate_h2), 0.0)
        k_turn = 1.0 if speed_known else 1.0 + cfg.turn_weight_per_rad_s * turn_rate
        sigma = math.sqrt(cfg.lowpass_sigma_rad**2 + s_adapt * s_adapt) * k_norm * k_turn
        if sigma > cfg.lowpass_max_sigma_rad:  # down-weighted out
            cnt["accel_rejected_turn" if k_turn > k_norm else "accel_rejected_norm"] += 1
            step.flags |= FLAG_ACCEL_REJECTED
            return
        # successive low-passed vectors share most of their input: the variance is multiplied by the number of
        # windows per effectively independent output, 1 / sum of the squared impulse-response weights:
        # (2 - a) / a for the first-order low-pass of weight a, 1 / (2 ENBW T) for the Butterworth (noise-equivalent
        # bandwidth ENBW = 1.1107 f_c)
        if use2:
            sigma *= math.sqrt(1.0 / (2.0 * _BW_ENBW * self._bw_fc_hz * self._acc_period_s))
        else:
            sigma *= math.sqrt((2.0 - a_lp) / a_lp)
        J_bias = None
        if cfg.bias_coupling and a_lp < 1.0:
            jr, jp = tilt_jacobian(L)
            # the true bias b would have given L + D (b - b_hat): z(b_hat) = tilt_true - J_L D (b - b_hat)
            J_bias = -np.array([[jr[0] * D[j] + jr[1] * D[3 + j] + jr[2] * D[6 + j] for j in range(3)],
                                [jp[0] * D[j] + jp[1] * D[3 + j] + jp[2] * D[6 + j] for j in range(3)]])
        step.accel = (np.array(L), sigma, J_bias)

    def _finish_step(self, step: _Step, *, band: bool) -> EstimatorState | None:
        """Attach due vision measurements, run the step, store it, update the band model, emit."""
        if self._heading_on and self._last_vision_t_ns is not None:  # (from the first frame on: no cost without)
            xp = self._x
            assert xp is not None
            if step.flags & FLAG_GAP:  # the rotation across a gap is unknown
                self._psi_epoch += 1
                self._psi_raw = 0.0
            else:
                psi0 = self._psi_raw
                r, pch = float(xp[ROLL]), float(xp[PITCH])
                g = step.gyro
                self._psi_raw = psi0 + step.dt_s * (g[1] * math.sin(r) + g[2] * math.cos(r)) / max(math.cos(pch),
                                                                                                   1e-3)
                step.psi_raw = (psi0, self._psi_raw, self._psi_epoch)
        if self._pending:
            keep = []
            # a gap step spans the whole missing interval: the attitude at a capture time inside it is not
            # modelled (the rate is unknown), so only measurements captured within max_gap_s of its end are
            # fused there; older ones are stale (fusing them at the end would mix 3 s of roll changes into one
            # instant, gate each other out and trigger a needless chain reset)
            t_min = step.t_ns - self._gap_ns if step.flags & FLAG_GAP else -1
            for v in self._pending:
                if v.t_ns > step.t_ns:
                    keep.append(v)
                elif v.t_ns >= t_min:
                    if self._heading_on:
                        self._heading_pair(v, step)
                    step.visions.append(v)
                else:
                    self._count["vision_rejected_stale"] += 1
            self._pending = keep
        x, P = self._x, self._P
        assert x is not None and P is not None
        x0, P0 = x, P
        x, P = run_step(x0, P0, step, self.cfg, self._count)
        if step.visions and self._after_first_run(step):
            x, P = run_step(x0, P0, step, self.cfg, None)
        self._x, self._P = x, P
        if step.accel is not None:
            if step.accel_gated_innov2 > 0.0:
                self._accel_gated_run += 1
                n_relevel = self.cfg.accel.relevel_after_rejections
                if n_relevel > 0 and self._accel_gated_run >= n_relevel:
                    self._accel_gated_run = 0
                    self._count["accel_relevels"] += 1
                    self._next_extra_var = step.accel_gated_innov2
            else:
                self._accel_gated_run = 0
        if step.nhc:
            if step.nhc_gated_innov2 >= 0.0:
                self._nhc_gated_run += 1
                n_relevel = self.cfg.accel.relevel_after_rejections
                if n_relevel > 0 and self._nhc_gated_run >= n_relevel:
                    # restart v_y at the next step (inactive for one step) and let the roll re-level through it
                    self._nhc_gated_run = 0
                    self._count["nhc_restarts"] += 1
                    self._nhc_restart = True
                    self._next_extra_var = max(self._next_extra_var, step.nhc_gated_innov2)
            else:
                self._nhc_gated_run = 0
        steps = self._steps
        steps.append(step)
        horizon = step.t_ns - self._history_ns
        while steps and steps[0].t_ns < horizon:
            steps.popleft()
        if self.store_history:
            self._store(step)
        cnt = self._count
        cnt["steps"] += 1
        flags = step.flags | self._pending_flags
        self._pending_flags = 0
        gyro = step.gyro
        o = _output_kernel(int(step.t_ns), x, P, gyro[0], gyro[1], gyro[2], step.dt_s, self._yaw, self._yaw_var,
                           self._yaw_q, self._band_s, self._band_M, self._band_var, step.rate_roll, step.rate_pitch,
                           True, band and self._band_on, flags, self._band_HA, self._band_par, self._band_chk)
        self._yaw = o[3]
        self._yaw_var = o[15]
        self._bias = o[11]
        if self.store_history:
            if step.idx < len(self._hist_yaw):
                self._hist_yaw[step.idx] = (o[3], o[15])
            else:
                self._hist_yaw.append((o[3], o[15]))
        # tuple.__new__ directly: the same NamedTuples without the generated __new__'s argument binding; the
        # counter dict's insertion order is Counters._fields (dict.fromkeys)
        st = _tuple_new(EstimatorState, o[:15] + (_tuple_new(Counters, cnt.values()),))
        self._last_state = st
        return st

    def _heading_pair(self, v: _VisionPayload, step: _Step) -> None:
        """Set ``v.bias_rate`` when the previous attached frame belongs to the same keyframe (and IMU epoch): the
        raw gyro's heading change ``dpsi_g`` (Euler yaw rate of the un-corrected mean rates, integrated per step
        at the prior attitude, linearly interpolated to the capture times) minus the chain's ``dpsi_v``, over
        ``dt``, is the bias's mean Euler yaw rate; variance ``(2 yaw_sigma^2 + gyro_noise^2 dt) / dt^2`` (the two
        frames' registration errors against their common keyframe and the gyro white noise)."""
        ps = step.psi_raw
        if ps is None or not math.isfinite(v.yaw_rad):
            self._heading_ref = None
            return
        t0_ns = step.t_ns - step.dt_s * NS_PER_S
        frac = min(max((v.t_ns - t0_ns) / (step.dt_s * NS_PER_S), 0.0), 1.0)
        psi = ps[0] + frac * (ps[1] - ps[0])
        ref = self._heading_ref
        self._heading_ref = (v.keyframe_id, v.t_ns, psi, v.yaw_rad, ps[2])
        if ref is None or ref[0] != v.keyframe_id or ref[4] != ps[2] or v.t_ns <= ref[1]:
            return
        dt = (v.t_ns - ref[1]) * 1e-9
        z = (psi - ref[2] - wrap_angle_rad(v.yaw_rad - ref[3])) / dt
        v.bias_rate = (z, (2.0 * self._yaw_sigma2 + self._yaw_q * dt) / (dt * dt))

    def _after_first_run(self, step: _Step) -> bool:
        """Counters and the consecutive-rejection rule for vision on a step's first run; True when the
        step must be re-run because the chain offset is re-acquired (the chain jumped, the attitude did not)."""
        cnt = self._count
        rerun = False
        for v in step.visions:
            self.nis["vision"].append(v.nis)
            if v.bias_rate is not None:
                self.nis["vision_heading"].append(v.bias_nis)
            if v.fused:
                cnt["vision_fused"] += 1
                self._vision_rejections = 0
            else:
                cnt["vision_rejected_gate"] += 1
                self._vision_rejections += 1
                if self._vision_rejections >= self.cfg.vision.reset_after_rejections:
                    self._vision_rejections = 0
                    cnt["vision_resets"] += 1
                    v.reset = True
                    rerun = True
        return rerun

    def _rerun_from(self, k: int, payload: _VisionPayload) -> None:
        """Re-run steps k.. of the history (k >= 1) after a delayed measurement was attached to step k."""
        steps = self._steps
        x, P = steps[k - 1].x, steps[k - 1].P
        for i in range(k, len(steps)):
            x, P = run_step(x, P, steps[i], self.cfg, None)
            if self.store_history:
                self._store(steps[i])
        self._count["repropagated_steps"] += len(steps) - k
        self._x, self._P = x, P
        cnt = self._count
        self.nis["vision"].append(payload.nis)
        if payload.bias_rate is not None:
            self.nis["vision_heading"].append(payload.bias_nis)
        if payload.fused:
            cnt["vision_fused"] += 1
            self._vision_rejections = 0
            self._pending_flags |= FLAG_VISION_FUSED
            return
        cnt["vision_rejected_gate"] += 1
        self._pending_flags |= FLAG_VISION_REJECTED
        self._vision_rejections += 1
        if self._vision_rejections >= self.cfg.vision.reset_after_rejections and not payload.reset:
            self._vision_rejections = 0
            cnt["vision_resets"] += 1
            payload.reset = True
            x, P = steps[k - 1].x, steps[k - 1].P
            for i in range(k, len(steps)):
                x, P = run_step(x, P, steps[i], self.cfg, None)
                if self.store_history:
                    self._store(steps[i])
            self._x, self._P = x, P

    def _store(self, step: _Step) -> None:
        i = step.idx
        rows = (self._hist_t, self._hist_x, self._hist_P, self._hist_xp, self._hist_Pp, self._hist_F,
                self._hist_rates)
        rates = (math.nan, math.nan) if step.flags & FLAG_GAP else (step.rate_roll, step.rate_pitch)
        vals = (step.t_ns, step.x, step.P, step.x_pred, step.P_pred, step.F, rates)
        n = len(self._hist_t)
        if i < n:
            for row, v in zip(rows, vals, strict=True):
                row[i] = v  # type: ignore[index]
        else:
            for row, v in zip(rows, vals, strict=True):
                row.append(v)  # type: ignore[attr-defined]

    def _make_state(self, t_ns: int, flags: int, rate: tuple[float, float, float]) -> EstimatorState:
        """Output of the current posterior without advancing anything (snapshot, levelling), rate given."""
        x, P = self._x, self._P
        o = _output_kernel(int(t_ns), x, P, 0.0, 0.0, 0.0, 0.0, self._yaw, self._yaw_var, self._yaw_q,
                           self._band_s, self._band_M, self._band_var, 0.0, 0.0, False, False, int(flags),
                           self._band_HA, self._band_par, self._band_chk)
        return _tuple_new(EstimatorState, o[:13] + (rate, o[14], _tuple_new(Counters, self._count.values())))

    # -- outputs ---------------------------------------------------------------------------------------------
    @property
    def state(self) -> EstimatorState:
        """Snapshot of the latest state (after any delayed re-propagation)."""
        if self._x is None or self._P is None:
            n = max(self._init_n, 1)
            r0, p0 = roll_pitch_from_accel(np.array(self._init_sum) / n) if self._init_n else (math.nan, math.nan)
            nan = math.nan
            return EstimatorState(int(self._t_last_ns or 0), r0, p0, 0.0, nan, nan, nan, r0, p0, nan, nan,
                                  (nan, nan, nan), nan, (nan, nan, nan), FLAG_INITIALISING | self._pending_flags,
                                  Counters(**self._count))
        rate = self._last_state.rate_rad_s if self._last_state is not None else (0.0, 0.0, 0.0)
        return self._make_state(int(self._t_last_ns or 0), 0, rate)

    @property
    def counters(self) -> Counters:
        return Counters(**self._count)

    @property
    def band(self) -> ekf.BandModel | None:
        """The vibration band model (None when disabled)."""
        return self._band

    def history(self) -> dict[str, np.ndarray]:
        """Stored steps (``store_history=True``): ``t_ns`` (N,), ``x``/``x_pred`` (N, N_STATE),
        ``P``/``P_pred``/``F`` (N, N_STATE, N_STATE) (:mod:`fusion.models`), ``rates_rad_s`` (N, 2) Euler roll/pitch
        rates of each step (gyro only), ``yaw_rad`` (N,) and ``var_yaw_rad2`` (N,) the causal gyro-integrated relative
        heading and its variance (not smoothed: no measurement observes yaw, so smoothing cannot improve it)."""
        if not self.store_history:
            raise ValueError("Estimator(store_history=True) is needed for history()")
        return {"t_ns": np.array(self._hist_t, dtype=np.int64), "x": np.array(self._hist_x),
                "P": np.array(self._hist_P), "x_pred": np.array(self._hist_xp), "P_pred": np.array(self._hist_Pp),
                "F": np.array(self._hist_F), "rates_rad_s": np.array(self._hist_rates),
                "yaw_rad": np.array([y for y, _ in self._hist_yaw], dtype=float),
                "var_yaw_rad2": np.array([v for _, v in self._hist_yaw], dtype=float)}


def warm_up(config: EstimatorConfig | None = None) -> float:
    """Load the compiled per-step kernels now rather than at the first filter step: numba's import and its machine
    code cache cost a few tenths of a second once per process (:func:`fusion.ekf.compiled`), which the first filter
    step after the levelling (``timing.init_s`` into the first log) would otherwise stall for. A controller calls it
    at start-up. It runs a throwaway :class:`Estimator` (``config``, default :class:`EstimatorConfig`) over 3 s of
    synthetic samples that take every kernel's path: levelling, prediction, the accelerometer update, odometry (the
    lateral velocity and the non-holonomic constraint) and a vision measurement, fused late. No state is shared with
    other estimators. Returns the CPU seconds it took."""
    c0 = time.process_time()
    cfg = config or EstimatorConfig()
    est = Estimator(cfg, store_history=True)
    t0, period_ns = 1_000_000_000, 5_000_000  # 200 Hz
    g = (0.0, 0.0, 0.0)
    f = (0.0, 0.0, GRAVITY_M_S2)
    n = int(3.0 * NS_PER_S) // period_ns
    for i in range(n):
        t = t0 + i * period_ns
        if i % 20 == 0:
            est.feed_odom(t, 1.0)
        if i == n - 40:  # a frame captured 0.1 s ago, fused at its capture time (re-propagation)
            est.feed_roll(RollMeasurement(t_ns=t - 20 * period_ns, ok=True, roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0,
                                          delta_roll_rad=0.0, delta_pitch_rad=0.0, delta_yaw_rad=0.0,
                                          var_rad2=1e-6, keyframe_id=1, keyframe_t_ns=t0, inliers=100))
        est.feed_imu(t, g, f)
    return time.process_time() - c0
