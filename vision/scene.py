"""Scene matching: absolute position (and heading) by registering an aerial image against a georeferenced
reference image (seed 001, Moreira et al., "Scene matching in GPS denied environments").

Pipeline (the paper's four steps): *image preparation* (grayscale; the moving image scaled to the
reference's ground resolution by ``scale``), *feature detection* (edge maps or keypoints), *feature
matching* (normalised cross-correlation over the whole reference, eq. 1, via ``cv2.matchTemplate``; or
descriptor matching with a ratio test) and *registration* (the translation of eq. 2, or a robust
similarity). The reference's features are computed once per (reference, method) and cached in memory.

Geometry
--------
Pixel coordinates follow OpenCV: x right, y down, origin at the centre of the top-left pixel.
``T_ref_from_moving`` (3x3) maps moving-image pixels (original resolution) to reference pixels; its linear
part is ``scale * [[cos a, -sin a], [sin a, cos a]]`` with

* ``scale``: reference pixels per moving pixel (moving GSD / reference GSD; 0.4 for a moving image at
  2.5x finer resolution);
* ``rotation_rad`` ``a``: the moving image is the reference turned by ``a`` counter-clockwise as displayed
  (the sign of ``cv2.getRotationMatrix2D``); for a north-up reference it is the heading of the moving
  image's top edge, clockwise from north.

Georeference: an affine ``x_w = A x + B y + C``, ``y_w = D x + E y + F`` (the paper's eq. 3) from a world
file (``.tfw/.jgw/.pgw/.wld``: six lines in the ESRI order A, D, B, E, C, F, which refer to the centre of
the top-left pixel) or from GeoTIFF tags read with ``tifffile`` (ModelPixelScale + ModelTiepoint or
ModelTransformation; RasterPixelIsArea shifts by half a pixel; the CRS is the EPSG code of the
ProjectedCSType or GeographicType GeoKey).

Methods
-------
``sobel``, ``prewitt``, ``canny``, ``mlp``: edge maps (``vision.edges``) + NCC over the reference (translation
only, as the paper). ``surf``, ``mser``, ``harris``, ``brisk``, ``mineigen``, ``fast``, ``sift``, ``orb``:
keypoints from ``vision.detectors`` + ratio test + RANSAC similarity (a method whose detector is not
registered in this build fails with that reason). ``hybrid`` (the default): low-contrast-threshold SIFT +
ratio test + RANSAC similarity; when the keypoints fail, Sobel NCC with a rotation search (+-10 deg, coarse to
fine), refined and verified by ECC (a correlation peak alone is not trusted). The choice is measured by
``fieldroll bench scene``.

Float descriptors are matched against a cached FLANN KD-forest of the reference (``vision.matching``'s
brute-force ``match_features`` keeps no index: ~230 ms instead of ~15 ms for 8000 x 1500 SIFT); the robust fit
is OpenCV's RANSAC similarity with Levenberg-Marquardt refinement (``vision.matching.estimate_similarity``
was about 2x slower and less consistent on the real UAV pairs in the bench).
"""

from __future__ import annotations

import hashlib
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import cv2
import numpy as np

from vision.edges import EDGE_METHODS, edge_map
from vision.features import Features

KEYPOINT_METHODS = ("surf", "mser", "harris", "brisk", "mineigen", "fast", "sift", "orb")
METHODS = ("hybrid", *EDGE_METHODS, *KEYPOINT_METHODS)
DEFAULT_METHOD = "hybrid"
WORLD_FILE_SUFFIXES = {".tif": ".tfw", ".tiff": ".tfw", ".jpg": ".jgw", ".jpeg": ".jgw", ".png": ".pgw"}


# --------------------------------------------------------------------------------------------- georeference
@dataclass(frozen=True, slots=True)
class GeoTransform:
    """Affine pixel -> world map (eq. 3): ``x_w = a x + b y + c``, ``y_w = d x + e y + f`` with (x, y) in the
    pixel convention above (centre of the top-left pixel = (0, 0)). ``crs`` e.g. ``"EPSG:32613"`` or None."""

    a: float
    b: float
    c: float
    d: float
    e: float
    f: float
    crs: str | None = None

    def __post_init__(self) -> None:
        coef = (self.a, self.b, self.c, self.d, self.e, self.f)
        if not all(math.isfinite(v) for v in coef) or abs(self.a * self.e - self.b * self.d) < 1e-300:
            raise ValueError(f"georeference {list(coef)} is not a finite, invertible pixel-to-world map")

    def pixel_to_world(self, x_px: float, y_px: float) -> tuple[float, float]:
        return (self.a * x_px + self.b * y_px + self.c, self.d * x_px + self.e * y_px + self.f)

    def world_to_pixel(self, x_w: float, y_w: float) -> tuple[float, float]:
        det = self.a * self.e - self.b * self.d
        if det == 0.0:
            raise ValueError("georeference is singular (A*E - B*D == 0)")
        dx, dy = x_w - self.c, y_w - self.f
        return ((self.e * dx - self.b * dy) / det, (self.a * dy - self.d * dx) / det)


