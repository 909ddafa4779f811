"""Streaming estimator: shell == pure functions, bad input rules, delayed fusion, accuracy and consistency on
seeded synthetic recordings, and the IMU estimator on real data (BROAD)."""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from fusion import ekf, models
from fusion.config import AccelUpdate, EstimatorConfig, NhcUpdate, Vibration, VisionUpdate
from fusion.conventions import gravity_dir_body
from fusion.estimator import FLAG_GAP, FLAG_INITIALISING, FLAG_INPUT_REJECTED, Estimator
from fusion.offline import ImuArrays, interp_at, run_all, run_filter, synthetic_scenario

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SHELL_TOL = 1e-12
FLOOR_FACTOR = 1.3  # fused mean <= 1.3 x floor + 0.03 deg (issue's goal)
FLOOR_ADD_DEG = 0.03
SMOOTHED_MAX_MEAN_DEG = 0.10
# BROAD trial 16 (fast translation, |a| up to 96 m/s^2): the data README untuned imufusion smoke figure is
# 19.2 deg, VQF 0.54 deg; ours measured 0.55 deg (defaults, vibration model off: the accelerometer's automatic
# low-pass path takes over; 10.0 deg with the window path alone)
BROAD_TRANSLATION_INCLINATION_RMSE_DEG = 0.8
# a 0.5 s IMU gap (not integrated, variance inflated) may cost the clean-log allowance once more
GAP_EXTRA_DEG = 0.03
# BROAD trial 07 (fast rotation): VQF 1.02 deg, imufusion untuned 3.3 deg (data README); ours measured 1.05 deg
# (instantaneous attitude, defaults; 1.7 deg with the window path alone); it used to crash
BROAD_ROTATION_INCLINATION_RMSE_DEG = 1.4
# BROAD trial 21 (fast rotation and translation): VQF 1.72 deg; ours measured 1.43 deg (15 deg with the window
# path alone: its gates rejected most windows and the gyro drifted)
BROAD_COMBINED_INCLINATION_RMSE_DEG = 2.0
LP_JACOBIAN_RTOL = 1e-3  # analytic bias sensitivity of the low-passes vs central differences (first-order model)
LP_STATIC_TILT_TOL_DEG = 0.05  # low-pass measurement of a noise-free IMU turning at 200 deg/s (measured 0.023), deg
NIS_CONFIDENCE = 0.95  # two-sided
# the synthetic IMU has white accelerometer noise and no translational vibration: the accelerometer weight that
# matches it (see AccelUpdate.sigma_rad; the default 1.86 deg is for the tractor simulator's vibration)
SYNTH_CFG = EstimatorConfig(accel=AccelUpdate(sigma_rad=math.radians(1.0)))
# consistency needs the filter's noise model to match the simulation's: synthetic gyro noise 0.002
# rad/s/sqrt(Hz), bias uniform +-0.4 deg/s (sigma 0.23), accel white 0.05 m/s^2 per sample (0.3 deg; the mean of
# 40 samples per 0.2 s window: 0.05 deg, plus what the centripetal compensation adds: pitch rate x speed; the
# window's measured error below), vision 0.03 deg within a keyframe, jumps 0.05 deg
from fusion.config import ImuNoise  # noqa: E402

MATCHED_ACCEL_SIGMA_RAD = math.radians(0.059)
"""The window measurement's roll error on other seeds (200-215, 704 windows: rms 0.059 deg, also after dividing by
each window's norm-deviation inflation, mean 1.003), measured at the window end against the true instantaneous
roll."""
MATCHED_NHC = NhcUpdate(sigma_m_s=0.005, accel_noise_m_s2_rthz=0.05 / math.sqrt(200.0), accel_bias_sigma0_m_s2=0.001,
                        accel_bias_rw_m_s2_rts=0.0)
"""The non-holonomic constraint matched to ``synthetic_scenario``: no lateral translation (its true body-frame lateral
velocity is ``u sin(pitch) sin(roll)``, under 1e-3 m/s; 0.005 also covers the Euler step's gravity at the step start)
and its accelerometer's white noise (0.05 m/s^2 per sample at 200 Hz) without a bias (prior 0.001 m/s^2, no random
walk). The defaults (0.05 m/s, 0.02, bias prior 0.04 m/s^2) are for a real chassis' lateral vibration and an
uncalibrated part: here they are conservative (NEES 0.76, below the bound; matched 1.46, NIS 0.95 either way; with
the constraint off 1.42 and 1.07)."""
MATCHED_CFG = EstimatorConfig(imu=ImuNoise(gyro_noise_rad_s_rthz=0.002, gyro_bias_sigma0_rad_s=math.radians(0.25)),
                              accel=AccelUpdate(sigma_rad=MATCHED_ACCEL_SIGMA_RAD), nhc=MATCHED_NHC,
                              attitude_process_rad_s_rthz=0.0)  # imufusion untuned: 3.3 deg on trial 07 (data README)


def _truth_errors(sc, series, every: int = 200) -> tuple[float, float, float]:  # type: ignore[no-untyped-def]
    """(floor mean, estimator mean, estimator max) of |roll error| in deg at 1 Hz 'inclinometer' points."""
    tt = sc.imu.t_ns[2 * every::every]
    truth = sc.roll_rad[2 * every::every]
    floor = np.degrees(np.abs(sc.roll_inst_rad[2 * every::every] - truth))
    e = np.degrees(np.abs(interp_at(series.t_ns, series.roll_rad, tt) - truth))
    return float(floor.mean()), float(np.nanmean(e)), float(np.nanmax(e))


@pytest.mark.parametrize("window", ["hann", "boxcar"])
def test_shell_equals_pure_functions(window: str) -> None:
    """IMU + one (delayed) vision measurement, no accelerometer, no vibration model: every output of the
    streaming shell equals ekf.predict / models.vision_roll / ekf.update called by hand on block-mean rates,
    after the levelling's (Hann-weighted or plain) mean by hand."""
    from fusion.conventions import roll_pitch_from_accel
    from fusion.estimator import initial_state

    cfg = EstimatorConfig(accel=AccelUpdate(enabled=False), vibration=Vibration(enabled=False),
                          vision=VisionUpdate(use_pitch=True),
                          # (the turn variance of a levelling without odometry is tested in test_fusion_levelling)
                          timing=dataclasses.replace(EstimatorConfig().timing, levelling_window=window,
                                                     levelling_speed_bound_m_s=0.0))
    sc = synthetic_scenario(seed=3, duration_s=4.0)
    t, g, a = sc.imu.t_ns, sc.imu.gyro_rad_s, sc.imu.accel_m_s2
    est = Estimator(cfg)
    outs = []
    i_meas = 600  # sample 600 ends a filter step; the measurement is fed after it, stamped at that step
    for i in range(len(t)):
        st = est.feed_imu(int(t[i]), g[i].tolist(), a[i].tolist())
        if st is not None:
            outs.append(st)
        if i == i_meas:
            assert outs[-1].t_ns == int(t[i_meas])
            assert est.feed_roll(dataclasses.replace(sc.rolls[0], t_ns=int(t[i_meas])))
    # by hand: levelling over init_s (moved to the window end with the gyro), then 4 samples per 20 ms step
    n0 = int(round(cfg.timing.init_s * 200)) + 1
    w = np.sin(np.pi * (t[:n0] - t[0]) * 1e-9 / cfg.timing.init_s) ** 2 if window == "hann" else np.ones(n0)
    r0, p0 = roll_pitch_from_accel((w[:, None] * a[:n0]).sum(axis=0) / w.sum())
    th = np.cumsum(np.vstack([[0.0, 0.0, 0.0], g[1:n0] * 0.005]), axis=0)
    mp, mq, mr = th[-1] - (w @ th) / w.sum()  # the body rates' move to the window's end, as Euler rates:
    r0, p0 = (r0 + mp + math.tan(p0) * (math.sin(r0) * mq + math.cos(r0) * mr),
              p0 + math.cos(r0) * mq - math.sin(r0) * mr)
    x, P = initial_state(r0, p0, cfg)
    assert outs[0].flags & FLAG_INITIALISING
    assert outs[0].roll_inst_rad == pytest.approx(r0, abs=SHELL_TOL)
    i = n0 - 1
    for k in range(1, len(outs)):
        j = i + 4
        # the step's rotation vector: sum of the increments + 1/2 sum of (sum so far) x (increment)
        inc = g[i + 1:j + 1] * np.diff(t[i:j + 1])[:, None] * 1e-9
        before = np.vstack([np.zeros(3), np.cumsum(inc, axis=0)[:-1]])
        theta = inc.sum(axis=0) + 0.5 * np.cross(before, inc).sum(axis=0)
        dt = (t[j] - t[i]) * 1e-9
        x, P, _ = ekf.predict(x, P, tuple(theta / dt), dt, cfg)
        if j == i_meas:
            z, zp = sc.rolls[0].roll_rad, sc.rolls[0].pitch_rad
            x = x.copy()
            P = P.copy()
            x[models.C] = z - x[models.ROLL]
            x[models.CP] = zp - x[models.PITCH]
            for c in (models.C, models.CP):
                P[c, :] = 0.0
                P[:, c] = 0.0
                P[c, c] = cfg.vision.offset_sigma0_rad**2
            R = np.array([[max(sc.rolls[0].var_rad2, cfg.vision.sigma_min_rad**2)]])
            y, H = models.vision_roll(x, z)
            x, P, _ = ekf.update(x, P, y, H, R)
            y, H = models.vision_pitch(x, zp)
            x, P, _ = ekf.update(x, P, y, H, R)
        i = j
        if j <= i_meas:  # causal outputs up to the measurement's step were emitted before it arrived
            continue
        o = outs[k]
        assert o.t_ns == int(t[j])
        assert o.roll_inst_rad == pytest.approx(float(x[models.ROLL]), abs=SHELL_TOL)
        assert o.pitch_inst_rad == pytest.approx(float(x[models.PITCH]), abs=SHELL_TOL)
        assert o.sigma_roll_inst_rad == pytest.approx(math.sqrt(P[models.ROLL, models.ROLL]), abs=SHELL_TOL)
        assert np.allclose(o.gyro_bias_rad_s, x[models.BX:models.BZ + 1], atol=SHELL_TOL, rtol=0)
    snap = est.state
    assert snap.roll_inst_rad == pytest.approx(float(x[models.ROLL]), abs=SHELL_TOL)
    assert est.counters.vision_delayed == 1 and est.counters.vision_fused == 1


