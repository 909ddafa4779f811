"""Configuration of the attitude estimator: frozen dataclasses, SI units in every name, documented defaults.

Every field is ``name: type = default`` with a comment giving its meaning; a value of 0 disables a
feature only where that is stated. :func:`tools.config_io.load_config` fills these from TOML and rejects
unknown keys. The defaults are tuned on the simulated field logs of ``tools/simulator.py`` (MEMS gyro with
0.2-0.5 deg/s bias, chassis vibration modes at ~1.5-3 Hz and ~8-12 Hz) and are a sensible start for a
real tractor with a consumer MEMS IMU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, is_dataclass


@dataclass(frozen=True, slots=True)
class ImuNoise:
    """MEMS IMU error model (continuous-time densities)."""

    gyro_noise_rad_s_rthz: float = 0.0035
    """Gyro white noise density (angle random walk), rad/s/sqrt(Hz). Inflated over a datasheet value
    to absorb the engine-harmonic vibration (20-35 Hz) that the filter rate cannot resolve."""
    gyro_bias_rw_rad_s2_rthz: float = 2e-5
    """Gyro bias random-walk density, rad/s^2/sqrt(Hz)."""
    gyro_bias_sigma0_rad_s: float = math.radians(0.6)
    """Initial 1-sigma of each gyro bias, rad/s (MEMS turn-on bias up to ~0.5 deg/s)."""
    gyro_scale_noise_rthz: float = 0.0
    """Rate-proportional attitude process noise density, 1/sqrt(Hz): the attitude variance grows by
    ``(this * |omega|)^2 * dt`` (gyro scale-factor and axis-misalignment errors, which matter only at high
    rates: negligible on a tractor, the main drift of a handheld IMU turning at hundreds of deg/s)."""
    gyro_range_rad_s: float = math.radians(2000.0)
    """Samples with |gyro| above this are rejected as out of range, rad/s."""
    accel_range_m_s2: float = 16 * 9.80665
    """Samples with |accel| above this are rejected as out of range, m/s^2."""
    accel_clip_m_s2: float = 0.0
    """The accelerometer's full scale per axis, m/s^2: a sample at 99.9 % of it on an axis has clipped there (its
    true value is beyond it). 0 (default): found from the data, as ``fieldroll doctor`` does: an axis whose
    largest magnitude, at least :data:`fusion.estimator.CLIP_MIN_ACCEL_M_S2` (1.5 g), repeats in
    :data:`fusion.estimator.CLIP_MIN_REPEATS` samples, more than lie just below it (a plateau,
    :data:`fusion.estimator.CLIP_PLATEAU`), clips at it from then on. ``inf``: no clipping. In a window
    whose samples clipped on one axis that axis's mean is restored from gravity's norm (``Estimator._unclip``);
    one clipped on more axes is not fused."""
    accel_bias_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Calibrated accelerometer bias in the IMU frame, subtracted from every sample, m/s^2 (e.g. from a
    two-position calibration on level ground). A bias along y is indistinguishable from roll while driving
    (b_y / g rad of roll error: 0.04 m/s^2 is 0.23 deg): the window path cannot observe it; with odometry the
    non-holonomic constraint's y-bias state (:class:`NhcUpdate`) is calibrated through turns."""