def read_world_file(path: str | Path, crs: str | None = None) -> GeoTransform:
    """Parse an ESRI world file: six numbers, one a line, in the order A, D, B, E, C, F."""
    p = Path(path)
    try:
        lines = [ln.strip() for ln in p.read_text().splitlines() if ln.strip()]
    except OSError as err:
        raise ValueError(f"{p}: cannot read world file ({err.strerror})") from err
    if len(lines) != 6:
        raise ValueError(f"{p}: a world file has 6 non-empty lines (A, D, B, E, C, F), found {len(lines)}")
    try:
        a, d, b, e, c, f = (float(v) for v in lines)
    except ValueError:
        raise ValueError(f"{p}: world file line is not a number: {lines}") from None
    try:
        return GeoTransform(a, b, c, d, e, f, crs)
    except ValueError as err:
        raise ValueError(f"{p}: {err}") from None


def write_world_file(path: str | Path, geo: GeoTransform) -> None:
    """Write ``geo`` as an ESRI world file (A, D, B, E, C, F)."""
    Path(path).write_text("".join(f"{v!r}\n" for v in (geo.a, geo.d, geo.b, geo.e, geo.c, geo.f)))


def read_geotiff_georeference(path: str | Path) -> GeoTransform | None:
    """Georeference from GeoTIFF tags (None when the file has none). Rotated/sheared ModelTransformation is
    supported; several tie points (a warped raster) are refused with ``ValueError``."""
    import tifffile

    p = Path(path)
    try:
        with tifffile.TiffFile(p) as tif:
            # tifffile types pages[i] as TiffPage | TiffFrame; the first page is always a TiffPage
            tags = cast(tifffile.TiffPage, tif.pages[0]).tags
            meta = tif.geotiff_metadata or {}
            scale = tags.get(33550)
            tie = tags.get(33922)
            mtx = tags.get(34264)
            scale_v = tuple(scale.value) if scale is not None else None
            tie_v = tuple(tie.value) if tie is not None else None
            mtx_v = tuple(mtx.value) if mtx is not None else None
    except (OSError, tifffile.TiffFileError) as err:
        raise ValueError(f"{p}: cannot read TIFF tags ({err})") from err
    crs = None
    for key in ("ProjectedCSTypeGeoKey", "GeographicTypeGeoKey"):
        code = meta.get(key)
        if code is not None and 1024 <= int(code) < 32767:
            crs = f"EPSG:{int(code)}"
            break
    # RasterPixelIsArea (1, the default): raster (0, 0) is the top-left corner -> our pixel centre is +0.5
    shift = 0.5 if int(meta.get("GTRasterTypeGeoKey", 1)) == 1 else 0.0
    if mtx_v is not None:
        m = np.asarray(mtx_v, float).reshape(4, 4)
        a, b, c0, d, e, f0 = m[0, 0], m[0, 1], m[0, 3], m[1, 0], m[1, 1], m[1, 3]
    elif scale_v is not None and tie_v is not None:
        if len(tie_v) != 6:
            raise ValueError(f"{p}: {len(tie_v) // 6} tie points (a warped raster) are not supported; need 1")
        i, j, _, x, y, _ = tie_v
        sx, sy = scale_v[0], scale_v[1]
        a, b, d, e = sx, 0.0, 0.0, -sy
        c0, f0 = x - sx * i, y + sy * j
    else:
        return None
    c = c0 + shift * (a + b)
    f = f0 + shift * (d + e)
    return GeoTransform(float(a), float(b), float(c), float(d), float(e), float(f), crs)


# ---------------------------------------------------------------------------------------------- images
def _read_pixels(path: Path) -> np.ndarray:
    if path.suffix.lower() in (".tif", ".tiff"):
        import tifffile

        try:
            arr = tifffile.imread(path)
            if arr.ndim == 3 and arr.shape[2] >= 3:
                arr = arr[..., [2, 1, 0, *range(3, arr.shape[2])]]  # RGB(A) -> OpenCV's BGR(A)
            return arr
        except ValueError:
            pass  # a codec tifffile lacks here (e.g. LZW without imagecodecs): OpenCV's libtiff reads it
    log = cv2.utils.logging
    level = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_ERROR)  # libtiff warns about every GeoTIFF tag it does not know
    try:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    finally:
        log.setLogLevel(level)
    if img is None:
        raise ValueError(f"{path}: cannot read image (missing or not an image)")
    return img


def to_gray(image: np.ndarray, name: str = "image") -> np.ndarray:
    """8-bit grayscale from gray/BGR/BGRA, 8- or 16-bit (16-bit is scaled by its own range)."""
    img = image
    if img.dtype != np.uint8:
        if img.dtype.kind not in "uif":
            raise ValueError(f"{name}: unsupported pixel type {img.dtype}")
        lo, hi = float(np.nanmin(img)), float(np.nanmax(img))
        img = np.zeros(img.shape, np.uint8) if hi <= lo else np.clip((img - lo) * (255.0 / (hi - lo)), 0, 255)
        img = img.astype(np.uint8)
    if img.ndim == 2:
        return img
    if img.ndim == 3 and img.shape[2] == 1:
        return img[..., 0]
    if img.ndim == 3 and img.shape[2] in (3, 4):
        return cv2.cvtColor(img[..., :3], cv2.COLOR_BGR2GRAY)
    raise ValueError(f"{name}: unsupported image shape {img.shape}")


