"""Registry of feature detectors (name -> factory). Every entry returns a :class:`vision.features.Detector`.

Entries and descriptor pairings (detectors without a descriptor of their own get one):

=========  =======================================  ==========================================
name       detector                                 descriptor
=========  =======================================  ==========================================
orb        ORB (oriented FAST, 5-level pyr. x1.3;   rBRIEF 256 bit (Hamming)
           FAST threshold 30, else 20, else 10)
sift       SIFT (DoG scale space)                   SIFT 128 float (L2)
surf       SURF (``vision.surf``, lazily imported)  SURF 64 float (L2)
fast       FAST-9/16, threshold 20, non-max supp.   ORB's rBRIEF at the keypoint (single scale,
                                                    orientation from the intensity centroid of
                                                    the 31x31 patch)
harris     Harris corners (``goodFeaturesToTrack``)  ORB's rBRIEF (as for fast)
mineigen   Shi-Tomasi minimum eigenvalue corners    ORB's rBRIEF (as for fast)
mser       MSER regions (centroid, diameter)        SIFT at the region's scale: MSER regions
                                                    carry a size, which SIFT's descriptor uses
=========  =======================================  ==========================================

Why these pairings: FAST, Harris and MinEigen are single-scale corners; a binary descriptor keeps them
fast (the point of choosing them), and ORB's rBRIEF is the binary descriptor built for FAST corners.
MSER regions have a scale, which only a scale-aware descriptor (SIFT) uses. BRISK and AKAZE are not
offered: in OpenCV 5 they moved to the contrib build, and ORB already covers "binary + pyramid".
Every factory accepts ``max_features`` (keypoint budget, strongest first); unknown options raise.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from vision.features import Detector, Features, empty_features

_REGISTRY: dict[str, Callable[..., Detector]] = {}


def register(name: str) -> Callable[[Callable[..., Detector]], Callable[..., Detector]]:
    """Decorator: register a detector factory under ``name``."""

    def deco(factory: Callable[..., Detector]) -> Callable[..., Detector]:
        _REGISTRY[name] = factory
        return factory

    return deco


def available() -> list[str]:
    """Names of the registered detectors."""
    return sorted(_REGISTRY)


def create(name: str, **options: Any) -> Detector:
    """Instantiate the detector ``name`` (``ValueError`` naming the choices when unknown)."""
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown detector {name!r}; choose one of {', '.join(available())}") from None
    return factory(**options)


def features_from_cv(kps: list[cv2.KeyPoint], desc: np.ndarray | None, norm: str, dim: int,
                     dtype: type = np.float32) -> Features:
    """Convert OpenCV keypoints + descriptors to :class:`Features`."""
    if desc is None or len(kps) == 0:
        return empty_features(norm, dim, dtype)
    xy = np.array([k.pt for k in kps], dtype=np.float32).reshape(-1, 2)
    size = np.array([k.size for k in kps], dtype=np.float32)
    ang = np.deg2rad(np.array([k.angle if k.angle >= 0 else 0.0 for k in kps], dtype=np.float32))
    resp = np.array([k.response for k in kps], dtype=np.float32)
    return Features(xy, np.ascontiguousarray(desc), norm, size, ang, resp, None)


class _CvDetector:
    def __init__(self, name: str, impl: Any, norm: str, dim: int, dtype: type) -> None:
        self.name, self._impl, self.norm, self._dim, self._dtype = name, impl, norm, dim, dtype

    def detect_and_compute(self, gray: np.ndarray, mask: np.ndarray | None = None) -> Features:
        kps, desc = self._impl.detectAndCompute(gray, mask)
        return features_from_cv(list(kps), desc, self.norm, self._dim, self._dtype)


ORB_FAST_THRESHOLDS = (30, 20, 10)
"""FAST thresholds the ``orb`` entry tries in turn until it finds ``ORB_MIN_FILL`` of its budget."""
ORB_MIN_FILL = 0.6


class _AdaptiveOrb:
    """ORB whose FAST threshold falls back to lower values on low-contrast images.

    A threshold of 30 (OpenCV's default is 20) costs ~25 % less time per 640x480 frame (4.5 vs 6.0 ms
    thread CPU, measured by ``fieldroll bench registration --sections speed``), with the same accuracy and no
    failure on the benchmark's field photos, which fill the 500-keypoint budget at either threshold.
    Low-contrast images do not (a simulator frame at 40 % contrast: 130 keypoints at 30, 309 at 20), so
    when fewer than ``ORB_MIN_FILL`` of the budget are found the detection is repeated at the next
    threshold of ``ORB_FAST_THRESHOLDS``; those frames cost one more detection.
    """

    def __init__(self, max_features: int, scale_factor: float, levels: int, thresholds: tuple[int, ...]) -> None:
        self.name, self.norm = "orb", "hamming"
        self._n = int(max_features)
        self._impl = [cv2.ORB_create(  # type: ignore[attr-defined]  # not in cv2's stubs
            nfeatures=max_features, scaleFactor=scale_factor, nlevels=levels, fastThreshold=int(t))
            for t in thresholds]

    def detect_and_compute(self, gray: np.ndarray, mask: np.ndarray | None = None) -> Features:
        kps: Any = ()
        desc = None
        for impl in self._impl:
            kps, desc = impl.detectAndCompute(gray, mask)
            if len(kps) >= ORB_MIN_FILL * self._n:
                break
        return features_from_cv(list(kps), desc, "hamming", 32, np.uint8)


@register("orb")
def _orb(max_features: int = 1000, scale_factor: float = 1.3, levels: int = 5,
         fast_threshold: int | None = None) -> Detector:
    # 5 levels at 1.3 span a scale range of 2.9 (OpenCV's default 8 x 1.2: 3.6) for ~10 % less time;
    # on the benchmark both register every run of scale 0.6 and 1.4 with the same error.
    # fast_threshold None: the adaptive thresholds ORB_FAST_THRESHOLDS; a number: that threshold only.
    if fast_threshold is not None:
        orb = cv2.ORB_create(  # type: ignore[attr-defined]  # not in cv2's stubs
            nfeatures=max_features, scaleFactor=scale_factor, nlevels=levels, fastThreshold=fast_threshold)
        return _CvDetector("orb", orb, "hamming", 32, np.uint8)
    return _AdaptiveOrb(max_features, scale_factor, levels, ORB_FAST_THRESHOLDS)


@register("sift")
def _sift(max_features: int = 1000) -> Detector:
    sift = cv2.SIFT_create(nfeatures=max_features)  # type: ignore[attr-defined]  # not in cv2's stubs
    return _CvDetector("sift", sift, "l2", 128, np.float32)


def _strongest(kps: list[cv2.KeyPoint], n: int) -> list[cv2.KeyPoint]:
    if len(kps) <= n:
        return list(kps)
    resp = np.fromiter((k.response for k in kps), np.float32, len(kps))
    order = np.argsort(-resp, kind="stable")[:n]
    return [kps[i] for i in order]


def _centroid_angles(gray: np.ndarray, kps: list[cv2.KeyPoint], radius: int = 15) -> list[cv2.KeyPoint]:
    """Set each keypoint's orientation from the intensity centroid of its disk patch (Rosin's measure, as
    ORB does), sampled on every second pixel (the centroid direction of a 31-px patch does not need all
    709 pixels) and vectorised over the keypoints; keypoints closer than ``radius`` to the border are dropped."""
    h, w = gray.shape[:2]
    if not kps:
        return []
    xy = np.array([k.pt for k in kps], dtype=np.float64)
    ix, iy = np.rint(xy[:, 0]).astype(np.intp), np.rint(xy[:, 1]).astype(np.intp)
    keep = (ix >= radius) & (iy >= radius) & (ix < w - radius) & (iy < h - radius)
    idx = np.nonzero(keep)[0]
    if idx.size == 0:
        return []
    dy, dx = _DISK_OFFSETS
    flat = np.ascontiguousarray(gray).reshape(-1)
    lin = (iy[idx] * w + ix[idx])[:, None] + (dy * w + dx)[None, :]
    patches = flat[lin].astype(np.float32)  # (N, P)
    m10 = patches @ dx.astype(np.float32)
    m01 = patches @ dy.astype(np.float32)
    ang = np.degrees(np.arctan2(m01, m10)) % 360.0
    return [cv2.KeyPoint(kps[i].pt[0], kps[i].pt[1], 31.0, float(a), kps[i].response, 0, -1)
            for i, a in zip(idx, ang, strict=True)]


def _disk_offsets(radius: int = 15, step: int = 2) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[-radius:radius + 1:step, -radius:radius + 1:step]
    disk = (xx * xx + yy * yy) <= radius * radius
    return yy[disk].astype(np.intp), xx[disk].astype(np.intp)


_DISK_OFFSETS = _disk_offsets()


class _CornersWithBrief:
    """Single-scale corners (FAST / Harris / MinEigen) + ORB's rBRIEF descriptor."""

    norm = "hamming"

    def __init__(self, name: str, detect: Callable[[np.ndarray, np.ndarray | None], list[cv2.KeyPoint]],
                 max_features: int) -> None:
        self.name, self._detect, self._n = name, detect, max_features
        self._orb = cv2.ORB_create(  # type: ignore[attr-defined]  # not in cv2's stubs
            nfeatures=max_features, nlevels=1, edgeThreshold=16, patchSize=31)

    def detect_and_compute(self, gray: np.ndarray, mask: np.ndarray | None = None) -> Features:
        kps = _strongest(list(self._detect(gray, mask)), self._n)
        kps = _centroid_angles(gray, kps)
        if not kps:
            return empty_features("hamming", 32, np.uint8)
        kps, desc = self._orb.compute(gray, kps)
        return features_from_cv(list(kps), desc, "hamming", 32, np.uint8)