@dataclass(frozen=True, slots=True)
class AccelUpdate:
    """The accelerometer's gravity direction as a tilt update, every ``period_s``, from one of two measurements.

    *Window path* (a vehicle: the default while it works): the window's mean specific force (in the body frame of
    the window's end, lever arm and, with odometry, centripetal/longitudinal acceleration compensated), with a
    base sigma adaptively inflated by the norm deviation from g and, without odometry, by the yaw rate; hard gates
    reject a window that is accelerating (norm) or turning fast without odometry. While the non-holonomic
    constraint is active (:class:`NhcUpdate`, fresh odometry) only the window's pitch is fused.

    *Low-pass path* (a handheld or drone IMU, whose linear accelerations are large but zero-mean over seconds):
    the windows' specific force (under a triangular window over two windows, which keeps shaking near multiples
    of the window rate out of the pass band) enters low-passes kept in a gyro-propagated, almost inertial frame
    (rotated with the bias-corrected gyro into the current body frame at every window). Gravity is constant in
    that frame, the linear acceleration of a body that stays in a region has a bounded velocity integral and
    averages out. The measurement is the tilt of the low-passed vector; its bias sensitivity (the memory was
    rotated with the estimated gyro bias) is part of the measurement Jacobian and the memory follows bias
    corrections, so the bias stays observable without the low-pass's lag. Successive low-passed vectors are
    correlated: the variance is multiplied by the number of windows per effectively independent output.
    Down-weighting is soft (norm deviation, a vehicle-like sustained turn without odometry); an update
    down-weighted beyond ``lowpass_max_sigma_rad`` is flagged rejected.

    ``lowpass_mode`` chooses: ``auto`` (default) uses the low-pass while the window path's gates reject more
    than ``lowpass_enter_fraction`` of the windows (low-passed over ``lowpass_mode_tau_s``; back below
    ``lowpass_exit_fraction``): on the simulated tractor logs the window path keeps its figures, on the BROAD
    handheld trials the low-pass takes over within seconds of motion. When it starts running (``auto``, no gap
    since), its memory starts from the state's gravity at the last still window and the windows since are fed,
    as if it had run all along: a low-pass started after a motion's onset misses its first accelerations, and
    the linear acceleration only averages out over the whole motion. ``always`` / ``never`` force one path.
    """

    enabled: bool = True
    """Use the accelerometer at all (the vision-only chain does not)."""
    period_s: float = 0.2
    """Averaging window and update period, s (the mean over the window suppresses vibration)."""
    sigma_rad: float = math.radians(1.86)
    """Window path: base 1-sigma of roll/pitch from the window's mean specific force, rad (vibration left in the mean,
    lever arm, unmodelled acceleration). 1.86 deg with ``norm_weight_per_m_s2`` 0.22: the maximum-likelihood fit of
    this model to the window errors on the held-out simulated tractor logs (``bench fusion`` HELDOUT_CASES seeds
    5-9, true accelerometer bias subtracted, against the instantaneous roll at the window's end: 1305 windows, std
    2.08 deg; rms 1.87 deg at the lowest norm-deviation quartile, 2.36 deg at the highest decile; fitted at the
    previous defaults: the gates select the windows, so the fit depends a little on the sigma it replaces; re-fitted
    at these defaults 1.87 deg and 0.21 on 1336 windows, std 2.08 deg). Successive windows' errors are
    anti-correlated there (lag-1 -0.74 to -0.97: the chassis vibration near the window rate's Nyquist frequency), so
    the filter's long-term weight of them is conservative. A quiet IMU on a smooth vehicle can use ~1 deg (was 3 deg
    with weight 4: median sigma 7-10 deg on those logs)."""
    spread_weight: float = 0.0
    """Optional adaptive part: ``spread_weight * spread / g`` rad added in quadrature, the spread being the std
    of the step means of f within the window (window path) or the rms linear acceleration (low-pass path). Off
    by default: on the simulated logs the spread under-predicts the error of the mean (correlated vibration),
    the filter became over-confident and gated the accelerometer out; on the handheld trials it down-weights the
    low-pass exactly when it is needed."""
    norm_gate_m_s2: float = 1.5
    """Window path: reject when | |f| - g | exceeds this, m/s^2 (accelerating, bumping)."""
    norm_weight_per_m_s2: float = 0.22
    """Window path: sigma is multiplied by 1 + this * | |f| - g | of the measured vector, per m/s^2 (adaptive
    down-weighting; fitted with ``sigma_rad``)."""
    turn_weight_per_rad_s: float = 10.0
    """Without odometry, sigma is multiplied by 1 + this * turn rate, per rad/s (centripetal acceleration along
    the body y axis). Window path: the window's body z rate. Low-pass path: the low-passed rate about the
    vertical less the rms rate about horizontal axes (a vehicle's sustained turn; a tumbling handheld IMU's
    rotations give no centripetal acceleration and average out)."""
    turn_gate_rad_s: float = math.radians(30.0)
    """Window path: reject when |yaw rate| exceeds this and no speed is known, rad/s."""
    gate_chi2: float = 13.8
    """Chi-square gate on the 2-dof innovation (13.8 = 99.9 %)."""
    odom_max_age_s: float = 0.5
    """Odometry older than this is not used for centripetal compensation nor for the non-holonomic constraint
    (:class:`NhcUpdate`), s."""
    relevel_after_rejections: int = 5
    """After this many consecutive accelerometer updates rejected by the chi-square gate (not by the norm or
    turn gates) the attitude has drifted away from gravity (dead reckoning through a long manoeuvre): the
    roll/pitch variance is inflated by the last rejected innovation squared, so that gravity is accepted again.
    0 disables."""
    lowpass_mode: str = "auto"
    """``auto``, ``always`` or ``never`` (see the class docstring)."""
    lowpass_tau_s: float = 3.0
    """Time constant of the low-passes, s (0 disables the low-pass path). The first-order one has weight
    ``1 - exp(-period / tau)`` per window (a running mean while it has fewer windows than that), the
    second-order Butterworth the cut-off ``sqrt(2) / (2 pi tau)`` Hz (the convention of VQF's accelerometer
    filter, Laidig & Seel 2023, whose default 3 s this is)."""
    lowpass_switch_m_s2: float = 3.0
    """The Butterworth output is the low-pass path's measurement while the rms linear acceleration (low-passed
    deviation of the window means from the first-order output) exceeds this, m/s^2 (back below 2/3 of it), else
    the first-order one: the Butterworth attenuates an oscillating acceleration as 1/f^2 instead of 1/f, which
    a shaken handheld IMU needs; its longer memory keeps start-up errors (gyro bias still being learnt) longer.
    ``inf``: first order only; 0: Butterworth only."""
    lowpass_sigma_rad: float = math.radians(0.05)
    """Base 1-sigma of the low-passed vector's tilt, rad, before the correlation inflation (x5.5 first order,
    x5.4 Butterworth at the defaults: 0.27 deg per update)."""
    lowpass_norm_weight_per_m_s2: float = 4.0
    """Low-pass path: sigma is multiplied by 1 + this * | |f| - g | of the low-passed vector, per m/s^2."""
    lowpass_norm_gate_m_s2: float = 3.0
    """Low-pass path: reject when the low-passed vector's | |f| - g | exceeds this, m/s^2 (a sustained
    acceleration that did not average out, or the propagated frame was lost)."""
    lowpass_max_sigma_rad: float = math.radians(15.0)
    """Low-pass path: an update whose (pre-inflation) sigma exceeds this after the soft weights is not applied
    and flagged ``accel_rejected`` (counted as ``accel_rejected_turn`` when the turn factor is the larger, else
    ``accel_rejected_norm``), rad."""
    lowpass_enter_fraction: float = 0.2
    """``auto``: the low-pass path is used once this fraction of the windows is rejected by the window path."""
    lowpass_exit_fraction: float = 0.05
    """``auto``: ... and until the fraction falls below this."""
    lowpass_mode_tau_s: float = 10.0
    """``auto``: time constant of the rejected-fraction low-pass, s."""
    bias_coupling: bool = True
    """Low-pass path: model the low-passed vector's dependence on the gyro bias that propagated it (bias columns
    in ``H``). Without it the bias is seen with the lag of the time constant."""

    @classmethod
    def lowpass(cls) -> AccelUpdate:
        """The low-pass path always (``[estimator.accel]`` ``lowpass_mode = "always"``): for a handheld or drone
        IMU from the first window on."""
        return cls(lowpass_mode="always")


