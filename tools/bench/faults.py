"""``fieldroll bench faults``: the fault table of issue 8, and the anchors on the same NaN input.

Part 1 (``--anchors``): a static IMU stream at a known roll with ONE NaN gyro+accel sample (and, separately,
one NaN every ``--nan-every`` samples) fed to our :class:`fusion.estimator.Estimator` and to the anchor
libraries (imufusion, ahrs EKF and Madgwick, vqf, a filterpy 2-state Kalman filter on gyro+accel roll).
Reported per filter: is the roll finite 1 s after the NaN, and its error at the end.

Part 2 (``--table``): a simulated log (``tools.simulator``), each fault of ``tools/faults.py`` injected,
``fieldroll replay`` and ``tools.evaluate.evaluate_log`` on each; per fault: replay exit code, what the
doctor and the estimator report, NaN count in the estimates, fused/smoothed error vs the clean run.

Re-run everything with one command: ``fieldroll bench faults --anchors --table``.
Anchor packages are bench-only (pyproject extra ``bench``).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HELP = "fault table (replay under each injected fault vs the clean log) and anchors on NaN input"
EXAMPLE = "fieldroll bench faults --anchors --table --workdir /tmp/faults"

G = 9.80665
IMU_HZ = 200.0
ROLL_DEG = 3.0


def _stream(n: int, nan_at: list[int], seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    r = math.radians(ROLL_DEG)
    f = G * np.array([0.0, math.sin(r), math.cos(r)])
    gyro = rng.normal(0, 0.002, (n, 3))
    acc = f + rng.normal(0, 0.02, (n, 3))
    for i in nan_at:
        gyro[i, 0] = math.nan
        acc[i, 1] = math.nan
    return gyro, acc


def _roll_from_q_wxyz(q: np.ndarray) -> float:
    w, x, y, z = q
    return math.degrees(math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)))


def _run_ours(gyro: np.ndarray, acc: np.ndarray) -> np.ndarray:
    from fusion.estimator import Estimator

    est = Estimator()
    out = np.full(len(gyro), math.nan)
    for i in range(len(gyro)):
        est.feed_imu(1_000_000_000 + int(i * 1e9 / IMU_HZ), gyro[i], acc[i])
        out[i] = math.degrees(est.state.roll_rad)
    return out


def _run_imufusion(gyro: np.ndarray, acc: np.ndarray) -> np.ndarray:
    import imufusion

    a = imufusion.Ahrs()
    out = np.empty(len(gyro))
    if hasattr(a, "set_sample_period"):  # imufusion >= 1.3
        a.set_sample_period(1 / IMU_HZ)
        for i in range(len(gyro)):
            a.update_no_magnetometer(np.degrees(gyro[i]), acc[i] / G)
            out[i] = imufusion.quaternion_to_euler(a.get_quaternion())[0]
    else:  # pragma: no cover - imufusion 1.2 (its API: not in the stubs of imufusion >= 1.3)
        for i in range(len(gyro)):
            a.update_no_magnetometer(np.degrees(gyro[i]), acc[i] / G, 1 / IMU_HZ)  # type: ignore[call-arg]
            out[i] = a.quaternion.to_euler()[0]  # type: ignore[attr-defined]
    return out


def _run_ahrs(kind: str, gyro: np.ndarray, acc: np.ndarray) -> np.ndarray:
    import ahrs

    f = ahrs.filters.EKF(frequency=IMU_HZ) if kind == "ekf" else ahrs.filters.Madgwick(frequency=IMU_HZ)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    out = np.empty(len(gyro))
    for i in range(len(gyro)):
        try:
            q = f.update(q, gyro[i], acc[i]) if kind == "ekf" else f.updateIMU(q, gyro[i], acc[i])
        except ValueError:  # ahrs' EKF refuses a NaN a-priori quaternion: it stays broken from here on
            q = np.full(4, math.nan)
        out[i] = _roll_from_q_wxyz(q)
    return out


def _run_vqf(gyro: np.ndarray, acc: np.ndarray) -> np.ndarray:
    from vqf import VQF

    v = VQF(1 / IMU_HZ)
    out = np.empty(len(gyro))
    for i in range(len(gyro)):
        v.update(np.ascontiguousarray(gyro[i]), np.ascontiguousarray(acc[i]))
        out[i] = _roll_from_q_wxyz(v.getQuat6D())
    return out


def _run_filterpy(gyro: np.ndarray, acc: np.ndarray) -> np.ndarray:
    from filterpy.kalman import KalmanFilter

    dt = 1 / IMU_HZ
    kf = KalmanFilter(dim_x=2, dim_z=1, dim_u=1)  # state: roll, gyro-x bias
    kf.F = np.array([[1.0, -dt], [0.0, 1.0]])
    kf.B = np.array([[dt], [0.0]])
    kf.H = np.array([[1.0, 0.0]])
    kf.Q = np.diag([1e-7, 1e-10])
    kf.R = np.array([[1e-3]])
    kf.P = np.diag([0.1, 1e-4])
    out = np.empty(len(gyro))
    for i in range(len(gyro)):
        kf.predict(u=np.array([[gyro[i, 0]]]))
        kf.update(np.array([[math.atan2(acc[i, 1], acc[i, 2])]]))
        out[i] = math.degrees(float(kf.x[0, 0]))
    return out


ANCHORS = {
    "fieldroll Estimator": _run_ours,
    "imufusion Ahrs": _run_imufusion,
    "ahrs EKF": lambda g, a: _run_ahrs("ekf", g, a),
    "ahrs Madgwick": lambda g, a: _run_ahrs("madgwick", g, a),
    "vqf VQF": _run_vqf,
    "filterpy KalmanFilter": _run_filterpy,
}


def anchors_on_nan(n: int = 4000, nan_at: int = 1000, nan_every: int = 300, seed: int = 0) -> list[dict[str, Any]]:
    """Per filter: roll finite 1 s after one NaN sample; error at the end (one NaN; NaN every ``nan_every``)."""
    rows = []
    one = _stream(n, [nan_at], seed)
    many = _stream(n, list(range(nan_every - 1, n, nan_every)), seed)
    for name, fn in ANCHORS.items():
        row: dict[str, Any] = {"filter": name}
        try:
            r1 = fn(*one)
            rm = fn(*many)
        except Exception as e:  # an anchor that raises on NaN is a result too
            row.update(error=f"{type(e).__name__}: {e}")
            rows.append(row)
            continue
        after = int(nan_at + IMU_HZ)
        row["finite_1s_after_one_nan"] = bool(np.isfinite(r1[after]))
        row["finite_at_end_one_nan"] = bool(np.isfinite(r1[-1]))
        row["end_error_deg_one_nan"] = float(abs(r1[-1] - ROLL_DEG))
        row["finite_at_end_nan_every"] = bool(np.isfinite(rm[-1]))
        row["end_error_deg_nan_every"] = float(abs(rm[-1] - ROLL_DEG))
        rows.append(row)
    return rows


# -- part 2: replay under each fault -------------------------------------------------------------------------
FAULT_AT_S = 3.0  # the same schedule as tests/test_faults.py
FAULT_LEN_S = 3.0
RECOVERY_S = 3.0
WHAT_COUNTERS = ("imu_nonfinite", "imu_out_of_range", "imu_backwards", "imu_clock_steps", "gaps", "resets",
                 "vision_failed", "vision_rejected_gate", "vision_rejected_invalid", "vision_rejected_stale",
                 "keyframe_changes")


def fault_cases() -> dict[str, tuple[list[Any], float, float]]:
    """Name -> (message-level faults, window start s, window end s)."""
    from tools import faults as F

    a, b = FAULT_AT_S, FAULT_AT_S + FAULT_LEN_S
    return {
        "nan_inf_every_300": ([F.nan_imu(300)], 0.0, math.inf),
        "duplicated_messages": ([F.duplicate(50)], 0.0, math.inf),
        "clock_step_back_2s": ([F.clock_step(a, -2.0)], a, a + 2.0),
        "imu_gap_3s": ([F.imu_gap(a, 3.0)], a, a + 3.0),
        "black_frames_3s": ([F.black_frames(a, FAULT_LEN_S)], a, b),
        "undecodable_frames_3s": ([F.garbage_frames(a, FAULT_LEN_S)], a, b),
        "no_camera": ([F.no_camera()], 0.0, math.inf),
    }


def _nan_roll_estimates(path: Path) -> int:
    from logs.reader import LogReader
    from logs.samples import Vector3Sample

    n = 0
    for r in LogReader(path).records(sensor_order=False):
        if r.topic.startswith("/fieldroll/") and isinstance(r.value, Vector3Sample):
            n += not math.isfinite(r.value.x)
    return n


def _point_errors(path: Path, t_first: int) -> dict[str, dict[float, float]]:
    from tools.evaluate import evaluate_log

    p = evaluate_log(str(path), points=True)["points"]
    rel = [(t - t_first) / 1e9 for t in p["t_ns"]]
    out = {}
    for e in ("vision", "imu", "fused", "smoothed"):
        if f"{e}_roll_rad" in p:
            err = np.degrees(np.abs(np.array(p[f"{e}_roll_rad"]) - np.array(p["truth_roll_rad"])))
            out[e] = {round(t, 3): float(v) for t, v in zip(rel, err, strict=True) if math.isfinite(v)}
    return out


def _mean(d: dict[float, float], keep: Any) -> float:
    v = [x for t, x in d.items() if keep(t)]
    return float(np.mean(v)) if v else math.nan


def fault_table(work: Path, duration_s: float = 13.0, seed: int = 3) -> list[dict[str, Any]]:
    """Replay the clean simulated log and each faulty copy; errors at the inclinometer points (deg)."""
    import warnings

    from logs.errors import LogError
    from logs.reader import LogReader
    from tools import faults as F
    from tools.doctor import diagnose
    from tools.replay import replay
    from tools.simulator import SimConfig, simulate

    work.mkdir(parents=True, exist_ok=True)
    clean = work / f"clean_{duration_s:g}s_seed{seed}.mcap"
    if not clean.exists():
        simulate(SimConfig(duration_s=duration_s, seed=seed), clean)
    t_first = next(iter(LogReader(clean).iter_raw()))[2].log_time
    cases: dict[str, tuple[Path, float, float]] = {"clean": (clean, 0.0, -math.inf)}
    for name, (faults, a, b) in fault_cases().items():
        p = work / f"{name}.mcap"
        F.rewrite(clean, p, faults, force=True)
        cases[name] = (p, a, b)
    for frac in (0.3, 0.7):
        p = work / f"truncated_{int(frac * 100)}.mcap"
        F.truncate(clean, p, frac)
        cases[f"truncated_{int(frac * 100)}pct"] = (p, frac * duration_s, math.inf)
    chunks = F.chunk_offsets(clean)
    k = next(i for i, (off, _n) in enumerate(chunks) if i > 0 and off > 0.25 * clean.stat().st_size)
    p = work / "corrupt_chunk.mcap"
    F.corrupt_chunk(clean, p, k)
    cases["corrupt_chunk"] = (p, math.nan, math.nan)
    p = work / "first_chunk_lost.mcap"
    F.corrupt_chunk(clean, p, 0)
    cases["first_chunk_lost"] = (p, 0.0, 1.0)
    p = work / "random_bytes.mcap"
    F.random_bytes(clean, p, 20, seed=seed)
    cases["random_bytes_20"] = (p, 0.0, math.inf)
    p = work / "empty.mcap"
    F.empty(p)
    cases["empty"] = (p, 0.0, math.inf)
    rows = []
    ref: dict[str, dict[float, float]] = {}
    for name, (src, a, b) in cases.items():
        out = work / f"{name}.out.mcap"
        doc = diagnose(str(src))
        row: dict[str, Any] = {"fault": name, "doctor": ",".join(sorted({pr.code for pr in doc.problems})) or "-"}
        t = time.perf_counter()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                summ = replay(str(src), str(out), force=True)
        except (LogError, ValueError) as e:
            row["replay"] = f"error: {str(e)[:70]}"
            rows.append(row)
            continue
        row["replay"] = "ok"
        row["wall_s"] = round(time.perf_counter() - t, 2)
        cnt = summ["counters"]
        row["what_we_do"] = ",".join(f"{k}={cnt[k]}" for k in WHAT_COUNTERS if cnt.get(k)) or "-"
        row["nan_roll"] = _nan_roll_estimates(out)  # 0 by construction: replay's last-line guard drops them ...
        row["nonfinite_replaced"] = sum(summ.get("nonfinite_replaced", {}).values())  # ... so count the guard's work
        if name == "corrupt_chunk":
            rd = LogReader(src)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                list(rd.iter_raw())
            lo, hi = rd.stats.lost_ranges_ns[0]
            a, b = (lo - t_first) / 1e9, (hi - t_first) / 1e9
            row["window_s"] = f"{a:.1f}-{b:.1f}"
        err = _point_errors(out, t_first)
        if name == "clean":
            ref = err
        for est in ("fused", "smoothed", "vision"):
            if est not in err:
                continue
            row[f"{est}_mean_deg"] = _mean(err[est], lambda t: True)
            row[f"clean_{est}_mean_deg"] = _mean(ref[est], lambda t, pts=err[est]: t in pts)  # same points
            if math.isfinite(b) and b + RECOVERY_S < duration_s - 1:
                row[f"{est}_after_recovery_deg"] = _mean(err[est], lambda t, b=b: t > b + RECOVERY_S)
                row[f"clean_{est}_after_recovery_deg"] = _mean(ref[est], lambda t, b=b: t > b + RECOVERY_S)
        rows.append(row)
    return rows


def _print_rows(rows: list[dict[str, Any]]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    print(" | ".join(keys))
    for r in rows:
        cells = []
        for k in keys:
            v = r.get(k, "")
            cells.append(f"{v:.3f}" if isinstance(v, float) else str(v))
        print(" | ".join(cells))


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--anchors", action="store_true", help="anchors vs ours on NaN input")
    parser.add_argument("--table", action="store_true", help="replay under each injected fault")
    parser.add_argument("--duration-s", type=float, default=13.0, help="simulated log length (default 13)")
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--workdir", "--work", dest="work", default="bench_out/faults", metavar="DIR",
                        help="folder for the faulty logs and outputs (default %(default)s)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from tools.common import print_json

    result: dict[str, Any] = {}
    if args.anchors or not args.table:
        result["anchors_nan"] = anchors_on_nan(seed=args.seed)
    if args.table:
        result["fault_table"] = fault_table(Path(args.work), args.duration_s, args.seed)
    if args.json:
        print_json(result)
    else:
        for name, rows in result.items():
            print(f"== {name}")
            _print_rows(rows)
    return 0


if __name__ == "__main__":  # pragma: no cover
    p = argparse.ArgumentParser(description=HELP)
    configure(p)
    sys.exit(run(p.parse_args()))
