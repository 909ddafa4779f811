"""The vibration band model's validity test: a vehicle's rates fit the model (the vibration-free output differs from
the instantaneous one by the small chassis vibration); a hand-held IMU's real motion does not, and the model is
switched off there instead of subtracting real motion as vibration (before the test: up to 25 deg on BROAD 16)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from fusion import ekf
from fusion.config import EstimatorConfig, Vibration
from fusion.estimator import FLAG_VIBRATION_OFF, Estimator
from fusion.offline import smoothed_series
from logs import contract as c
from logs.reader import LogReader
from tools.importers.broad import load_trial

ROOT = Path(__file__).resolve().parents[1]
SHORT_LOG = ROOT / "tests" / "data" / "replay_short.mcap"
BROAD_16 = "16_undisturbed_fast_translation_B"
# BROAD 16 (hand-held, translations at ~1-3 Hz): the model must be off for most of the movement phase; measured
# 0.60 of all steps with the running mean above 10 (the whole trial, rest phases included)
BROAD_OFF_FRACTION_MIN = 0.4
# with the model off where it does not hold, vibration-free minus instantaneous roll/pitch stays within the band
# model's own scale (chassis mode 0.12 deg rms); before: 25 deg
BROAD_VIB_MAX_DEG = 1.0
# on the simulated field log the model holds throughout: the vibration-free output differs from the
# instantaneous one by the modelled vibration, at least this much at some step
SIM_VIB_MIN_DEG = 0.02


def test_validity_step_switches_off_above_the_off_level_and_on_below_the_on_level():
    cfg = Vibration()
    a = 0.5
    m_r = m_p = 0.0
    off = False
    for q in (1.0, 1.0, 1.0):  # consistent innovations: stays on
        m_r, m_p, off = ekf.band_validity_step(m_r, m_p, off, q, q, a, cfg.validity_off_nis, cfg.validity_on_nis)
        assert not off
    m_r, m_p, off = ekf.band_validity_step(m_r, m_p, off, 0.0, 40.0, a, cfg.validity_off_nis, cfg.validity_on_nis)
    assert off and m_p > cfg.validity_off_nis  # one axis is enough
    seen = []
    for _ in range(10):  # back to consistent: stays off between the levels (hysteresis), on below the on level
        m_r, m_p, off = ekf.band_validity_step(m_r, m_p, off, 1.0, 1.0, a, cfg.validity_off_nis, cfg.validity_on_nis)
        seen.append((max(m_r, m_p), off))
    assert all(off_k == (m > cfg.validity_on_nis) for m, off_k in seen)  # falling from off: off while above on
    assert any(cfg.validity_on_nis < m < cfg.validity_off_nis and off_k for m, off_k in seen)
    assert not seen[-1][1]


@pytest.mark.parametrize("field, value", [("validity_tau_s", 0.0), ("validity_off_nis", math.nan),
                                          ("validity_on_nis", -1.0), ("validity_on_nis", 20.0)])
def test_bad_validity_settings_are_one_line_errors(field, value):
    import dataclasses

    cfg = EstimatorConfig()
    cfg = dataclasses.replace(cfg, vibration=dataclasses.replace(cfg.vibration, **{field: value}))
    with pytest.raises(ValueError, match=f"estimator.vibration.{field}") as ei:
        Estimator(cfg)
    assert "\n" not in str(ei.value)


def _run(samples, **kw):
    est = Estimator(EstimatorConfig(), use_vision=False, store_history=True, **kw)
    states = [s for s in (est.feed_imu(t, g, a) for t, g, a in samples) if s is not None]
    return est, states


def test_band_model_holds_on_a_simulated_field_log():
    samples = [(r.t_ns, r.value.gyro_rad_s, r.value.accel_m_s2) for r in LogReader(SHORT_LOG).records([c.TOPIC_IMU])]
    _, states = _run(samples)
    assert states and not any(s.flags & FLAG_VIBRATION_OFF for s in states)
    vib = max(abs(s.roll_rad - s.roll_inst_rad) for s in states)
    assert math.degrees(vib) > SIM_VIB_MIN_DEG


def test_band_model_is_switched_off_on_a_hand_held_imu(data_dir):
    tr = load_trial(data_dir / "broad_imu_attitude" / f"{BROAD_16}.mat")
    dt_ns = 1e9 / float(tr["rate_hz"])
    samples = [(int(round(i * dt_ns)), g, a) for i, (g, a) in enumerate(zip(tr["gyr"].tolist(), tr["acc"].tolist(),
                                                                            strict=True))]
    est, states = _run(samples)
    off = np.array([bool(s.flags & FLAG_VIBRATION_OFF) for s in states])
    assert off.mean() > BROAD_OFF_FRACTION_MIN
    d_roll = np.array([s.roll_rad - s.roll_inst_rad for s in states])
    d_pitch = np.array([s.pitch_rad - s.pitch_inst_rad for s in states])
    assert np.all(d_roll[off] == 0.0) and np.all(d_pitch[off] == 0.0)  # off: vibration-free = instantaneous
    assert math.degrees(max(np.abs(d_roll).max(), np.abs(d_pitch).max())) < BROAD_VIB_MAX_DEG
    # the offline (smoothed) output applies the same test
    sm = smoothed_series(est)
    assert math.degrees(np.abs(sm.roll_rad - sm.roll_inst_rad).max()) < BROAD_VIB_MAX_DEG


def test_offline_mask_restarts_at_a_gap_as_the_streaming_test_does():
    """The streaming estimator zeroes the running means at a gap (the band state restarts there); the offline mask
    must too: rates that switch the model off, a gap (NaN rates), then rates that fit it."""
    cfg = Vibration()
    model = ekf.band_model(cfg, 0.02)
    rng = np.random.default_rng(11)
    n = 300
    rates = rng.normal(0.0, math.sqrt(model.S), (n, 2))  # consistent with the model: running means ~1
    rates[50:150] += rng.normal(0.0, 20.0 * math.sqrt(model.S), (100, 2))  # does not fit: off
    rates[150] = math.nan  # a gap right after it
    s_pred, _, _ = ekf.band_filter(model, rates)
    off = ekf.band_off_mask(model, cfg, rates, s_pred)
    assert off[149]
    assert not off[150:].any()  # the streaming rule: on again after the gap (before: off for about 1 s more)
