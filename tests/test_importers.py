"""Importers on the real files in ../shared/data: message counts, units, frames and truth against the accelerometer."""

from __future__ import annotations

import json
import math
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from fusion.conventions import GRAVITY_M_S2, R_from_quat_xyzw, gravity_dir_body, roll_pitch_from_accel
from fusion.types import ImuSample
from logs import contract as c
from logs.reader import LogReader, LogWarning, read_metadata, topic_summary
from logs.samples import CameraInfo, ImageFrame
from tools.cli import main
from tools.importers.broad import BROAD_GYRO_LAG_SAMPLES, gyro_lag_samples, import_broad, load_trial
from tools.importers.common import eval_intervals_ns
from tools.importers.csv_imu import import_csv, normalise_name, parse_time_ns
from tools.importers.euroc import import_euroc

BROAD_TRIALS = ["07_undisturbed_fast_rotation_B", "16_undisturbed_fast_translation_B", "21_undisturbed_fast_combined"]
BROAD_RATE_HZ = 2000.0 / 7.0  # 285.714 Hz, one sample every 3.5 ms
BROAD_TRUTH_STEP = 6  # ceil(285.7 / 50)

# BROAD's README: accel vs optical gravity at quasi-static samples, median 0.33-0.38 deg, p95 < 0.8 deg
QUASI_STATIC_GYRO_RAD_S = 0.05
QUASI_STATIC_ACCEL_M_S2 = 0.1
BROAD_STATIC_MEDIAN_TOL_DEG = 0.5
BROAD_STATIC_P95_TOL_DEG = 1.0
# gravity direction before the trial starts (IMU lying still, z up): within 2 deg of +z (a wrong axis would be
# 90 or 180 deg off; the support is not exactly level: 1.08 deg measured on trial 16)
AT_REST_UP_TOL_DEG = 2.0
# BROAD's gyro lag behind motion capture, measured 1.25 samples on 07, 16 and 21 (quarter-sample grid): the
# importer's one-sample re-alignment must stay the nearest integer to the measurement
BROAD_GYRO_LAG_RANGE = (0.75, 1.75)
# rms gyro - mocap rate difference at the best shift over unshifted: 0.46 / 0.61 / 0.78 measured (07 / 16 / 21)
BROAD_GYRO_LAG_RMS_RATIO_MAX = 0.85
# EuRoC at rest on the floor (first 1-4 s): accel vs OpenVINS GT within 0.4 deg measured; 1 deg allowed
EUROC_REST_TOL_DEG = 1.0
EUROC_REST_WINDOW_S = (1.0, 4.0)
# the original Vicon GT file disagrees with the accelerometer by ~3 deg of roll at rest (why it is not default)
EUROC_ORIGINAL_GT_MIN_ERR_DEG = 2.0


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    return math.degrees(math.atan2(float(np.linalg.norm(np.cross(a, b))), float(a @ b)))


def _read(path: Path) -> dict[str, list]:
    out: dict[str, list] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error", LogWarning)
        for r in LogReader(path).records():
            out.setdefault(r.topic, []).append(r)
    return out


def _R_base_from_imu(recs: dict[str, list]) -> np.ndarray:
    (tf_rec,) = recs[c.TOPIC_TF_STATIC]
    (tr,) = [t for t in tf_rec.value if t.parent == c.FRAME_BASE and t.child == c.FRAME_IMU]
    return R_from_quat_xyzw(tr.quat_xyzw)


