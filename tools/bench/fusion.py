"""``fieldroll bench fusion``: accuracy of the four estimators on simulated field logs, the gain of fusing the
delayed vision at its capture time, and the streaming estimator's throughput beside other filters.

Accuracy: for each simulated log (seeds, vibration 0.5-1.5x, camera 2-10 Hz, one headland turn) the log is
replayed and evaluated at the inclinometer points; the vibration floor is the error of the exact
instantaneous roll against the ruler. Goals (issue 4): fused mean <= 1.3 floor + 0.03 deg and max <= 1.3 floor
max + 0.1 deg; smoothed mean <= 0.10 deg; vision mean <= 0.30 deg. Three row sets: ``accuracy`` (no
accelerometer calibration), ``accuracy_two_position_calibration`` (the installation procedure: a simulated
calibration log of the same IMU, ``fieldroll simulate --calibration``, through ``fieldroll calibrate``'s
estimator; no truth used) and ``accuracy_accel_calibrated`` (oracle: the simulator's true bias subtracted; a
comparison, never a result; ``--no-oracle`` skips it). Goals are judged on the first two. The first two also
carry ``vision_levelled_*``/``smoothed_levelled_*``: the offline estimators with the vision chain re-levelled
against the accelerometer over the whole log (:func:`fusion.offline.levelled_offline`; not yet in the replay
output).

``--heldout`` adds the same rows on :data:`HELDOUT_CASES`; ``--window-errors`` (alone) measures the accelerometer
window path's error against its sigma model (fitted on the held-out logs, checked on the default ones). Every row
carries ``consistency``: the claimed roll sigma against the errors at the ruler points (:func:`consistency`).

Delay: the fused filter with vision delivered ``latency`` after capture and fused at capture time, against the
same measurements fused as if taken on arrival (error of the instantaneous roll against the exact one).

Throughput: IMU samples per second of CPU time (``time.process_time``; wall time on a shared machine is
noise) for ``Estimator.feed_imu`` (one sample per call, state returned at every 50 Hz step), imufusion's AHRS,
ahrs' EKF and a filterpy 2-state filter (each only if installed).
"""

from __future__ import annotations

import argparse
import math
import os
import time
from typing import Any

HELP = "accuracy of vision/imu/fused/smoothed on simulated logs, delay gain, estimator throughput"
EXAMPLE = "fieldroll bench fusion --workdir /tmp/fieldroll-bench --json"

CASES: list[dict[str, Any]] = [
    {"seed": 0, "vibration": 1.0, "camera_hz": 5.0, "headland_turn": False},
    {"seed": 2, "vibration": 1.5, "camera_hz": 5.0, "headland_turn": True},
    {"seed": 3, "vibration": 0.5, "camera_hz": 10.0, "headland_turn": False},
    {"seed": 4, "vibration": 1.0, "camera_hz": 2.0, "headland_turn": False},
]

HELDOUT_CASES: list[dict[str, Any]] = [
    {"seed": 5, "vibration": 1.0, "camera_hz": 5.0, "headland_turn": False},
    {"seed": 6, "vibration": 1.2, "camera_hz": 3.0, "headland_turn": True},
    {"seed": 7, "vibration": 0.7, "camera_hz": 10.0, "headland_turn": False},
    {"seed": 8, "vibration": 1.3, "camera_hz": 4.0, "headland_turn": False},
    {"seed": 9, "vibration": 0.9, "camera_hz": 6.0, "headland_turn": True},
]
"""``--heldout``: logs that no test and no default row uses; the goals are those of :data:`CASES`. Not held out
from every default: the vision heading sigma (``VisionUpdate.yaw_sigma_rad``) was measured on seeds 5 and 6, and the
accelerometer window sigma model (``AccelUpdate.sigma_rad``, ``norm_weight_per_m_s2``) was fitted on all five
(``--window-errors``): for that model the :data:`CASES` rows are the held-out check, not these."""


def sim_path(workdir: str, case: dict[str, Any], duration_s: float) -> str:
    canopy = f"_canopy{case['canopy_height_m']:g}m" if case.get("canopy_height_m", 0.0) > 0 else ""
    return os.path.join(workdir, f"sim_seed{case['seed']}_vib{case['vibration']}_cam{case['camera_hz']}_"
                                 f"turn{int(case['headland_turn'])}_{duration_s:g}s{canopy}.mcap")


def with_canopy(cases: list[dict[str, Any]], canopy_height_m: float) -> list[dict[str, Any]]:
    """The cases under a crop canopy ``canopy_height_m`` high (``SimConfig.canopy_height_m``; 0: as they are)."""
    return [dict(c, canopy_height_m=canopy_height_m) for c in cases] if canopy_height_m > 0 else list(cases)


def ensure_sim(workdir: str, case: dict[str, Any], duration_s: float) -> str:
    """Simulate the case once (cached in ``workdir``)."""
    from tools.simulator import SimConfig, simulate

    p = sim_path(workdir, case, duration_s)
    if not os.path.exists(p):
        simulate(SimConfig(duration_s=duration_s, **case), p)
    return p


