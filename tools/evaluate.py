"""``fieldroll evaluate``: each estimator of a replayed log against the level-ruler truth.

Every estimator's ``/fieldroll/E/rpy`` is linearly interpolated to each truth stamp of
``/truth/inclinometer`` (x = roll, y = pitch, NaN when not measured), roll on the circle (across +-180 deg); points
outside an estimator's time span, or inside a gap of its output (longer than :data:`MAX_GAP_PERIODS` of its median
interval and than :data:`MAX_GAP_MIN_S`: e.g. frames that failed to register), are left out for it: no value is
made up where the estimator gave none. Per estimator: n, mean/max/min/RMS/95th-percentile absolute roll error (deg)
and, when the truth has pitch, the tilt error (angle between true and estimated gravity directions). When the log has
``/truth/attitude_instantaneous`` (simulated logs), ``floor`` gives the same statistics for the exact
instantaneous attitude (with vibration) against the ruler: the error a perfect vibration-following
estimate would have.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

import numpy as np

from fusion.conventions import gravity_dir_body_batch, wrap_angle_rad
from logs import contract as c

HELP = "compare each estimator of a replayed log with the inclinometer truth (paper's Table 1 style)"
EXAMPLE = "fieldroll evaluate field.replay.mcap --json"

TOPIC_TRUTH_INSTANTANEOUS = "/truth/attitude_instantaneous"
ESTIMATORS = ("vision", "imu", "fused", "smoothed")
UNKNOWN_SIGMA_MIN_RAD = math.pi
"""A sigma above this marks the component 'unknown' (replay writes tools.replay.UNKNOWN_SIGMA_RAD): ignored."""


MAX_GAP_PERIODS = 2.5
"""A truth point between two outputs of an estimator further apart than this many of its median output intervals
(and than :data:`MAX_GAP_MIN_S`) is left out for that estimator."""
MAX_GAP_MIN_S = 0.5


def _wrapped(a_rad: np.ndarray) -> np.ndarray:
    """Angles (or their differences) wrapped to [-pi, pi)."""
    return (a_rad + math.pi) % (2.0 * math.pi) - math.pi


def _interp(t_src: np.ndarray, v_src: np.ndarray, t_dst: np.ndarray, *, angle: bool = False) -> np.ndarray:
    """``v_src`` (at ``t_src``, ns) linearly interpolated to ``t_dst``; NaN outside the span of its finite values
    and inside its gaps (see :data:`MAX_GAP_PERIODS`). ``angle``: on the circle (unwrapped, then wrapped back to
    [-pi, pi))."""
    if len(t_src) == 0:
        return np.full(len(t_dst), np.nan)
    ok = np.isfinite(v_src)
    if not np.any(ok):
        return np.full(len(t_dst), np.nan)
    t_ok = t_src[ok]
    ts, vs = t_ok.astype(float), v_src[ok]
    if angle:
        vs = np.unwrap(vs)
    out = np.interp(t_dst.astype(float), ts, vs)
    if angle:
        out = _wrapped(out)
    out[(t_dst < t_ok[0]) | (t_dst > t_ok[-1])] = np.nan
    if len(t_ok) >= 2:
        dt = np.diff(ts)
        max_gap = max(MAX_GAP_PERIODS * float(np.median(dt)), MAX_GAP_MIN_S * 1e9)
        j = np.clip(np.searchsorted(ts, t_dst.astype(float), side="left"), 1, len(ts) - 1)  # ts[j-1] < t <= ts[j]
        exact = (ts[j] == t_dst) | (ts[j - 1] == t_dst)
        out[(dt[j - 1] > max_gap) & ~exact] = np.nan
    return out


def error_stats(err_rad: np.ndarray) -> dict[str, Any]:
    """Statistics (deg) of signed errors in rad; NaN entries ignored."""
    e = np.abs(np.asarray(err_rad, dtype=float))
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {"n": 0, "mean_abs_deg": math.nan, "max_abs_deg": math.nan, "min_abs_deg": math.nan,
                "rmse_deg": math.nan, "p95_abs_deg": math.nan}
    d = np.degrees(e)
    return {"n": int(d.size), "mean_abs_deg": float(d.mean()), "max_abs_deg": float(d.max()),
            "min_abs_deg": float(d.min()), "rmse_deg": float(math.sqrt(float(np.mean(d * d)))),
            "p95_abs_deg": float(np.percentile(d, 95))}


def tilt_stats(roll_t: np.ndarray, pitch_t: np.ndarray, roll_e: np.ndarray,
               pitch_e: np.ndarray) -> dict[str, Any] | None:
    """Tilt error statistics (deg) where truth pitch and estimates are finite; None where there is no such point
    (the ``tilt`` key is then absent: the truth has no pitch, or the estimator's pitch is unknown)."""
    ok = np.isfinite(roll_t) & np.isfinite(pitch_t) & np.isfinite(roll_e) & np.isfinite(pitch_e)
    if not np.any(ok):
        return None
    a, b = gravity_dir_body_batch(roll_t[ok], pitch_t[ok]), gravity_dir_body_batch(roll_e[ok], pitch_e[ok])
    ang = np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=1), np.sum(a * b, axis=1)))
    return {"rmse_deg": float(math.sqrt(float(np.mean(ang * ang)))), "mean_deg": float(ang.mean()),
            "max_deg": float(ang.max())}


