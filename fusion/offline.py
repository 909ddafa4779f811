"""The four estimators of one recording, over arrays: ``vision``, ``imu``, ``fused`` and ``smoothed``.

* ``vision``: the paper's chain alone, i.e. the tracker's composed roll at each frame (no IMU).
* ``imu``: gyro + accelerometer (+ zero rate, + odometry), no camera.
* ``fused``: everything, causal; vision measurements are delivered ``latency_s`` after capture, exactly as on
  the machine, and fused at their capture time on the delayed horizon. The recorded output at each step is
  what a controller would have had at that moment.
* ``smoothed``: RTS smoothing of the fused filter's stored steps (after all delayed re-runs, so every vision
  measurement sits at its capture time), minus the RTS-smoothed vibration of the band model.

Also a small synthetic scenario generator (:func:`synthetic_scenario`) for tests and benchmarks that need
known truth without images: base attitude + vibration modes, MEMS gyro/accel errors and a keyframe-chain
vision measurement model with per-keyframe offset jumps (the chain's error a tilt of its world frame: a constant
roll offset on a straight run that rotates into pitch and into the opposite roll through a headland turn).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from fusion import ekf
from fusion.config import EstimatorConfig
from fusion.conventions import G_WORLD_M_S2, NS_PER_S, R_world_from_body
from fusion.estimator import FLAG_GAP, Estimator, EstimatorState
from fusion.models import PITCH, ROLL
from fusion.smoother import rts_smooth
from fusion.types import RollMeasurement

ESTIMATORS = ("vision", "imu", "fused", "smoothed")


@dataclass(frozen=True, slots=True)
class ImuArrays:
    """IMU samples as arrays (IMU frame): ``t_ns`` (N,) int64, ``gyro_rad_s`` (N, 3), ``accel_m_s2`` (N, 3)."""

    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray

    def __post_init__(self) -> None:
        t = np.asarray(self.t_ns, dtype=np.int64).reshape(-1)
        g = np.asarray(self.gyro_rad_s, dtype=float).reshape(-1, 3)
        a = np.asarray(self.accel_m_s2, dtype=float).reshape(-1, 3)
        if not (len(t) == len(g) == len(a)):
            raise ValueError(f"IMU arrays differ in length: t {len(t)}, gyro {len(g)}, accel {len(a)}")
        for name, arr in (("t_ns", t), ("gyro_rad_s", g), ("accel_m_s2", a)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)


@dataclass(frozen=True, slots=True)
class Series:
    """One estimator's output over time (rad; NaN where unknown). ``flags`` are ``FLAG_*`` bit sets."""

    name: str
    t_ns: np.ndarray
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    yaw_rad: np.ndarray
    sigma_roll_rad: np.ndarray
    sigma_pitch_rad: np.ndarray
    sigma_yaw_rad: np.ndarray
    roll_inst_rad: np.ndarray
    pitch_inst_rad: np.ndarray
    flags: np.ndarray

    def __len__(self) -> int:
        return int(len(self.t_ns))


@dataclass(frozen=True, slots=True)
class OfflineResult:
    """The four series plus what the fused filter counted and its states (for diagnostics)."""

    series: dict[str, Series]
    fused_states: list[EstimatorState] = field(default_factory=list)
    imu_states: list[EstimatorState] = field(default_factory=list)


def _series(name: str, states: Sequence[EstimatorState]) -> Series:
    def col(attr: str) -> np.ndarray:
        return np.array([getattr(s, attr) for s in states], dtype=float)

    return Series(name, np.array([s.t_ns for s in states], dtype=np.int64), col("roll_rad"), col("pitch_rad"),
                  col("yaw_rad"), col("sigma_roll_rad"), col("sigma_pitch_rad"), col("sigma_yaw_rad"),
                  col("roll_inst_rad"), col("pitch_inst_rad"), np.array([s.flags for s in states], dtype=np.int64))


