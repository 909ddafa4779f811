"""The IMU-rate attitude output (fusion.offline.imu_rate_attitude / ImuRateOutput): step outputs at the step
stamps, exact propagation of a constant-rate turn between steps, causality, streaming = vectorised, gaps and
resets, and on the real BROAD trial 07 no worse than the 50 Hz step outputs interpolated to every sample."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.config import EstimatorConfig
from fusion.conventions import gravity_dir_body
from fusion.estimator import FLAG_GAP, Counters, Estimator, EstimatorState
from fusion.offline import (
    ImuArrays,
    ImuRateOutput,
    imu_rate_attitude,
    interp_at,
    run_filter,
    synthetic_scenario,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
EXACT_TOL_RAD = 1e-12  # same arithmetic on the same numbers
TURN_TOL_RAD = 1e-9  # per-sample composition of a constant-rate rotation vs the closed form over 1 s
STREAM_TOL_RAD = 1e-12  # streaming helper vs the vectorised function


def _state(t_ns: int, roll_inst: float, pitch_inst: float, bias: tuple[float, float, float], *,
           vib: tuple[float, float] = (0.0, 0.0), yaw: float = 0.0, flags: int = 0) -> EstimatorState:
    return EstimatorState(t_ns, roll_inst - vib[0], pitch_inst - vib[1], yaw, 0.01, 0.02, 0.03, roll_inst,
                          pitch_inst, 0.01, 0.02, bias, 0.0, (0.0, 0.0, 0.0), flags, Counters())


def _up(roll: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    return np.column_stack([-np.sin(pitch), np.cos(pitch) * np.sin(roll), np.cos(pitch) * np.cos(roll)])


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.einsum("ij,ij->i", a, b))


@pytest.fixture(scope="module")
def scenario_run():  # type: ignore[no-untyped-def]
    sc = synthetic_scenario(seed=4, duration_s=12.0, headland_turn=True)
    states, _ = run_filter(sc.imu, (), use_vision=False, odom=sc.odom)
    return sc, states


def test_equals_step_outputs_at_step_stamps(scenario_run) -> None:  # type: ignore[no-untyped-def]
    sc, states = scenario_run
    s = imu_rate_attitude(states, sc.imu)
    assert s.t_ns[0] == states[0].t_ns and np.all(np.diff(s.t_ns) > 0)
    assert len(s) == int(np.sum(sc.imu.t_ns >= states[0].t_ns))  # every sample from the first state on
    idx = np.searchsorted(s.t_ns, [st.t_ns for st in states])
    assert np.array_equal(s.t_ns[idx], [st.t_ns for st in states])
    for attr in ("roll_rad", "pitch_rad", "yaw_rad", "roll_inst_rad", "pitch_inst_rad", "sigma_roll_rad"):
        np.testing.assert_array_equal(getattr(s, attr)[idx], [getattr(st, attr) for st in states], err_msg=attr)
    np.testing.assert_array_equal(s.flags[idx], [st.flags for st in states])
    assert np.all(np.isfinite(s.roll_rad)) and np.all(np.isfinite(s.pitch_inst_rad))


@pytest.mark.parametrize("mounted", [False, True])
def test_constant_rate_turn_matches_the_exact_rotation(mounted: bool) -> None:
    """One state, then 1 s of a constant 120 deg/s turn about an oblique axis (plus the state's gyro bias) at
    200 Hz: the output's up direction is the state's rotated by the closed-form rotation of the elapsed time."""
    rate = np.radians([70.0, -60.0, 80.0])
    bias = (0.01, -0.02, 0.005)
    r0, p0 = math.radians(20.0), math.radians(-35.0)
    vib = (math.radians(0.3), math.radians(-0.2))
    n = 201
    t_ns = 1_000_000_000 + np.arange(n, dtype=np.int64) * 5_000_000
    R = Rotation.from_euler("xyz", [180.0, 0.0, 90.0], degrees=True).as_matrix() if mounted else np.eye(3)
    gyro_body = np.tile(rate + np.array(bias), (n, 1))
    gyro_imu = gyro_body @ R  # R_body_from_imu^T: the IMU frame's components
    accel_imu = np.tile(R.T @ (9.81 * gravity_dir_body(r0, p0)), (n, 1))
    st = _state(int(t_ns[0]), r0, p0, bias, vib=vib)
    s = imu_rate_attitude([st], ImuArrays(t_ns, gyro_imu, accel_imu), R_body_from_imu=R if mounted else None)
    assert len(s) == n
    dt_s = (t_ns - t_ns[0]) * 1e-9
    # body rotated by exp([rate t]x): the world up direction seen from the body is exp(-[rate t]x) u0
    u_exact = Rotation.from_rotvec(-np.outer(dt_s, rate)).apply(gravity_dir_body(r0, p0))
    err = _angle(_up(s.roll_inst_rad, s.pitch_inst_rad), u_exact)
    assert np.max(err) < TURN_TOL_RAD
    # the vibration-free output subtracts the state's vibration estimate
    np.testing.assert_allclose(s.roll_rad, np.arctan2(np.sin(s.roll_inst_rad - vib[0]),
                                                      np.cos(s.roll_inst_rad - vib[0])), atol=EXACT_TOL_RAD)
    np.testing.assert_allclose(s.pitch_rad, s.pitch_inst_rad - vib[1], atol=EXACT_TOL_RAD)
    # a turn of 120 deg/s over 1 s moved the attitude far from the state's: the test is not vacuous
    assert np.degrees(_angle(u_exact[-1:], u_exact[:1]))[0] > 60.0


def test_state_between_samples_integrates_only_the_part_after_it() -> None:
    """A state stamped between two samples: the next sample contributes its rate times the time after the state."""
    rate = np.array([0.0, 0.0, 0.0])
    rate[0] = math.radians(90.0)
    t_ns = np.array([0, 10_000_000, 20_000_000], dtype=np.int64)
    g = np.tile(rate, (3, 1))
    a = np.tile([0.0, 0.0, 9.81], (3, 1))
    st = _state(4_000_000, 0.0, 0.0, (0.0, 0.0, 0.0))
    s = imu_rate_attitude([st], ImuArrays(t_ns, g, a))
    np.testing.assert_array_equal(s.t_ns, t_ns[1:])
    np.testing.assert_allclose(s.roll_inst_rad, rate[0] * np.array([0.006, 0.016]), atol=TURN_TOL_RAD)


def test_causal_changing_later_samples_leaves_earlier_outputs(scenario_run) -> None:  # type: ignore[no-untyped-def]
    sc, states = scenario_run
    k = len(sc.imu.t_ns) // 2 + 3  # not a step stamp in general
    t_k = int(sc.imu.t_ns[k])
    rng = np.random.default_rng(11)
    g2, a2 = sc.imu.gyro_rad_s.copy(), sc.imu.accel_m_s2.copy()
    g2[k + 1:] += rng.normal(0.0, 0.5, g2[k + 1:].shape)
    a2[k + 1:] += rng.normal(0.0, 3.0, a2[k + 1:].shape)
    imu2 = ImuArrays(sc.imu.t_ns, g2, a2)
    states2, _ = run_filter(imu2, (), use_vision=False, odom=sc.odom)
    s1 = imu_rate_attitude(states, sc.imu)
    s2 = imu_rate_attitude(states2, imu2)
    m1, m2 = s1.t_ns <= t_k, s2.t_ns <= t_k
    assert m1.sum() == m2.sum() > 100
    for attr in ("roll_rad", "pitch_rad", "roll_inst_rad", "pitch_inst_rad", "yaw_rad"):
        np.testing.assert_array_equal(getattr(s1, attr)[m1], getattr(s2, attr)[m2], err_msg=attr)
    assert not np.allclose(s1.roll_inst_rad[~m1], s2.roll_inst_rad[~m2])  # later ones do change


def test_streaming_helper_equals_the_vectorised_output() -> None:
    """With a NaN sample, a non-increasing stamp and a 0.3 s gap (all rejected or not integrated alike)."""
    sc = synthetic_scenario(seed=5, duration_s=6.0)
    t, g, a = sc.imu.t_ns.copy(), sc.imu.gyro_rad_s.copy(), sc.imu.accel_m_s2.copy()
    g[500] = np.nan
    t[700] = t[699]
    keep = np.ones(len(t), bool)
    keep[900:960] = False
    imu = ImuArrays(t[keep], g[keep], a[keep])
    R = Rotation.from_euler("z", 90.0, degrees=True).as_matrix()
    imu_r = ImuArrays(imu.t_ns, imu.gyro_rad_s @ R, imu.accel_m_s2 @ R)  # the same motion, IMU mounted rotated
    cfg = EstimatorConfig()
    est = Estimator(cfg, R_body_from_imu=R, use_vision=False)
    helper = ImuRateOutput(cfg, R_body_from_imu=R)
    states, rows = [], []
    for ti, gi, ai in zip(imu_r.t_ns.tolist(), imu_r.gyro_rad_s.tolist(), imu_r.accel_m_s2.tolist(), strict=True):
        st = est.feed_imu(ti, gi, ai)
        if st is not None:
            states.append(st)
        att = helper.feed(ti, gi, ai, st)
        if att is not None:
            rows.append(att)
    s = imu_rate_attitude(states, imu_r, R_body_from_imu=R, cfg=cfg)
    np.testing.assert_array_equal(s.t_ns, [r.t_ns for r in rows])
    for attr in ("roll_rad", "pitch_rad", "roll_inst_rad", "pitch_inst_rad"):
        np.testing.assert_allclose(getattr(s, attr), [getattr(r, attr) for r in rows], atol=STREAM_TOL_RAD,
                                   rtol=0, err_msg=attr)
    assert t[500] not in s.t_ns  # the NaN sample is absent
    assert np.sum(s.t_ns == t[699]) == 1  # the repeated stamp once
    gap_row = np.searchsorted(s.t_ns, t[960])
    assert s.flags[gap_row] & FLAG_GAP  # the sample after the gap: a gap step (or a not-integrated row)


def test_rows_after_a_reset_gap_are_nan_until_the_next_state() -> None:
    n = 400
    t_ns = np.arange(n, dtype=np.int64) * 10_000_000
    t_ns[200:] += 6_000_000_000  # 6 s gap: above the default reset_gap_s (5 s)
    g = np.zeros((n, 3))
    a = np.tile([0.0, 0.0, 9.81], (n, 1))
    st0 = _state(int(t_ns[10]), 0.1, 0.0, (0.0, 0.0, 0.0))
    st1 = _state(int(t_ns[300]), 0.2, 0.0, (0.0, 0.0, 0.0))
    s = imu_rate_attitude([st0, st1], ImuArrays(t_ns, g, a))
    tt = s.t_ns
    before = tt < t_ns[200]
    dead = (tt >= t_ns[200]) & (tt < t_ns[300])
    np.testing.assert_allclose(s.roll_inst_rad[before], 0.1, atol=EXACT_TOL_RAD)
    assert np.all(np.isnan(s.roll_inst_rad[dead])) and dead.sum() == 100
    np.testing.assert_allclose(s.roll_inst_rad[tt >= t_ns[300]], 0.2, atol=EXACT_TOL_RAD)


def test_real_broad_07_imu_rate_no_worse_than_interpolated_step_outputs() -> None:
    """BROAD trial 07 (fast rotations, 285.7 Hz): the instantaneous tilt RMSE against motion capture at every
    IMU sample in the movement mask (1 s after the first output), IMU-rate output vs the 20 ms step outputs
    interpolated linearly (up vector) to the sample stamps."""
    import scipy.io

    d = scipy.io.loadmat(DATA / "broad_imu_attitude" / "07_undisturbed_fast_rotation_B.mat", squeeze_me=True)
    fs = float(d["sampling_rate"])
    gyr, acc, q = np.asarray(d["imu_gyr"], float), np.asarray(d["imu_acc"], float), np.asarray(d["opt_quat"], float)
    mov = np.asarray(d["movement"], bool)
    t_ns = (np.arange(len(gyr)) * (1e9 / fs)).astype(np.int64)
    imu = ImuArrays(t_ns, gyr, acc)
    states, _ = run_filter(imu, (), use_vision=False)
    fast = imu_rate_attitude(states, imu)
    w, x, y, z = q.T
    g_ref = np.column_stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
    ts = np.array([s.t_ns for s in states], dtype=np.int64)
    u50 = _up(np.array([s.roll_inst_rad for s in states]), np.array([s.pitch_inst_rad for s in states]))
    ui = np.column_stack([interp_at(ts, u50[:, i], t_ns) for i in range(3)])
    ui /= np.linalg.norm(ui, axis=1, keepdims=True)
    uf = np.full((len(t_ns), 3), np.nan)
    uf[np.searchsorted(t_ns, fast.t_ns)] = _up(fast.roll_inst_rad, fast.pitch_inst_rad)
    ok = mov & np.all(np.isfinite(q), axis=1) & (t_ns >= ts[0] + 1_000_000_000)
    ok &= np.all(np.isfinite(ui), axis=1) & np.all(np.isfinite(uf), axis=1)
    assert ok.sum() > 0.5 * len(t_ns)
    rmse_fast = float(np.sqrt(np.mean(np.degrees(_angle(uf[ok], g_ref[ok])) ** 2)))
    rmse_50 = float(np.sqrt(np.mean(np.degrees(_angle(ui[ok], g_ref[ok])) ** 2)))
    assert rmse_fast <= rmse_50, (rmse_fast, rmse_50)
