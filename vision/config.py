"""Configuration of registration and tracking (frozen dataclasses, units in names, documented defaults).

Defaults were chosen from ``fieldroll bench registration`` (see ``tools/bench/registration.py``):

* ``ratio = 0.8``: Lowe's ratio test threshold. The paper used alpha = 0.6 (MATLAB's default). On the
  22 field photos x 13 conditions x 100 runs (``fieldroll bench registration``, ORB, MSAC, refinement)
  no ratio from 0.6 to 0.9 failed and the mean error stayed at 0.0031 deg, but 0.8 keeps 20 % more
  inliers than 0.6 (153.9 vs 127.7 per pair; 91 vs 68 at scale 0.6, the hardest condition) with an
  inlier fraction of 0.87, while 0.9 adds only 5 % more inliers at an inlier fraction of 0.77 (twice the
  outliers). More inliers keep keyframes longer in the tracker, hence 0.8.
* ``estimator = "msac"``: OpenCV's ``USAC_DEFAULT`` configuration (uniform sampling, **MSAC** truncated
  quadratic score, inner + iterative local optimisation), called through ``cv2.UsacParams`` with
  ``score = SCORE_METHOD_MSAC`` so that the seed is fixed and runs are reproducible; ``"magsac"`` is
  MAGSAC++ (``SCORE_METHOD_MAGSAC`` + sigma-consensus local optimisation, as ``USAC_MAGSAC``);
  ``"ransac"`` is classic RANSAC (inlier count score, ``cv2.RANSAC``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

MODELS = ("homography", "similarity")
ESTIMATORS = ("msac", "magsac", "ransac")
TRACKER_MODES = ("keyframe", "paper")
MEDIAN_MODES = ("auto", "on", "off")
DOWNSAMPLE_FACTORS = (1, 2, 4)
"""Integer factors by which the tracker may shrink its frames (``TrackerConfig.downsample``)."""


@dataclass(frozen=True, slots=True)
class RegisterConfig:
    """Options of :func:`vision.register.register_pair` and the tracker's registration step.

    Attributes
    ----------
    detector : registry name (``vision.detectors.available()``); default ``"orb"``.
    max_features : keypoint budget per image (default 500: the speed goal of 10 ms per 640x480 frame
        against a cached keyframe; matching cost grows with the square of the budget).
    model : ``"homography"`` (ground plane, default) or ``"similarity"`` (the paper's uncalibrated
        alternative: rotation, uniform scale, translation).
    estimator : ``"msac"`` (default), ``"magsac"`` or ``"ransac"``.
    ratio : ratio-test threshold, nearest / second-nearest descriptor distance (default 0.8).
    threshold_px : inlier threshold of the robust estimator, px (default 2.0).
    max_iterations : robust estimator iteration cap (default 2000).
    confidence : robust estimator stopping confidence (default 0.999).
    min_inliers : fewer inliers is a failed registration (default 12).
    median_prefilter : 3x3 median filter before detection: ``"auto"`` (default) filters only frames
        with impulse noise (more than ``IMPULSE_FRACTION`` of the pixels are 0/255 outliers from their
        3x3 median), ``"on"`` always, ``"off"`` never. The median removes salt-and-pepper noise, which
        otherwise draws the keypoint budget onto noise pixels; on clean frames it also removes fine
        soil texture (on the simulator's frames ~40 % fewer inliers), hence ``"auto"``.
    seed : seed of the robust estimator's random sampler (default 0; results are reproducible).
    refine : refine the homography photometrically after the robust fit (default True): image B is
        warped into A with the fitted model, the inlier points are tracked from A into the warped B
        with pyramidal Lucas-Kanade (gain/offset compensated), and the model is refitted (MSAC,
        ``refine_threshold_px``) to the sub-pixel correspondences. Keypoint positions of FAST/ORB are
        integer pixels of a pyramid level; the refinement removes that quantisation error. Needs the
        images (``register_pair`` and the tracker have them; ``register_features`` only when given).
    refine_window_px : Lucas-Kanade window side, px (default 15).
    refine_threshold_px : inlier threshold of the refit, px (default 1.0). 0.5 (``fieldroll bench registration
        --sim-modes keyframe-refine0.5``) is better on the simulator and separates the two planes of a crop canopy
        (``SimConfig.canopy_height_m``): on 8 flat seeds frame-vs-keyframe roll error p95 0.0104 -> 0.0085 deg, mean
        |drift| over 60 s 0.049 -> 0.024 deg; under a 0.4 m canopy the vision-only mean of the two headland-turn logs
        0.43 / 0.60 -> 0.16 / 0.12 deg (``fieldroll bench fusion --heldout --canopy-height-m 0.4 --config``, calibrated
        rows: every goal met instead of all but those two). But real frames are not tracked that accurately: on the
        maize video (``--sections video``) it registered 4 instead of 68 of 91 pairs at 20 fps and 103 instead of 170
        frames on the tracker's predicted path; and without calibration the canopy turn log of seed 2 got worse
        (vision mean 0.21 -> 0.56 deg). So 1.0 stays.
    refine_max_points : at most this many inliers are tracked (an evenly spaced subset; default 200):
        the refined angle is limited by the model, not by the point count, beyond ~100 points.
    """

    detector: str = "orb"
    max_features: int = 500
    model: str = "homography"
    estimator: str = "msac"
    ratio: float = 0.8
    threshold_px: float = 2.0
    max_iterations: int = 2000
    confidence: float = 0.999
    min_inliers: int = 12
    median_prefilter: str = "auto"
    seed: int = 0
    refine: bool = True
    refine_window_px: int = 15
    refine_threshold_px: float = 1.0
    refine_max_points: int = 200

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model: {self.model!r} is not one of {', '.join(MODELS)}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator: {self.estimator!r} is not one of {', '.join(ESTIMATORS)}")
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"ratio: {self.ratio} must be in (0, 1]")
        if not self.threshold_px > 0.0:
            raise ValueError(f"threshold_px: {self.threshold_px} must be > 0")
        if self.min_inliers < 4:
            raise ValueError(f"min_inliers: {self.min_inliers} must be >= 4 (a homography needs 4 points)")
        if self.median_prefilter not in MEDIAN_MODES:
            raise ValueError(f"median_prefilter: {self.median_prefilter!r} is not one of {', '.join(MEDIAN_MODES)}")
        if self.max_features < 4:
            raise ValueError(f"max_features: {self.max_features} must be >= 4")
        if self.refine_window_px < 3:
            raise ValueError(f"refine_window_px: {self.refine_window_px} must be >= 3 (Lucas-Kanade window)")
        if not 0.0 < self.confidence <= 1.0:
            raise ValueError(f"confidence: {self.confidence} must be in (0, 1]")


TRACKER_STRICT = frozenset({"register.threshold_px", "register.max_iterations", "register.refine_threshold_px",
                            "register.refine_max_points", "max_keyframe_age_s", "paper_t2_s", "predict_max_shift_px",
                            "normal_check_rad", "max_tilt_change_rad", "max_hint_disagreement_rad"})
"""Tracker settings that must be > 0 (every other number must be finite and >= 0)."""
MAX_PREDICT_LEVELS = 6
"""Pyramid levels above the full resolution: 6 reaches ~450 px with the 15 px window, beyond any frame-to-frame
motion; more only cost memory (a 1e6 made OpenCV fail to allocate)."""
MAX_REFINE_PASSES = 3
"""Full-resolution re-warp passes of the predicted path: the second already leaves nothing to correct."""


@dataclass(frozen=True, slots=True)
class VarianceModel:
    """Empirical variance of a registration roll change (rad^2), calibrated against the simulator.

    ``var = floor_rad ** 2 + (gain * reprojection_rms_px / (focal_px * sqrt(inliers))) ** 2``: the
    roll of a homography fitted to ``n`` points with pixel noise ``sigma`` scales like
    ``sigma / (f * sqrt(n))`` times a geometry factor ``gain``; ``floor_rad`` covers the model error
    (non-planar ground, interpolation). Defaults fitted to 624 frame-vs-keyframe errors on simulator
    logs (seeds 0-3 with the headland turn, straight seeds 0-1; ``fieldroll bench registration
    --sections sim`` shows the NIS): binned RMS error 0.0036-0.0050 deg against
    ``rms / (f sqrt(n))`` 0.00036-0.00054 deg gives ``gain`` 8.6 and ``floor`` 0.002 deg. The simulator's
    ground is planar; on real fields (3-D crops, blur) the errors are larger, so ``var_rad2`` is optimistic
    there until it is recalibrated against real logs.
    """

    gain: float = 8.6
    floor_rad: float = math.radians(0.002)
    predicted_gain: float = 2.5
    """``gain`` of the tracker's predicted path (LK-tracked corners, ``vision.register.register_predicted``):
    its reprojection RMS (0.2-0.4 px) is dominated by interpolation of the warped image rather than by
    the roll error. Fitted for NIS mean 1 to 989 predicted frame-vs-keyframe errors (simulator, straight
    seeds 0-1 60 s, turn seeds 0-3; 2.48, with 5.0 % of NIS above 3.84); RMS error 0.0036-0.0080 deg
    from the best to the worst quarter of ``rms / (f sqrt(n))``."""


@dataclass(frozen=True, slots=True)
class TrackerConfig:
    """Options of :class:`vision.tracker.RollTracker`.

    Attributes
    ----------
    register : registration options (detector, ratio, estimator, ...).
    mode : ``"keyframe"`` (default; calibrated rotation against a keyframe, composed along the chain)
        or ``"paper"`` (the paper's two loops: uncalibrated in-plane angle between frames ``T1``
        apart, accumulated ``delta_i = delta_{i-1} + theta_i``, a new original image every ``T2``).
    min_inliers_keep : after a good registration with fewer inliers than this, the frame becomes the
        new keyframe (default 90; the first tracker had 60). With the predicted path a keyframe lasts
        until its points leave the view (~3.5 s at 1 m/s with 60, ~2 s with 90), and the roll change
        against it grows less accurate as it ages (near-field points magnified); on the simulator
        (``fieldroll bench registration --sections sim``, seeds 0-3, 60 s straight) 90 drifted least:
        mean |drift| 0.034 deg / 60 s at 30 keyframe changes per minute, against 0.083 with 60 (22 per
        minute) and 0.043 with 120 (41 per minute); 4 seeds only, so the ranking is noisy.
    min_overlap : after a good registration whose keyframe-corner overlap fraction falls below this,
        the frame becomes the new keyframe (default 0.5).
    max_keyframe_age_s : a keyframe older than this is replaced by the next good frame (default 30 s).
    max_failures_before_reset : after this many consecutive failures against the keyframe, the next
        frame with enough features becomes a new keyframe whose attitude is the attitude hint (or the
        last known attitude); default 5.
    sky_margin_rad : pixels whose ray is less than this below the horizon are masked (default 3 deg).
    normal_check_rad : a homography whose ground normal deviates more than this from the expected one
        is rejected as degenerate (default 20 deg).
    max_tilt_change_rad : a registration whose body rotation against the keyframe tilts the body's up axis by more
        than this is rejected (default 30 deg; any heading change is allowed): no field vehicle tilts that much
        within a keyframe's few seconds, but a ground with repeated texture can be matched rotated by 180 deg
        (rotation-invariant descriptors), and such a registration, taken as a new keyframe, would carry the chain
        off with it until a re-anchor. The normal check cannot see it: the ground normal in the keyframe's camera
        does not depend on the frame's rotation.
    max_hint_disagreement_rad : with ``attitude_hint`` given at the keyframe and at the frame (the fused IMU
        attitude, as ``fieldroll replay`` gives it), a registration whose roll change since the keyframe differs
        from the hints' by more than this is rejected (default 1 deg; inf: no check; roll only, see
        :meth:`vision.tracker.RollTracker._hint_disagreement`). The IMU's change over a
        keyframe's few seconds is good to a few hundredths of a degree, a registration's error a hundredth; a
        disagreement of a degree is a false registration. Found at a 1 Hz camera: after four failed frames a frame 5 m
        from its keyframe registered with 33 of 264 points on crop rows as a +2.4 deg roll change, and the chain kept
        that offset. Hints from the estimator's start-up levelling are rough and not compared
        (``RollTracker.feed(..., hint_levelled=False)``); when the chain is re-levelled
        (:meth:`vision.tracker.RollTracker.relevel`) its keyframe's re-levelled attitude becomes its hint.
    paper_t1_s : frame interval of the paper mode (T1, default 0: every frame fed).
    paper_t2_s : new original image interval of the paper mode (T2, default 10 s).
    variance : model of ``var_rad2``.
    predict : register each frame first by prediction (default True): the keyframe's points are tracked
        into the frame warped back with the homography predicted from the previous frames (constant
        velocity), by pyramidal Lucas-Kanade, and the model refitted (``vision.register.register_predicted``);
        no feature detection or descriptor matching in the frame. When that gives fewer than
        ``min_inliers_keep`` inliers the frame is registered globally (detection + ratio test) as before.
        False: always global (the first tracker's behaviour, which changed keyframe every ~2 frames at
        1 m/s because the ratio test on re-detected ORB features loses the near field's points fast).
    predict_max_points : keyframe points tracked per frame on the predicted path (default 300).
    predict_levels : pyramid levels above the full resolution in the predicted path's first pass (default 1; it
        was 2). The prediction may be off by ~10 px in the near field when the speed changes, but a point that moves
        more than ``predict_max_shift_px`` (12 px) is dropped anyway, and one level with the 15 px window
        (``RegisterConfig.refine_window_px``) already reaches about 2 x 7 = 14 px; a second level extends the reach
        to ~28 px, beyond what is kept. The first pass's fixed cost (pyramids and derivatives of both images) falls with
        it. On ``fieldroll bench registration --sections sim --sim-modes keyframe --sim-seeds 0 1 2 3 4 5 6 7``
        (with ``predict_coarse_iterations`` 10): frame-vs-keyframe roll error median / p95 / max 0.00317 / 0.01051 /
        0.0242 -> 0.00309 / 0.0106 / 0.0230 deg (the MSAC-seed noise band of p95 is 0.01051-0.01073), NIS mean
        0.758 -> 0.768, mean |drift| over 60 s 0.034 -> 0.022 deg, tracker CPU per frame -13 %; replays of three
        logs with frames dropped (the speed doubling or tripling for 20 s) needed the same global fallbacks (1, 1,
        17) with 1 and 2 levels and never failed.
    predict_max_shift_px : a tracked point that moves more than this from its predicted position is
        dropped (default 12 px).
    predict_coarse_iterations : Lucas-Kanade iterations per pyramid level of the predicted path's first (coarse) pass
        (``vision.register.register_predicted``'s ``coarse_iterations``; default 10, the full-resolution pass keeps 30;
        1 to 100, OpenCV's limit). The first pass only corrects the prediction (2-5 px, up to ~10 px) well enough to
        seed the full-resolution pass, which re-warps with its fit and sets the accuracy. On ``fieldroll bench
        registration --sections sim --sim-modes keyframe --sim-seeds 0 1 2 3 4 5 6 7`` 10 iterations (against 30) left
        the frame-vs-keyframe roll error median / p95 / max at 0.00317 / 0.01051 / 0.0242 deg (30: 0.00327 / 0.01051 /
        0.0262; the same 30 with the MSAC seeds 1 and 2: 0.00312-0.00321 / 0.01065-0.01073 / 0.0206-0.0216), NIS mean
        0.758 (0.765), and cut the tracker's CPU time per frame by ~5 %.
    predict_refine_passes : full-resolution passes after the first one (``vision.register.register_predicted``'s
        ``refine_passes``; default 1, 0 to ``MAX_REFINE_PASSES``). Each warps the frame again with the model just
        fitted and tracks every point on the full resolution only, so that the tracked motion is sub-pixel.
        0 (one pass; ``fieldroll bench registration --sim-modes keyframe-1pass``, with 30 iterations) is a speed
        setting. Against the default, on the simulator it lost nothing that the fusion sees, but on real frames it
        keeps fewer points:
        * simulator, ``fieldroll bench registration --sections sim --sim-seeds 0 1 2 3 4 5 6 7``: tracker CPU per
          frame (median) 3.58 -> 2.51 ms (-30 %); frame-vs-keyframe roll error median / p95 / max 0.0030 / 0.0104 /
          0.0224 -> 0.0037 / 0.0124 / 0.0271 deg; mean |drift| over 60 s 0.049 -> 0.044 deg; keyframe changes 29.6
          -> 31.5 per minute (with 10 iterations: 2.76 ms, 0.0037 / 0.0125 / 0.0296 deg);
        * ``fieldroll bench fusion --heldout``: the same goals met on every row, each error's mean over the rows
          within 0.001 deg (means) and 0.006 deg (maxima) of the default's, in both directions;
        * ``fieldroll bench replay-speed --warm [--config FILE.toml]``, 3 alternating runs each: replay 2.56-2.62 ->
          2.27-2.55 s CPU, against the bare loop 1.32-1.39x -> 1.09-1.33x;
        * the real maize video, ``fieldroll bench registration --sections video`` (forward-oblique over crop rows,
          crops out of the ground plane, blur; consecutive pairs, one prediction for both): pairs registered 250 ->
          229 of 273 at 60 fps and 68 -> 20 of 91 at 20 fps, median inliers 74 -> 49 and 19 -> 0; the tracker at
          60 fps: frames registered 238 -> 226 of 274, on the predicted path 170 -> 141, median inliers 86 -> 63.
        The simulator's textured plane is an easy case for the single pass; real texture is not, hence the default.
    predict_coarse_half : the predicted path's first (coarse) pass runs on half-resolution images and stops
        one pyramid level above the full resolution (``vision.register.register_predicted``'s ``coarse_half``),
        so only the second pass iterates on the full resolution; needs ``predict_refine_passes`` >= 1.
        Default False. First measured with the former defaults ``predict_levels`` 2 and 30 coarse iterations (4
        seeds): tracker CPU per frame -18 % (median 4.80 -> 3.93 ms), frame-vs-keyframe roll error p95 0.0113 ->
        0.0116 deg, max 0.022 -> 0.030 deg, NIS mean 0.84 -> 0.98, mean |drift| over 60 s 0.034 -> 0.066 deg.
        Re-measured with the present defaults (``fieldroll bench registration --sections sim video --sim-modes keyframe
        keyframe-half --sim-seeds 0 1 2 3 4 5 6 7``): simulator CPU per frame 3.58 -> 2.99 ms, error median / p95 /
        max 0.0030 / 0.0104 / 0.0224 -> 0.0035 / 0.0122 / 0.0262 deg, NIS mean 0.74 -> 0.99, mean |drift| 0.049 ->
        0.031 deg; real maize video pairs registered 250 -> 260 of 273 (60 fps) and 68 -> 80 of 91 (20 fps) at the
        same median inliers, but through the tracker at 60 fps 238 -> 212 of 274 frames registered, 170 -> 148 on
        the predicted path, median inliers 86 -> 67. Not a clear gain, so not the default.
    downsample : the tracker shrinks every frame by this integer factor (1, 2 or 4; default 2) before anything
        else (``vision.images.downsample_gray``: block means) and tracks on the shrunk frame: intrinsics scaled with
        it (``vision.images.downsample_transform``), the corner grid too (``vision.register.TRACK_CELL_PX``), every
        other pixel setting (windows, thresholds, shifts) in the shrunk frame's pixels; then, with
        ``full_resolution_pass``, one last Lucas-Kanade pass on the frames as fed refines the fit where they are
        sharp enough. Applies to the paper mode too (without the last pass). The figures of the other settings in
        this docstring were measured before ``downsample`` existed, on the frames as fed.
    full_resolution_pass : after the predicted path on the shrunk frames, one more warp-and-track pass on the
        full-resolution frames (``vision.register.register_predicted``'s ``full``; its refit threshold the same
        ``refine_threshold_px`` of shrunk pixels, i.e. times ``downsample`` in full-resolution ones), taken when it
        keeps at least ``vision.register.FULL_PASS_MIN_FRACTION`` (0.7, chosen, not tuned) of the inliers (default
        True; no effect with ``downsample = 1``). Shrunk frames keep the tracker locked on blurred real frames; the
        last pass gives back most of the precision of sharp ones. Measured with ``fieldroll bench registration
        --sections sim video --sim-modes keyframe keyframe-fullres keyframe-ds2 --sim-seeds 0 1 2 3 4 5 6 7``; the
        frames as fed (``downsample = 1``, the default before) -> half resolution alone -> half with the last pass
        (the default):

        * simulator (sharp frames, truth): frame-vs-keyframe roll error median / p95 / max 0.0030 / 0.0104 / 0.0224
          -> 0.0060 / 0.0206 / 0.0532 -> 0.0041 / 0.0132 / 0.0345 deg; NIS mean 0.74 -> 1.56 -> 1.03; mean |drift|
          over 60 s 0.049 -> 0.059 -> 0.029 deg; false roll accumulated over a 180 deg headland turn, mean / max over
          the 8 seeds, 0.041 / 0.128 -> 0.136 / 0.370 -> 0.053 / 0.152 deg; tracker CPU per frame 3.36 -> 2.47 ->
          3.60 ms. The last pass is taken on every frame there (798 of 798 on four logs);
        * real maize video (blurred, no truth), through the tracker at 60 fps: frames registered 238 -> 273 -> 273
          of 274, on the predicted path 170 -> 265 -> 267, median inliers 86 -> 120 -> 119, keyframes 226 -> 178 ->
          180 (the last pass taken in 805 of 813 registrations);
        * ``fieldroll bench fusion --heldout``: the same goals met on every row as with the frames as fed (12/16,
          16/16, 16/20, 20/20; half resolution alone lost two uncalibrated ones, 11/16 and 15/20); averaged over the
          rows, fused means within +0.006 deg and maxima within +0.011 deg of the frames-as-fed ones;
        * under a 0.4 m crop canopy (``--canopy-height-m 0.4``) every calibrated goal is met (16/16 and 20/20,
          against 15/16 and 19/20: the vision-only means of the two headland-turn logs 0.43 / 0.60 -> 0.19 / 0.17
          deg); uncalibrated the same counts (11/16, 14/20), seed 9's turn log worse (fused mean 0.175 -> 0.234 deg).

        With the tighter threshold of 1 full-resolution px the flat simulator gained a little (p95 0.0117 deg, max
        0.0248, turn false roll 0.047 / 0.100 deg) but the last pass then picked one of the canopy's two planes: on
        the canopy turn log of seed 6, vision-only / smoothed mean 0.36 / 0.17 deg against 0.16 / 0.06 deg.
    """

    register: RegisterConfig = field(default_factory=RegisterConfig)
    mode: str = "keyframe"
    min_inliers_keep: int = 90
    min_overlap: float = 0.5
    max_keyframe_age_s: float = 30.0
    max_failures_before_reset: int = 5
    sky_margin_rad: float = math.radians(3.0)
    normal_check_rad: float = math.radians(20.0)
    max_tilt_change_rad: float = math.radians(30.0)
    max_hint_disagreement_rad: float = math.radians(1.0)
    paper_t1_s: float = 0.0
    paper_t2_s: float = 10.0
    variance: VarianceModel = field(default_factory=VarianceModel)
    predict: bool = True
    predict_max_points: int = 300
    predict_levels: int = 1
    predict_max_shift_px: float = 12.0
    predict_coarse_half: bool = False
    predict_coarse_iterations: int = 10
    predict_refine_passes: int = 1
    downsample: int = 2
    full_resolution_pass: bool = True

    @property
    def full_pass_active(self) -> bool:
        """Whether the predicted path ends with the pass on the full-resolution frames (``full_resolution_pass`` on
        frames that ``downsample`` shrinks)."""
        return self.full_resolution_pass and self.downsample > 1

    def predict_options(self) -> dict[str, Any]:
        """The predicted path's settings as keyword arguments of :func:`vision.register.register_predicted` (the
        tracker adds the keyframe's geometry and caches; benchmarks and tests call it with the same settings)."""
        return {"config": self.register, "max_points": self.predict_max_points, "max_level": self.predict_levels,
                "max_shift_px": self.predict_max_shift_px, "coarse_half": self.predict_coarse_half,
                "coarse_iterations": self.predict_coarse_iterations, "refine_passes": self.predict_refine_passes}

    def __post_init__(self) -> None:
        from fusion.config import number_problem

        # every number finite and >= 0 (a NaN or inf here reached OpenCV or an int conversion as a traceback)
        p = number_problem(self, strict=TRACKER_STRICT, signed=frozenset({"register.seed"}),
                           inf_ok=frozenset({"max_keyframe_age_s", "max_hint_disagreement_rad"}))
        if p is not None:
            raise ValueError(p)
        for name, lo, hi in (("predict_levels", 0, MAX_PREDICT_LEVELS), ("predict_coarse_iterations", 1, 100),
                             ("predict_refine_passes", 0, MAX_REFINE_PASSES)):
            v = getattr(self, name)
            if not lo <= v <= hi or int(v) != v:
                raise ValueError(f"{name}: {v} is not an integer in {lo}..{hi}")
        if self.predict_coarse_half and self.predict_refine_passes < 1:
            raise ValueError("predict_coarse_half: the half-resolution first pass only seeds a full-resolution pass; "
                             "set predict_refine_passes >= 1")
        if self.downsample not in DOWNSAMPLE_FACTORS:
            raise ValueError(f"downsample: {self.downsample} is not one of {', '.join(map(str, DOWNSAMPLE_FACTORS))}")
        if self.predict_max_points < 4:
            raise ValueError(f"predict_max_points: {self.predict_max_points} must be >= 4")
        if self.mode not in TRACKER_MODES:
            raise ValueError(f"mode: {self.mode!r} is not one of {', '.join(TRACKER_MODES)}")
        if not 0.0 <= self.min_overlap <= 1.0:
            raise ValueError(f"min_overlap: {self.min_overlap} must be in [0, 1]")


def config_from_dict(cls: type, data: dict[str, Any], *, where: str = "config") -> Any:
    """Build a config dataclass from a (TOML-like) dict, rejecting unknown keys with a one-line error."""
    names = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(unknown)}; valid: {', '.join(sorted(names))}")
    kw: dict[str, Any] = {}
    for k, v in data.items():
        if k == "register" and isinstance(v, dict):
            v = config_from_dict(RegisterConfig, v, where=f"{where}.register")
        elif k == "variance" and isinstance(v, dict):
            v = config_from_dict(VarianceModel, v, where=f"{where}.variance")
        kw[k] = v
    return cls(**kw)


__all__ = ["RegisterConfig", "TrackerConfig", "VarianceModel", "config_from_dict", "replace",
           "MODELS", "ESTIMATORS", "TRACKER_MODES"]