@register("fast")
def _fast(max_features: int = 1000, threshold: int = 20) -> Detector:
    fast = cv2.FastFeatureDetector_create(  # type: ignore[attr-defined]  # not in cv2's stubs
        threshold=threshold, nonmaxSuppression=True)
    return _CornersWithBrief("fast", lambda g, m: list(fast.detect(g, m)), max_features)


def _gftt_detect(harris: bool, max_features: int, quality: float, min_distance_px: float
                 ) -> Callable[[np.ndarray, np.ndarray | None], list[cv2.KeyPoint]]:
    def detect(gray: np.ndarray, mask: np.ndarray | None) -> list[cv2.KeyPoint]:
        pts = cv2.goodFeaturesToTrack(gray, max_features, quality, min_distance_px, mask=mask, blockSize=3,
                                      useHarrisDetector=harris, k=0.04)
        if pts is None:
            return []
        n = len(pts)
        # goodFeaturesToTrack returns corners strongest first; encode that order as the response
        return [cv2.KeyPoint(float(p[0][0]), float(p[0][1]), 31.0, -1.0, float(n - i)) for i, p in enumerate(pts)]

    return detect


@register("harris")
def _harris(max_features: int = 1000, quality: float = 0.001, min_distance_px: float = 5.0) -> Detector:
    return _CornersWithBrief("harris", _gftt_detect(True, max_features, quality, min_distance_px), max_features)