def _valid_mask(image: np.ndarray, nodata: float | None) -> np.ndarray | None:
    mask = None
    if image.ndim == 3 and image.shape[2] == 4:
        mask = image[..., 3] > 0
    if nodata is not None:
        nd = np.all(image[..., :3] == nodata, axis=2) if image.ndim == 3 else image == nodata
        mask = ~nd if mask is None else mask & ~nd
    if mask is None or mask.all():
        return None
    return mask.astype(np.uint8) * 255


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, slots=True)
class Reference:
    """A reference image ready for matching. ``gray`` uint8 (H, W); ``mask`` uint8 255 = valid (None: all
    valid); ``geo`` the georeference or None; ``key`` a content hash (cache key); ``name`` for messages."""

    gray: np.ndarray
    mask: np.ndarray | None
    geo: GeoTransform | None
    name: str
    key: str

    @property
    def shape(self) -> tuple[int, int]:
        return (int(self.gray.shape[0]), int(self.gray.shape[1]))


def reference_from_array(image: np.ndarray, *, geo: GeoTransform | None = None, name: str = "array",
                         mask: np.ndarray | None = None) -> Reference:
    """Wrap an image (gray or BGR) as a :class:`Reference`."""
    gray = to_gray(image, name)
    if mask is not None and mask.shape != gray.shape:
        raise ValueError(f"{name}: mask shape {mask.shape} differs from image {gray.shape}")
    m = None if mask is None else (mask > 0).astype(np.uint8) * 255
    h = hashlib.blake2b(gray.tobytes(), digest_size=16)
    h.update(repr(gray.shape).encode())
    if m is not None:
        h.update(m.tobytes())
    return Reference(_readonly(gray), None if m is None else _readonly(m), geo, name, h.hexdigest())


def load_reference(path: str | Path, *, world: str | Path | None = None) -> Reference:
    """Read a reference image and its georeference: ``world`` (a world file) if given, else a sidecar world
    file beside the image (``.tfw/.jgw/.pgw/.wld``), else GeoTIFF tags; none of them -> ``geo`` None.
    Alpha = 0 and the GDAL_NODATA value mark invalid pixels (no features there)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: reference image not found")
    image = _read_pixels(p)
    geo_tiff: GeoTransform | None = None
    nodata: float | None = None
    if p.suffix.lower() in (".tif", ".tiff"):
        geo_tiff = read_geotiff_georeference(p)
        nodata = _gdal_nodata(p)
    geo: GeoTransform | None
    if world is not None:
        geo = read_world_file(world, crs=geo_tiff.crs if geo_tiff else None)
    else:
        sidecars = [p.with_suffix(WORLD_FILE_SUFFIXES.get(p.suffix.lower(), ".wld")), p.with_suffix(".wld")]
        found = next((s for s in sidecars if s.is_file()), None)
        geo = read_world_file(found, crs=geo_tiff.crs if geo_tiff else None) if found else geo_tiff
    ref = reference_from_array(image, geo=geo, name=str(p), mask=_valid_mask(image, nodata))
    return ref


def _gdal_nodata(path: Path) -> float | None:
    import tifffile

    with tifffile.TiffFile(path) as tif:
        tag = cast(tifffile.TiffPage, tif.pages[0]).tags.get(42113)  # the first page: a TiffPage (see above)
        if tag is None:
            return None
        try:
            return float(str(tag.value).strip("\x00 "))
        except ValueError:
            return None


def load_moving(path: str | Path) -> np.ndarray:
    """Read a moving (camera) image as 8-bit gray."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"{p}: moving image not found")
    return to_gray(_read_pixels(p), str(p))


# ------------------------------------------------------------------------------------------------ config
@dataclass(frozen=True, slots=True)
class SceneMatchConfig:
    """Scene-matching settings (defaults chosen with ``fieldroll bench scene``).

    ratio: Lowe ratio test (0.8). ransac_px: RANSAC inlier threshold, reference px (3.0).
    min_inliers: fewer -> failure "too few inliers" (10). scale_tol: allowed relative deviation of the
    estimated scale from the given one (0.25; scale-free when no scale is given). ref_features /
    moving_features: keypoint caps (8000 / 1500). min_ncc: correlation peak below -> "weak correlation"
    (0.15). min_peak_ratio: peak over the best peak farther than a quarter template away, below ->
    "ambiguous correlation" (1.15). rotation_search_deg / rotation_step_deg: the hybrid's fallback angles
    (+-10 deg in 2 deg steps). ecc_iters: ECC iterations of the fallback check (30; 0 turns the correlation
    fallback off). ecc_min_cc: ECC correlation coefficient that accepts a correlation fallback (0.5).
    """

    ratio: float = 0.8
    ransac_px: float = 3.0
    min_inliers: int = 10
    scale_tol: float = 0.25
    ref_features: int = 8000
    moving_features: int = 1500
    min_ncc: float = 0.15
    min_peak_ratio: float = 1.15
    rotation_search_deg: float = 10.0
    rotation_step_deg: float = 2.0
    ecc_iters: int = 30
    ecc_min_cc: float = 0.5