# levelling of a noise-free rocking IMU on a mast, compensated: measured 0.021 deg with the plain mean (what is left
# is the gyro integral's sample-and-hold at 200 Hz in the move to the window's end, not the lever arm), 0.005 deg
# with the Hann window
LEVER_LEVEL_TOL_DEG = 0.05
LEVER_EFFECT_MIN_DEG = {"boxcar": 0.3, "hann": 0.1}  # ... the same window's error without the lever arm (measured
# 0.60 deg with the plain mean; 0.15 deg with the Hann window, whose side lobes pass less of the 2.2 Hz rocking)


def _rocking_imu(r_m: np.ndarray, duration_s: float = 1.5) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Noise-free IMU at ``r_m`` on a body rocking in roll about its origin (2 deg + 0.3 deg at 2.2 Hz, a chassis
    mode): stamps, gyro, specific force at the IMU (gravity + tangential + centripetal), true roll."""
    t_s = np.arange(0.0, duration_s, 0.005)
    w = 2 * math.pi * 2.2
    amp = math.radians(0.3)
    roll = math.radians(2.0) + amp * np.sin(w * t_s + 0.7)
    rate = amp * w * np.cos(w * t_s + 0.7)
    acc = -amp * w * w * np.sin(w * t_s + 0.7)
    gyro = np.column_stack([rate, np.zeros_like(t_s), np.zeros_like(t_s)])
    f = np.array([9.80665 * gravity_dir_body(float(r), 0.0) for r in roll])
    f += np.cross(np.column_stack([acc, 0 * acc, 0 * acc]), r_m)
    f += np.cross(gyro, np.cross(gyro, r_m))
    return (t_s * 1e9).astype(np.int64) + 10**18, gyro, f, roll


@pytest.mark.parametrize("window", ["hann", "boxcar"])
def test_levelling_compensates_the_lever_arm(window: str) -> None:
    """The accelerometer on a 1.2 m mast of a rocking chassis sees the tangential acceleration of the roll
    oscillation; its (weighted) mean over the levelling window is the weighted sum of the rate changes over the
    weighted time (plain mean: (rate at the end - rate at the start) / window) x lever arm, which the levelling
    removes (as the accelerometer windows do)."""
    r_m = np.array([0.0, 0.0, 1.2])
    t, g, f, roll = _rocking_imu(r_m)
    errs = {}
    cfg = EstimatorConfig(timing=dataclasses.replace(EstimatorConfig().timing, levelling_window=window))
    for name, lever in (("with", r_m), ("without", None)):
        est = Estimator(cfg, p_imu_in_body_m=lever, use_vision=False)
        for i in range(len(t)):
            st = est.feed_imu(int(t[i]), g[i].tolist(), f[i].tolist())
            if st is not None and st.flags & FLAG_INITIALISING:
                errs[name] = math.degrees(st.roll_inst_rad - roll[i])
                break
    assert abs(errs["with"]) < LEVER_LEVEL_TOL_DEG
    assert abs(errs["without"]) > LEVER_EFFECT_MIN_DEG[window]  # the compensation matters on this motion


# levelling of a level-mounted IMU on a chassis swaying sideways (3 mm at 2.5 Hz, a chassis mode), worst of three
# phases: measured 0.547 deg with the plain mean, 0.105 deg with the Hann window (its side lobe at 2.5 cycles per
# window is 0.024 against the sinc's 0.127; at 1.5 Hz it would be 0.17 against 0.21: little gain there)
SWAY_HANN_TOL_DEG = 0.15
SWAY_HANN_GAIN = 0.3  # Hann's error at most this fraction of the plain mean's


def test_hann_levelling_rejects_a_lateral_chassis_sway() -> None:
    """The seed paper names the machine's vibration as its main error; at start-up a chassis mode's lateral
    acceleration, averaged over the one-second levelling, tilts the first attitude. The Hann-weighted levelling
    (``timing.levelling_window``) passes a 2.5 Hz sway's mean acceleration at a fifth of the plain mean's."""
    t_s = np.arange(0.0, 1.5, 0.005)
    t = (t_s * 1e9).astype(np.int64) + 10**18
    roll = math.radians(2.0)
    w = 2 * math.pi * 2.5
    worst = {}
    for window in ("boxcar", "hann"):
        cfg = EstimatorConfig(timing=dataclasses.replace(EstimatorConfig().timing, levelling_window=window))
        errs = []
        for phase in (0.0, 0.7, 1.9):
            f = np.tile(9.80665 * gravity_dir_body(roll, 0.0), (len(t_s), 1))
            f[:, 1] += -0.003 * w * w * np.sin(w * t_s + phase)  # the sway's lateral acceleration
            est = Estimator(cfg, use_vision=False)
            for i in range(len(t)):
                st = est.feed_imu(int(t[i]), [0.0, 0.0, 0.0], f[i].tolist())
                if st is not None and st.flags & FLAG_INITIALISING:
                    errs.append(abs(math.degrees(st.roll_inst_rad - roll)))
                    break
        worst[window] = max(errs)
    assert worst["hann"] < SWAY_HANN_TOL_DEG
    assert worst["hann"] < SWAY_HANN_GAIN * worst["boxcar"]


def test_levelling_without_a_sample_inside_its_window_is_the_plain_mean() -> None:
    """A levelling shorter than the sample interval has only its first sample and one past its end (both weight 0
    in the Hann window): it falls back to the plain mean, a finite attitude, no division by a zero weight."""
    roll = math.radians(3.0)
    f = (9.80665 * gravity_dir_body(roll, 0.0)).tolist()
    cfg = EstimatorConfig(timing=dataclasses.replace(EstimatorConfig().timing, init_s=0.003))
    est = Estimator(cfg, use_vision=False, p_imu_in_body_m=np.array([0.0, 0.0, 1.2]))
    assert est.feed_imu(10**18, [0.0, 0.0, 0.0], f) is None
    st = est.feed_imu(10**18 + 5_000_000, [0.0, 0.0, 0.0], f)
    assert st is not None and st.flags & FLAG_INITIALISING
    assert st.roll_inst_rad == pytest.approx(roll, abs=1e-12)


def test_gaps_and_backwards_stamps_during_the_levelling() -> None:
    """During the start-up levelling a backwards stamp is dropped and flagged as after it, and a gap starts the
    levelling again (the rotation across it is unknown): the first output comes init_s after the gap, flagged."""
    roll = math.radians(2.0)
    f = (9.80665 * gravity_dir_body(roll, 0.0)).tolist()
    g = [0.01, 0.0, 0.0]  # a rate the gap would have hidden
    t0 = 10**18
    est = Estimator(EstimatorConfig(), use_vision=False)
    for i in range(40):  # 0.2 s at 200 Hz
        assert est.feed_imu(t0 + i * 5_000_000, g, f) is None
    assert est.feed_imu(t0 + 10 * 5_000_000, g, f) is None  # backwards: dropped
    assert est.counters.imu_backwards == 1
    t_gap = t0 + 39 * 5_000_000 + 500_000_000  # 0.5 s without samples
    first = None
    for i in range(400):
        st = est.feed_imu(t_gap + i * 5_000_000, g, f)
        if st is not None:
            first = st
            break
    assert first is not None and first.flags & FLAG_INITIALISING
    assert first.flags & FLAG_GAP and first.flags & FLAG_INPUT_REJECTED
    assert est.counters.gaps == 1
    assert first.t_ns - t_gap == int(EstimatorConfig().timing.init_s * 1e9)  # levelled from the sample after the gap
    assert math.isfinite(first.roll_rad)


BRIDGE_TOL_RAD = 1e-12  # rounding only


def test_nan_inf_out_of_range_samples_rejected_and_counted() -> None:
    sc = synthetic_scenario(seed=4, duration_s=6.0)
    t, g, a = sc.imu.t_ns, sc.imu.gyro_rad_s.copy(), sc.imu.accel_m_s2.copy()
    bad = np.zeros(len(t), bool)
    bad[[300, 301, 777, 900]] = True
    g_bad, a_bad = g.copy(), a.copy()
    g_bad[300] = [np.nan, 0, 0]
    a_bad[301] = [0, np.inf, 0]
    g_bad[777] = [100.0, 0, 0]  # 5700 deg/s: out of range
    a_bad[900] = [0, 0, 1e4]
    # a rejected sample is stood in for by the line between its accepted neighbours (Estimator._bridge): the
    # same outputs as the stream with those samples interpolated, and closer to the original stream's than
    # the stream without them (sample 300 ends a filter step: removing it would move the step's end)
    g_lin, a_lin = g.copy(), a.copy()
    for j in range(3):
        g_lin[bad, j] = np.interp(t[bad], t[~bad], g[~bad, j])
        a_lin[bad, j] = np.interp(t[bad], t[~bad], a[~bad, j])
    clean, e1 = run_filter(ImuArrays(t, g_lin, a_lin), sc.rolls, latency_s=0.0)
    dirty, e2 = run_filter(ImuArrays(t, g_bad, a_bad), sc.rolls, latency_s=0.0)
    c = e2.counters
    assert c.imu_nonfinite == 2 and c.imu_out_of_range == 2
    assert any(s.flags & FLAG_INPUT_REJECTED for s in dirty)
    assert len(clean) == len(dirty)
    for s1, s2 in zip(clean, dirty, strict=True):  # (np.interp rounds differently from the estimator's line)
        assert abs(s1.roll_rad - s2.roll_rad) <= BRIDGE_TOL_RAD
        assert math.isfinite(s2.roll_rad) and math.isfinite(s2.sigma_roll_rad)
    orig, _ = run_filter(sc.imu, sc.rolls, latency_s=0.0)
    removed, _ = run_filter(ImuArrays(t[~bad], g[~bad], a[~bad]), sc.rolls, latency_s=0.0)
    roll = lambda out: np.array([s.roll_rad for s in out])  # noqa: E731
    assert np.abs(roll(dirty) - roll(orig)).max() < np.abs(roll(removed) - roll(orig)).max()


def test_bridge_starts_at_the_sample_in_use() -> None:
    """The stand-in line starts at the sample the filter last used: not at a dropped backwards sample (its value is
    not part of the stream), and also right after a re-initialisation (the first sample after a long gap)."""
    sc = synthetic_scenario(seed=4, duration_s=6.0)
    t, g, a = sc.imu.t_ns, sc.imu.gyro_rad_s, sc.imu.accel_m_s2
    i, j = 600, 1000  # sample i rejected after a backwards one; sample j + 1 rejected after a reset at j
    g_lin, a_lin = g.copy(), a.copy()
    for k in (i, j + 1):
        g_lin[k], a_lin[k] = 0.5 * (g[k - 1] + g[k + 1]), 0.5 * (a[k - 1] + a[k + 1])
    t_jump = t.copy()
    t_jump[j:] += 6 * 10**9  # > timing.reset_gap_s: re-initialise at sample j
    ref, e_ref = run_filter(ImuArrays(t_jump, g_lin, a_lin), sc.rolls, latency_s=0.0, use_vision=False)
    idx = [*range(i), i - 50, *range(i, len(t))]  # a backwards stamp before sample i ...
    g_bad, a_bad = g[idx], a[idx]
    g_bad[i] = [1.0, -1.0, 1.0]  # ... with a value far from its neighbours (dropped)
    g_bad[i + 1] = np.nan  # sample i
    g_bad[j + 2] = np.nan  # sample j + 1
    out, est = run_filter(ImuArrays(t_jump[idx], g_bad, a_bad), sc.rolls, latency_s=0.0, use_vision=False)
    assert est.counters.imu_backwards == 1 and est.counters.imu_nonfinite == 2 and est.counters.resets == 1
    assert e_ref.counters.resets == 1 and len(out) == len(ref)
    for s1, s2 in zip(ref, out, strict=True):
        assert abs(s1.roll_rad - s2.roll_rad) <= BRIDGE_TOL_RAD and abs(s1.pitch_rad - s2.pitch_rad) <= BRIDGE_TOL_RAD


def test_backwards_and_duplicate_stamps_dropped() -> None:
    sc = synthetic_scenario(seed=5, duration_s=5.0)
    t, g, a = sc.imu.t_ns, sc.imu.gyro_rad_s, sc.imu.accel_m_s2
    idx = list(range(len(t)))
    dirty = idx[:500] + [480, 499] + idx[500:]  # one backwards, one duplicate stamp
    ref, _ = run_filter(sc.imu, ())
    out, est = run_filter(ImuArrays(t[dirty], g[dirty], a[dirty]), ())
    assert est.counters.imu_backwards == 2
    assert [s.roll_rad for s in ref] == [s.roll_rad for s in out]


def test_clock_reset_reinitialises() -> None:
    cfg = EstimatorConfig()
    sc = synthetic_scenario(seed=5, duration_s=4.0)
    t, g, a = sc.imu.t_ns, sc.imu.gyro_rad_s, sc.imu.accel_m_s2
    t2 = np.concatenate([t, t - 10**9])  # the clock jumps back by 3 s and runs on
    _, est = run_filter(ImuArrays(t2, np.vstack([g, g]), np.vstack([a, a])), (), cfg=cfg)
    assert est.counters.resets == 1
    assert est.counters.imu_backwards >= cfg.timing.backwards_reset_count


def test_gap_flagged_sigma_grows_and_filter_recovers() -> None:
    sc = synthetic_scenario(seed=6, duration_s=20.0)
    keep = np.ones(len(sc.imu.t_ns), bool)
    keep[2000:2300] = False  # 1.5 s without IMU: longer than timing.bridge_gap_s, not integrated
    imu = ImuArrays(sc.imu.t_ns[keep], sc.imu.gyro_rad_s[keep], sc.imu.accel_m_s2[keep])
    out, est = run_filter(imu, (), use_vision=False)  # (with vision the chain re-pins roll at once)
    assert est.counters.gaps == 1 and est.counters.resets == 0 and est.counters.gaps_bridged == 0
    i_gap = next(i for i, s in enumerate(out) if s.flags & FLAG_GAP)
    assert out[i_gap].sigma_roll_inst_rad > 3 * out[i_gap - 1].sigma_roll_inst_rad
    assert out[-1].sigma_roll_inst_rad < 0.5 * out[i_gap].sigma_roll_inst_rad  # the accelerometer brings it back
    fused, _ = run_filter(imu, sc.rolls)
    floor, err, _ = _truth_errors(sc, __import__("fusion.offline", fromlist=["states_series"]).states_series(
        "fused", fused))
    assert err < FLOOR_FACTOR * floor + FLOOR_ADD_DEG + GAP_EXTRA_DEG
    # long gap: re-initialised
    keep2 = np.ones(len(sc.imu.t_ns), bool)
    keep2[1000:2300] = False  # 6.5 s
    imu2 = ImuArrays(sc.imu.t_ns[keep2], sc.imu.gyro_rad_s[keep2], sc.imu.accel_m_s2[keep2])
    _, est2 = run_filter(imu2, sc.rolls)
    assert est2.counters.resets == 1


BRIDGE_GAP_S = 0.3
"""A short IMU dropout (a driver stall, a USB hiccup), bridged by default (``timing.bridge_gap_s``)."""
BRIDGE_EXTRA_DEG = 0.5
"""Max |roll| and |pitch| error over the 3 s after a bridged gap, at most this much above the same span without it."""
UNBRIDGED_EXCESS_DEG = 1.0
"""The same test with bridging off exceeds that by this much somewhere: the test tells the two apart."""


@functools.lru_cache(maxsize=1)
def _tractor_imu(duration_s: float = 45.0) -> tuple[ImuArrays, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                    np.ndarray]:
    """The simulator's tractor (seed 0, vibration 1; its engine and chassis vibration in the accelerometer, which
    ``synthetic_scenario`` does not have) as an IMU stream: arrays, truth t_ns, roll, pitch, IMU mount, lever arm."""
    from tools import simulator as sim

    cfg = sim.SimConfig(duration_s=duration_s, seed=0)
    t_s = np.arange(int(duration_s * cfg.imu_hz)) / cfg.imu_hz
    kin = sim.Trajectory(cfg).sample(t_s)
    g, a = sim.imu_measured(*sim.imu_true(cfg, kin), sim.draw_imu_errors(cfg, len(t_s)))
    R_bi, r = sim.imu_mount(cfg)
    t_ns = (np.round(t_s * 1e9) + 1_000_000_000).astype(np.int64)
    return ImuArrays(t_ns, g, a), t_ns, kin.roll_rad, kin.pitch_rad, R_bi, r


def _max_error_after_deg(out, t_ns, roll, pitch, t0_ns: int) -> float:  # type: ignore[no-untyped-def]
    """Max |roll| or |pitch| error (deg) of the outputs in [t0, t0 + 3 s), against the vibration-free truth."""
    sel = [s for s in out if t0_ns <= s.t_ns < t0_ns + 3_000_000_000]
    tt = np.array([s.t_ns for s in sel])
    er = np.array([s.roll_rad for s in sel]) - np.interp(tt, t_ns, roll)
    ep = np.array([s.pitch_rad for s in sel]) - np.interp(tt, t_ns, pitch)
    return float(np.degrees(max(np.abs(er).max(), np.abs(ep).max())))


def test_a_short_imu_gap_is_bridged_and_the_estimate_comes_out_where_it_went_in() -> None:
    """The reviewer's finding: a 0.3 s gap used to inflate roll/pitch by 10 deg/s x 0.3 s = 3 deg of sigma, and the
    next vibration-contaminated accelerometer window moved the attitude by 1.2-1.9 deg (roll) and up to 2.5 deg
    (pitch). Bridged, the IMU-only filter (no camera, no odometry) comes out of the gap about where it went in."""
    imu, t_ns, roll, pitch, R_bi, r = _tractor_imu()
    ref, _ = run_filter(imu, (), use_vision=False, R_body_from_imu=R_bi, p_imu_in_body_m=r)
    off = dataclasses.replace(EstimatorConfig(), timing=dataclasses.replace(EstimatorConfig().timing,
                                                                            bridge_gap_s=0.0))
    n_gap = int(round(BRIDGE_GAP_S / ((t_ns[1] - t_ns[0]) * 1e-9)))
    excess = []
    for t_gap_s in (20.0, 30.0, 40.0):
        i0 = int(np.searchsorted(t_ns, t_ns[0] + int(t_gap_s * 1e9)))
        keep = np.ones(len(t_ns), bool)
        keep[i0:i0 + n_gap] = False
        gapped = ImuArrays(imu.t_ns[keep], imu.gyro_rad_s[keep], imu.accel_m_s2[keep])
        out, est = run_filter(gapped, (), use_vision=False, R_body_from_imu=R_bi, p_imu_in_body_m=r)
        c = est.counters
        assert (c.gaps, c.gaps_bridged, c.resets) == (1, 1, 0)
        assert c.imu_accepted == len(gapped.t_ns)  # the stand-ins are not counted as samples
        t_end = int(t_ns[i0 + n_gap])
        flagged = [s for s in out if s.flags & FLAG_GAP]
        assert len(flagged) == 1 and t_end <= flagged[0].t_ns <= t_end + 20_000_000
        before = [s for s in out if s.t_ns < t_ns[i0]][-1]
        assert flagged[0].sigma_roll_inst_rad > before.sigma_roll_inst_rad  # what the stand-ins may miss
        base = _max_error_after_deg(ref, t_ns, roll, pitch, t_end)
        assert _max_error_after_deg(out, t_ns, roll, pitch, t_end) <= base + BRIDGE_EXTRA_DEG, t_gap_s
        unbridged, est_off = run_filter(gapped, (), cfg=off, use_vision=False, R_body_from_imu=R_bi,
                                        p_imu_in_body_m=r)
        assert est_off.counters.gaps_bridged == 0
        excess.append(_max_error_after_deg(unbridged, t_ns, roll, pitch, t_end) - base)
    assert max(excess) > BRIDGE_EXTRA_DEG + UNBRIDGED_EXCESS_DEG


BRIDGE_EARLY_TOL_DEG = 0.1
"""Roll error after a bridged gap in a steady 10 deg/s roll, right after the levelling (noise-free)."""


@pytest.mark.parametrize("gap_at_s", [1.05, 1.3, 4.0])
def test_a_gap_right_after_the_levelling_is_bridged_with_the_rates_seen_so_far(gap_at_s: float) -> None:
    """A review's case: the running rate means start at 0 at every (re)start, so a 0.5 s gap just after the levelling
    (it ends at 1.0 s) in a steady 10 deg/s roll came out 4.8 deg off at 1.7 deg of sigma. Their bias corrected for
    their short history, the stand-ins carry the roll rate from the first steps on."""
    from fusion.conventions import gravity_dir_body

    w, hz = math.radians(10.0), 200
    est = Estimator(EstimatorConfig(), use_vision=False)
    out = []
    for i in range(int(6 * hz)):
        t = i / hz
        if gap_at_s <= t < gap_at_s + 0.5:
            continue
        roll = math.radians(-10.0) + w * t
        st = est.feed_imu(1_000_000_000 + i * 5_000_000, (w, 0.0, 0.0), tuple(9.80665 * gravity_dir_body(roll, 0.0)))
        if st is not None:
            out.append(st)
    after = next(s for s in out if s.flags & FLAG_GAP)
    t_after = (after.t_ns - 1_000_000_000) * 1e-9
    assert est.counters.gaps_bridged == 1 and t_after > gap_at_s + 0.5 - 1e-6
    assert abs(math.degrees(after.roll_rad - (math.radians(-10.0) + w * t_after))) < BRIDGE_EARLY_TOL_DEG


def test_a_near_duplicate_stamp_before_a_gap_does_not_multiply_the_stand_ins() -> None:
    """A review's case: the stand-ins were spaced at the last sample interval, so a stamp 10 ns after the previous one
    (a batching driver) before a 0.5 s gap asked for 5e7 stand-ins (54 s for one call). They are spaced at least a
    tenth of a filter step apart: the gap adds the filter steps it spans, no more."""
    est = Estimator(EstimatorConfig())
    t, g, a = 1_000_000_000, (0.0, 0.0, 0.0), (0.0, 0.0, 9.80665)
    for _ in range(400):
        t += 5_000_000
        est.feed_imu(t, g, a)
    t += 10
    est.feed_imu(t, g, a)
    steps = est.counters.steps
    t += 500_000_000
    est.feed_imu(t, g, a)
    assert est.counters.gaps_bridged == 1
    assert est.counters.steps - steps <= round(0.5 / EstimatorConfig().timing.filter_period_s) + 1


def test_a_bridged_gap_keeps_a_vision_frame_captured_in_it() -> None:
    """A frame captured inside a bridged gap is fused at its capture time (a gap that is not bridged has no
    attitude there: such a frame is rejected as stale)."""
    sc = synthetic_scenario(seed=8, duration_s=12.0)
    keep = np.ones(len(sc.imu.t_ns), bool)
    i0 = 1400
    keep[i0:i0 + 80] = False  # 0.4 s
    imu = ImuArrays(sc.imu.t_ns[keep], sc.imu.gyro_rad_s[keep], sc.imu.accel_m_s2[keep])
    inside = [m for m in sc.rolls if sc.imu.t_ns[i0] < m.t_ns < sc.imu.t_ns[i0 + 80] - 100_000_000]
    assert inside
    _, est_ref = run_filter(sc.imu, sc.rolls)  # no gap (its stale frames: before the first step, in the levelling)
    _, est = run_filter(imu, sc.rolls)
    off = dataclasses.replace(EstimatorConfig(), timing=dataclasses.replace(EstimatorConfig().timing,
                                                                            bridge_gap_s=0.0))
    _, est_off = run_filter(imu, sc.rolls, cfg=off)
    ref = est_ref.counters
    assert (est.counters.vision_rejected_stale, est.counters.vision_fused) == (ref.vision_rejected_stale,
                                                                                ref.vision_fused)
    assert est_off.counters.vision_rejected_stale >= ref.vision_rejected_stale + len(inside)
    assert est_off.counters.vision_fused <= ref.vision_fused - len(inside)


CLIP_TOL_DEG = 0.1
"""Mean |roll error| of a clipping accelerometer, at most this much above the same IMU unclipped."""
CLIP_BIAS_MIN_DEG = 0.3
"""The same with clipping ignored (``accel_clip_m_s2 = inf``) is at least this much worse: the test tells them apart."""


def _heaved_imu(heave_m_s2: float, lateral_m_s2: float, *, duration_s: float = 30.0, rate_hz: float = 400.0,
                seed: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """A still IMU at 5 deg of roll under engine vibration (heave at 27 Hz along z, lateral at 31 Hz along y), MEMS
    noise and gyro bias (the reviewer's repro): t_ns, gyro, accel (unclipped), true roll."""
    rng = np.random.default_rng(seed)
    g, roll = 9.80665, math.radians(5.0)
    n = int(duration_s * rate_hz)
    t = np.arange(n) / rate_hz
    acc = np.column_stack([np.zeros(n), np.full(n, g * math.sin(roll)), np.full(n, g * math.cos(roll))])
    acc[:, 2] += heave_m_s2 * np.sin(2 * math.pi * 27 * t)
    acc[:, 1] += lateral_m_s2 * np.sin(2 * math.pi * 31 * t + 0.4)
    acc += 1.5e-3 * math.sqrt(rate_hz) * rng.standard_normal((n, 3))
    gyr = 2.4e-4 * math.sqrt(rate_hz) * rng.standard_normal((n, 3)) + np.radians([0.3, -0.2, 0.2])
    return (np.arange(n) * int(1e9 / rate_hz) + 1_000_000_000).astype(np.int64), gyr, acc, roll


def _mean_roll_error_deg(t_ns, gyr, acc, roll, cfg=None):  # type: ignore[no-untyped-def]
    out, est = run_filter(ImuArrays(t_ns, gyr, acc), (), cfg=cfg, use_vision=False)
    return float(np.degrees(np.mean([abs(s.roll_rad - roll) for s in out if not s.initialising]))), est


@pytest.mark.parametrize("heave_m_s2", [15.0, 30.0])
def test_a_clipping_accelerometer_is_found_and_its_clipped_axis_restored(heave_m_s2: float) -> None:
    """A +-2 g part under engine heave clips the peaks on z and biases the window means (the reviewer's finding: +0.5
    deg of roll at 15 m/s^2, no warning). The clip level is found in the data, and each window's clipped axis is
    restored from gravity's norm; a configured full scale does the same."""
    t_ns, gyr, acc, roll = _heaved_imu(heave_m_s2, 0.3 * 15.0)
    two_g = 2 * 9.80665
    clipped = np.clip(acc, -two_g, two_g)
    assert np.mean(np.abs(acc[:, 2]) > two_g) > 0.2
    whole, _ = _mean_roll_error_deg(t_ns, gyr, acc, roll)
    found, est = _mean_roll_error_deg(t_ns, gyr, clipped, roll)
    c = est.counters
    assert c.accel_clipped == int(np.sum(np.abs(clipped[:, 2]) >= 0.999 * two_g)) - 2  # from the 3rd sample on
    assert est.accel_clip_levels_m_s2[2] == pytest.approx(two_g) and est.accel_clip_levels_m_s2[:2] == (0.0, 0.0)
    assert c.accel_clipped_windows > 0.9 * c.accel_fused and c.accel_rejected_clipped == 0
    assert found <= whole + CLIP_TOL_DEG
    imu = EstimatorConfig().imu
    given, _ = _mean_roll_error_deg(t_ns, gyr, clipped, roll,
                                    EstimatorConfig(imu=dataclasses.replace(imu, accel_clip_m_s2=two_g)))
    assert given <= whole + CLIP_TOL_DEG
    ignored, est_off = _mean_roll_error_deg(t_ns, gyr, clipped, roll,
                                            EstimatorConfig(imu=dataclasses.replace(imu, accel_clip_m_s2=math.inf)))
    assert est_off.counters.accel_clipped == 0
    assert ignored >= whole + CLIP_BIAS_MIN_DEG


def test_a_gap_between_clipped_samples_counts_only_the_real_ones() -> None:
    """A review's case: the stand-ins of a bridged gap between two clipped samples were counted as clipped (121 of
    them), and the sample that ends the gap twice. Only the samples fed are looked at, once each."""
    t_ns, gyr, acc, roll = _heaved_imu(15.0, 4.5, duration_s=15.0)
    two_g = 2 * 9.80665
    acc = np.clip(acc, -two_g, two_g)
    at = np.abs(acc[:, 2]) >= 0.999 * two_g
    n_gap = 120  # 0.3 s at 400 Hz
    i0 = next(i for i in range(4000, len(t_ns)) if at[i - 1] and at[i + n_gap] and acc[i - 1, 2] > 0)
    keep = np.ones(len(t_ns), bool)
    keep[i0:i0 + n_gap] = False
    _, est = run_filter(ImuArrays(t_ns[keep], gyr[keep], acc[keep]), (), use_vision=False)
    c = est.counters
    assert c.gaps_bridged == 1 and c.imu_accepted == int(keep.sum())
    assert c.accel_clipped == int(np.sum(at[keep])) - 2  # every real sample at the level from the 3rd (found) on


def test_a_levelling_clipped_on_two_axes_says_so_in_its_sigma() -> None:
    """Two clipped axes leave the levelled tilt unknown (a review's case: 1.7 deg off at a sigma of 1.3 deg): the
    levelling is counted as not restored and its roll/pitch sigma grows by CLIP_LEVELLING_SIGMA_RAD."""
    from fusion.estimator import CLIP_LEVELLING_SIGMA_RAD

    t_ns, gyr, acc, roll = _heaved_imu(15.0, 25.0, duration_s=3.0)
    two_g = 2 * 9.80665
    out, est = run_filter(ImuArrays(t_ns, gyr, np.clip(acc, -two_g, two_g)), (), use_vision=False)
    first = next(s for s in out if not s.initialising)
    assert first.sigma_roll_rad > CLIP_LEVELLING_SIGMA_RAD
    assert abs(first.roll_rad - roll) < 2 * first.sigma_roll_rad
    c = est.counters
    assert c.accel_rejected_clipped == c.accel_clipped_windows  # the levelling and every window after it


def test_an_unclipped_strong_vibration_is_not_taken_for_clipping() -> None:
    """The same heave (30 m/s^2, 3 g peaks) on a +-16 g part: its largest values do not pile up, no clip level."""
    t_ns, gyr, acc, roll = _heaved_imu(30.0, 4.5, duration_s=10.0)
    _, est = _mean_roll_error_deg(t_ns, gyr, acc, roll)
    assert est.counters.accel_clipped == 0 and est.accel_clip_levels_m_s2 == (0.0, 0.0, 0.0)


def test_windows_clipped_on_two_axes_are_not_fused() -> None:
    """Two clipped axes leave one equation (the norm) for two unknowns: those windows are rejected and counted."""
    t_ns, gyr, acc, roll = _heaved_imu(15.0, 25.0, duration_s=10.0)
    two_g = 2 * 9.80665
    _, est = _mean_roll_error_deg(t_ns, gyr, np.clip(acc, -two_g, two_g), roll)
    c = est.counters
    assert est.accel_clip_levels_m_s2[1:] == (pytest.approx(two_g), pytest.approx(two_g))
    assert c.accel_rejected_clipped > 0.5 * c.accel_clipped_windows > 0


def test_vision_failures_and_invalid_measurements_never_fused() -> None:
    sc = synthetic_scenario(seed=7, duration_s=8.0)
    rolls = list(sc.rolls)
    rolls[10] = dataclasses.replace(rolls[10], ok=False, roll_rad=math.nan, reason="too few inliers")
    rolls[11] = dataclasses.replace(rolls[11], roll_rad=math.inf)
    rolls[12] = dataclasses.replace(rolls[12], roll_rad=rolls[12].roll_rad + math.radians(5))  # outlier
    out, est = run_filter(sc.imu, rolls)
    c = est.counters
    assert c.vision_failed == 1 and c.vision_rejected_invalid == 1 and c.vision_rejected_gate >= 1
    assert all(math.isfinite(s.roll_rad) for s in out)


def test_fused_and_smoothed_meet_goals_on_synthetic_logs() -> None:
    """Issue goals on seeded synthetic recordings (vibration 0.5-1.5x, camera 2-10 Hz, one headland turn)."""
    cases = [dict(seed=11, vibration=1.0, camera_hz=5.0), dict(seed=12, vibration=1.5, camera_hz=2.0),
             dict(seed=13, vibration=0.5, camera_hz=10.0, headland_turn=True)]
    for case in cases:
        sc = synthetic_scenario(duration_s=40.0, **case)  # type: ignore[arg-type]
        res = run_all(sc.imu, sc.rolls, odom=sc.odom, cfg=SYNTH_CFG)
        floor, fused_mean, _ = _truth_errors(sc, res.series["fused"])
        _, smoothed_mean, _ = _truth_errors(sc, res.series["smoothed"])
        assert fused_mean <= FLOOR_FACTOR * floor + FLOOR_ADD_DEG, (case, floor, fused_mean)
        assert smoothed_mean <= SMOOTHED_MAX_MEAN_DEG, (case, smoothed_mean)


def test_fusing_at_capture_time_beats_ignoring_the_delay() -> None:
    sc = synthetic_scenario(seed=21, duration_s=30.0, headland_turn=True)
    latency_s = 0.2
    at_capture, _ = run_filter(sc.imu, sc.rolls, odom=sc.odom, latency_s=latency_s)
    late = [dataclasses.replace(m, t_ns=m.t_ns + int(latency_s * 1e9)) for m in sc.rolls]
    ignored, _ = run_filter(sc.imu, late, odom=sc.odom, latency_s=0.0)

    def inst_err(states) -> float:  # type: ignore[no-untyped-def]
        ts = np.array([s.t_ns for s in states])
        est = np.array([s.roll_inst_rad for s in states])
        truth = interp_at(sc.imu.t_ns, sc.roll_inst_rad, ts)
        return float(np.degrees(np.nanmean(np.abs(est - truth)[200:])))

    assert inst_err(at_capture) < 0.8 * inst_err(ignored)


@functools.lru_cache(maxsize=1)
def _consistency_runs() -> tuple[list[float], list[float]]:
    """Monte Carlo over 16 seeds: roll+pitch NEES against the instantaneous truth at the end of each run, and the
    NIS of every vision update."""
    nees = []
    nis: list[float] = []
    for seed in range(16):
        sc = synthetic_scenario(seed=100 + seed, duration_s=10.0)
        out, est = run_filter(sc.imu, sc.rolls, odom=sc.odom, cfg=MATCHED_CFG)
        s = out[-1]
        tr = interp_at(sc.imu.t_ns, sc.roll_inst_rad, np.array([s.t_ns]))[0]
        tp = interp_at(sc.imu.t_ns, sc.pitch_inst_rad, np.array([s.t_ns]))[0]
        # roll and pitch errors (their correlation is negligible here: 2 dof as two independent 1-dof terms)
        nees.append((s.roll_inst_rad - tr) ** 2 / s.sigma_roll_inst_rad**2
                    + (s.pitch_inst_rad - tp) ** 2 / s.sigma_pitch_inst_rad**2)
        nis.extend(v for v in est.nis["vision"] if math.isfinite(v))
    return nees, nis


def test_nees_inside_chi2_bounds() -> None:
    """Mean NEES of the 16 runs inside its two-sided 95 % chi-square bounds."""
    nees, _ = _consistency_runs()
    runs = len(nees)
    lo, hi = chi2.ppf([0.025, 0.975], 2 * runs) / runs
    assert lo <= np.mean(nees) <= hi, np.mean(nees)


def test_vision_nis_inside_chi2_bounds() -> None:
    """Mean NIS of all vision updates inside its two-sided 95 % chi-square bounds."""
    _, nis = _consistency_runs()
    k = len(nis)
    lo, hi = chi2.ppf([(1 - NIS_CONFIDENCE) / 2, (1 + NIS_CONFIDENCE) / 2], k) / k
    assert lo <= np.mean(nis) <= hi, np.mean(nis)


def test_imu_estimator_on_real_broad_fast_translation() -> None:
    """Real MEMS IMU data with large linear accelerations (BROAD trial 16): inclination error of the imu
    estimator (tractor defaults, vibration model off: a handheld IMU) against optical motion capture over the
    movement phases; the accelerometer gating and down-weighting are what keep it bounded."""
    rmse, _ = _broad_inclination_rmse_deg("16_undisturbed_fast_translation_B.mat", "roll_rad")
    assert rmse < BROAD_TRANSLATION_INCLINATION_RMSE_DEG, rmse


def test_imu_estimator_on_real_broad_fast_rotation_through_pitch_90() -> None:
    """BROAD trial 07 (fast tumbling rotations, through pitch +-90 deg; used to raise LinAlgError): every output
    finite, and the instantaneous inclination error bounded (rotation-based propagation)."""
    rmse, out = _broad_inclination_rmse_deg("07_undisturbed_fast_rotation_B.mat", "roll_inst_rad")
    for s in out:
        assert all(math.isfinite(v) for v in (s.roll_rad, s.pitch_rad, s.roll_inst_rad, s.pitch_inst_rad,
                                              s.sigma_roll_rad, s.sigma_pitch_rad, s.yaw_rad, s.sigma_yaw_rad))
    assert rmse < BROAD_ROTATION_INCLINATION_RMSE_DEG, rmse


def test_imu_estimator_on_real_broad_fast_combined() -> None:
    """BROAD trial 21 (fast rotations and translations at once): the instantaneous inclination error of the
    defaults stays below VQF's (the low-pass path)."""
    rmse, out = _broad_inclination_rmse_deg("21_undisturbed_fast_combined.mat", "roll_inst_rad")
    assert rmse < BROAD_COMBINED_INCLINATION_RMSE_DEG, rmse
    assert out[-1].counters.accel_fused > 0


def _rotation_windows(seed: int, n: int = 12) -> list[tuple[tuple[float, ...], float]]:
    """Random window rotations (row-major, previous <- current) built from rates with a bias, and T."""
    from fusion.estimator import _EYE9, _compose_exp

    rng = np.random.default_rng(seed)
    return [(_compose_exp(_EYE9, *(rng.normal(0.0, 1.0, 3) * 0.2)), 0.2) for _ in range(n)]


def _lp_run(bias_offset: np.ndarray, seed: int) -> list[tuple[tuple[float, float, float], tuple[float, ...]]]:
    """Both low-passes through windows whose rotation is propagated with ``bias + bias_offset``: the rotation of
    each window is exp((omega - b) T), so a bias offset db multiplies it by exp(-db T) (first order)."""
    from fusion.estimator import _ZERO9, _butterworth_coefficients, _butterworth_step, _compose_exp, _lp_stage

    bw = _butterworth_coefficients(3.0, 0.2)
    rng = np.random.default_rng(seed + 100)
    f0 = (0.3, -0.2, 9.8)
    lp = [(f0, _ZERO9), (tuple(v * (1 - bw[0]) for v in f0), _ZERO9), (tuple(v * (bw[2] - bw[4]) for v in f0), _ZERO9),
          (f0, _ZERO9)]
    for R, T in _rotation_windows(seed):
        Rb = _compose_exp(R, *(-bias_offset * T))
        f = tuple(rng.normal(0.0, 1.0, 3) + np.array([0.0, 0.0, 9.8]))
        L1, D1, _ = _lp_stage(lp[0][0], lp[0][1], f, _ZERO9, Rb, 0.1, T, (0.0, 0.0, 0.0))
        lp = [(L1, D1), *_butterworth_step(lp[1:], f, Rb, T, (0.0, 0.0, 0.0), bw)]
    return lp


def test_lowpass_bias_sensitivity_matches_finite_differences() -> None:
    """The analytic d(low-passed vector)/d(gyro bias) of both low-passes (first order, Butterworth) equals the
    central difference of re-running them with a perturbed bias: the measurement Jacobian's bias columns
    have the right sign and size."""
    eps = 1e-6
    for seed in (0, 1):
        ref = _lp_run(np.zeros(3), seed)
        for j in range(3):
            db = np.zeros(3)
            db[j] = eps
            up, dn = _lp_run(db, seed), _lp_run(-db, seed)
            for k in (0, 3):  # first-order output, Butterworth output
                num = (np.array(up[k][0]) - np.array(dn[k][0])) / (2 * eps)
                ana = np.array(ref[k][1]).reshape(3, 3)[:, j]
                np.testing.assert_allclose(ana, num, rtol=LP_JACOBIAN_RTOL, atol=LP_JACOBIAN_RTOL * np.abs(num).max())


def test_butterworth_unity_gain_and_inflation() -> None:
    """The Butterworth low-pass passes a constant unchanged, and the correlation inflation used for it,
    1 / (2 ENBW T), equals 1 / sum of its squared impulse-response weights."""
    from fusion.estimator import _BW_ENBW, _butterworth_coefficients

    for tau in (1.0, 3.0):
        b0, b1, b2, a1, a2 = _butterworth_coefficients(tau, 0.2)
        assert (b0 + b1 + b2) / (1 + a1 + a2) == pytest.approx(1.0, abs=1e-12)
        s1 = s2 = acc = 0.0
        for i in range(20000):
            x = 1.0 if i == 0 else 0.0
            y = b0 * x + s1
            s1, s2 = b1 * x - a1 * y + s2, b2 * x - a2 * y
            acc += y * y
        fc = math.sqrt(2.0) / (2 * math.pi * tau)
        assert 1.0 / (2 * _BW_ENBW * fc * 0.2) == pytest.approx(1.0 / acc, rel=0.02)


def test_lowpass_measurement_exact_for_a_turning_still_imu() -> None:
    """A noise-free IMU at a fixed place, still for 1.5 s, then turning at 200 deg/s about a tilted axis (no
    linear acceleration): the rotation within steps and windows is handled, so the low-pass path's measurement
    is the true tilt (second-order residual only), while the window path's turn gate rejects every window.
    Convention: accelerometer sample j is in the frame at the start of gyro sample j's interval. The low-pass
    measures once it has been filled for one time constant after the start (before that, the window path)."""
    from scipy.spatial.transform import Rotation

    from fusion.conventions import GRAVITY_M_S2, roll_pitch_from_accel, tilt_error_rad

    hz = 400.0
    t = np.arange(int(hz * 9.0)) / hz
    t_ns = (t * 1e9).astype(np.int64)
    w = np.radians(200.0) * np.array([0.6, 0.0, 0.8])  # body rate, rad/s
    gyro = np.where((t >= 1.5)[:, None], w, 0.0)  # sample j: the rate over (t_j-1, t_j]
    u0 = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    up = Rotation.from_rotvec(-np.outer(np.clip(t - 1.5 + 1 / hz, 0, None), w)).apply(u0)  # world up, body frame
    acc = GRAVITY_M_S2 * np.vstack([up[:1], up[:-1]])  # in the frame at t_j-1
    results = {}
    for mode in ("always", "never"):
        cfg = EstimatorConfig(imu=ImuNoise(gyro_bias_sigma0_rad_s=1e-9, gyro_bias_rw_rad_s2_rthz=0.0),
                              accel=AccelUpdate(lowpass_mode=mode), vibration=Vibration(enabled=False))
        est = Estimator(cfg)
        err = []
        c_first = None  # counters when the first measurement in the turn was made
        for i in range(len(t)):
            st = est.feed_imu(int(t_ns[i]), gyro[i].tolist(), acc[i].tolist())
            step = est._steps[-1] if st is not None and est._steps else None
            if step is not None and step.accel is not None and t[i] > 2.0:
                z = roll_pitch_from_accel(step.accel[0])
                err.append(math.degrees(tilt_error_rad(*roll_pitch_from_accel(up[i]), *z)))
                c_first = c_first or est.counters
        results[mode] = (err, est.counters, c_first)
    err, c, c_first = results["always"]
    assert len(err) > 15 and max(err) < LP_STATIC_TILT_TOL_DEG, max(err)
    assert c_first is not None and c.accel_rejected_turn == c_first.accel_rejected_turn  # none once measuring
    err, c, _ = results["never"]
    assert not err and c.accel_fused < 10 and c.accel_rejected_turn > 15  # fused only while still


def test_lowpass_auto_mode_keeps_the_window_path_on_a_vehicle_log() -> None:
    """On a synthetic tractor log the window path's gates reject hardly any window: ``auto`` gives exactly
    the outputs of ``never`` (the low-pass runs alongside but is not used); an unknown mode is an error."""
    sc = synthetic_scenario(seed=5, duration_s=10.0, headland_turn=True)
    outs = {}
    for mode in ("auto", "never"):
        cfg = dataclasses.replace(SYNTH_CFG, accel=dataclasses.replace(SYNTH_CFG.accel, lowpass_mode=mode))
        outs[mode], _ = run_filter(sc.imu, (), cfg=cfg, odom=sc.odom, use_vision=False)
    assert [s.roll_inst_rad for s in outs["auto"]] == [s.roll_inst_rad for s in outs["never"]]
    with pytest.raises(ValueError, match="lowpass_mode"):
        Estimator(EstimatorConfig(accel=AccelUpdate(lowpass_mode="sometimes")))


@pytest.mark.parametrize(("section", "key", "value"), [
    ("accel", "sigma_rad", -0.01), ("accel", "norm_weight_per_m_s2", -0.5),
    ("accel", "lowpass_norm_weight_per_m_s2", math.nan), ("vision", "yaw_sigma_rad", -1e-4),
    ("vision", "yaw_sigma_rad", math.inf), ("timing", "init_s", 0.0), ("timing", "init_s", math.nan),
    ("timing", "levelling_window", "triangle")])
def test_negative_or_nonfinite_sigmas_and_weights_rejected(section: str, key: str, value: float | str) -> None:
    """A negative or non-finite measurement sigma / down-weighting slope is a configuration error naming the key
    (a negative yaw sigma used to switch the heading update off silently, a negative weight to zero a sigma); so are
    a levelling that is not > 0 s long (its Hann window has no length) and an unknown levelling window."""
    cfg = EstimatorConfig()
    cfg = dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section), **{key: value})})
    with pytest.raises(ValueError, match=rf"estimator\.{section}\.{key}"):
        Estimator(cfg)