def vision_series(rolls: Iterable[RollMeasurement], cfg: EstimatorConfig | None = None) -> Series:
    """The vision-only estimator: the chain's roll/pitch/yaw at each successful frame. The roll and pitch
    sigma is the within-keyframe sigma plus the accumulated keyframe-jump and initial-levelling uncertainty
    (the chain composes pitch exactly as roll, so they share the model); the yaw sigma has no levelling term
    (yaw is relative to the first keyframe) and the same within-keyframe and keyframe-jump terms. A frame
    without a finite ``var_rad2`` gets ``sigma_max_rad`` (the largest sigma the estimator accepts)."""
    cfg = cfg or EstimatorConfig()
    rows = []
    n_kf = 0
    last_kf: int | None = None
    for m in rolls:
        if not m.ok or not math.isfinite(m.roll_rad):
            continue
        if last_kf is not None and m.keyframe_id != last_kf:
            n_kf += 1
        last_kf = m.keyframe_id
        var = (max(m.var_rad2, 0.0) if math.isfinite(m.var_rad2) else cfg.vision.sigma_max_rad**2)
        var += n_kf * cfg.vision.keyframe_jump_sigma_rad**2
        rows.append((m.t_ns, m.roll_rad, m.pitch_rad, m.yaw_rad, math.sqrt(var + cfg.vision.offset_sigma0_rad**2),
                     math.sqrt(var)))
    a = np.array(rows, dtype=float).reshape(-1, 6)
    return Series("vision", a[:, 0].astype(np.int64), a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 4].copy(),
                  a[:, 5].copy(), a[:, 1].copy(), a[:, 2].copy(), np.zeros(len(a), dtype=np.int64))


def run_filter(imu: ImuArrays, rolls: Sequence[RollMeasurement] = (), *, cfg: EstimatorConfig | None = None,
               odom: Sequence[tuple[int, float]] = (), R_body_from_imu: np.ndarray | None = None,
               p_imu_in_body_m: np.ndarray | None = None, use_vision: bool = True, latency_s: float | None = None,
               store_history: bool = False) -> tuple[list[EstimatorState], Estimator]:
    """Stream arrays through one :class:`Estimator` in arrival order; returns the per-step outputs.

    Vision measurement ``m`` arrives at ``m.t_ns + latency_s`` (default ``cfg.vision.latency_s``); odometry
    ``(t_ns, speed_m_s)`` at its stamp.
    """
    cfg = cfg or EstimatorConfig()
    lat_ns = int(round((cfg.vision.latency_s if latency_s is None else latency_s) * NS_PER_S))
    est = Estimator(cfg, R_body_from_imu=R_body_from_imu, p_imu_in_body_m=p_imu_in_body_m, use_vision=use_vision,
                    store_history=store_history)
    vis = sorted((m for m in rolls if use_vision), key=lambda m: m.t_ns) if use_vision else []
    vis_arrival = [m.t_ns + lat_ns for m in vis]
    od = sorted(odom)
    iv = io = 0
    out: list[EstimatorState] = []
    t_arr = imu.t_ns.tolist()
    g_arr = imu.gyro_rad_s.tolist()
    a_arr = imu.accel_m_s2.tolist()
    nv, no = len(vis), len(od)
    feed = est.feed_imu
    for t, g, a in zip(t_arr, g_arr, a_arr, strict=True):
        while io < no and od[io][0] <= t:
            est.feed_odom(od[io][0], od[io][1])
            io += 1
        while iv < nv and vis_arrival[iv] <= t:
            est.feed_roll(vis[iv])
            iv += 1
        st = feed(t, g, a)
        if st is not None:
            out.append(st)
    while iv < nv:
        est.feed_roll(vis[iv])
        iv += 1
    return out, est


def smoothed_series(est: Estimator) -> Series:
    """RTS-smoothed attitude minus the RTS-smoothed vibration, from an ``Estimator(store_history=True)``."""
    h = est.history()
    t = h["t_ns"]
    if len(t) == 0:
        e = np.array([])
        return Series("smoothed", t, e, e, e, e, e, e, e, e, np.array([], dtype=np.int64))
    xs, Ps = rts_smooth(h["x"], h["P"], h["x_pred"], h["P_pred"], h["F"])
    roll_i, pitch_i = xs[:, ROLL], xs[:, PITCH]
    var_r, var_p = Ps[:, ROLL, ROLL], Ps[:, PITCH, PITCH]
    band = est.band
    if band is not None:
        s_pred, s_post, _ = ekf.band_filter(band, h["rates_rad_s"])
        vib = ekf.band_smooth(band, s_pred, s_post)
        bv = band.vibration_var_smoothed_rad2()
    else:
        vib = np.zeros((len(t), 2))
        bv = 0.0
    # yaw: no measurement observes it, so the smoothed yaw is the causal gyro-integrated one with its sigma
    yaw, var_y = h["yaw_rad"], h["var_yaw_rad2"]
    return Series("smoothed", t, roll_i - vib[:, 0], pitch_i - vib[:, 1], yaw.copy(), np.sqrt(var_r + bv),
                  np.sqrt(var_p + bv), np.sqrt(var_y), roll_i, pitch_i, np.zeros(len(t), dtype=np.int64))