# ------------------------------------------------------------------------------------------------ result
@dataclass(frozen=True, slots=True)
class SceneMatch:
    """Result of :func:`match_scene` (a failure is a result with ``ok`` False and a ``reason``).

    center_px: moving image centre in reference pixels (NaN when failed); world: through the georeference
    (None without one or when failed); crs; rotation_rad, scale: see the module doc; score: inliers
    (keypoints) or NCC peak (edges); inliers: keypoint inliers (0 for correlation); T_ref_from_moving:
    3x3, read-only (None when failed); time_s: wall time of the matching, excluding reference preparation
    (which is cached); refined: whether ECC refinement changed the estimate; detail: extra diagnostics.
    """

    ok: bool
    reason: str
    method: str
    center_px: tuple[float, float]
    world: tuple[float, float] | None
    crs: str | None
    rotation_rad: float
    scale: float
    score: float
    inliers: int
    T_ref_from_moving: np.ndarray | None
    time_s: float
    refined: bool = False
    detail: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """The CLI's JSON object (degrees and milliseconds at this edge)."""
        return {
            "ok": self.ok, "reason": self.reason, "method": self.method,
            "center_px": [self.center_px[0], self.center_px[1]],
            "world": None if self.world is None else [self.world[0], self.world[1]], "crs": self.crs,
            "rotation_deg": math.degrees(self.rotation_rad), "scale": self.scale, "score": self.score,
            "time_ms": self.time_s * 1e3,
        }


_NAN2 = (float("nan"), float("nan"))


def _failure(method: str, reason: str, t0: float, detail: dict[str, Any] | None = None) -> SceneMatch:
    return SceneMatch(False, reason, method, _NAN2, None, None, float("nan"), float("nan"), float("nan"), 0,
                      None, time.perf_counter() - t0, False, dict(detail or {}))


def similarity_params(T: np.ndarray) -> tuple[float, float]:
    """(scale, rotation_rad) of the linear part of ``T_ref_from_moving`` (mean of the column norms)."""
    A = T[:2, :2]
    s = 0.5 * (math.hypot(A[0, 0], A[1, 0]) + math.hypot(A[0, 1], A[1, 1]))
    return s, math.atan2(A[1, 0] - A[0, 1], A[0, 0] + A[1, 1])


def _success(ref: Reference, method: str, T: np.ndarray, moving_shape: tuple[int, int], score: float,
             inliers: int, t0: float, refined: bool = False, detail: dict[str, Any] | None = None) -> SceneMatch:
    h, w = moving_shape
    c = T @ np.array([(w - 1) / 2.0, (h - 1) / 2.0, 1.0])
    cx, cy = float(c[0]), float(c[1])
    s, a = similarity_params(T)
    world = ref.geo.pixel_to_world(cx, cy) if ref.geo is not None else None
    return SceneMatch(True, "", method, (cx, cy), world, ref.geo.crs if ref.geo else None, a, s, float(score),
                      int(inliers), _readonly(T.copy()), time.perf_counter() - t0, refined, dict(detail or {}))


# ------------------------------------------------------------------------------------------------- cache
_CACHE: OrderedDict[tuple[Any, ...], Any] = OrderedDict()
_CACHE_SIZE = 16


def clear_cache() -> None:
    """Forget every prepared reference."""
    _CACHE.clear()


def _cached(key: tuple[Any, ...], build: Any) -> Any:
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    value = build()
    _CACHE[key] = value
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return value


def _eroded_mask(ref: Reference, px: int = 4) -> np.ndarray | None:
    if ref.mask is None:
        return None
    return cv2.erode(ref.mask, np.ones((2 * px + 1, 2 * px + 1), np.uint8))


@dataclass(frozen=True, slots=True)
class _EdgeRef:
    """Cached edge map + integral images (sum, squared sum, invalid-pixel count) for window statistics."""

    edges: np.ndarray
    sum_int: np.ndarray
    sq_int: np.ndarray
    invalid_int: np.ndarray | None


@dataclass(frozen=True, slots=True)
class _KeypointRef:
    features: Features
    matcher: Any


def _edge_reference(ref: Reference, method: str) -> _EdgeRef:
    def build() -> _EdgeRef:
        e = edge_map(ref.gray, method)
        m = _eroded_mask(ref)
        if m is not None:
            e = e * (m > 0)  # no edges along the no-data border
        e = e.astype(np.float32)
        s1, s2 = cv2.integral2(e, sdepth=cv2.CV_64F, sqdepth=cv2.CV_64F)
        inv = None if m is None else cv2.integral((m == 0).astype(np.uint8), sdepth=cv2.CV_32S)
        return _EdgeRef(_readonly(e), _readonly(s1), _readonly(s2), None if inv is None else _readonly(inv))

    return _cached((ref.key, "edges", method), build)


HYBRID_SIFT_CONTRAST = 0.01
"""SIFT contrast threshold of the hybrid's keypoint stage (OpenCV default 0.04): low-contrast farmland (grass)
gives too few keypoints at 0.04; the feature caps keep the strongest ones on rich scenes (bench scene)."""


class _LowContrastSift:
    """SIFT with a low contrast threshold (the hybrid's detector; not a registry entry)."""

    name = "sift-lc"
    norm = "l2"

    def __init__(self, max_features: int) -> None:
        self._impl = cv2.SIFT_create(  # type: ignore[attr-defined]  # not in cv2's stubs
            nfeatures=max_features, contrastThreshold=HYBRID_SIFT_CONTRAST)

    def detect_and_compute(self, gray: np.ndarray, mask: np.ndarray | None = None) -> Features:
        from vision.detectors import features_from_cv

        kps, desc = self._impl.detectAndCompute(gray, mask)
        return features_from_cv(list(kps), desc, "l2", 128, np.float32)