def _broad_inclination_rmse_deg(name: str, roll_attr: str):  # type: ignore[no-untyped-def]
    import scipy.io

    d = scipy.io.loadmat(DATA / "broad_imu_attitude" / name, squeeze_me=True)
    fs = float(d["sampling_rate"])
    gyr, acc, q = np.asarray(d["imu_gyr"], float), np.asarray(d["imu_acc"], float), np.asarray(d["opt_quat"], float)
    mov = np.asarray(d["movement"], bool)
    n = len(gyr)
    t_ns = (np.arange(n) * (1e9 / fs)).astype(np.int64)
    cfg = EstimatorConfig(vibration=Vibration(enabled=False))
    out, est = run_filter(ImuArrays(t_ns, gyr, acc), (), cfg=cfg, use_vision=False)
    assert est.counters.accel_rejected_norm > 0
    ts = np.array([s.t_ns for s in out])
    idx = np.clip(np.searchsorted(t_ns, ts), 0, n - 1)
    ok = mov[idx] & np.all(np.isfinite(q[idx]), axis=1)
    w, x, y, z = q[idx].T
    # gravity direction in the IMU frame from the reference quaternion (IMU -> ENU), and from our roll/pitch
    g_ref = np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1)
    r = np.array([getattr(s, roll_attr) for s in out])
    p = np.array([getattr(s, roll_attr.replace("roll", "pitch")) for s in out])
    g_est = np.stack([-np.sin(p), np.cos(p) * np.sin(r), np.cos(p) * np.cos(r)], axis=1)
    ang = np.degrees(np.arccos(np.clip(np.sum(g_ref * g_est, axis=1), -1, 1)))[ok]
    return float(np.sqrt(np.mean(ang**2))), out