def calibrated_config(case: dict[str, Any], duration_s: float, base: Any = None) -> Any:
    """Replay configuration with the simulated accelerometer bias subtracted (what a two-position
    calibration of the machine would give): separates the estimator from an unobservable sensor error."""
    import dataclasses

    import numpy as np

    from tools.replay import ReplayConfig
    from tools.simulator import SimConfig, draw_imu_errors

    sc = SimConfig(duration_s=duration_s, **case)
    err = draw_imu_errors(sc, int(duration_s * sc.imu_hz))
    b = np.asarray(err.accel_bias_m_s2, dtype=float).reshape(-1, 3).mean(axis=0)
    rc = ReplayConfig() if base is None else base
    imu = dataclasses.replace(rc.estimator.imu, accel_bias_m_s2=tuple(float(v) for v in b))
    return dataclasses.replace(rc, estimator=dataclasses.replace(rc.estimator, imu=imu)), b


def calibration_log_path(workdir: str, case: dict[str, Any], duration_s: float) -> str:
    return sim_path(workdir, case, duration_s).replace(".mcap", ".calibration.mcap")


def procedure_config(workdir: str, case: dict[str, Any], duration_s: float, base: Any = None) -> tuple[Any, Any, str]:
    """Replay configuration from the installation procedure: the simulated two-position calibration log of the
    case's IMU (``fieldroll simulate --calibration``, cached) run through ``fieldroll calibrate``'s estimator.
    No truth is used: the bias comes from the calibration log's IMU samples alone."""
    import dataclasses

    import numpy as np

    from tools.calibrate import calibrate_log
    from tools.replay import ReplayConfig
    from tools.simulator import SimConfig, simulate_calibration

    cal_path = calibration_log_path(workdir, case, duration_s)
    if not os.path.exists(cal_path):
        simulate_calibration(SimConfig(duration_s=duration_s, **case), cal_path, force=True)
    cal = calibrate_log(cal_path)
    rc = ReplayConfig() if base is None else base
    imu = dataclasses.replace(rc.estimator.imu, accel_bias_m_s2=cal.accel_bias_m_s2)
    return (dataclasses.replace(rc, estimator=dataclasses.replace(rc.estimator, imu=imu)),
            np.asarray(cal.accel_bias_m_s2), cal_path)


CALIBRATIONS = {
    "none": "no accelerometer calibration",
    "procedure": "two-position calibration log of the same IMU -> fieldroll calibrate (our result with the "
                 "installation procedure)",
    "oracle": "oracle: the simulator's true accelerometer bias subtracted (not a result; separates the estimator "
              "from the sensor error)",
}


def accuracy(workdir: str, duration_s: float, cases: list[dict[str, Any]], *, calibrated: bool = False,
             calibration: str | None = None, levelled: bool = False, base: Any = None) -> list[dict[str, Any]]:
    """Replay + evaluate each case. ``calibration``: ``none`` (default), ``procedure`` (bias from the simulated
    calibration log, see :func:`procedure_config`) or ``oracle`` (the simulator's true bias; ``calibrated=True``
    is the same, kept for callers of the old signature). Goals are judged on ``none`` and ``procedure`` rows;
    an ``oracle`` row's goals are None. ``levelled``: also the offline vision/smoothed estimators with the chain
    re-levelled against the accelerometer (:func:`offline_levelled`, columns ``*_levelled_*``). ``base``: the replay
    configuration the calibrations start from (default ``ReplayConfig()``)."""
    from tools.evaluate import evaluate_log
    from tools.replay import ReplayConfig, replay

    mode = calibration or ("oracle" if calibrated else "none")
    if mode not in CALIBRATIONS:
        raise ValueError(f"bench fusion: unknown calibration {mode!r} (one of {', '.join(CALIBRATIONS)})")
    suffix = {"none": ".replay.mcap", "procedure": ".calproc.replay.mcap", "oracle": ".calibrated.replay.mcap"}[mode]
    rows = []
    for case in cases:
        p = ensure_sim(workdir, case, duration_s)
        out = p.replace(".mcap", suffix)
        cal_log = None
        if mode == "oracle":
            cfg, bias = calibrated_config(case, duration_s, base)
        elif mode == "procedure":
            cfg, bias, cal_log = procedure_config(workdir, case, duration_s, base)
        else:
            cfg, bias = (ReplayConfig() if base is None else base), None
        summ = replay(p, out, cfg, force=True)
        ev = evaluate_log(out, points=True)
        fl = ev.get("floor", {})
        est = ev["estimators"]
        row: dict[str, Any] = {"case": case, "log": p, "calibration": mode, "calibration_note": CALIBRATIONS[mode],
                               "calibration_log": cal_log, "realtime_factor": summ["realtime_factor"],
                               "accel_bias_subtracted_m_s2": None if bias is None else bias.tolist(),
                               "floor_mean_deg": fl.get("mean_abs_deg"), "floor_max_deg": fl.get("max_abs_deg")}
        for e in ("vision", "imu", "fused", "smoothed"):
            if e in est:
                row[f"{e}_mean_deg"] = est[e]["mean_abs_deg"]
                row[f"{e}_max_deg"] = est[e]["max_abs_deg"]
                row[f"{e}_tilt_rmse_deg"] = est[e].get("tilt", {}).get("rmse_deg")
        f_mean, f_max = row.get("floor_mean_deg"), row.get("floor_max_deg")
        if f_mean is not None and "fused_mean_deg" in row:
            row["goal_fused_mean"] = row["fused_mean_deg"] <= 1.3 * f_mean + 0.03
            assert f_max is not None  # error_stats gives the floor both or neither
            row["goal_fused_max"] = row["fused_max_deg"] <= 1.3 * f_max + 0.1
        row["goal_smoothed_mean"] = row.get("smoothed_mean_deg", math.inf) <= 0.10
        row["goal_vision_mean"] = row.get("vision_mean_deg", math.inf) <= 0.30
        row["consistency"] = consistency(ev)
        if levelled:
            row.update(offline_levelled(p, cfg))
        if mode == "oracle":  # goals are judged on the plain and procedure rows only; this row is a comparison
            for k in [k for k in row if k.startswith("goal_")]:
                row[k] = None
        rows.append(row)
    return rows