def _detector(method: str, max_features: int) -> Any:
    from vision import detectors

    if method == "sift-lc":
        return _LowContrastSift(max_features)
    if method not in detectors.available():
        raise LookupError(f"detector {method!r} is not in this build (registry has {', '.join(detectors.available())})")
    try:
        return detectors.create(method, max_features=max_features)
    except TypeError:
        return detectors.create(method)


def _keypoint_reference(ref: Reference, method: str, cfg: SceneMatchConfig) -> _KeypointRef:
    def build() -> _KeypointRef:
        det = _detector(method, cfg.ref_features)
        feats = det.detect_and_compute(ref.gray, _eroded_mask(ref))
        matcher: cv2.DescriptorMatcher | None = None
        if len(feats) >= 2:
            if feats.norm == "hamming":
                matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
            else:  # a cached KD-forest: 15x faster than brute force for 8000 x 1500 SIFT
                matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 32})
            matcher.add([np.ascontiguousarray(feats.descriptors)])
            cv2.setRNGSeed(0)  # the randomised trees draw from OpenCV's global RNG: same index every time
            matcher.train()
        return _KeypointRef(feats, matcher)

    return _cached((ref.key, "keypoints", method, cfg.ref_features), build)


def prepare_reference(ref: Reference, method: str = DEFAULT_METHOD, config: SceneMatchConfig | None = None) -> None:
    """Compute and cache the reference features ``method`` needs (matching does it lazily otherwise)."""
    cfg = config or SceneMatchConfig()
    if method in EDGE_METHODS:
        _edge_reference(ref, method)
    elif method in KEYPOINT_METHODS:
        _keypoint_reference(ref, method, cfg)
    elif method == "hybrid":
        _keypoint_reference(ref, "sift-lc", cfg)
        _edge_reference(ref, "sobel")
    else:
        raise ValueError(f"unknown scene-matching method {method!r}; choose one of {', '.join(METHODS)}")


# ----------------------------------------------------------------------------------------------- helpers
def _scale_matrix(s: float) -> np.ndarray:
    """cv2.resize's pixel mapping for factor s: x_dst = (x_src + 0.5) * s - 0.5."""
    o = 0.5 * s - 0.5
    return np.array([[s, 0.0, o], [0.0, s, o], [0.0, 0.0, 1.0]])


MAX_SCALED_SIDE_PX = 16384
"""The moving image resized by ``scale`` may not exceed this on a side (a 1e6 scale had OpenCV fail to allocate)."""


def scale_problem(shape: tuple[int, ...], scale: float | None) -> str:
    """Why ``scale`` cannot prescale a moving image of ``shape`` ("" when it can): the result would exceed
    :data:`MAX_SCALED_SIDE_PX` on a side."""
    if scale is not None and max(shape[:2]) * scale > MAX_SCALED_SIDE_PX:
        return (f"scale {scale:g} makes the {shape[1]}x{shape[0]} px moving image larger than {MAX_SCALED_SIDE_PX} px "
                "on a side (reference px per moving px: a scale this large is a unit mistake)")
    return ""


def _prescale(gray: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The moving image resized by ``scale`` and ``S_scaled_from_moving``."""
    if abs(scale - 1.0) < 1e-9:
        return gray, np.eye(3)
    h, w = gray.shape
    nw, nh = max(1, round(w * scale)), max(1, round(h * scale))
    interp = cv2.INTER_AREA if scale < 1.0 else cv2.INTER_LINEAR
    out = cv2.resize(gray, (nw, nh), interpolation=interp)
    S = np.array([[nw / w, 0.0, 0.5 * nw / w - 0.5], [0.0, nh / h, 0.5 * nh / h - 0.5], [0.0, 0.0, 1.0]])
    return out, S


def _ratio_matches(ref_kp: _KeypointRef, feats: Features, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices (moving, reference) of matches passing the ratio test."""
    if ref_kp.matcher is None or len(feats) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    knn = ref_kp.matcher.knnMatch(np.ascontiguousarray(feats.descriptors), k=2)
    qi, ti = [], []
    for pair in knn:
        if len(pair) == 2 and pair[0].distance < ratio * pair[1].distance:
            qi.append(pair[0].queryIdx)
            ti.append(pair[0].trainIdx)
    return np.asarray(qi, int), np.asarray(ti, int)


def _keypoint_similarity(ref: Reference, gray_s: np.ndarray, method: str, cfg: SceneMatchConfig,
                         expect_scale: bool) -> tuple[np.ndarray | None, int, str, dict[str, Any]]:
    """Similarity ``T_ref_from_scaled`` from keypoints (or None, inliers, reason, detail)."""
    ref_kp = _keypoint_reference(ref, method, cfg)
    det = _detector(method, cfg.moving_features)
    feats = det.detect_and_compute(gray_s, None)
    detail: dict[str, Any] = {"ref_features": len(ref_kp.features), "moving_features": len(feats)}
    if len(ref_kp.features) < cfg.min_inliers:
        return None, 0, f"too few reference features ({len(ref_kp.features)})", detail
    if len(feats) < cfg.min_inliers:
        return None, 0, f"too few moving-image features ({len(feats)})", detail
    qi, ti = _ratio_matches(ref_kp, feats, cfg.ratio)
    detail["matches"] = int(qi.size)
    if qi.size < cfg.min_inliers:
        return None, 0, f"too few matches ({qi.size} < {cfg.min_inliers})", detail
    src = feats.xy_px[qi].astype(np.float32)
    dst = ref_kp.features.xy_px[ti].astype(np.float32)
    cv2.setRNGSeed(0)  # OpenCV's RANSAC draws from the thread's global RNG: seed it so results are repeatable
    M, inl = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC, ransacReprojThreshold=cfg.ransac_px,
                                         maxIters=5000, confidence=0.999, refineIters=10)
    if M is None or inl is None:
        return None, 0, "robust similarity estimation failed", detail
    n_in = int(inl.sum())
    detail["inliers"] = n_in
    if n_in < cfg.min_inliers:
        return None, n_in, f"too few inliers ({n_in} < {cfg.min_inliers})", detail
    T = np.vstack([M, [0.0, 0.0, 1.0]])
    s, _ = similarity_params(T)
    if not np.all(np.isfinite(T)) or s <= 0:
        return None, n_in, "degenerate similarity", detail
    if expect_scale and abs(s - 1.0) > cfg.scale_tol:
        return None, n_in, f"estimated scale {s:.2f} x the given one (tolerance {cfg.scale_tol:.2f})", detail
    return T, n_in, "", detail