@register("mineigen")
def _mineigen(max_features: int = 1000, quality: float = 0.001, min_distance_px: float = 5.0) -> Detector:
    return _CornersWithBrief("mineigen", _gftt_detect(False, max_features, quality, min_distance_px), max_features)


class _MserSift:
    """MSER regions as keypoints (centroid, diameter) + SIFT descriptor at the region's scale."""

    name = "mser"
    norm = "l2"

    def __init__(self, max_features: int) -> None:
        self._n = max_features
        self._mser = cv2.MSER_create()  # type: ignore[attr-defined]  # not in cv2's stubs
        self._sift = cv2.SIFT_create()  # type: ignore[attr-defined]  # not in cv2's stubs

    def detect_and_compute(self, gray: np.ndarray, mask: np.ndarray | None = None) -> Features:
        kps = sorted(self._mser.detect(gray, mask), key=lambda k: k.size)
        # nested MSER regions share a centre and look alike, which defeats the ratio test: keep one region
        # (the smallest, best localised) per 4x4 px cell; MSER has no response, so the budget keeps the smallest
        seen: set[tuple[int, int]] = set()
        unique = []
        for k in kps:
            cell = (int(k.pt[0] // 4), int(k.pt[1] // 4))
            if cell not in seen:
                seen.add(cell)
                unique.append(k)
        kps = unique[: self._n]
        kps = [cv2.KeyPoint(k.pt[0], k.pt[1], max(4.0, min(k.size, 64.0)), -1.0, 1.0) for k in kps]
        if not kps:
            return empty_features("l2", 128, np.float32)
        kps, desc = self._sift.compute(gray, kps)
        return features_from_cv(list(kps), desc, "l2", 128, np.float32)


@register("mser")
def _mser(max_features: int = 1000) -> Detector:
    return _MserSift(max_features)


def surf_available() -> tuple[bool, str]:
    """(True, "") when ``vision.surf`` imports, else (False, reason) - SURF is a separate module."""
    try:
        import vision.surf  # noqa: F401
    except ImportError as e:
        return False, f"vision.surf not importable ({e})"
    return True, ""


@register("surf")
def _surf(**options: Any) -> Detector:
    from vision.surf import SurfDetector  # clean-room implementation (vision/surf.py)

    return SurfDetector(**options)
