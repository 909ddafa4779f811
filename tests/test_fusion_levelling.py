"""The start-up levelling's roll-axis gyro bias from the frames registered during it (``fusion.levelling``), as the
estimator uses it: the first output no longer carries ``bias x T/2`` of roll error."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fusion.config import EstimatorConfig
from fusion.estimator import Estimator
from fusion.levelling import chain_gyro_bias, chi2_quantile, levelling_weight, move_to_end_rad
from fusion.types import RollMeasurement

BIAS_TOL_RAD_S = math.radians(0.005)  # noise-free lines, frames at EXACT_SIGMA_RAD: the bias is recovered to this
EXACT_SIGMA_RAD = math.radians(0.001)  # (at 0.03 deg the 0.6 deg/s prior would shrink it by 2.4 %, as it should)
FIRST_OUTPUT_TOL_DEG = 0.03  # first output with the fit, vibration-free synthetic start (gyro noise only)
GYRO_NOISE_RAD_S_RTHZ = 0.0005  # a seventh of the default's: its 0.5 s integral would otherwise hide the bias part
FRAME_SIGMA_RAD = math.radians(0.03)  # the estimator's vision sigma floor (vision.sigma_min_rad)


def test_chain_gyro_bias_recovers_a_known_bias_from_two_keyframes() -> None:
    t = np.linspace(0.0, 1.0, 201)
    b = math.radians(0.5)
    true_rate = 0.05 * np.sin(2 * math.pi * 1.3 * t)  # rad/s: the roll moves
    roll = np.concatenate(([0.0], np.cumsum(0.5 * (true_rate[1:] + true_rate[:-1]) * np.diff(t))))
    vt = np.array([0.0, 0.2, 0.4, 0.6, 0.8])
    key = np.array([0, 0, 0, 1, 1])
    off = np.where(key == 0, 0.03, -0.02)  # each keyframe's chain offset
    v = np.interp(vt, t, roll) + off
    fit = chain_gyro_bias(t, true_rate + b, vt, v, np.full(5, EXACT_SIGMA_RAD**2), key,
                          prior_sigma_rad_s=math.radians(0.6))
    assert fit is not None and fit.keyframes == 2 and fit.n == 5 and fit.dof == 3
    assert abs(fit.bias_rad_s - b) < BIAS_TOL_RAD_S
    assert fit.var_rad2_s2 < math.radians(0.01) ** 2  # far below the 0.6 deg/s prior
    assert fit.chi2 < chi2_quantile(fit.dof)


def test_chain_gyro_bias_needs_two_frames_of_one_keyframe_and_flags_outliers() -> None:
    t = np.linspace(0.0, 1.0, 201)
    w = np.zeros_like(t)
    var = np.full(3, FRAME_SIGMA_RAD**2)
    assert chain_gyro_bias(t, w, np.array([0.1, 0.5, 0.9]), np.zeros(3), var, np.array([0, 1, 2]),
                           prior_sigma_rad_s=0.01) is None
    assert chain_gyro_bias(t, w, np.array([1.5, 2.0]), np.zeros(2), var[:2], np.array([0, 0]),
                           prior_sigma_rad_s=0.01) is None  # frames after the samples: not used
    bad = chain_gyro_bias(t, w, np.array([0.1, 0.5, 0.9]), np.array([0.0, math.radians(1.0), 0.0]), var,
                          np.array([0, 0, 0]), prior_sigma_rad_s=0.01)
    assert bad is not None and bad.chi2 > chi2_quantile(bad.dof)


def test_chi2_quantile_is_scipys() -> None:
    from scipy.stats import chi2

    for dof in (1, 2, 3, 5, 10, 30):
        assert chi2_quantile(dof) == pytest.approx(chi2.ppf(0.999, dof), rel=1e-9)


def _start(cfg: EstimatorConfig, bias_x_rad_s: float, frames: bool, seed: int = 0) -> tuple[Estimator, float]:
    """A vehicle rolling 0.5 deg at 0.7 Hz from t = 0, level IMU with gyro x bias (white noise GYRO_NOISE_RAD_S_RTHZ);
    frames at 5 Hz during the levelling
    carry the true roll + a chain offset (+ frame noise). Returns the estimator and the first output's error, deg."""
    rng = np.random.default_rng(seed)  # gyro noise
    rng_f = np.random.default_rng(seed + 1)  # frame noise (the gyro's draws do not depend on the frames)
    est = Estimator(cfg, use_vision=True)
    g = 9.80665
    amp, f = math.radians(0.5), 0.7
    t0 = 1_000_000_000
    first = None
    next_frame = 0.0
    roll_kf = None
    k = 0
    while first is None:
        ts = k * 0.005
        roll = amp * math.sin(2 * math.pi * f * ts)
        rate = amp * 2 * math.pi * f * math.cos(2 * math.pi * f * ts)
        gyro = (rate + bias_x_rad_s + rng.normal(0, GYRO_NOISE_RAD_S_RTHZ / math.sqrt(0.005)), 0.0, 0.0)
        acc = (0.0, g * math.sin(roll), g * math.cos(roll))
        out = est.feed_imu(t0 + round(ts * 1e9), gyro, acc)
        if frames and ts >= next_frame - 1e-9 and out is None:
            if roll_kf is None:
                roll_kf = roll
            # the chain's rotation from its keyframe (the tracker's delta_*), roll and chain roll with an offset
            d = roll - roll_kf + rng_f.normal(0, math.radians(0.01))
            est.feed_roll(RollMeasurement(t_ns=t0 + round(ts * 1e9), ok=True, roll_rad=roll_kf + 0.01 + d,
                                          pitch_rad=0.0, yaw_rad=0.0, delta_roll_rad=d, delta_pitch_rad=0.0,
                                          delta_yaw_rad=0.0, var_rad2=FRAME_SIGMA_RAD**2, keyframe_id=0))
            next_frame += 0.2
        if out is not None:
            first = out
            err = math.degrees(out.roll_rad - amp * math.sin(2 * math.pi * f * ts))
        k += 1
    return est, err