def _subpixel_peak(res: np.ndarray, x: int, y: int) -> tuple[float, float]:
    def fit(m: float, c: float, p: float) -> float:
        den = m - 2.0 * c + p
        return 0.0 if den >= 0 else float(np.clip(0.5 * (m - p) / den, -0.5, 0.5))

    dx = fit(res[y, x - 1], res[y, x], res[y, x + 1]) if 0 < x < res.shape[1] - 1 else 0.0
    dy = fit(res[y - 1, x], res[y, x], res[y + 1, x]) if 0 < y < res.shape[0] - 1 else 0.0
    return x + dx, y + dy


def _window_sums(integral: np.ndarray, h: int, w: int) -> np.ndarray:
    return integral[h:, w:] - integral[:-h, w:] - integral[h:, :-w] + integral[:-h, :-w]


def _ncc_search(ref_e: _EdgeRef, templ: np.ndarray) -> tuple[float, float, float, float]:
    """(peak, peak ratio, x, y) of the NCC (eq. 1) of ``templ`` over the reference edges; (x, y) = sub-pixel
    position of the template's top-left pixel in the reference. Windows that touch no-data or are (nearly)
    constant are excluded (their NCC is numerically meaningless)."""
    res = cv2.matchTemplate(ref_e.edges, templ, cv2.TM_CCOEFF_NORMED)
    res = np.nan_to_num(res, nan=-1.0, posinf=-1.0, neginf=-1.0)
    h, w = templ.shape
    n = float(h * w)
    mean = _window_sums(ref_e.sum_int, h, w) / n
    var = _window_sums(ref_e.sq_int, h, w) / n - mean**2
    bad = var <= 1e-6 * max(float(templ.var()), 1e-12)
    if ref_e.invalid_int is not None:
        bad |= _window_sums(ref_e.invalid_int, h, w) > 0
    res[bad] = -1.0
    _, peak, _, (x, y) = cv2.minMaxLoc(res)
    r = max(2, min(templ.shape) // 4)
    masked = res.copy()
    masked[max(0, y - r):y + r + 1, max(0, x - r):x + r + 1] = -1.0
    second = float(masked.max()) if masked.size else -1.0
    ratio = peak / second if second > 1e-6 else float("inf")
    sx, sy = _subpixel_peak(res, x, y)
    return float(peak), float(ratio), sx, sy


COARSE_MARGIN_PX = 4
"""Full-resolution search radius around the half-resolution correlation peak (reference px)."""


def _coarse_edge_reference(ref: Reference, method: str) -> _EdgeRef:
    """The edge map at half resolution (area average) with its integral images; a window touching any
    invalid full-resolution pixel is invalid."""

    def build() -> _EdgeRef:
        full = _edge_reference(ref, method)
        H, W = full.edges.shape
        size = (max(1, W // 2), max(1, H // 2))
        e = cv2.resize(full.edges, size, interpolation=cv2.INTER_AREA)
        s1, s2 = cv2.integral2(e, sdepth=cv2.CV_64F, sqdepth=cv2.CV_64F)
        inv = None
        m = _eroded_mask(ref)
        if m is not None:
            bad = cv2.resize((m == 0).astype(np.uint8) * 255, size, interpolation=cv2.INTER_AREA) > 0
            inv = cv2.integral(bad.astype(np.uint8), sdepth=cv2.CV_32S)
        return _EdgeRef(_readonly(e), _readonly(s1), _readonly(s2), None if inv is None else _readonly(inv))

    return _cached((ref.key, "edges-coarse", method), build)


def _local_ncc(ref_e: _EdgeRef, templ: np.ndarray, x0: int, y0: int, margin: int) -> tuple[float, float, float]:
    """(peak, x, y) of the NCC restricted to top-left positions within ``margin`` of (x0, y0)."""
    th, tw = templ.shape
    H, W = ref_e.edges.shape
    xa, ya = max(0, x0 - margin), max(0, y0 - margin)
    xb, yb = min(W, x0 + margin + tw), min(H, y0 + margin + th)
    if xb - xa < tw or yb - ya < th:
        return -1.0, float(x0), float(y0)
    inv = None if ref_e.invalid_int is None else ref_e.invalid_int[ya:yb + 1, xa:xb + 1]
    crop = _EdgeRef(ref_e.edges[ya:yb, xa:xb], ref_e.sum_int[ya:yb + 1, xa:xb + 1], ref_e.sq_int[ya:yb + 1, xa:xb + 1],
                    inv)
    peak, _, x, y = _ncc_search(crop, templ)
    return peak, x + xa, y + ya


def _inscribed(w: int, h: int, angle_rad: float) -> tuple[int, int]:
    """Size of the largest axis-aligned rectangle with aspect w:h inside a w x h rectangle turned by angle."""
    c, s = abs(math.cos(angle_rad)), abs(math.sin(angle_rad))
    k = min(w / (w * c + h * s), h / (w * s + h * c))
    return max(1, int(w * k)), max(1, int(h * k))


def _edge_correlation(ref: Reference, gray_s: np.ndarray, method: str, cfg: SceneMatchConfig,
                      angles_rad: list[float]) -> tuple[np.ndarray | None, float, str, dict[str, Any]]:
    """Best NCC placement over ``angles_rad``: ``T_ref_from_scaled`` (translation + the angle) or None."""
    ref_e = _edge_reference(ref, method)
    e = edge_map(gray_s, method)
    h, w = e.shape
    if h >= ref_e.edges.shape[0] or w >= ref_e.edges.shape[1]:
        return None, float("nan"), f"moving image ({w}x{h} after scaling) not smaller than the reference", {}
    if float(e.std()) < 1e-6:
        return None, float("nan"), "no edges in the moving image", {}
    coarse = _coarse_edge_reference(ref, method) if len(angles_rad) > 1 else None
    best: tuple[float, float, np.ndarray] | None = None
    for a in angles_rad:
        if a == 0.0:
            templ, G = e, np.eye(3)  # G: template_from_scaled
        else:
            # turn the moving content back by -a about its centre, keep the inscribed axis-aligned part
            tw, th = _inscribed(w, h, a)
            R = np.vstack([cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), -math.degrees(a), 1.0),
                           [0, 0, 1]])
            Tc = np.array([[1, 0, (tw - 1) / 2.0 - (w - 1) / 2.0], [0, 1, (th - 1) / 2.0 - (h - 1) / 2.0], [0, 0, 1]])
            G = Tc @ R
            templ = cv2.warpAffine(e, G[:2], (tw, th), flags=cv2.INTER_LINEAR)
        if templ.shape[0] < 8 or templ.shape[1] < 8 or float(templ.std()) < 1e-6:
            continue
        if coarse is None:
            peak, ratio, x, y = _ncc_search(ref_e, templ)
        else:  # coarse-to-fine: the whole reference at half resolution, then +-COARSE_MARGIN_PX at full
            th, tw = templ.shape
            tc = cv2.resize(templ, (max(4, tw // 2), max(4, th // 2)), interpolation=cv2.INTER_AREA)
            peak, ratio, xc, yc = _ncc_search(coarse, tc)
            sx = coarse.edges.shape[1] / ref_e.edges.shape[1]
            sy = coarse.edges.shape[0] / ref_e.edges.shape[0]
            x0, y0 = round(xc / sx), round(yc / sy)  # the template's origin at full resolution
            peak, x, y = _local_ncc(ref_e, templ, x0, y0, COARSE_MARGIN_PX)
        if best is None or peak > best[0]:
            T = np.array([[1.0, 0.0, x], [0.0, 1.0, y], [0.0, 0.0, 1.0]]) @ G
            best = (peak, ratio, T)
    if best is None:
        return None, float("nan"), "no usable template", {}
    peak, ratio, T = best
    detail = {"ncc_peak": peak, "peak_ratio": ratio}
    if peak < cfg.min_ncc:
        return None, peak, f"weak correlation (peak {peak:.2f} < {cfg.min_ncc})", detail
    if ratio < cfg.min_peak_ratio:
        return None, peak, f"ambiguous correlation (peak ratio {ratio:.2f} < {cfg.min_peak_ratio})", detail
    return T, peak, "", detail


def _ecc_refine(ref: Reference, gray_s: np.ndarray, T: np.ndarray, cfg: SceneMatchConfig
                ) -> tuple[np.ndarray | None, float]:
    """Refine ``T_ref_from_scaled`` by ECC (affine) on the reference window the moving image covers; returns
    (refined T or None when ECC fails, correlation coefficient)."""
    if cfg.ecc_iters <= 0:
        return None, float("nan")
    h, w = gray_s.shape
    H, W = ref.shape
    corners = (T @ np.array([[0, w - 1, w - 1, 0], [0, 0, h - 1, h - 1], [1, 1, 1, 1]], float))[:2]
    m = 8
    x0, y0 = max(0, int(corners[0].min()) - m), max(0, int(corners[1].min()) - m)
    x1, y1 = min(W, int(math.ceil(corners[0].max())) + m + 1), min(H, int(math.ceil(corners[1].max())) + m + 1)
    if x1 - x0 < 16 or y1 - y0 < 16:
        return None, float("nan")
    # ECC template = reference window; input = moving (scaled); warp maps window px -> scaled px
    win = ref.gray[y0:y1, x0:x1].astype(np.float32)
    off = np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1]], float)
    W_scaled_from_win = np.linalg.inv(T) @ off
    warp = W_scaled_from_win[:2].astype(np.float32)
    tmask = np.full(win.shape, 255, np.uint8) if ref.mask is None else np.ascontiguousarray(ref.mask[y0:y1, x0:x1])
    if int(np.count_nonzero(tmask)) < 256:
        return None, float("nan")
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, cfg.ecc_iters, 1e-5)
    try:  # the input mask (the moving image's extent) is warped into the window and intersected by OpenCV
        cc, warp = cv2.findTransformECCWithMask(win, gray_s.astype(np.float32), tmask,
                                                np.full(gray_s.shape, 255, np.uint8), warp, cv2.MOTION_AFFINE,
                                                crit, 3)
    except cv2.error:  # ECC did not converge (e.g. flat window): the unrefined estimate stands
        return None, float("nan")
    Wn = np.vstack([warp.astype(float), [0, 0, 1]])
    if not np.all(np.isfinite(Wn)) or abs(np.linalg.det(Wn[:2, :2])) < 1e-9:
        return None, float("nan")
    T_new = off @ np.linalg.inv(Wn)
    # keep it a similarity: project the affine's linear part onto scale * rotation
    A = T_new[:2, :2]
    a, b = 0.5 * (A[0, 0] + A[1, 1]), 0.5 * (A[1, 0] - A[0, 1])
    T_new[:2, :2] = np.array([[a, -b], [b, a]])
    return T_new, float(cc)


