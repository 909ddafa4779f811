"""The anchors benchmark harness: frame conversions, interpolation, error statistics, evaluation mask, NaN table.

The anchors themselves (vqf, imufusion, ahrs) are a bench extra; tests that run them are skipped when the
extra is not installed. Everything else runs on synthetic, seeded input in well under a second or two.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.conventions import gravity_dir_body, tilt_error_rad
from tools.bench.anchors import (
    ANCHORS,
    NAN_AT_S,
    Estimate,
    Recording,
    error_bins,
    error_stats,
    goals,
    nan_behaviour,
    sample_at,
    still_tilted_imu,
    up_from_quat_wxyz,
    up_from_roll_pitch,
)

ANGLE_TOL_RAD = 1e-12
ANCHOR_STILL_TILT_TOL_DEG = 0.3  # each anchor, 10 s after start on a still IMU (noise 0.02 m/s^2)
INTERP_TOL_RAD = 1e-9


def _quat_wxyz_from_rp(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """[w, x, y, z] of R_world_from_body = Ry(pitch) Rx(roll) (yaw 0)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    return np.array([cp * cr, cp * sr, sp * cr, -sp * sr])


def test_up_from_quat_matches_conventions_and_keeps_nan():
    rng = np.random.default_rng(3)
    rp = rng.uniform(-1.4, 1.4, (50, 2))
    q = np.array([_quat_wxyz_from_rp(r, p) for r, p in rp])
    up = up_from_quat_wxyz(q)
    ref = np.array([gravity_dir_body(r, p) for r, p in rp])
    np.testing.assert_allclose(up, ref, atol=ANGLE_TOL_RAD)
    np.testing.assert_allclose(up_from_roll_pitch(rp[:, 0], rp[:, 1]), ref, atol=ANGLE_TOL_RAD)
    q[7] = np.nan
    with np.errstate(invalid="raise"):
        up = up_from_quat_wxyz(q)
    assert np.all(np.isnan(up[7])) and np.all(np.isfinite(np.delete(up, 7, axis=0)))


def test_sample_at_exact_interpolated_and_outside():
    t = np.array([0, 10, 20], dtype=np.int64)
    rolls = np.radians([0.0, 10.0, 20.0])
    est = Estimate(t, up_from_roll_pitch(rolls, np.zeros(3)))
    out = sample_at(est, np.array([10, 15, 25, -1, 31, -11], dtype=np.int64))
    np.testing.assert_allclose(out[0], est.up_body[1], atol=INTERP_TOL_RAD)
    # halfway between two unit vectors 10 deg apart, renormalised: exactly 15 deg (slerp midpoint)
    np.testing.assert_allclose(out[1], gravity_dir_body(math.radians(15.0), 0.0), atol=INTERP_TOL_RAD)
    # within one output period past either end: the nearest output; further out: NaN
    np.testing.assert_allclose(out[2], est.up_body[2], atol=INTERP_TOL_RAD)
    np.testing.assert_allclose(out[3], est.up_body[0], atol=INTERP_TOL_RAD)
    assert np.all(np.isnan(out[4])) and np.all(np.isnan(out[5]))


def test_error_stats_known_errors_and_missing_points():
    roll_t = np.radians([1.0, -2.0, 3.0, 0.5])
    pitch_t = np.radians([0.0, 1.0, -1.0, 0.0])
    roll_e = roll_t + np.radians([0.5, -0.5, 1.0, 0.0])
    up = up_from_roll_pitch(roll_e, pitch_t)
    up[3] = np.nan
    s = error_stats(up, roll_t, pitch_t)
    assert (s.n, s.n_missing) == (3, 1)
    tilt = np.degrees([tilt_error_rad(roll_t[i], pitch_t[i], roll_e[i], pitch_t[i]) for i in range(3)])
    assert s.tilt_rmse_deg == pytest.approx(float(np.sqrt(np.mean(tilt**2))), abs=1e-9)
    assert s.tilt_max_deg == pytest.approx(float(tilt.max()), abs=1e-9)
    assert s.roll_mean_abs_deg == pytest.approx((0.5 + 0.5 + 1.0) / 3, abs=1e-9)
    assert s.roll_max_abs_deg == pytest.approx(1.0, abs=1e-9)


