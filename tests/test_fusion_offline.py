"""Offline re-levelling of the vision chain against the accelerometer (fusion.offline.level_chain & co)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from fusion import offline as off
from fusion.config import EstimatorConfig, ImuNoise
from fusion.conventions import GRAVITY_M_S2, R_world_from_body, euler_from_R
from fusion.types import RollMeasurement

EXACT_TILT_TOL_RAD = 1e-7  # exact gravity directions, chain sampled at the window stamps
ROLL_TOL_RAD = 1e-7
# per segment: exact gravity, but the windows next to the re-anchor interpolate across it (one or two)
SEGMENT_ROLL_TOL_RAD = math.radians(0.01)
WINDOW_DIR_TOL = 1e-9
NOISY_TILT_TOL_RAD = math.radians(0.2)  # 3 sigma: 0.5 deg white noise per window on 59 windows, 0.065 deg (seeded)


def _drive(n: int = 60, turn: bool = True, rate_hz: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Stamps (ns) and true (roll, pitch, yaw) of an n-second drive with a 180 deg turn in the middle."""
    t_s = np.arange(int(n * rate_hz), dtype=float) / rate_hz + 0.5
    roll = np.radians(2.0 * np.sin(2 * np.pi * t_s / 17.0))
    pitch = np.radians(1.0 * np.cos(2 * np.pi * t_s / 23.0))
    yaw = np.pi * np.clip((t_s - 25.0) / 10.0, 0.0, 1.0) if turn else np.zeros(len(t_s))
    return (t_s * 1e9).astype(np.int64), np.stack([roll, pitch, yaw], axis=1)


