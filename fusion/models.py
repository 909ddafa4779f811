"""Measurement models of the attitude EKF: pure functions returning ``(innovation, H)``.

State vector (indices below): ``x = [roll, pitch, b_x, b_y, b_z, c, c_p, v_y, b_ay]``

* ``roll``, ``pitch`` (rad): the *instantaneous* attitude of base_link (with vibration), Z-Y-X Euler angles
  of :mod:`fusion.conventions`; the vibration-free attitude is this minus the band model's vibration angle.
* ``b_x, b_y, b_z`` (rad/s): gyro biases in base_link.
* ``c`` (rad): offset of the vision chain, ``vision roll = roll + c``. The chain composes registrations along
  keyframes, starting from the fused attitude at its first frame, so its error is a fixed tilt of its level
  in the WORLD frame (a small rotation vector ``eps``) that jumps at keyframe changes: ``c`` is a random walk
  that moves only at keyframe changes. In body axes the roll error is ``c = eps . x_body`` (the horizontal
  forward axis), so it is constant on a straight run but rotates with the heading ``psi`` through a turn:
  ``dc/dpsi = c_p`` (:func:`fusion.ekf.transition` rotates ``(c, c_p)`` by each step's heading increment).
  Without ``c`` the filter would either trust the chain's absolute value (and inherit its drift) or treat
  every frame as independent (and throw away the within-keyframe precision that is the point of the method).
* ``c_p`` (rad): the same tilt seen by the chain's pitch, ``vision pitch = pitch + c_p``, ``c_p = eps .
  y_body`` (``dc_p/dpsi = -c``): through a 90 deg turn the roll error becomes a pitch error and back, so
  ``c_p`` is needed for ``c`` even when the chain's pitch is not fused (``vision.use_pitch``). Pitch also
  matters for roll directly: in a headland turn the yaw rate couples a pitch error into the roll rate
  (``r tan(pitch)``).
* ``v_y`` (m/s): lateral velocity of base_link in its body frame, integrated from the specific force while odometry
  gives the speed, and measured as zero (non-holonomic constraint, :class:`fusion.config.NhcUpdate`): the
  accelerometer's roll information without the window mean's vibration error (see :func:`fusion.ekf.transition`).
  Without odometry it is held at zero, uncorrelated (inactive).
* ``b_ay`` (m/s^2): the accelerometer's bias along body y (after any calibrated bias was subtracted), in the
  lateral velocity's propagation. On a straight drive it is indistinguishable from roll (``b_ay / g`` rad), so it
  keeps the roll sigma honest; through a turn the vision chain's world-fixed level error and this body-fixed bias
  separate, and the turn calibrates it. A random constant with a small random walk; it enters nothing while the
  constraint is inactive (the window path does not model it).
"""

from __future__ import annotations

import math

import numpy as np

from fusion.conventions import roll_pitch_from_accel, wrap_angle_rad

ROLL, PITCH, BX, BY, BZ, C, CP, VY, BAY = range(9)
N_STATE = 9
STATE_NAMES = ("roll_rad", "pitch_rad", "bias_x_rad_s", "bias_y_rad_s", "bias_z_rad_s", "vision_offset_rad",
               "vision_pitch_offset_rad", "lateral_velocity_m_s", "accel_bias_y_m_s2")

_H_ACCEL = np.zeros((2, N_STATE))
_H_ACCEL[0, ROLL] = 1.0
_H_ACCEL[1, PITCH] = 1.0
_H_ACCEL.setflags(write=False)

_H_VISION = np.zeros((1, N_STATE))
_H_VISION[0, ROLL] = 1.0
_H_VISION[0, C] = 1.0
_H_VISION.setflags(write=False)

_H_VISION_PITCH = np.zeros((1, N_STATE))
_H_VISION_PITCH[0, PITCH] = 1.0
_H_VISION_PITCH[0, CP] = 1.0
_H_VISION_PITCH.setflags(write=False)

_H_ACCEL_PITCH = np.zeros((1, N_STATE))
_H_ACCEL_PITCH[0, PITCH] = 1.0
_H_ACCEL_PITCH.setflags(write=False)

_H_NHC = np.zeros((1, N_STATE))
_H_NHC[0, VY] = 1.0
_H_NHC.setflags(write=False)

_H_ZERO_RATE = np.zeros((3, N_STATE))
_H_ZERO_RATE[0, BX] = _H_ZERO_RATE[1, BY] = _H_ZERO_RATE[2, BZ] = 1.0
_H_ZERO_RATE.setflags(write=False)


def h_accel(x: np.ndarray) -> np.ndarray:
    """Predicted (roll, pitch) of the gravity direction, rad."""
    return np.array([x[ROLL], x[PITCH]])