@dataclass(frozen=True, slots=True)
class NhcUpdate:
    """Non-holonomic constraint: a state for the lateral velocity of base_link, propagated with the specific force,
    and the measurement that it is zero (a land vehicle does not slide sideways), while odometry gives the speed.

    Why: a window's mean specific force errs in tilt by the change of the chassis' bounded vibration velocity over the
    window divided by its length. Those errors telescope (consecutive windows' errors cancel), but as independent
    tilt measurements they converge like 1/sqrt(t) at best. Integrating the specific force to a velocity and bounding
    that velocity uses the physics: a roll error ``e`` makes the predicted lateral velocity grow as ``g e t``, which
    the constraint sees within a second or two, whatever the vibration does in between.

    Propagation of ``v_y`` (body frame at base_link, m/s) at every filter step: ``dv_y/dt = f_y - b_ay - g sin(roll)
    cos(pitch) - (r - b_z) u`` with ``f_y`` the step's mean specific force, lever-arm compensated to base_link
    (``alpha x r`` from the gyro at the step's ends, ``omega x (omega x r)`` from its mean), ``b_ay`` the
    accelerometer's y bias (a state: without it the constraint would hold the roll at the biased level with a
    confidence it does not have; with it, a turn calibrates the bias against the vision chain) and ``u`` the odometry
    speed (``omega x v`` with ``v = (u, v_y, 0)``; the vertical velocity's term ``p v_z`` is neglected). While it is
    active the accelerometer window's roll is not fused (it is the same specific force: counting it twice would be
    over-confident); its pitch still is (1 dof, gated by ``gate_chi2``). Active while odometry is fresh
    (``accel.odom_max_age_s``), the accelerometer is used and the low-pass path is not; otherwise ``v_y`` is held at 0
    with variance ``velocity_sigma0_m_s^2`` and no correlation (it restarts so at every activation and gap, and after
    ``accel.relevel_after_rejections`` consecutive gated-out updates, which also inflate the attitude variance). The
    constraint is applied at the accelerometer windows' ends (``accel.period_s``): successive updates see correlated
    vibration velocities, so a higher rate would be over-confident."""

    enabled: bool = True
    """Use the constraint when odometry is available (False: the window path always, as without odometry)."""
    sigma_m_s: float = 0.05
    """1-sigma of ``v_y = 0``, m/s: the chassis' lateral vibration velocity (the simulator's lateral translation, half
    of the 4 mm rms heave at 1.5-3 Hz, is 0.02-0.04 m/s rms at vibration scale 1, up to 0.06 at 1.5), side slip and
    the lever-arm compensation's gyro noise. Not fitted to the bench logs."""
    velocity_sigma0_m_s: float = 0.1
    """1-sigma of ``v_y`` at the start, at every (re)activation and while inactive, m/s."""
    accel_noise_m_s2_rthz: float = 0.02
    """Process noise of ``v_y``, m/s^2/sqrt(Hz): accelerometer white noise (1.5e-3 in the simulator, ~2e-3 for a
    consumer MEMS part), inflated for the discretisation (the gravity term at the step's start attitude) and the
    engine vibration's aliasing."""
    accel_bias_sigma0_m_s2: float = 0.04
    """Prior 1-sigma of the body-y accelerometer bias state when no calibrated bias is subtracted, m/s^2 (0.23 deg of
    roll; the simulator draws 0.04 per axis, a consumer MEMS part +-0.04-0.1)."""
    accel_bias_calibrated_sigma_m_s2: float = 0.005
    """The same when a calibrated ``imu.accel_bias_m_s2`` is subtracted (not all zero): the residual of a two-position
    calibration (0.03 deg), m/s^2."""
    accel_bias_rw_m_s2_rts: float = 1e-4
    """Random walk of that bias, m/s^2/sqrt(s) (the simulator's 1e-4)."""
    gate_chi2: float = 10.8
    """Chi-square gate on the 1-dof innovation of ``v_y = 0`` and of the window's pitch while active (99.9 %)."""


