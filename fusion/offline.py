"""The four estimators of one recording, over arrays: ``vision``, ``imu``, ``fused`` and ``smoothed``.

* ``vision``: the paper's chain alone, i.e. the tracker's composed roll at each frame (no IMU).
* ``imu``: gyro + accelerometer (+ zero rate, + odometry), no camera.
* ``fused``: everything, causal; vision measurements are delivered ``latency_s`` after capture, exactly as on
  the machine, and fused at their capture time on the delayed horizon. The recorded output at each step is
  what a controller would have had at that moment.
* ``smoothed``: RTS smoothing of the fused filter's stored steps (after all delayed re-runs, so every vision
  measurement sits at its capture time), minus the RTS-smoothed vibration of the band model.

Offline re-levelling of the chain (:func:`level_chain`, :func:`levelled_offline`, ``run_all(relevel=True)``): the
chain's absolute level comes from the IMU-levelled attitude at its first frame; its error is a fixed tilt of
the chain's world frame, a constant roll offset while driving straight that rotates into pitch and then into
the opposite roll through a headland turn (the fused filter's chain-offset model, constant within a keyframe,
cannot follow that, and the smoother inherits the chain's turn-shaped error). Fitting that tilt to the
accelerometer's gravity direction over the whole recording removes it for the two offline estimators.

IMU-rate output (:func:`imu_rate_attitude`, streaming :class:`ImuRateOutput`): the filter steps every
``timing.filter_period_s`` (50 Hz); between two steps the latest step's posterior is propagated with the gyro
samples that arrived since (PX4 EKF2's output predictor, without its complementary correction: the next step's
posterior simply takes over), giving a causal attitude at every IMU sample.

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
from scipy.spatial.transform import Rotation

from fusion import ekf
from fusion.config import EstimatorConfig
from fusion.conventions import (
    G_WORLD_M_S2,
    GRAVITY_M_S2,
    NS_PER_S,
    R_world_from_body,
    euler_from_R,
    gravity_dir_body,
    gravity_dir_body_batch,
    wrap_angle_rad,
)
from fusion.estimator import FLAG_ACCEL_LOWPASS, FLAG_GAP, FLAG_INITIALISING, FLAG_STANDSTILL, Estimator, EstimatorState
from fusion.models import PITCH, ROLL, lever_arm_accel_m_s2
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


def vision_series(rolls: Iterable[RollMeasurement], cfg: EstimatorConfig | None = None, *,
                  level_sigma_rad: float | None = None) -> Series:
    """The vision-only estimator: the chain's roll/pitch/yaw at each successful frame. The roll and pitch
    sigma is the within-keyframe sigma plus the accumulated keyframe-jump and initial-levelling uncertainty
    (the chain composes pitch exactly as roll, so they share the model); the yaw sigma has no levelling term
    (yaw is relative to the first keyframe) and the same within-keyframe and keyframe-jump terms. A frame
    without a finite ``var_rad2`` gets ``sigma_max_rad`` (the largest sigma the estimator accepts).
    ``level_sigma_rad``: 1-sigma of the chain's initial level (default ``vision.offset_sigma0_rad``, the
    accelerometer-levelled guess at the first frame; :attr:`ChainLevel.sigma_rad` for a re-levelled chain)."""
    cfg = cfg or EstimatorConfig()
    s0 = cfg.vision.offset_sigma0_rad if level_sigma_rad is None else float(level_sigma_rad)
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
        rows.append((m.t_ns, m.roll_rad, m.pitch_rad, m.yaw_rad, math.sqrt(var + s0**2),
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
        off = ekf.band_off_mask(band, est.cfg.vibration, h["rates_rad_s"], s_pred, lookahead=True)
        vib = ekf.band_smooth(band, s_pred, s_post, off)
        bv = band.vibration_var_smoothed_rad2()
    else:
        vib = np.zeros((len(t), 2))
        bv = 0.0
    # yaw: no measurement observes it, so the smoothed yaw is the causal gyro-integrated one with its sigma
    yaw, var_y = h["yaw_rad"], h["var_yaw_rad2"]
    return Series("smoothed", t, roll_i - vib[:, 0], pitch_i - vib[:, 1], yaw.copy(), np.sqrt(var_r + bv),
                  np.sqrt(var_p + bv), np.sqrt(var_y), roll_i, pitch_i, np.zeros(len(t), dtype=np.int64))


# -------------------------------------------------------------------------------------------------------------
# Levelling the vision chain against the accelerometer (offline)
# -------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ChainLevel:
    """Levelling correction of the vision chain: the chain's attitude is ``R_corr @ R_chain`` with ``R_corr`` the
    rotation by ``(tilt_x_rad, tilt_y_rad, 0)`` about the *world* axes of the chain's first keyframe.

    Why a world-frame tilt: the chain composes registrations from an initial attitude (the IMU-levelled attitude
    at the first frame). An error of that initial level is a fixed tilt of the chain's world frame; in body
    coordinates it is a roll error while driving straight and turns into a pitch error and then the opposite
    roll error through a 180 deg headland turn. ``n_windows`` accelerometer windows were used;
    ``residual_rms_rad`` is the RMS tilt residual after the correction."""

    tilt_x_rad: float
    tilt_y_rad: float
    n_windows: int
    residual_rms_rad: float

    @property
    def sigma_rad(self) -> float:
        """1-sigma of each levelling angle: the residual over sqrt(windows), doubled because neighbouring
        windows share chassis vibration and chain drift (not independent), rad."""
        return 2.0 * self.residual_rms_rad / math.sqrt(max(self.n_windows, 1))

    def R_corr(self) -> np.ndarray:
        return Rotation.from_rotvec([self.tilt_x_rad, self.tilt_y_rad, 0.0]).as_matrix()


def accel_gravity_windows(imu: ImuArrays, *, R_body_from_imu: np.ndarray | None = None,
                          p_imu_in_body_m: np.ndarray | None = None, odom: Sequence[tuple[int, float]] = (),
                          accel_bias_m_s2: Sequence[float] = (0.0, 0.0, 0.0), window_s: float = 1.0,
                          max_norm_dev_m_s2: float = 0.5, max_rate_rad_s: float = math.radians(30.0),
                          max_yaw_rate_no_speed_rad_s: float = math.radians(3.0)) -> tuple[np.ndarray, np.ndarray]:
    """Measured gravity direction in base_link over consecutive windows: ``(t_ns (M,), unit (M, 3))``.

    Each window's mean specific force (bias subtracted, rotated into base_link) minus the kinematic
    acceleration that is known: forward acceleration and centripetal ``u r`` from odometry (when given), the
    lever arm's ``omega x (omega x r)`` and ``alpha x r`` from the gyro. Windows whose mean |f| is off g by more
    than ``max_norm_dev_m_s2``, that rotate faster than ``max_rate_rad_s`` or span an IMU gap are dropped, and
    without odometry those turning faster than ``max_yaw_rate_no_speed_rad_s`` (their centripetal acceleration
    is unknown). The stamp is the window's mid time (its mean attitude). Samples with a NaN/Inf component are
    left out (the windows are made of the others), as the streaming estimator rejects them."""
    t, acc, gyr = imu.t_ns, imu.accel_m_s2, imu.gyro_rad_s
    finite = np.isfinite(acc).all(axis=1) & np.isfinite(gyr).all(axis=1)
    if not finite.all():
        t, acc, gyr = t[finite], acc[finite], gyr[finite]
    if len(t) < 2:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    R = np.eye(3) if R_body_from_imu is None else np.asarray(R_body_from_imu, dtype=float)
    f = (acc - np.asarray(accel_bias_m_s2, dtype=float)) @ R.T
    w = gyr @ R.T
    r = np.zeros(3) if p_imu_in_body_m is None else np.asarray(p_imu_in_body_m, dtype=float)
    steps = np.diff(t)
    pos = steps[steps > 0]
    if not len(pos):  # every stamp the same: no sample interval, no window
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    # the sample interval: the median step between distinct stamps over the samples per stamp (an IMU stamping its
    # samples in batches repeats stamps, and the plain median step was 0: no windows, the chain not re-levelled)
    dt_s = float(np.median(pos)) * 1e-9 * (len(pos) + 1) / len(t)
    nb = max(int(round(window_s / dt_s)), 2)
    m = len(t) // nb
    if m == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    od = np.array(sorted(odom), dtype=float).reshape(-1, 2)
    out_t, out_g = [], []
    for k in range(m):
        sl = slice(k * nb, (k + 1) * nb)
        tk = t[sl]
        fk = f[sl].mean(axis=0)
        wk = w[sl].mean(axis=0)
        T = (tk[-1] - tk[0]) * 1e-9
        # a window that spans an IMU gap (longer than 1.5 windows) mixes the attitudes of both sides: dropped
        if not (np.all(np.isfinite(fk)) and np.all(np.isfinite(wk))) or T <= 0 or T > 1.5 * window_s:
            continue
        if np.linalg.norm(wk) > max_rate_rad_s or (not len(od) and abs(wk[2]) > max_yaw_rate_no_speed_rad_s):
            continue
        alpha = (w[sl][-1] - w[sl][0]) / T
        fk = fk - np.array(lever_arm_accel_m_s2(tuple(alpha.tolist()), tuple(wk.tolist()), tuple(r.tolist())))
        t_mid = int(tk[0] + (tk[-1] - tk[0]) // 2)
        if len(od):
            u0 = float(np.interp(tk[0], od[:, 0], od[:, 1]))
            u1 = float(np.interp(tk[-1], od[:, 0], od[:, 1]))
            u = 0.5 * (u0 + u1)
            fk = fk - np.array([(u1 - u0) / T, wk[2] * u, -wk[1] * u])
        nf = float(np.linalg.norm(fk))
        if abs(nf - GRAVITY_M_S2) > max_norm_dev_m_s2:
            continue
        out_t.append(t_mid)
        out_g.append(fk / nf)
    return np.array(out_t, dtype=np.int64), np.array(out_g, dtype=float).reshape(-1, 3)


def _chain_R(rolls: Sequence[RollMeasurement], t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Chain attitude (N, 3, 3) interpolated (Euler angles, yaw unwrapped) at ``t_ns`` and a validity mask
    (chain measurements on both sides, at most 0.6 s apart)."""
    ok = [m for m in rolls if m.ok and math.isfinite(m.roll_rad) and math.isfinite(m.pitch_rad)
          and math.isfinite(m.yaw_rad)]
    if not ok:
        return np.zeros((len(t_ns), 3, 3)), np.zeros(len(t_ns), dtype=bool)
    tm = np.array([m.t_ns for m in ok], dtype=np.int64)
    ang = np.array([(m.roll_rad, m.pitch_rad, m.yaw_rad) for m in ok])
    ang[:, 2] = np.unwrap(ang[:, 2])
    tf = np.asarray(t_ns, dtype=np.int64)
    j = np.searchsorted(tm, tf)
    gap_ns = 600_000_000
    valid = (j > 0) & (j < len(tm))
    jj = np.clip(j, 1, len(tm) - 1)
    valid &= (tm[jj] - tm[jj - 1]) <= gap_ns
    a = np.stack([np.interp(tf.astype(float), tm.astype(float), ang[:, i]) for i in range(3)], axis=1)
    Rs = np.array([R_world_from_body(*row) for row in a])
    return Rs, valid


