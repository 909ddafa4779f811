"""Descriptor matching (ratio test) and robust model estimation (MSAC, MAGSAC++, RANSAC).

Function-first API, shared with ``vision.scene``:

* :func:`match_features` ``(fa, fb, *, ratio) -> Matches``: nearest-neighbour matching of descriptors
  (Euclidean for ``l2``, Hamming for ``hamming``) with Lowe's ratio test, one-to-one in B.
* :func:`estimate_homography` ``(xy_a_px, xy_b_px, *, estimator, threshold_px, ...) -> RobustFit``:
  ``xy_b ~ H @ xy_a``.
* :func:`estimate_similarity` (same signature): rotation + uniform scale + translation.
* :func:`estimate_transform` dispatches on ``model``.

Robust estimators
-----------------
``"msac"``: OpenCV's USAC framework with the MSAC score (truncated quadratic loss); these are exactly
the settings of ``cv2.USAC_DEFAULT`` (``SCORE_METHOD_MSAC``, uniform sampler,
``LOCAL_OPTIM_INNER_AND_ITER_LO``; see ``setParameters`` in OpenCV's ``modules/calib3d/src/usac``), but
passed as ``cv2.UsacParams`` so that the random seed is ours. ``"magsac"``: MAGSAC++ score with
sigma-consensus local optimisation (the settings of ``cv2.USAC_MAGSAC``). ``"ransac"``: ``cv2.RANSAC``
(inlier-count score, seeded with ``cv2.setRNGSeed``). For the similarity model, which OpenCV's USAC does
not offer, MSAC and RANSAC are implemented here (2-point minimal samples, vectorised scoring, least
squares refit on the inliers); MAGSAC++ is homography-only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vision.features import Features

_NAN3 = np.full((3, 3), np.nan)


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True)
class Matches:
    """Putative correspondences after the ratio test.

    ``idx_a``/``idx_b`` (N,) int32 indices into the two feature sets, ``xy_a_px``/``xy_b_px`` (N, 2)
    float32 pixel coordinates, ``distance`` (N,) float32 descriptor distance (bits for Hamming).
    """

    idx_a: np.ndarray
    idx_b: np.ndarray
    xy_a_px: np.ndarray
    xy_b_px: np.ndarray
    distance: np.ndarray

    def __len__(self) -> int:
        return int(self.idx_a.shape[0])


@dataclass(frozen=True, slots=True)
class RobustFit:
    """Result of a robust fit: ``ok``, ``reason`` (empty when ok), ``H_b_from_a`` (3x3, NaN when not
    ok; for the similarity model its last row is (0, 0, 1)), ``inlier_mask`` (N,) bool, ``inliers``,
    ``rms_px`` (RMS transfer error of the inliers in image B, px)."""

    ok: bool
    reason: str
    H_b_from_a: np.ndarray
    inlier_mask: np.ndarray
    inliers: int
    rms_px: float


def empty_matches() -> Matches:
    z2 = np.zeros((0, 2), np.float32)
    return Matches(np.zeros(0, np.int32), np.zeros(0, np.int32), z2, z2.copy(), np.zeros(0, np.float32))


def match_features(fa: Features, fb: Features, *, ratio: float = 0.8) -> Matches:
    """Match descriptors of A against B: nearest neighbour in B, accepted when
    ``d1 <= ratio * d2`` (Lowe's ratio test; the paper's alpha), then one-to-one (each B keypoint keeps
    its best A match). Euclidean distance for ``l2`` descriptors, Hamming for ``hamming``.
    """
    if fa.norm != fb.norm:
        raise ValueError(f"cannot match {fa.norm} descriptors against {fb.norm} descriptors")
    if len(fa) == 0 or len(fb) < 2:
        return empty_matches()
    norm = cv2.NORM_HAMMING if fa.norm == "hamming" else cv2.NORM_L2
    # cv2.batchDistance gives the two nearest neighbours as arrays (same result as BFMatcher.knnMatch,
    # without building one DMatch object per query: ~0.5 ms of a 640x480 frame)
    dtype = cv2.CV_32S if norm == cv2.NORM_HAMMING else cv2.CV_32F
    d2, nn = cv2.batchDistance(fa.descriptors, fb.descriptors, dtype, normType=norm, K=2)
    d2 = d2.astype(np.float32)
    good = (nn[:, 0] >= 0) & (nn[:, 1] >= 0) & (d2[:, 0] <= ratio * d2[:, 1])
    if not np.any(good):
        return empty_matches()
    a = np.nonzero(good)[0].astype(np.int32)
    b = nn[good, 0].astype(np.int32)
    d = d2[good, 0]
    # one-to-one: keep the closest A match of each B keypoint
    order = np.lexsort((d, b))
    keep = order[np.r_[True, b[order][1:] != b[order][:-1]]]
    keep.sort()
    a, b, d = a[keep], b[keep], d[keep]
    return Matches(_ro(a), _ro(b), _ro(fa.xy_px[a].astype(np.float32)), _ro(fb.xy_px[b].astype(np.float32)), _ro(d))


def _fail(n: int, reason: str) -> RobustFit:
    return RobustFit(False, reason, _ro(_NAN3.copy()), _ro(np.zeros(n, bool)), 0, math.nan)


def transfer_errors_px(H_b_from_a: np.ndarray, xy_a_px: np.ndarray, xy_b_px: np.ndarray) -> np.ndarray:
    """Forward transfer error ``|H(a) - b|`` (N,) px."""
    a = np.asarray(xy_a_px).reshape(-1, 2)
    ah = np.empty((len(a), 3))
    ah[:, :2] = a
    ah[:, 2] = 1.0
    p = ah @ np.asarray(H_b_from_a, float).T
    with np.errstate(divide="ignore", invalid="ignore"):
        d = p[:, :2] / p[:, 2:3] - np.asarray(xy_b_px, float)
    e = np.sqrt(np.add.reduce(d * d, axis=1))  # np.linalg.norm(..., axis=1)
    return np.where(np.isfinite(e), e, np.inf)


def _finish(H: np.ndarray, xy_a: np.ndarray, xy_b: np.ndarray, mask: np.ndarray, min_inliers: int) -> RobustFit:
    n = len(xy_a)
    if H is None or np.asarray(H).shape != (3, 3) or not np.all(np.isfinite(H)):
        return _fail(n, "robust estimator found no model")
    H = np.asarray(H, float)
    if abs(H[2, 2]) > 1e-12:
        H = H / H[2, 2]
    mask = np.asarray(mask, bool).reshape(-1)
    k = int(np.count_nonzero(mask))
    if k < min_inliers:
        return RobustFit(False, f"too few inliers ({k} < {min_inliers})", _ro(H), _ro(mask), k, math.nan)
    e = transfer_errors_px(H, xy_a[mask], xy_b[mask])
    return RobustFit(True, "", _ro(H), _ro(mask), k, math.sqrt(float(np.add.reduce(e * e)) / k))


_USAC: dict[tuple[str, float, float, int, int], cv2.UsacParams] = {}


def _usac_params(estimator: str, threshold_px: float, confidence: float, max_iterations: int,
                 seed: int) -> cv2.UsacParams:
    """The ``cv2.UsacParams`` of :func:`estimate_homography` (made once per setting: OpenCV takes them by value). The
    object is shared by every fit with these settings: callers must not modify it."""
    key = (estimator, threshold_px, confidence, max_iterations, seed)
    p = _USAC.get(key)
    if p is None:
        p = cv2.UsacParams()
        p.threshold = threshold_px
        p.confidence = confidence
        p.maxIterations = max_iterations
        p.randomGeneratorState = seed & 0x7FFFFFFF
        p.isParallel = False
        p.sampler = cv2.SAMPLING_UNIFORM
        if estimator == "msac":
            p.score = cv2.SCORE_METHOD_MSAC
            p.loMethod = cv2.LOCAL_OPTIM_INNER_AND_ITER_LO
        else:
            p.score = cv2.SCORE_METHOD_MAGSAC
            p.loMethod = cv2.LOCAL_OPTIM_SIGMA
            p.loSampleSize = 75
            p.loIterations = 15
        if len(_USAC) < 64:
            _USAC[key] = p
    return p


def estimate_homography(xy_a_px: np.ndarray, xy_b_px: np.ndarray, *, estimator: str = "msac",
                        threshold_px: float = 2.0, max_iterations: int = 2000, confidence: float = 0.999,
                        seed: int = 0, min_inliers: int = 8) -> RobustFit:
    """Robust homography ``xy_b ~ H_b_from_a @ xy_a`` (see the module notes for the estimators)."""
    a = np.ascontiguousarray(xy_a_px, np.float32).reshape(-1, 2)
    b = np.ascontiguousarray(xy_b_px, np.float32).reshape(-1, 2)
    n = len(a)
    if n < max(4, min_inliers):
        return _fail(n, f"too few matches ({n} < {max(4, min_inliers)})")
    if estimator == "ransac":
        cv2.setRNGSeed(int(seed))
        H, mask = cv2.findHomography(a, b, cv2.RANSAC, float(threshold_px), maxIters=int(max_iterations),
                                     confidence=float(confidence))
    elif estimator in ("msac", "magsac"):
        p = _usac_params(estimator, float(threshold_px), float(confidence), int(max_iterations), int(seed))
        try:
            H, mask = cv2.findHomography(a, b, p)
        except cv2.error as e:  # degenerate input (e.g. all points collinear) -> a failed fit, not a crash
            return _fail(n, f"robust estimator error: {str(e).strip().splitlines()[-1]}")
    else:
        raise ValueError(f"estimator: {estimator!r} is not one of msac, magsac, ransac")
    if mask is None:
        return _fail(n, "robust estimator found no model")
    return _finish(H, a, b, mask, min_inliers)


def _similarity_lsq(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Least-squares similarity (x' = a x - b y + tx, y' = b x + a y + ty) as 3x3."""
    n = len(a)
    A = np.zeros((2 * n, 4))
    A[0::2] = np.c_[a[:, 0], -a[:, 1], np.ones(n), np.zeros(n)]
    A[1::2] = np.c_[a[:, 1], a[:, 0], np.zeros(n), np.ones(n)]
    sol, *_ = np.linalg.lstsq(A, b.reshape(-1), rcond=None)
    c, s, tx, ty = sol
    return np.array([[c, -s, tx], [s, c, ty], [0.0, 0.0, 1.0]])


