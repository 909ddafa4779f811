"""The field simulator: physics consistency, rendering against the exact homography, and the written log."""

from __future__ import annotations

import dataclasses
import json
import math
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from fusion import conventions as cv
from logs import contract as c
from logs.reader import LogReader
from tools import simulator as sim
from tools.cli import main

ROT_TOL = 1e-9
GYRO_FD_TOL_RAD_S = 1e-5  # exact body rate vs finite-difference rotation at 5 kHz
ACCEL_FD_TOL_M_S2 = 2e-3  # exact specific force vs finite-difference IMU position at 5 kHz
PIXEL_TOL_PX = 0.3
RENDER_MEAN_ABS_TOL_DN = 3.0
RATE_TOL = 1e-6
INCLINOMETER_SPACING_TOL_M = 0.01
REST_ACCEL_TOL_M_S2 = 0.2  # bias (0.04 m/s^2 sigma) and scale errors of the default MEMS model
DURATION_S = 4.0
MIN_SIFT_INLIERS = 150
HOMOGRAPHY_TOL_PX = 0.3  # measured 0.02-0.13 px (mean over a ground grid) on the 24 pairs of seed 0


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory: pytest.TempPathFactory) -> tuple[sim.SimConfig, sim.SimSummary]:
    cfg = sim.SimConfig(duration_s=DURATION_S, seed=0)
    out = tmp_path_factory.mktemp("sim") / "field.mcap"
    return cfg, sim.simulate(cfg, out)


def _records(path: str) -> dict[str, list]:
    by_topic: dict[str, list] = defaultdict(list)
    for r in LogReader(path).records():
        by_topic[r.topic].append(r)
    return by_topic


# -- pure geometry ---------------------------------------------------------------------------------------------
def test_batch_rotations_match_conventions() -> None:
    rng = np.random.default_rng(1)
    roll, yaw = rng.uniform(-3, 3, 50), rng.uniform(-3, 3, 50)
    pitch = rng.uniform(-1.4, 1.4, 50)
    R = sim.R_world_from_body_batch(roll, pitch, yaw)
    r2, p2, y2 = sim.euler_from_R_batch(R)
    rates = rng.normal(0, 1, (50, 3))
    w = sim.body_rate_from_euler_rates(roll, pitch, rates[:, 0], rates[:, 1], rates[:, 2])
    for i in range(50):
        np.testing.assert_allclose(R[i], cv.R_world_from_body(roll[i], pitch[i], yaw[i]), atol=ROT_TOL)
        np.testing.assert_allclose([r2[i], p2[i], y2[i]], cv.euler_from_R(R[i]), atol=ROT_TOL)
        np.testing.assert_allclose(cv.euler_rates(roll[i], pitch[i], w[i]), rates[i], atol=ROT_TOL)


def test_camera_mount_looks_forward_and_down() -> None:
    cfg = sim.SimConfig(mount_pitch_deg=15.0)
    R_bo, p_cb = sim.camera_mount(cfg)
    down = math.radians(15.0)
    np.testing.assert_allclose(R_bo @ [0, 0, 1], [math.cos(down), 0, -math.sin(down)], atol=ROT_TOL)  # optical z
    np.testing.assert_allclose(R_bo @ [1, 0, 0], [0, -1, 0], atol=ROT_TOL)  # image x = right = body -y
    assert p_cb[2] == pytest.approx(1.5)


