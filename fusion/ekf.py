"""Pure EKF steps of the attitude filter (state layout in :mod:`fusion.models`) and the vibration band model.

* :func:`transition` / :func:`predict`: gyro-driven propagation as a rotation: the body-frame up direction
  is rotated by the step's rotation vector (exact for any rate and attitude: headland turns, a handheld IMU
  tumbling through pitch +-90 deg) and roll/pitch are read back; to first order this is the Z-Y-X Euler
  kinematics of :func:`fusion.conventions.euler_rates`; the vision chain offsets rotate with the heading
  (a world-fixed level error seen in body axes). The per-step work (transition, covariance
  prediction, the accelerometer's roll/pitch update) is written as scalar kernels compiled by numba
  (:func:`compiled`; at 50 Hz small numpy calls cost more than their arithmetic). The gyro is a *control
  input*; its white noise and the bias random walk are the process noise.
* :func:`update`: Kalman update in Joseph form, symmetrised, with the normalised innovation squared (NIS);
  never raises: an innovation covariance that is not positive definite returns the prior and NIS NaN.
  :func:`repair_covariance` floors eigenvalues.
* :class:`BandModel`: the linear vibration model (vehicle's own rate + damped oscillators), its discrete
  matrices and steady-state gain (``scipy.linalg.solve_discrete_are``), used causally by the estimator and
  by the RTS smoother.

The hand-written core is tested against filterpy 2.0.0's ``KalmanFilter`` (same numbers); filterpy is not
used at run time because (1) its ``update`` with a 1-D ``z`` silently turns the state into a matrix and
(2) its ``rts_smoother`` rebuilds predictions as ``F @ x`` and so ignores the gyro control input.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from fusion.config import EstimatorConfig, Vibration
from fusion.conventions import GRAVITY_M_S2
from fusion.models import BAY, BX, BY, BZ, CP, N_STATE, PITCH, ROLL, VY, C

MAX_PITCH_RAD = math.radians(85.0)
"""The process noise's ``tan(pitch)`` and the roll row of the Jacobian are evaluated at most this far from
level (both are singular at 90 deg, where roll is undefined); the mean propagation itself is exact."""
_ZEROS = np.zeros((N_STATE, N_STATE))
_H_MIN = math.cos(MAX_PITCH_RAD)
_Q_CACHE: tuple[object, float, float, float, float, float, float] = (None, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
"""(config, gyro + attitude noise density^2, bias random-walk density^2, scale noise density^2, lateral velocity
noise density^2, lateral velocity variance while inactive, accelerometer y-bias random walk density^2) of the last
:func:`_predict_step` call."""
_G = GRAVITY_M_S2
JIT: bool | None = None
"""Whether the per-step kernels (:func:`compiled`) are compiled by numba: ``None`` until
:func:`compile_kernels` ran (at the first kernel call), then False when numba is missing or
``NUMBA_DISABLE_JIT=1``."""
_KERNELS: list[tuple[dict[str, Any], str, Callable[..., Any]]] = []
_numba: Any = None  # the numba module once compile_kernels() imported it


class _Deferred:
    """A kernel's stand-in until the first call of any kernel compiles them all (:func:`compile_kernels`):
    numba is imported only then, so importing fusion (every ``fieldroll`` command) does not pay for it."""

    __slots__ = ("namespace", "name", "py_func")

    def __init__(self, namespace: dict[str, Any], name: str, fn: Callable[..., Any]) -> None:
        self.namespace, self.name, self.py_func = namespace, name, fn

    def __call__(self, *args: Any) -> Any:
        compile_kernels()
        return self.namespace[self.name](*args)


def compiled(fn: Callable[..., Any], *, namespace: dict[str, Any] | None = None, name: str | None = None) -> Any:
    """Register ``fn`` as a kernel: the module-level name ``name`` (default ``fn.__name__``) in ``namespace``
    (default ``fn``'s module) becomes ``numba.njit(cache=True)(fn)`` at :func:`compile_kernels`, or stays
    ``fn`` itself without numba: one source for both (the uncompiled function, ``.py_func``, is the reference
    the tests compare the compiled one with). Kernels take float64 arrays and floats and return new arrays
    (the estimator's output kernel also steps the band-model state in place). The machine code is cached
    next to the source (``__pycache__``), so a fresh checkout compiles once (a few seconds) and later
    processes load it (a few tenths of a second with numba's import, at the first filter step). numba's cache
    is invalidated by changes to the kernel's own source file only, not by changes to what it took from other
    modules at compile time (the state indices of :mod:`fusion.models`,
    :func:`fusion.conventions.wrap_angle_rad`): ``tests/test_fusion_throughput.py`` compares every compiled
    kernel with its source and fails on such a stale cache (delete ``fusion/__pycache__/*.nb*`` then)."""
    ns = fn.__globals__ if namespace is None else namespace
    nm = fn.__name__ if name is None else name
    _KERNELS.append((ns, nm, fn))
    if JIT is not None:  # registered after the others were compiled (a module imported later)
        _bind(ns, nm, fn)
        return ns[nm]
    return _Deferred(ns, nm, fn)


def _bind(namespace: dict[str, Any], name: str, fn: Callable[..., Any]) -> None:
    namespace[name] = _numba.njit(cache=True)(fn) if _numba is not None else fn


def compile_kernels() -> bool:
    """Import numba and bind every registered kernel to its compiled form (compiled lazily by numba at its
    first call, or loaded from the cache); idempotent. Returns :data:`JIT`. Without numba the kernels stay
    plain Python (same numbers, about 40,000 instead of more than 200,000 IMU samples/s) and a
    ``RuntimeWarning`` says so."""
    global JIT, _numba
    if JIT is not None:
        return JIT
    numba: Any  # the module, or None without it (numba ships no type information)
    try:
        import numba
    except ImportError:
        warnings.warn("numba is not installed: fusion's per-step kernels run as plain Python (about 40,000 "
                      "instead of more than 200,000 IMU samples/s)", RuntimeWarning, stacklevel=2)
        numba = None
    _numba = numba
    JIT = numba is not None and not numba.config.DISABLE_JIT
    for ns, nm, fn in _KERNELS:
        _bind(ns, nm, fn)
    return JIT


@compiled
def _transition_kernel(x: np.ndarray, gx: float, gy: float, gz: float, dt_s: float, fy: float, u: float,
                       vel: bool) -> tuple[np.ndarray, np.ndarray, float]:
    """Propagated state ``x_next`` (new array), ``F = d x_next / d x`` (the identity but for the roll, pitch,
    c, c_p and v_y rows) and the squared rotation angle of the step (see :func:`transition`; ``fy``, ``u``,
    ``vel``: its ``vel``). Scalar arithmetic (compiled by numba when available)."""
    xn = x.copy()
    roll, pitch = x[ROLL], x[PITCH]
    tx = (gx - x[BX]) * dt_s
    ty = (gy - x[BY]) * dt_s
    tz = (gz - x[BZ]) * dt_s
    a2 = tx * tx + ty * ty + tz * tz
    if a2 < 1e-12:
        c1, c2, d2 = 1.0 - a2 / 6.0, 0.5 - a2 / 24.0, 1.0 / 6.0 - a2 / 120.0
    else:
        a = math.sqrt(a2)
        sa, ca = math.sin(a), math.cos(a)
        c1, c2, d2 = sa / a, (1.0 - ca) / a2, (a - sa) / (a2 * a)
    # M = R_delta^T = I - c1 [t]x + c2 (t t^T - a2 I): the world up direction seen from the rotated body
    e = 1.0 - c2 * a2
    m00, m01, m02 = e + c2 * tx * tx, c2 * tx * ty + c1 * tz, c2 * tx * tz - c1 * ty
    m10, m11, m12 = c2 * ty * tx - c1 * tz, e + c2 * ty * ty, c2 * ty * tz + c1 * tx
    m20, m21, m22 = c2 * tz * tx + c1 * ty, c2 * tz * ty - c1 * tx, e + c2 * tz * tz
    sr, cr = math.sin(roll), math.cos(roll)
    sp, cp = math.sin(pitch), math.cos(pitch)
    u0, u1, u2 = -sp, sr * cp, cr * cp
    ux = m00 * u0 + m01 * u1 + m02 * u2
    uy = m10 * u0 + m11 * u1 + m12 * u2
    uz = m20 * u0 + m21 * u1 + m22 * u2
    h2 = uy * uy + uz * uz
    h = math.sqrt(h2)
    xn[ROLL] = math.atan2(uy, uz)
    xn[PITCH] = math.atan2(-ux, h)
    he = max(h, _H_MIN)
    he2 = he * he
    n2 = ux * ux + h2
    # rows of d(roll, pitch)/d(up) at the new up direction, then times M
    jr1, jr2 = uz / he2, -uy / he2
    jp0, jp1, jp2 = -h / n2, ux * uy / (he * n2), ux * uz / (he * n2)
    ar0, ar1, ar2 = jr1 * m10 + jr2 * m20, jr1 * m11 + jr2 * m21, jr1 * m12 + jr2 * m22
    ap0 = jp0 * m00 + jp1 * m10 + jp2 * m20
    ap1 = jp0 * m01 + jp1 * m11 + jp2 * m21
    ap2 = jp0 * m02 + jp1 * m12 + jp2 * m22
    # d up / d(roll, pitch) of the old up direction
    dr0, dr1, dr2 = 0.0, cr * cp, -sr * cp
    dp0, dp1, dp2 = -cp, -sr * sp, -cr * sp
    F = np.eye(N_STATE)
    F[ROLL, ROLL] = ar0 * dr0 + ar1 * dr1 + ar2 * dr2
    F[ROLL, PITCH] = ar0 * dp0 + ar1 * dp1 + ar2 * dp2
    F[PITCH, ROLL] = ap0 * dr0 + ap1 * dr1 + ap2 * dr2
    F[PITCH, PITCH] = ap0 * dp0 + ap1 * dp1 + ap2 * dp2
    # biases: d up_new / d b = -dt M [u]x Jl(theta), Jl = I + c2 [t]x + d2 (t t^T - a2 I); a^T [u]x = (a x u)^T
    br0, br1, br2 = ar1 * u2 - ar2 * u1, ar2 * u0 - ar0 * u2, ar0 * u1 - ar1 * u0
    bp0, bp1, bp2 = ap1 * u2 - ap2 * u1, ap2 * u0 - ap0 * u2, ap0 * u1 - ap1 * u0
    g = 1.0 - d2 * a2
    l00, l01, l02 = g + d2 * tx * tx, d2 * tx * ty - c2 * tz, d2 * tx * tz + c2 * ty
    l10, l11, l12 = d2 * ty * tx + c2 * tz, g + d2 * ty * ty, d2 * ty * tz - c2 * tx
    l20, l21, l22 = d2 * tz * tx - c2 * ty, d2 * tz * ty + c2 * tx, g + d2 * tz * tz
    k = -dt_s
    F[ROLL, BX] = k * (br0 * l00 + br1 * l10 + br2 * l20)
    F[ROLL, BY] = k * (br0 * l01 + br1 * l11 + br2 * l21)
    F[ROLL, BZ] = k * (br0 * l02 + br1 * l12 + br2 * l22)
    F[PITCH, BX] = k * (bp0 * l00 + bp1 * l10 + bp2 * l20)
    F[PITCH, BY] = k * (bp0 * l01 + bp1 * l11 + bp2 * l21)
    F[PITCH, BZ] = k * (bp0 * l02 + bp1 * l12 + bp2 * l22)
    # chain offsets: a world-fixed tilt of the vision chain's level seen in body axes, rotated by the step's
    # heading increment dpsi (Z-Y-X Euler yaw rate at the step start times dt); F gets the rotation and the
    # derivative of dpsi w.r.t. roll, pitch, b_y, b_z times the rotated offsets (exact for this map)
    pc = max(-MAX_PITCH_RAD, min(MAX_PITCH_RAD, pitch))
    inv_c = 1.0 / math.cos(pc)
    qb, rb = gy - x[BY], gz - x[BZ]
    dpsi = (qb * sr + rb * cr) * inv_c * dt_s
    cs, sn = math.cos(dpsi), math.sin(dpsi)
    c0, cp0 = x[C], x[CP]
    c1n = cs * c0 + sn * cp0
    cp1n = cs * cp0 - sn * c0
    xn[C] = c1n
    xn[CP] = cp1n
    F[C, C] = cs
    F[C, CP] = sn
    F[CP, C] = -sn
    F[CP, CP] = cs
    d_roll = (qb * cr - rb * sr) * inv_c * dt_s
    d_pitch = dpsi * math.tan(pc) if pc == pitch else 0.0  # constant while the pitch is clamped
    d_by = -sr * inv_c * dt_s
    d_bz = -cr * inv_c * dt_s
    F[C, ROLL] = cp1n * d_roll  # d c_new / d dpsi = c_p_new, d c_p_new / d dpsi = -c_new
    F[C, PITCH] = cp1n * d_pitch
    F[C, BY] = cp1n * d_by
    F[C, BZ] = cp1n * d_bz
    F[CP, ROLL] = -c1n * d_roll
    F[CP, PITCH] = -c1n * d_pitch
    F[CP, BY] = -c1n * d_by
    F[CP, BZ] = -c1n * d_bz
    # lateral velocity: explicit Euler step of dv_y/dt = f_y - b_ay - g sin(roll) cos(pitch) - (r - b_z) u at the
    # step's start attitude; inactive: held at zero (row of zeros; its variance is set by the process noise)
    if vel:
        xn[VY] = x[VY] + dt_s * (fy - x[BAY] - _G * sr * cp - (gz - x[BZ]) * u)
        F[VY, ROLL] = -dt_s * _G * cr * cp
        F[VY, PITCH] = dt_s * _G * sr * sp
        F[VY, BZ] = dt_s * u
        F[VY, BAY] = -dt_s
    else:
        xn[VY] = 0.0
        F[VY, VY] = 0.0
    return xn, F, a2


@compiled
def _predict_kernel(x: np.ndarray, P: np.ndarray, gx: float, gy: float, gz: float, dt_s: float, q_att: float,
                    q_bias: float, q_scale: float, fy: float, u: float, vel: bool, q_vel: float, var_v0: float,
                    q_abias: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """One prediction in one call: ``(x_pred, P_pred, F, rate_roll, rate_pitch)``, ``P_pred = F P F^T + Q``
    (:func:`process_noise`, with the densities squared: ``q_att`` gyro + attitude, ``q_bias`` bias random
    walk, ``q_scale`` scale noise, ``q_vel`` lateral velocity, ``q_abias`` accelerometer y-bias random walk;
    ``var_v0`` the lateral velocity's variance while inactive) and the
    step's mean roll/pitch rates ``(x_pred - x) / dt`` (rad/s). ``F`` differs from the identity only in its roll
    and pitch rows (in their first ``BZ + 1`` columns) and in its c, c_p and v_y rows (the chain-offset
    rotation, the velocity integration), so ``F P F^T`` is written out for those rows (the same sums as the
    matrix product)."""
    xn, F, rot2 = _transition_kernel(x, gx, gy, gz, dt_s, fy, u, vel)
    nb = BZ + 1
    FP = P.copy()  # F P: rows other than roll, pitch, c, c_p, v_y are those of P
    for i in (ROLL, PITCH):
        for j in range(N_STATE):
            s = 0.0
            for m in range(nb):
                s += F[i, m] * P[m, j]
            FP[i, j] = s
    for i in (C, CP, VY):
        for j in range(N_STATE):
            s = 0.0
            for m in range(N_STATE):
                s += F[i, m] * P[m, j]
            FP[i, j] = s
    Pn = FP.copy()  # (F P) F^T: columns other than roll, pitch, c, c_p, v_y are those of F P
    for i in range(N_STATE):
        for j in (ROLL, PITCH):
            s = 0.0
            for m in range(nb):
                s += FP[i, m] * F[j, m]
            Pn[i, j] = s
        for j in (C, CP, VY):
            s = 0.0
            for m in range(N_STATE):
                s += FP[i, m] * F[j, m]
            Pn[i, j] = s
    # Q is diagonal (see process_noise): added in place
    pc = max(-MAX_PITCH_RAD, min(MAX_PITCH_RAD, x[PITCH]))
    tp = math.tan(pc)
    n2 = q_att * dt_s + q_scale * rot2 / dt_s  # rot2 = |omega dt|^2
    b2 = q_bias * dt_s
    Pn[ROLL, ROLL] += n2 * (1.0 + tp * tp)
    Pn[PITCH, PITCH] += n2
    Pn[BX, BX] += b2
    Pn[BY, BY] += b2
    Pn[BZ, BZ] += b2
    Pn[VY, VY] += q_vel * dt_s if vel else var_v0
    Pn[BAY, BAY] += q_abias * dt_s
    return xn, Pn, F, (xn[ROLL] - x[ROLL]) / dt_s, (xn[PITCH] - x[PITCH]) / dt_s


def transition(x: np.ndarray, gyro_rad_s: tuple[float, float, float], dt_s: float,
               vel: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Propagate the state mean by one step of mean body rate ``gyro_rad_s`` over ``dt_s``.

    The attitude is propagated as a rotation, not by integrating Euler rates: the body-frame up direction
    ``u = gravity_dir_body(roll, pitch)`` is rotated by the step's rotation ``exp(-[omega dt]x)`` (exact for a
    constant rate over the step, any rate, any attitude) and roll/pitch are read back from it. Pitch therefore
    stays in [-90, 90] deg and nothing diverges at pitch +-90 deg (roll is ill-defined there; its Jacobian
    row is bounded by flooring ``hypot(u_y, u_z)`` at ``cos(MAX_PITCH_RAD)``). To first order in ``dt`` this
    is the Z-Y-X Euler kinematics of :func:`fusion.conventions.euler_rates`.

    The vision chain offsets ``(c, c_p)`` are a world-fixed tilt of the chain's level seen in body axes
    (:mod:`fusion.models`), so they rotate with the heading: ``[c, c_p] <- [[cos d, sin d], [-sin d, cos d]]
    [c, c_p]`` with the step's heading increment ``d = ((q - b_y) sin roll + (r - b_z) cos roll) / cos pitch
    * dt`` (the Euler yaw rate at the step start; ``cos pitch`` evaluated at most ``MAX_PITCH_RAD`` from level).
    The biases are constant.

    The lateral velocity ``v_y`` of base_link (:class:`fusion.config.NhcUpdate`): with ``vel = (f_y, u)`` (the
    step's mean lateral specific force, lever-arm compensated to base_link, m/s^2, and the odometry speed, m/s) it
    takes one explicit Euler step of ``dv_y/dt = f_y - b_ay - g sin(roll) cos(pitch) - (r - b_z) u`` (gravity at
    the step's start attitude; ``omega x v`` with ``v = (u, v_y, 0)``; ``b_ay`` the accelerometer y-bias state,
    constant); with ``vel = None`` (inactive) it is 0.

    Returns ``(x_next, F)`` with ``F = d x_next / d x`` (exact analytic Jacobian of this map, including the
    derivative of ``d`` w.r.t. roll, pitch and the biases times the offsets).
    """
    fy, u = (0.0, 0.0) if vel is None else (float(vel[0]), float(vel[1]))
    xn, F, _ = _transition_kernel(np.ascontiguousarray(x, dtype=float), float(gyro_rad_s[0]), float(gyro_rad_s[1]),
                                  float(gyro_rad_s[2]), float(dt_s), fy, u, vel is not None)
    return xn, F


def process_noise(x: np.ndarray, dt_s: float, cfg: EstimatorConfig,
                  gyro_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0), active: bool = False) -> np.ndarray:
    """Discrete process noise of one step: gyro white noise mapped through the Euler kinematics
    (``M M^T = diag(1 + tan^2 pitch, 1)``), extra attitude noise, the rate-proportional scale noise (at the
    step's bias-corrected rate ``gyro_rad_s - b``), gyro bias random walk; the lateral velocity's accelerometer
    noise while ``active`` (the constraint), else its variance while inactive."""
    pc = max(-MAX_PITCH_RAD, min(MAX_PITCH_RAD, float(x[PITCH])))
    tp = math.tan(pc)
    w2 = sum((float(g) - float(b)) ** 2 for g, b in zip(gyro_rad_s, x[BX:BZ + 1], strict=True))
    n2 = cfg.imu.gyro_noise_rad_s_rthz**2 + cfg.attitude_process_rad_s_rthz**2 + cfg.imu.gyro_scale_noise_rthz**2 * w2
    b2 = cfg.imu.gyro_bias_rw_rad_s2_rthz**2 * dt_s
    Q = _ZEROS.copy()
    Q[ROLL, ROLL] = n2 * dt_s * (1.0 + tp * tp)
    Q[PITCH, PITCH] = n2 * dt_s
    Q[BX, BX] = Q[BY, BY] = Q[BZ, BZ] = b2
    Q[VY, VY] = cfg.nhc.accel_noise_m_s2_rthz**2 * dt_s if active else cfg.nhc.velocity_sigma0_m_s**2
    Q[BAY, BAY] = cfg.nhc.accel_bias_rw_m_s2_rts**2 * dt_s
    return Q


def predict(x: np.ndarray, P: np.ndarray, gyro_rad_s: tuple[float, float, float], dt_s: float,
            cfg: EstimatorConfig, vel: tuple[float, float] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One EKF prediction: ``(x_pred, P_pred, F)``, ``P_pred = F P F^T + process_noise(...)`` (``vel``: see
    :func:`transition`)."""
    v = None if vel is None else (float(vel[0]), float(vel[1]))
    xn, Pn, F, _, _ = _predict_step(np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(P, dtype=float),
                                    (float(gyro_rad_s[0]), float(gyro_rad_s[1]), float(gyro_rad_s[2])),
                                    float(dt_s), cfg, v)
    return xn, Pn, F


def _predict_step(x: np.ndarray, P: np.ndarray, gyro_rad_s: tuple[float, float, float], dt_s: float,
                  cfg: EstimatorConfig, vel: tuple[float, float] | None = None,
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """The estimator's prediction: :func:`_predict_kernel` with the configuration's noise densities (cached);
    ``x``/``P`` float64 arrays, gyro and ``dt_s`` floats, ``vel`` None or ``(f_y, u)`` floats. Returns ``(x_pred,
    P_pred, F, rate_roll_rad_s, rate_pitch_rad_s)``."""
    global _Q_CACHE
    q = _Q_CACHE
    if q[0] is not cfg:
        q = _Q_CACHE = (cfg, cfg.imu.gyro_noise_rad_s_rthz**2 + cfg.attitude_process_rad_s_rthz**2,
                        cfg.imu.gyro_bias_rw_rad_s2_rthz**2, cfg.imu.gyro_scale_noise_rthz**2,
                        cfg.nhc.accel_noise_m_s2_rthz**2, cfg.nhc.velocity_sigma0_m_s**2,
                        cfg.nhc.accel_bias_rw_m_s2_rts**2)
    fy, u = (0.0, 0.0) if vel is None else vel
    return _predict_kernel(x, P, gyro_rad_s[0], gyro_rad_s[1], gyro_rad_s[2], dt_s, q[1], q[2], q[3], fy, u,
                           vel is not None, q[4], q[5], q[6])


def update(x: np.ndarray, P: np.ndarray, innov: np.ndarray, H: np.ndarray, R: np.ndarray,
           ) -> tuple[np.ndarray, np.ndarray, float]:
    """Kalman update with innovation ``innov`` (m,), Jacobian ``H`` (m, n), noise ``R`` (m, m).

    Joseph form ``P+ = (I-KH) P (I-KH)^T + K R K^T``, symmetrised. Returns ``(x+, P+, NIS)``.
    Never raises on bad numbers: when the innovation covariance is not finite and positive definite, or the
    result is not finite, the update is not applied and ``(x, P, nan)`` is returned (callers count it).
    """
    y = np.asarray(innov, dtype=float).reshape(-1)
    Hm = np.asarray(H, dtype=float).reshape(y.size, -1)
    Rm = np.asarray(R, dtype=float).reshape(y.size, y.size)
    PHt = P @ Hm.T
    S = Hm @ PHt + Rm
    try:
        L = np.linalg.cholesky(S)  # raises unless S is (numerically) positive definite; NaN also fails below
        Sinv = np.linalg.inv(S)
    except np.linalg.LinAlgError:
        return x, P, math.nan
    if not math.isfinite(float(L.sum()) + float(Sinv.sum()) + float(y.sum())):
        return x, P, math.nan
    K = PHt @ Sinv
    xn = x + K @ y
    IKH = np.eye(P.shape[0]) - K @ Hm
    Pn = IKH @ P @ IKH.T + K @ Rm @ K.T
    Pn = 0.5 * (Pn + Pn.T)
    if not math.isfinite(float(xn.sum()) + float(Pn.sum())):
        return x, P, math.nan
    return xn, Pn, float(y @ Sinv @ y)


@compiled
def _symmetrised_finite(xn: np.ndarray, Pn: np.ndarray) -> bool:
    """The written-out updates' last step: ``Pn`` made exactly symmetric in place (mean of each off-diagonal pair);
    True when ``xn`` and ``Pn`` are all finite."""
    n = Pn.shape[0]
    total = 0.0
    for i in range(n):
        total += xn[i]
        for j in range(i):
            v = 0.5 * (Pn[i, j] + Pn[j, i])
            Pn[i, j] = v
            Pn[j, i] = v
            total += v
        total += Pn[i, i]
    return math.isfinite(total)


@compiled
def _update_roll_pitch(x: np.ndarray, P: np.ndarray, y0: float, y1: float, var_rad2: float,
                       ) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`update` for ``H`` selecting (roll, pitch) (:func:`fusion.models.accel_tilt`) and ``R = var I``:
    the same Joseph-form update with the 2x2 innovation covariance inverted in plain floats and the products
    written out for that ``H`` (a compiled kernel; equal to :func:`update` up to rounding order). Same
    contract: ``(x, P, nan)`` (the same objects) when ``S`` is not positive definite or anything is not
    finite."""
    p00, p01, p10, p11 = P[0, 0], P[0, 1], P[1, 0], P[1, 1]
    s00, s01, s10, s11 = p00 + var_rad2, p01, p10, p11 + var_rad2
    det = s00 * s11 - s01 * s10
    if not (s00 > 0.0 and det > 0.0 and math.isfinite(det + y0 + y1)):
        return x, P, math.nan
    i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
    n = P.shape[0]
    K = np.empty((n, 2))  # P H^T S^-1
    xn = np.empty(n)
    for i in range(n):
        K[i, 0] = P[i, 0] * i00 + P[i, 1] * i10
        K[i, 1] = P[i, 0] * i01 + P[i, 1] * i11
        xn[i] = x[i] + (K[i, 0] * y0 + K[i, 1] * y1)
    A = np.empty((n, n))  # (I - K H) P
    for i in range(n):
        for j in range(n):
            A[i, j] = P[i, j] - (K[i, 0] * P[0, j] + K[i, 1] * P[1, j])
    Pn = np.empty((n, n))  # A (I - K H)^T + K R K^T
    for i in range(n):
        for j in range(n):
            Pn[i, j] = (A[i, j] - (A[i, 0] * K[j, 0] + A[i, 1] * K[j, 1])
                        + (K[i, 0] * var_rad2 * K[j, 0] + K[i, 1] * var_rad2 * K[j, 1]))
    if not _symmetrised_finite(xn, Pn):
        return x, P, math.nan
    return xn, Pn, y0 * (i00 * y0 + i10 * y1) + y1 * (i01 * y0 + i11 * y1)


@compiled
def _update_unit(x: np.ndarray, P: np.ndarray, i: int, y: float, var: float) -> tuple[np.ndarray, np.ndarray, float]:
    """:func:`update` for a 1-dof measurement of state ``i`` alone (``H = e_i``, ``R = var``; the non-holonomic
    constraint's ``v_y = 0`` and the window's pitch while it is active): the same Joseph-form update written out for
    that ``H`` (a compiled kernel; equal to :func:`update` up to rounding order). Same contract: ``(x, P, nan)``
    (the same objects) when ``S`` is not positive or anything is not finite."""
    S = P[i, i] + var
    if not (S > 0.0 and math.isfinite(S + y)):
        return x, P, math.nan
    n = P.shape[0]
    K = np.empty(n)
    xn = np.empty(n)
    for k in range(n):
        K[k] = P[k, i] / S
        xn[k] = x[k] + K[k] * y
    A = np.empty((n, n))  # (I - K H) P
    for r in range(n):
        for c in range(n):
            A[r, c] = P[r, c] - K[r] * P[i, c]
    Pn = np.empty((n, n))  # A (I - K H)^T + K R K^T
    for r in range(n):
        for c in range(n):
            Pn[r, c] = A[r, c] - A[r, i] * K[c] + K[r] * var * K[c]
    if not _symmetrised_finite(xn, Pn):
        return x, P, math.nan
    return xn, Pn, y * y / S


def repair_covariance(P: np.ndarray, floor: float = 1e-14) -> np.ndarray | None:
    """``P`` made symmetric positive definite: symmetrised, eigenvalues floored at ``floor`` (variance units
    of each state). ``None`` when ``P`` has a non-finite entry (the caller must re-initialise)."""
    if not np.all(np.isfinite(P)):
        return None
    Ps = 0.5 * (P + P.T)
    w, V = np.linalg.eigh(Ps)
    if w[0] >= floor:
        return Ps
    return (V * np.maximum(w, floor)) @ V.T


def innovation_cov(P: np.ndarray, H: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``S = H P H^T + R``."""
    Hm = np.atleast_2d(H)
    return Hm @ P @ Hm.T + np.atleast_2d(R)


# -------------------------------------------------------------------------------------------------------------
# Vibration band model
# -------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BandModel:
    """Linear model of one axis' rate: ``state s = [w_base, v_1, w_1, v_2, w_2, ...]``.

    ``w_base`` (rad/s) is the vehicle's own roll (or pitch) rate, a random walk; ``v_i`` (rad) and ``w_i``
    (rad/s) are the angle and rate of vibration mode ``i``, a damped oscillator driven by white noise with
    stationary angle sigma ``sigma_rad``. The measurement of one filter step is its *mean* Euler rate,
    ``z = w_base + sum_i (v_i(k) - v_i(k-1)) / dt`` (exact for the oscillators: the mean of ``w_i`` over the
    step is the angle increment over dt; ``v_i(k-1)`` is written through ``A^-1``).
    The vibration angle is ``sum_i v_i``.
    """

    dt_s: float
    A: np.ndarray
    Q: np.ndarray
    H: np.ndarray
    R: float
    K: np.ndarray
    P_post: np.ndarray
    P_pred: np.ndarray
    C_smooth: np.ndarray
    v_index: np.ndarray
    K_col: np.ndarray
    """``K`` as a column (n, 1), for in-place updates of several axes."""
    E_vib: np.ndarray
    """Row (n,) that sums the modes' angles: vibration angle = ``E_vib @ s``."""
    M_step: np.ndarray
    """One causal step as a single product: ``[s+; vib] = M_step @ [s; z]`` ((n+1) x (n+1)), with
    ``s+ = (I - K H) A s + K z``; used by the streaming estimator (one matrix product per step)."""
    HA: np.ndarray
    """Row (n,): the predicted measurement of the next step, ``z_pred = HA @ s`` (innovation ``z - HA @ s``)."""
    S: float
    """Steady-state innovation variance of one axis' rate measurement, (rad/s)^2."""

    @property
    def n(self) -> int:
        return int(self.A.shape[0])

    def vibration_var_rad2(self) -> float:
        """Steady-state posterior variance of the vibration angle (sum of the modes), rad^2."""
        e = np.zeros(self.n)
        e[self.v_index] = 1.0
        return float(e @ self.P_post @ e)

    def vibration_var_smoothed_rad2(self) -> float:
        """Steady-state smoothed variance of the vibration angle, rad^2."""
        e = np.zeros(self.n)
        e[self.v_index] = 1.0
        # steady-state RTS covariance: P_s = P_post + C (P_s - P_pred) C^T, solved as a Stein equation
        Ps = scipy.linalg.solve_discrete_lyapunov(self.C_smooth, self.P_post - self.C_smooth @ self.P_pred
                                                  @ self.C_smooth.T)
        return float(e @ Ps @ e)


def band_model(cfg: Vibration, dt_s: float) -> BandModel:
    """Discretise the vibration band model at step ``dt_s`` and solve for its steady-state gain."""
    modes = cfg.modes
    n = 1 + 2 * len(modes)
    Ac = np.zeros((n, n))
    Qc = np.zeros((n, n))
    Qc[0, 0] = cfg.base_rate_rw_rad_s2_rthz**2
    for i, m in enumerate(modes):
        j = 1 + 2 * i
        w0 = 2 * math.pi * m.freq_hz
        Ac[j, j + 1] = 1.0
        Ac[j + 1, j] = -w0 * w0
        Ac[j + 1, j + 1] = -2 * m.damping * w0
        # white-noise intensity giving stationary angle variance sigma^2: q = 4 zeta w0^3 sigma^2
        Qc[j + 1, j + 1] = 4 * m.damping * w0**3 * m.sigma_rad**2
    # Van Loan discretisation
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = -Ac
    M[:n, n:] = Qc
    M[n:, n:] = Ac.T
    E = scipy.linalg.expm(M * dt_s)
    A = E[n:, n:].T
    Q = A @ E[:n, n:]
    Q = 0.5 * (Q + Q.T) + 1e-18 * np.eye(n)
    Ainv = np.linalg.inv(A)
    H = np.zeros(n)
    H[0] = 1.0
    v_index = np.array([1 + 2 * i for i in range(len(modes))], dtype=int)
    for j in v_index:
        e = np.zeros(n)
        e[j] = 1.0
        H += (e - e @ Ainv) / dt_s
    R = cfg.rate_noise_rad_s**2
    Hm = H.reshape(1, n)
    P_pred = scipy.linalg.solve_discrete_are(A.T, Hm.T, Q, np.array([[R]]))
    S = float(H @ P_pred @ H) + R
    K = (P_pred @ Hm.T / S).reshape(n)
    P_post = (np.eye(n) - np.outer(K, H)) @ P_pred
    P_post = 0.5 * (P_post + P_post.T)
    C_smooth = P_post @ A.T @ np.linalg.inv(P_pred)
    E_vib = np.zeros(n)
    E_vib[v_index] = 1.0
    K_col = K.reshape(n, 1).copy()
    G = (np.eye(n) - np.outer(K, H)) @ A
    M_step = np.zeros((n + 1, n + 1))
    M_step[:n, :n] = G
    M_step[:n, n] = K
    M_step[n, :n] = E_vib @ G
    M_step[n, n] = E_vib @ K
    HA = H @ A
    for arr in (A, Q, H, K, P_post, P_pred, C_smooth, v_index, K_col, E_vib, M_step, HA):
        arr.setflags(write=False)
    return BandModel(dt_s, A, Q, H, R, K, P_post, P_pred, C_smooth, v_index, K_col, E_vib, M_step, HA, S)


def band_validity_step(m_roll: float, m_pitch: float, off: bool, q_roll: float, q_pitch: float, a: float,
                       off_nis: float, on_nis: float) -> tuple[float, float, bool]:
    """One step of the band model's validity test (:class:`fusion.config.Vibration` ``validity_*``).

    ``m_*`` are running means (weight ``a`` per step) of each axis' normalised innovation squared ``q = nu^2 / S``,
    1 on average where the model describes the rates. The model is declared not to hold (``off``) once either
    mean exceeds ``off_nis``, and to hold again once both are below ``on_nis``. Returns the new ``(m_roll,
    m_pitch, off)``. Pure (compiled into the estimator's output kernel; the offline smoother calls it as is)."""
    m_roll += a * (q_roll - m_roll)
    m_pitch += a * (q_pitch - m_pitch)
    m = max(m_roll, m_pitch)
    return m_roll, m_pitch, (m > on_nis) if off else (m > off_nis)


def band_off_mask(model: BandModel, cfg: Vibration, rates_rad_s: np.ndarray, s_pred: np.ndarray, *,
                  lookahead: bool = False) -> np.ndarray:
    """Per step (N,), True where the validity test says the band model does not hold, from the mean rates (N, 2)
    and :func:`band_filter`'s predicted states; a step with NaN rates (a gap) restarts the test (running means 0, on),
    as the streaming estimator does at a gap. The same rule, step by step, as its output. With ``lookahead`` (offline)
    each off stretch also covers the ``validity_tau_s`` before it: the running mean crosses the off level up to about
    one time constant after the motion stopped fitting the model, and the band filter has absorbed that motion."""
    z = np.asarray(rates_rad_s, dtype=float)
    nu = z - np.einsum("n,tnk->tk", model.H, s_pred)
    q = (nu * nu / model.S).tolist()
    a = model.dt_s / cfg.validity_tau_s
    off_nis, on_nis = cfg.validity_off_nis, cfg.validity_on_nis
    out = np.zeros(len(q), dtype=bool)
    mr = mp = 0.0
    off = False
    for i, (qr, qp) in enumerate(q):
        if math.isfinite(qr) and math.isfinite(qp):
            mr, mp, off = band_validity_step(mr, mp, off, qr, qp, a, off_nis, on_nis)
        else:  # a gap
            mr = mp = 0.0
            off = False
        out[i] = off
    if lookahead and out.any():
        n = max(int(math.ceil(cfg.validity_tau_s / model.dt_s)), 1)
        starts = np.flatnonzero(out & ~np.concatenate(([False], out[:-1])))
        for start in starts:
            out[max(start - n, 0):start] = True
    return out


def band_filter(model: BandModel, rates_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run the steady-state band filter over mean rates ``rates_rad_s`` (N, k) of k axes.

    Returns ``(s_pred, s_post, vib_rad)``: predicted and filtered states (N, n, k) and the filtered
    vibration angle (N, k). NaN rates (gaps) are skipped (prediction only).
    """
    z = np.asarray(rates_rad_s, dtype=float)
    if z.ndim == 1:
        z = z[:, None]
    N, k = z.shape
    n = model.n
    s = np.zeros((n, k))
    s_pred = np.empty((N, n, k))
    s_post = np.empty((N, n, k))
    A, H, K = model.A, model.H, model.K
    for i in range(N):
        s = A @ s
        s_pred[i] = s
        zi = z[i]
        if np.all(np.isfinite(zi)):
            s = s + np.outer(K, zi - H @ s)
        s_post[i] = s
    vib = s_post[:, model.v_index, :].sum(axis=1)
    return s_pred, s_post, vib


def band_smooth(model: BandModel, s_pred: np.ndarray, s_post: np.ndarray, off: np.ndarray | None = None,
                ) -> np.ndarray:
    """Steady-state RTS smoothing of :func:`band_filter` output; returns the smoothed vibration angle (N, k).

    ``off`` (N,) marks steps where the model does not hold (:func:`band_off_mask`): their vibration is 0 and the
    backward pass does not carry information across them (it restarts from the filtered state before each)."""
    N = s_post.shape[0]
    s_s = np.empty_like(s_post)
    s_s[-1] = s_post[-1]
    C = model.C_smooth
    for i in range(N - 2, -1, -1):
        if off is not None and off[i + 1]:
            s_s[i] = s_post[i]
        else:
            s_s[i] = s_post[i] + C @ (s_s[i + 1] - s_pred[i + 1])
    vib = s_s[:, model.v_index, :].sum(axis=1)
    if off is not None:
        vib[off] = 0.0
    return vib