def _read(path: str, remap: dict[str, str] | None, truth_topic: str) -> dict[str, tuple[np.ndarray, np.ndarray,
                                                                                        np.ndarray]]:
    from logs.reader import LogReader

    sigma_topics = {f"/fieldroll/{e}/sigma" for e in ESTIMATORS}
    topics = {truth_topic, TOPIC_TRUTH_INSTANTANEOUS} | {f"/fieldroll/{e}/rpy" for e in ESTIMATORS}
    rows: dict[str, list[tuple[int, float, float]]] = {t: [] for t in topics | sigma_topics}
    unknown: dict[str, dict[int, tuple[bool, bool]]] = {t: {} for t in sigma_topics}
    for r in LogReader(path, remap=remap).records(topics | sigma_topics):
        v = r.value
        if r.type_name != c.TYPE_VECTOR3_STAMPED:
            continue
        if r.topic in sigma_topics:
            ux, uy = v.x > UNKNOWN_SIGMA_MIN_RAD, v.y > UNKNOWN_SIGMA_MIN_RAD
            if ux or uy:
                unknown[r.topic][r.t_ns] = (ux, uy)
            rows[r.topic].append((r.t_ns, math.nan if ux else v.x, math.nan if uy else v.y))
            continue
        rows[r.topic].append((r.t_ns, v.x, v.y))
    for e in ESTIMATORS:  # a component written with an 'unknown' sigma is not an estimate
        unk = unknown[f"/fieldroll/{e}/sigma"]
        if unk:
            rows[f"/fieldroll/{e}/rpy"] = [(t, math.nan if unk.get(t, (False, False))[0] else x,
                                            math.nan if unk.get(t, (False, False))[1] else y)
                                           for t, x, y in rows[f"/fieldroll/{e}/rpy"]]
    out = {}
    for t, lst in rows.items():
        a = np.array(lst, dtype=float).reshape(-1, 3)
        order = np.argsort(a[:, 0], kind="stable")
        a = a[order]
        out[t] = (np.array([x[0] for x in sorted(lst)], dtype=np.int64) if lst else np.zeros(0, np.int64),
                  a[:, 1], a[:, 2])
    return out


def evaluate_log(path: str, *, truth_topic: str = c.TOPIC_TRUTH, remap: dict[str, str] | None = None,
                 points: bool = False) -> dict[str, Any]:
    """Evaluate a replayed log; returns the JSON object of ``fieldroll evaluate --json``.

    With ``points=True`` an extra key ``points`` holds per-truth-point rows (t_ns, truth and estimates, rad;
    ``<e>_sigma_roll_rad``: the estimator's claimed roll 1-sigma there, NaN where it is written as unknown).
    """
    from logs.errors import LogFormatError

    data = _read(path, remap, truth_topic)
    tt, roll_t, pitch_t = data[truth_topic]
    if len(tt) == 0:
        raise LogFormatError("no truth messages (level-ruler readings) to evaluate against", path=path,
                             topic=truth_topic)
    # not an angle (a corrupt reading): no truth there; NaN stays NaN (pitch NaN = not measured)
    bad_r = np.isfinite(roll_t) & ~(np.abs(roll_t) <= math.pi)
    bad_p = np.isfinite(pitch_t) & ~(np.abs(pitch_t) <= 0.5 * math.pi)
    if np.any(bad_r) or np.any(bad_p):
        import warnings

        from logs.reader import LogWarning

        warnings.warn(LogWarning(f"{path}: topic {truth_topic}: {int(np.count_nonzero(bad_r))} truth reading(s) with "
                                 f"|roll| > pi and {int(np.count_nonzero(bad_p))} with |pitch| > pi/2 rad ignored"),
                      stacklevel=2)
        roll_t = np.where(bad_r | ~np.isfinite(roll_t), np.nan, roll_t)
        pitch_t = np.where(bad_p, np.nan, pitch_t)
    if not np.any(np.isfinite(roll_t)):
        raise LogFormatError(f"none of the {len(tt)} truth messages has a finite roll to evaluate against", path=path,
                             topic=truth_topic)
    result: dict[str, Any] = {"log": path, "truth_topic": truth_topic, "n_truth": int(len(tt)), "estimators": {}}
    has_pitch = bool(np.any(np.isfinite(pitch_t)))
    rows: dict[str, Any] = {"t_ns": tt.tolist(), "truth_roll_rad": roll_t.tolist()}
    for e in ESTIMATORS:
        te, re, pe = data[f"/fieldroll/{e}/rpy"]
        if len(te) == 0:
            continue
        r_i = _interp(te, re, tt, angle=True)
        p_i = _interp(te, pe, tt)
        st = error_stats(_wrapped(r_i - roll_t))
        if st["n"] == 0:
            continue
        tilt = tilt_stats(roll_t, pitch_t, r_i, p_i) if has_pitch else None
        if tilt is not None:
            st["tilt"] = tilt
        result["estimators"][e] = st
        rows[f"{e}_roll_rad"] = r_i.tolist()
        ts, sr, _ = data[f"/fieldroll/{e}/sigma"]
        rows[f"{e}_sigma_roll_rad"] = _interp(ts, sr, tt).tolist()
    ti, ri, pi = data[TOPIC_TRUTH_INSTANTANEOUS]
    if len(ti):
        r_i = _interp(ti, ri, tt, angle=True)
        fl = error_stats(_wrapped(r_i - roll_t))
        tilt = tilt_stats(roll_t, pitch_t, r_i, _interp(ti, pi, tt)) if has_pitch else None
        if tilt is not None:
            fl["tilt"] = tilt
        result["floor"] = fl
        rows["instantaneous_roll_rad"] = r_i.tolist()
    if points:
        result["points"] = rows
        # the text's time origin: the earliest stamp of the truth and estimate topics, as in fieldroll report
        result["t0_ns"] = int(min(int(v[0][0]) for v in data.values() if len(v[0])))
    return result


