"""Import a BROAD benchmark trial (``.mat``) into a fieldroll log.

BROAD (Berlin Robust Orientation Estimation Assessment Dataset; Laidig, Caruso, Cereatti and Seel,
*Data* 6(7), 2021) records a real IMU at 285.7 Hz together with optical motion capture. A trial file holds
``imu_gyr`` (N, 3) rad/s, ``imu_acc`` (N, 3) m/s^2, ``opt_quat`` (N, 4) the IMU orientation
``[w, x, y, z]`` relative to an ENU frame (NaN where the markers were not tracked), ``sampling_rate`` Hz and
``movement`` (N,) 0/1, the mask of the samples BROAD evaluates errors on.

Frames
------
The BROAD IMU lies with its z axis up at rest (accelerometer about (0.06, 0.00, 9.82) m/s^2 before each
trial), so ``base_link`` is the IMU frame itself: ``/tf_static`` carries an identity ``base_link ->
imu_link``. ``opt_quat`` is ``R_world_from_imu`` (checked: at quasi-static samples the accelerometer is
within about 0.4 deg of ``R^T e_z``), so the truth is the Z-Y-X roll/pitch of ``opt_quat``.

Gyro timing
-----------
BROAD's gyro lags its accelerometer and the motion capture: cross-correlating ``imu_gyr`` with the body rate
of ``opt_quat`` (:func:`gyro_lag_samples`, rms difference over the tracked samples, quarter-sample steps) puts
the best match at gyro sample k + 1.25 for mocap time k in all three trials here (07, 16, 21; 4.4 ms at
285.7 Hz); the accelerometer against the specific force of ``opt_pos``/``opt_quat`` matches best at
k + 0.5 to 0.75 (less sharp: lever arm and differentiation noise; a one-off measurement, no code here reads
``opt_pos``), so relative to the accelerometer the gyro lags by 0.5-0.75 samples. The importer therefore pairs each
accelerometer sample with the NEXT gyro sample (``gyro_lag_samples = 1``, :data:`BROAD_GYRO_LAG_SAMPLES`): the
message at stamp ``k / rate`` carries ``imu_gyr[k + 1]`` and ``imu_acc[k]``; the last accelerometer sample
(no later gyro sample) is dropped, and with it the last truth row and movement flag: accelerometer, truth and
movement mask keep the published stamps.
``gyro_lag_samples = 0`` (``fieldroll import broad --gyro-lag-samples 0``) writes the data as published.
Every consumer of the log (``fieldroll bench anchors``: VQF and the other anchors as well as ours) gets the
same re-aligned samples.

What is written
---------------
* ``/imu/data_raw``: every sample but the last ``gyro_lag_samples``, stamp ``k / sampling_rate`` (the trial has
  no clock; sample 0 at t = 0), gyro re-aligned as above;
* ``/truth/inclinometer``: every ``ceil(rate / truth_max_hz)``-th sample (47.6 Hz by default), NaN where
  ``opt_quat`` is NaN;
* metadata ``fieldroll.import`` with ``eval_intervals_ns``: the ``movement`` mask as time intervals, so a
  benchmark can evaluate over the movement phases as BROAD does, and ``gyro_lag_samples`` (the re-alignment).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import TypedDict

import numpy as np

from logs import contract as c
from logs.writer import LogWriter
from tools.importers import MAX_GYRO_LAG_SAMPLES
from tools.importers.common import (
    DEFAULT_TRUTH_MAX_HZ,
    ImportSummary,
    check_output,
    decimation_step,
    intervals_from_mask,
    roll_pitch_from_R,
    tf_entry,
    write_import_metadata,
    write_merged,
)

BODY_FRAME_DOC = "base_link = BROAD IMU frame (z up at rest); identity base_link->imu_link"
REQUIRED_KEYS = ("imu_gyr", "imu_acc", "opt_quat", "sampling_rate", "movement")
BROAD_GYRO_LAG_SAMPLES = 1
"""Default gyro re-alignment, samples (measured lag 1.25 samples against motion capture in trials 07, 16, 21;
see the module docstring)."""


class BroadTrial(TypedDict):
    """What :func:`load_trial` returns."""

    gyr: np.ndarray
    acc: np.ndarray
    quat_wxyz: np.ndarray
    movement: np.ndarray
    rate_hz: np.float64


def load_trial(path: str | os.PathLike[str]) -> BroadTrial:
    """The arrays of a BROAD ``.mat`` trial, checked for shape; raises ``ValueError`` naming the field."""
    import scipy.io

    p = os.fspath(path)
    if not os.path.isfile(p):
        raise ValueError(f"{p}: no such BROAD trial file")
    try:
        m = scipy.io.loadmat(p, squeeze_me=True)
    except Exception as e:  # scipy raises several types for a file that is not MATLAB v5
        raise ValueError(f"{p}: not a readable MATLAB .mat file ({type(e).__name__}: {e})") from e
    for k in REQUIRED_KEYS:
        if k not in m:
            raise ValueError(f"{p}: field {k} missing (a BROAD trial has {', '.join(REQUIRED_KEYS)})")
    gyr = np.asarray(m["imu_gyr"], dtype=float)
    acc = np.asarray(m["imu_acc"], dtype=float)
    quat = np.asarray(m["opt_quat"], dtype=float)
    mov = np.asarray(m["movement"]).astype(bool).ravel()
    n = len(gyr)
    for name, arr, cols in (("imu_gyr", gyr, 3), ("imu_acc", acc, 3), ("opt_quat", quat, 4)):
        if arr.ndim != 2 or arr.shape != (n, cols):
            raise ValueError(f"{p}: field {name} has shape {arr.shape}, expected ({n}, {cols})")
    if len(mov) != n:
        raise ValueError(f"{p}: field movement has {len(mov)} samples, expected {n}")
    rate_hz = float(m["sampling_rate"])
    if not rate_hz > 0:
        raise ValueError(f"{p}: field sampling_rate is {rate_hz}")
    return {"gyr": gyr, "acc": acc, "quat_wxyz": quat, "movement": mov, "rate_hz": np.float64(rate_hz)}


def _valid_quat_rows(q: np.ndarray) -> np.ndarray:
    """Rows that are a rotation: finite and not (near) zero; the others are "tracking lost", like NaN rows (scipy
    refuses a zero quaternion with an error naming neither the file nor the row)."""
    with np.errstate(invalid="ignore", over="ignore"):
        return np.all(np.isfinite(q), axis=1) & (np.einsum("ij,ij->i", q, q) > 1e-18)


def truth_roll_pitch(quat_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch (rad) of BROAD ``opt_quat`` rows (``R_world_from_imu``, base_link = IMU); NaN stays NaN."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(quat_wxyz, dtype=float).reshape(-1, 4)
    ok = _valid_quat_rows(q)
    R = np.full((len(q), 3, 3), np.nan)
    if ok.any():
        R[ok] = Rotation.from_quat(q[ok][:, [1, 2, 3, 0]]).as_matrix()
    return roll_pitch_from_R(R)


def body_rate_from_quat(quat_wxyz: np.ndarray, rate_hz: float) -> np.ndarray:
    """Body-frame angular rate (rad/s, (N-1, 3)) between successive ``opt_quat`` rows (``R_world_from_imu``):
    the rotation vector of ``R_k^T R_{k+1}`` over one sample period, i.e. the mean rate over [k, k+1]; NaN where
    either row is NaN."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(quat_wxyz, dtype=float).reshape(-1, 4)
    ok = _valid_quat_rows(q)
    qq = np.where(ok[:, None], q, [1.0, 0.0, 0.0, 0.0])
    R = Rotation.from_quat(qq[:, [1, 2, 3, 0]])
    w = (R[:-1].inv() * R[1:]).as_rotvec() * rate_hz
    w[~(ok[:-1] & ok[1:])] = np.nan
    return w


