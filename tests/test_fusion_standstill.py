"""The zero-rate update only at standstill: a slow roll onto a slope (below the gyro limit of the standstill test,
which must admit the gyro bias) is tracked, not learnt as gyro bias; a still IMU still measures its bias.

The first case is a field-robotics reviewer's: a data-logger CSV (no odometry) standing level for 5 s, rolling to 3°
at 1°/s, then holding. Before the direction-hold test the output reached 1.88° at the end of the ramp (8 s)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.config import EstimatorConfig
from fusion.estimator import Estimator

G_M_S2 = 9.80665
RATE_HZ = 200
RAMP_ROLL_RAD = math.radians(3.0)
ROLL_TOL_RAD = math.radians(0.01)  # noise-free: only the filter's own error
BIAS_TOL_RAD_S = math.radians(0.005)
NOISY_BIAS_TOL_RAD_S = math.radians(0.02)


def _ramp(rate_rad_s: float, stand_s: float = 5.0, hold_s: float = 10.0) -> tuple[Estimator, dict[float, object]]:
    """Stand level, roll to 3° at ``rate_rad_s``, hold; exact IMU samples, no odometry."""
    est = Estimator(EstimatorConfig())
    ramp_s = RAMP_ROLL_RAD / rate_rad_s
    roll = 0.0
    states = {}
    for i in range(int((stand_s + ramp_s + hold_s) * RATE_HZ)):
        t = i / RATE_HZ
        p = rate_rad_s if stand_s <= t < stand_s + ramp_s else 0.0
        roll += p / RATE_HZ
        st = est.feed_imu(int(round(t * 1e9)), (p, 0.0, 0.0), (0.0, G_M_S2 * math.sin(roll), G_M_S2 * math.cos(roll)))
        if st is not None:
            states[round(t, 3)] = st
    return est, states


@pytest.mark.parametrize("rate_deg_s", [1.0, 0.5])
def test_a_slow_roll_onto_a_slope_is_tracked_not_learnt_as_gyro_bias(rate_deg_s: float) -> None:
    rate = math.radians(rate_deg_s)
    est, states = _ramp(rate)
    end_of_ramp = 5.0 + RAMP_ROLL_RAD / rate
    t_end = min(states, key=lambda t: abs(t - end_of_ramp))
    assert abs(states[t_end].roll_rad - RAMP_ROLL_RAD) < ROLL_TOL_RAD  # type: ignore[attr-defined]
    last = est.state
    assert abs(last.roll_rad - RAMP_ROLL_RAD) < ROLL_TOL_RAD
    assert max(abs(s.gyro_bias_rad_s[0]) for s in states.values()) < BIAS_TOL_RAD_S  # type: ignore[attr-defined]
    assert last.counters.zero_rate_updates > 0  # the stands before and after the ramp are standstill


@pytest.mark.parametrize("odometry", [True, False])
def test_a_still_imu_measures_its_gyro_bias(odometry: bool) -> None:
    """MEMS-like noise (gyro 0.05°/s, accelerometer 0.02 m/s² per sample) and a bias of (0.3, -0.2, 0.1)°/s. With
    odometry at zero speed every axis is measured (and flagged standstill); without it only the axes across gravity
    (here x and y): a turn about the vertical keeps gravity's direction, so the hold test cannot tell it from rest."""
    from fusion.estimator import FLAG_STANDSTILL

    rng = np.random.default_rng(0)
    bias = np.radians([0.3, -0.2, 0.1])
    est = Estimator(EstimatorConfig())
    flagged = 0
    for i in range(20 * RATE_HZ):
        g = bias + rng.normal(0.0, math.radians(0.05), 3)
        a = np.array([0.0, 0.0, G_M_S2]) + rng.normal(0.0, 0.02, 3)
        t_ns = int(i * 1e9 / RATE_HZ)
        if odometry and i % 10 == 0:
            est.feed_odom(t_ns, 0.0)
        st = est.feed_imu(t_ns, tuple(g), tuple(a))
        flagged += bool(st is not None and st.flags & FLAG_STANDSTILL)
    st = est.state
    assert st.counters.zero_rate_updates >= 50  # of ~90 windows after the levelling and the 3 s hold
    err = np.abs(np.asarray(st.gyro_bias_rad_s) - bias)
    assert np.all(err[:2] < NOISY_BIAS_TOL_RAD_S)
    if odometry:
        assert err[2] < NOISY_BIAS_TOL_RAD_S and flagged >= 50
    else:
        assert abs(st.gyro_bias_rad_s[2]) < NOISY_BIAS_TOL_RAD_S and flagged == 0  # z left at its prior, 0