GAP_RECOVERY_S = 3.0  # after a 3 s IMU gap, fused must be back to the clean run's accuracy within this
GAP_RECOVERED_TOL_DEG = 0.05  # mean |roll error| after recovery vs the clean run, deg


def test_three_second_gap_smoother_finite_and_fused_recovers() -> None:
    """A 3 s IMU gap with the camera running: every output (fused, smoothed, their sigmas) stays finite, and
    GAP_RECOVERY_S after the gap fused is as accurate as without the gap (the vision frames captured inside the
    gap are not all fused at its end, which used to gate them out and reset the chain offset)."""
    sc = synthetic_scenario(seed=8, duration_s=16.0)
    keep = np.ones(len(sc.imu.t_ns), bool)
    i0 = 800  # 4 s in
    keep[i0:i0 + 600] = False
    imu = ImuArrays(sc.imu.t_ns[keep], sc.imu.gyro_rad_s[keep], sc.imu.accel_m_s2[keep])
    gap = run_all(imu, sc.rolls, odom=sc.odom, cfg=SYNTH_CFG)
    clean = run_all(sc.imu, sc.rolls, odom=sc.odom, cfg=SYNTH_CFG)
    for name in ("fused", "smoothed", "imu"):
        s = gap.series[name]
        for arr in (s.roll_rad, s.pitch_rad, s.yaw_rad, s.sigma_roll_rad, s.sigma_pitch_rad, s.sigma_yaw_rad):
            assert np.all(np.isfinite(arr)), name
    t_after = sc.imu.t_ns[i0 + 600] + int(GAP_RECOVERY_S * 1e9)
    m = sc.imu.t_ns > t_after
    tt, truth = sc.imu.t_ns[m][::20], sc.roll_rad[m][::20]

    def err(series) -> float:  # type: ignore[no-untyped-def]
        return float(np.degrees(np.nanmean(np.abs(interp_at(series.t_ns, series.roll_rad, tt) - truth))))

    assert gap.fused_states[-1].counters.vision_resets == clean.fused_states[-1].counters.vision_resets
    assert err(gap.series["fused"]) <= err(clean.series["fused"]) + GAP_RECOVERED_TOL_DEG
    assert err(gap.series["smoothed"]) <= err(clean.series["smoothed"]) + GAP_RECOVERED_TOL_DEG


