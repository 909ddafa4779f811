"""``fieldroll bench anchors``: our estimators side by side with the IMU filters a user would pick instead.

In one run, on the same samples, the tilt error (angle between the true and the estimated gravity direction,
:func:`fusion.conventions.tilt_error_rad`; RMSE, mean, max) and the roll error of

* **anchors** (bench extra ``.[bench]``, defaults everywhere): VQF (``vqf``, 6D), x-io Fusion (``imufusion``,
  ``Ahrs`` with default settings at the log's rate), ``ahrs``' Madgwick, Mahony and EKF;
* **ours** (:mod:`fusion.offline`, default :class:`fusion.config.EstimatorConfig`): ``imu`` (gyro +
  accelerometer, no camera) and, on simulated field logs, ``fused`` (camera + IMU, causal) and ``vision``
  (the seed paper's registration chain alone), taken from :func:`tools.replay` when it is available;
  ``imu_lowpass`` is the ``imu`` estimator with the accelerometer's low-pass path from the first window on
  (:meth:`fusion.config.AccelUpdate.lowpass`; the default ``auto`` mode switches to it by itself once the window
  path rejects many windows, which it does on BROAD but not on EuRoC or the simulated tractor),

on the real BROAD trials 07, 16, 21 (evaluated over BROAD's movement mask), EuRoC V1_01_easy and simulated
field logs (``tools.simulator``, several seeds). The BROAD logs are imported with the importer's gyro
re-alignment (:data:`tools.importers.broad.BROAD_GYRO_LAG_SAMPLES`: BROAD's gyro lags its accelerometer and motion
capture by about one sample; ``--broad-gyro-lag-samples 0`` imports the data as published), so every estimator,
anchors and ours, gets the same re-aligned samples. Inputs come from the imported/simulated MCAP logs (IMU as
recorded, rotated into base_link with the log's ``/tf_static``), so every estimator sees the same samples.

Evaluation points are the truth points (``/truth/inclinometer``) with a finite reference, at least
``--warmup-s`` after the first IMU sample, inside the importer's evaluation intervals when it wrote some.
Estimates are taken at the truth stamp: anchors output at every IMU sample (BROAD truth stamps *are* sample
stamps), and so do our rows (:func:`fusion.offline.imu_rate_attitude`: the latest 20 ms filter step's posterior
propagated causally with the gyro samples since, PX4 EKF2's output predictor), so the comparison is like for
like; between IMU samples (EuRoC, simulated inclinometer) the gravity direction is interpolated linearly
between the two outputs around the stamp. The ``*_50hz`` rows (``imu_50hz``, ``imu_inst_50hz``,
``fused_inst_50hz``, ...) are the same estimators evaluated from their 20 ms step outputs only, interpolated
to the truth stamps (the rows' meaning before the IMU-rate output existed; kept so that nothing is hidden).

Our filter separates the vehicle's attitude (vibration-free, what a level ruler reads: ``imu``/``fused``)
from the instantaneous one (``imu_inst``/``fused_inst``). Motion capture (BROAD, EuRoC) measures the
instantaneous orientation, so ``imu_inst`` is the like-for-like row there; the simulated inclinometer
reads the vibration-free attitude, so ``imu``/``fused`` are the like-for-like rows there.

The NaN poisoning table (skipped with ``--no-nan``): each estimator gets 20 s of a still, tilted IMU with ONE
sample set to NaN at 10 s; the table says whether it raises, stays NaN for good, or recovers, and its tilt error
1 s and 9 s after the NaN.
"""

from __future__ import annotations

import argparse
import math
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fusion.conventions import (
    GRAVITY_M_S2,
    gravity_dir_body,
    gravity_dir_body_batch,
    roll_pitch_from_accel,
    tilt_error_rad,
    wrap_angle_rad,
)

HELP = "tilt error of VQF, imufusion, ahrs Madgwick/Mahony/EKF and ours on BROAD, EuRoC and simulated logs"
EXAMPLE = "fieldroll bench anchors --workdir /tmp/anchors --json > anchors.json"

ANCHOR_NAMES = ("vqf", "imufusion", "madgwick", "mahony", "ekf")
BROAD_TRIALS = ("07_undisturbed_fast_rotation_B", "16_undisturbed_fast_translation_B", "21_undisturbed_fast_combined")
DEFAULT_SIM_SEEDS = (0, 1, 2)
DEFAULT_SIM_DURATION_S = 60.0
DEFAULT_WARMUP_S = 1.0


# -------------------------------------------------------------------------------------------------------------
# Recordings
# -------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Recording:
    """One log's inputs and truth as arrays.

    ``gyro_imu_rad_s``/``accel_imu_m_s2`` (N, 3) are as recorded (IMU frame); ``R_base_from_imu`` from
    ``/tf_static``; ``truth_*`` at the truth stamps (rad, NaN = no reference); ``eval_intervals_ns`` from the
    importer's metadata (``None``: everywhere); ``odom`` = (t_ns, speed_m_s) pairs when the log has /odom.
    ``truth_kind``: ``instantaneous`` (motion capture) or ``vehicle`` (vibration-free inclinometer).
    """

    name: str
    kind: str
    path: str
    t_ns: np.ndarray
    gyro_imu_rad_s: np.ndarray
    accel_imu_m_s2: np.ndarray
    R_base_from_imu: np.ndarray
    truth_t_ns: np.ndarray
    truth_roll_rad: np.ndarray
    truth_pitch_rad: np.ndarray
    truth_kind: str
    eval_intervals_ns: list[tuple[int, int]] | None = None
    odom: list[tuple[int, float]] = field(default_factory=list)

    @property
    def gyro_body_rad_s(self) -> np.ndarray:
        return self.gyro_imu_rad_s @ self.R_base_from_imu.T

    @property
    def accel_body_m_s2(self) -> np.ndarray:
        return self.accel_imu_m_s2 @ self.R_base_from_imu.T

    def eval_mask(self, warmup_s: float = DEFAULT_WARMUP_S) -> np.ndarray:
        """Truth points to evaluate on (finite reference, after warm-up, inside the evaluation intervals)."""
        t = self.truth_t_ns
        m = np.isfinite(self.truth_roll_rad) & np.isfinite(self.truth_pitch_rad)
        m &= t >= self.t_ns[0] + int(warmup_s * 1e9)
        m &= t <= self.t_ns[-1]
        if self.eval_intervals_ns is not None:
            inside = np.zeros(len(t), dtype=bool)
            for a, b in self.eval_intervals_ns:
                inside |= (t >= a) & (t <= b)
            m &= inside
        return m