def _imu_arrays(recs: dict[str, list]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    imu = [r.value for r in recs[c.TOPIC_IMU]]
    assert all(isinstance(s, ImuSample) for s in imu)
    return (np.array([s.t_ns for s in imu]), np.array([s.gyro_rad_s for s in imu]),
            np.array([s.accel_m_s2 for s in imu]))


def _truth_arrays(recs: dict[str, list]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tr = [r.value for r in recs[c.TOPIC_TRUTH]]
    return np.array([v.t_ns for v in tr]), np.array([v.x for v in tr]), np.array([v.y for v in tr])


# -- BROAD ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module", params=BROAD_TRIALS)
def broad_log(request, data_dir, tmp_path_factory):
    src = data_dir / "broad_imu_attitude" / f"{request.param}.mat"
    out = tmp_path_factory.mktemp("broad") / f"{request.param}.mcap"
    summary = import_broad(src, out)
    mat = scipy.io.loadmat(src, squeeze_me=True)
    return summary, _read(out), mat, out


def test_broad_counts_units_and_stamps(broad_log):
    summary, recs, mat, _ = broad_log
    lag = BROAD_GYRO_LAG_SAMPLES
    n = len(mat["imu_gyr"]) - lag
    assert len(recs[c.TOPIC_IMU]) == n == summary.counts[c.TOPIC_IMU]
    assert len(recs[c.TOPIC_TRUTH]) == math.ceil(n / BROAD_TRUTH_STEP)
    assert len(recs[c.TOPIC_TF_STATIC]) == 1
    t, gyro, accel = _imu_arrays(recs)
    # units: the samples are BROAD's rad/s and m/s^2 unchanged, one every 3.5 ms; the gyro re-aligned by `lag`
    np.testing.assert_array_equal(gyro, mat["imu_gyr"][lag:])
    np.testing.assert_array_equal(accel, mat["imu_acc"][:n])
    assert float(mat["sampling_rate"]) == pytest.approx(BROAD_RATE_HZ)
    assert np.all(np.diff(t) == 3_500_000)
    assert abs(np.median(np.linalg.norm(accel, axis=1)) - GRAVITY_M_S2) < 0.2


def test_broad_gravity_on_plus_z_at_rest(broad_log):
    _, recs, _, _ = broad_log
    _, _, accel = _imu_arrays(recs)
    R = _R_base_from_imu(recs)
    f_base = R @ accel[:500].mean(axis=0)  # the IMU lies still before each trial
    assert _angle_deg(f_base, [0, 0, 1]) < AT_REST_UP_TOL_DEG
    assert f_base[2] > 9.7


def test_broad_truth_matches_accelerometer_when_quasi_static(broad_log):
    _, recs, mat, _ = broad_log
    t_tr, roll, pitch = _truth_arrays(recs)
    idx = np.arange(0, len(mat["imu_gyr"]) - BROAD_GYRO_LAG_SAMPLES, BROAD_TRUTH_STEP)
    gyro, accel = mat["imu_gyr"][idx], mat["imu_acc"][idx]
    ok = np.isfinite(roll)
    qs = ok & (np.linalg.norm(gyro, axis=1) < QUASI_STATIC_GYRO_RAD_S) & (
        np.abs(np.linalg.norm(accel, axis=1) - GRAVITY_M_S2) < QUASI_STATIC_ACCEL_M_S2)
    assert qs.sum() > 500
    err = np.array([_angle_deg(gravity_dir_body(r, p), a) for r, p, a in zip(roll[qs], pitch[qs], accel[qs],
                                                                           strict=True)])
    assert np.median(err) < BROAD_STATIC_MEDIAN_TOL_DEG
    assert np.percentile(err, 95) < BROAD_STATIC_P95_TOL_DEG


def test_broad_nan_truth_and_movement_mask(broad_log):
    summary, recs, mat, out = broad_log
    _, roll, _ = _truth_arrays(recs)
    idx = np.arange(0, len(mat["imu_gyr"]) - BROAD_GYRO_LAG_SAMPLES, BROAD_TRUTH_STEP)
    untracked = np.isnan(mat["opt_quat"][idx, 0])
    assert untracked.sum() > 0
    np.testing.assert_array_equal(np.isnan(roll), untracked)
    assert summary.truth_nan == untracked.sum()
    intervals = eval_intervals_ns(read_metadata(out))
    assert intervals is not None
    t_ns = np.array([r.t_ns for r in recs[c.TOPIC_IMU]])
    in_mask = np.zeros(len(t_ns), bool)
    for a, b in intervals:
        in_mask |= (t_ns >= a) & (t_ns <= b)
    np.testing.assert_array_equal(in_mask, mat["movement"].astype(bool)[:len(t_ns)])


@pytest.mark.parametrize("trial", BROAD_TRIALS)
def test_broad_gyro_lag_is_measured_one_sample(data_dir, trial):
    """The importer's gyro re-alignment is justified by the data: the gyro matches the motion capture's body
    rate best about one sample later (1.25 measured), on every trial, far better than unshifted."""
    d = load_trial(data_dir / "broad_imu_attitude" / f"{trial}.mat")
    lag, shifts, rms = gyro_lag_samples(d["gyr"], d["quat_wxyz"], float(d["rate_hz"]))
    assert BROAD_GYRO_LAG_RANGE[0] <= lag <= BROAD_GYRO_LAG_RANGE[1]
    assert round(lag) == BROAD_GYRO_LAG_SAMPLES
    assert rms[np.argmin(np.abs(shifts - lag))] < BROAD_GYRO_LAG_RMS_RATIO_MAX * rms[np.argmin(np.abs(shifts))]


def test_broad_gyro_lag_zero_writes_the_data_as_published(data_dir, tmp_path):
    src = data_dir / "broad_imu_attitude" / f"{BROAD_TRIALS[0]}.mat"
    out = tmp_path / "b.mcap"
    summary = import_broad(src, out, gyro_lag_samples=0)
    mat = scipy.io.loadmat(src, squeeze_me=True)
    _, gyro, accel = _imu_arrays(_read(out))
    assert summary.counts[c.TOPIC_IMU] == len(mat["imu_gyr"])
    np.testing.assert_array_equal(gyro, mat["imu_gyr"])
    np.testing.assert_array_equal(accel, mat["imu_acc"])
    with pytest.raises(ValueError, match="gyro_lag_samples"):
        import_broad(src, tmp_path / "c.mcap", gyro_lag_samples=-1)


def _synthetic_broad(path: Path, n: int) -> dict[str, np.ndarray]:
    """A BROAD-shaped trial whose every sample differs: gyro/accel rows numbered, roll k * 0.5 deg about x,
    movement on for samples 7..19 and 30..n-1."""
    k = np.arange(n, dtype=float)
    half = np.radians(0.5 * k) / 2.0
    quat = np.column_stack([np.cos(half), np.sin(half), np.zeros(n), np.zeros(n)])  # w x y z
    mov = np.zeros(n, dtype=np.uint8)
    mov[7:20] = 1
    mov[30:] = 1
    mat = {"imu_gyr": np.column_stack([k, k + 0.25, k + 0.5]) * 1e-3, "imu_acc": np.column_stack([k, -k, k + 9.8]),
           "opt_quat": quat, "sampling_rate": BROAD_RATE_HZ, "movement": mov}
    scipy.io.savemat(path, mat)
    return mat


SYNTH_ROLL_TOL_RAD = 1e-9


def test_broad_shift_keeps_accelerometer_truth_and_mask_on_their_stamps(tmp_path):
    """Message k: imu_gyr[k + lag] with imu_acc[k] at stamp k / rate; truth row k = opt_quat[k] (a one-sample
    slip is 0.5 deg here); the movement mask on the published stamps; the last `lag` samples dropped."""
    from tools.importers.broad import truth_roll_pitch
    from tools.importers.common import intervals_from_mask

    n = 40
    mat = _synthetic_broad(tmp_path / "s.mat", n)
    for lag in (0, 1, 2):
        out = tmp_path / f"s{lag}.mcap"
        summary = import_broad(tmp_path / "s.mat", out, gyro_lag_samples=lag)
        recs = _read(out)
        t, gyro, accel = _imu_arrays(recs)
        m = n - lag
        assert summary.counts[c.TOPIC_IMU] == len(t) == m
        np.testing.assert_array_equal(t, np.rint(np.arange(m) * (1e9 / BROAD_RATE_HZ)).astype(np.int64))
        np.testing.assert_array_equal(gyro, mat["imu_gyr"][lag:])
        np.testing.assert_array_equal(accel, mat["imu_acc"][:m])
        t_tr, roll, _ = _truth_arrays(recs)
        idx = np.arange(0, m, BROAD_TRUTH_STEP)
        np.testing.assert_array_equal(t_tr, t[idx])
        np.testing.assert_allclose(roll, truth_roll_pitch(mat["opt_quat"][idx])[0], rtol=0, atol=SYNTH_ROLL_TOL_RAD)
        np.testing.assert_allclose(np.abs(roll), np.radians(0.5 * idx), rtol=0, atol=SYNTH_ROLL_TOL_RAD)
        intervals = eval_intervals_ns(read_metadata(out))
        assert intervals == [tuple(iv) for iv in intervals_from_mask(t, mat["movement"][:m].astype(bool))]
        assert intervals[0] == (int(t[7]), int(t[19])) and intervals[-1] == (int(t[30]), int(t[m - 1]))
        assert json.loads(read_metadata(out)["fieldroll.import"]["gyro_lag_samples"]) == lag


def test_gyro_lag_needs_one_gyro_row_per_quaternion_row():
    q = np.tile([1.0, 0.0, 0.0, 0.0], (200, 1))
    with pytest.raises(ValueError, match="imu_gyr: shape"):
        gyro_lag_samples(np.zeros((199, 3)), q, BROAD_RATE_HZ)
    with pytest.raises(ValueError, match="fewer than 100"):
        gyro_lag_samples(np.zeros((200, 3)), np.where(np.arange(200)[:, None] % 2 == 0, q, np.nan), BROAD_RATE_HZ)


def test_broad_trial_too_short_for_the_shift_is_a_one_line_error(tmp_path):
    _synthetic_broad(tmp_path / "s.mat", 2)
    import_broad(tmp_path / "s.mat", tmp_path / "ok.mcap", gyro_lag_samples=1)  # one sample left: written
    with pytest.raises(ValueError, match=r"s\.mat: field imu_gyr has 2 samples"):
        import_broad(tmp_path / "s.mat", tmp_path / "b.mcap", gyro_lag_samples=2)


# -- EuRoC ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def euroc_log(data_dir, tmp_path_factory):
    src = data_dir / "euroc_v1_01_easy"
    out = tmp_path_factory.mktemp("euroc") / "v1_01.mcap"
    summary = import_euroc(src, out)
    return summary, _read(out), src


def _rest_window(t_ns: np.ndarray) -> np.ndarray:
    t_s = (t_ns - t_ns[0]) / 1e9
    return (t_s >= EUROC_REST_WINDOW_S[0]) & (t_s < EUROC_REST_WINDOW_S[1])


def test_euroc_counts_and_camera(euroc_log):
    summary, recs, src = euroc_log
    assert len(recs[c.TOPIC_IMU]) == 29120
    assert len(recs[c.TOPIC_IMAGE_COMPRESSED]) == 95
    assert len(recs[c.TOPIC_TRUTH]) == 2895  # OpenVINS GT at 20 Hz, not decimated
    assert len(recs[c.TOPIC_CAMERA_INFO]) == 5
    img = recs[c.TOPIC_IMAGE_COMPRESSED][3].value
    assert isinstance(img, ImageFrame) and "png" in img.format
    assert img.data == (src / "mav0/cam0/data" / f"{img.t_ns}.png").read_bytes()  # verbatim PNG
    info = recs[c.TOPIC_CAMERA_INFO][0].value
    assert isinstance(info, CameraInfo) and (info.width, info.height) == (752, 480)
    np.testing.assert_allclose(info.K[[0, 1, 0, 1], [0, 1, 2, 2]], [458.654, 457.296, 367.215, 248.375])
    np.testing.assert_allclose(info.D[:4], [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05])


def test_euroc_units_and_body_frame(euroc_log):
    _, recs, src = euroc_log
    t, gyro, accel = _imu_arrays(recs)
    raw = np.loadtxt(src / "mav0/imu0/data.csv", delimiter=",", comments="#")
    np.testing.assert_array_equal(t, raw[:, 0].astype(np.int64))
    np.testing.assert_array_equal(gyro, raw[:, 1:4])  # rad/s as recorded, IMU frame
    R = _R_base_from_imu(recs)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    rest = _rest_window(t)
    f_base = R @ accel[rest].mean(axis=0)
    assert _angle_deg(f_base, [0, 0, 1]) < EUROC_REST_TOL_DEG  # level at rest by construction of base_link
    # the IMU's x axis carries gravity: base z is (close to) IMU x
    assert (R.T @ [0, 0, 1])[0] > 0.9
    # the camera looks forward along base x, level, no sideways component
    (tf_rec,) = recs[c.TOPIC_TF_STATIC]
    (cam,) = [tr for tr in tf_rec.value if tr.child == c.FRAME_CAMERA_OPTICAL]
    axis = R_from_quat_xyzw(cam.quat_xyzw)[:, 2]
    assert axis[0] > 0.9 and abs(axis[1]) < 0.05


def test_euroc_truth_matches_accelerometer_at_rest(euroc_log):
    _, recs, _ = euroc_log
    t, _, accel = _imu_arrays(recs)
    R = _R_base_from_imu(recs)
    t_tr, roll, pitch = _truth_arrays(recs)
    assert np.all(np.isfinite(roll)) and np.all(np.abs(roll) < math.radians(30))
    r_acc, p_acc = roll_pitch_from_accel(R @ accel[_rest_window(t)].mean(axis=0))
    sel = _rest_window(t_tr)
    assert sel.sum() >= 50
    assert abs(math.degrees(np.mean(roll[sel]) - r_acc)) < EUROC_REST_TOL_DEG
    assert abs(math.degrees(np.mean(pitch[sel]) - p_acc)) < EUROC_REST_TOL_DEG


def test_euroc_original_vicon_gt_is_worse_at_rest(data_dir, tmp_path):
    src = data_dir / "euroc_v1_01_easy"
    out = tmp_path / "orig.mcap"
    import_euroc(src, out, gt_path=src / "groundtruth_openvins/V1_01_easy_original.txt", images=False)
    recs = _read(out)
    assert c.TOPIC_IMAGE_COMPRESSED not in recs
    t, _, accel = _imu_arrays(recs)
    t_tr, roll, pitch = _truth_arrays(recs)
    assert len(t_tr) == math.ceil(28712 / 4)  # 200 Hz GT decimated to 50 Hz
    r_acc, p_acc = roll_pitch_from_accel(_R_base_from_imu(recs) @ accel[_rest_window(t)].mean(axis=0))
    sel = _rest_window(t_tr) & (t_tr > t_tr[0])
    err = math.degrees(math.hypot(np.mean(roll[sel]) - r_acc, np.mean(pitch[sel]) - p_acc))
    assert err > EUROC_ORIGINAL_GT_MIN_ERR_DEG


# -- CSV --------------------------------------------------------------------------------------------------
CSV_SECONDS = 20.0
CSV_ROUNDTRIP_GYRO_TOL_RAD_S = 1e-9
CSV_ROUNDTRIP_ACCEL_TOL_M_S2 = 1e-8
CSV_ROUNDTRIP_ANGLE_TOL_RAD = 1e-9


def _broad_csv(data_dir: Path, path: Path, *, flip: bool = False,
               seconds: float = CSV_SECONDS) -> dict[str, np.ndarray]:
    """A logger-style CSV (deg/s, g, deg, blank truth cells) of the first seconds of BROAD trial 21."""
    from tools.importers.broad import truth_roll_pitch

    mat = scipy.io.loadmat(data_dir / "broad_imu_attitude" / f"{BROAD_TRIALS[2]}.mat", squeeze_me=True)
    n = int(seconds * BROAD_RATE_HZ)
    gyr, acc = mat["imu_gyr"][:n].copy(), mat["imu_acc"][:n].copy()
    if flip:  # IMU mounted upside down (rotated 180 deg about x): y and z change sign
        gyr[:, 1:] *= -1
        acc[:, 1:] *= -1
    roll, pitch = truth_roll_pitch(mat["opt_quat"][:n])
    lines = ["# exported by a data logger", "time [s],gyro_x_deg_s,gyro_y_deg_s,gyro_z_deg_s,acc_x_g,acc_y_g,acc_z_g,"
             "roll_deg,pitch_deg,temperature_c"]
    for k in range(n):
        t = f"{k * 0.0035:.4f}"
        g = ",".join(repr(float(v)) for v in np.degrees(gyr[k]))
        a = ",".join(repr(float(v)) for v in acc[k] / GRAVITY_M_S2)
        tr = f"{math.degrees(roll[k])!r},{math.degrees(pitch[k])!r}" if k % 10 == 0 else ","
        lines.append(f"{t},{g},{a},{tr},21.5")
    path.write_text("\n".join(lines) + "\n")
    return {"gyr": mat["imu_gyr"][:n], "acc": mat["imu_acc"][:n], "roll": roll, "pitch": pitch, "n": np.array(n)}


def test_csv_units_and_truth_roundtrip(data_dir, tmp_path):
    src, out = tmp_path / "log.csv", tmp_path / "log.mcap"
    ref = _broad_csv(data_dir, src)
    summary = import_csv(src, out)
    assert "temperature_c" in " ".join(summary.notes)  # the ignored column is reported, not dropped silently
    recs = _read(out)
    t, gyro, accel = _imu_arrays(recs)
    n = int(ref["n"])
    assert len(t) == n
    np.testing.assert_array_equal(t, np.arange(n) * 3_500_000)
    np.testing.assert_allclose(gyro, ref["gyr"], atol=CSV_ROUNDTRIP_GYRO_TOL_RAD_S, rtol=0)
    np.testing.assert_allclose(accel, ref["acc"], atol=CSV_ROUNDTRIP_ACCEL_TOL_M_S2, rtol=0)
    np.testing.assert_array_equal(_R_base_from_imu(recs), np.eye(3))
    t_tr, roll, pitch = _truth_arrays(recs)
    # readings every 10th row = 28.6 Hz, below 50 Hz: all kept; NaN (untracked) readings stay NaN
    assert len(t_tr) == math.ceil(n / 10)
    np.testing.assert_allclose(roll, ref["roll"][::10], atol=CSV_ROUNDTRIP_ANGLE_TOL_RAD, rtol=0)
    np.testing.assert_allclose(pitch, ref["pitch"][::10], atol=CSV_ROUNDTRIP_ANGLE_TOL_RAD, rtol=0)
    assert summary.truth_nan == int(np.isnan(ref["roll"][::10]).sum()) > 0


def test_csv_mount_rotation_puts_gravity_on_plus_z(data_dir, tmp_path):
    src, out = tmp_path / "flipped.csv", tmp_path / "flipped.mcap"
    _broad_csv(data_dir, src, flip=True)
    import_csv(src, out, mount_rpy_deg=(180.0, 0.0, 0.0))
    recs = _read(out)
    _, _, accel = _imu_arrays(recs)
    assert accel[:500, 2].mean() < -9.7  # recorded upside down
    assert _angle_deg(_R_base_from_imu(recs) @ accel[:500].mean(axis=0), [0, 0, 1]) < AT_REST_UP_TOL_DEG


def test_csv_header_and_time_parsing():
    assert normalise_name("Gyro_X [deg/s]") == "gyro_x_deg_s"
    assert normalise_name(" accel_z (m/s^2)") == "accel_z_m_s2"
    assert normalise_name("t_ns") == "t_ns"
    assert parse_time_ns("1403715273.262142976", 1_000_000_000) == 1403715273262142976
    assert parse_time_ns("12.5", 1_000_000) == 12_500_000
    assert parse_time_ns("-0.0000000015", 1_000_000_000) == -2
    assert parse_time_ns("1e-3", 1_000_000_000) == 1_000_000


@pytest.mark.parametrize(("text", "message"), [
    ("t_s,gyro_x_rad_s,gyro_y_rad_s,accel_x_m_s2,accel_y_m_s2,accel_z_m_s2\n0,0,0,0,0,9.8\n", "gyro_z"),
    ("t_s,gyro_x_rad_s,gyro_y_rad_s,gyro_z_rad_s,accel_x_m_s2,accel_y_m_s2,accel_z_m_s2\n"
     "0,0,0,0,0,0,9.8\n0,0,0,0,0,0,9.8\n", "line 3, column t_s: time does not increase"),
    ("t_s,gyro_x_rad_s,gyro_y_rad_s,gyro_z_rad_s,accel_x_m_s2,accel_y_m_s2,accel_z_m_s2\n"
     "0,0,0,0,0,0,9.8\n0.01,0,x,0,0,0,9.8\n", "line 3, column gyro_y_rad_s"),
    ("t_s,gyro_x_rad_s,gyro_y_rad_s,gyro_z_rad_s,accel_x_m_s2,accel_y_m_s2,accel_z_g\n0,0,0,0,0,0,9.8\n",
     "mix units"),
    ("t_s,gyro_x_rad_s,gyro_y_rad_s,gyro_z_rad_s,accel_x_m_s2,accel_y_m_s2,accel_z_m_s2,roll_deg\n0,0,0,0,0,0,9.8,1\n",
     "roll without its partner"),
    ("t_s,gyro_x_rad_s,gyro_y_rad_s,gyro_z_rad_s,accel_x_m_s2,accel_y_m_s2,accel_z_m_s2\n0,0,0,0,0,0,1.0\n",
     r"column accel_x_m_s2: median acceleration magnitude 1 m/s\^2 .* \(try _g\)"),
])
def test_csv_errors_name_file_line_and_column(tmp_path, text, message):
    src = tmp_path / "bad.csv"
    src.write_text(text)
    with pytest.raises(ValueError, match=message) as ei:
        import_csv(src, tmp_path / "bad.mcap")
    assert str(src) in str(ei.value) and "\n" not in str(ei.value)
    assert not (tmp_path / "bad.mcap").exists()


# -- CLI --------------------------------------------------------------------------------------------------
def test_cli_import_json_and_refuses_to_overwrite(data_dir, tmp_path, capsys):
    src, out = tmp_path / "short.csv", tmp_path / "short.mcap"
    _broad_csv(data_dir, src, seconds=2.0)
    assert main(["import", "csv", str(src), "-o", str(out), "--json", "--truth-max-hz", "10"]) == 0
    obj = json.loads(capsys.readouterr().out)
    n = int(2.0 * BROAD_RATE_HZ)
    assert obj["counts"][c.TOPIC_IMU] == n
    # readings every 10th row (28.6 Hz) decimated by ceil(28.6 / 10) = 3 to 9.5 Hz
    assert obj["counts"][c.TOPIC_TRUTH] == math.ceil(math.ceil(n / 10) / 3)
    assert obj["truth_hz"] == pytest.approx(BROAD_RATE_HZ / 30, rel=1e-3)
    assert main(["import", "csv", str(src), "-o", str(out)]) == 1
    assert "--force" in capsys.readouterr().err
    assert main(["import", "csv", str(src), "-o", str(out), "--force", "--mount-rpy-deg", "0", "0", "90"]) == 0


@pytest.mark.parametrize("fmt, option", [("csv", ["--gyro-lag-samples", "0"]), ("broad", ["--gt", "gt.csv"]),
                                         ("csv", ["--no-images"]), ("euroc", ["--mount-rpy-deg", "0", "0", "90"])])
def test_cli_import_rejects_an_option_of_another_format(tmp_path, capsys, fmt, option):
    out = tmp_path / "never.mcap"
    assert main(["import", fmt, str(tmp_path / "missing"), "-o", str(out), *option]) == 2  # bad usage (issue 2: exit 2)
    err = capsys.readouterr().err.strip()
    assert option[0] in err and f"not {fmt}" in err and "\n" not in err
    assert not out.exists()


# -- ROS 2 bags need no import ------------------------------------------------------------------------------
def test_remap_reads_real_ros2_imu_bags_as_contract_samples(data_dir):
    files = sorted((data_dir / "mcap_samples" / "converted_real_imu").glob("*/*.mcap"))
    assert len(files) == 4
    for f in files:
        imu_topics = [t for t, (ty, _) in topic_summary(f).items() if ty == c.TYPE_IMU]
        assert len(imu_topics) == 1, f
        (topic,) = imu_topics
        expected = topic_summary(f)[topic][1]
        rd = LogReader(f, remap={topic: c.TOPIC_IMU})
        samples = [r for r in rd.records([c.TOPIC_IMU])]
        assert len(samples) == expected > 1000, f
        assert all(r.topic == c.TOPIC_IMU and isinstance(r.value, ImuSample) for r in samples)
        acc = np.array([r.value.accel_m_s2 for r in samples])
        assert np.all(np.isfinite(acc))
        # m/s^2: the specific-force magnitude sits at g (hand-moved razor included, median)
        assert abs(np.median(np.linalg.norm(acc, axis=1)) - GRAVITY_M_S2) < 0.6, f
        stamps = [r.t_ns for r in samples]
        assert stamps == sorted(stamps), f


# -- the estimator consumes the importers' /tf_static as intended -------------------------------------------------
REPLAY_REST_TOL_DEG = 1.0


def test_replay_estimator_uses_the_imported_mount_rotation(data_dir, tmp_path):
    """EuRoC's first 4 s at rest (IMU x up) through the CSV importer with the EuRoC body-frame rotation as
    --mount-rpy-deg: replay's imu estimator must come out level-ish, as the accelerometer in base_link says.

    The gyro is corrected by OpenVINS' bias estimate first: the ADIS16448 has a 4.4 deg/s bias on the axis that
    becomes base x (roll), which is the estimator's business, not the frames' (see the anchors bench)."""
    from fusion.conventions import euler_from_R
    from tools.importers.euroc import base_from_imu, find_mav0, load_camera, load_groundtruth
    from tools.replay import ReplayConfig, compute_estimates

    src = data_dir / "euroc_v1_01_easy"
    mav0 = find_mav0(src)
    _, q = load_groundtruth(src / "groundtruth_openvins/V1_01_easy.csv")
    R = base_from_imu(R_from_quat_xyzw(q[0]), np.asarray(load_camera(mav0)["T_S_cam"])[:3, :3])
    r, p, y = (math.degrees(v) for v in euler_from_R(R))
    raw = np.loadtxt(mav0 / "imu0/data.csv", delimiter=",", comments="#")[:800]  # 4 s at rest
    gt = np.loadtxt(src / "groundtruth_openvins/V1_01_easy.csv", delimiter=",", skiprows=1, max_rows=1)
    raw[:, 1:4] -= gt[11:14]  # bw_x, bw_y, bw_z at the first frame, rad/s
    lines = ["t_ns,gyro_x_rad_s,gyro_y_rad_s,gyro_z_rad_s,accel_x_m_s2,accel_y_m_s2,accel_z_m_s2"]
    lines += [f"{int(row[0])}," + ",".join(repr(float(v)) for v in row[1:]) for row in raw]
    csv_p, out = tmp_path / "euroc_rest.csv", tmp_path / "euroc_rest.mcap"
    csv_p.write_text("\n".join(lines) + "\n")
    import_csv(csv_p, out, mount_rpy_deg=(r, p, y))
    np.testing.assert_allclose(_R_base_from_imu(_read(out)), R, atol=1e-9)
    res = compute_estimates(str(out), ReplayConfig(), run_vision=False)
    first, last = res.imu_states[0], res.imu_states[-1]
    r0, p0 = roll_pitch_from_accel(R @ raw[:60, 4:7].mean(axis=0))  # the levelling window (init_s = 0.3 s)
    assert abs(math.degrees(first.roll_inst_rad - r0)) < REPLAY_REST_TOL_DEG
    assert abs(math.degrees(first.pitch_inst_rad - p0)) < REPLAY_REST_TOL_DEG
    r_acc, p_acc = roll_pitch_from_accel(R @ raw[200:, 4:7].mean(axis=0))
    assert abs(math.degrees(last.roll_inst_rad - r_acc)) < REPLAY_REST_TOL_DEG
    assert abs(math.degrees(last.pitch_inst_rad - p_acc)) < REPLAY_REST_TOL_DEG
    assert abs(math.degrees(last.roll_inst_rad)) < 2 * REPLAY_REST_TOL_DEG  # base_link is level at rest


def test_a_bad_cell_or_a_zero_quaternion_is_named_not_a_library_error(tmp_path):
    """The robustness audit: a non-numeric EuRoC cell gave Python's bare "could not convert string to float";
    a zero BROAD quaternion scipy's "Found zero norm quaternions" (neither named file or row)."""
    from tools.importers import broad, euroc

    csv_path = tmp_path / "data.csv"
    csv_path.write_text("#t,wx,wy,wz,ax,ay,az\n1000,0,0,0,0,0,9.8\n2000,0,xyz,0,0,0,9.8\n")
    with pytest.raises(ValueError, match=r"data\.csv: line 3, column 3: 'xyz' is not a number$"):
        euroc._read_numeric_csv(csv_path, 7)
    q = np.array([[1.0, 0, 0, 0], [0.0, 0, 0, 0], [1.0, 0, 0, 0]])  # the middle row: tracking lost, like NaN
    roll, _ = broad.truth_roll_pitch(q)
    assert roll[0] == 0.0 and math.isnan(roll[1]) and roll[2] == 0.0
    assert np.isnan(broad.body_rate_from_quat(q, 100.0)).all()