def test_levelling_with_frames_removes_the_bias_part_of_the_first_output() -> None:
    cfg = EstimatorConfig(imu=dataclasses.replace(EstimatorConfig().imu, gyro_noise_rad_s_rthz=GYRO_NOISE_RAD_S_RTHZ))
    off_cfg = dataclasses.replace(cfg, vision=dataclasses.replace(cfg.vision, levelling_bias=False))
    b = math.radians(0.5)
    est, err_on = _start(cfg, b, frames=True)
    est_off, err_off = _start(off_cfg, b, frames=True)
    assert est.counters.vision_levelling == 5 and est.counters.levelling_bias_fits == 1
    assert est_off.counters.vision_levelling == 0 and est_off.counters.vision_rejected_stale == 5
    assert abs(err_on) < FIRST_OUTPUT_TOL_DEG
    assert abs(err_off) > 0.2  # b T/2 = 0.25 deg without the fit
    assert abs(est.state.gyro_bias_rad_s[0] - b) < math.radians(0.05)
    # without frames: the old levelling, same as switched off
    _, err_none = _start(cfg, b, frames=False)
    assert err_none == err_off


def test_a_levelling_fit_failing_its_gate_is_not_used() -> None:
    cfg = EstimatorConfig()
    est = Estimator(cfg)
    t0 = 1_000_000_000
    for i, r in enumerate((0.0, 0.02, -0.02, 0.03, 0.0)):  # rolls 1 deg apart from a still IMU: not a chain
        for k in range(40):
            est.feed_imu(t0 + i * 200_000_000 + k * 5_000_000, (0.0, 0.0, 0.0), (0.0, 0.0, 9.80665))
        est.feed_roll(RollMeasurement(t_ns=t0 + i * 200_000_000, ok=True, roll_rad=r, pitch_rad=0.0, yaw_rad=0.0,
                                      delta_roll_rad=r, delta_pitch_rad=0.0, delta_yaw_rad=0.0,
                                      var_rad2=FRAME_SIGMA_RAD**2, keyframe_id=0))
    est.feed_imu(t0 + 1_000_000_000, (0.0, 0.0, 0.0), (0.0, 0.0, 9.80665))
    assert est.counters.levelling_bias_rejected == 1 and est.counters.levelling_bias_fits == 0
    assert est.state.gyro_bias_rad_s[0] == 0.0