def test_plane_homography_transfers_ground_points() -> None:
    cfg = sim.SimConfig()
    traj = sim.Trajectory(cfg)
    K = cfg.K()
    Ra, pa = traj.camera_pose(1.0)
    Rb, pb = traj.camera_pose(1.6)
    H = sim.plane_homography(K, Ra, pa, Rb, pb)
    Ha = sim.ground_to_image_homography(K, Ra, pa)
    Hb = sim.ground_to_image_homography(K, Rb, pb)
    rng = np.random.default_rng(2)
    ground = np.column_stack([rng.uniform(3, 8, 20) + pa[0], rng.uniform(-2, 2, 20), np.ones(20)])
    xa = (Ha @ ground.T).T
    xb = (Hb @ ground.T).T
    xa, xb = xa[:, :2] / xa[:, 2:], xb[:, :2] / xb[:, 2:]
    # the same points by explicit pinhole projection of the world points into camera B
    Pw = np.column_stack([ground[:, :2], np.zeros(20)])
    pc = (Rb.T @ (Pw - pb).T).T
    uv = (K @ pc.T).T
    np.testing.assert_allclose(uv[:, :2] / uv[:, 2:], xb, atol=1e-6)
    xt = (H @ np.column_stack([xa, np.ones(20)]).T).T
    np.testing.assert_allclose(xt[:, :2] / xt[:, 2:], xb, atol=1e-6)