def run_all(imu: ImuArrays, rolls: Sequence[RollMeasurement], *, cfg: EstimatorConfig | None = None,
            odom: Sequence[tuple[int, float]] = (), R_body_from_imu: np.ndarray | None = None,
            p_imu_in_body_m: np.ndarray | None = None, latency_s: float | None = None) -> OfflineResult:
    """All four estimators of one recording."""
    cfg = cfg or EstimatorConfig()
    kw = {"cfg": cfg, "odom": odom, "R_body_from_imu": R_body_from_imu, "p_imu_in_body_m": p_imu_in_body_m}
    imu_states, _ = run_filter(imu, (), use_vision=False, **kw)  # type: ignore[arg-type]
    fused_states, est = run_filter(imu, rolls, use_vision=True, latency_s=latency_s, store_history=True,
                                   **kw)  # type: ignore[arg-type]
    series = {"vision": vision_series(rolls, cfg), "imu": _series("imu", imu_states),
              "fused": _series("fused", fused_states), "smoothed": smoothed_series(est)}
    return OfflineResult(series, fused_states, imu_states)


def states_series(name: str, states: Sequence[EstimatorState]) -> Series:
    """A :class:`Series` of estimator outputs."""
    return _series(name, states)


# -------------------------------------------------------------------------------------------------------------
# Synthetic scenario (known truth, no images)
# -------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class SyntheticScenario:
    """A synthetic recording: IMU arrays, vision measurements, odometry and truth at the IMU stamps."""

    imu: ImuArrays
    rolls: list[RollMeasurement]
    odom: list[tuple[int, float]]
    roll_rad: np.ndarray
    pitch_rad: np.ndarray
    roll_inst_rad: np.ndarray
    pitch_inst_rad: np.ndarray
    gyro_bias_rad_s: np.ndarray


def _mode_noise(rng: np.random.Generator, n: int, dt: float, freq_hz: float, damping: float,
                sigma_rad: float) -> np.ndarray:
    """A damped oscillator driven by white noise, exact discretisation, stationary sigma ``sigma_rad``."""
    w0 = 2 * math.pi * freq_hz
    Ac = np.array([[0.0, 1.0], [-w0 * w0, -2 * damping * w0]])
    qc = 4 * damping * w0**3 * sigma_rad**2
    M = np.zeros((4, 4))
    M[:2, :2] = -Ac
    M[:2, 2:] = np.diag([0.0, qc])
    M[2:, 2:] = Ac.T
    import scipy.linalg

    E = scipy.linalg.expm(M * dt)
    A = E[2:, 2:].T
    Q = A @ E[:2, 2:]
    L = np.linalg.cholesky(0.5 * (Q + Q.T) + 1e-20 * np.eye(2))
    s = np.array([rng.normal(0, sigma_rad), 0.0])
    out = np.empty(n)
    noise = rng.standard_normal((n, 2)) @ L.T
    for i in range(n):
        s = A @ s + noise[i]
        out[i] = s[0]
    return out


