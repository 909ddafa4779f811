"""Register two images: features -> ratio-test matches -> robust model -> rotation (uncalibrated and calibrated).

Two pure functions:

* :func:`register_pair` ``(img_a, img_b, *, detector, model, K, R_body_from_cam, ratio, estimator, ...)``
  detects features in both images and registers them;
* :func:`register_features` does the same for precomputed :class:`vision.features.Features`, so that a
  keyframe's features are detected once and cached (:func:`detect_features` computes them).

Both return a :class:`Registration` (fixed type); a failure is ``ok=False`` with a ``reason``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from fusion.conventions import R_CAMBODY_FROM_OPTICAL
from vision import detectors
from vision.config import RegisterConfig
from vision.features import Detector, Features
from vision.geometry import (
    body_rotation_from_camera,
    decompose_ground_homography,
    euler_change_rad,
    expected_ground_normal_cam,
    homography_problem,
    inplane_rotation_rad,
    overlap_fraction,
    points_box_px,
    undistort_points_px,
    visible_fraction,
)
from vision.images import preprocess, undistort_image
from vision.matching import Matches, RobustFit, estimate_transform, refine_homography_lk

_DEF = RegisterConfig()
_NAN33 = np.full((3, 3), np.nan)
_NAN33.setflags(write=False)


@dataclass(frozen=True, slots=True)
class Registration:
    """Result of registering image A (reference) to image B.

    Attributes
    ----------
    ok, reason : success flag; ``reason`` says why not (empty when ok).
    detector, model, estimator : what was used.
    rotation_rad : in-plane rotation of the image content from A to B at the image centre, positive
        counter-clockwise as displayed (sign of ``cv2.getRotationMatrix2D``); the paper's angle.
    roll_rad, pitch_rad, yaw_rad : body attitude change from A to B (Z-Y-X of ``R_bodyA_from_bodyB``)
        when calibrated (``K`` given, homography model), else NaN.
    R_bodyA_from_bodyB : 3x3 body rotation (NaN when not calibrated).
    normal_error_rad : angle between the decomposed plane normal and the expected ground normal.
    matches, inliers : ratio-test matches and robust-fit inliers among them.
    refined_points : points of the photometric refit (0 when not refined); then ``H_b_from_a`` and
        ``reprojection_rms_px`` are those of the refit.
    reprojection_rms_px : RMS transfer error of the inliers, px of the images registered (the tracker's shrunk
        frames with ``TrackerConfig.downsample``; after :func:`register_predicted`'s full-resolution pass, that
        pass's RMS divided by the factor, while ``inliers`` stays the shrunk frames' count).
    overlap : how much of A's ground is still in view in B: the fraction of the bounding box of the points
        the model was fitted on (inliers; on the predicted path the keyframe's corners) whose image lies
        inside B (:func:`vision.geometry.visible_fraction`); the whole frame A when there is no box.
    H_b_from_a : 3x3 homography mapping pixel coordinates of A to B (NaN when no model); with lens
        distortion ``D`` it maps *undistorted* pixel coordinates.
    features_a, features_b : keypoint counts.
    time_s : wall time of the call (detection included for :func:`register_pair`).
    inlier_xy_a_px, inlier_xy_b_px : the inlier correspondences (M, 2), for diagnostics.
    full_resolution : :func:`register_predicted`'s last pass on the full-resolution images was taken.
    """

    ok: bool
    reason: str
    detector: str
    model: str
    estimator: str
    rotation_rad: float = math.nan
    roll_rad: float = math.nan
    pitch_rad: float = math.nan
    yaw_rad: float = math.nan
    R_bodyA_from_bodyB: np.ndarray = field(default_factory=lambda: _NAN33)
    normal_error_rad: float = math.nan
    matches: int = 0
    inliers: int = 0
    reprojection_rms_px: float = math.nan
    refined_points: int = 0
    overlap: float = 0.0
    H_b_from_a: np.ndarray = field(default_factory=lambda: _NAN33)
    features_a: int = 0
    features_b: int = 0
    time_s: float = 0.0
    inlier_xy_a_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    inlier_xy_b_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    full_resolution: bool = False

    @property
    def calibrated(self) -> bool:
        return bool(np.isfinite(self.roll_rad))


_DETECTOR_CACHE: dict[tuple[str, int], Detector] = {}


def get_detector(name: str, max_features: int = 1000) -> Detector:
    """A (cached) detector instance from the registry."""
    key = (name, int(max_features))
    det = _DETECTOR_CACHE.get(key)
    if det is None:
        det = detectors.create(name, max_features=int(max_features))
        _DETECTOR_CACHE[key] = det
    return det


def prepare(gray: np.ndarray, config: RegisterConfig | None = None) -> np.ndarray:
    """The registration input of one image: uint8 gray, 3x3 median filtered when configured."""
    cfg = config or _DEF
    return preprocess(gray, median_prefilter=cfg.median_prefilter)


def detect_features(gray: np.ndarray, config: RegisterConfig | None = None, *,
                    mask: np.ndarray | None = None, prepared: bool = False) -> Features:
    """Preprocess (unless ``prepared``) and detect features of one image (cache them for a keyframe)."""
    cfg = config or _DEF
    g = gray if prepared else prepare(gray, cfg)
    return get_detector(cfg.detector, cfg.max_features).detect_and_compute(g, mask)


def register_features(fa: Features, fb: Features, size_a: tuple[int, int], size_b: tuple[int, int], *,
                      config: RegisterConfig | None = None, K: np.ndarray | None = None,
                      D: np.ndarray | None = None, R_body_from_cam: np.ndarray | None = None,
                      attitude_a_rad: tuple[float, float] = (0.0, 0.0),
                      max_normal_error_rad: float = math.pi, max_tilt_change_rad: float = math.pi,
                      images: tuple[np.ndarray, np.ndarray] | None = None) -> Registration:
    """Register precomputed features of A (``size_a`` = (width, height) px) to those of B.

    Calibrated output (``roll/pitch/yaw_rad``) needs ``K`` and the homography model; ``D`` undistorts the
    matched points first; ``R_body_from_cam`` (``R_base_from_optical``, default: a level camera looking
    along body x, ``fusion.conventions.R_CAMBODY_FROM_OPTICAL``) and ``attitude_a_rad`` (roll, pitch of
    body A) give the expected ground normal that selects the decomposition; a decomposition that tilts the body
    by more than ``max_tilt_change_rad`` (the angle between the up axes of bodies A and B, whatever the heading
    change) is a failed registration. ``images`` = the two
    *preprocessed* grays (:func:`prepare`) enable the photometric refinement (``config.refine``; with a
    non-zero ``D`` it runs on undistorted copies of the images, :func:`vision.images.undistort_image`,
    because the fitted model maps undistorted pixels).
    """
    from vision.matching import match_features

    t0 = time.perf_counter()
    cfg = config or RegisterConfig()
    base = {"detector": cfg.detector, "model": cfg.model, "estimator": cfg.estimator,
            "features_a": len(fa), "features_b": len(fb)}

    def fail(reason: str, **kw: object) -> Registration:
        return Registration(False, reason, **base, time_s=time.perf_counter() - t0, **kw)  # type: ignore[arg-type]

    if len(fa) < cfg.min_inliers or len(fb) < cfg.min_inliers:
        return fail(f"too few features ({len(fa)} in A, {len(fb)} in B; need {cfg.min_inliers})")
    m: Matches = match_features(fa, fb, ratio=cfg.ratio)
    if len(m) < cfg.min_inliers:
        return fail(f"too few matches ({len(m)} < {cfg.min_inliers})", matches=len(m))
    xa, xb = m.xy_a_px, m.xy_b_px
    if K is not None and D is not None:
        xa, xb = undistort_points_px(xa, K, D), undistort_points_px(xb, K, D)
    fit = estimate_transform(xa, xb, model=cfg.model, estimator=cfg.estimator, threshold_px=cfg.threshold_px,
                             max_iterations=cfg.max_iterations, confidence=cfg.confidence, seed=cfg.seed,
                             min_inliers=cfg.min_inliers)
    if not fit.ok:
        return fail(fit.reason, matches=len(m), inliers=fit.inliers)
    H = fit.H_b_from_a
    box_a = points_box_px(xa[fit.inlier_mask])  # the ground region the model was fitted on
    problem = homography_problem(H, size_a, corners_a_px=box_a)
    if problem:
        return fail(problem, matches=len(m), inliers=fit.inliers, H_b_from_a=H)
    distorted = K is not None and D is not None and bool(np.any(np.asarray(D, float) != 0))
    refined = 0
    if cfg.refine and images is not None:
        ia, ib = images
        pa = np.asarray(fa.xy_px, np.float64)
        if distorted:
            # H maps undistorted pixels: refine on undistorted images (same K), with undistorted points
            ia, ib = undistort_image(ia, K, D), undistort_image(ib, K, D)  # type: ignore[arg-type]
            pa = undistort_points_px(pa, K, D)  # type: ignore[arg-type]
        # track every keypoint of A that lands inside B (not only the descriptor inliers): detected corners
        # are trackable, and more, better spread points constrain the refit; the refit's MSAC rejects the rest
        pts = _inside(pa, H, size_b, margin_px=cfg.refine_window_px)
        if len(pts) > cfg.refine_max_points:  # evenly spaced subset (deterministic)
            pts = pts[np.linspace(0, len(pts) - 1, cfg.refine_max_points).astype(int)]
        ref = refine_homography_lk(ia, ib, H, pts, window_px=cfg.refine_window_px,
                                   threshold_px=cfg.refine_threshold_px, seed=cfg.seed,
                                   min_inliers=cfg.min_inliers, model=cfg.model)
        if ref.ok and not homography_problem(ref.H_b_from_a, size_a, corners_a_px=box_a):
            H = ref.H_b_from_a
            fit = RobustFit(True, "", H, fit.inlier_mask, fit.inliers, ref.rms_px)
            refined = ref.inliers
    inl = fit.inlier_mask
    return _finish(base, t0, H, size_a, size_b, matches=len(m), inliers=fit.inliers, rms_px=fit.rms_px,
                   refined=refined, xa_inl=xa[inl], xb_inl=xb[inl], box_a=box_a, K=K, model=cfg.model,
                   R_body_from_cam=R_body_from_cam, attitude_a_rad=attitude_a_rad,
                   max_normal_error_rad=max_normal_error_rad, max_tilt_change_rad=max_tilt_change_rad)


def _finish(base: dict[str, object], t0: float, H: np.ndarray, size_a: tuple[int, int], size_b: tuple[int, int], *,
            matches: int, inliers: int, rms_px: float, refined: int, xa_inl: np.ndarray, xb_inl: np.ndarray,
            box_a: np.ndarray | None, K: np.ndarray | None, model: str, R_body_from_cam: np.ndarray | None,
            attitude_a_rad: tuple[float, float], max_normal_error_rad: float,
            max_tilt_change_rad: float = math.pi) -> Registration:
    """In-plane angle, overlap and (calibrated) decomposition of a fitted model: the common tail."""
    centre = (0.5 * (size_a[0] - 1), 0.5 * (size_a[1] - 1))
    rot = inplane_rotation_rad(H, centre)
    ov = overlap_fraction(H, size_a, size_b) if box_a is None else visible_fraction(H, box_a, size_b)
    common = {"matches": matches, "inliers": inliers, "reprojection_rms_px": rms_px, "overlap": ov,
              "H_b_from_a": H, "rotation_rad": rot, "refined_points": refined, "inlier_xy_a_px": xa_inl,
              "inlier_xy_b_px": xb_inl}
    if K is None or model != "homography":
        return Registration(True, "", **base, **common, time_s=time.perf_counter() - t0)  # type: ignore[arg-type]
    Rbo = R_CAMBODY_FROM_OPTICAL if R_body_from_cam is None else np.asarray(R_body_from_cam, float)
    n_exp = expected_ground_normal_cam(Rbo, *attitude_a_rad)
    dec = decompose_ground_homography(H, np.asarray(K, float), n_exp, max_normal_error_rad=max_normal_error_rad,
                                      points_a_px=xa_inl)
    if not dec.ok:
        return Registration(False, dec.reason, **base, **common,  # type: ignore[arg-type]
                            normal_error_rad=dec.normal_error_rad, time_s=time.perf_counter() - t0)
    R_ab = body_rotation_from_camera(dec.R_camB_from_camA, Rbo)
    tilt = math.acos(max(-1.0, min(1.0, float(R_ab[2, 2]))))  # angle between the up axes of bodies A and B
    if tilt > max_tilt_change_rad:
        reason = (f"tilt change {math.degrees(tilt):.1f} deg against A > {math.degrees(max_tilt_change_rad):.1f} deg: "
                  "not a vehicle's motion")
        return Registration(False, reason, **base, **common,  # type: ignore[arg-type]
                            normal_error_rad=dec.normal_error_rad, time_s=time.perf_counter() - t0)
    roll, pitch, yaw = euler_change_rad(R_ab)
    R_ab.setflags(write=False)
    return Registration(True, "", **base, **common, roll_rad=roll, pitch_rad=pitch,  # type: ignore[arg-type]
                        yaw_rad=yaw, R_bodyA_from_bodyB=R_ab, normal_error_rad=dec.normal_error_rad,
                        time_s=time.perf_counter() - t0)


def register_predicted(xy_a_px: np.ndarray, gray_a: np.ndarray, gray_b: np.ndarray, H_pred_b_from_a: np.ndarray,
                       size_a: tuple[int, int], size_b: tuple[int, int], *, config: RegisterConfig | None = None,
                       K: np.ndarray | None = None, R_body_from_cam: np.ndarray | None = None,
                       attitude_a_rad: tuple[float, float] = (0.0, 0.0), max_normal_error_rad: float = math.pi,
                       max_tilt_change_rad: float = math.pi, max_points: int = 300, max_level: int = 2,
                       max_shift_px: float = 12.0, refine_passes: int = 1, max_point_scale: float = 2.0,
                       coarse_half: bool = False, half_a: np.ndarray | None = None, coarse_iterations: int = 30,
                       usable: tuple[int, np.ndarray] | None = None,
                       full: tuple[np.ndarray, np.ndarray, int] | None = None) -> Registration:
    """Register B to A starting from a predicted homography, without detecting or matching features in B.

    The points ``xy_a_px`` (N, 2) of A (e.g. :func:`track_points`) that the prediction maps inside B (at
    most ``max_points``, evenly spaced) are tracked from A into B warped back with ``H_pred_b_from_a`` by
    pyramidal Lucas-Kanade (``max_level`` pyramid levels, gain/offset compensated,
    :func:`vision.matching.refine_homography_lk`), and the model is refitted with MSAC
    (``config.refine_threshold_px``); the prediction may be off by up to about ``max_shift_px``. Then
    ``refine_passes`` more passes warp with the fitted model and track on the full-resolution level only
    (as :func:`register_features`' refinement), which removes the error left by the coarse alignment.
    Points where the predicted mapping scales the image by more than ``max_point_scale`` (linear, either
    way; 0 = no limit) are not tracked: warping B back there is a strong downsampling whose aliasing
    biases the track. ``usable``: :func:`usable_points` of ``xy_a_px`` for this prediction, when the caller has it.
    ``max_normal_error_rad``, ``max_tilt_change_rad``: as in :func:`register_features`.
    ``coarse_half`` (with ``max_level >= 1`` and ``refine_passes >= 1``): the first, coarse pass runs on the
    half-resolution images (``cv2.pyrDown``; ``half_a`` = that of A when the caller caches it) with one pyramid
    level less, i.e. it stops at the full image's first pyramid level instead of iterating on the full
    resolution twice: its result only seeds the full-resolution pass, whose error (about 0.1 px after the
    coarse pass) it removes.
    ``coarse_iterations``: Lucas-Kanade iterations per pyramid level of that first pass (the refine passes keep 30):
    when ``refine_passes >= 1`` the first pass only seeds the full-resolution pass, which starts from its fit.
    The images are the *preprocessed* grays (:func:`prepare`), undistorted: ``H`` maps pixel coordinates
    of undistorted images (the tracker undistorts its frames first).
    ``full`` = ``(full_a, full_b, f)``: the images are ``full_a`` and ``full_b`` shrunk by ``f``
    (:func:`vision.images.downsample_gray`); after the passes above, one more pass warps and tracks on them, the
    full resolution (the same points, ``refine_threshold_px`` times ``f`` in full-resolution pixels, i.e. the same
    tolerance), and its fit replaces the shrunk one (in the shrunk pixels: the result keeps the shrunk frames'
    geometry and inlier count) when it keeps at least :data:`FULL_PASS_MIN_FRACTION` of the inliers; otherwise
    (blurred frames) the shrunk fit stays.

    This is the tracker's fast path (a frame against its keyframe, predicted from the previous frame):
    the search is local, so the keyframe's points keep being found long after a global ratio test on
    freshly detected features has lost most of them (scale and perspective change of the near field).
    ``matches`` = tracked points, ``inliers`` = ``refined_points`` = inliers of the refit; a failure
    (``ok=False``) has a reason and the caller falls back to :func:`register_features`.
    """
    t0 = time.perf_counter()
    cfg = config or RegisterConfig()
    base = {"detector": cfg.detector, "model": cfg.model, "estimator": cfg.estimator,
            "features_a": len(xy_a_px), "features_b": 0}
    Hp = np.asarray(H_pred_b_from_a, float)
    if Hp.shape != (3, 3) or not np.all(np.isfinite(Hp)):
        return Registration(False, "prediction: no finite homography", **base,  # type: ignore[arg-type]
                            time_s=time.perf_counter() - t0)
    n_view, pts = usable if usable is not None else usable_points(xy_a_px, Hp, size_b, margin_px=cfg.refine_window_px,
                                                                      max_point_scale=max_point_scale)
    if n_view < cfg.min_inliers:
        return Registration(False, f"prediction: too few keyframe points in view ({n_view})", **base,  # type: ignore[arg-type]
                            time_s=time.perf_counter() - t0)
    if len(pts) < cfg.min_inliers:
        return Registration(False, f"prediction: too few keyframe points at a usable scale ({len(pts)})",
                            **base, time_s=time.perf_counter() - t0)  # type: ignore[arg-type]
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(int)]
    if coarse_half and max_level >= 1 and refine_passes >= 1:
        import cv2

        S = np.diag([0.5, 0.5, 1.0])  # full -> half pixel coordinates (cv2.pyrDown: half pixel i = full pixel 2i)
        S_inv = np.diag([2.0, 2.0, 1.0])
        ha = cv2.pyrDown(gray_a) if half_a is None else half_a
        ref = refine_homography_lk(ha, cv2.pyrDown(gray_b), S @ Hp @ S_inv, 0.5 * pts,
                                   window_px=cfg.refine_window_px, threshold_px=0.5 * cfg.refine_threshold_px,
                                   max_shift_px=0.5 * max_shift_px, seed=cfg.seed, min_inliers=cfg.min_inliers,
                                   model=cfg.model, max_level=max_level - 1, max_iterations=coarse_iterations)
        if ref.ok:
            ref = RobustFit(True, "", S_inv @ ref.H_b_from_a @ S, ref.inlier_mask, ref.inliers, 2.0 * ref.rms_px)
    else:
        ref = refine_homography_lk(gray_a, gray_b, Hp, pts, window_px=cfg.refine_window_px,
                                   threshold_px=cfg.refine_threshold_px, max_shift_px=max_shift_px, seed=cfg.seed,
                                   min_inliers=cfg.min_inliers, model=cfg.model, max_level=max_level,
                                   max_iterations=coarse_iterations)
    if not ref.ok:
        return Registration(False, f"prediction: {ref.reason}", **base, matches=len(pts),  # type: ignore[arg-type]
                            inliers=ref.inliers, time_s=time.perf_counter() - t0)
    if refine_passes > 0:
        # the prediction can be several px off, so the first pass tracked a coarsely aligned warp; warping
        # again with the fitted model leaves only sub-pixel motion: full-resolution LK, small shifts
        for _ in range(refine_passes):
            ref2 = refine_homography_lk(gray_a, gray_b, ref.H_b_from_a, pts, window_px=cfg.refine_window_px,
                                        threshold_px=cfg.refine_threshold_px, seed=cfg.seed,
                                        min_inliers=cfg.min_inliers, model=cfg.model, max_level=0)
            if not ref2.ok:
                break
            ref = ref2
    H, rms_px, taken = ref.H_b_from_a, ref.rms_px, False
    if full is not None:
        H, rms_px, taken = _full_resolution_pass(full, H, rms_px, pts, ref.inliers, cfg)
    box_a = points_box_px(pts)  # the tracked points in view (ground the keyframe and B share)
    problem = homography_problem(H, size_a, corners_a_px=box_a)
    if problem:
        return Registration(False, f"prediction: {problem}", **base, matches=len(pts),  # type: ignore[arg-type]
                            inliers=ref.inliers, H_b_from_a=H, time_s=time.perf_counter() - t0)
    reg = _finish(base, t0, H, size_a, size_b, matches=len(pts), inliers=ref.inliers, rms_px=rms_px,
                  refined=ref.inliers, xa_inl=pts, xb_inl=np.zeros((0, 2), np.float32), box_a=box_a, K=K,
                  model=cfg.model, R_body_from_cam=R_body_from_cam, attitude_a_rad=attitude_a_rad,
                  max_normal_error_rad=max_normal_error_rad, max_tilt_change_rad=max_tilt_change_rad)
    return replace(reg, full_resolution=True) if taken and reg.ok else reg


FULL_PASS_MIN_FRACTION = 0.7
""":func:`register_predicted`'s full-resolution pass replaces the shrunk fit when it keeps at least this fraction of
its inliers."""


def _full_resolution_pass(full: tuple[np.ndarray, np.ndarray, int], H_small: np.ndarray, rms_small_px: float,
                          pts_small: np.ndarray, inliers: int, cfg: RegisterConfig) -> tuple[np.ndarray, float, bool]:
    """(H, reprojection RMS, taken) in the shrunk frames' pixels after one Lucas-Kanade pass on the full-resolution
    images (:func:`register_predicted`'s ``full``), or the shrunk fit's (and False) when that pass keeps too few
    points."""
    from vision.images import downsample_transform

    full_a, full_b, f = full
    S = downsample_transform(f)
    S_inv = np.linalg.inv(S)
    p = np.asarray(pts_small, np.float64) * f + 0.5 * (f - 1)  # S^-1 of each point
    r = refine_homography_lk(full_a, full_b, S_inv @ H_small @ S, p, window_px=cfg.refine_window_px,
                             threshold_px=cfg.refine_threshold_px * f, seed=cfg.seed, min_inliers=cfg.min_inliers,
                             model=cfg.model, max_level=0)
    if not r.ok or r.inliers < FULL_PASS_MIN_FRACTION * inliers:
        return H_small, rms_small_px, False
    return S @ r.H_b_from_a @ S_inv, r.rms_px / f, True


def usable_points(xy_a_px: np.ndarray, H_pred_b_from_a: np.ndarray, size_b: tuple[int, int], *, margin_px: float,
                  max_point_scale: float = 2.0) -> tuple[int, np.ndarray]:
    """The points of A that :func:`register_predicted` tracks under the prediction ``H_pred_b_from_a``: those whose
    image lies inside B at least ``margin_px`` from its border, without the ones where the mapping scales the image
    by more than ``max_point_scale`` (linear, either way; 0 = no limit). Returns (number in view, the usable points
    (M, 2) float32). A caller can tell from M alone whether a registration can reach an inlier count (inliers <= M).
    """
    Hp = np.asarray(H_pred_b_from_a, float)
    pts = _inside(np.asarray(xy_a_px, np.float64).reshape(-1, 2), Hp, size_b, margin_px=margin_px)
    n_view = len(pts)
    if max_point_scale > 0 and n_view:
        # local area scale of the mapping at each point, det J = det H / w^3: where B magnifies A strongly
        # (the near field long after the keyframe), warping B back means heavy downsampling, whose aliasing
        # biases the tracking; such points are left out
        wz = np.column_stack((pts, np.ones(n_view))) @ (Hp[2] / Hp[2, 2] if abs(Hp[2, 2]) > 1e-12 else Hp[2])
        with np.errstate(divide="ignore", invalid="ignore"):
            sc = np.sqrt(np.abs(np.linalg.det(Hp / (Hp[2, 2] if abs(Hp[2, 2]) > 1e-12 else 1.0))) / np.abs(wz) ** 3)
        pts = pts[(sc <= max_point_scale) & (sc >= 1.0 / max_point_scale)]
    return n_view, pts


TRACK_CELL_PX = 80
"""Side of :func:`track_points`' grid cells on a full-resolution frame, px (the tracker divides it by its
``downsample`` factor: the same grid over the view at every resolution)."""


def track_points(gray: np.ndarray, *, mask: np.ndarray | None = None, max_points: int = 300,
                 cell_px: int = TRACK_CELL_PX) -> np.ndarray:
    """Corners to track from a keyframe (N, 2) float32 px: Shi-Tomasi (``cv2.goodFeaturesToTrack``,
    5 px block) bucketed on a grid of ``cell_px`` cells, each cell with its own quality threshold (1 % of
    its strongest corner) and an equal share of ``max_points``, so that the corners spread over the
    whole ground area. The blurred, low-contrast far field matters most: it stays in view longest when
    driving forward, while a global threshold (and ORB's response ranking) puts nearly every point in
    the textured near field, which leaves the view within a second or two at 1 m/s."""
    import cv2

    h, w = gray.shape[:2]
    nx, ny = max(1, round(w / cell_px)), max(1, round(h / cell_px))
    xs = np.linspace(0, w, nx + 1).astype(int)
    ys = np.linspace(0, h, ny + 1).astype(int)
    cells = [(x0, x1, y0, y1) for y0, y1 in zip(ys[:-1], ys[1:], strict=True)
             for x0, x1 in zip(xs[:-1], xs[1:], strict=True)
             if mask is None or np.any(mask[y0:y1, x0:x1])]
    if not cells:
        return np.zeros((0, 2), np.float32)
    per = max(1, int(math.ceil(max_points / len(cells))))
    min_d = max(4.0, 0.5 * math.sqrt((w / nx) * (h / ny) / per))  # about half the even spacing
    out = []
    for x0, x1, y0, y1 in cells:
        sub_m = None if mask is None else np.ascontiguousarray(mask[y0:y1, x0:x1])
        c = cv2.goodFeaturesToTrack(np.ascontiguousarray(gray[y0:y1, x0:x1]), per, 0.01, min_d, mask=sub_m,
                                    blockSize=5)
        if c is not None:
            out.append(c.reshape(-1, 2) + np.array([x0, y0], np.float32))
    if not out:
        return np.zeros((0, 2), np.float32)
    return np.ascontiguousarray(np.concatenate(out), np.float32)


def _inside(xy_a_px: np.ndarray, H: np.ndarray, size_b: tuple[int, int], *, margin_px: float) -> np.ndarray:
    """The points of A whose image under ``H`` lies inside B at least ``margin_px`` from its border."""
    if len(xy_a_px) == 0:
        return xy_a_px.astype(np.float32)
    q = np.column_stack((xy_a_px, np.ones(len(xy_a_px)))) @ np.asarray(H, float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = q[:, 0] / q[:, 2], q[:, 1] / q[:, 2]
    ok = (q[:, 2] > 0) & (u >= margin_px) & (v >= margin_px) & (u < size_b[0] - margin_px) & (v < size_b[1] - margin_px)
    return xy_a_px[ok].astype(np.float32)


def register_pair(img_a: np.ndarray, img_b: np.ndarray, *, detector: str = _DEF.detector,
                  model: str = _DEF.model, K: np.ndarray | None = None, D: np.ndarray | None = None,
                  R_body_from_cam: np.ndarray | None = None, attitude_a_rad: tuple[float, float] = (0.0, 0.0),
                  ratio: float = _DEF.ratio, estimator: str = _DEF.estimator,
                  threshold_px: float = _DEF.threshold_px,
                  max_features: int = _DEF.max_features,
                  min_inliers: int = _DEF.min_inliers,
                  median_prefilter: str = _DEF.median_prefilter, seed: int = _DEF.seed,
                  mask_a: np.ndarray | None = None, mask_b: np.ndarray | None = None,
                  config: RegisterConfig | None = None) -> Registration:
    """Register image B against image A (both uint8 gray or BGR).

    Parameters are those of :class:`vision.config.RegisterConfig` (a ``config`` given replaces them all),
    plus the calibration of :func:`register_features` and optional detection masks (255 = use).

    Returns
    -------
    Registration
        ``ok=False`` with a ``reason`` for featureless/black frames, too few matches or inliers, or a
        degenerate model; never raises for those.

    Notes
    -----
    The rotation sign is that of ``cv2.getRotationMatrix2D``: if B is A rotated by
    ``getRotationMatrix2D(centre, +2, 1)``, ``rotation_rad`` is ``+radians(2)``.
    """
    t0 = time.perf_counter()
    cfg = config or RegisterConfig(detector=detector, model=model, ratio=ratio, estimator=estimator,
                                   threshold_px=threshold_px, max_features=max_features, min_inliers=min_inliers,
                                   median_prefilter=median_prefilter, seed=seed)
    ga, gb = prepare(img_a, cfg), prepare(img_b, cfg)
    fa = detect_features(ga, cfg, mask=mask_a, prepared=True)
    fb = detect_features(gb, cfg, mask=mask_b, prepared=True)
    size_a = (int(img_a.shape[1]), int(img_a.shape[0]))
    size_b = (int(img_b.shape[1]), int(img_b.shape[0]))
    r = register_features(fa, fb, size_a, size_b, config=cfg, K=K, D=D, R_body_from_cam=R_body_from_cam,
                          attitude_a_rad=attitude_a_rad, images=(ga, gb))
    from dataclasses import replace

    return replace(r, time_s=time.perf_counter() - t0)
