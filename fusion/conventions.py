"""Frames, angles and signs: the one place where fieldroll's conventions are written.

Conventions
-----------
* **Body frame** ``base_link`` per ROS REP-103: x forward, y left, z up.
* **World frame**: local level, z up (ENU-like); only roll and pitch are observable against it.
* **Euler angles**: intrinsic Z-Y-X (yaw, then pitch, then roll),
  ``R_world_from_body = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
* **Roll sign**: positive roll is a right-hand rotation about +x, i.e. the **right side goes down**.
  **Pitch sign**: positive pitch is a right-hand rotation about +y (left), i.e. the **nose goes down**.
* **Accelerometer**: measures specific force ``f = R_body_from_world @ (a_world - g_world)`` with
  ``g_world = (0, 0, -9.80665)``; at rest and level it reads about ``(0, 0, +9.81)`` m/s^2.
  Hence ``roll = atan2(f_y, f_z)`` and ``pitch = atan2(-f_x, hypot(f_y, f_z))``.
* **Gyroscope**: angular velocity of the body relative to the world, expressed in the body frame, rad/s.
* **Camera optical frame** (``*_optical``): z forward along the optical axis, x right, y down (REP-103).
* **Rotations are named by their frames**: ``R_a_from_b`` maps a vector expressed in frame b to frame a.
* **Time**: integer nanoseconds (``*_ns``) everywhere at interfaces; seconds only inside the math.
* **Units**: SI inside (rad, m, s); degrees only at the edges (CLI, reports).

Everything here is pure NumPy.
"""

from __future__ import annotations

import math

import numpy as np

GRAVITY_M_S2 = 9.80665
"""Standard gravity, m/s^2."""

NS_PER_S = 1_000_000_000

G_WORLD_M_S2 = np.array([0.0, 0.0, -GRAVITY_M_S2])
"""Gravity vector in the world frame (z up)."""

# Camera optical frame relative to a camera body frame that follows REP-103 (x forward, y left, z up).
R_CAMBODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rot_x(angle_rad: float) -> np.ndarray:
    """Right-hand rotation about x."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> np.ndarray:
    """Right-hand rotation about y."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(angle_rad: float) -> np.ndarray:
    """Right-hand rotation about z."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def R_world_from_body(roll_rad: float, pitch_rad: float, yaw_rad: float = 0.0) -> np.ndarray:
    """Rotation matrix of Z-Y-X Euler angles (the fieldroll convention)."""
    return rot_z(yaw_rad) @ rot_y(pitch_rad) @ rot_x(roll_rad)


def euler_from_R(R_world_from_body_: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of a rotation matrix, Z-Y-X convention; inverse of :func:`R_world_from_body`."""
    R = np.asarray(R_world_from_body_, dtype=float)
    pitch = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    roll = math.atan2(R[2, 1], R[2, 2])
    yaw = math.atan2(R[1, 0], R[0, 0])
    return roll, pitch, yaw


def roll_pitch_from_accel(accel_m_s2: np.ndarray) -> tuple[float, float]:
    """Roll and pitch (rad) of the gravity direction seen by an accelerometer at rest."""
    fx, fy, fz = (float(v) for v in accel_m_s2)
    return math.atan2(fy, fz), math.atan2(-fx, math.hypot(fy, fz))


def gravity_dir_body(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """Unit specific-force direction at rest in the body frame for a given roll and pitch."""
    cp = math.cos(pitch_rad)
    return np.array([-math.sin(pitch_rad), cp * math.sin(roll_rad), cp * math.cos(roll_rad)])


def gravity_dir_body_batch(roll_rad: np.ndarray, pitch_rad: np.ndarray) -> np.ndarray:
    """:func:`gravity_dir_body` of arrays of roll and pitch: (N, 3)."""
    r = np.asarray(roll_rad, dtype=float)
    p = np.asarray(pitch_rad, dtype=float)
    cp = np.cos(p)
    return np.column_stack([-np.sin(p), cp * np.sin(r), cp * np.cos(r)])


def euler_rates(roll_rad: float, pitch_rad: float, gyro_rad_s: np.ndarray) -> tuple[float, float, float]:
    """Z-Y-X Euler angle rates (roll_dot, pitch_dot, yaw_dot) from body rates.

    Valid at any yaw rate (headland turns); singular only at pitch = +-90 deg.
    """
    p, q, r = (float(v) for v in gyro_rad_s)
    sr, cr = math.sin(roll_rad), math.cos(roll_rad)
    cp = math.cos(pitch_rad)
    tp = math.tan(pitch_rad)
    roll_dot = p + (q * sr + r * cr) * tp
    pitch_dot = q * cr - r * sr
    yaw_dot = (q * sr + r * cr) / cp
    return roll_dot, pitch_dot, yaw_dot


def tilt_error_rad(roll_true_rad: float, pitch_true_rad: float, roll_est_rad: float, pitch_est_rad: float) -> float:
    """Angle between true and estimated gravity directions (the 'tilt' or inclination error)."""
    a = gravity_dir_body(roll_true_rad, pitch_true_rad)
    b = gravity_dir_body(roll_est_rad, pitch_est_rad)
    return math.atan2(float(np.linalg.norm(np.cross(a, b))), float(np.dot(a, b)))


def wrap_angle_rad(angle_rad: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    return math.atan2(math.sin(angle_rad), math.cos(angle_rad))


def quat_xyzw_from_R(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), the ROS field order, of a rotation matrix."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    return q / np.linalg.norm(q)


def R_from_quat_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion in ROS field order (x, y, z, w)."""
    x, y, z, w = (float(v) for v in q_xyzw)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