def load_recording(path: str | os.PathLike[str], name: str, kind: str, truth_kind: str) -> Recording:
    """Read a field log (contract topics) into a :class:`Recording`."""
    from fusion.conventions import R_from_quat_xyzw
    from logs import contract as c
    from logs.reader import LogReader
    from tools.importers.common import eval_intervals_ns

    rd = LogReader(path)
    t, g, a, tt, tr, tp, od = [], [], [], [], [], [], []
    R = None
    for r in rd.records([c.TOPIC_IMU, c.TOPIC_TRUTH, c.TOPIC_TF_STATIC, c.TOPIC_ODOM]):
        if r.topic == c.TOPIC_IMU:
            t.append(r.t_ns)
            g.append(r.value.gyro_rad_s)
            a.append(r.value.accel_m_s2)
        elif r.topic == c.TOPIC_TRUTH:
            tt.append(r.t_ns)
            tr.append(r.value.x)
            tp.append(r.value.y)
        elif r.topic == c.TOPIC_TF_STATIC:
            for tf in r.value:
                if tf.parent == c.FRAME_BASE and tf.child == c.FRAME_IMU:
                    R = R_from_quat_xyzw(tf.quat_xyzw)
        elif r.topic == c.TOPIC_ODOM:
            od.append((r.t_ns, r.value.speed_m_s))
    if not t:
        raise ValueError(f"{path}: topic {c.TOPIC_IMU}: no IMU samples")
    if not tt:
        raise ValueError(f"{path}: topic {c.TOPIC_TRUTH}: no truth points")
    if R is None:
        R = np.eye(3)
    return Recording(
        name=name, kind=kind, path=os.fspath(path), t_ns=np.array(t, dtype=np.int64), gyro_imu_rad_s=np.array(g),
        accel_imu_m_s2=np.array(a), R_base_from_imu=R, truth_t_ns=np.array(tt, dtype=np.int64),
        truth_roll_rad=np.array(tr), truth_pitch_rad=np.array(tp), truth_kind=truth_kind,
        eval_intervals_ns=eval_intervals_ns(rd.stats.metadata), odom=od,
    )


# -------------------------------------------------------------------------------------------------------------
# Anchors: (t_ns, gyro_body_rad_s, accel_body_m_s2) -> estimated up direction in the body at every sample
# -------------------------------------------------------------------------------------------------------------
def up_from_quat_wxyz(q_wxyz: np.ndarray) -> np.ndarray:
    """Body-frame up direction ``R^T e_z`` of orientations ``R_world_from_body`` given as [w, x, y, z] rows
    (world z up). NaN rows stay NaN (no exception)."""
    q = np.asarray(q_wxyz, dtype=float).reshape(-1, 4)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.column_stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])


def _rate_hz(t_ns: np.ndarray) -> float:
    return 1e9 / float(np.median(np.diff(t_ns)))


