"""The vision chain's heading change within a keyframe as a measurement of the vertical gyro bias
(``VisionUpdate.yaw_sigma_rad``, :meth:`fusion.estimator.Estimator._heading_pair`)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from fusion.config import EstimatorConfig, VisionUpdate
from fusion.offline import run_filter, synthetic_scenario

BIAS_RAD_S = (math.radians(0.3), math.radians(-0.2), math.radians(0.4))
# z-bias error after 30 s with the heading update: measured 0.072/0.059/0.021 deg/s on seeds 41/42/43 (the synthetic
# gyro's white noise, 0.002 rad/s/sqrt(Hz), dominates each pair's error; heading NIS mean 0.33-0.38 = (0.002 / the
# filter's 0.0035)^2, as the model says)
BZ_TOL_RAD_S = math.radians(0.12)
BZ_UNOBSERVED_MIN_RAD_S = math.radians(0.3)  # ... and without it the z bias stays near its zero prior (0.39 off)
HEADING_TOL_DEG = 2.5  # integrated heading error after 30 s with the update (1.43 measured; 10-12 deg without)
OFF = EstimatorConfig(vision=VisionUpdate(yaw_sigma_rad=0.0))


def _scenario(seed: int = 41, **kw: object):  # type: ignore[no-untyped-def]
    return synthetic_scenario(seed=seed, duration_s=30.0, gyro_bias_rad_s=BIAS_RAD_S, **kw)  # type: ignore[arg-type]


def test_heading_update_observes_the_z_bias_and_the_heading() -> None:
    sc = _scenario()
    on, est_on = run_filter(sc.imu, sc.rolls, odom=sc.odom)
    off, est_off = run_filter(sc.imu, sc.rolls, odom=sc.odom, cfg=OFF)
    assert abs(on[-1].gyro_bias_rad_s[2] - BIAS_RAD_S[2]) < BZ_TOL_RAD_S, on[-1].gyro_bias_rad_s
    assert abs(off[-1].gyro_bias_rad_s[2] - BIAS_RAD_S[2]) > BZ_UNOBSERVED_MIN_RAD_S, off[-1].gyro_bias_rad_s
    # the synthetic heading is 0 throughout (no turn): the integrated relative heading no longer drifts
    assert abs(math.degrees(on[-1].yaw_rad)) < HEADING_TOL_DEG
    assert abs(math.degrees(off[-1].yaw_rad)) > 3 * HEADING_TOL_DEG
    assert est_off.nis["vision_heading"] == []
    # one heading measurement per pair of consecutive frames of the same keyframe (none across a change), among
    # the frames after the levelling (earlier ones are rejected), but for the first pair: the raw heading is
    # integrated from the first frame's arrival on, after its capture
    t_fused_ns = sc.imu.t_ns[0] + EstimatorConfig().timing.init_s * 1e9
    kf = [m.keyframe_id for m in sc.rolls if m.ok and m.t_ns > t_fused_ns]
    pairs = sum(1 for a, b in zip(kf, kf[1:], strict=False) if a == b)
    assert len(est_on.nis["vision_heading"]) == pairs - 1


def test_heading_update_through_a_headland_turn() -> None:
    """180 deg turn: the chain heading and the raw gyro heading are compared as Euler yaw (wrapped)."""
    sc = _scenario(seed=42, headland_turn=True)
    on, _ = run_filter(sc.imu, sc.rolls, odom=sc.odom)
    assert abs(on[-1].gyro_bias_rad_s[2] - BIAS_RAD_S[2]) < BZ_TOL_RAD_S, on[-1].gyro_bias_rad_s


def test_heading_pairs_need_a_yaw_and_the_same_keyframe() -> None:
    """Frames without a chain heading (NaN) or each on its own keyframe give no heading measurement."""
    sc = _scenario()
    no_yaw = [dataclasses.replace(m, yaw_rad=math.nan) for m in sc.rolls]
    _, est = run_filter(sc.imu, no_yaw, odom=sc.odom)
    assert est.nis["vision_heading"] == []
    own_kf = [dataclasses.replace(m, keyframe_id=i) for i, m in enumerate(sc.rolls)]
    out, est = run_filter(sc.imu, own_kf, odom=sc.odom)
    assert est.nis["vision_heading"] == []
    assert all(np.isfinite(s.roll_rad) for s in out)


def test_a_wrong_chain_heading_is_gated_not_fused() -> None:
    """A chain heading that jumps by 10 deg within a keyframe (a bad registration) is gated out by its NIS
    and does not move the bias."""
    sc = _scenario()
    bad = [dataclasses.replace(m, yaw_rad=m.yaw_rad + (math.radians(10.0) if i == 40 else 0.0))
           for i, m in enumerate(sc.rolls)]
    on, est = run_filter(sc.imu, bad, odom=sc.odom)
    nis = est.nis["vision_heading"]
    assert max(nis) > EstimatorConfig().vision.gate_chi2
    assert abs(on[-1].gyro_bias_rad_s[2] - BIAS_RAD_S[2]) < BZ_TOL_RAD_S