@dataclass(frozen=True, slots=True)
class VisionUpdate:
    """The registration roll from ``vision`` (delayed, fused at its capture time)."""

    enabled: bool = True
    sigma_min_rad: float = math.radians(0.03)
    """Floor on the measurement's 1-sigma, rad (the tracker's ``var_rad2`` can be optimistic)."""
    sigma_max_rad: float = math.radians(3.0)
    """Measurements with a larger 1-sigma are rejected, rad."""
    keyframe_jump_sigma_rad: float = math.radians(0.05)
    """Extra 1-sigma added to the chain offset at every keyframe change, rad (on top of the last
    measurement's variance, which is the error of the link that starts the new keyframe)."""
    offset_sigma0_rad: float = math.radians(3.0)
    """Initial 1-sigma of the chain offset (vision roll - body roll), rad: the chain starts from an
    accelerometer-levelled guess."""
    gate_chi2: float = 10.8
    """Chi-square gate on the 1-dof innovation (10.8 = 99.9 %), of the roll and of the heading-rate update
    (``yaw_sigma_rad``) each."""
    use_pitch: bool = False
    """Also fuse the chain's pitch (own offset state, same variance and keyframe model as roll). Off by
    default: on the simulated logs it cut the fused tilt RMSE (0.57 -> 0.40 deg, seed 0) but in the headland
    turn the chain's pitch is wrong enough to worsen roll (0.138 -> 0.177 deg mean, seed 2)."""
    reset_after_rejections: int = 3
    """After this many consecutive gated-out measurements the chain offset is re-acquired (its variance
    is reset to ``offset_sigma0_rad``): the chain jumped, the attitude did not."""
    latency_s: float = 0.1
    """Replay only: delay between capture and availability of a measurement, s (the tracker's
    processing time on the machine); the estimator itself uses whatever arrives."""
    levelling_bias: bool = True
    """Frames registered during the start-up levelling (``timing.init_s``) fit the roll-axis gyro bias
    (:func:`fusion.levelling.chain_gyro_bias`): the levelled roll is moved to the levelling's end without that bias's
    error and the filter starts with the fitted bias and its variance. Needs two frames of one keyframe inside the
    levelling (their chain roll change against the raw gyro's); a fit whose residuals fail the 99.9 % chi-square gate
    is not used (``Counters.levelling_bias_rejected``). False: the frames are rejected as stale, as before."""
    yaw_sigma_rad: float = math.radians(0.005)
    """1-sigma of one frame's chain heading against its keyframe (``RollMeasurement.yaw_rad`` within one keyframe),
    rad; 0 disables the heading-rate update (negative or non-finite: a configuration error). The chain's heading
    change between two frames of one keyframe against the raw gyro's heading change over the same interval measures
    the gyro bias about the vertical (b_z, otherwise unobserved while driving): the z-bias rotates the chain offsets
    with a wrong heading and couples into roll through ``r tan(pitch)``. Successive pairs share a frame (their
    errors are negatively correlated), so treating them as independent under-uses the information. 0.005 deg:
    measured on held-out simulated logs (seeds 5 and 6, not used by the tests or the default ``bench fusion`` rows),
    the heading change between consecutive frames of one keyframe has an error std of 0.0055 / 0.0067 deg
    (0.004-0.005 deg per frame). The pair's variance also has the gyro's white noise over the interval
    (``imu.gyro_noise_rad_s_rthz``, which dominates at the default)."""


