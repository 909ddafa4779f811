"""Typed samples decoded from ROS 2 messages (frozen dataclasses; times in integer ns, SI units)."""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from fusion.types import ImuSample
from logs.contract import (
    TYPE_CAMERA_INFO,
    TYPE_COMPRESSED_IMAGE,
    TYPE_IMAGE,
    TYPE_IMU,
    TYPE_ODOMETRY,
    TYPE_TF,
    TYPE_VECTOR3_STAMPED,
    stamp_to_ns,
)
from logs.errors import LogWarning


@dataclass(frozen=True, slots=True)
class ImageFrame:
    """A camera frame, still encoded: ``format`` is the CompressedImage format (e.g. ``jpeg``) or, for a
    raw ``sensor_msgs/Image``, ``raw`` with ``encoding``/``width``/``height``/``step`` set."""

    t_ns: int
    frame_id: str
    format: str
    data: bytes
    encoding: str = ""
    width: int = 0
    height: int = 0
    step: int = 0


@dataclass(frozen=True, slots=True)
class CameraInfo:
    """Pinhole intrinsics ``K`` (3x3, px), distortion ``D`` and image size."""

    t_ns: int
    frame_id: str
    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    distortion_model: str


@dataclass(frozen=True, slots=True)
class Transform:
    """A static transform ``parent -> child``: ``translation_m`` and ``quat_xyzw`` of child in parent."""

    parent: str
    child: str
    translation_m: np.ndarray
    quat_xyzw: np.ndarray


@dataclass(frozen=True, slots=True)
class Vector3Sample:
    """``geometry_msgs/Vector3Stamped`` (truth: x = roll rad, y = pitch rad, NaN when not measured)."""

    t_ns: int
    frame_id: str
    x: float
    y: float
    z: float


@dataclass(frozen=True, slots=True)
class OdometrySample:
    """Forward speed and yaw rate from ``nav_msgs/Odometry`` (body-frame twist)."""

    t_ns: int
    speed_m_s: float
    yaw_rate_rad_s: float


@dataclass(frozen=True, slots=True)
class LogRecord:
    """One decoded message: ``t_ns`` is the sensor stamp (header.stamp; log time when there is no
    header), ``log_time_ns`` the MCAP receive time, ``value`` a typed sample or the decoded message."""

    t_ns: int
    log_time_ns: int
    topic: str
    type_name: str
    value: Any


def _vec3(v: Any) -> np.ndarray:
    return np.array([float(v.x), float(v.y), float(v.z)])


def _header_ns(msg: Any, fallback_ns: int) -> int:
    h = getattr(msg, "header", None)
    if h is None:
        return fallback_ns
    return stamp_to_ns(h.stamp)


def normalize_type(type_name: str) -> str:
    """``pkg/Type`` -> ``pkg/msg/Type`` (rosbag2 sometimes writes the short form)."""
    parts = type_name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return type_name


MAX_MOUNT_TRANSLATION_M = 1e4
"""A /tf_static translation beyond this is refused as corrupt (it overflowed the lever-arm terms)."""


def to_typed(type_name: str, msg: Any, log_time_ns: int) -> tuple[int, Any]:
    """Convert a decoded ROS 2 message to ``(t_ns, typed value)``; unknown types pass through."""
    t = normalize_type(type_name)
    t_ns = _header_ns(msg, log_time_ns)
    if t == TYPE_IMU:
        return t_ns, ImuSample(t_ns, _vec3(msg.angular_velocity), _vec3(msg.linear_acceleration))
    if t == TYPE_COMPRESSED_IMAGE:
        return t_ns, ImageFrame(t_ns, msg.header.frame_id, str(msg.format), bytes(msg.data))
    if t == TYPE_IMAGE:
        return t_ns, ImageFrame(
            t_ns, msg.header.frame_id, "raw", bytes(msg.data), str(msg.encoding), int(msg.width),
            int(msg.height), int(msg.step),
        )
    if t == TYPE_CAMERA_INFO:
        K = np.array(msg.k, dtype=float).reshape(3, 3)
        D = np.array(msg.d, dtype=float)
        return t_ns, CameraInfo(t_ns, msg.header.frame_id, int(msg.width), int(msg.height), K, D,
                                str(msg.distortion_model))
    if t == TYPE_TF:
        out = []
        for tr in msg.transforms:
            q = tr.transform.rotation
            quat = np.array([q.x, q.y, q.z, q.w], dtype=float)
            p = _vec3(tr.transform.translation)
            n = float(np.linalg.norm(quat)) if np.all(np.isfinite(quat)) else math.nan
            # a NaN or zero quaternion is no rotation: that transform is dropped with a warning (the others of the
            # message are kept, as tf2 does) rather than a NaN mount reaching the estimator
            # (a non-unit quaternion is normalised where it is used; a sensor 10 km from base_link is a corrupt value)
            if not (n > 1e-9 and np.all(np.abs(p) <= MAX_MOUNT_TRANSLATION_M)):
                warnings.warn(f"transform {tr.header.frame_id} -> {tr.child_frame_id} at log time "
                              f"{log_time_ns / 1e9:.3f} s dropped: rotation {quat.tolist()}, translation {p.tolist()} "
                              f"is not a finite non-zero quaternion and a translation within "
                              f"{MAX_MOUNT_TRANSLATION_M:g} m", LogWarning, stacklevel=2)
                continue
            out.append(Transform(tr.header.frame_id, tr.child_frame_id, p, quat))
        return (stamp_to_ns(msg.transforms[0].header.stamp) if msg.transforms else log_time_ns), out
    if t == TYPE_VECTOR3_STAMPED:
        v = msg.vector
        return t_ns, Vector3Sample(t_ns, msg.header.frame_id, float(v.x), float(v.y), float(v.z))
    if t == TYPE_ODOMETRY:
        tw = msg.twist.twist
        return t_ns, OdometrySample(t_ns, float(tw.linear.x), float(tw.angular.z))
    return t_ns, msg


def is_finite_imu(s: ImuSample) -> bool:
    """True when every IMU component is finite."""
    return bool(np.all(np.isfinite(s.gyro_rad_s)) and np.all(np.isfinite(s.accel_m_s2)))


def nan_or(x: float, default: float) -> float:
    return default if not math.isfinite(x) else x