def accel_tilt(x: np.ndarray, f_body_m_s2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Accelerometer tilt: the roll and pitch of the (compensated) mean specific force against the state.

    Innovation is wrapped to (-pi, pi]; ``H`` is (2, N_STATE).
    """
    roll_m, pitch_m = roll_pitch_from_accel(f_body_m_s2)
    innov = np.array([wrap_angle_rad(roll_m - x[ROLL]), wrap_angle_rad(pitch_m - x[PITCH])])
    return innov, _H_ACCEL


def accel_pitch(x: np.ndarray, f_body_m_s2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The pitch of :func:`accel_tilt` alone (its roll is the constraint's while :func:`nhc` is active);
    innovation (1,), ``H`` (1, N_STATE)."""
    _, pitch_m = roll_pitch_from_accel(f_body_m_s2)
    return np.array([wrap_angle_rad(pitch_m - x[PITCH])]), _H_ACCEL_PITCH


def nhc(x: np.ndarray, v_y_meas_m_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Non-holonomic constraint: base_link's lateral velocity ``v_y`` is measured (as zero); innovation (1,),
    ``H`` (1, N_STATE)."""
    return np.array([v_y_meas_m_s - x[VY]]), _H_NHC


def lever_arm_accel_m_s2(alpha_rad_s2: tuple[float, float, float], omega_rad_s: tuple[float, float, float],
                         r_m: tuple[float, float, float]) -> tuple[float, float, float]:
    """Acceleration of a point at ``r_m`` from the body origin due to the body's rotation alone,
    ``alpha x r + omega x (omega x r)`` (body frame, m/s^2): what an IMU mounted at ``r_m`` measures on top of the
    origin's specific force. Plain floats (called at the accelerometer rate; ``np.cross`` of 3-vectors costs ~20x
    the arithmetic)."""
    ax, ay, az = alpha_rad_s2
    ox, oy, oz = omega_rad_s
    rx, ry, rz = r_m
    od = ox * rx + oy * ry + oz * rz  # omega x (omega x r) = omega (omega . r) - r |omega|^2
    o2 = ox * ox + oy * oy + oz * oz
    return (ay * rz - az * ry + ox * od - rx * o2,
            az * rx - ax * rz + oy * od - ry * o2,
            ax * ry - ay * rx + oz * od - rz * o2)


def tilt_jacobian(f_body_m_s2: tuple[float, float, float]) -> tuple[tuple[float, float, float],
                                                                       tuple[float, float, float]]:
    """Rows ``d roll / d f`` and ``d pitch / d f`` of :func:`fusion.conventions.roll_pitch_from_accel`, 1/(m/s^2)."""
    fx, fy, fz = f_body_m_s2
    h2 = max(fy * fy + fz * fz, 1e-12)
    h = math.sqrt(h2)
    n2 = fx * fx + h2
    return (0.0, fz / h2, -fy / h2), (-h / n2, fx * fy / (h * n2), fx * fz / (h * n2))


def accel_tilt_lowpassed(x: np.ndarray, f_body_m_s2: np.ndarray, J_bias: np.ndarray,
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Tilt of the gyro-propagated low-passed specific force against the state.

    The low-passed vector was rotated with the estimated gyro bias, so its tilt depends on the true bias:
    ``z = (roll, pitch) + J_bias (b - b_hat)`` with ``J_bias`` (2, 3) the tilt's sensitivity to the bias that
    propagated it (see the estimator). At the linearisation point ``b = b_hat`` the innovation is that of
    :func:`accel_tilt`; ``H`` (2, N_STATE) has ``J_bias`` in the bias columns (the bias is observable through it
    without a lag of the low-pass's time constant).
    """
    innov, _ = accel_tilt(x, f_body_m_s2)
    H = np.zeros((2, N_STATE))
    H[0, ROLL] = 1.0
    H[1, PITCH] = 1.0
    H[:, BX:BZ + 1] = J_bias
    return innov, H


def h_vision(x: np.ndarray) -> np.ndarray:
    """Predicted vision-chain roll ``roll + c``, rad."""
    return np.array([x[ROLL] + x[C]])


def vision_roll(x: np.ndarray, roll_meas_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Vision chain roll: ``z = roll + c``; innovation (1,), ``H`` (1, N_STATE)."""
    return np.array([wrap_angle_rad(roll_meas_rad - x[ROLL] - x[C])]), _H_VISION


def vision_pitch(x: np.ndarray, pitch_meas_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Vision chain pitch: ``z = pitch + c_p``; innovation (1,), ``H`` (1, N_STATE)."""
    return np.array([wrap_angle_rad(pitch_meas_rad - x[PITCH] - x[CP])]), _H_VISION_PITCH


def h_zero_rate(x: np.ndarray) -> np.ndarray:
    """Predicted mean gyro reading at standstill (the biases), rad/s."""
    return np.array([x[BX], x[BY], x[BZ]])


def zero_rate(x: np.ndarray, gyro_mean_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Zero-rate update at standstill: the mean body rate is the bias; innovation (3,), ``H`` (3, N_STATE)."""
    g = np.asarray(gyro_mean_rad_s, dtype=float)
    return g - h_zero_rate(x), _H_ZERO_RATE


def chi2_nis(innov: np.ndarray, S: np.ndarray) -> float:
    """Normalised innovation squared ``y^T S^-1 y``."""
    y = np.asarray(innov, dtype=float)
    if y.size == 1:
        return float(y[0] * y[0] / S.reshape(-1)[0])
    return float(y @ np.linalg.solve(S, y))


def is_finite(*values: float) -> bool:
    """True when every value is finite."""
    return all(math.isfinite(v) for v in values)
