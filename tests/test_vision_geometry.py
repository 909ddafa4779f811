"""Pure geometry and image functions: rotation sign, exact plane-homography decomposition, masks, decoding."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from fusion.conventions import R_CAMBODY_FROM_OPTICAL, R_world_from_body, euler_from_R, rot_y
from vision.errors import ImageDecodeError
from vision.geometry import (
    body_rotation_from_camera,
    decompose_ground_homography,
    expected_ground_normal_cam,
    homography_problem,
    inplane_rotation_rad,
    overlap_fraction,
    plane_induced_homography,
)
from vision.images import IMPULSE_FRACTION, decode_image, ground_fraction, ground_mask, impulse_fraction, preprocess
from vision.matching import estimate_homography, estimate_similarity

ANGLE_TOL_DEG = 1e-6
ROLL_TOL_DEG = 1e-4  # exact homographies: only floating point error
SPOT_TOL_PX = 0.02  # block-averaged spot centroid: exact but for uint8 rounding (measured <= 0.001 px; u/f: 0.25)
SEED = 7
K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]])
R_BO = rot_y(math.radians(15.0)) @ R_CAMBODY_FROM_OPTICAL  # camera pitched 15 deg down, as in the paper


@pytest.mark.parametrize("angle_deg", [-7.0, -2.0, 0.5, 2.0, 30.0])
def test_inplane_rotation_sign_is_getRotationMatrix2D(angle_deg: float) -> None:
    M = cv2.getRotationMatrix2D((100.0, 50.0), angle_deg, 1.3)
    H = np.vstack([M, [0.0, 0.0, 1.0]])
    assert math.degrees(inplane_rotation_rad(H, (320.0, 240.0))) == pytest.approx(angle_deg, abs=ANGLE_TOL_DEG)


def _pose_pair(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Two vehicle poses over level ground (camera 1.5 m high, 1 m ahead); returns H, R_bodyA_from_bodyB,
    the attitude of A (roll, pitch) and the true ground normal in camera A."""
    rpA = rng.uniform(-0.08, 0.08, 2)
    dr = rng.uniform(-0.05, 0.05, 3)
    R_wA = R_world_from_body(rpA[0], rpA[1], 0.3)
    R_wB = R_world_from_body(rpA[0] + dr[0], rpA[1] + dr[1], 0.3 + dr[2])
    p_cam_body = np.array([1.0, 0.0, 1.5])
    pA = R_wA @ p_cam_body
    pB = np.array([0.2, 0.03, 0.0]) + R_wB @ p_cam_body
    R_wcA, R_wcB = R_wA @ R_BO, R_wB @ R_BO
    R_BA = R_wcB.T @ R_wcA  # X_B = R X_A + t
    t = R_wcB.T @ (pA - pB)
    n_A = R_wcA.T @ np.array([0.0, 0.0, -1.0])
    d = pA[2]
    H = plane_induced_homography(K, R_BA, t, n_A, d)
    return H, R_wA.T @ R_wB, rpA, n_A


def test_decomposition_recovers_body_rotation_exactly() -> None:
    rng = np.random.default_rng(SEED)
    for _ in range(50):
        H, R_ab_true, rpA, n_true = _pose_pair(rng)
        dec = decompose_ground_homography(H, K, expected_ground_normal_cam(R_BO, *rpA))
        assert dec.ok, dec.reason
        np.testing.assert_allclose(dec.n_camA, n_true, atol=1e-6)
        R_ab = body_rotation_from_camera(dec.R_camB_from_camA, R_BO)
        got, want = np.degrees(euler_from_R(R_ab)), np.degrees(euler_from_R(R_ab_true))
        np.testing.assert_allclose(got, want, atol=ROLL_TOL_DEG)


