"""Image decoding and preprocessing: bytes -> uint8 gray, 3x3 median prefilter, sky (ground) mask."""

from __future__ import annotations

import math
import os

import cv2
import numpy as np

from vision.config import DOWNSAMPLE_FACTORS
from vision.errors import ImageDecodeError

_RAW_CHANNELS = {"mono8": 1, "8uc1": 1, "bgr8": 3, "rgb8": 3, "bgra8": 4, "rgba8": 4, "8uc3": 3}


def decode_image(data: bytes, fmt: str, *, encoding: str = "", width: int = 0, height: int = 0,
                 step: int = 0) -> np.ndarray:
    """Decode a camera frame to an 8-bit grayscale image (H, W) uint8.

    Parameters
    ----------
    data : encoded bytes (``CompressedImage.data``) or raw pixel rows (``Image.data``).
    fmt : ``CompressedImage.format`` (``"jpeg"``, ``"png"``, ``"bgr8; jpeg compressed bgr8"`` ...)
        or ``"raw"`` for a ``sensor_msgs/Image`` with ``encoding``, ``width``, ``height``, ``step``.

    Raises
    ------
    ImageDecodeError
        one line naming the format/encoding and what is wrong.
    """
    f = (fmt or "").strip().lower()
    if f == "raw":
        enc = encoding.strip().lower()
        ch = _RAW_CHANNELS.get(enc)
        if ch is None:
            raise ImageDecodeError(f"raw image encoding {encoding!r} not supported (use {', '.join(_RAW_CHANNELS)})")
        if width <= 0 or height <= 0:
            raise ImageDecodeError(f"raw image {encoding}: invalid size {width}x{height}")
        row = step if step > 0 else width * ch
        if row < width * ch:
            raise ImageDecodeError(f"raw image {encoding}: step {step} < width*channels {width * ch}")
        if len(data) < row * height:
            raise ImageDecodeError(f"raw image {encoding} {width}x{height}: {len(data)} bytes, expected {row * height}")
        buf = np.frombuffer(data, np.uint8, count=row * height).reshape(height, row)[:, : width * ch]
        img = buf.reshape(height, width, ch) if ch > 1 else buf.reshape(height, width)
        if ch == 1:
            return np.ascontiguousarray(img)
        code = {"bgr8": cv2.COLOR_BGR2GRAY, "8uc3": cv2.COLOR_BGR2GRAY, "rgb8": cv2.COLOR_RGB2GRAY,
                "bgra8": cv2.COLOR_BGRA2GRAY, "rgba8": cv2.COLOR_RGBA2GRAY}[enc]
        return cv2.cvtColor(np.ascontiguousarray(img), code)
    if not any(k in f for k in ("jpeg", "jpg", "png", "bmp", "tiff", "webp")) and f:
        raise ImageDecodeError(f"compressed image format {fmt!r} not supported (jpeg, png)")
    if len(data) == 0:
        raise ImageDecodeError(f"compressed image ({fmt}): empty data")
    decoded = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if decoded is None:
        raise ImageDecodeError(f"compressed image ({fmt}): {len(data)} bytes could not be decoded")
    return decoded


def to_gray(image: np.ndarray) -> np.ndarray:
    """uint8 grayscale of an image given as gray (H, W) or BGR(A) (H, W, 3|4); other dtypes are rejected."""
    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise ValueError(f"image dtype {a.dtype} not supported (uint8 expected)")
    if a.ndim == 2:
        return a
    if a.ndim == 3 and a.shape[2] == 3:
        return cv2.cvtColor(a, cv2.COLOR_BGR2GRAY)
    if a.ndim == 3 and a.shape[2] == 4:
        return cv2.cvtColor(a, cv2.COLOR_BGRA2GRAY)
    if a.ndim == 3 and a.shape[2] == 1:
        return a[:, :, 0]
    raise ValueError(f"image shape {a.shape} not supported (gray or BGR expected)")


def read_gray(path: str) -> np.ndarray:
    """Read an image file as uint8 gray (``ImageDecodeError`` naming the file when unreadable)."""
    if not os.path.isfile(path):  # checked first: OpenCV would also print its own warning on stderr
        raise ImageDecodeError(f"{path}: {'is a folder, not an image' if os.path.isdir(path) else 'no such file'}")
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise ImageDecodeError(f"{path}: not a readable image")
    return img


def read_video_gray(path: str, *, width_px: int = 0, max_frames: int = 0) -> list[np.ndarray]:
    """Decode a video file (OpenCV's FFmpeg backend) into uint8 gray frames, resized to ``width_px`` wide with the
    aspect kept (0: as recorded); at most ``max_frames`` (0: all). ``ImageDecodeError`` naming the file when it is
    missing or yields no frame."""
    if not os.path.isfile(path):
        raise ImageDecodeError(f"{path}: {'is a folder, not a video' if os.path.isdir(path) else 'no such file'}")
    cap = cv2.VideoCapture(str(path))
    frames: list[np.ndarray] = []
    try:
        while not max_frames or len(frames) < max_frames:
            ok, img = cap.read()
            if not ok:
                break
            g = to_gray(img)
            if width_px and g.shape[1] != width_px:
                g = cv2.resize(g, (width_px, round(g.shape[0] * width_px / g.shape[1])), interpolation=cv2.INTER_AREA)
            frames.append(g)
    finally:
        cap.release()
    if not frames:
        raise ImageDecodeError(f"{path}: no frame decoded (not a video, or no decoder for it)")
    return frames