def gyro_lag_samples(gyro_rad_s: np.ndarray, quat_wxyz: np.ndarray, rate_hz: float, *,
                     max_lag_samples: float = 3.0, step_samples: float = 0.25) -> tuple[float, np.ndarray, np.ndarray]:
    """The gyro's lag behind the motion capture, samples: the shift ``s`` minimising the rms difference between
    the gyro (``imu_gyr`` (N, 3) rad/s, linearly interpolated at k + 1/2 + s) and the mocap body rate over
    [k, k+1] (:func:`body_rate_from_quat` of ``opt_quat`` (N, 4)), on a grid of ``step_samples`` within
    +-``max_lag_samples``. Positive: the gyro sample that describes mocap time t comes ``s`` samples later.
    Returns (best shift, shifts, rms differences rad/s)."""
    g = np.asarray(gyro_rad_s, dtype=float)
    if g.ndim != 2 or g.shape[1] != 3 or len(g) != len(quat_wxyz):
        raise ValueError(f"imu_gyr: shape {g.shape}, expected ({len(quat_wxyz)}, 3) like opt_quat's rows")
    w = body_rate_from_quat(quat_wxyz, rate_hz)
    ok = np.all(np.isfinite(w), axis=1)
    if ok.sum() < 100:
        raise ValueError("opt_quat: fewer than 100 tracked sample pairs to measure the gyro lag on")
    k = np.arange(len(g), dtype=float)
    tc = k[:-1] + 0.5
    shifts = np.arange(-max_lag_samples, max_lag_samples + 0.5 * step_samples, step_samples)
    rms = np.empty(len(shifts))
    for i, s in enumerate(shifts):
        gi = np.column_stack([np.interp(tc + s, k, g[:, j]) for j in range(3)])
        rms[i] = math.sqrt(float(np.mean(np.sum((gi[ok] - w[ok]) ** 2, axis=1))))
    return float(shifts[int(np.argmin(rms))]), shifts, rms