# -------------------------------------------------------------------------------------------------- main
def match_scene(reference: Reference, moving: np.ndarray, *, scale: float | None = None, method: str = DEFAULT_METHOD,
                config: SceneMatchConfig | None = None) -> SceneMatch:
    """Register ``moving`` (gray or BGR camera image) in ``reference``.

    ``scale``: reference pixels per moving pixel (moving GSD / reference GSD), e.g. from the altitude; None
    means the moving image is already at the reference's resolution and, for keypoint methods, that the
    scale is free. Returns a :class:`SceneMatch`; failures (featureless image, no confident match, detector
    not in this build) are results with a reason. ``ValueError`` for an unknown method or a bad image.
    """
    cfg = config or SceneMatchConfig()
    if method not in METHODS:
        raise ValueError(f"unknown scene-matching method {method!r}; choose one of {', '.join(METHODS)}")
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be a positive number (reference px per moving px), got {scale}")
    gray = to_gray(moving, "moving image")
    problem = scale_problem(gray.shape, scale)
    if problem:
        raise ValueError(problem)
    try:
        prepare_reference(reference, method, cfg)  # cached: only the first call per (reference, method) pays
    except LookupError:
        pass  # the detector is not in this build: reported as a failed result below
    t0 = time.perf_counter()
    gray_s, S = _prescale(gray, 1.0 if scale is None else scale)
    if min(gray_s.shape) < 16:
        return _failure(method, f"moving image too small after scaling ({gray_s.shape[1]}x{gray_s.shape[0]})", t0)
    if method in EDGE_METHODS:
        T, score, reason, detail = _edge_correlation(reference, gray_s, method, cfg, [0.0])
        if T is None:
            return _failure(method, reason, t0, detail)
        return _success(reference, method, T @ S, gray.shape, score, 0, t0, detail=detail)
    if method in KEYPOINT_METHODS:
        try:
            T, n_in, reason, detail = _keypoint_similarity(reference, gray_s, method, cfg, scale is not None)
        except LookupError as e:
            return _failure(method, str(e), t0)
        if T is None:
            return _failure(method, reason, t0, detail)
        return _success(reference, method, T @ S, gray.shape, n_in, n_in, t0, detail=detail)
    return _match_hybrid(reference, gray, gray_s, S, scale is not None, cfg, t0)