def _chain(t_ns: np.ndarray, att: np.ndarray, tilt: tuple[float, float]) -> list[RollMeasurement]:
    """Chain measurements whose world frame is tilted: R_chain = R_err^T R_true (R_err = level correction)."""
    R_err = off.ChainLevel(tilt[0], tilt[1], 0, 0.0).R_corr()
    out = []
    for k, (t, a) in enumerate(zip(t_ns, att, strict=True)):
        r, p, y = euler_from_R(R_err.T @ R_world_from_body(*a))
        out.append(RollMeasurement(int(t), True, roll_rad=r, pitch_rad=p, yaw_rad=y, var_rad2=1e-8, keyframe_id=k // 3))
    return out


def _gravity(att: np.ndarray) -> np.ndarray:
    return np.array([R_world_from_body(*a)[2, :] for a in att])  # R^T e_z = third row


def test_world_tilt_of_the_chain_flips_its_roll_error_through_a_turn_and_is_recovered() -> None:
    t, att = _drive()
    tc, attc = _drive(rate_hz=5.0)  # the chain at 5 Hz, gravity windows at 1 Hz (every fifth chain stamp)
    tilt = (math.radians(0.3), math.radians(-0.6))
    chain = _chain(tc, attc, tilt)
    err = np.array([m.roll_rad for m in chain]) - attc[:, 0]
    # the claim of the module docstring: a constant roll error before the turn, the opposite one after it
    assert abs(err[:100].mean() + tilt[0]) < math.radians(0.02)
    assert abs(err[-100:].mean() - tilt[0]) < math.radians(0.02)
    lv = off.chain_level(chain, t, _gravity(att))
    assert lv is not None and lv.n_windows == len(t) - 1  # the first stamp has no chain before it
    assert abs(lv.tilt_x_rad - tilt[0]) < EXACT_TILT_TOL_RAD and abs(lv.tilt_y_rad - tilt[1]) < EXACT_TILT_TOL_RAD
    fixed = off.relevel_chain(chain, lv)
    np.testing.assert_allclose([m.roll_rad for m in fixed], attc[:, 0], atol=ROLL_TOL_RAD)
    np.testing.assert_allclose([m.pitch_rad for m in fixed], attc[:, 1], atol=ROLL_TOL_RAD)
    assert [m.keyframe_id for m in fixed] == [m.keyframe_id for m in chain]


def test_chain_level_with_noisy_gravity_seeded() -> None:
    t, att = _drive()
    tc, attc = _drive(rate_hz=5.0)
    tilt = (math.radians(-0.4), math.radians(0.25))
    rng = np.random.default_rng(7)
    g = _gravity(att) + rng.normal(0.0, math.radians(0.5), (len(t), 3))
    g /= np.linalg.norm(g, axis=1, keepdims=True)
    lv = off.chain_level(_chain(tc, attc, tilt), t, g)
    assert lv is not None
    assert abs(lv.tilt_x_rad - tilt[0]) < NOISY_TILT_TOL_RAD and abs(lv.tilt_y_rad - tilt[1]) < NOISY_TILT_TOL_RAD
    assert lv.residual_rms_rad > math.radians(0.5)  # the residual reports the noise, not zero


def test_each_segment_between_re_anchors_is_levelled_on_its_own() -> None:
    """A re-anchored keyframe starts the chain again from a guessed attitude: the segments before and after carry
    different level errors, which one tilt for the whole chain cannot remove."""
    t, att = _drive()
    tc, attc = _drive(rate_hz=5.0)
    cut = 150  # the re-anchor at 30.5 s (after the turn's start)
    tilt_a, tilt_b = (math.radians(0.3), math.radians(-0.6)), (math.radians(-0.4), math.radians(0.2))
    chain = _chain(tc[:cut], attc[:cut], tilt_a) + _chain(tc[cut:], attc[cut:], tilt_b)
    chain[cut] = dataclasses.replace(chain[cut], extra={"reanchored": 1.0})
    segs = off.chain_segments(chain)
    assert [len(sg) for sg in segs] == [cut, len(tc) - cut]
    fixed, lv = off.level_segments(chain, t, _gravity(att))
    assert lv is not None
    np.testing.assert_allclose([m.roll_rad for m in fixed], attc[:, 0], atol=SEGMENT_ROLL_TOL_RAD)
    np.testing.assert_allclose([m.pitch_rad for m in fixed], attc[:, 1], atol=SEGMENT_ROLL_TOL_RAD)
    assert [m.t_ns for m in fixed] == [m.t_ns for m in chain] and fixed[cut].extra == {"reanchored": 1.0}
    one = off.relevel_chain(chain, lv)  # the whole chain's single tilt leaves each segment off by a share
    assert np.abs(np.array([m.roll_rad for m in one]) - attc[:, 0]).max() > math.radians(0.2)
    # a segment too short for its own fit keeps the whole chain's
    short = _chain(tc[:-5], attc[:-5], tilt_a) + _chain(tc[-5:], attc[-5:], tilt_b)
    short[-5] = dataclasses.replace(short[-5], extra={"reanchored": 1.0})
    fixed_s, lv_s = off.level_segments(short, t, _gravity(att))
    assert lv_s is not None
    whole = off.relevel_chain(short, lv_s)
    np.testing.assert_allclose([m.roll_rad for m in fixed_s[-5:]], [m.roll_rad for m in whole[-5:]])


def test_chain_level_needs_overlapping_windows() -> None:
    t, att = _drive(n=10)
    chain = _chain(t, att, (0.0, 0.0))
    assert off.chain_level(chain, t + 100_000_000_000, _gravity(att)) is None
    imu = off.ImuArrays(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))
    same, lv = off.level_chain(imu, chain)
    assert lv is None and same == chain


def test_gravity_windows_subtract_bias_and_centripetal() -> None:
    n = 2000  # 10 s at 200 Hz, standing tilted then turning at constant speed and yaw rate
    t = (np.arange(n) * 5_000_000).astype(np.int64)
    roll, pitch = math.radians(1.5), math.radians(-0.7)
    g_dir = R_world_from_body(roll, pitch, 0.0)[2, :]
    bias = np.array([0.05, -0.03, 0.02])
    u, r = 2.0, math.radians(10.0)
    gyro = np.tile([0.0, 0.0, r], (n, 1))
    f = GRAVITY_M_S2 * g_dir + np.array([0.0, u * r, 0.0]) + bias  # specific force: + centripetal acceleration
    imu = off.ImuArrays(t, gyro, np.tile(f, (n, 1)))
    odom = [(int(k * 50_000_000), u) for k in range(n // 10)]
    tw, gw = off.accel_gravity_windows(imu, odom=odom, accel_bias_m_s2=bias)
    assert len(tw) == 10
    np.testing.assert_allclose(gw, np.tile(g_dir, (10, 1)), atol=WINDOW_DIR_TOL)
    _, gw_raw = off.accel_gravity_windows(imu, odom=odom)  # without the calibration the direction is off
    assert np.abs(gw_raw - g_dir).max() > 0.002
    tw_no, _ = off.accel_gravity_windows(imu, accel_bias_m_s2=bias)  # turning, speed unknown: nothing usable
    assert len(tw_no) == 0


def test_gravity_windows_leave_out_nan_samples_without_a_warning() -> None:
    """A NaN or Inf sample (rejected by the streaming estimator) is left out of its window, silently for numpy
    (no RuntimeWarning): the windows equal those of the log without it."""
    import warnings

    n = 2000
    t = (np.arange(n) * 5_000_000).astype(np.int64)
    g_dir = R_world_from_body(math.radians(1.5), math.radians(-0.7), 0.0)[2, :]
    rng = np.random.default_rng(0)
    acc = GRAVITY_M_S2 * g_dir + 0.05 * rng.standard_normal((n, 3))
    gyro = 0.001 * rng.standard_normal((n, 3))
    bad = np.zeros(n, dtype=bool)
    bad[[37, 500, 1999]] = True
    acc_bad, gyro_bad = acc.copy(), gyro.copy()
    acc_bad[37, 1] = math.nan
    gyro_bad[500, 2] = math.inf
    acc_bad[1999, 0] = -math.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tw, gw = off.accel_gravity_windows(off.ImuArrays(t, gyro_bad, acc_bad))
    tw0, gw0 = off.accel_gravity_windows(off.ImuArrays(t[~bad], gyro[~bad], acc[~bad]))
    assert len(tw) == 9  # 1997 samples: nine whole 200-sample windows
    np.testing.assert_array_equal(tw, tw0)
    np.testing.assert_array_equal(gw, gw0)
    same = off.ImuArrays(np.full(n, t[0]), gyro, acc)  # every stamp repeated: no sample interval (was 1/0)
    assert len(off.accel_gravity_windows(same)[0]) == 0


def test_level_chain_uses_the_configured_accelerometer_bias() -> None:
    t_w, att = _drive(turn=False, rate_hz=5.0)
    n = 200 * 61
    t = (np.arange(n) * 5_000_000).astype(np.int64)
    # IMU standing still at the drive's first attitude for 61 s, a biased accelerometer
    bias = (0.0, 0.06, 0.0)
    f = GRAVITY_M_S2 * R_world_from_body(*att[0])[2, :] + np.array(bias)
    imu = off.ImuArrays(t, np.zeros((n, 3)), np.tile(f, (n, 1)))
    chain = [RollMeasurement(int(tt), True, roll_rad=float(att[0, 0]), pitch_rad=float(att[0, 1]), yaw_rad=0.0,
                             var_rad2=1e-8) for tt in t_w]
    cfg = EstimatorConfig(imu=ImuNoise(accel_bias_m_s2=bias))
    fixed, lv = off.level_chain(imu, chain, cfg=cfg)
    assert lv is not None and abs(lv.tilt_x_rad) < EXACT_TILT_TOL_RAD * 10
    _, lv_raw = off.level_chain(imu, chain)  # uncalibrated: the bias is taken for a tilt (b_y / g rad of roll)
    assert lv_raw is not None and abs(abs(lv_raw.tilt_x_rad) - 0.06 / GRAVITY_M_S2) < 1e-4


def test_levelled_vision_sigma_uses_the_level_uncertainty() -> None:
    t, att = _drive(rate_hz=5.0)
    chain = _chain(t, att, (0.0, 0.0))
    default = off.vision_series(chain)
    lv = off.ChainLevel(0.0, 0.0, 59, math.radians(0.4))
    levelled = off.vision_series(chain, level_sigma_rad=lv.sigma_rad)
    # the within-keyframe and keyframe-jump terms are the same; only the level term differs
    diff = default.sigma_roll_rad**2 - levelled.sigma_roll_rad**2
    expect = EstimatorConfig().vision.offset_sigma0_rad ** 2 - (2 * math.radians(0.4) / math.sqrt(59)) ** 2
    np.testing.assert_allclose(diff, expect, rtol=1e-9)
    np.testing.assert_array_equal(levelled.sigma_yaw_rad, default.sigma_yaw_rad)  # yaw has no level term


def test_gravity_windows_spanning_an_imu_gap_are_dropped() -> None:
    """A still IMU tilted from 0 to 5 deg of roll during a 3 s gap: every window is level or tilted, none mixes
    the two attitudes (a window made of samples from both sides of the gap would)."""
    hz = 100
    t_a = np.arange(0, 5 * hz + hz // 2) * (1_000_000_000 // hz)  # 5.5 s: one window straddles the gap
    t_b = t_a[-1] + 3_000_000_000 + np.arange(1, 5 * hz + 1) * (1_000_000_000 // hz)
    t = np.concatenate([t_a, t_b]).astype(np.int64)
    rolls = np.where(t > t_a[-1], math.radians(5.0), 0.0)
    accel = GRAVITY_M_S2 * np.stack([np.zeros_like(rolls), np.sin(rolls), np.cos(rolls)], axis=1)
    imu = off.ImuArrays(t, np.zeros((len(t), 3)), accel)
    tw, gw = off.accel_gravity_windows(imu)
    seen_deg = np.degrees(np.arctan2(gw[:, 1], gw[:, 2]))
    assert len(tw) >= 8
    assert np.all(np.minimum(np.abs(seen_deg), np.abs(seen_deg - 5.0)) < 1e-9), seen_deg