def chain_level(rolls: Sequence[RollMeasurement], t_ns: np.ndarray, gdir_body: np.ndarray) -> ChainLevel | None:
    """Least-squares world-frame tilt correction of the chain from measured gravity directions (see
    :class:`ChainLevel`): ``g_body = (R_corr R_chain)^T e_z`` linearised in the two tilt angles (iterated
    twice). None when fewer than 3 windows overlap the chain."""
    Rs, valid = _chain_R(rolls, t_ns)
    Rs, g = Rs[valid], np.asarray(gdir_body, dtype=float)[valid]
    if len(Rs) < 3:
        return None
    c = np.zeros(2)
    for _ in range(2):
        Rc = Rotation.from_rotvec([c[0], c[1], 0.0]).as_matrix()
        Rn = np.einsum("ij,njk->nik", Rc, Rs)
        pred = Rn[:, 2, :]  # (R^T e_z) = third row of R
        # R_c^T e_z = e_z - c x e_z = (-c_y, c_x, 1) to first order, so d g / d c_x = R^T e_y, d g / d c_y = -R^T e_x
        Jx = np.einsum("nji,j->ni", Rn, np.array([0.0, 1.0, 0.0]))
        Jy = np.einsum("nji,j->ni", Rn, np.array([-1.0, 0.0, 0.0]))
        A = np.stack([Jx, Jy], axis=2).reshape(-1, 2)
        b = (g - pred).reshape(-1)
        dc, *_ = np.linalg.lstsq(A, b, rcond=None)
        c = c + dc
    Rc = Rotation.from_rotvec([c[0], c[1], 0.0]).as_matrix()
    Rn = np.einsum("ij,njk->nik", Rc, Rs)
    res = np.linalg.norm(g - Rn[:, 2, :], axis=1)
    return ChainLevel(float(c[0]), float(c[1]), int(len(Rs)), float(np.sqrt(np.mean(res * res))))


