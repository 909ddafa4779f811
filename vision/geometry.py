"""Homography geometry: in-plane image rotation, validity checks, overlap, and the calibrated rotation.

Conventions (frames and Euler order are those of ``fusion.conventions``):

* ``H_b_from_a`` maps pixel coordinates of image A to image B (x right, y down).
* In-plane rotation: positive = image content turns **counter-clockwise as displayed** from A to B, the
  sign of ``cv2.getRotationMatrix2D`` (whose matrix is ``[[c, s], [-s, c]]`` for angle ``+a``).
* Calibrated rotation (Malis & Vargas 2007, ``cv2.decomposeHomographyMat``): with intrinsics ``K``,
  ``H ~ K (R + t n^T / d) K^-1`` where ``X_B = R X_A + t`` for points in camera-A optical coordinates,
  ``n`` is the plane normal in camera A (pointing from the camera towards the plane) and ``d`` the
  distance, so ``R = R_camB_from_camA``. The body rotation between the two views is
  ``R_bodyA_from_bodyB = R_base_from_optical @ R.T @ R_base_from_optical.T``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from fusion.conventions import R_world_from_body, euler_from_R

DOWN_WORLD = np.array([0.0, 0.0, -1.0])


def jacobian_px(H_b_from_a: np.ndarray, xy_px: tuple[float, float]) -> np.ndarray:
    """2x2 Jacobian of the homography mapping at pixel ``xy_px`` of image A."""
    H = np.asarray(H_b_from_a, float)
    x, y = float(xy_px[0]), float(xy_px[1])
    p = H @ np.array([x, y, 1.0])
    w = p[2]
    J = np.empty((2, 2))
    for r in range(2):
        J[r, 0] = (H[r, 0] * w - p[r] * H[2, 0]) / (w * w)
        J[r, 1] = (H[r, 1] * w - p[r] * H[2, 1]) / (w * w)
    return J


def inplane_rotation_rad(H_b_from_a: np.ndarray, center_xy_px: tuple[float, float]) -> float:
    """The paper's uncalibrated rotation angle: in-plane rotation of the image content from A to B at
    ``center_xy_px`` (usually the image centre), rad, positive counter-clockwise as displayed.

    The local Jacobian ``J`` of the mapping is reduced to its closest similarity ``[[c, s], [-s, c]]``
    (``c = (J00 + J11) / 2``, ``s = (J01 - J10) / 2``) and the angle is ``atan2(s, c)``; for a similarity
    or a pure rotation this is exact everywhere.
    """
    J = jacobian_px(H_b_from_a, center_xy_px)
    return math.atan2(J[0, 1] - J[1, 0], J[0, 0] + J[1, 1])


def image_corners_px(width: int, height: int) -> np.ndarray:
    """(4, 2) corners of a ``width`` x ``height`` image (pixel-centre convention)."""
    return np.array([[0.0, 0.0], [width - 1.0, 0.0], [width - 1.0, height - 1.0], [0.0, height - 1.0]])


def _project(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = np.column_stack((xy, np.ones(len(xy)))) @ np.asarray(H, float).T
    return p[:, :2] / p[:, 2:3]


def homography_problem(H_b_from_a: np.ndarray, size_a: tuple[int, int], *, max_scale: float = 4.0,
                       corners_a_px: np.ndarray | None = None) -> str:
    """Empty string when ``H`` is a plausible mapping of image A (``size_a`` = (width, height)), else the
    reason: non-finite, orientation flip, a corner mapped through the line at infinity, non-convex
    image of the frame, or local scale outside ``[1/max_scale, max_scale]``.

    ``corners_a_px`` (4, 2), a convex quadrilateral of A, replaces the frame corners in the corner tests:
    a ground-plane homography is only meaningful below the horizon, and with forward motion the sky
    corners of A legitimately map through the line at infinity (:func:`points_box_px` gives the box of
    the fitted ground points)."""
    H = np.asarray(H_b_from_a, float)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)):
        return "degenerate homography (not finite)"
    w, h = size_a
    corners = image_corners_px(w, h) if corners_a_px is None else np.asarray(corners_a_px, float).reshape(4, 2)
    wz = np.column_stack((corners, np.ones(4))) @ H[2]
    if np.any(wz <= 1e-9 * np.abs(H).max()):
        return "degenerate homography (frame corner mapped beyond the horizon)"
    J = jacobian_px(H, (0.5 * (w - 1), 0.5 * (h - 1)))
    det = float(np.linalg.det(J))
    if not det > 0:
        return "degenerate homography (orientation flip)"
    s = math.sqrt(det)
    if not 1.0 / max_scale <= s <= max_scale:
        return f"degenerate homography (scale {s:.2f} outside [{1 / max_scale:.2f}, {max_scale:.2f}])"
    q = _project(H, corners)
    cross = []
    for i in range(4):
        a, b, c = q[i], q[(i + 1) % 4], q[(i + 2) % 4]
        cross.append((b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]))
    if not (all(x > 0 for x in cross) or all(x < 0 for x in cross)):
        return "degenerate homography (frame maps to a non-convex quadrilateral)"
    return ""


def points_box_px(xy_px: np.ndarray) -> np.ndarray | None:
    """Corners (4, 2) of the axis-aligned bounding box of ``xy_px`` (None for fewer than 2 distinct points)."""
    xy = np.asarray(xy_px, float).reshape(-1, 2)
    if len(xy) < 2:
        return None
    (x0, y0), (x1, y1) = xy.min(0), xy.max(0)
    if x1 - x0 < 1.0 or y1 - y0 < 1.0:
        return None
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])


def visible_fraction(H_b_from_a: np.ndarray, corners_a_px: np.ndarray, size_b: tuple[int, int]) -> float:
    """Area of the image in B of the quadrilateral ``corners_a_px`` (4, 2) of A that lies inside B, over the
    quadrilateral's area in A, clipped to [0, 1] (0 when degenerate). With the box of the ground points
    it measures how much of the keyframe's ground is still in view: ~1 while driving forward (the ground
    ahead was already in the keyframe, magnified), falling when the view slides sideways in a turn or
    the scale shrinks."""
    ca = np.asarray(corners_a_px, np.float64).reshape(4, 2)
    area_a = abs(cv2.contourArea(ca.astype(np.float32)))
    if not area_a > 1.0:
        return 0.0
    return float(max(0.0, min(1.0, _area_inside_b(H_b_from_a, ca, size_b) / area_a)))


def _area_inside_b(H_b_from_a: np.ndarray, corners_a_px: np.ndarray, size_b: tuple[int, int]) -> float:
    """Area (px^2) of the image in B of the quadrilateral ``corners_a_px`` of A that lies inside image B
    (0 when the projection is degenerate or non-finite)."""
    try:
        q = _project(H_b_from_a, corners_a_px).astype(np.float32)
    except (FloatingPointError, ValueError):
        return 0.0
    if not np.all(np.isfinite(q)):
        return 0.0
    if cv2.contourArea(q, oriented=True) < 0:
        q = q[::-1].copy()
    rect = image_corners_px(*size_b).astype(np.float32)
    area, _ = cv2.intersectConvexConvex(np.ascontiguousarray(q), rect)
    return float(area)


def overlap_fraction(H_b_from_a: np.ndarray, size_a: tuple[int, int], size_b: tuple[int, int], *,
                     corners_a_px: np.ndarray | None = None) -> float:
    """Fraction of image B's area covered by the image of frame A (0..1; 0 when degenerate); with
    ``corners_a_px`` (4, 2) the image of that quadrilateral of A (e.g. the box of the ground points)."""
    corners = image_corners_px(*size_a) if corners_a_px is None else np.asarray(corners_a_px, float).reshape(4, 2)
    area = _area_inside_b(H_b_from_a, corners, size_b)
    return float(max(0.0, min(1.0, area / ((size_b[0] - 1) * (size_b[1] - 1)))))


def undistort_points_px(xy_px: np.ndarray, K: np.ndarray, D: np.ndarray | None) -> np.ndarray:
    """Undistorted pixel coordinates (same K) of ``xy_px`` (N, 2); identity when ``D`` is None or zero."""
    xy = np.asarray(xy_px, np.float32).reshape(-1, 2)
    if D is None or len(xy) == 0 or not np.any(np.asarray(D, float) != 0.0):
        return xy
    K = np.asarray(K, float)
    out = cv2.undistortPoints(xy.reshape(-1, 1, 2), K, np.asarray(D, float), P=K)
    return out.reshape(-1, 2).astype(np.float32)


def plane_induced_homography(K: np.ndarray, R_camB_from_camA: np.ndarray, t_B_m: np.ndarray,
                             n_camA: np.ndarray, d_m: float) -> np.ndarray:
    """``K (R + t n^T / d) K^-1`` normalised to ``H[2, 2] = 1``: the exact homography of the plane
    ``n^T X_A = d`` (``n`` unit, pointing from camera A to the plane) between two views."""
    K = np.asarray(K, float)
    G = np.asarray(R_camB_from_camA, float) + np.outer(np.asarray(t_B_m, float), np.asarray(n_camA, float)) / d_m
    H = K @ G @ np.linalg.inv(K)
    return H / H[2, 2]


def expected_ground_normal_cam(R_base_from_optical: np.ndarray, roll_rad: float = 0.0,
                               pitch_rad: float = 0.0) -> np.ndarray:
    """Unit normal of level ground in the optical frame, pointing from the camera down to the ground,
    for a body attitude (roll, pitch) and the camera mount ``R_base_from_optical``."""
    R_world_from_optical = R_world_from_body(roll_rad, pitch_rad) @ np.asarray(R_base_from_optical, float)
    return R_world_from_optical.T @ DOWN_WORLD


@dataclass(frozen=True, slots=True)
class PlaneRotation:
    """The chosen decomposition of a homography: ``ok``/``reason``; ``R_camB_from_camA``; ``t_over_d``
    (translation divided by plane distance, camera B); ``n_camA`` (unit plane normal);
    ``normal_error_rad`` (angle between ``n_camA`` and the expected normal); ``solutions`` (number of
    physically valid solutions)."""

    ok: bool
    reason: str
    R_camB_from_camA: np.ndarray
    t_over_d: np.ndarray
    n_camA: np.ndarray
    normal_error_rad: float
    solutions: int


def decompose_ground_homography(H_b_from_a: np.ndarray, K: np.ndarray, n_expected_camA: np.ndarray, *,
                                max_normal_error_rad: float = math.pi,
                                points_a_px: np.ndarray | None = None) -> PlaneRotation:
    """Decompose ``H`` (undistorted pixels, A -> B) with intrinsics ``K`` and choose the solution whose
    plane normal is closest to ``n_expected_camA`` (the ground seen from the mount).

    ``cv2.decomposeHomographyMat`` returns up to four (R, t, n); the two with the plane behind the camera
    are discarded (visibility: ``n . K^-1 x > 0`` for most of ``points_a_px``, the matched points of A;
    without points the test is ``n . n_expected > 0``), and of the remaining pair the one closest to the
    expected normal is kept. When the translation is negligible every solution has
    the same R (pure rotation) and the choice does not matter. Fails (``ok=False``) when the best
    normal is more than ``max_normal_error_rad`` from the expectation.
    """
    K = np.asarray(K, float)
    H = np.asarray(H_b_from_a, float)
    n_exp = np.asarray(n_expected_camA, float)
    n_exp = n_exp / np.linalg.norm(n_exp)
    nan3 = np.full(3, np.nan)
    try:
        count, Rs, ts, ns = cv2.decomposeHomographyMat(H, K)
    except cv2.error as e:
        return PlaneRotation(False, f"homography decomposition failed: {str(e).strip().splitlines()[-1]}",
                             np.full((3, 3), np.nan), nan3, nan3, math.nan, 0)
    rays = None
    if points_a_px is not None and len(points_a_px):
        pa = np.asarray(points_a_px, float).reshape(-1, 2)
        ph = np.empty((len(pa), 3))
        ph[:, :2] = pa
        ph[:, 2] = 1.0
        rays = ph @ np.linalg.inv(K).T
    best = None
    valid = 0
    for R, t, n in zip(Rs, ts, ns, strict=False):
        n = np.asarray(n, float).reshape(3)
        t = np.asarray(t, float).reshape(3)
        nn = math.sqrt(n.dot(n))  # np.linalg.norm(n)
        if not (np.isfinite(R).all() and np.isfinite(t).all()):
            continue
        if not (nn > 0 and math.isfinite(nn)):
            if math.sqrt(t.dot(t)) < 1e-9:  # pure rotation: the plane is unobservable, R is unique
                return PlaneRotation(True, "", np.asarray(R, float), t, n_exp.copy(), 0.0, 1)
            continue
        c = float(n.dot(n_exp) / nn)
        visible = np.count_nonzero(rays @ n > 0) / len(rays) > 0.9 if rays is not None else c > 0
        if not visible:
            continue
        valid += 1
        err = math.acos(max(-1.0, min(1.0, c)))
        if best is None or err < best[0]:
            best = (err, np.asarray(R, float), t, n / nn)
    if best is None:
        return PlaneRotation(False, "homography decomposition: no solution with the ground in front",
                             np.full((3, 3), np.nan), nan3, nan3, math.nan, 0)
    err, R_best, t_best, n_best = best
    if err > max_normal_error_rad:
        return PlaneRotation(False, f"ground normal off by {math.degrees(err):.1f} deg (degenerate homography)",
                             R_best, t_best, n_best, err, valid)
    return PlaneRotation(True, "", R_best, t_best, n_best, err, valid)


def body_rotation_from_camera(R_camB_from_camA: np.ndarray, R_base_from_optical: np.ndarray) -> np.ndarray:
    """``R_bodyA_from_bodyB`` (the attitude of body B expressed in body A) of a camera rotation."""
    Rbo = np.asarray(R_base_from_optical, float)
    return Rbo @ np.asarray(R_camB_from_camA, float).T @ Rbo.T


def euler_change_rad(R_bodyA_from_bodyB: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) change of body B relative to body A (Z-Y-X, ``fusion.conventions``)."""
    return euler_from_R(R_bodyA_from_bodyB)


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD), used after composing many rotations."""
    U, _, Vt = np.linalg.svd(np.asarray(R, float))
    Rn = U @ Vt
    if np.linalg.det(Rn) < 0:
        U[:, -1] *= -1
        Rn = U @ Vt
    return Rn