def test_without_odometry_a_slow_curve_is_not_learnt_as_yaw_gyro_bias() -> None:
    """A reviewer's case: a quiet IMU (z bias 0.3°/s) driving level at 1 m/s through a 1°/s curve for 40 s, no
    odometry. The gravity hold passed (279 of 2949 steps flagged standstill while driving) and the curve's rate was
    learnt as z bias: +1.21°/s at the curve's end. Only the rate across gravity is fused now, and nothing is flagged."""
    from fusion.estimator import FLAG_STANDSTILL

    rng = np.random.default_rng(0)
    est = Estimator(EstimatorConfig())
    bxy, bz, u = np.radians([0.2, -0.15]), math.radians(0.3), 1.0
    flagged = 0
    for k in range(int(50 * RATE_HZ)):
        t = k / RATE_HZ
        r = math.radians(1.0) if t >= 5.0 else 0.0
        gyro = np.array([bxy[0], bxy[1], r + bz]) + 2.4e-4 * math.sqrt(RATE_HZ) * rng.standard_normal(3)
        acc = np.array([0.0, u * r, G_M_S2]) + 1.5e-3 * math.sqrt(RATE_HZ) * rng.standard_normal(3)
        st = est.feed_imu(1_000_000_000 + k * 5_000_000, tuple(gyro), tuple(acc))
        flagged += bool(st is not None and st.flags & FLAG_STANDSTILL)
    st = est.state
    assert st.counters.zero_rate_updates > 100  # the hold passes: the across-gravity rates are fused
    assert flagged == 0
    assert abs(st.gyro_bias_rad_s[2]) < NOISY_BIAS_TOL_RAD_S  # not the curve's 1°/s (nor the true 0.3: unobserved)
    assert np.all(np.abs(np.asarray(st.gyro_bias_rad_s[:2]) - bxy) < NOISY_BIAS_TOL_RAD_S)  # across gravity: learnt


def test_a_gap_restarts_the_standstill_history() -> None:
    """After an IMU gap the attitude across it is unknown: no zero-rate update until the hold is seen again."""
    est = Estimator(EstimatorConfig())
    t_ns = 0
    for _ in range(10 * RATE_HZ):
        est.feed_imu(t_ns, (0.0, 0.0, 0.0), (0.0, 0.0, G_M_S2))
        t_ns += 10**9 // RATE_HZ
    assert est.state.counters.zero_rate_updates > 0
    t_ns += 2 * 10**9 // 3  # a gap (below the reset gap: the filter bridges it)
    est.feed_imu(t_ns, (0.0, 0.0, 0.0), (0.0, 0.0, G_M_S2))  # completes the last step before the gap
    before = est.state.counters.zero_rate_updates
    for _ in range(int(2.5 * RATE_HZ)):  # less than twice hold_s (1.5 s on either side of the window)
        t_ns += 10**9 // RATE_HZ
        est.feed_imu(t_ns, (0.0, 0.0, 0.0), (0.0, 0.0, G_M_S2))
    st = est.state
    assert st.counters.gaps == 1 and st.counters.resets == 0
    assert st.counters.zero_rate_updates == before


def test_an_idling_engine_still_lets_the_imu_measure_its_bias() -> None:
    """A standing tractor with its engine idling: 1 m/s^2 of vibration at 27.3 Hz on the accelerometer leaves a few
    tenths of a degree in each 0.2 s window's mean direction. Testing the windows one by one against 0.3 deg
    (a reviewer's case) allowed no zero-rate update at all, and the z gyro bias was never learnt; the means over the
    1.5 s before and after a window agree. (Its wheel odometry reads 0: the z axis is measured too.)"""
    bias = np.radians([0.2, -0.1, 0.1])
    est = Estimator(EstimatorConfig())
    rng = np.random.default_rng(1)
    for i in range(30 * RATE_HZ):
        t = i / RATE_HZ
        shake = 1.0 * math.sin(2 * math.pi * 27.3 * t) * np.array([0.3, 1.0, 0.6])
        g = bias + rng.normal(0.0, math.radians(0.05), 3)
        if i % 10 == 0:
            est.feed_odom(int(round(t * 1e9)), 0.0)
        est.feed_imu(int(round(t * 1e9)), tuple(g), tuple(np.array([0.0, 0.0, G_M_S2]) + shake))
    st = est.state
    assert st.counters.zero_rate_updates >= 100  # of ~140 windows after the levelling and the hold
    assert abs(st.gyro_bias_rad_s[2] - bias[2]) < NOISY_BIAS_TOL_RAD_S
