"""Value types shared by the estimator and its producers (frozen, units in names, times in ns)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _readonly(a: object, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.array(a, dtype=float).reshape(shape)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One MEMS IMU sample in the IMU's own frame (as recorded).

    ``t_ns``: sensor stamp; ``gyro_rad_s``: angular rate (3,); ``accel_m_s2``: specific force (3,).
    """

    t_ns: int
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "gyro_rad_s", _readonly(self.gyro_rad_s, (3,)))
        object.__setattr__(self, "accel_m_s2", _readonly(self.accel_m_s2, (3,)))


@dataclass(frozen=True, slots=True)
class RollMeasurement:
    """A registration roll measurement produced by ``vision`` and consumed by ``fusion``.

    ``t_ns`` is the capture time of the frame (its sensor stamp), not the time the result became
    available. ``roll_rad``/``pitch_rad``/``yaw_rad`` are the body attitude obtained by composing the
    registration rotations along the keyframe chain from the first frame (the paper's delta_i); they
    drift only when the keyframe changes. ``delta_*_rad`` are the rotation between the current
    keyframe and this frame. ``var_rad2`` is the variance of ``roll_rad`` against the current keyframe
    (the within-keyframe error); keyframe changes are modelled by the estimator. ``matches``, ``inliers`` and
    ``reprojection_rms_px`` are those of the images the tracker registered (px of its downsampled frames,
    ``vision.config.TrackerConfig.downsample``).
    A failed registration has ``ok=False``, NaN angles and a ``reason``.
    """

    t_ns: int
    ok: bool
    roll_rad: float = math.nan
    pitch_rad: float = math.nan
    yaw_rad: float = math.nan
    delta_roll_rad: float = math.nan
    delta_pitch_rad: float = math.nan
    delta_yaw_rad: float = math.nan
    var_rad2: float = math.nan
    keyframe_id: int = 0
    keyframe_t_ns: int = 0
    matches: int = 0
    inliers: int = 0
    reprojection_rms_px: float = math.nan
    keyframe_age_s: float = 0.0
    method: str = ""
    reason: str = ""
    extra: dict[str, float] = field(default_factory=dict)