def estimate_similarity(xy_a_px: np.ndarray, xy_b_px: np.ndarray, *, estimator: str = "msac",
                        threshold_px: float = 2.0, max_iterations: int = 2000, confidence: float = 0.999,
                        seed: int = 0, min_inliers: int = 8) -> RobustFit:
    """Robust similarity transform (rotation, uniform scale, translation) ``xy_b ~ S @ xy_a``.

    MSAC (truncated quadratic score) or RANSAC (inlier count) over 2-point minimal samples drawn with
    ``numpy.random.default_rng(seed)``; the best model is refitted by least squares on its inliers
    (three rounds). The iteration count adapts to the inlier ratio (``confidence``).
    """
    if estimator not in ("msac", "ransac"):
        raise ValueError(f"estimator {estimator!r} is not available for the similarity model (msac, ransac)")
    a = np.asarray(xy_a_px, float).reshape(-1, 2)
    b = np.asarray(xy_b_px, float).reshape(-1, 2)
    n = len(a)
    if n < max(2, min_inliers):
        return _fail(n, f"too few matches ({n} < {max(2, min_inliers)})")
    rng = np.random.default_rng(seed)
    thr2 = float(threshold_px) ** 2
    za = a[:, 0] + 1j * a[:, 1]
    zb = b[:, 0] + 1j * b[:, 1]
    best_score, best = math.inf, None
    done, budget, batch = 0, int(max_iterations), 256
    while done < budget:
        m = min(batch, budget - done)
        i = rng.integers(0, n, m)
        j = rng.integers(0, n - 1, m)
        j = j + (j >= i)
        dz = za[j] - za[i]
        good = np.abs(dz) > 1e-6
        i, j, dz = i[good], j[good], dz[good]
        z = (zb[j] - zb[i]) / dz  # s * e^{i theta}
        t = zb[i] - z * za[i]
        r2 = np.abs(z[:, None] * za[None, :] + t[:, None] - zb[None, :]) ** 2  # (m, n)
        score = np.minimum(r2, thr2).sum(1) if estimator == "msac" else -(r2 < thr2).sum(1).astype(float)
        k = int(np.argmin(score)) if len(score) else -1
        if k >= 0 and score[k] < best_score:
            best_score, best = float(score[k]), (z[k], t[k])
            w = float((r2[k] < thr2).mean())
            if 0.0 < w < 1.0:
                need = math.log(1 - confidence) / math.log(1 - w * w)
                budget = min(budget, max(done + m, int(math.ceil(need))))
            elif w >= 1.0:
                budget = done + m
        done += m
    if best is None:
        return _fail(n, "degenerate matches (all points coincide)")
    z, t = best
    S = np.array([[z.real, -z.imag, t.real], [z.imag, z.real, t.imag], [0.0, 0.0, 1.0]])
    mask = transfer_errors_px(S, a, b) ** 2 < thr2
    for _ in range(3):
        if mask.sum() < 2:
            break
        S = _similarity_lsq(a[mask], b[mask])
        mask = transfer_errors_px(S, a, b) ** 2 < thr2
    return _finish(S, a, b, mask, min_inliers)