def test_rendered_frame_is_the_texture_warped_by_the_exact_homography() -> None:
    mpp = 0.01
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    R_bo, _ = sim.camera_mount(sim.SimConfig())
    R_wc = cv.R_world_from_body(math.radians(2.0), math.radians(-1.0), math.radians(3.0)) @ R_bo
    p_c = np.array([0.3, 0.1, 1.5])
    H = sim.ground_to_image_homography(K, R_wc, p_c)
    T = np.array([[mpp, 0, 0], [0, -mpp, 0], [0, 0, 1]])  # texture (col, row) -> ground (X, Y) = (col, -row) * mpp
    # a projected ground point: one bright marker at (X, Y) = (3.2, -0.4) m, texture pixel (320, 40)
    flat = np.full((512, 512, 3), 60, np.uint8)
    flat[38:43, 318:323] = 255
    out = sim.render_ground_view(sim.make_texture(flat, mpp), K, R_wc, p_c, 640, 480)
    x = H @ T @ np.array([320.0, 40.0, 1.0])
    u_exp, v_exp = x[0] / x[2], x[1] / x[2]
    v0, u0 = int(round(v_exp)), int(round(u_exp))
    win = np.clip(out[v0 - 8:v0 + 9, u0 - 8:u0 + 9, 1].astype(float) - 60.0, 0, None)
    vv, uu = np.mgrid[v0 - 8:v0 + 9, u0 - 8:u0 + 9]
    assert win.sum() > 0
    assert float((uu * win).sum() / win.sum()) == pytest.approx(u_exp, abs=PIXEL_TOL_PX)
    assert float((vv * win).sum() / win.sum()) == pytest.approx(v_exp, abs=PIXEL_TOL_PX)
    # a textured ground: where the footprint is finer than a texture pixel, the frame equals a perspective warp
    rng = np.random.default_rng(3)
    noise = cv2.GaussianBlur(rng.uniform(0, 255, (512, 512)).astype(np.float32), (0, 0), 3.0)
    img = cv2.cvtColor(np.clip((noise - noise.mean()) * 4 + 128, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    out = sim.render_ground_view(sim.make_texture(img, mpp), K, R_wc, p_c, 640, 480)
    warped = cv2.warpPerspective(img, H @ T, (640, 480), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    rows = slice(400, 480)
    diff = np.abs(out[rows].astype(float) - warped[rows].astype(float))
    assert float(diff.mean()) < RENDER_MEAN_ABS_TOL_DN
    assert float(np.abs(out[rows].astype(float) - 128).mean()) > 5 * RENDER_MEAN_ABS_TOL_DN  # not a flat image
    # the sky is featureless above the horizon
    assert float(out[:20, :, 0].std(axis=1).max()) < 2.0


def test_exposure_time_blurs_along_the_motion() -> None:
    sharp_cfg = sim.SimConfig(speed_kmh=7.2)
    blur_cfg = sim.SimConfig(speed_kmh=7.2, exposure_s=0.08, blur_samples=3)
    tex = sim.texture_for(sharp_cfg)
    traj = sim.Trajectory(sharp_cfg)
    kin = traj.sample([2.0])
    sharp = sim._render_exposure(sharp_cfg, traj, tex, 2.0, kin, 0)
    blurred = sim._render_exposure(blur_cfg, traj, tex, 2.0, kin, 0)
    lap = [float(cv2.Laplacian(cv2.cvtColor(x, cv2.COLOR_BGR2GRAY)[380:], cv2.CV_32F).var()) for x in (sharp, blurred)]
    assert lap[1] < 0.7 * lap[0]
    R_wc, p_c = traj.camera_pose(2.0)
    np.testing.assert_array_equal(sharp, sim.render_ground_view(tex, sharp_cfg.K(), R_wc, p_c, 640, 480))


# -- trajectory and IMU physics --------------------------------------------------------------------------------
def test_same_seed_same_truth_other_seed_differs() -> None:
    t = np.linspace(0, 20, 400)
    a = sim.Trajectory(sim.SimConfig(seed=5)).sample(t)
    b = sim.Trajectory(sim.SimConfig(seed=5)).sample(t)
    d = sim.Trajectory(sim.SimConfig(seed=6)).sample(t)
    np.testing.assert_array_equal(a.roll_inst_rad, b.roll_inst_rad)
    np.testing.assert_array_equal(a.p_base_world_m, b.p_base_world_m)
    assert np.abs(a.roll_rad - d.roll_rad).max() > math.radians(0.5)


def test_chunked_sampling_equals_one_pass() -> None:
    traj = sim.Trajectory(sim.SimConfig(duration_s=20, headland_turn=True))
    t = np.linspace(0, 20, 1000)
    whole = traj.sample(t)
    traj._SAMPLE_CHUNK = 128  # instance override: 8 chunks
    parts = traj.sample(t)
    for f in dataclasses.fields(sim.Kinematics):
        np.testing.assert_array_equal(getattr(parts, f.name), getattr(whole, f.name), err_msg=f.name)


def test_imu_is_the_exact_derivative_of_the_motion() -> None:
    cfg = sim.SimConfig(duration_s=40, headland_turn=True)
    traj = sim.Trajectory(cfg)
    dt = 2e-4
    assert sim.turn_start_s(cfg) == pytest.approx(15.0)
    for t0_s in (14.9, 19.0):  # the turn's ramp-up and its plateau, with vibration
        kin = traj.sample(np.arange(t0_s, t0_s + 0.4, dt))
        gyro, accel = sim.imu_true(cfg, kin)
        R = kin.R_world_from_body
        dR = np.einsum("nji,njk->nik", R[:-1], R[1:])
        w_fd = Rotation.from_matrix(dR).as_rotvec() / dt
        np.testing.assert_allclose(w_fd, 0.5 * (gyro[1:] + gyro[:-1]), atol=GYRO_FD_TOL_RAD_S)
        _, r = sim.imu_mount(cfg)
        p = kin.p_base_world_m + np.einsum("nij,j->ni", R, r)
        acc = (p[2:] - 2 * p[1:-1] + p[:-2]) / dt**2
        f_fd = np.einsum("nji,nj->ni", R[1:-1], acc - cv.G_WORLD_M_S2)
        np.testing.assert_allclose(f_fd, accel[1:-1], atol=ACCEL_FD_TOL_M_S2)


def test_imu_mounting_rotation_rotates_the_measurements() -> None:
    base = sim.SimConfig(duration_s=5)
    mounted = sim.SimConfig(duration_s=5, imu_mount_roll_deg=2.0, imu_mount_pitch_deg=-1.0, imu_mount_yaw_deg=90.0)
    kin = sim.Trajectory(base).sample(np.linspace(0, 5, 200))
    g0, a0 = sim.imu_true(base, kin)
    g1, a1 = sim.imu_true(mounted, kin)
    R_bi, _ = sim.imu_mount(mounted)
    np.testing.assert_allclose(g1, g0 @ R_bi, atol=1e-12)  # v_imu = R_imu_from_base v_base
    np.testing.assert_allclose(a1, a0 @ R_bi, atol=1e-12)
    np.testing.assert_allclose(R_bi @ [1, 0, 0], [0, 1, 0], atol=0.05)  # yaw 90: IMU x points left


def test_accelerometer_at_rest_and_level_reads_plus_g_on_z() -> None:
    cfg = sim.SimConfig(duration_s=5, speed_kmh=0, vibration=0, steering_amp_deg=0, roll_min_deg=0,
                        roll_max_deg=0, roll_roughness_deg=0, pitch_min_deg=0, pitch_max_deg=0)
    n = int(cfg.duration_s * cfg.imu_hz)
    kin = sim.Trajectory(cfg).sample(np.arange(n) / cfg.imu_hz)
    gyro, accel = sim.imu_true(cfg, kin)
    np.testing.assert_allclose(accel, np.tile([0, 0, cv.GRAVITY_M_S2], (n, 1)), atol=1e-9)
    np.testing.assert_allclose(gyro, 0, atol=1e-12)
    g_m, a_m = sim.imu_measured(gyro, accel, sim.draw_imu_errors(cfg, n))
    np.testing.assert_allclose(a_m.mean(axis=0), [0, 0, 9.81], atol=REST_ACCEL_TOL_M_S2)
    bias_deg_s = np.abs(np.degrees(g_m.mean(axis=0)))
    assert np.all((bias_deg_s > 0.15) & (bias_deg_s < 0.55))  # the configured 0.2..0.5 deg/s MEMS bias


def test_logged_imu_at_rest_and_level(tmp_path: Path) -> None:
    cfg = sim.SimConfig(duration_s=1.0, camera_hz=1.0, speed_kmh=0, vibration=0, steering_amp_deg=0,
                        roll_min_deg=0, roll_max_deg=0, roll_roughness_deg=0, pitch_min_deg=0, pitch_max_deg=0)
    summary = sim.simulate(cfg, tmp_path / "rest.mcap")
    imu = [r.value for r in LogReader(summary.path).records([c.TOPIC_IMU])]
    assert len(imu) == 200
    accel = np.array([s.accel_m_s2 for s in imu])
    np.testing.assert_allclose(accel.mean(axis=0), [0, 0, 9.81], atol=REST_ACCEL_TOL_M_S2)
    assert float(accel[:, 2].std()) < 0.05  # white noise only: 1.5e-3 * sqrt(200) = 0.02 m/s^2
    assert len(_records(summary.path)[c.TOPIC_TRUTH]) == 0  # no metre travelled, no inclinometer reading


def test_terrain_roll_spans_the_papers_range_and_changes_within_seconds() -> None:
    t = np.arange(0, 60, 0.05)
    for seed in range(5):
        kin = sim.Trajectory(sim.SimConfig(seed=seed)).sample(t)
        roll_deg = np.degrees(kin.roll_rad)
        assert roll_deg.min() >= -4.5 and roll_deg.max() <= 4.0
        assert roll_deg.max() - roll_deg.min() > 5.0
        change_5s = np.abs(roll_deg[100:] - roll_deg[:-100]).max()  # over 5 s
        assert change_5s > 2.0
        assert np.degrees(np.abs(kin.pitch_rad)).max() <= 1.5


def test_vibration_floor_and_its_scale() -> None:
    t = np.arange(0, 60, 0.01)
    kin = sim.Trajectory(sim.SimConfig()).sample(t)
    d = np.degrees(kin.roll_inst_rad - kin.roll_rad)
    assert 0.05 < np.abs(d).mean() < 0.15
    assert 0.2 < np.abs(d).max() < 0.45
    still = sim.Trajectory(sim.SimConfig(vibration=0)).sample(t)
    np.testing.assert_allclose(still.roll_inst_rad, still.roll_rad, atol=1e-15)


def test_headland_turn_is_a_180_deg_turn_at_20_deg_s() -> None:
    cfg = sim.SimConfig(duration_s=30, headland_turn=True)
    kin = sim.Trajectory(cfg).sample(np.arange(0, 30, 0.01))
    assert np.degrees(kin.yaw_rate_rad_s).max() >= 20.0
    assert np.degrees(kin.yaw_rad[-1] - kin.yaw_rad[0]) == pytest.approx(180.0, abs=3.0)
    with pytest.raises(ValueError, match="duration_s"):
        sim.SimConfig(duration_s=8, headland_turn=True)


def test_config_rejects_out_of_range_rates() -> None:
    with pytest.raises(ValueError, match="imu_hz"):
        sim.SimConfig(imu_hz=50)
    with pytest.raises(ValueError, match="camera_hz"):
        sim.SimConfig(camera_hz=20)


# -- the written log -------------------------------------------------------------------------------------------
def test_log_has_the_contract_topics_counts_and_rates(sim_log) -> None:
    cfg, summary = sim_log
    recs = _records(summary.path)
    n_imu = int(DURATION_S * cfg.imu_hz)
    n_cam = int(DURATION_S * cfg.camera_hz)
    expected = {c.TOPIC_IMU: n_imu, c.TOPIC_IMAGE_COMPRESSED: n_cam, c.TOPIC_CAMERA_INFO: int(DURATION_S),
                c.TOPIC_TF_STATIC: 1, sim.TOPIC_TRUTH_ATTITUDE: int(DURATION_S * cfg.truth_hz),
                sim.TOPIC_TRUTH_ATTITUDE_INST: int(DURATION_S * cfg.truth_hz),
                c.TOPIC_ODOM: int(DURATION_S * cfg.odom_hz)}
    for topic, n in expected.items():
        assert len(recs[topic]) == n, topic
        assert summary.messages[topic] == n
    for topic, rate in ((c.TOPIC_IMU, cfg.imu_hz), (c.TOPIC_IMAGE_COMPRESSED, cfg.camera_hz)):
        dt_s = np.diff([r.t_ns for r in recs[topic]]) / 1e9
        np.testing.assert_allclose(dt_s, 1.0 / rate, rtol=RATE_TOL)
    cam_delay_s = np.array([r.log_time_ns - r.t_ns for r in recs[c.TOPIC_IMAGE_COMPRESSED]]) / 1e9
    assert np.all((cam_delay_s >= 0.03 - 1e-9) & (cam_delay_s <= 0.06 + 1e-9))
    imu_delay_s = np.array([r.log_time_ns - r.t_ns for r in recs[c.TOPIC_IMU]]) / 1e9
    assert np.all((imu_delay_s >= 0.001 - 1e-9) & (imu_delay_s <= 0.002 + 1e-9))
    frame = recs[c.TOPIC_IMAGE_COMPRESSED][0].value
    assert frame.format == "jpeg" and frame.frame_id == c.FRAME_CAMERA_OPTICAL
    img = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (480, 640, 3)
    assert float(img[300:].std()) > 10.0  # textured ground in the lower part
    info = recs[c.TOPIC_CAMERA_INFO][0].value
    np.testing.assert_allclose(info.K, cfg.K())
    assert (info.width, info.height) == (640, 480)
    tfs = {t.child: t for t in recs[c.TOPIC_TF_STATIC][0].value}
    R_bo, p_cb = sim.camera_mount(cfg)
    cam = tfs[c.FRAME_CAMERA_OPTICAL]
    assert cam.parent == c.FRAME_BASE
    np.testing.assert_allclose(cv.R_from_quat_xyzw(cam.quat_xyzw), R_bo, atol=1e-9)
    np.testing.assert_allclose(cam.translation_m, p_cb)
    np.testing.assert_allclose(tfs[c.FRAME_IMU].translation_m, [0, 0, 1.2])
    # raw message fields the typed samples do not carry
    with open(summary.path, "rb") as f:
        _sch, ch, _msg, ros_msg = next(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=[c.TOPIC_IMU]))
    assert ros_msg.orientation_covariance[0] == -1.0
    assert ros_msg.header.frame_id == c.FRAME_IMU
    assert ch.message_encoding == "cdr"


def test_logged_frames_register_to_the_exact_homography(sim_log) -> None:
    """The texture carries enough features and the frames are consistent with the truth: SIFT + RANSAC between
    consecutive logged JPEG frames recovers the exact plane-induced homography of the true poses."""
    cfg, summary = sim_log
    frames = _records(summary.path)[c.TOPIC_IMAGE_COMPRESSED]
    traj = sim.Trajectory(cfg)
    sift = cv2.SIFT_create(1000)
    grid = np.float32([[u, v] for u in range(40, 640, 100) for v in range(260, 480, 50)]).reshape(-1, 1, 2)
    for i in (0, len(frames) - 2):
        a, b = (cv2.imdecode(np.frombuffer(f.value.data, np.uint8), cv2.IMREAD_GRAYSCALE) for f in frames[i:i + 2])
        ka, da = sift.detectAndCompute(a, None)
        kb, db = sift.detectAndCompute(b, None)
        good = [m for m, n in cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2) if m.distance < 0.75 * n.distance]
        pa = np.float32([ka[m.queryIdx].pt for m in good])
        pb = np.float32([kb[m.trainIdx].pt for m in good])
        H, inl = cv2.findHomography(pa, pb, cv2.RANSAC, 2.0)
        assert int(inl.sum()) >= MIN_SIFT_INLIERS
        ta, tb = ((f.t_ns - cfg.start_ns) / 1e9 for f in frames[i:i + 2])
        H_true = sim.plane_homography(cfg.K(), *traj.camera_pose(ta), *traj.camera_pose(tb))
        err = np.linalg.norm(cv2.perspectiveTransform(grid, H) - cv2.perspectiveTransform(grid, H_true), axis=2)
        assert float(err.mean()) < HOMOGRAPHY_TOL_PX


def test_log_metadata_reproduces_the_config(sim_log) -> None:
    cfg, summary = sim_log
    rd = LogReader(summary.path)
    for _ in rd.records([c.TOPIC_TF_STATIC]):
        pass
    md = rd.stats.metadata[sim.METADATA_NAME]
    assert sim.SimConfig.from_metadata(md) == cfg


def test_truth_topics_and_sidecar_agree(sim_log) -> None:
    cfg, summary = sim_log
    truth = sim.read_truth_csv(summary.truth_csv)
    assert len(truth["t_ns"]) == int(DURATION_S * cfg.imu_hz)
    traj = sim.Trajectory(cfg)
    kin = traj.sample((truth["t_ns"] - cfg.start_ns) / 1e9)
    np.testing.assert_allclose(truth["roll_inst_rad"], kin.roll_inst_rad, atol=1e-12)
    recs = _records(summary.path)
    att = recs[sim.TOPIC_TRUTH_ATTITUDE]
    t_att = np.array([r.t_ns for r in att])
    roll_att = np.array([r.value.x for r in att])
    np.testing.assert_allclose(roll_att, np.interp(t_att, truth["t_ns"], truth["roll_rad"]), atol=1e-9)


def test_inclinometer_every_metre_reads_vehicle_attitude_at_ruler_accuracy(sim_log) -> None:
    cfg, summary = sim_log
    incl = _records(summary.path)[c.TOPIC_TRUTH]
    truth = sim.read_truth_csv(summary.truth_csv)
    # distance travelled along the track from the sidecar (trapezoid on speed at the IMU rate)
    t_s = (truth["t_ns"] - truth["t_ns"][0]) / 1e9
    s_m = np.concatenate([[0.0], np.cumsum(0.5 * (truth["speed_m_s"][1:] + truth["speed_m_s"][:-1]) * np.diff(t_s))])
    t_incl = np.array([r.t_ns for r in incl])
    s_incl = np.interp(t_incl, truth["t_ns"], s_m)
    assert len(incl) == int(s_m[-1] / cfg.inclinometer_spacing_m)
    np.testing.assert_allclose(s_incl, cfg.inclinometer_spacing_m * np.arange(1, len(incl) + 1),
                               atol=INCLINOMETER_SPACING_TOL_M)
    kin = sim.Trajectory(cfg).sample((t_incl - cfg.start_ns) / 1e9)
    roll_deg = np.degrees([r.value.x for r in incl])
    pitch_deg = np.degrees([r.value.y for r in incl])
    np.testing.assert_allclose(roll_deg, np.round(roll_deg / 0.01) * 0.01, atol=1e-9)  # 0.01 deg display
    assert np.abs(roll_deg - np.degrees(kin.roll_rad)).max() <= 0.05 + 0.005 + 1e-9
    assert np.abs(pitch_deg - np.degrees(kin.pitch_rad)).max() <= 0.05 + 0.005 + 1e-9
    assert all(r.value.z == 0.0 for r in incl)


def test_identical_files_for_the_same_seed(tmp_path: Path) -> None:
    cfg = sim.SimConfig(duration_s=2.0, camera_hz=1.0, seed=0)  # seed 0: the texture cached by the fixture
    a = sim.simulate(cfg, tmp_path / "a.mcap")
    b = sim.simulate(cfg, tmp_path / "b.mcap")
    assert Path(a.path).read_bytes() == Path(b.path).read_bytes()
    assert Path(a.truth_csv).read_bytes() == Path(b.truth_csv).read_bytes()


def test_procedural_texture_is_deterministic_and_tiles() -> None:
    a = sim.procedural_texture(4, width_px=512, height_px=256, size_y_m=1.5)
    b = sim.procedural_texture(4, width_px=512, height_px=256, size_y_m=1.5)
    d = sim.procedural_texture(5, width_px=512, height_px=256, size_y_m=1.5)
    np.testing.assert_array_equal(a.image, b.image)
    assert np.abs(a.image.astype(int) - d.image.astype(int)).mean() > 5
    img = a.image.astype(float)
    # seamless: the jump across the wrap is like the jump between neighbouring columns / rows
    inner_x = np.abs(img[:, 1:] - img[:, :-1]).mean()
    inner_y = np.abs(img[1:] - img[:-1]).mean()
    assert np.abs(img[:, 0] - img[:, -1]).mean() < 2 * inner_x
    assert np.abs(img[0] - img[-1]).mean() < 2 * inner_y
    assert len(a.levels) > 3 and a.levels[-1].shape[0] * 2 ** (len(a.levels) - 1) == a.image.shape[0]


def test_real_photo_texture(tmp_path: Path, data_dir: Path) -> None:
    photo = data_dir / "cwfid_carrot_field" / "images" / "001_image.png"
    cfg = sim.SimConfig(duration_s=2.0, camera_hz=1.0, textures=(str(photo),), texture_m_per_px=0.002)
    tex = sim.texture_for(cfg)
    assert tex.image.shape[1] <= 1296 and tex.image.shape[1] > 1200  # cropped, not resized
    summary = sim.simulate(cfg, tmp_path / "photo.mcap")
    frames = _records(summary.path)[c.TOPIC_IMAGE_COMPRESSED]
    assert len(frames) == 2
    img = cv2.imdecode(np.frombuffer(frames[0].value.data, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert float(img[300:].std()) > 10.0
    with pytest.raises(ValueError, match="missing.png: no such file"):
        sim.load_texture([tmp_path / "missing.png"], 0.002)
    (tmp_path / "garbage.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="garbage.png: cannot read"):
        sim.load_texture([tmp_path / "garbage.png"], 0.002)


def test_cli_writes_json_and_refuses_to_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli.mcap"
    args = ["simulate", str(out), "--duration-s", "1.5", "--camera-hz", "2", "--imu-hz", "100", "--no-odom"]
    assert main(args + ["--json", "--set", "haze_m=300", "--set", "gyro_scale_error=0"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["messages"][c.TOPIC_IMU] == 150
    assert c.TOPIC_ODOM not in info["messages"]
    assert info["bytes"] == out.stat().st_size
    rd = LogReader(out)
    for _ in rd.records([c.TOPIC_TF_STATIC]):
        pass
    cfg = sim.SimConfig.from_metadata(rd.stats.metadata[sim.METADATA_NAME])
    assert (cfg.haze_m, cfg.gyro_scale_error, cfg.odom, cfg.imu_hz) == (300.0, 0.0, False, 100.0)
    assert main(["simulate", str(tmp_path / "x.mcap"), "--set", "haze=300"]) == 2  # bad usage (issue 2: exit 2)
    assert "unknown SimConfig parameter 'haze'" in capsys.readouterr().err
    assert main(["simulate", str(tmp_path / "x.mcap"), "--imu-hz", "50"]) == 2
    assert "imu_hz = 50.0: must be within 100..400 Hz" in capsys.readouterr().err
    for opt, msg in ((["--speed-kmh", "1e7"], "speed_kmh = 10000000.0: must be within 0..100 km/h"),  # had hung
                     (["--height-px", "0"], "height_px = 0: must be within 16..8192 px"),  # had named width_px
                     (["--vibration", "1e308"], "vibration = 1e+308: must be within 0..10")):
        assert main(["simulate", str(tmp_path / "x.mcap"), *opt]) == 2
        assert msg in capsys.readouterr().err
    assert not (tmp_path / "x.mcap").exists()
    assert main(args) == 1
    err = capsys.readouterr().err
    assert err.startswith("fieldroll: error:") and str(out) in err and len(err.strip().splitlines()) == 1


def test_missing_texture_is_one_line_naming_the_file(tmp_path: Path, capfd: pytest.CaptureFixture[str]) -> None:
    """Checked before OpenCV reads it (OpenCV would print its own warning line on stderr first)."""
    out = tmp_path / "x.mcap"
    assert main(["simulate", str(out), "--duration-s", "2", "--texture", str(tmp_path / "none.jpg")]) == 1
    err = capfd.readouterr().err.strip().splitlines()
    assert err == [f"fieldroll: error: texture {tmp_path / 'none.jpg'}: no such file"]
    assert not out.exists()


CANOPY_INLIER_DROP = 0.15  # measured: predicted-path inlier fraction 0.81 flat, 0.51 under a 0.4 m canopy


def test_crop_canopy_breaks_the_single_ground_plane() -> None:
    """``canopy_height_m``: a leaf layer above the ground over the rows hides part of it, and the two planes move
    differently between frames, so one homography explains a smaller share of the tracked points (as on the real
    maize video), while the flat field stays one plane."""
    from vision.register import register_pair, register_predicted, track_points

    flat = sim.SimConfig(speed_kmh=7.2)
    canopy = dataclasses.replace(flat, canopy_height_m=0.4)
    traj, tex = sim.Trajectory(flat), sim.texture_for(flat)
    frac = {}
    for cfg in (flat, canopy):
        a, b = (cv2.cvtColor(sim._render_exposure(cfg, traj, tex, t, traj.sample([t]), 0), cv2.COLOR_BGR2GRAY)
                for t in (2.0, 2.2))  # one frame period apart at 5 Hz
        if cfg is canopy:
            below = np.abs(a.astype(int) - cv2.cvtColor(sim._render_exposure(flat, traj, tex, 2.0, traj.sample([2.0]),
                                                                              0), cv2.COLOR_BGR2GRAY).astype(int)) > 8
            assert 0.2 < below[240:].mean() < 0.6  # the leaves cover part of the near field (cover 0.45 of the rows)
        g = register_pair(a, b)
        assert g.ok, g.reason
        r = register_predicted(track_points(a, max_points=300), a, b, g.H_b_from_a, (640, 480), (640, 480))
        assert r.ok, r.reason
        frac[cfg.canopy_height_m] = r.inliers / r.matches
    assert frac[0.4] < frac[0.0] - CANOPY_INLIER_DROP
    with pytest.raises(ValueError, match="canopy_height_m"):
        sim.SimConfig(canopy_height_m=1.2)  # less than 0.5 m below the 1.5 m camera
    with pytest.raises(ValueError, match="canopy_cover"):
        sim.SimConfig(canopy_height_m=0.4, canopy_cover=0.0)