def run_vqf(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """VQF (Laidig and Seel 2023) with its defaults, 6D output."""
    from vqf import VQF

    v = VQF(1.0 / _rate_hz(t_ns))
    out = v.updateBatch(np.ascontiguousarray(gyro, dtype=float), np.ascontiguousarray(accel, dtype=float))
    return up_from_quat_wxyz(out["quat6D"])


def run_imufusion(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """x-io Fusion ``Ahrs`` with default ``AhrsSettings`` except ``sample_rate``; dt from the stamps; deg/s, g."""
    import imufusion

    ahrs = imufusion.Ahrs()
    ahrs.set_settings(imufusion.AhrsSettings(sample_rate=_rate_hz(t_ns)))
    dt = np.diff(t_ns, prepend=t_ns[0] - int(round(1e9 / _rate_hz(t_ns)))) / 1e9
    g_dps = np.degrees(gyro)
    a_g = accel / GRAVITY_M_S2
    out = np.empty((len(t_ns), 4))
    for i in range(len(t_ns)):
        ahrs.set_sample_period(float(dt[i]))
        ahrs.update_no_magnetometer(g_dps[i], a_g[i])
        out[i] = ahrs.get_quaternion()
    return up_from_quat_wxyz(out)


def _run_ahrs(cls_name: str, t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
    import ahrs.filters

    cls = getattr(ahrs.filters, cls_name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        f = cls(gyr=np.asarray(gyro, dtype=float), acc=np.asarray(accel, dtype=float), frequency=_rate_hz(t_ns))
    return up_from_quat_wxyz(f.Q)


def run_madgwick(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """``ahrs.filters.Madgwick`` defaults (gain 0.033 without magnetometer)."""
    return _run_ahrs("Madgwick", t_ns, gyro, accel)


def run_mahony(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """``ahrs.filters.Mahony`` defaults (k_P 1.0, k_I 0.3)."""
    return _run_ahrs("Mahony", t_ns, gyro, accel)


def run_ekf(t_ns: np.ndarray, gyro: np.ndarray, accel: np.ndarray) -> np.ndarray:
    """``ahrs.filters.EKF`` defaults (frame NED; its quaternion's ``R^T e_z`` is the body up direction, checked
    on a still tilted IMU in tests/test_anchors.py)."""
    return _run_ahrs("EKF", t_ns, gyro, accel)


ANCHORS: dict[str, Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]] = {
    "vqf": run_vqf, "imufusion": run_imufusion, "madgwick": run_madgwick, "mahony": run_mahony, "ekf": run_ekf,
}


def anchor_versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("vqf", "imufusion", "ahrs"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "missing"
    return out


# -------------------------------------------------------------------------------------------------------------
# Ours (adapter over fusion.offline / tools.replay)
# -------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Estimate:
    """An estimator's up direction in the body (N, 3) at its output stamps (N,)."""

    t_ns: np.ndarray
    up_body: np.ndarray


up_from_roll_pitch = gravity_dir_body_batch
"""Up direction (unit gravity direction) in the body frame of arrays of roll and pitch, (N, 3)."""


def run_ours_imu(rec: Recording, cfg: Any = None, name: str = "imu") -> dict[str, Estimate]:
    """Our ``imu`` estimator (gyro + accelerometer, + odometry when the log has it) with ``cfg`` (default:
    the default :class:`fusion.config.EstimatorConfig`).

    Returns ``<name>`` (vibration-free vehicle attitude) and ``<name>_inst`` (instantaneous attitude) at every
    IMU sample, and the same two at the 20 ms filter steps only as ``<name>_50hz``/``<name>_inst_50hz``
    (see :func:`_states_estimates`)."""
    from fusion.offline import ImuArrays, run_filter

    states, _ = run_filter(ImuArrays(rec.t_ns, rec.gyro_imu_rad_s, rec.accel_imu_m_s2), (), cfg=cfg,
                           use_vision=False, odom=rec.odom, R_body_from_imu=rec.R_base_from_imu)
    return _states_estimates(states, name, rec, cfg)


def lowpass_config() -> Any:
    """The estimator config of the ``imu_lowpass`` rows: defaults with the accelerometer's low-pass profile
    (:meth:`fusion.config.AccelUpdate.lowpass`)."""
    from fusion.config import AccelUpdate, EstimatorConfig

    return EstimatorConfig(accel=AccelUpdate.lowpass())


def _states_estimates(states: list[Any], name: str, rec: Recording, cfg: Any = None) -> dict[str, Estimate]:
    """``<name>``/``<name>_inst``: the IMU-rate output (:func:`fusion.offline.imu_rate_attitude` of the step
    outputs over the recording's IMU samples, ``cfg`` the estimator's configuration); ``<name>_50hz``/
    ``<name>_inst_50hz``: the step outputs themselves (every ``timing.filter_period_s``)."""
    from fusion.offline import ImuArrays, imu_rate_attitude

    t = np.array([s.t_ns for s in states], dtype=np.int64)
    r = np.array([s.roll_rad for s in states])
    p = np.array([s.pitch_rad for s in states])
    ri = np.array([s.roll_inst_rad for s in states])
    pi = np.array([s.pitch_inst_rad for s in states])
    fast = imu_rate_attitude(states, ImuArrays(rec.t_ns, rec.gyro_imu_rad_s, rec.accel_imu_m_s2),
                             R_body_from_imu=rec.R_base_from_imu, cfg=cfg)
    return {name: Estimate(fast.t_ns, up_from_roll_pitch(fast.roll_rad, fast.pitch_rad)),
            f"{name}_inst": Estimate(fast.t_ns, up_from_roll_pitch(fast.roll_inst_rad, fast.pitch_inst_rad)),
            f"{name}_50hz": Estimate(t, up_from_roll_pitch(r, p)),
            f"{name}_inst_50hz": Estimate(t, up_from_roll_pitch(ri, pi))}


def run_ours(rec: Recording, *, vision: bool) -> dict[str, Estimate]:
    """Our estimators exactly as ``fieldroll replay`` runs them (:func:`tools.replay.compute_estimates` on the
    log, default :class:`tools.replay.ReplayConfig`, mounts from the log's ``/tf_static``).

    Returns ``imu``/``imu_inst`` and, with ``vision``, ``fused``/``fused_inst`` at every IMU sample (each with
    its ``*_50hz`` step-output rows), ``smoothed`` (at the steps: offline, not an IMU-rate output) and
    ``vision`` (the registration chain alone, at its frames)."""
    from fusion.offline import vision_series
    from tools.replay import ReplayConfig, compute_estimates

    cfg = ReplayConfig()
    res = compute_estimates(rec.path, cfg, run_vision=vision)
    est = _states_estimates(res.imu_states, "imu", rec, cfg.estimator)
    if vision:
        est.update(_states_estimates(res.fused_states, "fused", rec, cfg.estimator))
        sm = res.smoothed
        est["smoothed"] = Estimate(np.asarray(sm.t_ns, dtype=np.int64), up_from_roll_pitch(sm.roll_rad, sm.pitch_rad))
        vs = vision_series(res.vision, cfg.estimator)
        est["vision"] = Estimate(np.asarray(vs.t_ns, dtype=np.int64), up_from_roll_pitch(vs.roll_rad, vs.pitch_rad))
    return est


# -------------------------------------------------------------------------------------------------------------
# Evaluation
# -------------------------------------------------------------------------------------------------------------
def sample_at(est: Estimate, t_query_ns: np.ndarray) -> np.ndarray:
    """The estimate's up direction at ``t_query_ns``: exact where a stamp matches, else linear interpolation of
    the up vector between the two outputs around it (renormalised); within one (median) output period beyond
    either end of the output span, the nearest output; NaN further out."""
    t = est.t_ns
    u = est.up_body
    out = np.full((len(t_query_ns), 3), np.nan)
    if len(t) == 0:
        return out
    period = int(np.median(np.diff(t))) if len(t) > 1 else 0
    before = (t_query_ns < t[0]) & (t_query_ns >= t[0] - period)
    after = (t_query_ns > t[-1]) & (t_query_ns <= t[-1] + period)
    out[before] = u[0]
    out[after] = u[-1]
    j = np.searchsorted(t, t_query_ns, side="left")
    exact = (j < len(t)) & (t[np.minimum(j, len(t) - 1)] == t_query_ns)
    out[exact] = u[j[exact]]
    inner = ~exact & (j > 0) & (j < len(t))
    if inner.any():
        j1 = j[inner]
        j0 = j1 - 1
        w = ((t_query_ns[inner] - t[j0]) / (t[j1] - t[j0]).astype(float))[:, None]
        v = (1 - w) * u[j0] + w * u[j1]
        with np.errstate(invalid="ignore", divide="ignore"):
            out[inner] = v / np.linalg.norm(v, axis=1, keepdims=True)
    return out


@dataclass(frozen=True, slots=True)
class ErrorStats:
    """Errors at the evaluation points, deg. ``n`` points with a finite estimate, ``n_missing`` without one
    (an estimator that went NaN or had no output yet): the statistics are over the ``n`` points only."""

    n: int
    n_missing: int
    tilt_rmse_deg: float
    tilt_mean_deg: float
    tilt_max_deg: float
    roll_mean_abs_deg: float
    roll_max_abs_deg: float
    roll_rmse_deg: float

    def to_dict(self) -> dict[str, float | int]:
        return {k: getattr(self, k) for k in self.__slots__}  # type: ignore[attr-defined]


def error_stats(up_est: np.ndarray, roll_true_rad: np.ndarray, pitch_true_rad: np.ndarray) -> ErrorStats:
    """Tilt (:func:`fusion.conventions.tilt_error_rad`) and roll errors of estimated up directions."""
    ok = np.all(np.isfinite(up_est), axis=1)
    tilt, droll = [], []
    for u, rt, pt in zip(up_est[ok], roll_true_rad[ok], pitch_true_rad[ok], strict=True):
        re, pe = roll_pitch_from_accel(u)
        tilt.append(tilt_error_rad(float(rt), float(pt), re, pe))
        droll.append(wrap_angle_rad(re - float(rt)))
    n = int(ok.sum())
    if n == 0:
        nan = math.nan
        return ErrorStats(0, int(len(ok)), nan, nan, nan, nan, nan, nan)
    td = np.degrees(np.array(tilt))
    rd = np.abs(np.degrees(np.array(droll)))
    return ErrorStats(n, int((~ok).sum()), float(np.sqrt(np.mean(td**2))), float(td.mean()), float(td.max()),
                      float(rd.mean()), float(rd.max()), float(np.sqrt(np.mean(rd**2))))


def evaluate(rec: Recording, estimates: dict[str, Estimate], warmup_s: float = DEFAULT_WARMUP_S,
             ) -> dict[str, ErrorStats]:
    m = rec.eval_mask(warmup_s)
    tq = rec.truth_t_ns[m]
    return {name: error_stats(sample_at(e, tq), rec.truth_roll_rad[m], rec.truth_pitch_rad[m])
            for name, e in estimates.items()}


ERROR_BIN_ROWS = ("vqf", "imu_inst")
"""The rows of ``--error-bins`` (VQF against ours, the goal's pair)."""


def error_bins(rec: Recording, estimates: dict[str, Estimate], bin_s: float, names: tuple[str, ...] = ERROR_BIN_ROWS,
               warmup_s: float = DEFAULT_WARMUP_S) -> list[dict[str, Any]]:
    """Tilt RMSE over time: the evaluation points in consecutive ``bin_s`` s bins from the first IMU sample, per
    bin ``t0_s`` (bin start, s from the first sample), ``n`` and each row's ``<name>`` RMSE (deg) and
    ``<name>_share`` (its sum of squared errors in the bin over all points: the shares add up to the row's mean
    squared error, so the difference of two rows' shares says where one loses to the other). Rows missing from
    ``estimates`` are left out; bins without points too."""
    if bin_s <= 0.0:
        raise ValueError(f"bin_s: {bin_s!r} is not > 0")
    m = rec.eval_mask(warmup_s)
    tq = rec.truth_t_ns[m]
    t_s = (tq - rec.t_ns[0]) * 1e-9
    k = np.floor(t_s / bin_s).astype(np.int64)
    sq: dict[str, np.ndarray] = {}
    for name in names:
        if name not in estimates:
            continue
        up = sample_at(estimates[name], tq)
        gt = up_from_roll_pitch(rec.truth_roll_rad[m], rec.truth_pitch_rad[m])
        with np.errstate(invalid="ignore", divide="ignore"):
            c = np.sum(up * gt, axis=1) / np.linalg.norm(up, axis=1)
        sq[name] = np.degrees(np.arccos(np.clip(c, -1.0, 1.0))) ** 2  # NaN where the row has no estimate
    out = []
    n_all = len(tq)
    for b in np.unique(k):
        sel = k == b
        row: dict[str, Any] = {"t0_s": float(b * bin_s), "n": int(sel.sum())}
        for name, e2 in sq.items():
            v = e2[sel]
            ok = np.isfinite(v)
            row[name] = float(np.sqrt(v[ok].mean())) if ok.any() else None
            row[f"{name}_share"] = float(v[ok].sum() / n_all) if ok.any() else None
        out.append(row)
    return out


def run_anchors(rec: Recording, names: tuple[str, ...] = ANCHOR_NAMES) -> tuple[dict[str, Estimate],
                                                                                 dict[str, float], dict[str, str]]:
    """Every anchor on the recording's body-frame samples; (estimates, wall seconds, errors by name)."""
    g, a = rec.gyro_body_rad_s, rec.accel_body_m_s2
    est, wall, errors = {}, {}, {}
    for name in names:
        t0 = time.perf_counter()
        try:
            up = ANCHORS[name](rec.t_ns, g, a)
        except ModuleNotFoundError as e:
            errors[name] = f"not installed ({e.name}); pip install -e '.[bench]'"
            continue
        except Exception as e:  # an anchor failing on real data is a result, reported in the table
            errors[name] = f"{type(e).__name__}: {e}"
            continue
        wall[name] = time.perf_counter() - t0
        est[name] = Estimate(rec.t_ns, up)
    return est, wall, errors


# -------------------------------------------------------------------------------------------------------------
# Diagnostic (--diagnose-lp): the accelerometer low-pass alone, with a given gyro bias
# -------------------------------------------------------------------------------------------------------------
DIAG_LP_TAU_S = 3.0
"""Time constant of the diagnostic low-pass, s (VQF's default ``tauAcc``; cut-off sqrt(2) / (2 pi tau) Hz)."""


def lowpass_tilt(t_ns: np.ndarray, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray, bias_rad_s: np.ndarray, *,
                 tau_s: float = DIAG_LP_TAU_S, frame: str = "end") -> np.ndarray:
    """Up direction in the body (N, 3) from the accelerometer alone, low-passed in a gyro-integrated frame.

    The frame starts at the accelerometer's tilt of sample 0 and is integrated with ``gyro_rad_s - bias_rad_s``
    (body frame, (N, 3); ``bias_rad_s`` (N, 3) or (3,), e.g. an estimator's causal bias estimate; ``accel_m_s2``
    (N, 3) specific force), gyro sample k over [t_{k-1}, t_k].
    Accelerometer sample k is taken into that frame at the end of gyro sample k's interval (``frame="end"``,
    the order of a filter that integrates the gyro sample, then uses the accelerometer sample) or at its start
    (``"start"``), then a second-order Butterworth low-pass (cut-off ``sqrt(2) / (2 pi tau_s)`` Hz, started in
    the steady state of sample 0) and back into the body frame: the tilt is the low-passed vector's direction,
    fully trusted. Causal. This is a diagnostic, not an estimator of ours: with VQF's own bias estimate it
    reproduces VQF's 6D tilt on the BROAD trials (``--diagnose-lp``), which shows where VQF's accuracy comes
    from, and with our bias estimate it separates the bias estimation from the accelerometer fusion."""
    from scipy.signal import butter, lfilter, lfilter_zi
    from scipy.spatial.transform import Rotation

    if frame not in ("end", "start"):
        raise ValueError(f"frame: {frame!r} is not 'end' or 'start'")
    g = np.asarray(gyro_rad_s, dtype=float) - np.broadcast_to(np.asarray(bias_rad_s, dtype=float),
                                                              np.shape(gyro_rad_s))
    a = np.asarray(accel_m_s2, dtype=float)
    n = len(g)
    dt = np.diff(np.asarray(t_ns, dtype=np.int64), prepend=int(t_ns[0])) * 1e-9
    roll0, pitch0 = roll_pitch_from_accel(a[0])
    q = Rotation.from_euler("ZYX", [0.0, pitch0, roll0]).as_quat()  # x, y, z, w of R_frame_from_body
    inc = Rotation.from_rotvec(g * dt[:, None]).as_quat()
    qs = np.empty((n, 4))
    x, y, z, w = (float(v) for v in q)
    for k in range(n):  # q_k = q_{k-1} * inc_k (Hamilton, x y z w), plain floats
        bx, by, bz, bw = inc[k]
        x, y, z, w = (w * bx + x * bw + y * bz - z * by, w * by - x * bz + y * bw + z * bx,
                      w * bz + x * by - y * bx + z * bw, w * bw - x * bx - y * by - z * bz)
        qs[k] = (x, y, z, w)
    R = Rotation.from_quat(qs)
    R_acc = R if frame == "end" else R * Rotation.from_quat(inc).inv()
    f = R_acc.apply(a)
    fc_hz = math.sqrt(2.0) / (2.0 * math.pi * tau_s)
    b_, a_ = butter(2, fc_hz, fs=1.0 / float(np.median(dt[1:])))
    zi = lfilter_zi(b_, a_)
    lp = np.column_stack([lfilter(b_, a_, f[:, j], zi=zi * f[0, j])[0] for j in range(3)])
    up = R.inv().apply(lp)
    return up / np.linalg.norm(up, axis=1, keepdims=True)


def diagnose_lp(rec: Recording) -> dict[str, Estimate]:
    """The :func:`lowpass_tilt` rows of a recording: ``diag_lp_vqf_bias`` (VQF's bias estimate, frame "end"),
    ``diag_lp_our_bias`` / ``diag_lp_our_bias_start`` (our ``imu`` estimator's bias estimate, causal at its
    20 ms steps and interpolated linearly to the samples in between, i.e. up to one step ahead; frame "end" /
    "start")."""
    from vqf import VQF

    from fusion.offline import ImuArrays, run_filter

    g, a = rec.gyro_body_rad_s, rec.accel_body_m_s2
    out = VQF(1.0 / _rate_hz(rec.t_ns)).updateBatch(np.ascontiguousarray(g), np.ascontiguousarray(a))
    states, _ = run_filter(ImuArrays(rec.t_ns, rec.gyro_imu_rad_s, rec.accel_imu_m_s2), (), use_vision=False,
                           odom=rec.odom, R_body_from_imu=rec.R_base_from_imu)
    st = np.array([s.t_ns for s in states], dtype=np.int64)
    sb = np.array([s.gyro_bias_rad_s for s in states])
    ours = np.column_stack([np.interp(rec.t_ns, st, sb[:, j]) for j in range(3)])
    return {"diag_lp_vqf_bias": Estimate(rec.t_ns, lowpass_tilt(rec.t_ns, g, a, out["bias"])),
            "diag_lp_our_bias": Estimate(rec.t_ns, lowpass_tilt(rec.t_ns, g, a, ours)),
            "diag_lp_our_bias_start": Estimate(rec.t_ns, lowpass_tilt(rec.t_ns, g, a, ours, frame="start"))}


# -------------------------------------------------------------------------------------------------------------
# NaN poisoning
# -------------------------------------------------------------------------------------------------------------
NAN_RATE_HZ = 200.0
NAN_DURATION_S = 20.0
NAN_AT_S = 10.0
NAN_ROLL_DEG = 12.0
NAN_PITCH_DEG = -5.0
NAN_RECOVERED_TOL_DEG = 1.0


def still_tilted_imu(*, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """20 s of a still IMU at roll 12 deg, pitch -5 deg (200 Hz, small seeded noise), body frame."""
    rng = np.random.default_rng(seed)
    n = int(NAN_DURATION_S * NAN_RATE_HZ)
    t = (np.arange(n) * (1e9 / NAN_RATE_HZ)).astype(np.int64) + 1_000_000_000
    up = gravity_dir_body(math.radians(NAN_ROLL_DEG), math.radians(NAN_PITCH_DEG))
    accel = np.tile(up * GRAVITY_M_S2, (n, 1)) + rng.normal(0.0, 0.02, (n, 3))
    gyro = rng.normal(0.0, 0.002, (n, 3))
    return t, gyro, accel


def nan_behaviour(run: Callable[[np.ndarray, np.ndarray, np.ndarray], Estimate]) -> dict[str, Any]:
    """Feed one NaN sample (gyro and accel) into a still tilted IMU and classify what the estimator does."""
    t, g, a = still_tilted_imu()
    k = int(NAN_AT_S * NAN_RATE_HZ)
    g, a = g.copy(), a.copy()
    g[k] = np.nan
    a[k] = np.nan
    try:
        est = run(t, g, a)
    except Exception as e:  # the behaviour under test
        return {"behaviour": "raises", "detail": f"{type(e).__name__}: {e}", "tilt_1s_after_deg": None,
                "tilt_9s_after_deg": None}
    r, p = math.radians(NAN_ROLL_DEG), math.radians(NAN_PITCH_DEG)
    tq = np.array([t[k] + 1_000_000_000, t[k] + 9_000_000_000], dtype=np.int64)
    up = sample_at(est, tq)
    errs: list[float | None] = []
    for u in up:
        if np.all(np.isfinite(u)):
            re, pe = roll_pitch_from_accel(u)
            errs.append(math.degrees(tilt_error_rad(r, p, re, pe)))
        else:
            errs.append(None)
    tail = est.up_body[est.t_ns > t[k]]
    last_finite = len(tail) > 0 and bool(np.all(np.isfinite(tail[-1])))
    if not last_finite:
        beh = "NaN for good"
    elif errs[1] is not None and errs[1] < NAN_RECOVERED_TOL_DEG:
        beh = "recovers"
    else:
        beh = "finite but wrong"
    n_nan_out = int(np.sum(~np.all(np.isfinite(est.up_body), axis=1)))
    return {"behaviour": beh, "detail": f"{n_nan_out} NaN outputs", "tilt_1s_after_deg": errs[0],
            "tilt_9s_after_deg": errs[1]}


def _ours_on_arrays(which: str) -> Callable[[np.ndarray, np.ndarray, np.ndarray], Estimate]:
    def run(t: np.ndarray, g: np.ndarray, a: np.ndarray) -> Estimate:
        rec = Recording("nan", "synthetic", "", t, g, a, np.eye(3), t[:1], np.zeros(1), np.zeros(1), "vehicle")
        return run_ours_imu(rec)[which]
    return run


def _anchor_on_arrays(fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray],
                      ) -> Callable[[np.ndarray, np.ndarray, np.ndarray], Estimate]:
    def run(t: np.ndarray, g: np.ndarray, a: np.ndarray) -> Estimate:
        return Estimate(t, fn(t, g, a))
    return run


def nan_table(names: tuple[str, ...] = ANCHOR_NAMES) -> dict[str, dict[str, Any]]:
    """The poisoning table for every anchor and our ``imu`` estimator."""
    out: dict[str, dict[str, Any]] = {}
    for name in names:
        out[name] = nan_behaviour(_anchor_on_arrays(ANCHORS[name]))
    out["ours imu"] = nan_behaviour(_ours_on_arrays("imu"))
    return out


# -------------------------------------------------------------------------------------------------------------
# The benchmark
# -------------------------------------------------------------------------------------------------------------
def _default_data_dir() -> Path:
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def prepare_logs(data: Path, work: Path, *, sim_seeds: tuple[int, ...], sim_duration_s: float,
                 only: set[str] | None, broad_gyro_lag_samples: int | None = None) -> list[tuple[str, str, str, Path]]:
    """Import / simulate the logs into ``work`` (kept there: re-runs reuse them). Returns (name, kind,
    truth_kind, path) rows. ``broad_gyro_lag_samples``: the BROAD importer's gyro re-alignment (None: its
    default; another value is imported into its own file name)."""
    from tools.importers.broad import BROAD_GYRO_LAG_SAMPLES, import_broad
    from tools.importers.euroc import import_euroc

    work.mkdir(parents=True, exist_ok=True)
    here = Path(__file__).resolve().parents[1]
    importers_mtime = max(f.stat().st_mtime for f in (here / "importers").glob("*.py"))
    simulator_mtime = (here / "simulator.py").stat().st_mtime

    def stale(out: Path, code_mtime: float) -> bool:
        """A cached log older than the code that wrote it is re-made."""
        return not out.exists() or out.stat().st_mtime < code_mtime

    rows = []
    for trial in BROAD_TRIALS:
        name = f"BROAD {trial[:2]}"
        if only and "broad" not in only and name not in only:
            continue
        lag = BROAD_GYRO_LAG_SAMPLES if broad_gyro_lag_samples is None else int(broad_gyro_lag_samples)
        suffix = "" if lag == BROAD_GYRO_LAG_SAMPLES else f"_lag{lag}"
        out = work / f"broad_{trial[:2]}{suffix}.mcap"
        if stale(out, importers_mtime):
            import_broad(data / "broad_imu_attitude" / f"{trial}.mat", out, force=True, gyro_lag_samples=lag)
        rows.append((name, "broad", "instantaneous", out))
    if not only or "euroc" in only:
        out = work / "euroc_v1_01_easy.mcap"
        if stale(out, importers_mtime):
            import_euroc(data / "euroc_v1_01_easy", out, images=False, force=True)
        rows.append(("EuRoC V1_01_easy", "euroc", "instantaneous", out))
    if not only or "sim" in only:
        from tools.simulator import SimConfig, simulate

        for seed in sim_seeds:
            out = work / f"sim_seed{seed}_{int(sim_duration_s)}s.mcap"
            if stale(out, simulator_mtime):
                simulate(SimConfig(duration_s=sim_duration_s, seed=seed), out, force=True)
            rows.append((f"sim seed {seed}", "sim", "vehicle", out))
    return rows


def bench(data: Path, work: Path, *, sim_seeds: tuple[int, ...] = DEFAULT_SIM_SEEDS,
          sim_duration_s: float = DEFAULT_SIM_DURATION_S, warmup_s: float = DEFAULT_WARMUP_S,
          only: set[str] | None = None, with_nan: bool = True, progress: bool = False,
          broad_gyro_lag_samples: int | None = None, diagnose_lp_rows: bool = False,
          error_bin_s: float = 0.0) -> dict[str, Any]:
    from tools.common import progress as progress_bar

    t_start = time.perf_counter()
    from tools.importers.broad import BROAD_GYRO_LAG_SAMPLES

    logs = prepare_logs(data, work, sim_seeds=sim_seeds, sim_duration_s=sim_duration_s, only=only,
                        broad_gyro_lag_samples=broad_gyro_lag_samples)
    lag = BROAD_GYRO_LAG_SAMPLES if broad_gyro_lag_samples is None else int(broad_gyro_lag_samples)
    results = []
    pooled: dict[str, list[np.ndarray]] = {}
    for name, kind, truth_kind, path in progress_bar(logs, desc="anchors", enabled=progress, unit="log"):
        rec = load_recording(path, name, kind, truth_kind)
        est, wall, errors = run_anchors(rec)
        notes: list[str] = []
        t0 = time.perf_counter()
        try:
            est.update(run_ours(rec, vision=kind == "sim"))
        except Exception as e:  # our estimator failing on a log is a result: reported, the others still shown
            errors["ours"] = f"{type(e).__name__}: {e}"
        else:
            wall["imu" if kind != "sim" else "fused"] = time.perf_counter() - t0
            if kind == "sim":
                notes.append("ours: wall time of fused = the whole replay (vision tracker + imu + fused + smoothed)")
        t0 = time.perf_counter()
        try:  # the same imu estimator with the accelerometer's low-pass profile (a documented config)
            est.update(run_ours_imu(rec, lowpass_config(), "imu_lowpass"))
        except Exception as e:
            errors["imu_lowpass"] = f"{type(e).__name__}: {e}"
        else:
            wall["imu_lowpass"] = time.perf_counter() - t0
        if diagnose_lp_rows and kind == "broad":
            try:
                est.update(diagnose_lp(rec))
            except Exception as e:
                errors["diag_lp"] = f"{type(e).__name__}: {e}"
        stats = evaluate(rec, est, warmup_s)
        if kind == "sim":
            m = rec.eval_mask(warmup_s)
            for en, estimate in est.items():
                pooled.setdefault(en, []).append(np.column_stack(
                    [sample_at(estimate, rec.truth_t_ns[m]), rec.truth_roll_rad[m], rec.truth_pitch_rad[m]]))
        results.append({
            "name": name, "kind": kind, "path": os.fspath(path), "truth": truth_kind,
            "n_eval": int(rec.eval_mask(warmup_s).sum()), "imu_samples": int(len(rec.t_ns)),
            "duration_s": float((rec.t_ns[-1] - rec.t_ns[0]) / 1e9),
            "estimators": {k: v.to_dict() for k, v in stats.items()},
            "wall_s": wall, "errors": errors, "notes": notes,
        })
        if error_bin_s > 0.0 and kind in ("broad", "euroc"):
            results[-1]["error_bins"] = error_bins(rec, est, error_bin_s, warmup_s=warmup_s)
    if pooled:
        pooled_stats = {}
        for en, parts in pooled.items():
            arr = np.vstack(parts)
            pooled_stats[en] = error_stats(arr[:, :3], arr[:, 3], arr[:, 4]).to_dict()
        n = int(sum(len(p) for p in next(iter(pooled.values()))))
        results.append({"name": "sim (all seeds)", "kind": "sim", "path": "", "truth": "vehicle", "n_eval": n,
                        "estimators": pooled_stats, "wall_s": {}, "errors": {}, "notes": []})
    out: dict[str, Any] = {
        "command": "fieldroll bench anchors", "versions": anchor_versions(), "warmup_s": warmup_s,
        "sim": {"seeds": list(sim_seeds), "duration_s": sim_duration_s}, "broad_gyro_lag_samples": lag,
        "recordings": results,
        "goals": goals(results),
    }
    if with_nan:
        out["nan_table"] = nan_table()
    out["wall_s"] = time.perf_counter() - t_start
    return out


def goals(results: list[dict[str, Any]]) -> dict[str, Any]:
    """The issue's goals: ``imu`` (instantaneous, like-for-like with motion capture: the IMU-rate row
    ``imu_inst``, as VQF outputs at every sample) tilt RMSE <= VQF's on every BROAD trial and EuRoC (the 20 ms
    step-output row ``imu_inst_50hz`` is reported beside it); ``fused`` mean absolute roll error below every
    anchor's on simulated logs."""
    g: dict[str, Any] = {"imu_tilt_rmse_le_vqf": {}, "fused_roll_beats_anchors_sim": {}}
    for r in results:
        e = r["estimators"]
        if r["kind"] in ("broad", "euroc") and "imu_inst" not in e:
            g["imu_tilt_rmse_le_vqf"][r["name"]] = {"imu_inst": None, "imu": None,
                                                   "vqf": e.get("vqf", {}).get("tilt_rmse_deg"), "ok": False,
                                                   "reason": r["errors"].get("ours", "no output")}
        elif r["kind"] in ("broad", "euroc") and "vqf" in e:
            ours, vqf = e["imu_inst"]["tilt_rmse_deg"], e["vqf"]["tilt_rmse_deg"]
            g["imu_tilt_rmse_le_vqf"][r["name"]] = {"imu_inst": ours, "imu": e["imu"]["tilt_rmse_deg"], "vqf": vqf,
                                                   "ok": bool(ours is not None and vqf is not None and ours <= vqf),
                                                   "imu_inst_50hz": e.get("imu_inst_50hz", {}).get("tilt_rmse_deg")}
            lp = e.get("imu_lowpass_inst", {}).get("tilt_rmse_deg")
            g["imu_tilt_rmse_le_vqf"][r["name"]].update(
                imu_lowpass_inst=lp, ok_lowpass=bool(lp is not None and vqf is not None and lp <= vqf))
        if r["kind"] == "sim":
            anchors = {k: v["roll_mean_abs_deg"] for k, v in e.items() if k in ANCHOR_NAMES}
            fused = e.get("fused", {}).get("roll_mean_abs_deg")
            best = min(anchors.items(), key=lambda kv: kv[1]) if anchors else (None, None)
            g["fused_roll_beats_anchors_sim"][r["name"]] = {
                "fused": fused, "imu": e.get("imu", {}).get("roll_mean_abs_deg"), "best_anchor": best[0],
                "best_anchor_deg": best[1], "ok": bool(fused is not None and best[1] is not None and fused < best[1]),
            }
    return g


# -------------------------------------------------------------------------------------------------------------
# CLI
# -------------------------------------------------------------------------------------------------------------
def configure(p: argparse.ArgumentParser) -> None:
    from tools.common import int_in
    from tools.importers import MAX_GYRO_LAG_SAMPLES

    p.add_argument("--data", type=Path, default=_default_data_dir(), help="real data folder (../shared/data)")
    p.add_argument("--workdir", "--work", dest="work", type=Path, default=None, metavar="DIR",
                   help="folder for the imported/simulated logs (kept; reused unless older than the importer/simulator "
                        "code; default: a temporary folder)")
    p.add_argument("--sim-seeds", type=int, nargs="*", default=list(DEFAULT_SIM_SEEDS), metavar="SEED",
                   help="simulated field logs (default 0 1 2)")
    p.add_argument("--sim-duration-s", type=float, default=DEFAULT_SIM_DURATION_S, help="length of each (60)")
    p.add_argument("--warmup-s", type=float, default=DEFAULT_WARMUP_S, help="skip truth points this early (1.0)")
    p.add_argument("--only", nargs="*", default=None, metavar="WHAT",
                   help="subset: broad, euroc, sim, or a name such as 'BROAD 07'")
    p.add_argument("--no-nan", action="store_true", help="skip the NaN poisoning table")
    p.add_argument("--diagnose-lp", action="store_true",
                   help="BROAD: add the diag_lp_* rows (accelerometer low-pass alone with VQF's / our gyro bias; "
                        "see lowpass_tilt)")
    p.add_argument("--error-bins", type=float, default=0.0, metavar="S",
                   help="BROAD/EuRoC: tilt RMSE of VQF and imu_inst in consecutive S-second bins, with each bin's "
                        "share of the mean squared error (where one loses to the other; default 0: off)")
    p.add_argument("--broad-gyro-lag-samples", type=int_in(0, MAX_GYRO_LAG_SAMPLES), default=None, metavar="N",
                   help="BROAD import: pair accelerometer sample k with gyro sample k+N for every estimator "
                        "(default: the importer's 1, measured lag 1.25; 0 = the data as published)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--from-json", type=Path, default=None, metavar="FILE",
                   help="only print the tables of a saved `--json` result (no run)")


def _fmt(v: Any, nd: int = 2) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.{nd}f}"


def format_text(res: dict[str, Any]) -> str:
    lines = [f"anchors: {', '.join(f'{k} {v}' for k, v in res['versions'].items())}; tilt = angle between true "
             "and estimated gravity, deg; roll = |roll error|, deg"]
    if "broad_gyro_lag_samples" in res:
        lines.append(f"BROAD gyro re-aligned by {res['broad_gyro_lag_samples']} sample(s) for every estimator "
                     "(importer; 0 = as published)")
    for r in res["recordings"]:
        lines.append("")
        lines.append(f"{r['name']} ({r['truth']} truth, {r['n_eval']} points)")
        lines.append(f"  {'estimator':21s} {'tilt RMSE':>9s} {'mean':>6s} {'max':>7s} {'roll mean':>9s} "
                     f"{'roll max':>8s} {'missing':>7s} {'wall s':>7s}")
        for en, s in r["estimators"].items():
            wall = r["wall_s"].get(en)
            lines.append(f"  {en:21s} {_fmt(s['tilt_rmse_deg']):>9s} {_fmt(s['tilt_mean_deg']):>6s} "
                         f"{_fmt(s['tilt_max_deg']):>7s} {_fmt(s['roll_mean_abs_deg'], 3):>9s} "
                         f"{_fmt(s['roll_max_abs_deg']):>8s} {s['n_missing']:7d} {_fmt(wall, 1):>7s}")
        for en, err in r["errors"].items():
            lines.append(f"  {en:12s} failed: {err}")
        for note in r["notes"]:
            lines.append(f"  note: {note}")
        if r.get("error_bins"):
            rows = [k for k in ERROR_BIN_ROWS if k in r["error_bins"][0]]
            lines.append(f"  tilt RMSE over time (deg; share = the bin's part of the mean squared error, deg^2): "
                         f"{'  '.join(rows)}")
            for b in r["error_bins"]:
                cells = "  ".join(f"{_fmt(b[k]):>5s} ({_fmt(b[k + '_share'], 4)})" for k in rows)
                lines.append(f"    {b['t0_s']:6.1f} s  n {b['n']:5d}  {cells}")
    lines.append("")
    lines.append("goals:")
    for rec, v in res["goals"]["imu_tilt_rmse_le_vqf"].items():
        why = f" ({v['reason']})" if v.get("reason") else ""
        at50 = f" (step outputs only, imu_inst_50hz: {_fmt(v['imu_inst_50hz'])})" if "imu_inst_50hz" in v else ""
        lines.append(f"  {rec}: imu_inst (IMU-rate) tilt RMSE {_fmt(v['imu_inst'])} vs VQF {_fmt(v['vqf'])} deg -> "
                     f"{'met' if v['ok'] else 'NOT met'}{why}{at50}")
        if "imu_lowpass_inst" in v:
            lines.append(f"  {rec}: imu_lowpass_inst (accel low-pass profile) {_fmt(v['imu_lowpass_inst'])} vs VQF "
                         f"{_fmt(v['vqf'])} deg -> {'met' if v['ok_lowpass'] else 'NOT met'}")
    for rec, v in res["goals"]["fused_roll_beats_anchors_sim"].items():
        lines.append(f"  {rec}: fused roll mean abs {_fmt(v['fused'], 3)} vs best anchor {v['best_anchor']} "
                     f"{_fmt(v['best_anchor_deg'], 3)} deg -> {'met' if v['ok'] else 'NOT met'}")
    if "nan_table" in res:
        lines.append("")
        lines.append(f"one NaN sample at {NAN_AT_S:.0f} s in {NAN_DURATION_S:.0f} s of a still IMU "
                     f"(roll {NAN_ROLL_DEG:.0f}, pitch {NAN_PITCH_DEG:.0f} deg):")
        for name, v in res["nan_table"].items():
            lines.append(f"  {name:10s} {v['behaviour']:16s} tilt 1 s after {_fmt(v['tilt_1s_after_deg'])}, "
                         f"9 s after {_fmt(v['tilt_9s_after_deg'])} deg ({v['detail']})")
    lines.append("")
    lines.append(f"wall time {res['wall_s']:.0f} s (2-core shared machine: timings are noisy)")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import json
    import tempfile

    from tools.common import print_json

    if args.from_json is not None:
        print(format_text(json.loads(args.from_json.read_text())))
        return 0
    if not args.data.is_dir():
        from tools.cli import CliError

        raise CliError(f"{args.data}: real data folder not found (pass --data)")
    only = set(args.only) if args.only else None
    if args.work is None:
        with tempfile.TemporaryDirectory(prefix="fieldroll-anchors-") as tmp:
            res = bench(args.data, Path(tmp), sim_seeds=tuple(args.sim_seeds), sim_duration_s=args.sim_duration_s,
                        warmup_s=args.warmup_s, only=only, with_nan=not args.no_nan, progress=not args.json,
                        broad_gyro_lag_samples=args.broad_gyro_lag_samples, diagnose_lp_rows=args.diagnose_lp,
                        error_bin_s=args.error_bins)
    else:
        res = bench(args.data, args.work, sim_seeds=tuple(args.sim_seeds), sim_duration_s=args.sim_duration_s,
                    warmup_s=args.warmup_s, only=only, with_nan=not args.no_nan, progress=not args.json,
                    broad_gyro_lag_samples=args.broad_gyro_lag_samples, diagnose_lp_rows=args.diagnose_lp,
                    error_bin_s=args.error_bins)
    if args.json:
        print_json(res)
    else:
        print(format_text(res))
    return 0
