"""The non-holonomic constraint (lateral velocity and accelerometer y-bias states, ``fusion.config.NhcUpdate``):
active only with odometry, the window's roll then not fused twice, a turn calibrating the y bias, the levelling's
physical covariance, and nothing changed without odometry."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fusion import models
from fusion.config import EstimatorConfig, NhcUpdate
from fusion.conventions import GRAVITY_M_S2
from fusion.estimator import initial_state, levelled_covariance
from fusion.offline import ImuArrays, interp_at, run_filter, synthetic_scenario

ACCEL_BIAS_Y_M_S2 = 0.05
"""A y bias of the accelerometer (0.29 deg of roll): larger than the prior sigma 0.04, as a worse part would have."""
TURN_BIAS_TOL_M_S2 = 0.015
"""After a 180 deg headland turn the bias state is within this of the truth (30 % of it)."""
BIASED_ROLL_DEG = math.degrees(ACCEL_BIAS_Y_M_S2 / GRAVITY_M_S2)
COV_TOL = 0.01
"""Covariance entries against the Monte Carlo one, relative to the product of the sigmas (400,000 draws: ~0.002)."""
SAME_TOL = 0.0
"""Without odometry the constraint is inactive: the outputs are the same numbers as with it switched off."""


def _biased(sc):  # type: ignore[no-untyped-def]
    acc = sc.imu.accel_m_s2.copy()
    acc[:, 1] += ACCEL_BIAS_Y_M_S2
    return ImuArrays(sc.imu.t_ns, sc.imu.gyro_rad_s, acc)


def test_constraint_active_only_with_odometry_and_the_window_roll_not_fused_twice() -> None:
    sc = synthetic_scenario(seed=7, duration_s=8.0)
    with_odom, est = run_filter(sc.imu, sc.rolls, odom=sc.odom)
    c = est.counters
    n_windows = c.accel_fused + c.accel_rejected_gate + c.accel_rejected_norm + c.accel_rejected_turn
    assert c.nhc_fused > 0.9 * n_windows  # one v_y = 0 per window
    assert c.nhc_rejected_gate < 0.05 * n_windows
    # without odometry the constraint is inactive: nothing fused or gated, and the outputs are those of the
    # constraint switched off (the inactive states change nothing)
    off, est_off = run_filter(sc.imu, sc.rolls)
    assert est_off.counters.nhc_fused == 0 and est_off.counters.nhc_rejected_gate == 0
    cfg_off = EstimatorConfig(nhc=NhcUpdate(enabled=False))
    same, _ = run_filter(sc.imu, sc.rolls, cfg=cfg_off)
    for a, b in zip(off, same, strict=True):
        assert abs(a.roll_rad - b.roll_rad) <= SAME_TOL and abs(a.sigma_roll_rad - b.sigma_roll_rad) <= SAME_TOL
    # and with odometry the state differs from the window path's (the constraint is doing something)
    assert max(abs(a.roll_inst_rad - b.roll_inst_rad) for a, b in zip(with_odom, off, strict=False)) > 1e-4


def test_turn_calibrates_the_accelerometer_y_bias_against_the_vision_chain() -> None:
    """A y bias is roll on a straight drive (the bias state keeps its prior there) but a world-fixed vision level
    error and a body-fixed bias separate through a 180 deg turn: after it the state is near the truth."""
    sc = synthetic_scenario(seed=5, duration_s=40.0, headland_turn=True)
    out, est = run_filter(_biased(sc), sc.rolls, odom=sc.odom)
    x = est._x
    assert x is not None
    assert abs(float(x[models.BAY]) - ACCEL_BIAS_Y_M_S2) < TURN_BIAS_TOL_M_S2, float(x[models.BAY])
    # the roll after the turn is not the biased accelerometer level
    t = np.array([s.t_ns for s in out])
    late = t > t[0] + int(32e9)
    truth = interp_at(sc.imu.t_ns, sc.roll_rad, t[late])
    err = np.degrees(np.abs(np.array([s.roll_rad for s in out])[late] - truth))
    assert float(np.mean(err)) < 0.5 * BIASED_ROLL_DEG, float(np.mean(err))


def test_straight_drive_keeps_the_bias_prior_and_an_honest_roll_sigma() -> None:
    """Without a turn the bias is not observable: its sigma stays near the prior, and the roll sigma covers the roll
    error it causes (b / g)."""
    sc = synthetic_scenario(seed=6, duration_s=20.0)
    out, est = run_filter(_biased(sc), sc.rolls, odom=sc.odom)
    P = est._P
    assert P is not None
    prior = EstimatorConfig().nhc.accel_bias_sigma0_m_s2
    assert math.sqrt(float(P[models.BAY, models.BAY])) > 0.7 * prior
    assert math.degrees(out[-1].sigma_roll_rad) > 0.7 * math.degrees(prior / GRAVITY_M_S2)


@pytest.mark.parametrize("window", ["boxcar", "hann"])
@pytest.mark.parametrize("T_s", [0.5, 1.0, 2.0])
def test_levelled_covariance_is_the_levelling_error_model(T_s: float, window: str) -> None:
    """The levelled covariance equals the sample covariance of the levelling's error model (gyro x bias times T/2,
    accelerometer y bias over g, lateral vibration velocity change over g T; with the Hann window that last part's
    bound, independent of the velocity at the window's end, where the weights vanish) drawn from the states' priors,
    and it is symmetric positive definite."""
    cfg = EstimatorConfig()
    cfg = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, levelling_window=window))
    _, P0 = initial_state(0.0, 0.0, cfg)
    P = levelled_covariance(P0, T_s, cfg)
    assert np.allclose(P, P.T) and np.linalg.eigvalsh(P).min() > 0.0
    rng = np.random.default_rng(20261217)
    n = 400_000
    b = rng.normal(0.0, math.sqrt(P0[models.BX, models.BX]), n)
    a = rng.normal(0.0, math.sqrt(P0[models.BAY, models.BAY]), n)
    v0, vT, u = rng.normal(0.0, cfg.nhc.sigma_m_s, (3, n))
    e_roll = b * T_s / 2 + a / GRAVITY_M_S2 + ((vT if window == "boxcar" else u) - v0) / (GRAVITY_M_S2 * T_s)
    C = np.cov(np.stack([e_roll, -b, -a, -vT]))
    idx = [models.ROLL, models.BX, models.BAY, models.VY]
    got = P[np.ix_(idx, idx)].copy()
    got[3, 3] = cfg.nhc.sigma_m_s**2  # (P's v_y variance also has an uncorrelated part: its prior is wider)
    assert P[models.VY, models.VY] >= cfg.nhc.sigma_m_s**2
    scale = np.sqrt(np.outer(np.diag(C), np.diag(C)))
    assert np.max(np.abs(got - C) / scale) < COV_TOL


def test_nan_never_enters_the_lateral_velocity() -> None:
    """NaN odometry is ignored; a NaN specific force is rejected before it reaches v_y."""
    sc = synthetic_scenario(seed=8, duration_s=5.0)
    acc = sc.imu.accel_m_s2.copy()
    acc[300:305, 1] = np.nan
    odom = [(t, math.nan if i % 7 == 0 else u) for i, (t, u) in enumerate(sc.odom)]
    out, est = run_filter(ImuArrays(sc.imu.t_ns, sc.imu.gyro_rad_s, acc), sc.rolls, odom=odom)
    assert est._x is not None and np.all(np.isfinite(est._x)) and np.all(np.isfinite(est._P))
    assert all(math.isfinite(s.roll_rad) and math.isfinite(s.sigma_roll_rad) for s in out)
    assert est.counters.nhc_fused > 0


def test_configuration_errors_are_one_line() -> None:
    from fusion.estimator import Estimator

    for key, val in (("sigma_m_s", 0.0), ("velocity_sigma0_m_s", -1.0), ("accel_noise_m_s2_rthz", math.nan),
                     ("accel_bias_rw_m_s2_rts", -1.0), ("accel_bias_sigma0_m_s2", 0.0),
                     ("accel_bias_calibrated_sigma_m_s2", math.inf), ("gate_chi2", math.nan), ("gate_chi2", 0.0)):
        cfg = EstimatorConfig(nhc=dataclasses.replace(NhcUpdate(), **{key: val}))
        with pytest.raises(ValueError, match=f"estimator.nhc.{key}") as ei:
            Estimator(cfg)
        assert "\n" not in str(ei.value)


GLITCH_RECOVERY_TOL_DEG = 1.0
"""Roll error 5 s after a gyro glitch that turned the attitude by 29 deg (without odometry the window path's relevel:
0.08 deg; the constraint's restart: 0.06; before it: 28.5 deg, never recovering)."""


def test_constraint_recovers_from_a_drifted_roll() -> None:
    """A 0.1 s glitch of +5 rad/s on the gyro x axis (a spurious 29 deg roll): the predicted lateral velocity then
    grows as g e t, every v_y = 0 update is gated out and the window's roll is not fused while the constraint is
    active. After ``accel.relevel_after_rejections`` of them the lateral velocity restarts and the attitude variance
    is inflated, as the window path relevels."""
    sc = synthetic_scenario(seed=4, duration_s=20.0)
    g = sc.imu.gyro_rad_s.copy()
    i0 = int(np.searchsorted(sc.imu.t_ns, sc.imu.t_ns[0] + int(10e9)))
    g[i0:i0 + 20, 0] += 5.0
    out, est = run_filter(ImuArrays(sc.imu.t_ns, g, sc.imu.accel_m_s2), (), odom=sc.odom, use_vision=False)
    assert est.counters.nhc_restarts >= 1
    t = np.array([s.t_ns for s in out])
    late = t >= sc.imu.t_ns[0] + int(15e9)
    truth = interp_at(sc.imu.t_ns, sc.roll_rad, t[late])
    err = np.degrees(np.abs(np.array([s.roll_rad for s in out])[late] - truth))
    assert float(err.max()) < GLITCH_RECOVERY_TOL_DEG, float(err.max())
    assert est._x is not None and abs(float(est._x[models.VY])) < 1.0


def test_slow_odometry_stays_fresh_between_its_messages() -> None:
    """Odometry at 1 Hz (a slow CAN speed message) was stale half the time with the 0.5 s freshness limit: the
    lateral-velocity constraint and the centripetal compensation switched off for half of every second (a
    reviewer measured about double the error in a turn). A speed now stays fresh for 1.5 odometry intervals: the
    constraint is fused as often as with 10 Hz odometry."""
    from fusion.config import EstimatorConfig
    from fusion.estimator import Estimator

    fused = {}
    for odom_hz in (10.0, 1.0):
        est = Estimator(EstimatorConfig())
        step = int(round(200 / odom_hz))
        for k in range(20 * 200):
            t_ns = k * 5_000_000
            if k % step == 0:
                est.feed_odom(t_ns, 1.0)
            est.feed_imu(t_ns, (0.0, 0.0, 0.0), (0.0, 0.0, 9.80665))
        fused[odom_hz] = est.state.counters.nhc_fused
    assert fused[10.0] > 50 and fused[1.0] >= 0.95 * fused[10.0], fused