CONSISTENCY_ESTIMATORS = ("imu", "fused", "smoothed")


def consistency(ev: dict[str, Any]) -> dict[str, Any]:
    """Consistency of the roll 1-sigma a replayed log claims, at the inclinometer points, from its
    ``tools.evaluate.evaluate_log(path, points=True)`` result (estimates and sigmas interpolated to each truth stamp
    as ``fieldroll evaluate`` does): per estimator of :data:`CONSISTENCY_ESTIMATORS`, ``mean_nees`` = mean of
    (error / sigma)^2 (1 for a consistent sigma if the errors were independent; they are not: one log's errors are
    dominated by a few slowly varying terms, an accelerometer bias, the levelling, so a single log is one draw, not
    a chi-square sample), ``median_sigma_deg``, ``frac_within_2sigma`` (0.954 for a Gaussian) and ``n``."""
    import numpy as np

    pts = ev["points"]
    truth = np.asarray(pts["truth_roll_rad"], dtype=float)
    out: dict[str, Any] = {}
    for e in CONSISTENCY_ESTIMATORS:
        if f"{e}_roll_rad" not in pts:
            continue
        err = np.asarray(pts[f"{e}_roll_rad"], dtype=float) - truth
        s = np.asarray(pts[f"{e}_sigma_roll_rad"], dtype=float)
        ok = np.isfinite(err) & np.isfinite(s) & (s > 0.0)
        if not np.any(ok):
            continue
        z2 = (err[ok] / s[ok]) ** 2
        out[e] = {"n": int(ok.sum()), "mean_nees": float(z2.mean()),
                  "median_sigma_deg": float(np.degrees(np.median(s[ok]))),
                  "frac_within_2sigma": float(np.mean(z2 <= 4.0))}
    return out


def offline_levelled(path: str, cfg: Any) -> dict[str, Any]:
    """The offline vision and smoothed estimators with the chain re-levelled against the (calibrated)
    accelerometer over the whole log (:func:`fusion.offline.levelled_offline`), evaluated at the inclinometer
    points exactly as ``fieldroll evaluate`` does (linear interpolation). ``fieldroll replay`` does not write these
    yet: the tracker runs again here (:func:`tools.replay.compute_estimates`) and the fusion offline."""
    import numpy as np

    from fusion.offline import ImuArrays, interp_at, levelled_offline
    from logs import contract as lc
    from logs.reader import read_records
    from tools.evaluate import error_stats
    from tools.replay import _mounts, compute_estimates

    res = compute_estimates(path, cfg)
    recs = read_records(path, ["/imu/data_raw", "/odom", "/tf_static", lc.TOPIC_TRUTH])
    imu = [r.value for r in recs if r.topic == "/imu/data_raw"]
    arr = ImuArrays(np.array([s.t_ns for s in imu]), np.array([s.gyro_rad_s for s in imu]),
                    np.array([s.accel_m_s2 for s in imu]))
    odom = [(r.t_ns, r.value.speed_m_s) for r in recs if r.topic == "/odom"]
    R, lever, _ = _mounts([x for r in recs if r.topic == "/tf_static" for x in r.value])
    truth = np.array([(r.t_ns, r.value.x) for r in recs if r.topic == lc.TOPIC_TRUTH])
    tt = truth[:, 0].astype(np.int64)
    vis, smo, lv = levelled_offline(arr, res.vision, cfg=cfg.estimator, odom=odom,
                                    R_body_from_imu=R, p_imu_in_body_m=lever)
    out: dict[str, Any] = {"chain_level_tilt_deg": None if lv is None else [math.degrees(lv.tilt_x_rad),
                                                                              math.degrees(lv.tilt_y_rad)]}
    for name, se in (("vision", vis), ("smoothed", smo)):
        st = error_stats(interp_at(se.t_ns, se.roll_rad, tt) - truth[:, 1])
        out[f"{name}_levelled_mean_deg"] = st["mean_abs_deg"]
        out[f"{name}_levelled_max_deg"] = st["max_abs_deg"]
    out["goal_smoothed_levelled_mean"] = out["smoothed_levelled_mean_deg"] <= 0.10
    out["goal_vision_levelled_mean"] = out["vision_levelled_mean_deg"] <= 0.30
    return out