def import_broad(src: str | os.PathLike[str], out: str | os.PathLike[str], *, force: bool = False,
                 truth_max_hz: float = DEFAULT_TRUTH_MAX_HZ,
                 gyro_lag_samples: int = BROAD_GYRO_LAG_SAMPLES) -> ImportSummary:
    """Convert one BROAD trial ``src`` (``.mat``) into the field log ``out`` (``.mcap``); the message at
    sample k carries ``imu_gyr[k + gyro_lag_samples]`` (see the module docstring; 0 = as published)."""
    lag = int(gyro_lag_samples)
    if lag != gyro_lag_samples or not 0 <= lag <= MAX_GYRO_LAG_SAMPLES:
        raise ValueError(f"gyro_lag_samples: {gyro_lag_samples} is not an integer in 0..{MAX_GYRO_LAG_SAMPLES}")
    out_p = check_output(out)
    d = load_trial(src)
    rate_hz = float(d["rate_hz"])
    n_all = len(d["gyr"])
    if n_all <= lag:
        raise ValueError(f"{os.fspath(src)}: field imu_gyr has {n_all} samples, not more than gyro_lag_samples "
                         f"= {lag} (nothing left to write)")
    if lag:
        d = {**d, "gyr": d["gyr"][lag:], "acc": d["acc"][:n_all - lag], "quat_wxyz": d["quat_wxyz"][:n_all - lag],
             "movement": d["movement"][:n_all - lag]}
    n = len(d["gyr"])
    t_ns = np.rint(np.arange(n) * (1e9 / rate_hz)).astype(np.int64)
    step = decimation_step(rate_hz, truth_max_hz)
    idx = np.arange(0, n, step)
    roll, pitch = truth_roll_pitch(d["quat_wxyz"][idx])
    intervals = intervals_from_mask(t_ns, d["movement"])
    R_base_from_imu = np.eye(3)
    with LogWriter(out_p, force=force) as w:
        write_import_metadata(w, {
            "format": "broad", "source": Path(src).name, "body_frame": BODY_FRAME_DOC,
            "truth": "opt_quat (optical motion capture), Z-Y-X roll/pitch", "truth_step_samples": step,
            "eval_intervals_ns": intervals, "eval_mask": "BROAD movement", "gyro_lag_samples": lag,
        })
        w.write_tf_static(c.TOPIC_TF_STATIC, int(t_ns[0]), [tf_entry(c.FRAME_BASE, c.FRAME_IMU, R_base_from_imu)])
        n_nan = write_merged(w, (t_ns, d["gyr"], d["acc"]), (t_ns[idx], roll, pitch))
        counts = dict(w.counts)
    return ImportSummary(
        format="broad", source=os.fspath(src), output=out_p, counts=counts,
        duration_s=float((t_ns[-1] - t_ns[0]) / 1e9), imu_hz=rate_hz, truth_hz=rate_hz / step, truth_nan=n_nan,
        body_frame=BODY_FRAME_DOC, R_base_from_imu=R_base_from_imu.tolist(),
        notes=[f"evaluation mask: {len(intervals)} movement interval(s), {int(d['movement'].sum())} samples",
               f"gyro re-aligned by {lag} sample(s): message k carries imu_gyr[k + {lag}]" if lag else
               "gyro as published (no re-alignment)"],
    )