GAP_RECOVERY_TOL_DEG = 0.2


@pytest.mark.parametrize("mode", ["always", "never"])
def test_low_pass_does_not_mistake_its_own_prediction_for_a_measurement_after_a_gap(mode: str) -> None:
    """A still IMU tilts from 2 to 12 deg during a 2 s IMU gap: after the gap the low-pass restarts from measured
    specific force (not from the filter's own gravity, which would be fused back as a precise measurement and
    freeze the wrong attitude), so the attitude comes back to 12 deg like the window path's, and the claimed
    sigma covers the error."""
    rng = np.random.default_rng(0)
    cfg = EstimatorConfig(accel=AccelUpdate(lowpass_mode=mode), vibration=Vibration(enabled=False))
    est = Estimator(cfg)
    hz, t = 200, 0
    out = []

    def feed(n: int, roll_rad: float) -> None:
        nonlocal t
        f = np.array([0.0, math.sin(roll_rad), math.cos(roll_rad)]) * 9.80665
        for _ in range(n):
            t += int(1e9 / hz)
            st = est.feed_imu(t, tuple(rng.normal(0, 0.002, 3)), tuple(f + rng.normal(0, 0.05, 3)))
            if st is not None:
                out.append(st)

    feed(hz * 20, math.radians(2.0))
    t += int(2.0e9)
    feed(hz * 10, math.radians(12.0))
    last = out[-1]
    err_deg = math.degrees(last.roll_inst_rad) - 12.0
    assert abs(err_deg) < GAP_RECOVERY_TOL_DEG, err_deg
    assert abs(err_deg) < 3.0 * math.degrees(last.sigma_roll_inst_rad)