def test_error_stats_wraps_roll_near_180():
    s = error_stats(up_from_roll_pitch(np.radians([179.5]), np.zeros(1)), np.radians([-179.5]), np.zeros(1))
    assert s.roll_mean_abs_deg == pytest.approx(1.0, abs=1e-9)
    assert s.tilt_max_deg == pytest.approx(1.0, abs=1e-9)


def test_eval_mask_warmup_nan_and_intervals():
    t = np.arange(0, 10_000_000_000, 100_000_000, dtype=np.int64)
    truth_t = t[::5]
    roll = np.zeros(len(truth_t))
    roll[3] = np.nan
    rec = Recording("x", "broad", "", t, np.zeros((len(t), 3)), np.zeros((len(t), 3)), np.eye(3), truth_t, roll,
                    np.zeros(len(truth_t)), "instantaneous", eval_intervals_ns=[(2_000_000_000, 6_000_000_000)])
    m = rec.eval_mask(warmup_s=1.0)
    expected = (truth_t >= 2_000_000_000) & (truth_t <= 6_000_000_000)
    expected[3] = False
    np.testing.assert_array_equal(m, expected)
    rec2 = Recording("x", "sim", "", t, rec.gyro_imu_rad_s, rec.accel_imu_m_s2, np.eye(3), truth_t, roll,
                     np.zeros(len(truth_t)), "vehicle")
    expected2 = truth_t >= 1_000_000_000
    expected2[3] = False  # NaN reference at 1.5 s
    np.testing.assert_array_equal(rec2.eval_mask(warmup_s=1.0), expected2)


def test_body_frame_rotation_of_recording():
    R = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])  # EuRoC-like: IMU x up
    acc_imu = np.array([[9.8, 0.0, 0.0]])
    rec = Recording("x", "euroc", "", np.array([0]), np.zeros((1, 3)), acc_imu, R, np.array([0]), np.zeros(1),
                    np.zeros(1), "instantaneous")
    np.testing.assert_allclose(rec.accel_body_m_s2, [[0.0, 0.0, 9.8]])


def test_our_imu_estimator_survives_one_nan_sample():
    from tools.bench.anchors import _ours_on_arrays

    res = nan_behaviour(_ours_on_arrays("imu"))
    assert res["behaviour"] == "recovers", res
    assert res["tilt_9s_after_deg"] < 0.5


@pytest.mark.parametrize("name", sorted(ANCHORS))
def test_anchor_conventions_on_a_still_tilted_imu(name):
    """Catches a frame/quaternion convention error in the harness for each anchor (needs the bench extra)."""
    pytest.importorskip({"vqf": "vqf", "imufusion": "imufusion"}.get(name, "ahrs"))
    t, g, a = still_tilted_imu()
    k = int(NAN_AT_S * 200.0)
    up = ANCHORS[name](t[:k], g[:k], a[:k])
    from tools.bench.anchors import NAN_PITCH_DEG, NAN_ROLL_DEG

    ref = gravity_dir_body(math.radians(NAN_ROLL_DEG), math.radians(NAN_PITCH_DEG))
    err_deg = math.degrees(math.acos(min(1.0, float(up[-1] @ ref))))
    assert err_deg < ANCHOR_STILL_TILT_TOL_DEG


def test_goals_judge_the_imu_and_lowpass_rows_against_vqf():
    """The imu goal compares the instantaneous rows with VQF's tilt RMSE; the low-pass profile row is judged
    beside it (its own key), and a missing row is not met."""
    rec = {"name": "BROAD 07", "kind": "broad", "errors": {},
           "estimators": {"vqf": {"tilt_rmse_deg": 1.0}, "imu": {"tilt_rmse_deg": 9.0},
                          "imu_inst": {"tilt_rmse_deg": 1.2}, "imu_lowpass_inst": {"tilt_rmse_deg": 0.9}}}
    g = goals([rec])["imu_tilt_rmse_le_vqf"]["BROAD 07"]
    assert g["ok"] is False and g["imu_inst"] == 1.2
    assert g["ok_lowpass"] is True and g["imu_lowpass_inst"] == 0.9
    del rec["estimators"]["imu_lowpass_inst"]
    g = goals([rec])["imu_tilt_rmse_le_vqf"]["BROAD 07"]
    assert g["ok_lowpass"] is False and g["imu_lowpass_inst"] is None