def test_positive_roll_change_is_right_side_down() -> None:
    # body rolls +1 deg (right side down) about x with the camera pitched down: decomposed roll is +1 deg
    R_wA, R_wB = R_world_from_body(0.0, 0.0), R_world_from_body(math.radians(1.0), 0.0)
    p = np.array([1.0, 0.0, 1.5])
    R_wcA, R_wcB = R_wA @ R_BO, R_wB @ R_BO
    H = plane_induced_homography(K, R_wcB.T @ R_wcA, R_wcB.T @ (R_wA @ p - R_wB @ p), R_wcA.T @ [0, 0, -1.0], 1.5)
    dec = decompose_ground_homography(H, K, expected_ground_normal_cam(R_BO))
    roll, pitch, yaw = euler_from_R(body_rotation_from_camera(dec.R_camB_from_camA, R_BO))
    assert math.degrees(roll) == pytest.approx(1.0, abs=ROLL_TOL_DEG)
    assert abs(math.degrees(pitch)) < ROLL_TOL_DEG and abs(math.degrees(yaw)) < ROLL_TOL_DEG
    # the paper's in-plane angle of the same homography is biased (camera pitched 15 deg down)
    theta = math.degrees(inplane_rotation_rad(H, (319.5, 239.5)))
    assert theta > 0 and abs(theta - 1.0) > 0.01


def test_wrong_normal_prior_is_rejected() -> None:
    H, _, rpA, _ = _pose_pair(np.random.default_rng(SEED))
    pts = np.array([[100.0, 300.0], [500.0, 400.0], [320.0, 250.0], [50.0, 470.0]])  # ground pixels
    good = decompose_ground_homography(H, K, expected_ground_normal_cam(R_BO, *rpA), points_a_px=pts,
                                       max_normal_error_rad=0.35)
    assert good.ok
    up = -expected_ground_normal_cam(R_BO, *rpA)  # a prior pointing at the sky: no visible solution fits it
    dec = decompose_ground_homography(H, K, up, points_a_px=pts, max_normal_error_rad=0.35)
    assert not dec.ok and "ground normal off" in dec.reason


def test_homography_checks_and_overlap() -> None:
    assert homography_problem(np.eye(3), (640, 480)) == ""
    assert "flip" in homography_problem(np.diag([-1.0, 1.0, 1.0]), (640, 480))
    assert "scale" in homography_problem(np.diag([10.0, 10.0, 1.0]), (640, 480))
    assert "not finite" in homography_problem(np.full((3, 3), np.nan), (640, 480))
    assert overlap_fraction(np.eye(3), (640, 480), (640, 480)) == pytest.approx(1.0)
    shift = np.array([[1.0, 0, 320.0], [0, 1, 0], [0, 0, 1]])
    assert overlap_fraction(shift, (640, 480), (640, 480)) == pytest.approx(0.5, abs=0.01)


def test_robust_fits_reject_outliers() -> None:
    rng = np.random.default_rng(SEED)
    a = rng.uniform(0, 640, (200, 2))
    S = np.vstack([cv2.getRotationMatrix2D((320, 240), 3.0, 1.1), [0, 0, 1]])
    b = (np.c_[a, np.ones(200)] @ S.T)[:, :2] + rng.normal(0, 0.3, (200, 2))
    b[:60] = rng.uniform(0, 640, (60, 2))  # 30 % outliers
    for fit in (estimate_similarity(a, b, estimator="msac", seed=SEED), estimate_homography(a, b, seed=SEED)):
        assert fit.ok
        assert math.degrees(inplane_rotation_rad(fit.H_b_from_a, (320, 240))) == pytest.approx(3.0, abs=0.05)
        assert not fit.inlier_mask[:60].any() or fit.inlier_mask[:60].sum() < 3
        assert fit.inliers >= 130
    few = estimate_homography(a[:3], b[:3])
    assert not few.ok and "too few" in few.reason


def test_ground_mask_horizon() -> None:
    level = R_world_from_body(0.0, 0.0) @ R_CAMBODY_FROM_OPTICAL  # level camera: horizon through the centre
    m = ground_mask((640, 480), K, level, margin_rad=0.0)
    assert m[:239].max() == 0 and m[241:].min() == 255
    pitched = ground_mask((640, 480), K, R_world_from_body(0, 0) @ R_BO, margin_rad=math.radians(3))
    horizon_row = 239.5 - 500 * math.tan(math.radians(15 - 3))
    rows = np.nonzero(pitched[:, 320])[0]
    assert rows[0] == pytest.approx(horizon_row, abs=1.5)
    rolled = ground_mask((640, 480), K, R_world_from_body(math.radians(10), 0) @ R_BO, margin_rad=0.0)
    # right side down: the horizon rises on the right of the image
    first = [np.nonzero(rolled[:, c])[0][0] for c in (20, 620)]
    assert first[1] < first[0]