IMPULSE_FRACTION = 0.002
"""``median_prefilter="auto"`` filters a frame when more than this fraction of its pixels are impulses."""
IMPULSE_DN = 60
"""An impulse is a 0 or 255 pixel that differs from its 3x3 median by more than this many grey levels."""


def downsample_gray(gray: np.ndarray, factor: int) -> np.ndarray:
    """``gray`` shrunk by the integer ``factor`` (1: unchanged): each output pixel the mean of a ``factor`` x
    ``factor`` block (``cv2.INTER_AREA`` at an exact integer ratio; a last partial row or column of blocks is
    dropped). Pixel coordinates map by :func:`downsample_transform`."""
    f = int(factor)
    if f not in DOWNSAMPLE_FACTORS:
        raise ValueError(f"downsample: {factor} is not one of {', '.join(map(str, DOWNSAMPLE_FACTORS))}")
    if f == 1:
        return gray
    h, w = gray.shape[:2]
    if h < f or w < f:
        raise ValueError(f"downsample: a {w}x{h} px image cannot be shrunk by {f}")
    g = gray[: h // f * f, : w // f * f]
    return cv2.resize(g, (w // f, h // f), interpolation=cv2.INTER_AREA)


def downsample_transform(factor: int) -> np.ndarray:
    """3x3 map of pixel coordinates (pixel centres at integers) from a frame to :func:`downsample_gray`'s image:
    the block of full-resolution pixels ``f*i .. f*i + f - 1`` becomes pixel ``i``, so ``u' = (u - (f - 1) / 2) / f``.
    Intrinsics transform as ``K' = S @ K``, homographies as ``H' = S @ H @ inv(S)``."""
    f = float(factor)
    c = (1.0 / f - 1.0) / 2.0
    return np.array([[1.0 / f, 0.0, c], [0.0, 1.0 / f, c], [0.0, 0.0, 1.0]])


def impulse_fraction(gray: np.ndarray, median: np.ndarray | None = None) -> float:
    """Fraction of pixels that look like salt-and-pepper noise (0/255 and far from their 3x3 median)."""
    g = to_gray(gray)
    m = cv2.medianBlur(g, 3) if median is None else median
    sub = (slice(None, None, 2), slice(None, None, 2))  # every 4th pixel is plenty for a fraction
    gs, ms = g[sub], m[sub]
    extreme = (gs == 0) | (gs == 255)
    far = np.abs(gs.astype(np.int16) - ms.astype(np.int16)) > IMPULSE_DN
    return float(np.count_nonzero(extreme & far)) / gs.size


def preprocess(gray: np.ndarray, *, median_prefilter: str | bool = "auto") -> np.ndarray:
    """The registration input: uint8 gray, 3x3 median filtered per ``median_prefilter``
    (``"auto"``: only when :func:`impulse_fraction` exceeds ``IMPULSE_FRACTION``; ``"on"``/True; ``"off"``/False)."""
    g = to_gray(gray)
    modes: dict[str | bool, str | bool] = {True: "on", False: "off"}
    mode = modes.get(median_prefilter, median_prefilter)
    if mode == "off":
        return g
    if mode == "auto":
        # impulses are 0/255 pixels of impulse_fraction's subsample: when even those are too few, no median
        # is needed to know the frame is clean (the same decision, without the 3x3 median of the whole frame)
        gs = g[::2, ::2]
        n_extreme = gs.size - cv2.countNonZero(cv2.inRange(gs, 1, 254))  # pixels that are 0 or 255
        if n_extreme <= IMPULSE_FRACTION * gs.size:
            return g
    m = cv2.medianBlur(g, 3)
    if mode == "on" or impulse_fraction(g, m) > IMPULSE_FRACTION:
        return m
    return g


def _ground_test_grid(w: int, h: int, K: np.ndarray, R_world_from_optical: np.ndarray, margin_rad: float,
                      D: np.ndarray | None, step: int) -> np.ndarray:
    """``f = ray_z + sin(margin) |ray|`` (float32; < 0: ground) at the pixels ``(k step, l step)`` covering the
    image (one node beyond its right and bottom edges)."""
    Kf = np.asarray(K, dtype=float)
    Rz = np.asarray(R_world_from_optical, dtype=float)[2]
    Df = None if D is None or not np.any(np.asarray(D, float) != 0) else np.asarray(D, float).ravel()
    key = (w, h, step, Kf.tobytes(), b"" if Df is None else Df.tobytes())
    rays = _RAY_GRIDS.get(key)
    if rays is None:  # the rays of the grid nodes depend on the camera only: computed once per camera and step
        us = np.arange(0, w + step, step, dtype=np.float64)
        vs = np.arange(0, h + step, step, dtype=np.float64)
        uu, vv = np.meshgrid(us, vs)
        if Df is not None:
            pts = np.stack([uu.ravel(), vv.ravel()], 1).reshape(-1, 1, 2)
            n = cv2.undistortPoints(pts, Kf, Df).reshape(uu.shape + (2,))
            x, y = n[..., 0], n[..., 1]
        else:
            Kinv = np.linalg.inv(Kf)
            x = Kinv[0, 0] * uu + Kinv[0, 1] * vv + Kinv[0, 2]
            y = Kinv[1, 1] * vv + Kinv[1, 2]
        if len(_RAY_GRIDS) > 8:
            _RAY_GRIDS.clear()
        rays = _RAY_GRIDS[key] = (x, y, np.sqrt(x * x + y * y + 1.0))
    x, y, norm = rays
    return (Rz[0] * x + Rz[1] * y + Rz[2] + math.sin(margin_rad) * norm).astype(np.float32)


_RAY_GRIDS: dict[tuple[int, int, int, bytes, bytes], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
"""Normalised ray coordinates (x, y) and ray length of the :func:`_ground_test_grid` nodes, per camera and step."""


GROUND_FRACTION_STEP_PX = 8
"""Grid spacing of :func:`ground_fraction`, px."""


def ground_fraction(image_size: tuple[int, int], K: np.ndarray, R_world_from_optical: np.ndarray, *,
                    margin_rad: float = math.radians(3.0), D: np.ndarray | None = None) -> float:
    """Fraction of the image that :func:`ground_mask` keeps (rays at least ``margin_rad`` below the horizon),
    counted on a grid every :data:`GROUND_FRACTION_STEP_PX` px inside the image (within one grid row of the
    mask's pixel fraction, without building the mask)."""
    w, h = int(image_size[0]), int(image_size[1])
    s = GROUND_FRACTION_STEP_PX
    f = _ground_test_grid(w, h, K, R_world_from_optical, margin_rad, D, s)
    inner = f[: (h - 1) // s + 1, : (w - 1) // s + 1]  # nodes at pixels 0 .. w-1, 0 .. h-1
    return float(np.count_nonzero(inner < 0)) / inner.size


def ground_mask(image_size: tuple[int, int], K: np.ndarray, R_world_from_optical: np.ndarray, *,
                margin_rad: float = math.radians(3.0), D: np.ndarray | None = None) -> np.ndarray:
    """uint8 mask (255 = use) of the pixels whose viewing ray points at least ``margin_rad`` below the horizon.

    ``image_size`` is (width, height) px; ``K`` the 3x3 intrinsics; ``R_world_from_optical`` the camera
    attitude in the level world frame (z up). ``D`` (plumb-bob distortion) makes it the mask of the
    *distorted* image: the pixels are undistorted first (``cv2.undistortPoints``), so the horizon may be
    curved; without ``D`` (pinhole, or an image undistorted by :func:`undistort_image`)
    the mask is a half-plane.
    """
    w, h = int(image_size[0]), int(image_size[1])
    # the test function f = ray_z + sin(margin) |ray| (< 0: ground) is smooth: evaluate it on a grid every
    # STEP px and interpolate bilinearly (boundary error far below a pixel; 16x fewer evaluations, ~1 ms)
    step = 4
    f = _ground_test_grid(w, h, K, R_world_from_optical, margin_rad, D, step)
    # grid node k sits at pixel k * step: an affine warp maps it exactly onto the full-resolution pixels
    M = np.array([[1.0 / step, 0.0, 0.0], [0.0, 1.0 / step, 0.0]])
    full = cv2.warpAffine(f, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
    return (full < 0).astype(np.uint8) * 255


_UNDISTORT_MAPS: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}


def undistort_image(gray: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """``gray`` undistorted to the pinhole camera with the same ``K`` (bilinear remap; maps cached per
    (K, D, size)). Pixels of the result are the undistorted pixel coordinates of
    :func:`vision.geometry.undistort_points_px`."""
    Kf = np.asarray(K, float).reshape(3, 3)
    Df = np.asarray(D, float).ravel()
    h, w = gray.shape[:2]
    key = Kf.tobytes() + Df.tobytes() + np.array([w, h]).tobytes()
    maps = _UNDISTORT_MAPS.get(key)
    if maps is None:
        if len(_UNDISTORT_MAPS) > 8:
            _UNDISTORT_MAPS.clear()
        maps = cv2.initUndistortRectifyMap(Kf, Df, None, Kf, (w, h), cv2.CV_16SC2)
        _UNDISTORT_MAPS[key] = maps
    return cv2.remap(gray, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