def test_our_rows_at_imu_rate_and_the_50hz_rows_beside():
    """``imu``/``imu_inst`` come at every IMU sample from the first filter step on (the IMU-rate output); the
    ``*_50hz`` rows are the step outputs; at a step stamp both give the same direction."""
    from tools.bench.anchors import run_ours_imu

    t, g, a = still_tilted_imu()
    t, g, a = t[:1000], g[:1000], a[:1000]
    rec = Recording("x", "synthetic", "", t, g, a, np.eye(3), t[:1], np.zeros(1), np.zeros(1), "instantaneous")
    est = run_ours_imu(rec)
    assert set(est) == {"imu", "imu_inst", "imu_50hz", "imu_inst_50hz"}
    fast, slow = est["imu_inst"], est["imu_inst_50hz"]
    np.testing.assert_array_equal(fast.t_ns, t[t >= slow.t_ns[0]])
    assert 5 * len(slow.t_ns) > len(fast.t_ns) > 3 * len(slow.t_ns)  # 200 Hz samples vs 50 Hz steps
    idx = np.searchsorted(fast.t_ns, slow.t_ns)
    np.testing.assert_allclose(fast.up_body[idx], slow.up_body, atol=INTERP_TOL_RAD)
    np.testing.assert_allclose(est["imu"].up_body[idx], est["imu_50hz"].up_body, atol=INTERP_TOL_RAD)


def test_goals_report_the_50hz_row_beside_the_imu_rate_row():
    rec = {"name": "BROAD 21", "kind": "broad", "errors": {},
           "estimators": {"vqf": {"tilt_rmse_deg": 1.7}, "imu": {"tilt_rmse_deg": 9.0},
                          "imu_inst": {"tilt_rmse_deg": 1.6}, "imu_inst_50hz": {"tilt_rmse_deg": 1.8}}}
    g = goals([rec])["imu_tilt_rmse_le_vqf"]["BROAD 21"]
    assert g["ok"] is True and g["imu_inst"] == 1.6 and g["imu_inst_50hz"] == 1.8


def test_broad_logs_get_the_importer_gyro_realignment_for_every_estimator(data_dir, tmp_path):
    """The bench imports BROAD with the importer's gyro re-alignment (one log per trial that every estimator reads);
    ``broad_gyro_lag_samples=0`` imports the data as published into its own file."""
    import scipy.io

    from tools.bench.anchors import BROAD_TRIALS, load_recording, prepare_logs
    from tools.importers.broad import BROAD_GYRO_LAG_SAMPLES

    mat = scipy.io.loadmat(data_dir / "broad_imu_attitude" / f"{BROAD_TRIALS[0]}.mat", squeeze_me=True)
    for lag in (None, 0):
        ((name, _, truth_kind, path),) = prepare_logs(data_dir, tmp_path, sim_seeds=(), sim_duration_s=1.0,
                                                      only={"BROAD 07"}, broad_gyro_lag_samples=lag)
        k = BROAD_GYRO_LAG_SAMPLES if lag is None else lag
        rec = load_recording(path, name, "broad", truth_kind)
        assert len(rec.t_ns) == len(mat["imu_gyr"]) - k
        np.testing.assert_array_equal(rec.gyro_imu_rad_s, mat["imu_gyr"][k:])
        np.testing.assert_array_equal(rec.accel_imu_m_s2, mat["imu_acc"][:len(rec.t_ns)])
    assert {p.name for p in tmp_path.glob("*.mcap")} == {"broad_07.mcap", "broad_07_lag0.mcap"}


# VQF 6D (defaults) against the accelerometer low-pass alone with VQF's own bias estimate, BROAD 07 after its
# first 35 s (VQF averages its first time constant to start its low-pass; lowpass_tilt starts from sample 0):
# 0.0001 deg max measured
VQF_EQUIV_TOL_DEG = 0.001
VQF_EQUIV_SKIP_SAMPLES = 10_000
DIAG_STILL_TILT_TOL_DEG = 1e-6