def _match_hybrid(ref: Reference, gray: np.ndarray, gray_s: np.ndarray, S: np.ndarray, has_scale: bool,
                  cfg: SceneMatchConfig, t0: float) -> SceneMatch:
    T, n_in, reason, detail = _keypoint_similarity(ref, gray_s, "sift-lc", cfg, has_scale)
    if T is not None:  # no ECC refinement here: it made the bench's centre error worse (0.05 -> 0.13 px)
        return _success(ref, "hybrid", T @ S, gray.shape, n_in, n_in, t0, False, {"stage": "keypoints", **detail})
    kp_reason = reason
    step = cfg.rotation_step_deg
    n = int(round(cfg.rotation_search_deg / step)) if step > 0 else 0
    angles = sorted({math.radians(k * step) for k in range(-n, n + 1)}, key=abs)
    Tc, peak, reason, cdetail = _edge_correlation(ref, gray_s, "sobel", cfg, angles)
    if Tc is None:
        return _failure("hybrid", f"keypoints: {kp_reason}; correlation: {reason}", t0, {**detail, **cdetail})
    T_ref, cc = _ecc_refine(ref, gray_s, Tc, cfg)
    cdetail["ecc_cc"] = cc
    if T_ref is None or not cc >= cfg.ecc_min_cc:
        return _failure("hybrid", f"keypoints: {kp_reason}; correlation peak {peak:.2f} not confirmed by ECC "
                        f"(cc {cc:.2f} < {cfg.ecc_min_cc})", t0, {**detail, **cdetail})
    return _success(ref, "hybrid", T_ref @ S, gray.shape, peak, 0, t0, True,
                    {"stage": "correlation", **detail, **cdetail})