@dataclass(frozen=True, slots=True)
class ZeroRateUpdate:
    """Zero-rate (gyro bias) update while standing still."""

    enabled: bool = True
    gyro_max_rad_s: float = math.radians(1.5)
    """Standstill needs |gyro| below this over the accel window, rad/s (includes bias)."""
    accel_dev_max_m_s2: float = 0.3
    """... and | |f| - g | below this, m/s^2 ..."""
    hold_s: float = 1.5
    """... and the direction of the specific force (the window means) held for ``hold_s`` before the window and
    ``hold_s`` after it, s (so the window's rate is fused ``hold_s`` late, as a bias measurement): a slow roll onto
    a slope passes the two tests above (1 deg/s is below the gyro limit, which must admit the gyro bias) but turns
    the gravity direction; without this test such a roll was taken as standstill and learnt as gyro bias ..."""
    hold_tilt_max_rad: float = math.radians(0.3)
    """... the mean direction over the hold_s before the window within this angle of the mean over the hold_s after
    it, rad: no window of a roll faster than hold_tilt_max_rad / hold_s (0.2 deg/s) is standstill; a slower one is,
    to this test (odometry's speed tells them apart) ..."""
    speed_max_m_s: float = 0.05
    """... and, when odometry is known, |speed| below this, m/s. Then all three rates are fused (flag ``standstill``);
    without odometry only the two across gravity: a turn about the vertical keeps gravity's direction, so the tests
    above cannot tell it from rest (a 1 deg/s curve had been learnt as z gyro bias)."""
    sigma_rad_s: float = math.radians(0.3)
    """1-sigma of the mean rate as a bias measurement at standstill (engine vibration), rad/s."""


@dataclass(frozen=True, slots=True)
class VibrationMode:
    """One vibration mode of the chassis: a damped oscillator driven by white noise."""

    freq_hz: float
    damping: float
    sigma_rad: float
    """Stationary 1-sigma of the mode's angle, rad."""


def _default_modes() -> tuple[VibrationMode, ...]:
    return (VibrationMode(2.2, 0.25, math.radians(0.12)), VibrationMode(10.0, 0.2, math.radians(0.03)))


@dataclass(frozen=True, slots=True)
class Vibration:
    """Vibration band model. The vehicle attitude (what a level ruler reads) is the instantaneous attitude
    minus the vibration angle; the vibration angle is estimated from the gyro rates by a linear Kalman filter
    whose state is the vehicle's own (slow) rate plus one damped oscillator per mode. Causal for the fused
    output, RTS-smoothed for the smoothed one."""

    enabled: bool = True
    modes: tuple[VibrationMode, ...] = field(default_factory=_default_modes)
    base_rate_rw_rad_s2_rthz: float = math.radians(2.0)
    """Random-walk density of the vehicle's own roll/pitch rate, rad/s^2/sqrt(Hz) (terrain changes of
    several degrees within seconds)."""
    rate_noise_rad_s: float = math.radians(0.25)
    """1-sigma of one filter step's mean rate as seen by the band model, rad/s."""
    validity_tau_s: float = 1.0
    """Validity test of the band model: time constant of the running mean of each axis' normalised rate innovation
    squared (``nu^2 / S``, 1 on average where the model holds), s."""
    validity_off_nis: float = 10.0
    """The band model is switched off (vibration 0: the vibration-free output is the instantaneous one; flag
    ``vibration_model_off``) while either running mean exceeds this. A vehicle's rates fit the model (the simulated
    field logs stay below 0.5); a hand-held or flying IMU's real motion at the modes' frequencies does not (BROAD,
    EuRoC: hundreds to millions), and the model would subtract tens of degrees of real motion as vibration."""
    validity_on_nis: float = 3.0
    """... and on again once both running means are below this (hysteresis; below ``validity_off_nis``)."""