LP_ALIAS_TOL_DEG = 0.2  # max tilt of a level IMU shaken near the window rate, deg (measured 0.011; plain mean 0.94)
LP_ALIAS_ACCEL_M_S2 = 20.0  # horizontal shaking amplitude (a hand-held IMU: BROAD 16 reaches tens of m/s^2)
LP_ALIAS_HZ = 4.95  # near the 5 Hz window rate: a plain window mean folds it to 0.05 Hz, inside the low-pass band


def test_lowpass_input_does_not_alias_shaking_near_the_window_rate() -> None:
    """A level, non-rotating IMU shaken horizontally at 4.95 Hz: the low-pass path's tilt must stay level.
    With a plain 0.2 s window mean as its input the shaking aliases to 0.05 Hz with gain ~1 % (0.2 m/s^2,
    about 1 deg of tilt); the triangular input squares that gain."""
    rate_hz, dur_s = 200.0, 40.0
    n = int(rate_hz * dur_s)
    t_ns = (np.arange(n) * 1e9 / rate_hz).astype(np.int64)
    acc = np.zeros((n, 3))
    acc[:, 2] = 9.80665
    acc[:, 0] = LP_ALIAS_ACCEL_M_S2 * np.sin(2 * math.pi * LP_ALIAS_HZ * t_ns * 1e-9 + 0.3)
    cfg = EstimatorConfig(accel=AccelUpdate.lowpass())
    states, _ = run_filter(ImuArrays(t_ns, np.zeros((n, 3)), acc), (), cfg=cfg, use_vision=False)
    late = [s for s in states if s.t_ns > 10e9]
    err_deg = max(math.degrees(math.hypot(s.roll_rad, s.pitch_rad)) for s in late)
    assert err_deg < LP_ALIAS_TOL_DEG, err_deg