def estimate_transform(xy_a_px: np.ndarray, xy_b_px: np.ndarray, *, model: str = "homography",
                       **options: float | int | str) -> RobustFit:
    """:func:`estimate_homography` or :func:`estimate_similarity` by ``model`` name."""
    if model == "homography":
        return estimate_homography(xy_a_px, xy_b_px, **options)  # type: ignore[arg-type]
    if model == "similarity":
        return estimate_similarity(xy_a_px, xy_b_px, **options)  # type: ignore[arg-type]
    raise ValueError(f"model: {model!r} is not one of homography, similarity")


ROI_BORDER_PX = 4
"""Pyramid-level pixels kept beyond a tracking window around the points (pyramid and derivative borders)."""


def refine_homography_lk(gray_a: np.ndarray, gray_b: np.ndarray, H_b_from_a: np.ndarray, xy_a_px: np.ndarray, *,
                         window_px: int = 15, threshold_px: float = 1.0, max_shift_px: float = 3.0,
                         seed: int = 0, min_inliers: int = 8, model: str = "homography",
                         max_level: int = 0, max_iterations: int = 30) -> RobustFit:
    """Photometric refinement of a homography: sub-pixel correspondences by Lucas-Kanade, then a refit.

    Image B is warped into A's frame with ``H_b_from_a`` (so that scale and rotation are undone), its
    gain and offset are matched to A over the common area, the points ``xy_a_px`` are tracked from A
    into the warped B (LK on the full-resolution level only by default, ``max_level=0``: the warp already
    aligns to about a pixel; a predicted ``H`` that may be several pixels off needs ``max_level`` >= 1, each
    level doubling the reach of about ``window_px // 2`` px, e.g. ~14 px with 1 level and the 15 px window, and a
    larger ``max_shift_px``), and ``H`` is refitted with MSAC (``threshold_px``) on
    the pairs ``(p, H(p + d))`` (a similarity when ``model="similarity"``). Points that move more than
    ``max_shift_px`` or lose track are dropped. ``max_iterations``: Lucas-Kanade iterations per pyramid level
    (each point also stops when its step is below 0.01 px), 1 to 100 (OpenCV clamps the count to 0..100, and 0
    would leave every point at its warped position: a ``ValueError``).
    Returns a failed fit (``ok=False``) when too few points survive; the caller keeps the unrefined model.
    """
    if not 1 <= max_iterations <= 100 or int(max_iterations) != max_iterations:
        raise ValueError(f"max_iterations: {max_iterations} is not an integer in 1..100 (Lucas-Kanade iterations)")
    a = np.asarray(gray_a)
    b = np.asarray(gray_b)
    H = np.asarray(H_b_from_a, float)
    h, w = a.shape[:2]
    pts = np.asarray(xy_a_px).reshape(-1, 2)
    if len(pts) == 0:
        return _fail(0, "refinement: no points")
    (lo_x, lo_y), (hi_x, hi_y) = pts.min(0).tolist(), pts.max(0).tolist()
    x0, y0 = min(max(math.floor(lo_x), 0), w - 1), min(max(math.floor(lo_y), 0), h - 1)
    x1, y1 = min(max(math.ceil(hi_x) + 1, 1), w), min(max(math.ceil(hi_y) + 1, 1), h)
    # only the part of A around the points is tracked in (the ground; the sky above it is never looked at):
    # warp and pyramids cover that box plus what the pyramid tracking can reach, with its origin on the
    # coarsest level's pixel grid, so that every level sees the same pixels as with the whole image
    step = 1 << max(0, int(max_level))
    margin = (window_px // 2 + ROI_BORDER_PX) * step + int(math.ceil(max_shift_px))
    rx0, ry0 = max(0, x0 - margin) // step * step, max(0, y0 - margin) // step * step
    rx1, ry1 = min(w, x1 + margin), min(h, y1 + margin)
    T = np.array([[1.0, 0.0, rx0], [0.0, 1.0, ry0], [0.0, 0.0, 1.0]])
    warped = cv2.warpPerspective(b, H @ T, (rx1 - rx0, ry1 - ry0), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    # gain/offset over the common area: the pixels of the warp that come from inside B (non-zero: the
    # border is 0), within the bounding box of the points (the ground: a ground-plane homography maps the
    # sky of A anywhere, or through the line at infinity)
    sa_ = a[y0:y1:8, x0:x1:8]  # every 8th pixel: plenty for a mean and a std
    sb_ = warped[y0 - ry0:y1 - ry0:8, x0 - rx0:x1 - rx0:8]
    sel = sb_ > 0
    va, vb = sa_[sel], sb_[sel]
    if va.size < 100:
        return _fail(len(pts), "refinement: no overlap")
    ma, sa = _mean_std(va)
    mb, sb = _mean_std(vb)
    if sb < 1e-3 or sa < 1e-3:
        return _fail(len(pts), "refinement: flat image")
    gain = sa / sb
    comp = cv2.addWeighted(warped, gain, warped, 0.0, ma - gain * mb)  # saturating gain/offset match
    p0: np.ndarray = np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 2)  # (N, 1, 2), then (N, 2)
    origin = np.array([rx0, ry0], np.float32)
    q0 = p0 - origin  # exact: integer shifts of float32 pixel coordinates
    q1, st, _ = cv2.calcOpticalFlowPyrLK(
        a[ry0:ry1, rx0:rx1], comp, q0, q0.copy(), winSize=(window_px, window_px), maxLevel=int(max_level),
        criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, int(max_iterations), 0.01),
        flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    if q1 is None:
        return _fail(len(pts), "refinement: tracking failed")
    p0, p1, st = p0.reshape(-1, 2), (q1 + origin).reshape(-1, 2), st.reshape(-1).astype(bool)
    dd = p1 - p0
    d = np.sqrt(np.add.reduce(dd * dd, axis=1))  # np.linalg.norm(p1 - p0, axis=1)
    keep = st & (d < max_shift_px) & np.isfinite(p1).all(1)
    k = int(np.count_nonzero(keep))
    if k < min_inliers:
        return _fail(len(pts), f"refinement: too few tracked points ({k})")
    ph = np.empty((k, 3))
    ph[:, :2] = p1[keep]
    ph[:, 2] = 1.0
    q = ph @ H.T
    xy_b = (q[:, :2] / q[:, 2:3]).astype(np.float32)
    return estimate_transform(p0[keep], xy_b, model=model, estimator="msac", threshold_px=threshold_px, seed=seed,
                              min_inliers=min_inliers)


def _mean_std(v: np.ndarray) -> tuple[float, float]:
    """``(v.mean(), v.std())`` of a 1-D integer or float64 array (the uint8 image samples here), the same float64
    arithmetic as numpy's (pairwise sums), in fewer calls; not for float32, which numpy accumulates in float32."""
    n = v.size
    m = np.add.reduce(v, dtype=np.float64) / n
    e = v - m
    return float(m), math.sqrt(float(np.add.reduce(e * e)) / n)