LEVELLING_WINDOWS = ("hann", "boxcar")
"""The levelling's sample weightings (``Timing.levelling_window``)."""
LOWPASS_MODES = ("auto", "always", "never")
"""The accelerometer low-pass path's modes (``AccelUpdate.lowpass_mode``)."""


@dataclass(frozen=True, slots=True)
class Timing:
    """Time base rules."""

    filter_period_s: float = 0.02
    """Filter step (covariance propagation, history, output), s. IMU samples are accumulated into mean
    rates over each step, as PX4 EKF2's IMU down-sampler does."""
    max_gap_s: float = 0.1
    """An IMU stamp step above this is a gap: not integrated, attitude variance inflated, flagged."""
    gap_rate_sigma_rad_s: float = math.radians(10.0)
    """Attitude variance grows by (this * gap)^2 across a gap that is not bridged, rad/s."""
    bridge_gap_s: float = 1.0
    """A gap up to this long (and above ``max_gap_s``) is bridged: stand-in samples at the last sample interval (the
    running mean of the roll- and pitch-axis rates; the yaw-axis rate and the specific force on the line between the
    samples on either side) are fed, so the rotation across the gap is integrated and a vision frame captured in it
    is fused at its capture time. The accelerometer windows, the standstill test, the low-pass, the vibration model
    and the lateral velocity restart after it (the stand-ins hold no vibration). 0: no bridging (every gap as one
    step that integrates nothing), s."""
    bridge_rate_floor_rad_s: float = math.radians(0.5)
    """Across a bridged gap the roll/pitch variance grows by (max(s, this) * gap)^2, s the larger standard deviation
    of the filter steps' roll- and pitch-axis rates over the last ~1 s (:data:`fusion.estimator.BRIDGE_RATE_TAU_S`):
    what the stand-ins miss is the rate's change over the gap, of the size it has just been changing, rad/s."""
    reset_gap_s: float = 5.0
    """A gap above this re-initialises the filter, s."""
    backwards_reset_count: int = 50
    """This many consecutive backwards stamps is taken as a clock reset: re-initialise."""
    history_s: float = 1.5
    """Delayed-horizon length, s: vision measurements older than this are rejected as stale."""
    init_s: float = 1.0
    """Accelerometer averaging before the first attitude is output, s (flag ``initialising``); lever-arm
    compensated with the gyro, weighted by ``levelling_window`` to average out the chassis vibration (1.5-3 Hz)."""
    levelling_window: str = "hann"
    """Weights of the levelling's samples over ``init_s``: ``hann`` (default; ``sin^2(pi t / init_s)``) or ``boxcar``
    (the plain mean, before). A 1 s mean passes a 1.5-3 Hz chassis sway's acceleration with the sinc's side lobes
    (0.21 of its amplitude at 1.5 Hz, 0.13 at 2.5 Hz, 0 at 2 and 3 Hz): on the simulated logs its mean lateral
    acceleration over the levelling tilted the first output by up to 0.78 deg (held-out seed 6). The Hann window's
    side lobes fall as 1/f^3 (0.02 at 2.5 Hz; but 0.17 at 1.5 Hz, inside its main lobe: little gain there); its
    centroid stays at the window's middle, so the gyro bias enters the move to the end as before. Measured:
    ``fieldroll bench fusion --first-output``."""
    levelling_speed_bound_m_s: float = 3.0
    """Without odometry, the speed assumed for the centripetal acceleration that a turn during the levelling hides,
    m/s: the first roll variance grows by ``(r u / g)^2`` with the levelling's mean yaw rate ``r``, so that its sigma
    covers it (a start in a 25 deg/s headland turn at 2 m/s levelled 5.1 deg off at a sigma of 1.34 deg); 0: off.
    With odometry the acceleration is subtracted instead."""