LP_ONSET_TOL_DEG = 5.0  # max tilt in the first 7 s of shaking after rest, deg (measured 2.9; started at onset: 17.7)


def test_lowpass_warm_up_starts_from_rest() -> None:
    """A level, non-rotating IMU at rest for 5 s, then shaken horizontally (12 m/s^2 at 1.1 Hz along x, 8 m/s^2
    at 0.7 Hz along y): the automatic mode's low-pass starts a second into the motion. Started from that
    window, it holds the motion's first accelerations (tens of degrees of tilt) for a time constant; started
    from the rest gravity with the windows since fed, its error is the low-pass's ripple."""
    rate_hz, rest_s, dur_s = 200.0, 5.0, 20.0
    n = int(rate_hz * dur_s)
    t_ns = (np.arange(n) * 1e9 / rate_hz).astype(np.int64)
    t = t_ns * 1e-9
    acc = np.zeros((n, 3))
    acc[:, 2] = 9.80665
    moving = t > rest_s
    acc[moving, 0] += 12.0 * np.sin(2 * math.pi * 1.1 * (t[moving] - rest_s))
    acc[moving, 1] += 8.0 * np.sin(2 * math.pi * 0.7 * (t[moving] - rest_s))
    states, est = run_filter(ImuArrays(t_ns, np.zeros((n, 3)), acc), (), cfg=EstimatorConfig(), use_vision=False)
    assert est.counters.accel_rejected_norm > 0  # the window path did reject: the low-pass took over
    err_deg = max(math.degrees(math.hypot(s.roll_inst_rad, s.pitch_inst_rad))
                  for s in states if rest_s * 1e9 < s.t_ns <= (rest_s + 7.0) * 1e9)
    assert err_deg < LP_ONSET_TOL_DEG, err_deg
    # the mode is said: flagged on every step while the low-pass measures (it had switched silently), counted
    from fusion.estimator import FLAG_ACCEL_LOWPASS

    on = [bool(s.flags & FLAG_ACCEL_LOWPASS) for s in states]
    assert not any(on[: int(rest_s * 50)])  # at rest the window path measures
    assert sum(on) > 0.7 * sum(s.t_ns > (rest_s + 3.0) * 1e9 for s in states)  # then the low-pass, step after step
    # window by window: a window-ending step is flagged exactly when the low-pass measured its window
    per = int(round(EstimatorConfig().accel.period_s / EstimatorConfig().timing.filter_period_s))
    ends = [s for s in states[per - 1::per]]
    assert est.counters.accel_lowpass_windows == sum(bool(s.flags & FLAG_ACCEL_LOWPASS) for s in ends) > 0