def _imu_only_run(path: str, rc: Any, truth_topics: list[str], estimator_cls: Any, *, until_first: bool = False,
                  ) -> tuple[list[Any], Any, Any, Any, list[int]]:
    """The records of ``path`` (IMU, odometry, tf_static and ``truth_topics``) fed in arrival order to an
    ``estimator_cls`` without vision (``rc.estimator``, the log's mounts); with ``until_first`` the IMU stops at the
    first output. Returns (records, estimator, R_body_from_imu, first output, stamps of the IMU samples fed)."""
    from logs.reader import read_records
    from tools.replay import _mounts

    recs = read_records(path, ["/imu/data_raw", "/odom", "/tf_static", *truth_topics])
    R, lever, _ = _mounts([x for r in recs if r.topic == "/tf_static" for x in r.value])
    est = estimator_cls(rc.estimator, R_body_from_imu=R, p_imu_in_body_m=lever, use_vision=False)
    first = None
    t_imu: list[int] = []
    for r in recs:
        if r.topic == "/odom":
            est.feed_odom(r.t_ns, r.value.speed_m_s)
        elif r.topic == "/imu/data_raw" and not (until_first and first is not None):
            t_imu.append(r.t_ns)
            out = est.feed_imu(r.t_ns, r.value.gyro_rad_s, r.value.accel_m_s2)
            first = first or out
    return recs, est, R, first, t_imu


def window_errors(workdir: str, duration_s: float, cases: list[dict[str, Any]],
                  skip_s: float = 5.0) -> dict[str, Any]:
    """The accelerometer window path's measurement error: the roll of each fused window's compensated mean
    specific force against the true instantaneous roll at the window's end, with the simulator's true
    accelerometer bias subtracted (the random part, which ``AccelUpdate.sigma_rad`` models), the estimator
    without vision, defaults otherwise; windows in the first ``skip_s`` are left out. Per log: the error's mean
    and std, the filter's median sigma, mean (error / sigma)^2 and lag-1..5 correlations; over all logs, the
    maximum-likelihood fit of the model sigma = base * (1 + k * | |f| - g |) (``sigma_rad``,
    ``norm_weight_per_m_s2``) and the rms error against the model per quantile of the norm deviation."""
    import numpy as np
    from scipy.optimize import minimize

    from fusion.conventions import GRAVITY_M_S2, roll_pitch_from_accel
    from fusion.estimator import Estimator
    from fusion.offline import interp_at

    class _Recording(Estimator):
        """Records (t_ns, compensated window mean, sigma) of every window-path measurement."""

        def __init__(self, *a: Any, **k: Any) -> None:
            super().__init__(*a, **k)
            self.windows: list[tuple[int, tuple[float, ...], float]] = []

        def _make_accel_payload(self, step: Any, t_ns: int) -> None:
            super()._make_accel_payload(step, t_ns)
            if step.accel is not None and step.accel[2] is None:
                self.windows.append((t_ns, tuple(float(v) for v in step.accel[0]), float(step.accel[1])))

    rows, errs, devs = [], [], []
    for case in cases:
        p = ensure_sim(workdir, case, duration_s)
        rc, _ = calibrated_config(case, duration_s)
        recs, est, _, _, _ = _imu_only_run(p, rc, ["/truth/attitude_instantaneous"], _Recording)
        inst = np.array([(r.t_ns, r.value.x) for r in recs if r.topic == "/truth/attitude_instantaneous"])
        w = [x for x in est.windows if x[0] >= inst[0, 0] + skip_s * 1e9]
        t = np.array([x[0] for x in w], dtype=np.int64)
        f = np.array([x[1] for x in w])
        sig = np.array([x[2] for x in w])
        e = np.array([roll_pitch_from_accel(v)[0] for v in f]) - interp_at(inst[:, 0].astype(np.int64), inst[:, 1], t)
        dev = np.abs(np.linalg.norm(f, axis=1) - GRAVITY_M_S2)
        ec = e - e.mean()
        rows.append({"case": case, "n": len(e), "mean_deg": math.degrees(float(e.mean())),
                     "std_deg": math.degrees(float(e.std())), "median_sigma_deg": math.degrees(float(np.median(sig))),
                     "mean_err_over_sigma2": float(np.mean((e / sig) ** 2)),
                     "median_norm_dev_m_s2": float(np.median(dev)),
                     "corr_lag1_5": [float(np.dot(ec[:-k], ec[k:]) / np.dot(ec, ec)) for k in range(1, 6)]})
        errs.append(e)
        devs.append(dev)
    e, dev = np.concatenate(errs), np.concatenate(devs)

    def nll(q: np.ndarray) -> float:
        s = np.exp(q[0]) * (1.0 + np.exp(q[1]) * dev)
        return float(np.sum(np.log(s) + 0.5 * (e / s) ** 2))

    fit = minimize(nll, np.array([math.log(math.radians(2.0)), 0.0]), method="Nelder-Mead")
    base, k = (float(v) for v in np.exp(fit.x))
    edges = np.quantile(dev, [0.0, 0.25, 0.5, 0.75, 0.9, 1.0])
    bins = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (dev >= lo) & (dev <= hi)
        bins.append({"norm_dev_m_s2": [float(lo), float(hi)],
                     "rms_deg": math.degrees(float(np.sqrt(np.mean(e[m] ** 2)))),
                     "model_deg": math.degrees(float(np.sqrt(np.mean((base * (1.0 + k * dev[m])) ** 2))))})
    return {"logs": rows, "n": len(e), "std_deg": math.degrees(float(e.std())),
            "fit_sigma_deg": math.degrees(base), "fit_norm_weight_per_m_s2": k, "by_norm_dev": bins}