def relevel_chain(rolls: Sequence[RollMeasurement], level: ChainLevel) -> list[RollMeasurement]:
    """The measurements with the chain's attitude replaced by ``level.R_corr() @ R_chain`` (roll, pitch, yaw;
    the within-keyframe deltas, variances and keyframes are unchanged). Failed measurements pass through."""
    import dataclasses

    Rc = level.R_corr()
    out = []
    for m in rolls:
        if not (m.ok and math.isfinite(m.roll_rad) and math.isfinite(m.pitch_rad) and math.isfinite(m.yaw_rad)):
            out.append(m)
            continue
        r, p, y = euler_from_R(Rc @ R_world_from_body(m.roll_rad, m.pitch_rad, m.yaw_rad))
        out.append(dataclasses.replace(m, roll_rad=r, pitch_rad=p, yaw_rad=y))
    return out


SEGMENT_MIN_WINDOWS = 10
"""A chain segment between re-anchors gets its own levelling fit from at least this many accelerometer windows;
a shorter one keeps the fit over the whole chain."""


def chain_segments(rolls: Sequence[RollMeasurement]) -> list[list[RollMeasurement]]:
    """The chain split at the tracker's re-anchors, in order: a measurement carrying ``extra["reanchored"]`` starts
    a new segment (the tracker lost its chain and anchored a new keyframe at a guessed attitude, so the level error
    after it is not the one before it)."""
    segs: list[list[RollMeasurement]] = [[]]
    for m in rolls:
        if m.extra and m.extra.get("reanchored", 0.0) and segs[-1]:
            segs.append([])
        segs[-1].append(m)
    return segs


