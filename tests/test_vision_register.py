"""Registration on real field photos (semi-synthetic, paper section 3.1), Oxford graf ground truth, failures."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from vision.config import RegisterConfig
from vision.detectors import available, create
from vision.geometry import image_corners_px
from vision.images import read_gray, read_video_gray
from vision.register import detect_features, prepare, register_features, register_pair

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
ROT_TOL_DEG = 0.05  # the accuracy goal at 2 deg (the paper: < 0.1 deg)
GRAF_TOL_PX = 2.0  # mean corner error goal on graf 1->2 and 1->3
SEED = 20240611


def _photo(name: str, width: int = 640) -> np.ndarray:
    folder = "maize_croprow_video/images" if name.endswith(".jpg") else "cwfid_carrot_field/images"
    g = read_gray(str(DATA / folder / name))
    return cv2.resize(g, (width, round(g.shape[0] * width / g.shape[1])), interpolation=cv2.INTER_AREA)


def _target(img: np.ndarray, angle_deg: float, crop: float = 0.8) -> np.ndarray:
    h, w = img.shape
    M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle_deg, 1.0)
    rot = cv2.warpAffine(img, M, (w, h))
    cw, ch = int(w * crop), int(h * crop)
    return np.ascontiguousarray(rot[(h - ch) // 2:(h - ch) // 2 + ch, (w - cw) // 2:(w - cw) // 2 + cw])


@pytest.fixture(scope="module")
def maize() -> np.ndarray:
    return _photo("test_1139.jpg")


@pytest.fixture(scope="module")
def carrot() -> np.ndarray:
    return _photo("001_image.png")


@pytest.mark.parametrize("angle_deg", [2.0, -2.0])
@pytest.mark.parametrize("photo", ["maize", "carrot"])
def test_rotation_recovered_with_sign(photo: str, angle_deg: float, request: pytest.FixtureRequest) -> None:
    img = request.getfixturevalue(photo)
    r = register_pair(img, _target(img, angle_deg))
    assert r.ok, r.reason
    assert math.degrees(r.rotation_rad) == pytest.approx(angle_deg, abs=ROT_TOL_DEG)
    assert r.inliers >= 50 and r.inliers <= r.matches
    assert np.isnan(r.roll_rad)  # uncalibrated: no body angles


@pytest.mark.parametrize("scale", [0.6, 1.4])
def test_scale_change_default_detector(carrot: np.ndarray, scale: float) -> None:
    b = _target(carrot, 2.0)
    b = cv2.resize(b, (round(b.shape[1] * scale), round(b.shape[0] * scale)))
    r = register_pair(carrot, b)
    assert r.ok, r.reason
    assert math.degrees(r.rotation_rad) == pytest.approx(2.0, abs=ROT_TOL_DEG)


def test_salt_and_pepper_and_brightness(maize: np.ndarray) -> None:
    from tools.bench.registration import salt_and_pepper

    rng = np.random.default_rng(SEED)
    b = _target(maize, -2.0)
    noisy = salt_and_pepper(b, 0.08, rng)
    bright = np.clip(b.astype(np.int16) + 50, 0, 255).astype(np.uint8)
    for tgt in (noisy, bright):
        r = register_pair(maize, tgt)
        assert r.ok, r.reason
        assert math.degrees(r.rotation_rad) == pytest.approx(-2.0, abs=ROT_TOL_DEG)


def test_similarity_model_and_estimators(carrot: np.ndarray) -> None:
    b = _target(carrot, 2.0)
    for model, est in [("similarity", "msac"), ("similarity", "ransac"), ("homography", "magsac"),
                       ("homography", "ransac")]:
        r = register_pair(carrot, b, model=model, estimator=est)
        assert r.ok, (model, est, r.reason)
        assert math.degrees(r.rotation_rad) == pytest.approx(2.0, abs=ROT_TOL_DEG), (model, est)
    with pytest.raises(ValueError, match="similarity"):
        register_pair(carrot, b, model="similarity", estimator="magsac")


def test_cached_features_equal_pair(carrot: np.ndarray) -> None:
    cfg = RegisterConfig()
    b = _target(carrot, 2.0)
    ga, gb = prepare(carrot, cfg), prepare(b, cfg)
    fa, fb = detect_features(ga, cfg, prepared=True), detect_features(gb, cfg, prepared=True)
    r1 = register_features(fa, fb, (carrot.shape[1], carrot.shape[0]), (b.shape[1], b.shape[0]), config=cfg,
                           images=(ga, gb))
    r2 = register_pair(carrot, b, config=cfg)
    assert r1.ok and r2.ok
    np.testing.assert_allclose(r1.H_b_from_a, r2.H_b_from_a, rtol=0, atol=1e-9)


def test_every_detector_registers_a_real_pair(carrot: np.ndarray) -> None:
    b = _target(carrot, 2.0)
    names = [n for n in available() if n != "surf"]  # surf has its own tests (vision/surf.py)
    assert {"orb", "sift", "fast", "harris", "mineigen", "mser"} <= set(names)
    for name in names:
        r = register_pair(carrot, b, detector=name)
        assert r.ok, (name, r.reason)
        assert math.degrees(r.rotation_rad) == pytest.approx(2.0, abs=ROT_TOL_DEG), name


def test_unknown_detector_and_option() -> None:
    with pytest.raises(ValueError, match="unknown detector"):
        create("brisk")
    with pytest.raises(TypeError):
        create("fast", max_featurez=10)


@pytest.mark.parametrize("j", [2, 3])
def test_graf_ground_truth(j: int) -> None:
    d = DATA / "oxford_graf_homography"
    a, b = read_gray(str(d / "img1.ppm")), read_gray(str(d / f"img{j}.ppm"))
    H_gt = np.loadtxt(d / f"H1to{j}p")
    r = register_pair(a, b)
    assert r.ok, r.reason
    c = np.c_[image_corners_px(a.shape[1], a.shape[0]), np.ones(4)]
    pe, pg = c @ r.H_b_from_a.T, c @ H_gt.T
    err = np.linalg.norm(pe[:, :2] / pe[:, 2:] - pg[:, :2] / pg[:, 2:], axis=1).mean()
    assert err <= GRAF_TOL_PX


def test_black_and_featureless_frames_fail_with_reason(carrot: np.ndarray) -> None:
    black = np.zeros_like(carrot)
    flat = np.full_like(carrot, 128)
    ramp = np.tile(np.linspace(0, 255, carrot.shape[1]).astype(np.uint8), (carrot.shape[0], 1))
    for bad in (black, flat, ramp):
        for a, b in ((carrot, bad), (bad, carrot), (bad, bad)):
            r = register_pair(a, b)
            assert not r.ok
            assert r.reason
            assert np.isnan(r.rotation_rad)
            assert r.inliers < RegisterConfig().min_inliers


def test_unrelated_images_do_not_register() -> None:
    a = _photo("test_1139.jpg")
    rng = np.random.default_rng(SEED)
    noise = rng.integers(0, 256, a.shape, dtype=np.uint8)
    r = register_pair(a, noise)
    assert not r.ok and r.reason


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="ratio"):
        RegisterConfig(ratio=1.5)
    with pytest.raises(ValueError, match="estimator"):
        RegisterConfig(estimator="lmeds")
    with pytest.raises(ValueError, match="median_prefilter"):
        RegisterConfig(median_prefilter="sometimes")


PRED_ERR_DEG = 0.5  # prediction error of the predicted path (constant-velocity prediction at 5 Hz)
PRED_ERR_PX = 3.0


# (coarse_half, coarse_iterations, refine_passes): (False, 10, 1) is the tracker's default, (False, 30, 0) its speed
# setting (TrackerConfig.predict_refine_passes = 0)
@pytest.mark.parametrize(("coarse_half", "coarse_iterations", "refine_passes"),
                         [(False, 30, 1), (True, 30, 1), (False, 10, 1), (False, 30, 0)])
@pytest.mark.parametrize("angle_deg", [2.0, -2.0])
def test_predicted_registration_recovers_the_rotation_without_detecting_b(maize: np.ndarray, angle_deg: float,
                                                                          coarse_half: bool, coarse_iterations: int,
                                                                          refine_passes: int) -> None:
    from vision.register import register_predicted, track_points, usable_points

    rng = np.random.default_rng(SEED)
    h, w = maize.shape
    c = ((w - 1) / 2, (h - 1) / 2)
    M = cv2.getRotationMatrix2D(c, angle_deg, 1.0)
    M[:, 2] += (6.0, -4.0)
    b = cv2.warpAffine(maize, M, (w, h))
    Mp = cv2.getRotationMatrix2D(c, angle_deg + PRED_ERR_DEG * rng.choice([-1, 1]), 1.0)
    Mp[:, 2] = M[:, 2] + rng.uniform(-PRED_ERR_PX, PRED_ERR_PX, 2)
    pts = track_points(maize, max_points=300)
    assert len(pts) >= 150
    Hp = np.vstack([Mp, [0, 0, 1]])
    r = register_predicted(pts, maize, b, Hp, (w, h), (w, h), coarse_half=coarse_half,
                           coarse_iterations=coarse_iterations, refine_passes=refine_passes)
    assert r.ok, r.reason
    assert r.features_b == 0 and r.refined_points == r.inliers >= 100
    assert math.degrees(r.rotation_rad) == pytest.approx(angle_deg, abs=ROT_TOL_DEG)
    # the points it tracks are usable_points' (at most): handing them over gives the same registration
    n_view, usable = usable_points(pts, Hp, (w, h), margin_px=RegisterConfig().refine_window_px)
    assert n_view >= len(usable) >= r.matches >= r.inliers
    r2 = register_predicted(pts, maize, b, Hp, (w, h), (w, h), coarse_half=coarse_half,
                            coarse_iterations=coarse_iterations, refine_passes=refine_passes, usable=(n_view, usable))
    assert r2.inliers == r.inliers
    np.testing.assert_array_equal(r2.H_b_from_a, r.H_b_from_a)
    # a prediction far off (beyond what the pyramid can pull in) is a failed result, not a wrong angle
    Mbad = cv2.getRotationMatrix2D(c, angle_deg + 25.0, 1.0)
    bad = register_predicted(pts, maize, b, np.vstack([Mbad, [0, 0, 1]]), (w, h), (w, h), coarse_half=coarse_half,
                             coarse_iterations=coarse_iterations, refine_passes=refine_passes)
    assert not bad.ok and bad.reason.startswith("prediction")


@pytest.mark.parametrize("angle_deg", [2.0, -2.0])
def test_the_full_resolution_pass_refines_a_half_resolution_registration(maize: np.ndarray, angle_deg: float) -> None:
    """The tracker's default: the predicted path on the frames shrunk by 2, then one pass on the full-resolution
    frames (``full``). On the real still rotated by 2 deg it recovers the rotation at least as well as the shrunk
    registration alone; given full-resolution frames that do not match (it cannot track them), it keeps the shrunk
    fit exactly."""
    from vision.images import downsample_gray, downsample_transform
    from vision.register import register_predicted, track_points

    h, w = maize.shape
    c = ((w - 1) / 2, (h - 1) / 2)
    M = cv2.getRotationMatrix2D(c, angle_deg, 1.0)
    M[:, 2] += (6.0, -4.0)
    b = cv2.warpAffine(maize, M, (w, h))
    S = downsample_transform(2)
    a2, b2 = downsample_gray(maize, 2), downsample_gray(b, 2)
    size = (a2.shape[1], a2.shape[0])
    Mp = cv2.getRotationMatrix2D(c, angle_deg + PRED_ERR_DEG, 1.0)
    Mp[:, 2] = M[:, 2] + (PRED_ERR_PX, -PRED_ERR_PX)
    Hp = S @ np.vstack([Mp, [0, 0, 1]]) @ np.linalg.inv(S)
    pts = track_points(a2, max_points=300, cell_px=40)
    shrunk = register_predicted(pts, a2, b2, Hp, size, size, coarse_iterations=10)
    full = register_predicted(pts, a2, b2, Hp, size, size, coarse_iterations=10, full=(maize, b, 2))
    assert shrunk.ok and full.ok and full.inliers == shrunk.inliers  # the shrunk frames' count is kept
    assert full.full_resolution and not shrunk.full_resolution
    err = {k: abs(math.degrees(r.rotation_rad) - angle_deg) for k, r in (("shrunk", shrunk), ("full", full))}
    # measured 0.0021 -> 0.0008 and 0.0024 -> 0.0003 deg, RMS 0.052 -> 0.021 px
    assert err["full"] <= ROT_TOL_DEG and err["full"] < 0.5 * err["shrunk"], err
    assert full.reprojection_rms_px < shrunk.reprojection_rms_px
    junk = np.random.default_rng(SEED).integers(0, 256, maize.shape, dtype=np.uint8)
    kept = register_predicted(pts, a2, b2, Hp, size, size, coarse_iterations=10, full=(maize, junk, 2))
    assert kept.ok and not kept.full_resolution
    np.testing.assert_array_equal(kept.H_b_from_a, shrunk.H_b_from_a)


VIDEO_FRAMES = 150  # 2.5 s of the real maize video at 60 fps
VIDEO_OK_FRACTION = 0.9  # measured 148 of the 149 consecutive pairs with the tracker's settings (as recorded: 135)
VIDEO_MEDIAN_INLIERS = 100  # measured 146 (on the frames as recorded: 78; the single-pass setting: 125)


def test_predicted_path_on_real_video_frames() -> None:
    """The tracker's predicted path on consecutive frames of a real field video (forward-oblique camera over maize
    rows; crops stand out of the ground plane, motion blur): each pair registered from the constant-velocity
    prediction (the previous pair's homography), with the tracker's settings, without detecting the second frame.
    On the same pairs and predictions the frames as recorded (``TrackerConfig.downsample = 1``, the default before)
    keep fewer points and register fewer pairs, and the single-pass speed setting (no re-warp pass) keeps fewer
    points: the reasons for the defaults ``downsample = 2`` and ``predict_refine_passes = 1``."""
    from vision.config import TrackerConfig
    from vision.tracker import register_pair_predicted

    frames = read_video_gray(str(DATA / "maize_croprow_video" / "1.mp4"), width_px=640, max_frames=VIDEO_FRAMES)
    assert len(frames) == VIDEO_FRAMES
    tc = TrackerConfig()
    others = {"as recorded": TrackerConfig(downsample=1),
              "one pass": TrackerConfig(predict_refine_passes=0, predict_coarse_iterations=30)}
    H_pred = np.eye(3)
    inliers: list[int] = []
    inliers_other: dict[str, list[int]] = {k: [] for k in others}
    for a, b in zip(frames[:-1], frames[1:], strict=True):
        r, H = register_pair_predicted(tc, a, b, H_pred)
        inliers.append(r.inliers if r.ok else 0)
        for k, cfg in others.items():
            ro, _ = register_pair_predicted(cfg, a, b, H_pred)
            inliers_other[k].append(ro.inliers if ro.ok else 0)
        if r.ok:
            assert r.features_b == 0 and r.refined_points == r.inliers <= r.matches
            H_pred = H
    n = len(inliers)
    assert sum(i > 0 for i in inliers) >= VIDEO_OK_FRACTION * n
    assert np.median(inliers) >= VIDEO_MEDIAN_INLIERS
    recorded = inliers_other["as recorded"]
    assert np.median(recorded) < np.median(inliers) and sum(i > 0 for i in recorded) < sum(i > 0 for i in inliers)
    assert np.median(inliers_other["one pass"]) < np.median(inliers)


def test_track_points_spread_over_the_low_contrast_part(maize: np.ndarray) -> None:
    from vision.register import track_points

    g = maize.copy()
    h, w = g.shape
    top = g[: h // 2].astype(np.float32)
    g[: h // 2] = (0.15 * (top - top.mean()) + top.mean()).astype(np.uint8)  # the far field: 15 % contrast
    pts = track_points(g, max_points=300)
    frac_top = float(np.mean(pts[:, 1] < h // 2))
    assert 0.3 <= frac_top <= 0.7  # a global quality threshold would put nearly all corners in the bottom half
    glob = cv2.goodFeaturesToTrack(g, 300, 0.01, 10).reshape(-1, 2)
    assert np.mean(glob[:, 1] < h // 2) < frac_top


@pytest.mark.parametrize("iterations", [0, -1, 101, 2.5])
def test_refinement_rejects_an_iteration_count_opencv_would_clamp(maize: np.ndarray, iterations: float) -> None:
    """0 iterations would leave every point where the warp put it (OpenCV clamps the count to 0..100): a refit
    of the unrefined model, not a refinement."""
    from vision.matching import refine_homography_lk
    from vision.register import track_points

    pts = track_points(maize, max_points=50)
    with pytest.raises(ValueError, match="max_iterations"):
        refine_homography_lk(maize, maize, np.eye(3), pts, max_iterations=iterations)  # type: ignore[arg-type]


def test_refinement_runs_with_lens_distortion(maize: np.ndarray) -> None:
    from vision.geometry import undistort_points_px

    h, w = maize.shape
    K = np.array([[500.0, 0, (w - 1) / 2], [0, 500.0, (h - 1) / 2], [0, 0, 1]])
    D = np.array([-0.2, 0.05, 0.0, 0.0, 0.0])
    # a distorted camera looking at the photo: distorted pixel -> undistorted pixel of the pinhole image
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    und = undistort_points_px(np.c_[uu.ravel(), vv.ravel()], K, D).reshape(h, w, 2)

    def shoot(img: np.ndarray) -> np.ndarray:
        return cv2.remap(img, und[..., 0], und[..., 1], cv2.INTER_LINEAR)

    angle = 2.0
    M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle, 1.0)
    a, b = shoot(maize), shoot(cv2.warpAffine(maize, M, (w, h)))
    cfg = RegisterConfig()
    ga, gb = prepare(a, cfg), prepare(b, cfg)
    fa, fb = detect_features(ga, cfg, prepared=True), detect_features(gb, cfg, prepared=True)
    r = register_features(fa, fb, (w, h), (w, h), config=cfg, K=K, D=D, images=(ga, gb))
    assert r.ok, r.reason
    assert r.refined_points >= 50  # refined on undistorted copies of the images (was skipped with D before)
    assert math.degrees(r.rotation_rad) == pytest.approx(angle, abs=ROT_TOL_DEG)