@dataclass(frozen=True, slots=True)
class EstimatorConfig:
    """Everything the estimator needs except the mounting (``Estimator(R_body_from_imu=, p_imu_in_body_m=)``,
    from ``/tf_static``)."""

    imu: ImuNoise = field(default_factory=ImuNoise)
    accel: AccelUpdate = field(default_factory=AccelUpdate)
    nhc: NhcUpdate = field(default_factory=NhcUpdate)
    vision: VisionUpdate = field(default_factory=VisionUpdate)
    zero_rate: ZeroRateUpdate = field(default_factory=ZeroRateUpdate)
    vibration: Vibration = field(default_factory=Vibration)
    timing: Timing = field(default_factory=Timing)
    attitude_sigma0_rad: float = math.radians(1.34)
    """Initial 1-sigma of roll and pitch after levelling, rad. The levelling averages
    ``timing.init_s / accel.period_s`` = 5 accelerometer windows, each a tilt measurement of ``accel.sigma_rad``
    = 3 deg in the filter's model when this was set: 3 / sqrt(5) = 1.34 deg (2 deg before: the levelling then
    counted for less than the windows it averages, and the first accelerometer updates moved the attitude by up
    to 0.5 deg). Kept with the window sigma's 1.86 deg: it also covers the gyro bias over the levelling and the
    accelerometer bias. The Hann-weighted levelling (``timing.levelling_window``) averages fewer windows' worth of
    white noise (its equivalent noise bandwidth is 1.5x the plain mean's: 3 / sqrt(5 / 1.5) = 1.64 deg by that
    argument), but rejects the chassis sway that the plain mean passed; the value is kept (the first outputs' errors
    on the simulated logs are 0.1 deg and below, ``fieldroll bench fusion --first-output``). When the non-holonomic
    constraint is active at the start (odometry), the roll's variance and its correlations come from the levelling's
    physics instead (:func:`fusion.estimator.levelled_covariance`, 0.56 deg at the defaults)."""
    attitude_process_rad_s_rthz: float = math.radians(0.02)
    """Extra attitude process noise for unmodelled kinematics (coning, scale factor), rad/s/sqrt(Hz)."""


MIN_SETTING, MAX_SETTING = 1e-12, 1e9
"""Bounds on the magnitude of every non-zero finite setting: no setting of ours is meaningful outside them, and a
1e-300 or 1e300 had divided by zero or overflowed inside the filter (the second robustness audit)."""


def number_problem(obj: object, *, prefix: str = "", signed: frozenset[str] = frozenset(),
                   strict: frozenset[str] = frozenset(), inf_ok: frozenset[str] = frozenset()) -> str | None:
    """The first numeric field of the (nested) config dataclass ``obj`` that is not a finite number >= 0, as
    ``"<dotted key>: <value> ..."``, or None. Keys (dotted, without tuple indices: ``vibration.modes.freq_hz``)
    in ``signed`` may be negative, in ``strict`` must be > 0, in ``inf_ok`` may be ``inf``. Numbers in tuples are
    checked one by one; booleans and strings are not numbers here. A NaN or a negative period, sigma or rate in a
    configuration would otherwise reach the estimator state or divide by zero."""

    def value_problem(key: str, name: str, v: float) -> str | None:
        if math.isnan(v) or (math.isinf(v) and not (name in inf_ok and v > 0)):
            return f"{key}: {v!r} is not a finite number"
        if math.isfinite(v) and v != 0.0 and not MIN_SETTING <= abs(v) <= MAX_SETTING:
            return f"{key}: {v!r} is outside {MIN_SETTING:g}..{MAX_SETTING:g} in magnitude (0 where 0 is allowed)"
        if name in signed:
            return None
        if name in strict and not v > 0:
            return f"{key}: {v!r} must be > 0"
        if v < 0:
            return f"{key}: {v!r} must be >= 0"
        return None

    def walk(o: object, key_pre: str, name_pre: str) -> str | None:
        for f in fields(o):  # type: ignore[arg-type]
            v = getattr(o, f.name)
            key, name = key_pre + f.name, name_pre + f.name
            items = list(enumerate(v)) if isinstance(v, tuple) else [(None, v)]
            for i, item in items:
                k = key if i is None else f"{key}[{i}]"
                if is_dataclass(item):
                    p = walk(item, k + ".", name + ".")
                elif isinstance(item, (int, float)) and not isinstance(item, bool):
                    p = value_problem(k, name, float(item))
                else:
                    p = None
                if p is not None:
                    return p
        return None

    return walk(obj, prefix, "")