def level_segments(rolls: Sequence[RollMeasurement], t_ns: np.ndarray, gdir_body: np.ndarray,
                   ) -> tuple[list[RollMeasurement], ChainLevel | None]:
    """:func:`chain_level` and :func:`relevel_chain` per re-anchor segment (:func:`chain_segments`): each segment
    with at least :data:`SEGMENT_MIN_WINDOWS` windows gets its own tilt, the others the fit over the whole chain.
    Returns the re-levelled measurements and the whole chain's fit (None, measurements unchanged: too few
    windows overlap the chain)."""
    lv = chain_level(rolls, t_ns, gdir_body)
    if lv is None:
        return list(rolls), None
    segs = chain_segments(rolls)
    if len(segs) == 1:
        return relevel_chain(rolls, lv), lv
    out: list[RollMeasurement] = []
    for seg in segs:
        lv_s = chain_level(seg, t_ns, gdir_body)
        out.extend(relevel_chain(seg, lv_s if lv_s is not None and lv_s.n_windows >= SEGMENT_MIN_WINDOWS else lv))
    return out, lv


def level_chain(imu: ImuArrays, rolls: Sequence[RollMeasurement], *, cfg: EstimatorConfig | None = None,
                odom: Sequence[tuple[int, float]] = (), R_body_from_imu: np.ndarray | None = None,
                p_imu_in_body_m: np.ndarray | None = None) -> tuple[list[RollMeasurement], ChainLevel | None]:
    """The chain re-levelled against the accelerometer over the whole recording (offline): the paper's initial
    angle theta_0 chosen by averaging the (calibrated: ``cfg.imu.accel_bias_m_s2``) accelerometer over every
    window of the drive instead of the first second, the chain removing the attitude changes between windows;
    each segment between the tracker's re-anchors is levelled on its own (:func:`level_segments`). Returns the
    measurements unchanged and None when too few windows overlap the chain; else the whole chain's fit."""
    cfg = cfg or EstimatorConfig()
    tw, gw = accel_gravity_windows(imu, R_body_from_imu=R_body_from_imu, p_imu_in_body_m=p_imu_in_body_m, odom=odom,
                                   accel_bias_m_s2=cfg.imu.accel_bias_m_s2)
    return level_segments(rolls, tw, gw)