def synthetic_scenario(*, seed: int = 0, duration_s: float = 30.0, imu_hz: float = 200.0, camera_hz: float = 5.0,
                       vibration: float = 1.0, headland_turn: bool = False, keyframe_s: float = 2.0,
                       vision_sigma_rad: float = math.radians(0.03),
                       keyframe_jump_sigma_rad: float = math.radians(0.05),
                       initial_offset_rad: float = 0.0, gyro_bias_rad_s: Sequence[float] | None = None,
                       gyro_noise_rad_s_rthz: float = 0.002, accel_noise_m_s2: float = 0.05,
                       speed_m_s: float = 1.0) -> SyntheticScenario:
    """Synthetic field recording with known truth (see the module docstring)."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / imu_hz
    n = int(duration_s * imu_hz)
    t = np.arange(n) * dt
    t_ns = (np.arange(n) * int(round(dt * NS_PER_S)) + 1_000_000_000).astype(np.int64)
    # vehicle attitude: a few smooth terrain components (several degrees within seconds)
    roll = np.zeros(n)
    pitch = np.zeros(n)
    for _ in range(4):
        f = rng.uniform(0.03, 0.25)
        roll += math.radians(rng.uniform(0.5, 1.5)) * np.sin(2 * math.pi * f * t + rng.uniform(0, 2 * math.pi))
        f = rng.uniform(0.03, 0.2)
        pitch += math.radians(rng.uniform(0.2, 0.6)) * np.sin(2 * math.pi * f * t + rng.uniform(0, 2 * math.pi))
    yaw_rate = np.zeros(n)
    if headland_turn:
        t0 = 0.4 * duration_s
        turn = (t >= t0) & (t < t0 + 9.0)
        yaw_rate[turn] = math.radians(20.0)  # 180 deg in 9 s
        ramp = np.clip((t - t0) / 1.0, 0, 1) * np.clip((t0 + 9.0 - t) / 1.0, 0, 1)
        yaw_rate = np.where(turn, math.radians(22.5) * ramp, 0.0)
    yaw = np.cumsum(yaw_rate) * dt
    vib_r = np.zeros(n)
    vib_p = np.zeros(n)
    for fhz, zeta, sig in ((2.2, 0.25, 0.12), (10.0, 0.2, 0.03)):
        vib_r += _mode_noise(rng, n, dt, fhz, zeta, math.radians(sig) * vibration)
        vib_p += _mode_noise(rng, n, dt, fhz * 1.1, zeta, math.radians(sig) * 0.6 * vibration)
    roll_i, pitch_i = roll + vib_r, pitch + vib_p
    droll, dpitch = np.gradient(roll_i, dt), np.gradient(pitch_i, dt)
    sr, cr = np.sin(roll_i), np.cos(roll_i)
    sp, cp = np.sin(pitch_i), np.cos(pitch_i)
    p = droll - yaw_rate * sp
    q = dpitch * cr + yaw_rate * cp * sr
    r = -dpitch * sr + yaw_rate * cp * cr
    bias = np.array(gyro_bias_rad_s if gyro_bias_rad_s is not None else rng.uniform(-1, 1, 3) * math.radians(0.4))
    gyro = np.stack([p, q, r], axis=1) + bias + rng.standard_normal((n, 3)) * gyro_noise_rad_s_rthz * math.sqrt(imu_hz)
    # specific force: centripetal acceleration of the turn (speed along the heading), gravity
    accel = np.empty((n, 3))
    for i in range(n):
        Rwb = R_world_from_body(roll_i[i], pitch_i[i], yaw[i])
        v_world = speed_m_s * np.array([math.cos(yaw[i]), math.sin(yaw[i]), 0.0])
        a_world = np.cross(np.array([0.0, 0.0, yaw_rate[i]]), v_world)
        accel[i] = Rwb.T @ (a_world - G_WORLD_M_S2)
    accel += rng.standard_normal((n, 3)) * accel_noise_m_s2
    # vision: the chain's level error is a tilt (ex, ey) of its world frame, constant within a keyframe; at a
    # keyframe change it jumps by a roll error at the current heading. In body axes: roll error
    # ex cos(yaw) + ey sin(yaw), pitch error -ex sin(yaw) + ey cos(yaw) (without a turn: a constant roll offset)
    rolls: list[RollMeasurement] = []
    cam_dt = 1.0 / camera_hz
    ex, ey = initial_offset_rad, 0.0
    kf = 0
    kf_t = 0.0
    tc = 0.5
    while tc < duration_s - 0.1:
        i = int(round(tc * imu_hz))
        cy, sy = math.cos(yaw[i]), math.sin(yaw[i])
        if tc - kf_t >= keyframe_s:
            kf += 1
            kf_t = tc
            jump = rng.normal(0, keyframe_jump_sigma_rad)
            ex += jump * cy
            ey += jump * sy
        tc_ns = int(t_ns[0] + round(tc * NS_PER_S))
        z = roll_i[i] + (ex * cy + ey * sy) + rng.normal(0, vision_sigma_rad)
        zp = pitch_i[i] + (ey * cy - ex * sy)
        rolls.append(RollMeasurement(tc_ns, True, roll_rad=float(z), pitch_rad=float(zp), yaw_rad=float(yaw[i]),
                                     var_rad2=vision_sigma_rad**2, keyframe_id=kf, inliers=200, matches=300))
        tc += cam_dt
    odom = [(int(t_ns[i]), speed_m_s) for i in range(0, n, max(1, int(imu_hz / 20)))]
    return SyntheticScenario(ImuArrays(t_ns, gyro, accel), rolls, odom, roll, pitch, roll_i, pitch_i, bias)


def interp_at(series_t_ns: np.ndarray, values: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``values`` at ``t_ns``; NaN outside the series' time span."""
    ts = np.asarray(series_t_ns, dtype=np.int64)
    out = np.interp(np.asarray(t_ns, dtype=float), ts.astype(float), np.asarray(values, dtype=float))
    if len(ts) == 0:
        return np.full(len(t_ns), np.nan)
    out[(t_ns < ts[0]) | (t_ns > ts[-1])] = np.nan
    return out


__all__ = ["ESTIMATORS", "FLAG_GAP", "ImuArrays", "OfflineResult", "Series", "SyntheticScenario", "interp_at",
           "run_all", "run_filter", "smoothed_series", "states_series", "synthetic_scenario", "vision_series"]