GROUND_FRACTION_TOL = 0.02  # grid count every 8 px against the pixel count: at most one grid row (8/480)


@pytest.mark.parametrize(("roll_deg", "pitch_deg", "margin_deg"), [(0, 0, 3), (10, -5, 3), (-25, 8, 0), (0, -14, 3),
                                                                   (40, -30, 5), (0, 20, 3)])
def test_ground_fraction_is_the_mask_fraction(roll_deg: float, pitch_deg: float, margin_deg: float) -> None:
    R = R_world_from_body(math.radians(roll_deg), math.radians(pitch_deg)) @ R_BO
    m = ground_mask((640, 480), K, R, margin_rad=math.radians(margin_deg))
    got = ground_fraction((640, 480), K, R, margin_rad=math.radians(margin_deg))
    assert got == pytest.approx(np.count_nonzero(m) / m.size, abs=GROUND_FRACTION_TOL)


def test_ground_mask_follows_the_camera_when_several_are_used() -> None:
    """The ray grid is cached per camera: another K (or distortion) in between must not leak into the mask. Reference:
    the ground test evaluated directly at every pixel's ray."""
    R = R_world_from_body(math.radians(4), math.radians(-3)) @ R_BO
    K2 = K.copy()
    K2[1, 2] += 60.0  # principal point 60 px lower: the horizon moves down by 60 px, less ground in view
    D = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])

    def reference(Kc: np.ndarray, Dc: np.ndarray | None = None) -> np.ndarray:
        uu, vv = np.meshgrid(np.arange(640.0), np.arange(480.0))
        if Dc is None:
            rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(Kc).T
        else:  # every pixel undistorted to its normalised ray
            px = np.stack([uu.ravel(), vv.ravel()], 1).reshape(-1, 1, 2)
            n = cv2.undistortPoints(px, Kc, Dc).reshape(480, 640, 2)
            rays = np.concatenate([n, np.ones((480, 640, 1))], -1)
        rays = rays @ R.T
        return rays[..., 2] + math.sin(math.radians(3)) * np.linalg.norm(rays, axis=-1) < 0

    ref_d = {0: reference(K, D), 1: reference(K2, D)}
    # the distortion bends the horizon (0.56 % of the pixels differ, measured): 3x the interpolation tolerance, so a
    # cache key without D would fail below
    assert np.mean(ref_d[0] != reference(K)) > 3e-3
    for i, Kc in enumerate((K, K2, K, K2)):
        m = ground_mask((640, 480), Kc, R) > 0
        assert np.mean(m != reference(Kc)) < 1e-3  # bilinear interpolation of the grid: boundary pixels only
        md = ground_mask((640, 480), Kc, R, D=D) > 0  # a distorted camera in between
        assert np.mean(md != ref_d[i % 2]) < 1e-3
    assert ground_fraction((640, 480), K2, R) < ground_fraction((640, 480), K, R) - 0.1


def test_median_auto_decision_equals_impulse_fraction_rule() -> None:
    """preprocess("auto") filters exactly the frames whose impulse_fraction exceeds IMPULSE_FRACTION (its shortcut
    for frames with few 0/255 pixels must not change the decision), around the threshold too."""
    rng = np.random.default_rng(SEED)
    base = cv2.GaussianBlur(rng.integers(0, 256, (240, 320), dtype=np.uint8), (5, 5), 0)
    for frac in (0.0, 0.5 * IMPULSE_FRACTION, 0.9 * IMPULSE_FRACTION, 1.5 * IMPULSE_FRACTION, 4 * IMPULSE_FRACTION):
        for saturated in (False, True):
            img = base.copy()
            if saturated:  # many 0/255 pixels that are not impulses (clipped sky / shadow): no filtering
                img[:40] = 255
            u = rng.random(img.shape)
            img[u < frac / 2] = 0
            img[(u >= frac / 2) & (u < frac)] = 255
            filtered = not np.array_equal(preprocess(img), img)
            assert filtered == (impulse_fraction(img) > IMPULSE_FRACTION), (frac, saturated)