def levelled_offline(imu: ImuArrays, rolls: Sequence[RollMeasurement], *, cfg: EstimatorConfig | None = None,
                     odom: Sequence[tuple[int, float]] = (), R_body_from_imu: np.ndarray | None = None,
                     p_imu_in_body_m: np.ndarray | None = None,
                     latency_s: float | None = None) -> tuple[Series, Series, ChainLevel | None]:
    """The two offline estimators with the re-levelled chain (:func:`level_chain`): ``(vision, smoothed,
    level)``; the smoothed one re-runs the fused filter over the re-levelled measurements (the causal fused
    output cannot use them: the levelling needs the whole recording). ``rolls``: every tracker result in
    capture order, failed ones included (they carry the re-anchor events the filter uses)."""
    cfg = cfg or EstimatorConfig()
    kw = {"cfg": cfg, "odom": odom, "R_body_from_imu": R_body_from_imu, "p_imu_in_body_m": p_imu_in_body_m}
    lev, lv = level_chain(imu, rolls, **kw)  # type: ignore[arg-type]
    _, est = run_filter(imu, lev, use_vision=True, latency_s=latency_s, store_history=True,
                        **kw)  # type: ignore[arg-type]
    return vision_series(lev, cfg, level_sigma_rad=None if lv is None else lv.sigma_rad), smoothed_series(est), lv


def run_all(imu: ImuArrays, rolls: Sequence[RollMeasurement], *, cfg: EstimatorConfig | None = None,
            odom: Sequence[tuple[int, float]] = (), R_body_from_imu: np.ndarray | None = None,
            p_imu_in_body_m: np.ndarray | None = None, latency_s: float | None = None,
            relevel: bool = False) -> OfflineResult:
    """All four estimators of one recording. ``relevel``: the offline ``vision`` and ``smoothed`` estimators use
    the chain re-levelled against the accelerometer (:func:`levelled_offline`); ``imu`` and ``fused`` stay
    causal."""
    cfg = cfg or EstimatorConfig()
    kw = {"cfg": cfg, "odom": odom, "R_body_from_imu": R_body_from_imu, "p_imu_in_body_m": p_imu_in_body_m}
    imu_states, _ = run_filter(imu, (), use_vision=False, **kw)  # type: ignore[arg-type]
    fused_states, est = run_filter(imu, rolls, use_vision=True, latency_s=latency_s, store_history=True,
                                   **kw)  # type: ignore[arg-type]
    if relevel:
        vis, smo, _ = levelled_offline(imu, rolls, latency_s=latency_s, **kw)  # type: ignore[arg-type]
    else:
        vis, smo = vision_series(rolls, cfg), smoothed_series(est)
    series = {"vision": vis, "imu": _series("imu", imu_states), "fused": _series("fused", fused_states),
              "smoothed": smo}
    return OfflineResult(series, fused_states, imu_states)


def states_series(name: str, states: Sequence[EstimatorState]) -> Series:
    """A :class:`Series` of estimator outputs."""
    return _series(name, states)


# -------------------------------------------------------------------------------------------------------------
# IMU-rate output (output predictor)
# -------------------------------------------------------------------------------------------------------------

IMU_RATE_FLAGS_KEPT = FLAG_INITIALISING | FLAG_STANDSTILL | FLAG_ACCEL_LOWPASS
"""Flags of a step that also describe the IMU-rate rows propagated from it (the others are events of the step)."""