def test_lowpass_tilt_on_a_still_tilted_imu_and_its_frame_argument():
    from tools.bench.anchors import NAN_PITCH_DEG, NAN_ROLL_DEG, lowpass_tilt

    t, g, a = still_tilted_imu()
    k = int(NAN_AT_S * 200.0)
    up = lowpass_tilt(t[:k], np.zeros((k, 3)), np.tile(a[:k].mean(axis=0), (k, 1)), np.zeros(3))
    ref = a[:k].mean(axis=0) / np.linalg.norm(a[:k].mean(axis=0))
    assert math.degrees(math.acos(min(1.0, float(up[-1] @ ref)))) < DIAG_STILL_TILT_TOL_DEG
    ref_true = gravity_dir_body(math.radians(NAN_ROLL_DEG), math.radians(NAN_PITCH_DEG))
    up_noisy = lowpass_tilt(t[:k], g[:k], a[:k], g[:k].mean(axis=0))
    assert math.degrees(math.acos(min(1.0, float(up_noisy[-1] @ ref_true)))) < ANCHOR_STILL_TILT_TOL_DEG
    with pytest.raises(ValueError, match="frame"):
        lowpass_tilt(t[:k], g[:k], a[:k], np.zeros(3), frame="middle")


def test_vqf_is_the_accelerometer_lowpass_with_its_bias_on_broad_07(data_dir, tmp_path):
    """The finding behind ``--diagnose-lp``: on a real trial VQF's 6D tilt equals the Butterworth low-pass of the
    accelerometer in the frame integrated with VQF's own bias estimate, taken as the tilt (after start-up)."""
    pytest.importorskip("vqf")
    from vqf import VQF

    from tools.bench.anchors import load_recording, lowpass_tilt, prepare_logs

    ((name, _, truth_kind, path),) = prepare_logs(data_dir, tmp_path, sim_seeds=(), sim_duration_s=1.0,
                                                  only={"BROAD 07"})
    rec = load_recording(path, name, "broad", truth_kind)
    g, a = rec.gyro_body_rad_s, rec.accel_body_m_s2
    out = VQF(1.0 / 285.714).updateBatch(np.ascontiguousarray(g), np.ascontiguousarray(a))
    up_vqf = up_from_quat_wxyz(out["quat6D"])[VQF_EQUIV_SKIP_SAMPLES:]
    up_lp = lowpass_tilt(rec.t_ns, g, a, out["bias"])[VQF_EQUIV_SKIP_SAMPLES:]
    ang = np.degrees(np.arccos(np.clip(np.sum(up_vqf * up_lp, axis=1), -1.0, 1.0)))
    assert ang.max() < VQF_EQUIV_TOL_DEG


def test_error_bins_rmse_and_shares():
    """Known tilt errors in two 1 s bins: each bin's RMSE, and shares that add up to the mean squared error."""
    t = np.arange(0, 2_000_000_000, 100_000_000, dtype=np.int64)  # 20 points, 10 per bin
    zeros = np.zeros(len(t))
    rec = Recording("x", "broad", "", t, np.zeros((len(t), 3)), np.zeros((len(t), 3)), np.eye(3), t, zeros, zeros,
                    "instantaneous")
    err_deg = np.where(t < 1_000_000_000, 1.0, 2.0)
    up = up_from_roll_pitch(np.radians(err_deg), zeros)
    bins = error_bins(rec, {"imu_inst": Estimate(t, up)}, 1.0, warmup_s=0.0)
    assert [b["t0_s"] for b in bins] == [0.0, 1.0] and [b["n"] for b in bins] == [10, 10]
    assert bins[0]["imu_inst"] == pytest.approx(1.0, abs=1e-9) and bins[1]["imu_inst"] == pytest.approx(2.0, abs=1e-9)
    assert "vqf" not in bins[0]  # rows without an estimate are left out
    total = sum(b["imu_inst_share"] for b in bins)
    assert total == pytest.approx(float(np.mean(err_deg**2)), abs=1e-9)
    with pytest.raises(ValueError):
        error_bins(rec, {}, 0.0)
