"""Streaming registration roll: frames in, :class:`fusion.types.RollMeasurement` out.

Two modes (``TrackerConfig.mode``):

``keyframe`` (default)
    Each frame is registered against the current keyframe (whose features are cached), the homography
    is decomposed with the intrinsics and the ground normal expected from the mount and the attitude,
    and the camera rotation is mapped to the body frame. A frame is first registered by prediction
    (``TrackerConfig.predict``): the homography of the previous frame, extrapolated at constant velocity,
    warps the frame back onto the keyframe and the keyframe's grid-bucketed corners are tracked by
    pyramidal Lucas-Kanade (:func:`vision.register.register_predicted`; no detection or descriptor
    matching in the frame); only when that fails or is weak is the frame detected and matched globally.
    Keyframes then last until their ground leaves the view (~2 s at 1 m/s with the default
    ``min_inliers_keep``) instead of ~0.5 s with the global ratio test. The body attitude is the keyframe's attitude
    composed with that rotation (rotation matrices, never summed angles), so error accumulates only when
    the keyframe changes. After a good registration the frame becomes the new keyframe when the
    inlier count, the overlap or the keyframe age crosses its threshold; after repeated failures the
    keyframe is re-anchored at the attitude hint. A weak registration against the keyframe makes the last
    good frame (the candidate) the keyframe, and the frame is registered against that instead; when the
    keyframe's corners that the prediction keeps in view at a usable scale (:func:`vision.register.usable_points`)
    are already fewer than ``min_inliers_keep``, that weak registration is not computed at all (inliers cannot
    exceed the points) and the candidate is tried first (the old keyframe only when the candidate fails).
``paper``
    The procedure of the seed paper (section 3.2.2): the uncalibrated in-plane angle ``theta_i`` between
    frames at least ``T1`` apart, accumulated ``delta_i = delta_{i-1} + theta_i``, and a new original
    image (loop) every ``T2`` whose initial angle is the last ``delta``. Kept for comparison: with a
    camera pitched down it is biased (see ``tools/bench/registration.py``).

A failed registration is a measurement with ``ok=False`` and a ``reason``; the tracker never raises for
ordinary field events (black, featureless or sky-only frames, too few inliers).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import cv2
import numpy as np

from fusion.conventions import NS_PER_S, R_world_from_body, euler_from_R, wrap_angle_rad
from fusion.types import RollMeasurement
from vision.config import TrackerConfig, VarianceModel
from vision.features import Features
from vision.geometry import orthonormalize
from vision.images import downsample_gray, downsample_transform, ground_fraction, ground_mask, to_gray, undistort_image
from vision.register import (
    TRACK_CELL_PX,
    Registration,
    detect_features,
    prepare,
    register_features,
    register_predicted,
    track_points,
    usable_points,
)

MIN_GROUND_FRACTION = 0.05
"""A sky mask leaving less than this fraction of the image is a failed frame ("no ground in view")."""


def registration_variance_rad2(model: VarianceModel, reprojection_rms_px: float, inliers: int,
                               focal_px: float) -> float:
    """Variance (rad^2) of a registration angle from its quality (see :class:`vision.config.VarianceModel`)."""
    if not (inliers > 0 and math.isfinite(reprojection_rms_px) and focal_px > 0):
        return math.nan
    s = model.gain * reprojection_rms_px / (focal_px * math.sqrt(inliers))
    return model.floor_rad ** 2 + s * s


def register_pair_predicted(config: TrackerConfig, gray_a: np.ndarray, gray_b: np.ndarray,
                            H_pred_b_from_a: np.ndarray) -> tuple[Registration, np.ndarray]:
    """Frame B registered to frame A on the tracker's predicted path with ``config``'s settings, uncalibrated (no
    intrinsics: the homography only), as :class:`RollTracker` does it against a keyframe (without a sky mask):
    both frames prepared (:func:`vision.register.prepare`) and shrunk by ``config.downsample``, A's corners found
    (:func:`vision.register.track_points`, the tracker's grid), B not detected, the last full-resolution pass as
    configured. ``H_pred_b_from_a`` and the returned homography are in the frames' own (full-resolution) pixels; the
    returned one is the prediction again when the registration failed. For benchmarks and tests on pairs of real
    frames without calibration."""
    f = config.downsample
    S = downsample_transform(f)
    fa, fb = prepare(to_gray(gray_a), config.register), prepare(to_gray(gray_b), config.register)
    a, b = downsample_gray(fa, f), downsample_gray(fb, f)
    pts = track_points(a, max_points=config.predict_max_points, cell_px=TRACK_CELL_PX // f)
    size = (a.shape[1], a.shape[0])
    full = (fa, fb, f) if config.full_pass_active else None
    r = register_predicted(pts, a, b, S @ np.asarray(H_pred_b_from_a, float) @ np.linalg.inv(S), size, size,
                           full=full, **config.predict_options())
    return r, (np.linalg.inv(S) @ r.H_b_from_a @ S if r.ok else np.asarray(H_pred_b_from_a, float))


class _LazyMask:
    """The sky mask of one frame, computed on first use: a frame registered on the predicted path needs none
    (only detection and the keyframe corners use it)."""

    __slots__ = ("_fn", "_rp", "_mask", "_done")

    def __init__(self, fn: Callable[[float, float], np.ndarray | None], rp: tuple[float, float]) -> None:
        self._fn, self._rp = fn, rp
        self._mask: np.ndarray | None = None
        self._done = False

    def get(self) -> np.ndarray | None:
        if not self._done:
            self._mask, self._done = self._fn(*self._rp), True
        return self._mask


CLOCK_RESET_NS = 1_000_000_000
"""A frame stamped more than this before the last registered one is a camera clock reset (registered), not a
reordered message (dropped), ns."""

MASK_STEP_RAD = 0.005
"""The sky mask is computed for the attitude hint rounded to this step, rad (see ``RollTracker._mask``)."""


@dataclass(slots=True)
class _Keyframe:
    id: int
    t_ns: int
    features: Features | None  # None until needed (detected on the first global registration against it)
    gray: np.ndarray  # preprocessed (undistorted) image, for the photometric steps
    R_world_from_body: np.ndarray
    roll_pitch_rad: tuple[float, float]  # attitude used for the ground-normal prior of this keyframe
    mask: _LazyMask | None = None  # sky mask of the frame (for a lazy detection)
    track_xy_px: np.ndarray | None = None  # corners tracked on the predicted path (track_points)
    half: np.ndarray | None = None  # cv2.pyrDown(gray), made on first use by the predicted path's coarse pass
    full: np.ndarray | None = None  # the frame before downsample (TrackerConfig.full_resolution_pass)
    hint_roll_rad: float | None = None  # the attitude hint's roll at this frame (max_hint_disagreement_rad)


class RollTracker:
    """Feed frames, get roll measurements (see the module docstring for the modes).

    Parameters
    ----------
    config : tracker options.
    K : 3x3 intrinsics, px (``CameraInfo.K``); required in ``keyframe`` mode.
    D : distortion coefficients (plumb-bob / OpenCV order) or None. With a non-zero ``D`` every frame is
        undistorted first (:func:`vision.images.undistort_image`, same ``K``), so that detection, the sky
        mask, the prediction and the photometric refinement all work in one pinhole pixel frame.
    image_size : (width, height) px of the frames that will be fed (before ``config.downsample``).
    R_base_from_optical : camera mount, from ``/tf_static`` (``base_link`` -> optical frame).
    initial_roll_rad, initial_pitch_rad : attitude of the first keyframe (yaw starts at 0).

    Measurement ``extra`` keys: ``time_s``, ``features`` (detected in this frame; 0 when the predicted
    path needed no detection), ``path`` (1.0 predicted, 0.0 global descriptor matching), ``full_pass`` (1.0 when
    the predicted path's last full-resolution pass was taken, ``TrackerConfig.full_resolution_pass``), ``overlap``,
    ``refined_points``, ``normal_error_rad``, ``rotation_rad``, ``new_keyframe`` (1.0 when the keyframe
    changed), ``reanchored`` (1.0 on the failure that re-anchored the keyframe after
    ``max_failures_before_reset`` failures and on the first good measurement against that keyframe: its
    attitude is the hint, not a registration, so the estimator should give the keyframe jump a large
    variance).
    """

    def __init__(self, config: TrackerConfig, *, K: np.ndarray | None, D: np.ndarray | None,
                 image_size: tuple[int, int], R_base_from_optical: np.ndarray, initial_roll_rad: float = 0.0,
                 initial_pitch_rad: float = 0.0) -> None:
        self.config = config
        if config.mode == "keyframe" and K is None:
            raise ValueError("RollTracker: keyframe mode needs the intrinsics K (CameraInfo)")
        self._K = None if K is None else np.asarray(K, float).reshape(3, 3)
        self._D = None if D is None or not np.any(np.asarray(D, float) != 0) else np.asarray(D, float).ravel()
        if self._K is None:
            self._D = None  # nothing to undistort with
        self._size_in = (int(image_size[0]), int(image_size[1]))
        f = int(config.downsample)  # frames are shrunk first; everything after works in the shrunk pixel frame
        if self._size_in[0] < f or self._size_in[1] < f:
            raise ValueError(f"RollTracker: a {self._size_in[0]}x{self._size_in[1]} px frame cannot be downsampled "
                             f"by {f}")
        self._size = (self._size_in[0] // f, self._size_in[1] // f)
        self._K_full = self._K  # intrinsics of the frames as fed
        if f > 1 and self._K is not None:
            self._K = downsample_transform(f) @ self._K
        self._g_full: np.ndarray | None = None  # the current frame before downsample (full_resolution_pass)
        self._Rbo = np.asarray(R_base_from_optical, float).reshape(3, 3)
        self._focal_px = float(self._K[0, 0]) if self._K is not None else float(max(self._size))
        self._R_wb_last = R_world_from_body(initial_roll_rad, initial_pitch_rad, 0.0)
        self._t_wb_last_ns: int | None = None  # capture stamp of the frame _R_wb_last belongs to (None: none yet)
        self._initial = (float(initial_roll_rad), float(initial_pitch_rad))
        self._kf: _Keyframe | None = None
        self._next_id = 0
        self._failures = 0
        self._t_fed_ns: int | None = None  # capture stamp of the last frame registered (only later ones are)
        self._mask_cache: tuple[tuple[float, float], np.ndarray] | None = None
        self._candidate: _Keyframe | None = None  # last well-registered frame: the next keyframe
        self._H_last: np.ndarray | None = None  # keyframe -> last good frame (None: no prediction)
        self._H_step = np.eye(3)  # last frame-to-frame homography (constant-velocity prediction)
        self._reanchored = False
        # paper mode state
        self._prev: tuple[int, Features, np.ndarray] | None = None
        self._loop_theta0_rad = float(initial_roll_rad)
        self._loop_delta_rad = 0.0

    # ------------------------------------------------------------------ helpers
    @property
    def keyframe_id(self) -> int:
        return self._kf.id if self._kf is not None else -1

    def _method(self) -> str:
        r = self.config.register
        return f"{self.config.mode}-{r.model}-{r.detector}"

    def _mask(self, roll_rad: float, pitch_rad: float) -> np.ndarray | None:
        if self._K is None:
            return None
        # the mask of the attitude rounded to MASK_STEP_RAD (~0.29 deg: the horizon moves by < 1.5 px at 500 px focal
        # length, against the sky margin's 3 deg): a function of the rounded attitude only, so that hints differing by
        # hundredths of a degree (e.g. a rejected IMU sample upstream) give the same mask and the same corners
        key = (round(roll_rad / MASK_STEP_RAD) * MASK_STEP_RAD, round(pitch_rad / MASK_STEP_RAD) * MASK_STEP_RAD)
        if self._mask_cache is not None and self._mask_cache[0] == key:
            return self._mask_cache[1]
        R_wo = R_world_from_body(*key) @ self._Rbo
        # frames are undistorted before they get here (see __init__), so the pinhole mask is exact
        m = ground_mask(self._size, self._K, R_wo, margin_rad=self.config.sky_margin_rad)
        self._mask_cache = (key, m)
        return m

    def _ground_fraction(self, roll_rad: float, pitch_rad: float) -> float:
        """Fraction of the image below the masked horizon (1.0 without intrinsics: no mask)."""
        if self._K is None:
            return 1.0
        R_wo = R_world_from_body(roll_rad, pitch_rad) @ self._Rbo
        return ground_fraction(self._size, self._K, R_wo, margin_rad=self.config.sky_margin_rad)

    def _features(self, kf: _Keyframe) -> Features:
        """The keyframe's features, detected on first use (the predicted path needs none)."""
        if kf.features is None:
            kf.features = detect_features(kf.gray, self.config.register, mask=kf.mask.get() if kf.mask else None,
                                          prepared=True)
        return kf.features

    def _fail(self, t_ns: int, reason: str, **kw: float | int) -> RollMeasurement:
        kf = self._kf
        return RollMeasurement(
            t_ns=int(t_ns), ok=False, reason=reason, method=self._method(),
            keyframe_id=kf.id if kf is not None else 0, keyframe_t_ns=kf.t_ns if kf is not None else 0,
            keyframe_age_s=(t_ns - kf.t_ns) / NS_PER_S if kf is not None else 0.0, **kw,  # type: ignore[arg-type]
        )

    def _track_points(self, gray: np.ndarray, mask: _LazyMask | None) -> np.ndarray | None:
        if not (self.config.predict and self.config.mode == "keyframe"):
            return None
        return track_points(gray, mask=mask.get() if mask is not None else None,
                            max_points=self.config.predict_max_points,
                            cell_px=TRACK_CELL_PX // self.config.downsample)

    def _new_keyframe(self, t_ns: int, feats: Features, gray: np.ndarray, R_wb: np.ndarray,
                      rp: tuple[float, float], mask: _LazyMask | None = None, levelled: bool = False) -> None:
        self._kf = _Keyframe(self._next_id, int(t_ns), feats, gray, orthonormalize(R_wb), rp, mask,
                             self._track_points(gray, mask), full=self._g_full,
                             hint_roll_rad=rp[0] if levelled else None)
        self._next_id += 1

    def _promote(self, cand: _Keyframe) -> _Keyframe:
        """``cand`` as a keyframe with the next id (taken when adopted); its features stay lazy (:meth:`_features`)."""
        return _Keyframe(self._next_id, cand.t_ns, cand.features, cand.gray, cand.R_world_from_body,
                         cand.roll_pitch_rad, cand.mask, self._track_points(cand.gray, cand.mask), full=cand.full,
                         hint_roll_rad=cand.hint_roll_rad)

    @property
    def chain_t_ns(self) -> int | None:
        """Capture stamp of the last frame the chain's attitude belongs to (None before the first keyframe)."""
        return self._t_wb_last_ns if self._kf is not None else None

    def relevel(self, roll_rad: float, pitch_rad: float) -> np.ndarray | None:
        """Tilt the whole chain (keyframe, promotion candidate, last attitude) by the world-frame rotation that makes
        its attitude at :attr:`chain_t_ns` the body's ``(roll_rad, pitch_rad)``, heading kept: for a chain anchored
        from a rough guess (e.g. the accelerometer attitude of the first IMU samples) once a levelled attitude at
        that time is known (after a re-anchor: the new keyframe's). Only the level of later measurements changes, not
        their differences within a keyframe.
        Returns that rotation ``R_new_from_old`` of the world frame (3x3: earlier measurements of the chain can be
        re-expressed with it), or None (nothing changed) in paper mode, before the first keyframe, or for a
        non-finite attitude."""
        if self.config.mode != "keyframe" or self._kf is None or not (math.isfinite(roll_rad)
                                                                      and math.isfinite(pitch_rad)):
            return None
        _, _, yaw = euler_from_R(self._R_wb_last)
        Rc = R_world_from_body(float(roll_rad), float(pitch_rad), yaw) @ self._R_wb_last.T
        kfs = [self._kf] + ([self._candidate] if self._candidate is not None and self._candidate is not self._kf
                            else [])
        for k in kfs:
            k.R_world_from_body = orthonormalize(Rc @ k.R_world_from_body)
            r, p, _ = euler_from_R(k.R_world_from_body)
            k.roll_pitch_rad = (r, p)
            k.hint_roll_rad = r  # the re-levelled chain's roll: levelled (a hint from the levelling was rough)
        self._R_wb_last = orthonormalize(Rc @ self._R_wb_last)
        return Rc

    # ------------------------------------------------------------------ main entry
    def feed(self, t_ns: int, gray: np.ndarray, attitude_hint: tuple[float, float] | None = None, *,
             hint_levelled: bool = True) -> RollMeasurement:
        """Register one frame (uint8 gray or BGR, ``image_size``) captured at ``t_ns``.

        ``attitude_hint`` = (roll, pitch) rad of the body from the fused estimator, when available: it
        positions the sky mask and the expected ground normal, and re-anchors a lost keyframe.
        ``hint_levelled``: the hint comes from a levelled estimator (False while it still levels: its start-up
        attitude is rough); only then is it compared with the registrations (``max_hint_disagreement_rad``).
        A frame whose stamp is not after the last registered frame's (a duplicated or reordered message) is not
        registered: a failed measurement, the tracker's state unchanged (as for a frame without ground in view). A
        stamp more than ``CLOCK_RESET_NS`` before it is a camera clock reset, and is registered.
        """
        t_start = time.perf_counter()
        if self._t_fed_ns is not None and self._t_fed_ns - CLOCK_RESET_NS < t_ns <= self._t_fed_ns:
            # a duplicated or reordered message: registering it again would reset the constant-velocity prediction
            return self._fail(t_ns, f"stamp not after the previous frame's ({self._t_fed_ns} ns): duplicate or out "
                                    "of order, not registered")
        g = to_gray(gray)
        if (g.shape[1], g.shape[0]) != self._size_in:
            raise ValueError(f"frame at t={t_ns} ns: size {g.shape[1]}x{g.shape[0]} != configured "
                             f"{self._size_in[0]}x{self._size_in[1]}")
        if attitude_hint is not None and all(math.isfinite(float(x)) for x in attitude_hint):
            rp = (float(attitude_hint[0]), float(attitude_hint[1]))
        else:
            r0, p0, _ = euler_from_R(self._R_wb_last)
            rp = (r0, p0)
        mask = _LazyMask(self._mask, rp)
        if self._ground_fraction(*rp) < MIN_GROUND_FRACTION:
            return self._fail(t_ns, "no ground below the horizon in view (sky mask)")
        self._t_fed_ns = int(t_ns)  # from here on the frame is registered (changes the tracker's state)
        # on the frame as fed: the median prefilter first (its impulse test needs the impulses, which undistortion
        # and downsampling smear), then undistortion (the unscaled intrinsics), then downsample
        g = prepare(g, self.config.register)
        if self._D is not None:
            assert self._K_full is not None  # D is only kept with intrinsics
            g = undistort_image(g, self._K_full, self._D)
        if self.config.mode == "keyframe" and self.config.full_pass_active:
            self._g_full = g  # for the predicted path's last pass
        g = downsample_gray(g, self.config.downsample)
        if self.config.mode == "paper":
            feats = detect_features(g, self.config.register, mask=mask.get(), prepared=True)
            m = self._feed_paper(t_ns, feats, g)
            m.extra["features"] = float(len(feats))
        else:
            m = self._feed_keyframe(t_ns, g, mask, rp, attitude_hint is not None,
                                    attitude_hint is not None and hint_levelled)
        m.extra["time_s"] = time.perf_counter() - t_start
        return m

    def _feed_keyframe(self, t_ns: int, g: np.ndarray, mask: _LazyMask, rp: tuple[float, float],
                       hinted: bool, levelled: bool) -> RollMeasurement:
        cfg = self.config
        need = cfg.register.min_inliers
        feats: Features | None = None

        def detected() -> Features:
            nonlocal feats
            if feats is None:
                feats = detect_features(g, cfg.register, mask=mask.get(), prepared=True)
            return feats

        if self._kf is None:
            f0 = detected()
            if len(f0) < need:
                m0 = self._fail(t_ns, f"first keyframe: too few features ({len(f0)} < {need})")
                m0.extra["features"] = float(len(f0))
                return m0
            # the first keyframe at the frame's hint (the constructor's attitude may be older: a failed first frame)
            R0 = R_world_from_body(rp[0], rp[1], 0.0) if hinted else self._R_wb_last
            self._new_keyframe(t_ns, f0, g, R0, rp, mask, levelled)
            self._R_wb_last, self._t_wb_last_ns = R0, int(t_ns)
            self._H_last, self._H_step = np.eye(3), np.eye(3)
            kf = self._kf
            assert kf is not None
            roll, pitch, yaw = euler_from_R(kf.R_world_from_body)
            return RollMeasurement(
                t_ns=int(t_ns), ok=True, roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw, delta_roll_rad=0.0,
                delta_pitch_rad=0.0, delta_yaw_rad=0.0, var_rad2=cfg.variance.floor_rad ** 2, keyframe_id=kf.id,
                keyframe_t_ns=kf.t_ns, matches=0, inliers=0, reprojection_rms_px=0.0,
                keyframe_age_s=0.0, method=self._method(), extra={"new_keyframe": 1.0, "features": float(len(f0))},
            )
        H_pred = None
        if cfg.predict and self._H_last is not None:
            H_pred = self._H_step @ self._H_last
        cand = self._candidate
        can_promote = cand is not None and cand.t_ns != self._kf.t_ns
        usable = None
        if H_pred is not None and self._kf.track_xy_px is not None:
            usable = usable_points(self._kf.track_xy_px, H_pred, self._size, margin_px=cfg.register.refine_window_px)
        # with a candidate to promote, a weak predicted registration is not retried globally against the old
        # keyframe: the candidate (the last good frame) is registered instead, as it would be after a weak result.
        # When the keyframe has fewer usable points in view than min_inliers_keep, its predicted result would be
        # weak whatever the tracking gives (inliers <= points): the candidate is tried first, and the old keyframe
        # only when that fails
        doomed = can_promote and usable is not None and len(usable[1]) < cfg.min_inliers_keep
        r: Registration | None = None
        predicted = False
        if not doomed:
            r, predicted = self._register(self._kf, g, H_pred, detected, accept_weak=can_promote, usable=usable)
        weak = r is None or (not r.ok) or self._weak(r, t_ns, self._kf)
        promoted = False
        if weak and cand is not None and can_promote:
            # the last good frame becomes the keyframe (its link to the old keyframe was strong), and this
            # frame is registered against it: every link of the chain keeps >= min_inliers_keep inliers
            ckf = self._promote(cand)
            r2, p2 = self._register(ckf, g, self._H_step if cfg.predict else None, detected)
            if r2.ok:
                self._kf = ckf
                self._next_id += 1
                r, predicted, promoted = r2, p2, True
        if r is None:  # a doomed keyframe whose candidate failed too: its (weak) result, as without the shortcut
            r, predicted = self._register(self._kf, g, H_pred, detected, accept_weak=True, usable=usable)
        kf = self._kf
        age_s = (t_ns - kf.t_ns) / NS_PER_S
        if r.ok and levelled and kf.hint_roll_rad is not None:
            bad = self._hint_disagreement(kf, r.R_bodyA_from_bodyB, rp)
            if bad:
                r = replace(r, ok=False, reason=bad)
        if not r.ok:
            self._failures += 1
            reason = r.reason
            reanchor = False
            if self._failures >= cfg.max_failures_before_reset and len(detected()) >= max(need, cfg.min_inliers_keep):
                # lost: re-anchor at the hint (or the last attitude); the estimator sees a new keyframe id
                _, _, yaw_last = euler_from_R(self._R_wb_last)
                R_wb = R_world_from_body(rp[0], rp[1], yaw_last) if hinted else self._R_wb_last
                self._new_keyframe(t_ns, detected(), g, R_wb, rp, mask, levelled)
                self._R_wb_last, self._t_wb_last_ns = R_wb, int(t_ns)  # the new chain's attitude (relevel, hint)
                self._candidate = None
                self._failures = 0
                self._H_last, self._H_step = np.eye(3), np.eye(3)
                self._reanchored = reanchor = True
                reason += f"; keyframe re-anchored after {cfg.max_failures_before_reset} failures"
            mf = self._fail(t_ns, reason, matches=r.matches, inliers=r.inliers,
                            reprojection_rms_px=r.reprojection_rms_px)
            mf.extra["features"] = float(len(feats)) if feats is not None else 0.0
            if reanchor:
                mf.extra["reanchored"] = 1.0
            return mf
        self._failures = 0
        H = np.asarray(r.H_b_from_a, float)
        if promoted or self._H_last is None:
            self._H_step = H.copy() if promoted else np.eye(3)
        else:
            self._H_step = H @ np.linalg.inv(self._H_last)
        self._H_last = H
        R_wb = kf.R_world_from_body @ r.R_bodyA_from_bodyB
        self._R_wb_last = R_wb
        self._t_wb_last_ns = int(t_ns)
        roll, pitch, yaw = euler_from_R(R_wb)
        vm = cfg.variance if not predicted else replace(cfg.variance, gain=cfg.variance.predicted_gain)
        var = registration_variance_rad2(vm, r.reprojection_rms_px, r.refined_points or r.inliers, self._focal_px)
        extra = {"overlap": r.overlap, "refined_points": float(r.refined_points),
                 "normal_error_rad": r.normal_error_rad, "rotation_rad": r.rotation_rad,
                 "path": 1.0 if predicted else 0.0, "features": float(len(feats)) if feats is not None else 0.0,
                 "full_pass": 1.0 if r.full_resolution else 0.0}
        if promoted:
            extra["new_keyframe"] = 1.0
        if self._reanchored:
            extra["reanchored"] = 1.0
            self._reanchored = False
        m = RollMeasurement(
            t_ns=int(t_ns), ok=True, roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw, delta_roll_rad=r.roll_rad,
            delta_pitch_rad=r.pitch_rad, delta_yaw_rad=r.yaw_rad, var_rad2=var, keyframe_id=kf.id,
            keyframe_t_ns=kf.t_ns, matches=r.matches, inliers=r.inliers, reprojection_rms_px=r.reprojection_rms_px,
            keyframe_age_s=age_s, method=self._method(), extra=extra,
        )
        this = _Keyframe(-1, int(t_ns), feats, g, orthonormalize(R_wb), (roll, pitch) if not hinted else rp, mask,
                         full=self._g_full, hint_roll_rad=rp[0] if levelled else None)
        if self._weak(r, t_ns, kf):
            # even against the freshest keyframe the link is weak: this frame becomes the keyframe
            self._kf = self._promote(this)
            self._next_id += 1
            self._candidate = None
            self._H_last = np.eye(3)  # the frame-to-frame step (_H_step) does not depend on the keyframe
        else:
            self._candidate = this
        return m

    def _hint_disagreement(self, kf: _Keyframe, R_ab: np.ndarray, rp: tuple[float, float]) -> str:
        """Why a registration (body rotation ``R_ab`` against ``kf``) is refused by the attitude hints
        (``max_hint_disagreement_rad``), or "" when its roll change agrees with the hints'. Roll only: the fused
        pitch is the weaker hint (right after the levelling it still moves by a degree or more as the accelerometer
        and odometry updates come in: seen on the committed short log)."""
        limit = self.config.max_hint_disagreement_rad
        assert kf.hint_roll_rad is not None
        r_k, _, _ = euler_from_R(kf.R_world_from_body)
        r_b, _, _ = euler_from_R(kf.R_world_from_body @ R_ab)
        d_roll = wrap_angle_rad(r_b - r_k)
        h_roll = wrap_angle_rad(rp[0] - kf.hint_roll_rad)
        if abs(d_roll - h_roll) <= limit:
            return ""
        return (f"roll change {math.degrees(d_roll):+.2f} deg since the keyframe against the attitude hint's "
                f"{math.degrees(h_roll):+.2f} deg (more than {math.degrees(limit):g} deg apart): a false registration")

    def _register(self, kf: _Keyframe, g: np.ndarray, H_pred: np.ndarray | None,
                  detected: Callable[[], Features], accept_weak: bool = False,
                  usable: tuple[int, np.ndarray] | None = None) -> tuple[Registration, bool]:
        """Register ``g`` against ``kf``: the predicted (local) path first when a prediction exists, the
        global descriptor path (features detected in ``g``) when that fails, or when it is weak (fewer than
        ``min_inliers_keep`` inliers) unless ``accept_weak``. ``usable``: :func:`vision.register.usable_points` of
        ``kf``'s corners under ``H_pred``, when already computed. Returns (result, predicted)."""
        cfg = self.config
        kw = {"K": self._K, "R_body_from_cam": self._Rbo, "attitude_a_rad": kf.roll_pitch_rad,
              "max_normal_error_rad": cfg.normal_check_rad, "max_tilt_change_rad": cfg.max_tilt_change_rad}
        rp = None
        if H_pred is not None and kf.track_xy_px is not None:
            if cfg.predict_coarse_half and kf.half is None:
                kf.half = cv2.pyrDown(kf.gray)
            full = None
            if kf.full is not None and self._g_full is not None:
                full = (kf.full, self._g_full, cfg.downsample)
            rp = register_predicted(kf.track_xy_px, kf.gray, g, H_pred, self._size, self._size, half_a=kf.half,
                                    usable=usable, full=full, **cfg.predict_options(), **kw)  # type: ignore[arg-type]
            if rp.ok and (accept_weak or rp.inliers >= cfg.min_inliers_keep):
                return rp, True
        r = register_features(self._features(kf), detected(), self._size, self._size, config=cfg.register,
                              images=(kf.gray, g), **kw)  # type: ignore[arg-type]
        if rp is not None and rp.ok and (not r.ok or r.inliers < rp.inliers):
            return rp, True  # weak but better than the global match (e.g. an old keyframe's near field)
        return r, False

    def _weak(self, r: Registration, t_ns: int, kf: _Keyframe) -> bool:
        cfg = self.config
        return (r.inliers < cfg.min_inliers_keep or r.overlap < cfg.min_overlap
                or (t_ns - kf.t_ns) / NS_PER_S > cfg.max_keyframe_age_s)

    def _feed_paper(self, t_ns: int, feats: Features, g: np.ndarray) -> RollMeasurement:
        cfg = self.config
        need = cfg.register.min_inliers
        if self._prev is None:
            if len(feats) < need:
                return self._fail(t_ns, f"first image: too few features ({len(feats)} < {need})")
            self._prev = (int(t_ns), feats, g)
            self._new_keyframe(t_ns, feats, g, self._R_wb_last, self._initial)
            self._loop_theta0_rad, self._loop_delta_rad = self._initial[0], 0.0
            kf = self._kf
            assert kf is not None
            return RollMeasurement(t_ns=int(t_ns), ok=True, roll_rad=self._loop_theta0_rad, delta_roll_rad=0.0,
                                   var_rad2=cfg.variance.floor_rad ** 2, keyframe_id=kf.id, keyframe_t_ns=kf.t_ns,
                                   matches=0, inliers=0, reprojection_rms_px=0.0,
                                   method=self._method(), extra={"new_keyframe": 1.0})
        t_prev, f_prev, g_prev = self._prev
        if (t_ns - t_prev) < cfg.paper_t1_s * NS_PER_S:
            return self._fail(t_ns, "paper mode: frame skipped (within T1 of the previous image)")
        r = register_features(f_prev, feats, self._size, self._size, config=cfg.register, images=(g_prev, g))
        kf = self._kf
        assert kf is not None
        if not r.ok:
            return self._fail(t_ns, r.reason, matches=r.matches, inliers=r.inliers,
                              reprojection_rms_px=r.reprojection_rms_px)
        self._loop_delta_rad += r.rotation_rad  # delta_i = delta_{i-1} + theta_i
        self._prev = (int(t_ns), feats, g)
        roll = self._loop_theta0_rad + self._loop_delta_rad
        var = registration_variance_rad2(cfg.variance, r.reprojection_rms_px, r.refined_points or r.inliers,
                                         self._focal_px)
        m = RollMeasurement(
            t_ns=int(t_ns), ok=True, roll_rad=roll, delta_roll_rad=self._loop_delta_rad, var_rad2=var,
            keyframe_id=kf.id, keyframe_t_ns=kf.t_ns, matches=r.matches, inliers=r.inliers,
            reprojection_rms_px=r.reprojection_rms_px, keyframe_age_s=(t_ns - kf.t_ns) / NS_PER_S,
            method=self._method(), extra={"rotation_rad": r.rotation_rad},
        )
        if (t_ns - kf.t_ns) >= cfg.paper_t2_s * NS_PER_S:  # new loop: new original image, theta0' = delta
            self._new_keyframe(t_ns, feats, g, R_world_from_body(roll, 0.0), (roll, 0.0))
            self._loop_theta0_rad, self._loop_delta_rad = roll, 0.0
            m.extra["new_keyframe"] = 1.0
        return m