def test_degenerate_levelling_inputs_never_reach_the_state() -> None:
    """A frame variance of 0 with a zero sigma floor, or a zero bias prior ("bias known"): no fit, no NaN, no raise."""
    for vision_kw, imu_kw in (({"sigma_min_rad": 0.0}, {}), ({}, {"gyro_bias_sigma0_rad_s": 0.0})):
        base = EstimatorConfig()
        cfg = dataclasses.replace(base, vision=dataclasses.replace(base.vision, **vision_kw),
                                  imu=dataclasses.replace(base.imu, **imu_kw))
        est = Estimator(cfg)
        t0 = 1_000_000_000
        first = None
        for k in range(201):
            t = t0 + k * 5_000_000
            out = est.feed_imu(t, (0.001, 0.0, 0.0), (0.0, 0.0, 9.80665))
            first = first or out
            if k % 40 == 0 and out is None:
                est.feed_roll(RollMeasurement(t_ns=t, ok=True, roll_rad=0.0, pitch_rad=0.0, yaw_rad=0.0,
                                              delta_roll_rad=0.0, delta_pitch_rad=0.0, delta_yaw_rad=0.0,
                                              var_rad2=0.0, keyframe_id=0))
        assert first is not None
        assert math.isfinite(first.roll_rad) and all(math.isfinite(b) for b in first.gyro_bias_rad_s)
        assert est.counters.levelling_bias_fits == 0


def test_pitched_start_the_fit_is_the_euler_rate_bias() -> None:
    """At 10 deg of pitch a vertical gyro bias moves the Euler roll rate by tan(pitch) b_z: the fit measures that
    combination, and the roll's move to the end uses it, so the first output is as good as with no bias at all."""
    g = 9.80665
    pitch = math.radians(10.0)
    b_z = math.radians(0.6)
    cfg = EstimatorConfig(imu=dataclasses.replace(EstimatorConfig().imu, gyro_noise_rad_s_rthz=0.0))
    errs = {}
    for name, bias in (("b_z", (0.0, 0.0, b_z)), ("none", (0.0, 0.0, 0.0))):
        est = Estimator(cfg)
        t0 = 1_000_000_000
        first = None
        k = 0
        while first is None:
            t = t0 + k * 5_000_000
            acc = (-g * math.sin(pitch), 0.0, g * math.cos(pitch))
            first = est.feed_imu(t, bias, acc)
            if k % 40 == 0 and first is None:
                est.feed_roll(RollMeasurement(t_ns=t, ok=True, roll_rad=0.0, pitch_rad=pitch, yaw_rad=0.0,
                                              delta_roll_rad=0.0, delta_pitch_rad=0.0, delta_yaw_rad=0.0,
                                              var_rad2=FRAME_SIGMA_RAD**2, keyframe_id=0))
            k += 1
        assert est.counters.levelling_bias_fits == 1
        errs[name] = math.degrees(first.roll_rad)
    assert abs(errs["b_z"] - errs["none"]) < 0.01