ESTIMATOR_SIGNED = frozenset({"imu.accel_bias_m_s2"})
"""Estimator settings that may be negative (every other number is >= 0)."""
ESTIMATOR_STRICT = frozenset({
    "imu.gyro_range_rad_s", "imu.accel_range_m_s2",
    "accel.period_s", "accel.gate_chi2", "accel.lowpass_max_sigma_rad",
    "nhc.sigma_m_s", "nhc.velocity_sigma0_m_s", "nhc.accel_bias_sigma0_m_s2", "nhc.accel_bias_calibrated_sigma_m_s2",
    "nhc.gate_chi2", "vision.sigma_max_rad", "vision.offset_sigma0_rad", "vision.gate_chi2",
    "zero_rate.sigma_rad_s", "vibration.modes.freq_hz", "vibration.modes.damping", "vibration.validity_tau_s",
    "vibration.validity_off_nis", "vibration.validity_on_nis", "timing.filter_period_s", "timing.max_gap_s",
    "timing.reset_gap_s", "timing.history_s", "timing.init_s", "attitude_sigma0_rad"})
"""Estimator settings that must be > 0: divisors, gates, initial sigmas and periods (0 would divide by zero or make
a covariance singular; the settings where 0 disables something, or means "known" like a zero bias prior or vision
sigma floor, which the estimator handles, are not here)."""


ESTIMATOR_INF_OK = frozenset({"imu.accel_clip_m_s2", "accel.lowpass_switch_m_s2", "accel.gate_chi2", "nhc.gate_chi2",
                              "vision.gate_chi2", "accel.norm_gate_m_s2", "accel.turn_gate_rad_s",
                              "accel.lowpass_norm_gate_m_s2", "accel.lowpass_max_sigma_rad"})
"""Estimator settings that may be ``inf``: gates and caps ("never gate"; only compared, never converted to a count
or a time step) and ``accel.lowpass_switch_m_s2`` (``inf`` = first order only)."""


def check_estimator_config(cfg: EstimatorConfig) -> None:
    """Raise a one-line ``ValueError`` naming the key (``estimator.<dotted key>``) when a number of ``cfg`` is NaN,
    infinite (except :data:`ESTIMATOR_INF_OK`), negative (except the accelerometer bias) or 0 where it must be > 0
    (:data:`ESTIMATOR_STRICT`); when the vibration validity's hysteresis is inverted; or when a mode setting is not
    one of its values."""
    p = number_problem(cfg, prefix="estimator.", signed=ESTIMATOR_SIGNED, strict=ESTIMATOR_STRICT,
                       inf_ok=ESTIMATOR_INF_OK)
    if p is not None:
        raise ValueError(p)
    if cfg.accel.lowpass_mode not in LOWPASS_MODES:
        raise ValueError(f"estimator.accel.lowpass_mode: {cfg.accel.lowpass_mode!r} is not one of "
                         + ", ".join(LOWPASS_MODES))
    if cfg.timing.levelling_window not in LEVELLING_WINDOWS:
        raise ValueError(f"estimator.timing.levelling_window: {cfg.timing.levelling_window!r} is not one of "
                         + ", ".join(LEVELLING_WINDOWS))
    vb = cfg.vibration
    nyquist_hz = 0.5 / cfg.timing.filter_period_s
    for i, m in enumerate(vb.modes):  # (a 5 s filter period had failed in the band model's Riccati solution)
        if vb.enabled and not m.freq_hz < nyquist_hz:
            raise ValueError(f"estimator.vibration.modes[{i}].freq_hz: {m.freq_hz!r} is not below the filter's Nyquist "
                             f"frequency {nyquist_hz:g} Hz (timing.filter_period_s {cfg.timing.filter_period_s!r})")
        if not m.damping < 1.0:
            raise ValueError(f"estimator.vibration.modes[{i}].damping: {m.damping!r} must be < 1 (a resonant mode)")
    if vb.validity_on_nis > vb.validity_off_nis:
        raise ValueError(f"estimator.vibration.validity_on_nis: {vb.validity_on_nis!r} is above validity_off_nis "
                         f"{vb.validity_off_nis!r}")
    if cfg.vision.sigma_min_rad > cfg.vision.sigma_max_rad:
        raise ValueError(f"estimator.vision.sigma_min_rad: {cfg.vision.sigma_min_rad!r} is above sigma_max_rad "
                         f"{cfg.vision.sigma_max_rad!r}")