MAX_POINT_ROWS = 100
"""The text report lists every truth point (the paper's Table 1) up to this many; beyond, ``--points`` lists them."""


def format_table(res: dict[str, Any], *, all_points: bool = False) -> str:
    """Text report: per-point table (truth and each estimator's error, deg; when there are at most
    :data:`MAX_POINT_ROWS` points, or ``all_points``) and a summary table."""
    pts = res.get("points", {})
    names = [e for e in ESTIMATORS if e in res["estimators"]]
    lines = [f"{res['log']}: {res['n_truth']} truth points on {res['truth_topic']}", ""]
    if pts and not all_points and len(pts["t_ns"]) > MAX_POINT_ROWS:
        lines[-1:] = [f"(the {len(pts['t_ns'])} points: --points lists them)", ""]
        pts = {}
    if pts:
        hdr = f"{'#':>3} {'t_s':>8} {'ruler_deg':>9} " + " ".join(f"{n + '_deg':>12} {'err':>6}" for n in names)
        lines.append(hdr)
        t0 = res.get("t0_ns", pts["t_ns"][0])
        for i, t in enumerate(pts["t_ns"]):
            tr = pts["truth_roll_rad"][i]
            cells = []
            for n in names:
                v = pts[f"{n}_roll_rad"][i]
                if math.isfinite(v):
                    err_deg = abs(math.degrees(wrap_angle_rad(v - tr)))
                    cells.append(f"{math.degrees(v):>12.2f} {err_deg:>6.2f}")
                else:
                    cells.append(f"{'-':>12} {'-':>6}")
            lines.append(f"{i + 1:>3} {(t - t0) / 1e9:>8.2f} {math.degrees(tr):>9.2f} " + " ".join(cells))
        lines.append("")
    lines.append(f"{'estimator':<10} {'n':>4} {'mean_abs':>9} {'max_abs':>8} {'min_abs':>8} {'rmse':>7} "
                 f"{'p95':>7} {'tilt_rmse':>9}   (deg)")
    rows = [(n, res["estimators"][n]) for n in names]
    if "floor" in res:
        rows.append(("floor", res["floor"]))
    for n, s in rows:
        tilt = s.get("tilt", {}).get("rmse_deg", math.nan)
        lines.append(f"{n:<10} {s['n']:>4} {s['mean_abs_deg']:>9.3f} {s['max_abs_deg']:>8.3f} "
                     f"{s['min_abs_deg']:>8.3f} {s['rmse_deg']:>7.3f} {s['p95_abs_deg']:>7.3f} {tilt:>9.3f}")
    return "\n".join(lines)


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="LOG.mcap", help="a log written by `fieldroll replay`")
    p.add_argument("--truth-topic", default=c.TOPIC_TRUTH,
                   help="level-ruler topic (Vector3Stamped, x = roll rad; default %(default)s)")
    from tools.common import add_remap_option

    add_remap_option(p)
    p.add_argument("--points", action="store_true",
                   help=f"list every truth point in the text report (the default up to {MAX_POINT_ROWS} points)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from logs.reader import parse_remap
    from tools.common import print_json

    res = evaluate_log(args.log, truth_topic=args.truth_topic, remap=parse_remap(args.remap), points=not args.json)
    if args.json:
        print_json(res)  # stdout holds exactly this one object, also when no estimator is in the log
    elif res["estimators"]:
        print(format_table(res, all_points=args.points))
    if not res["estimators"]:
        print(f"fieldroll: error: {args.log}: no estimator output in this log: run `fieldroll replay` first",
              file=sys.stderr)
        return 1
    return 0