def test_weighted_move_to_the_end() -> None:
    """The move of the levelling's weighted mean attitude to its end: a constant rate w moves it by w times the
    weighted mean time to the end (T/2 for the symmetric Hann window, as for equal weights), less the bias's part;
    equal weights give the unweighted move."""
    t = np.arange(0.0, 1.0 + 1e-9, 0.005)
    rate = np.full(len(t), 0.02)
    hann = np.array([levelling_weight("hann", x, 1.0) for x in t])
    assert hann[0] == 0.0 and hann[-1] == 0.0 and levelling_weight("hann", 0.5, 1.0) == pytest.approx(1.0)
    assert levelling_weight("hann", 1.5, 1.0) == 0.0 and levelling_weight("boxcar", 1.5, 1.0) == 1.0
    assert move_to_end_rad(t, rate, 0.0, hann) == pytest.approx(0.02 * 0.5, abs=1e-12)
    assert move_to_end_rad(t, rate, 0.02, hann) == pytest.approx(0.0, abs=1e-12)
    assert move_to_end_rad(t, rate, 0.0, np.ones(len(t))) == pytest.approx(move_to_end_rad(t, rate, 0.0), abs=1e-15)
    # weights on the second half only: mean time to the end 0.25 s
    half = (t >= 0.5).astype(float)
    assert move_to_end_rad(t, rate, 0.0, half) == pytest.approx(0.02 * 0.25, abs=1e-12)


START_TOL_RAD = math.radians(0.01)  # noise-free: the levelling's own error


def _start_while_moving(turn_deg_s: float, accel_m_s2: float, odometry: bool) -> object:
    """The first output of a start at 2 m/s (noise-free), turning at ``turn_deg_s`` on a 2 deg side slope or
    accelerating at ``accel_m_s2``, with or without 20 Hz odometry."""
    g, phi, r = 9.80665, math.radians(2.0), math.radians(turn_deg_s)
    est = Estimator(EstimatorConfig())
    for k in range(2 * 200):
        t = k / 200
        u = 2.0 + accel_m_s2 * t
        gyro = (0.0, r * math.sin(phi), r * math.cos(phi))
        acc = (accel_m_s2, u * r * math.cos(phi) + g * math.sin(phi), -u * r * math.sin(phi) + g * math.cos(phi))
        if odometry and k % 10 == 0:
            est.feed_odom(int(t * 1e9), u)
        st = est.feed_imu(int(t * 1e9), gyro, acc)
        if st is not None:
            return st
    raise AssertionError("no output")


def test_a_start_in_a_turn_without_odometry_claims_a_sigma_that_covers_it() -> None:
    """Without a speed the turn's centripetal acceleration stays in the levelling's mean (5.1 deg in this case), and
    its first roll sigma said 1.34 deg; it now grows with the mean yaw rate at timing.levelling_speed_bound_m_s, so
    the error is inside 3 sigma. A start at rest without odometry keeps its sigma."""
    st = _start_while_moving(25.0, 0.0, odometry=False)
    err = abs(st.roll_rad - math.radians(2.0))  # type: ignore[attr-defined]
    assert err > math.radians(4.0) and err < 3.0 * st.sigma_roll_rad  # type: ignore[attr-defined]
    still = _start_while_moving(0.0, 0.0, odometry=False)
    assert still.sigma_roll_rad < math.radians(1.5)  # type: ignore[attr-defined]


@pytest.mark.parametrize("turn_deg_s, accel_m_s2", [(25.0, 0.0), (0.0, 1.0)])
def test_a_start_while_moving_levels_with_the_odometry(turn_deg_s: float, accel_m_s2: float) -> None:
    """A start (or restart) in a 25 deg/s headland turn at 2 m/s on a 2 deg side slope, or pulling away at 1 m/s^2:
    with odometry the levelling subtracts the centripetal and longitudinal acceleration, as the accelerometer windows
    do, and moves its mean attitude to its end with Euler rates (the turn's r sin(roll) on the body y axis is no
    pitch change). A reviewer measured the first output 5.1 deg off in roll (at a sigma of 0.58 deg) in the turn,
    and -6.0 deg in pitch pulling away."""
    first = _start_while_moving(turn_deg_s, accel_m_s2, odometry=True)
    assert abs(first.roll_rad - math.radians(2.0)) < START_TOL_RAD  # type: ignore[attr-defined]
    assert abs(first.pitch_rad) < START_TOL_RAD  # type: ignore[attr-defined]