def test_median_auto_detects_impulse_noise() -> None:
    rng = np.random.default_rng(SEED)
    img = cv2.GaussianBlur(rng.integers(0, 256, (240, 320), dtype=np.uint8), (5, 5), 0)
    assert impulse_fraction(img) < 0.001
    noisy = img.copy()
    u = rng.random(img.shape)
    noisy[u < 0.01] = 0
    noisy[(u >= 0.01) & (u < 0.02)] = 255
    assert impulse_fraction(noisy) > 0.01
    assert np.array_equal(preprocess(img), img)  # clean: untouched
    assert not np.array_equal(preprocess(noisy), noisy)  # impulses: median filtered
    assert np.array_equal(preprocess(img, median_prefilter="on"), cv2.medianBlur(img, 3))


def test_decode_image_formats_and_errors() -> None:
    rng = np.random.default_rng(SEED)
    bgr = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    ok, png = cv2.imencode(".png", bgr)
    assert ok
    GRAY_TOL_DN = 1  # imdecode's grey conversion rounds differently from cvtColor by at most 1 DN
    assert np.abs(decode_image(png.tobytes(), "png").astype(int) - gray).max() <= GRAY_TOL_DN
    assert decode_image(cv2.imencode(".jpg", bgr)[1].tobytes(), "jpeg").shape == (12, 16)
    padded = np.zeros((12, 16 * 3 + 4), np.uint8)
    padded[:, :48] = bgr.reshape(12, 48)
    assert np.array_equal(decode_image(padded.tobytes(), "raw", encoding="bgr8", width=16, height=12, step=52), gray)
    rgb = bgr[:, :, ::-1].copy()
    assert np.array_equal(decode_image(rgb.tobytes(), "raw", encoding="rgb8", width=16, height=12), gray)
    assert np.array_equal(decode_image(gray.tobytes(), "raw", encoding="mono8", width=16, height=12), gray)
    with pytest.raises(ImageDecodeError, match="expected"):
        decode_image(gray.tobytes()[:-1], "raw", encoding="mono8", width=16, height=12)
    with pytest.raises(ImageDecodeError, match="mono16"):
        decode_image(b"\0" * 10, "raw", encoding="mono16", width=1, height=1)
    with pytest.raises(ImageDecodeError, match="could not be decoded"):
        decode_image(b"not a jpeg", "jpeg")
    with pytest.raises(ImageDecodeError, match="empty"):
        decode_image(b"", "png")


def test_read_video_gray_names_the_file(tmp_path: Path) -> None:
    from vision.images import read_video_gray

    video = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "maize_croprow_video" / "1.mp4"
    frames = read_video_gray(str(video), width_px=320, max_frames=3)
    assert len(frames) == 3 and all(f.dtype == np.uint8 and f.ndim == 2 and f.shape[1] == 320 for f in frames)
    with pytest.raises(ImageDecodeError, match="nothere.mp4: no such file"):
        read_video_gray(str(tmp_path / "nothere.mp4"))
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all" * 10)
    with pytest.raises(ImageDecodeError, match="junk.mp4: no frame decoded"):
        read_video_gray(str(junk))


@pytest.mark.parametrize("factor", [2, 4])
def test_downsample_moves_pixels_as_its_transform_says(factor: int) -> None:
    """A bright spot at a sub-pixel position in the full frame lands where ``downsample_transform`` maps it in the
    shrunk frame (the tracker scales its intrinsics with the same matrix)."""
    from vision.images import downsample_gray, downsample_transform

    h, w = 239, 321  # not multiples of the factor: the last partial blocks are dropped
    u, v = 123.3, 77.8
    yy, xx = np.mgrid[0:h, 0:w].astype(float)
    img = np.clip(20 + 200 * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 6.0 ** 2)), 0, 255).astype(np.uint8)
    small = downsample_gray(img, factor)
    assert small.shape == (h // factor, w // factor)
    wgt = small.astype(float) - 20.0
    ys, xs = np.mgrid[0:small.shape[0], 0:small.shape[1]]
    got = np.array([np.sum(wgt * xs), np.sum(wgt * ys)]) / np.sum(wgt)
    want = (downsample_transform(factor) @ [u, v, 1.0])[:2]
    assert np.abs(got - want).max() < SPOT_TOL_PX
    assert downsample_gray(img, 1) is img
    with pytest.raises(ValueError, match="downsample"):
        downsample_gray(img, 3)