def _accepted_imu(imu: ImuArrays, R: np.ndarray, cfg: EstimatorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Mask of the samples :class:`~fusion.estimator.Estimator` integrates (finite, within the configured ranges,
    stamp above every earlier accepted one) and their gyro in base_link."""
    g = imu.gyro_rad_s @ R.T
    g2 = np.einsum("ij,ij->i", imu.gyro_rad_s, imu.gyro_rad_s)
    a2 = np.einsum("ij,ij->i", imu.accel_m_s2, imu.accel_m_s2)
    with np.errstate(invalid="ignore"):
        valid = (g2 <= cfg.imu.gyro_range_rad_s**2) & (a2 <= cfg.imu.accel_range_m_s2**2)
    t = imu.t_ns
    tv = np.where(valid, t, np.iinfo(np.int64).min)
    prev_max = np.concatenate([[np.iinfo(np.int64).min], np.maximum.accumulate(tv)[:-1]]) if len(t) else tv
    return valid & (t > prev_max), g


def _rotate_up(u: np.ndarray, th: np.ndarray) -> np.ndarray:
    """``exp(-[th]x) u`` row-wise: the body-frame up direction after the body turned by the rotation vector ``th``
    (rad), as in :func:`fusion.ekf.transition`."""
    a2 = np.einsum("ij,ij->i", th, th)
    small = a2 < 1e-12
    a = np.sqrt(np.where(small, 1.0, a2))
    c1 = np.where(small, 1.0 - a2 / 6.0, np.sin(a) / a)
    c2 = np.where(small, 0.5 - a2 / 24.0, (1.0 - np.cos(a)) / np.where(small, 1.0, a2))
    txu = np.cross(th, u)
    return u - c1[:, None] * txu + c2[:, None] * np.cross(th, txu)


def imu_rate_attitude(states: Sequence[EstimatorState], imu: ImuArrays, *, R_body_from_imu: np.ndarray | None = None,
                      cfg: EstimatorConfig | None = None, name: str = "imu_rate") -> Series:
    """The filter's attitude at every IMU sample, causally (vectorised over a whole run).

    At a sample whose stamp is a step's stamp the row is that step's output unchanged. At a sample after step
    ``s`` (stamp ``t_s``) and before the next one, the instantaneous attitude is step ``s``'s posterior
    ``(roll_inst_rad, pitch_inst_rad)`` propagated with the gyro samples since ``t_s``: each sample's
    bias-corrected rate (the posterior ``gyro_bias_rad_s`` of step ``s``, base_link) times the part after ``t_s``
    of the interval since the previous accepted sample (the estimator's convention: a sample's rate covers the
    interval that ends at its stamp) is a rotation vector, and the body-frame up direction is rotated by it
    exactly as :func:`fusion.ekf.transition` does. The vibration-free ``roll_rad``/``pitch_rad`` subtract step
    ``s``'s vibration estimate (``roll_inst_rad - roll_rad``, held); ``yaw_rad`` goes on with the Z-Y-X Euler
    rate of each sample; the sigmas are step ``s``'s (no covariance is propagated: within one filter period the
    growth is negligible). Only samples up to each row are used.

    Rows: one per IMU sample the estimator accepts (finite, within ``cfg.imu`` ranges, increasing stamp) at or
    after the first state's stamp; rejected samples and samples before the first state are absent. A sample
    more than ``cfg.timing.max_gap_s`` after the previous one is not integrated (its rate is unknown; flag
    ``FLAG_GAP``); after a gap above ``cfg.timing.reset_gap_s`` (the filter re-initialises) the rows are NaN until
    the next state. ``flags``: a step's own flags at its stamp, else its ``IMU_RATE_FLAGS_KEPT`` bits.

    Parameters
    ----------
    states : the step outputs in order (e.g. :func:`run_filter`'s), each at or after the previous one.
    imu : the IMU samples in the IMU frame, in arrival order (those the states were computed from).
    R_body_from_imu : the IMU mount (identity if None), as given to the estimator.
    cfg : the estimator's configuration (ranges and gap thresholds; default :class:`EstimatorConfig`).
    """
    cfg = cfg or EstimatorConfig()
    R = np.eye(3) if R_body_from_imu is None else np.asarray(R_body_from_imu, dtype=float)
    acc, g_all = _accepted_imu(imu, R, cfg)
    t_all = imu.t_ns[acc]
    g_all = g_all[acc]
    n_all = len(t_all)
    ts = np.array([s.t_ns for s in states], dtype=np.int64)
    if len(ts) and np.any(np.diff(ts) < 0):
        raise ValueError("imu_rate_attitude: state stamps decrease")
    # the last state of equal stamps wins (searchsorted 'right')
    seg_all = np.searchsorted(ts, t_all, side="right") - 1 if len(ts) else np.full(n_all, -1)
    keep = seg_all >= 0
    dt_prev_ns = np.diff(t_all, prepend=t_all[0] if n_all else 0)
    t_prev_all = t_all - dt_prev_ns
    t, g, seg = t_all[keep], g_all[keep], seg_all[keep]
    dtp_ns = dt_prev_ns[keep]
    n = len(t)
    nan = np.full(n, np.nan)
    if n == 0:
        e = np.array([])
        return Series(name, t.copy(), e, e, e, e, e, e, e, e, np.array([], dtype=np.int64))
    col = {f: np.array([getattr(s, f) for s in states], dtype=float)
           for f in ("roll_rad", "pitch_rad", "yaw_rad", "sigma_roll_rad", "sigma_pitch_rad", "sigma_yaw_rad",
                     "roll_inst_rad", "pitch_inst_rad")}
    bias = np.array([s.gyro_bias_rad_s for s in states], dtype=float).reshape(-1, 3)
    sflags = np.array([s.flags for s in states], dtype=np.int64)
    t_seg = ts[seg]
    at_state = t == t_seg
    gap = dtp_ns > int(round(cfg.timing.max_gap_s * NS_PER_S))
    dead_start = (dtp_ns > int(round(cfg.timing.reset_gap_s * NS_PER_S))) & ~at_state
    dte_s = np.where(gap | at_state, 0.0, (t - np.maximum(t_prev_all[keep], t_seg)) * 1e-9)
    theta = (g - bias[seg]) * dte_s[:, None]
    # up direction of each segment's state, then propagated sample by sample within every segment at once
    ri, pi = col["roll_inst_rad"], col["pitch_inst_rad"]
    u_state = gravity_dir_body_batch(ri, pi)
    starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
    lengths = np.diff(np.r_[starts, n])
    up = np.empty((n, 3))
    yaw = np.empty(n)
    dead = np.zeros(n, dtype=bool)
    u = u_state[seg[starts]]
    y = col["yaw_rad"][seg[starts]]
    dd = np.zeros(len(starts), dtype=bool)
    for j in range(int(lengths.max())):
        act = np.flatnonzero(lengths > j)
        k = starts[act] + j
        u_new = _rotate_up(u[act], theta[k])
        u_new /= np.linalg.norm(u_new, axis=1, keepdims=True)
        r_k = np.arctan2(u_new[:, 1], u_new[:, 2])
        p_k = np.arctan2(-u_new[:, 0], np.hypot(u_new[:, 1], u_new[:, 2]))
        w = theta[k]
        y[act] = y[act] + (w[:, 1] * np.sin(r_k) + w[:, 2] * np.cos(r_k)) / np.maximum(np.cos(p_k), 1e-3)
        u[act] = u_new
        dd[act] |= dead_start[k]
        up[k] = u_new
        yaw[k] = y[act]
        dead[k] = dd[act]
    roll_i = np.arctan2(up[:, 1], up[:, 2])
    pitch_i = np.arctan2(-up[:, 0], np.hypot(up[:, 1], up[:, 2]))
    # at a state's own stamp: its output unchanged (no rounding through the up vector)
    roll_i[at_state] = ri[seg[at_state]]
    pitch_i[at_state] = pi[seg[at_state]]
    vib_r = ri - col["roll_rad"]
    vib_p = pi - col["pitch_rad"]
    roll = np.arctan2(np.sin(roll_i - vib_r[seg]), np.cos(roll_i - vib_r[seg]))
    pitch = pitch_i - vib_p[seg]
    roll[at_state] = col["roll_rad"][seg[at_state]]
    pitch[at_state] = col["pitch_rad"][seg[at_state]]
    yaw = np.arctan2(np.sin(yaw), np.cos(yaw))
    yaw[at_state] = col["yaw_rad"][seg[at_state]]
    flags = np.where(at_state, sflags[seg], (sflags[seg] & IMU_RATE_FLAGS_KEPT) | np.where(gap, FLAG_GAP, 0))
    out = [roll, pitch, yaw, col["sigma_roll_rad"][seg], col["sigma_pitch_rad"][seg], col["sigma_yaw_rad"][seg],
           roll_i, pitch_i]
    dead &= ~at_state
    if dead.any():
        out = [np.where(dead, nan, a) for a in out]
    roll, pitch, yaw, sigma_roll, sigma_pitch, sigma_yaw, roll_i, pitch_i = out
    return Series(name, t.copy(), roll, pitch, yaw, sigma_roll, sigma_pitch, sigma_yaw, roll_i, pitch_i,
                  flags.astype(np.int64))


@dataclass(frozen=True, slots=True)
class ImuRateAttitude:
    """One IMU-rate output row (rad): vibration-free and instantaneous roll/pitch, as in :func:`imu_rate_attitude`."""

    t_ns: int
    roll_rad: float
    pitch_rad: float
    roll_inst_rad: float
    pitch_inst_rad: float


class ImuRateOutput:
    """Streaming form of :func:`imu_rate_attitude` for embedding beside an :class:`Estimator` (same numbers).

    Feed every IMU sample *after* the estimator, with what ``Estimator.feed_imu`` returned for it::

        st = est.feed_imu(t_ns, gyro, accel)
        att = out.feed(t_ns, gyro, accel, st)   # None before the first state and for rejected samples

    Costs one small rotation per sample; the estimator is not touched.
    """

    def __init__(self, cfg: EstimatorConfig | None = None, *, R_body_from_imu: np.ndarray | None = None) -> None:
        self.cfg = cfg = cfg or EstimatorConfig()
        self._R = np.eye(3) if R_body_from_imu is None else np.asarray(R_body_from_imu, dtype=float)
        self._g2max = cfg.imu.gyro_range_rad_s**2
        self._a2max = cfg.imu.accel_range_m_s2**2
        self._gap_ns = int(round(cfg.timing.max_gap_s * NS_PER_S))
        self._reset_ns = int(round(cfg.timing.reset_gap_s * NS_PER_S))
        self._t_last: int | None = None
        self._state: EstimatorState | None = None
        self._u = np.zeros((1, 3))
        self._dead = False

    def feed(self, t_ns: int, gyro_rad_s: Sequence[float], accel_m_s2: Sequence[float],
             state: EstimatorState | None) -> ImuRateAttitude | None:
        if state is not None and (self._state is None or state.t_ns >= self._state.t_ns):
            self._state = state
            r, p = state.roll_inst_rad, state.pitch_inst_rad
            self._u = gravity_dir_body(r, p)[None, :]
            self._dead = False
        g = np.asarray(gyro_rad_s, dtype=float)
        a = np.asarray(accel_m_s2, dtype=float)
        g2, a2 = float(g @ g), float(a @ a)
        if not (g2 <= self._g2max and a2 <= self._a2max) or (self._t_last is not None and t_ns <= self._t_last):
            return None
        t_prev = t_ns if self._t_last is None else self._t_last
        self._t_last = int(t_ns)
        st = self._state
        if st is None or st.t_ns > t_ns:
            return None
        if t_ns == st.t_ns:
            return ImuRateAttitude(int(t_ns), st.roll_rad, st.pitch_rad, st.roll_inst_rad, st.pitch_inst_rad)
        if t_ns - t_prev > self._reset_ns:
            self._dead = True
        if t_ns - t_prev <= self._gap_ns:
            th = (self._R @ g - np.asarray(st.gyro_bias_rad_s)) * ((t_ns - max(t_prev, st.t_ns)) * 1e-9)
            u = _rotate_up(self._u, th[None, :])
            self._u = u / np.linalg.norm(u)
        if self._dead:
            return ImuRateAttitude(int(t_ns), math.nan, math.nan, math.nan, math.nan)
        ux, uy, uz = self._u[0].tolist()
        ri, pi = math.atan2(uy, uz), math.atan2(-ux, math.hypot(uy, uz))
        r = wrap_angle_rad(ri - (st.roll_inst_rad - st.roll_rad))
        return ImuRateAttitude(int(t_ns), r, pi - (st.pitch_inst_rad - st.pitch_rad), ri, pi)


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


__all__ = ["ESTIMATORS", "FLAG_GAP", "IMU_RATE_FLAGS_KEPT", "ChainLevel", "ImuArrays", "ImuRateAttitude",
           "ImuRateOutput", "OfflineResult", "Series", "SyntheticScenario", "accel_gravity_windows", "chain_level",
           "imu_rate_attitude", "interp_at", "level_chain", "levelled_offline", "relevel_chain", "run_all",
           "run_filter", "smoothed_series", "states_series", "synthetic_scenario", "vision_series"]
