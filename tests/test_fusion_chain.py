"""Experiment: a vision chain whose level is off by a WORLD-fixed tilt, through a 180 deg headland turn.

The chain starts from an attitude with a small level error ``eps`` (a rotation vector in the world frame) and
keeps it (one keyframe, no jumps). Seen in body axes its roll error is ``eps . x_body`` and its pitch error
``eps . y_body``: +1 deg of roll error before the turn becomes -1 deg after it. A filter that models the chain
offset as a body-fixed constant follows that swing into its roll (before the chain-offset rotation in
:func:`fusion.ekf.transition` the smoothed roll error here was 0.89 deg mean, the fused one 0.69 deg); with the
rotation the smoothed roll follows the truth and the filter's offsets follow the rotated tilt.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fusion.config import AccelUpdate, EstimatorConfig
from fusion.models import CP, C
from fusion.offline import interp_at, run_all, run_filter, synthetic_scenario

SEED = 5
DURATION_S = 30.0
TILT_WORLD_RAD = (math.radians(1.0), math.radians(0.5))
"""The chain's level error in the world frame (about x, y at heading 0), rad."""
CFG = EstimatorConfig(accel=AccelUpdate(sigma_rad=math.radians(1.0)))
"""The synthetic IMU's white accelerometer noise (no translational vibration): see test_fusion_estimator."""
SETUP_TOL_DEG = 0.1
"""The chain's error before/after the turn vs the tilt's projection (the chain's own noise is 0.03 deg)."""
SMOOTHED_MEAN_DEG = 0.08  # measured 0.034 (seeds 5-8: 0.031-0.041)
SMOOTHED_MAX_DEG = 0.3  # measured 0.14 (seeds 5-8: 0.11-0.15)
FUSED_MEAN_DEG = 0.15  # measured 0.079 (seeds 5-8: 0.05-0.09)
FOLLOW_FRACTION = 0.1
"""The smoothed error may change across the turn by at most this fraction of the chain's swing (2 deg)."""
OFFSET_TOL_DEG = 0.15
"""The filter's (c, c_p) after the turn vs the tilt's projection at the final heading."""


def _chain_through_turn():  # type: ignore[no-untyped-def]
    sc = synthetic_scenario(seed=SEED, duration_s=DURATION_S, headland_turn=True, keyframe_s=1e9, vibration=0.5)
    ex, ey = TILT_WORLD_RAD
    rolls = []
    for m in sc.rolls:  # the measurements carry the true heading; the simulated chain had no offset
        psi = m.yaw_rad
        c = ex * math.cos(psi) + ey * math.sin(psi)
        cp = -ex * math.sin(psi) + ey * math.cos(psi)
        rolls.append(dataclasses.replace(m, roll_rad=m.roll_rad + c, pitch_rad=m.pitch_rad + cp))
    return sc, rolls


def _err_deg(series, sc, t_ns: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
    return np.degrees(interp_at(series.t_ns, series.roll_rad, t_ns) - np.interp(t_ns, sc.imu.t_ns, sc.roll_rad))


def test_world_fixed_chain_tilt_through_a_headland_turn_is_not_followed() -> None:
    sc, rolls = _chain_through_turn()
    yaw = np.array([m.yaw_rad for m in rolls])
    t_frames = np.array([m.t_ns for m in rolls])
    before = yaw < math.radians(1.0)
    after = yaw > math.radians(179.0)
    assert before.sum() > 20 and after.sum() > 20 and math.degrees(yaw.max()) == pytest.approx(180.0, abs=1.0)
    # the setup: the chain's roll error swings from +eps_x to -eps_x through the turn
    chain_err = np.degrees(np.array([m.roll_rad for m in rolls]) - np.interp(t_frames, sc.imu.t_ns, sc.roll_inst_rad))
    ex_deg = math.degrees(TILT_WORLD_RAD[0])
    assert np.mean(chain_err[before]) == pytest.approx(ex_deg, abs=SETUP_TOL_DEG)
    assert np.mean(chain_err[after]) == pytest.approx(-ex_deg, abs=SETUP_TOL_DEG)

    res = run_all(sc.imu, rolls, cfg=CFG, odom=sc.odom)
    t_eval = sc.imu.t_ns[400::40]  # 5 Hz from 2 s on (after levelling)
    e_s = _err_deg(res.series["smoothed"], sc, t_eval)
    e_f = _err_deg(res.series["fused"], sc, t_eval)
    assert np.all(np.isfinite(e_s))
    assert np.mean(np.abs(e_s)) < SMOOTHED_MEAN_DEG
    assert np.max(np.abs(e_s)) < SMOOTHED_MAX_DEG
    assert np.nanmean(np.abs(e_f)) < FUSED_MEAN_DEG
    # the smoothed roll does not follow the chain's swing: its error barely changes across the turn
    yaw_eval = np.interp(t_eval, t_frames, yaw)
    shift = np.mean(e_s[yaw_eval > math.radians(179.0)]) - np.mean(e_s[yaw_eval < math.radians(1.0)])
    swing = np.mean(chain_err[after]) - np.mean(chain_err[before])
    assert abs(swing) > 1.8
    assert abs(shift) < FOLLOW_FRACTION * abs(swing)


def test_filter_offsets_follow_the_rotated_tilt() -> None:
    """After the turn the filter's (c, c_p) are the tilt's projection on the reversed body axes, (-eps_x,
    -eps_y): c_p, never measured here (vision.use_pitch off), is carried through the turn by the rotation."""
    sc, rolls = _chain_through_turn()
    assert not CFG.vision.use_pitch
    _, est = run_filter(sc.imu, rolls, cfg=CFG, odom=sc.odom, store_history=True)
    x_end = est.history()["x"][-1]
    ex_deg, ey_deg = (math.degrees(v) for v in TILT_WORLD_RAD)
    assert math.degrees(x_end[C]) == pytest.approx(-ex_deg, abs=OFFSET_TOL_DEG)
    assert math.degrees(x_end[CP]) == pytest.approx(-ey_deg, abs=OFFSET_TOL_DEG)