def first_output(workdir: str, duration_s: float, cases: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """What the first output (the end of the start-up levelling, ``timing.init_s``) errs by, per log: the estimator
    without vision (vision is relative at the start), the simulator's true accelerometer bias subtracted, against the
    vehicle roll at that time. Split into the vibration angle there (instantaneous - vehicle: the band model starts
    at zero), the part of the raw gyro's x bias in moving the levelling's mean attitude to its end (true bias times
    the mean of the time from each sample to the end, ~T/2), and the rest (lateral vibration translation, lever arm,
    gyro noise). A causal estimator has only the levelling's data at that time. ``fused_error_deg``: the fused
    estimator's first output of a replay with the same configuration (whose frames during the levelling fit the
    gyro bias, ``vision.levelling_bias``); ``fused_error_boxcar_deg`` the same with the plain mean as the levelling
    (``timing.levelling_window = "boxcar"``, the default before the Hann window)."""
    import dataclasses

    import numpy as np

    from fusion.estimator import Estimator
    from tools.replay import compute_estimates
    from tools.simulator import SimConfig, draw_imu_errors

    rows = []
    for case in cases:
        p = ensure_sim(workdir, case, duration_s)
        rc, _ = calibrated_config(case, duration_s)
        sc = SimConfig(duration_s=duration_s, **case)
        bias = draw_imu_errors(sc, int(duration_s * sc.imu_hz)).gyro_bias_rad_s
        recs, _, R, first, t_imu = _imu_only_run(p, rc, ["/truth/attitude", "/truth/attitude_instantaneous"],
                                                 Estimator, until_first=True)
        assert first is not None and first.initialising
        veh = np.array([(r.t_ns, r.value.x) for r in recs if r.topic == "/truth/attitude"])
        inst = np.array([(r.t_ns, r.value.x) for r in recs if r.topic == "/truth/attitude_instantaneous"])
        t = np.array(t_imu, dtype=np.int64)
        # mean time from each levelling sample to its end (the Hann-weighted mean is the same: the window is symmetric)
        lag_s = float(np.mean((t[-1] - t) * 1e-9))
        b_body = (R @ bias[: len(t)].mean(axis=0)) if R is not None else bias[: len(t)].mean(axis=0)

        def err(st: Any, veh: np.ndarray = veh) -> float:  # roll error of a state against the vehicle roll, rad
            return st.roll_rad - float(np.interp(st.t_ns, veh[:, 0], veh[:, 1]))

        e = err(first)
        vib = float(np.interp(first.t_ns, inst[:, 0], inst[:, 1]) - np.interp(first.t_ns, veh[:, 0], veh[:, 1]))
        gb = float(b_body[0]) * lag_s
        # the fused estimator's first output (vision during the levelling: vision.levelling_bias), same config, and
        # with the plain-mean levelling
        e_fused = err(compute_estimates(p, rc).fused_states[0])
        est_box = dataclasses.replace(rc.estimator, timing=dataclasses.replace(rc.estimator.timing,
                                                                               levelling_window="boxcar"))
        e_box = err(compute_estimates(p, dataclasses.replace(rc, estimator=est_box)).fused_states[0])
        rows.append({"case": case, "t_s": (first.t_ns - t[0]) * 1e-9, "error_deg": math.degrees(e),
                     "fused_error_deg": math.degrees(e_fused), "fused_error_boxcar_deg": math.degrees(e_box),
                     "vibration_angle_deg": math.degrees(vib), "gyro_bias_part_deg": math.degrees(gb),
                     "rest_deg": math.degrees(e - vib - gb), "sigma_deg": math.degrees(first.sigma_roll_rad)})
    return rows


def delay_gain(workdir: str, duration_s: float, latency_s: float = 0.15) -> dict[str, Any]:
    """Fuse-at-capture vs ignore-the-delay on the headland-turn case (instantaneous roll vs exact)."""
    import dataclasses

    import numpy as np

    from fusion.offline import ImuArrays, interp_at, run_filter
    from logs.reader import read_records
    from tools.replay import ReplayConfig, _mounts, compute_estimates

    p = ensure_sim(workdir, CASES[1], duration_s)
    res = compute_estimates(p, ReplayConfig())
    recs = read_records(p, ["/imu/data_raw", "/odom", "/tf_static", "/truth/attitude_instantaneous"])
    imu = [r.value for r in recs if r.topic == "/imu/data_raw"]
    arr = ImuArrays(np.array([s.t_ns for s in imu]), np.array([s.gyro_rad_s for s in imu]),
                    np.array([s.accel_m_s2 for s in imu]))
    odom = [(r.t_ns, r.value.speed_m_s) for r in recs if r.topic == "/odom"]
    R, lever, _ = _mounts([x for r in recs if r.topic == "/tf_static" for x in r.value])
    inst = np.array([(r.t_ns, r.value.x) for r in recs if r.topic == "/truth/attitude_instantaneous"])
    rolls = [m for m in res.vision if m.ok]

    def err(states: list[Any]) -> float:
        ts = np.array([s.t_ns for s in states])
        e = np.array([s.roll_inst_rad for s in states]) - interp_at(inst[:, 0].astype(np.int64), inst[:, 1], ts)
        return float(np.degrees(np.nanmean(np.abs(e[100:]))))

    kw = {"odom": odom, "R_body_from_imu": R, "p_imu_in_body_m": lever}
    at_capture, _ = run_filter(arr, rolls, latency_s=latency_s, **kw)  # type: ignore[arg-type]
    late = [dataclasses.replace(m, t_ns=m.t_ns + int(latency_s * 1e9)) for m in rolls]
    ignored, _ = run_filter(arr, late, latency_s=0.0, **kw)  # type: ignore[arg-type]
    return {"log": p, "latency_s": latency_s, "inst_roll_mean_abs_deg_at_capture": err(at_capture),
            "inst_roll_mean_abs_deg_ignoring_delay": err(ignored)}


_STALL_SCRIPT = """
import json, sys, time
from fusion.estimator import Estimator, warm_up
w = warm_up() if sys.argv[1] == "1" else 0.0
est, worst = Estimator(), 0.0
for i in range(600):
    c = time.perf_counter()
    est.feed_imu(1_000_000_000 + i * 5_000_000, (0.0, 0.0, 0.0), (0.0, 0.0, 9.80665))
    worst = max(worst, time.perf_counter() - c)
print(json.dumps({"warm_up_cpu_s": w, "slowest_feed_imu_s": worst}))
"""


def first_step_stall() -> dict[str, Any]:
    """The slowest ``feed_imu`` call (wall s) of a fresh process over 3 s of stationary 200 Hz samples, without and
    with :func:`fusion.estimator.warm_up` first: the one-time kernel load that a controller's first filter step
    (after the levelling) would otherwise stall for. Two child processes (a fresh process each; the kernels'
    machine code cached)."""
    import json
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    out: dict[str, Any] = {}
    for flag, key in (("0", "without_warm_up"), ("1", "with_warm_up")):
        r = subprocess.run([sys.executable, "-c", _STALL_SCRIPT, flag], cwd=root, capture_output=True, text=True,
                           check=True)
        out[key] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def throughput(n_samples: int = 60_000, imu_hz: float = 200.0) -> dict[str, Any]:
    import numpy as np

    from fusion.estimator import Estimator
    from fusion.offline import synthetic_scenario

    sc = synthetic_scenario(seed=1, duration_s=n_samples / imu_hz, imu_hz=imu_hz)
    t = sc.imu.t_ns.tolist()
    g = sc.imu.gyro_rad_s.tolist()
    a = sc.imu.accel_m_s2.tolist()
    n = len(t)
    out: dict[str, Any] = {"imu_hz": imu_hz, "samples": n}

    def timed(fn: Any) -> tuple[float, float]:
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        return n / max(time.process_time() - c0, 1e-9), n / max(time.perf_counter() - w0, 1e-9)

    from fusion import ekf

    def ours() -> None:
        est = Estimator()
        f = est.feed_imu
        for i in range(n):
            f(t[i], g[i], a[i])

    # one-time costs first, reported apart from the steady-state rate: the first 5 s of samples through a
    # fresh Estimator (in the first call of a process this loads the compiled kernels from numba's cache, or
    # compiles them in a fresh clone)
    c0 = time.process_time()
    est0 = Estimator()
    for i in range(min(n, int(5 * imu_hz))):
        est0.feed_imu(t[i], g[i], a[i])
    out["fieldroll_warmup_cpu_s"] = time.process_time() - c0
    out["fieldroll_jit"] = ekf.JIT
    runs = [timed(ours) for _ in range(3)]
    out["fieldroll_cpu_samples_s_runs"] = [r[0] for r in runs]
    out["fieldroll_cpu_samples_s"] = sorted(r[0] for r in runs)[1]  # median of 3
    out["fieldroll_wall_samples_s"] = sorted(r[1] for r in runs)[1]
    try:
        import imufusion

        gd = np.degrees(sc.imu.gyro_rad_s)
        ag = sc.imu.accel_m_s2 / 9.80665
        dt = 1.0 / imu_hz

        def imuf() -> None:
            ahrs = imufusion.Ahrs()
            try:
                # imufusion < 1.3: explicit dt (its stubs know the 1.3 signature only)
                ahrs.update_no_magnetometer(gd[0], ag[0], dt)  # type: ignore[call-arg]
                for i in range(1, n):
                    ahrs.update_no_magnetometer(gd[i], ag[i], dt)  # type: ignore[call-arg]
            except TypeError:  # imufusion 1.3: sample rate in the settings (default 100 Hz; speed is the same)
                for i in range(n):
                    ahrs.update_no_magnetometer(gd[i], ag[i])

        out["imufusion_cpu_samples_s"], _ = timed(imuf)
    except ImportError:
        out["imufusion_cpu_samples_s"] = None
    try:
        from ahrs.filters import EKF

        m = min(n, 5000)
        gy, ac = sc.imu.gyro_rad_s[:m], sc.imu.accel_m_s2[:m]

        def ahrs_ekf() -> None:
            ekf = EKF(frequency=imu_hz)
            q = np.array([1.0, 0.0, 0.0, 0.0])
            for i in range(m):
                q = ekf.update(q, gy[i], ac[i])

        c0 = time.process_time()
        ahrs_ekf()
        out["ahrs_ekf_cpu_samples_s"] = m / max(time.process_time() - c0, 1e-9)
    except ImportError:
        out["ahrs_ekf_cpu_samples_s"] = None
    from filterpy.kalman import KalmanFilter

    m = min(n, 20000)

    def fp() -> None:
        kf = KalmanFilter(dim_x=2, dim_z=1)
        kf.F = np.array([[1.0, -1.0 / imu_hz], [0.0, 1.0]])
        kf.B = np.array([[1.0 / imu_hz], [0.0]])
        kf.H = np.array([[1.0, 0.0]])
        kf.Q = np.eye(2) * 1e-8
        kf.R = np.array([[1e-2]])
        kf.P = np.eye(2)
        for i in range(m):
            kf.predict(u=np.array([[g[i][0]]]))
            kf.update(np.array([[math.atan2(a[i][1], a[i][2])]]))

    c0 = time.process_time()
    fp()
    out["filterpy_2state_cpu_samples_s"] = m / max(time.process_time() - c0, 1e-9)
    return out


def configure(p: argparse.ArgumentParser) -> None:
    from tools.common import nonnegative_float

    p.add_argument("--workdir", default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "fieldroll-bench"),
                   help="where simulated logs are cached (default $TMPDIR/fieldroll-bench)")
    p.add_argument("--duration-s", type=float, default=60.0, help="length of each simulated log, s")
    p.add_argument("--cases", type=int, default=len(CASES), help=f"how many of the {len(CASES)} cases to run")
    p.add_argument("--skip-accuracy", action="store_true", help="throughput only")
    p.add_argument("--no-oracle", action="store_true",
                   help="skip the oracle rows (the simulator's true accelerometer bias subtracted)")
    p.add_argument("--heldout", action="store_true",
                   help=f"also the {len(HELDOUT_CASES)} held-out logs (HELDOUT_CASES; no calibration and the "
                        "two-position procedure), rows heldout_accuracy*; the accelerometer window sigma was "
                        "fitted on them")
    p.add_argument("--window-errors", action="store_true",
                   help="only the accelerometer window path's error vs its sigma model, fitted on the held-out "
                        "logs and checked on the default ones (true accelerometer bias subtracted)")
    p.add_argument("--first-output", action="store_true",
                   help="only the first output's (end of the start-up levelling) roll error on the default and "
                        "held-out logs, split into the vibration angle, the gyro bias's part and the rest")
    p.add_argument("--config", metavar="FILE.toml", help="replay configuration of the accuracy rows (default: the "
                   "defaults; the calibrations replace only its accelerometer bias), e.g. a tracker setting")
    p.add_argument("--canopy-height-m", type=nonnegative_float, default=0.0, metavar="M",
                   help="the accuracy rows' logs under a crop canopy this high (SimConfig.canopy_height_m; default 0: "
                        "a flat field); the goals stay those of the flat field, the delay row stays flat")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from tools.common import print_json

    os.makedirs(args.workdir, exist_ok=True)
    if args.window_errors:
        we = {"heldout": window_errors(args.workdir, args.duration_s, HELDOUT_CASES),
              "default_cases": window_errors(args.workdir, args.duration_s, CASES[: args.cases])}
        if args.json:
            print_json({"window_errors": we})
            return 0
        for name, r in we.items():
            print(f"{name}: {r['n']} windows, roll error std {r['std_deg']:.3f} deg; ML fit sigma "
                  f"{r['fit_sigma_deg']:.3f} deg x (1 + {r['fit_norm_weight_per_m_s2']:.3f} | |f| - g |)")
            for row in r["logs"]:
                print(f"  seed {row['case']['seed']}: std {row['std_deg']:.3f} deg, median sigma "
                      f"{row['median_sigma_deg']:.3f} deg, mean (e/sigma)^2 {row['mean_err_over_sigma2']:.3f}, "
                      f"lag-1 corr {row['corr_lag1_5'][0]:+.2f}")
        return 0
    if args.first_output:
        fo = first_output(args.workdir, args.duration_s, CASES[: args.cases] + HELDOUT_CASES)
        if args.json:
            print_json({"first_output": fo})
            return 0
        for row in fo:
            print(f"seed {row['case']['seed']}: first output at {row['t_s']:.2f} s errs {row['error_deg']:+.3f} deg "
                  f"(sigma {row['sigma_deg']:.3f}): vibration angle {row['vibration_angle_deg']:+.3f}, gyro x bias "
                  f"{row['gyro_bias_part_deg']:+.3f}, rest {row['rest_deg']:+.3f}; fused first output "
                  f"{row['fused_error_deg']:+.3f} (plain-mean levelling {row['fused_error_boxcar_deg']:+.3f})")
        return 0
    cases, heldout = with_canopy(CASES[: args.cases], args.canopy_height_m), with_canopy(HELDOUT_CASES,
                                                                                          args.canopy_height_m)
    base = None
    if args.config:
        from tools.config_io import load_config
        from tools.replay import ReplayConfig

        base = load_config(args.config, ReplayConfig)
    res: dict[str, Any] = {"note": "timings are CPU time of this process; the machine may be shared",
                           "canopy_height_m": args.canopy_height_m, "config": args.config}
    res["throughput"] = [throughput(imu_hz=200.0), throughput(imu_hz=400.0)]
    res["first_step_stall"] = first_step_stall()
    if not args.skip_accuracy:
        res["accuracy"] = accuracy(args.workdir, args.duration_s, cases, levelled=True, base=base)
        res["accuracy_two_position_calibration"] = accuracy(args.workdir, args.duration_s, cases,
                                                            calibration="procedure", levelled=True, base=base)
        if not args.no_oracle:
            res["accuracy_accel_calibrated"] = accuracy(args.workdir, args.duration_s, cases, calibration="oracle",
                                                        base=base)
        res["delay"] = delay_gain(args.workdir, args.duration_s)
    if args.heldout:
        res["heldout_accuracy"] = accuracy(args.workdir, args.duration_s, heldout, base=base)
        res["heldout_accuracy_two_position_calibration"] = accuracy(args.workdir, args.duration_s, heldout,
                                                                    calibration="procedure", base=base)
    if args.json:
        print_json(res)
        return 0
    for tp in res["throughput"]:
        print(f"throughput at {tp['imu_hz']:.0f} Hz (samples/s of CPU time): fieldroll "
              f"{tp['fieldroll_cpu_samples_s']:,.0f} (median of 3, numba {'on' if tp['fieldroll_jit'] else 'OFF'}; "
              f"first 5 s incl. one-time costs {tp['fieldroll_warmup_cpu_s']:.2f} s), "
              f"imufusion {tp['imufusion_cpu_samples_s'] or 0:,.0f}, "
              f"ahrs EKF {tp['ahrs_ekf_cpu_samples_s'] or 0:,.0f}, filterpy 2-state "
              f"{tp['filterpy_2state_cpu_samples_s']:,.0f}")
    st = res["first_step_stall"]
    print(f"slowest feed_imu call of a fresh process (wall): {1e3 * st['without_warm_up']['slowest_feed_imu_s']:.0f} ms"
          f", after fusion.estimator.warm_up() {1e3 * st['with_warm_up']['slowest_feed_imu_s']:.1f} ms (warm_up "
          f"{st['with_warm_up']['warm_up_cpu_s']:.2f} s CPU)")
    rows = (res.get("accuracy", []) + res.get("accuracy_two_position_calibration", [])
            + res.get("accuracy_accel_calibrated", []) + res.get("heldout_accuracy", [])
            + res.get("heldout_accuracy_two_position_calibration", []))
    for row in rows:
        c = row["case"]
        tag = {"none": "", "procedure": "[two-position calibration procedure] ",
               "oracle": "[oracle: the simulator's true accel bias subtracted] "}[row["calibration"]]
        print(tag + f"seed {c['seed']} vib {c['vibration']} cam {c['camera_hz']} Hz turn {c['headland_turn']}: "
              f"floor {row['floor_mean_deg']:.3f}/{row['floor_max_deg']:.3f}  "
              + "  ".join(f"{e} {row.get(e + '_mean_deg', math.nan):.3f}/{row.get(e + '_max_deg', math.nan):.3f}"
                          for e in ("vision", "imu", "fused", "smoothed"))
              + f"  goals: fused mean {row.get('goal_fused_mean')} max {row.get('goal_fused_max')} smoothed "
              f"{row['goal_smoothed_mean']} vision {row['goal_vision_mean']}")
        cons = row.get("consistency", {})
        if cons:
            print("    roll sigma consistency at the ruler points (mean (err/sigma)^2, median sigma deg, within 2sd) "
                  + "  ".join(f"{e} {v['mean_nees']:.3f}/{v['median_sigma_deg']:.3f}/{v['frac_within_2sigma']:.2f}"
                              for e, v in cons.items()))
        if "smoothed_levelled_mean_deg" in row:
            print(f"    chain re-levelled against the accelerometer (offline): vision "
                  f"{row['vision_levelled_mean_deg']:.3f}/{row['vision_levelled_max_deg']:.3f} smoothed "
                  f"{row['smoothed_levelled_mean_deg']:.3f}/{row['smoothed_levelled_max_deg']:.3f}  goals: smoothed "
                  f"{row['goal_smoothed_levelled_mean']} vision {row['goal_vision_levelled_mean']}")
    if "delay" in res:
        d = res["delay"]
        print(f"delay {d['latency_s']} s: instantaneous roll error {d['inst_roll_mean_abs_deg_at_capture']:.3f} deg "
              f"fused at capture vs {d['inst_roll_mean_abs_deg_ignoring_delay']:.3f} deg ignoring the delay")
    return 0
