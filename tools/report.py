"""``fieldroll report``: a self-contained HTML error-analysis report (plus PNG figures and JSON numbers).

Input: one or more logs written by ``fieldroll replay`` (the estimates on ``/fieldroll/<E>/rpy`` and
``/fieldroll/<E>/sigma``, registration quality on ``/fieldroll/vision/quality``, estimator health on
``/fieldroll/diagnostics``, the truth on ``/truth/inclinometer``). Output folder::

    DIR/index.html            the page (figures embedded as base64 PNG, opens offline)
    DIR/report.json           the numbers: per log, exactly ``fieldroll evaluate --json``, plus the tables
    DIR/<log>_<figure>.png    every figure as a PNG

The numbers come from :func:`tools.evaluate.evaluate_log`, so they equal ``fieldroll evaluate --json``.
"""

from __future__ import annotations

import argparse
import base64
import html
import io
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

HELP = "write an HTML error-analysis report (figures + numbers) for replayed logs"
EXAMPLE = "fieldroll report out/replayed.mcap -o out/report"

TRUTH_MARKERS_MAX_HZ = 2.0
"""Truth denser than this (motion capture) is drawn as a line, a level ruler's readings as markers."""

ESTIMATORS = ("vision", "imu", "fused", "smoothed")
COLORS = {"truth": "black", "vision": "tab:orange", "imu": "tab:green", "fused": "tab:blue", "smoothed": "tab:purple"}
DIAG_TOPIC = "/fieldroll/diagnostics"
QUALITY_TOPIC = "/fieldroll/vision/quality"
# counters worth a line in the health figure (cumulative rejections, failures, resets, keyframe changes)
HEALTH_WORDS = ("reject", "failed", "nonfinite", "out_of_range", "backwards", "gaps", "resets", "keyframe_changes")


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("logs", nargs="+", metavar="LOG.mcap", help="logs written by `fieldroll replay`")
    p.add_argument("-o", "--out", "--output", required=True, metavar="DIR", help="output folder (created)")
    p.add_argument("--truth-topic", default="/truth/inclinometer", help="truth topic (default %(default)s)")
    p.add_argument("--json", action="store_true", help="print a JSON summary of what was written")
    p.add_argument("--force", action="store_true", help="replace an existing report folder")


@dataclass
class Series:
    """Time series of one topic: t_s (relative to the log start), columns by name."""

    t_s: np.ndarray
    cols: dict[str, np.ndarray]


@dataclass
class LogData:
    path: str
    t0_ns: int
    truth: Series | None = None
    rpy: dict[str, Series] = field(default_factory=dict)
    sigma: dict[str, Series] = field(default_factory=dict)
    quality: Series | None = None
    diag: Series | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)


def _kv_float(v: str) -> float:
    try:
        return float(v)
    except ValueError:
        return {"true": 1.0, "false": 0.0}.get(v.strip().lower(), math.nan)


def _diag_series(recs: list[Any], t0_ns: int) -> Series | None:
    if not recs:
        return None
    rows: list[dict[str, float]] = []
    ts = []
    for r in recs:
        row: dict[str, float] = {}
        for status in getattr(r.value, "status", []):
            row["level"] = float(status.level)
            for kv in status.values:
                if "," in kv.value:  # a vector such as gyro_bias_deg_s = "x,y,z"
                    for axis, part in zip("xyz", kv.value.split(","), strict=False):
                        row[f"{kv.key}[{axis}]"] = _kv_float(part)
                else:
                    row[kv.key] = _kv_float(kv.value)
        rows.append(row)
        ts.append((r.t_ns - t0_ns) / 1e9)
    keys = sorted({k for row in rows for k in row})
    cols = {k: np.array([row.get(k, math.nan) for row in rows]) for k in keys}
    return Series(np.array(ts), cols)


def load_log(path: str, truth_topic: str) -> LogData:
    """Read what the report needs from a replayed log."""
    from logs.reader import LogReader

    # one pass: the topics replay writes are known by name, and metadata records are collected while reading
    wanted = [truth_topic, QUALITY_TOPIC, DIAG_TOPIC]
    wanted += [f"/fieldroll/{e}/{kind}" for e in ESTIMATORS for kind in ("rpy", "sigma")]
    rd = LogReader(path)
    recs = list(rd.records(wanted))
    t0 = min((r.t_ns for r in recs if r.t_ns > 0), default=0)
    d = LogData(path, t0, metadata=rd.stats.metadata)
    by_topic: dict[str, list[Any]] = {}
    from logs.contract import TYPE_DIAGNOSTIC_ARRAY, TYPE_VECTOR3_STAMPED

    for r in recs:  # only the types replay writes on these topics (as evaluate reads them)
        want = TYPE_DIAGNOSTIC_ARRAY if r.topic in (QUALITY_TOPIC, DIAG_TOPIC) else TYPE_VECTOR3_STAMPED
        if r.type_name == want:
            by_topic.setdefault(r.topic, []).append(r)

    def vec_series(rs: list[Any]) -> Series:
        t = np.array([(r.t_ns - t0) / 1e9 for r in rs])
        return Series(t, {"x": np.array([r.value.x for r in rs]), "y": np.array([r.value.y for r in rs]),
                          "z": np.array([r.value.z for r in rs])})

    if truth_topic in by_topic:
        d.truth = vec_series(by_topic[truth_topic])
    for e in ESTIMATORS:
        if f"/fieldroll/{e}/rpy" in by_topic:
            d.rpy[e] = vec_series(by_topic[f"/fieldroll/{e}/rpy"])
        if f"/fieldroll/{e}/sigma" in by_topic:
            d.sigma[e] = vec_series(by_topic[f"/fieldroll/{e}/sigma"])
    d.quality = _diag_series(by_topic.get(QUALITY_TOPIC, []), t0)
    d.diag = _diag_series(by_topic.get(DIAG_TOPIC, []), t0)
    return d


def truth_table(d: LogData, estimator: str) -> list[dict[str, float]]:
    """The paper's Table 1 for one estimator: at each truth point, actual, measured, |error| (deg)."""
    if d.truth is None or estimator not in d.rpy:
        return []
    s = d.rpy[estimator]
    ok = np.isfinite(s.cols["x"])
    if ok.sum() < 2:
        return []
    rows = []
    for i, (t, actual) in enumerate(zip(d.truth.t_s, d.truth.cols["x"], strict=True)):
        if not (s.t_s[ok][0] <= t <= s.t_s[ok][-1]) or not math.isfinite(actual):
            continue
        measured = float(np.interp(t, s.t_s[ok], s.cols["x"][ok]))
        rows.append({"n": i + 1, "t_s": float(t), "actual_deg": math.degrees(actual),
                     "measured_deg": math.degrees(measured), "abs_error_deg": abs(math.degrees(measured - actual))})
    return rows


def _png(fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def figures(d: LogData) -> dict[str, bytes]:
    """The report's figures as PNG bytes, keyed by a short name."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out: dict[str, bytes] = {}
    # 1. roll against time with the fused 3-sigma band
    fig, ax = plt.subplots(figsize=(11, 4.2))
    for e in ESTIMATORS:
        if e in d.rpy:
            s = d.rpy[e]
            ax.plot(s.t_s, np.degrees(s.cols["x"]), color=COLORS[e], lw=1.0 if e != "vision" else 0.8,
                    marker="." if e == "vision" else None, ms=3, label=e)
    if "fused" in d.rpy and "fused" in d.sigma:
        s, sg = d.rpy["fused"], d.sigma["fused"]
        sig = np.interp(s.t_s, sg.t_s, sg.cols["x"])
        r = np.degrees(s.cols["x"])
        ax.fill_between(s.t_s, r - 3 * np.degrees(sig), r + 3 * np.degrees(sig), color=COLORS["fused"], alpha=0.15,
                        label="fused ±3σ")
    if d.truth is not None:
        tt = np.asarray(d.truth.t_s)
        dense = len(tt) > 1 and (tt[-1] - tt[0]) > 0 and (len(tt) - 1) / (tt[-1] - tt[0]) > TRUTH_MARKERS_MAX_HZ
        if dense:  # motion capture at 100+ Hz: markers would hide every estimate
            ax.plot(tt, np.degrees(d.truth.cols["x"]), "k-", lw=0.8, alpha=0.8, label="truth")
        else:
            ax.plot(tt, np.degrees(d.truth.cols["x"]), "k+", ms=7, mew=1.5, label="truth (level ruler)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("roll [deg]")
    ax.grid(alpha=0.3)
    ax.legend(ncol=6, fontsize=8, loc="upper right")
    ax.set_title("Roll against time")
    out["roll"] = _png(fig)
    plt.close(fig)

    # 2. error at the truth points against time, and histograms
    tables = {e: truth_table(d, e) for e in ESTIMATORS}
    tables = {e: t for e, t in tables.items() if t}
    if tables:
        fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 3.8), gridspec_kw={"width_ratios": [2, 1]})
        allerr = []
        for e, rows in tables.items():
            t = [r["t_s"] for r in rows]
            err = [r["measured_deg"] - r["actual_deg"] for r in rows]
            allerr += err
            ax1.plot(t, err, ".-", color=COLORS[e], lw=0.8, label=e)
        lim = max(0.05, float(np.percentile(np.abs(allerr), 99)) * 1.1)
        bins = np.linspace(-lim, lim, 41)
        for e, rows in tables.items():
            err = [r["measured_deg"] - r["actual_deg"] for r in rows]
            ax2.hist(np.clip(err, -lim, lim), bins=bins, histtype="step", color=COLORS[e], lw=1.5, label=e)
        ax1.axhline(0, color="k", lw=0.5)
        ax1.set_xlabel("time [s]")
        ax1.set_ylabel("roll error at truth points [deg]")
        ax1.grid(alpha=0.3)
        ax1.legend(fontsize=8)
        ax2.set_xlabel("roll error [deg]")
        ax2.set_ylabel("count")
        ax2.grid(alpha=0.3)
        fig.suptitle("Error against the level ruler")
        out["error"] = _png(fig)
        plt.close(fig)

    # 3. health: registration inliers, rejections, keyframes; accelerometer rejections; gyro bias
    panels = []
    if d.quality is not None:
        panels.append("quality")
    if d.diag is not None:
        panels += ["counters", "bias"]
    if panels:
        fig, axes = plt.subplots(len(panels), 1, figsize=(11, 2.6 * len(panels)), sharex=True, squeeze=False)
        for ax, kind in zip(axes[:, 0], panels, strict=True):
            if kind == "quality" and d.quality is not None:
                q = d.quality
                for key in ("inliers", "matches"):
                    if key in q.cols:
                        ax.plot(q.t_s, q.cols[key], ".", ms=3, label=key)
                if "ok" in q.cols:
                    bad = q.cols["ok"] < 0.5
                    ax.plot(q.t_s[bad], np.zeros(bad.sum()), "rx", ms=6, label="failed registration")
                if "keyframe_id" in q.cols:
                    kf = q.cols["keyframe_id"]
                    change = np.flatnonzero(np.diff(kf) != 0) + 1
                    for i in change:
                        ax.axvline(q.t_s[i], color="gray", lw=0.5, alpha=0.6)
                ax.set_ylabel("registration")
                ax.set_title("Registration health (vertical lines: keyframe changes)", fontsize=9)
            elif kind == "counters" and d.diag is not None:
                for key, v in d.diag.cols.items():
                    if any(w in key for w in HEALTH_WORDS) and np.nanmax(np.abs(v), initial=0) > 0:
                        ax.plot(d.diag.t_s, v, lw=1, label=key)
                ax.set_ylabel("counters")
                ax.set_title("Estimator counters (cumulative)", fontsize=9)
            elif kind == "bias" and d.diag is not None:
                for key, v in d.diag.cols.items():
                    if key.startswith("gyro_bias"):  # not the counters that name the bias (levelling_bias_fits)
                        scale = 180 / math.pi if "_rad_s" in key else 1.0
                        ax.plot(d.diag.t_s, v * scale, lw=1, label=key.replace("_rad_s", "_deg_s"))
                ax.set_ylabel("gyro bias [deg/s]")
                ax.set_title("Gyro bias estimate (fused)", fontsize=9)
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7, ncol=4, loc="upper right")
        axes[-1, 0].set_xlabel("time [s]")
        out["health"] = _png(fig)
        plt.close(fig)
    return out


def _table_html(rows: list[dict[str, float]]) -> str:
    if not rows:
        return "<p>no estimate at the truth points</p>"
    errs = [r["abs_error_deg"] for r in rows]
    body = "".join(
        f"<tr><td>{r['n']}</td><td>{r['t_s']:.1f}</td><td>{r['actual_deg']:.2f}</td>"
        f"<td>{r['measured_deg']:.2f}</td><td>{r['abs_error_deg']:.2f}</td></tr>" for r in rows)
    foot = (f"<tr class='sum'><td colspan=4>Maximum error</td><td>{max(errs):.2f}</td></tr>"
            f"<tr class='sum'><td colspan=4>Minimum error</td><td>{min(errs):.2f}</td></tr>"
            f"<tr class='sum'><td colspan=4>Average error</td><td>{float(np.mean(errs)):.2f}</td></tr>")
    return ("<table class='t1'><tr><th>No.</th><th>t [s]</th><th>Actual [°]</th><th>Measured [°]</th>"
            f"<th>Abs. error [°]</th></tr>{body}{foot}</table>")


def _summary_html(ev: dict[str, Any]) -> str:
    rows = []
    for e in ESTIMATORS:
        m = ev.get("estimators", {}).get(e)
        if not m:
            continue
        tilt = m.get("tilt") or {}
        fmt = lambda v: "–" if v is None else f"{v:.3f}"  # noqa: E731
        rows.append(f"<tr><td>{e}</td><td>{m['n']}</td><td>{fmt(m['mean_abs_deg'])}</td><td>{fmt(m['max_abs_deg'])}</td>"
                    f"<td>{fmt(m['min_abs_deg'])}</td><td>{fmt(m['rmse_deg'])}</td><td>{fmt(m['p95_abs_deg'])}</td>"
                    f"<td>{fmt(tilt.get('rmse_deg'))}</td></tr>")
    floor = ev.get("floor")
    extra = ""
    if isinstance(floor, dict) and floor.get("mean_abs_deg") is not None:
        extra = (f"<p>Vibration floor (exact instantaneous roll against the level ruler): mean "
                 f"{floor['mean_abs_deg']:.3f}°, max {floor.get('max_abs_deg', float('nan')):.3f}°.</p>")
    return ("<table class='sum'><tr><th>estimator</th><th>n</th><th>mean |e| [°]</th><th>max |e| [°]</th>"
            "<th>min |e| [°]</th><th>RMSE [°]</th><th>p95 |e| [°]</th><th>tilt RMSE [°]</th></tr>"
            + "".join(rows) + "</table>" + extra)


CSS = """body{font-family:system-ui,sans-serif;margin:24px;max-width:1200px;color:#222}
h1{font-size:22px}h2{font-size:18px;border-bottom:1px solid #ccc;margin-top:32px}h3{font-size:15px}
table{border-collapse:collapse;font-size:12px;margin:8px 0}td,th{border:1px solid #ccc;padding:2px 8px;text-align:right}
th{background:#f2f2f2}tr.sum td{font-weight:bold;background:#fafafa}img{max-width:100%}
details{margin:6px 0}pre{background:#f7f7f7;padding:8px;font-size:11px;overflow:auto}
.grid{display:flex;flex-wrap:wrap;gap:16px}.grid>div{flex:1 1 260px}"""


REPORT_FILES = ("index.html", "report.json")
"""What every report folder holds (plus one ``<log stem>_<panel>.png`` per figure)."""


def _check_out_dir(out_dir: str, force: bool) -> bool:
    """Whether ``out_dir`` exists (an earlier report to replace); raises when it may not be replaced: it exists
    without ``force``, it is not a folder, or it holds anything but a report's files (never deleted)."""
    from logs.errors import LogWriteError

    if not os.path.lexists(out_dir):
        return False
    if not os.path.isdir(out_dir) or os.path.islink(out_dir):
        raise LogWriteError("exists and is not a folder", path=out_dir)
    if not force:
        raise LogWriteError("exists; pass --force to overwrite", path=out_dir)
    foreign = sorted(n for n in os.listdir(out_dir) if n not in REPORT_FILES and not n.endswith(".png"))
    if foreign:
        raise LogWriteError(f"holds files that are not a fieldroll report ({', '.join(foreign[:3])}); "
                            "choose another folder", path=out_dir)
    return True


def write_report(log_paths: list[str], out_dir: str, truth_topic: str = "/truth/inclinometer", *,
                 force: bool = False) -> dict[str, Any]:
    """Write the report for ``log_paths`` into the folder ``out_dir``; return what was written and the numbers.

    The folder's parent must exist. The folder appears only when complete: the report is written into
    ``OUT.tmp-<pid>`` beside it and renamed (a failure on any log leaves nothing, and removes the temporary folder).
    An existing ``out_dir`` is an error unless ``force``; then it is replaced as a whole (no stale figures of other
    logs stay), provided it holds only a report's files (``index.html``, ``report.json``, ``*.png``)."""
    import shutil

    from logs.writer import check_output_folder

    check_output_folder(out_dir)  # the report folder is created, its parent never (a typo would make a new tree)
    replace = _check_out_dir(out_dir, force)
    tmp = f"{os.path.normpath(out_dir)}.tmp-{os.getpid()}"
    if os.path.lexists(tmp):  # left by a killed run of a process with this pid
        shutil.rmtree(tmp)
    os.makedirs(tmp)
    try:
        res = _write_report(log_paths, tmp, out_dir, truth_topic)
        if replace:
            old = f"{os.path.normpath(out_dir)}.old-{os.getpid()}"
            if os.path.lexists(old):  # left by a killed run of a process with this pid
                shutil.rmtree(old)
            os.replace(out_dir, old)
            try:
                os.replace(tmp, out_dir)
            except BaseException:
                os.replace(old, out_dir)  # the earlier report goes back under its name
                raise
        else:
            os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # the temporary folder only (the error propagates)
        raise
    if replace:
        try:
            shutil.rmtree(old)
        except OSError as e:  # the new report is in place; only the earlier one's removal failed
            warnings.warn(f"{out_dir}: the replaced report is left as {old} ({e.strerror})", stacklevel=2)
    return res


def _write_report(log_paths: list[str], out_dir: str, final: str, truth_topic: str) -> dict[str, Any]:
    """The report's files, written into ``out_dir`` and named (in the result) as in the folder ``final``, where
    they will be."""
    from tools import __version__
    from tools.evaluate import evaluate_log

    t_start = time.perf_counter()
    numbers: dict[str, Any] = {"version": __version__, "logs": []}
    sections = []
    written: list[str] = []
    stems: set[str] = set()
    for path in log_paths:
        d = load_log(path, truth_topic)
        ev = evaluate_log(path)
        if not ev["estimators"]:  # as `fieldroll evaluate`
            from logs.errors import LogFormatError

            raise LogFormatError("no estimator output in this log: run `fieldroll replay` first", path=path)
        stem = Path(path).stem
        k = 1
        while stem in stems:  # two logs of the same name from different folders: figures of both kept
            k += 1
            stem = f"{Path(path).stem}-{k}"
        stems.add(stem)
        figs = figures(d)
        imgs = []
        for name, png in figs.items():
            (Path(out_dir) / f"{stem}_{name}.png").write_bytes(png)
            written.append(str(Path(final) / f"{stem}_{name}.png"))
            imgs.append(f"<img alt='{name}' src='data:image/png;base64,{base64.b64encode(png).decode()}'>")
        tables = {e: truth_table(d, e) for e in ESTIMATORS if e in d.rpy}
        numbers["logs"].append({"log": path, "evaluate": ev, "table1": tables})
        cfg = d.metadata.get("fieldroll.config", {})
        ver = d.metadata.get("fieldroll.version", {})
        sim = d.metadata.get("fieldroll.simulation", {})
        t1 = "".join(f"<div><h3>{e}</h3>{_table_html(rows)}</div>" for e, rows in tables.items())
        meta = "".join(
            f"<details><summary>{html.escape(title)}</summary><pre>"
            + html.escape("\n".join(f"{k} = {v}" for k, v in sorted(m.items()))) + "</pre></details>"
            for title, m in (("configuration (fieldroll.config)", cfg), ("software version", ver),
                             ("simulation parameters", sim)) if m)
        sections.append(
            f"<h2>{html.escape(Path(path).name)}</h2>"
            f"<p>{ev.get('n_truth', 0)} truth points on <code>{html.escape(str(ev.get('truth_topic')))}</code></p>"
            + _summary_html(ev) + "".join(imgs)
            + "<h3>Table 1 (the paper's layout) per estimator</h3><div class='grid'>" + t1 + "</div>" + meta)
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>fieldroll report</title><style>{CSS}</style>"
            f"</head><body><h1>fieldroll error analysis</h1><p>fieldroll {__version__}, generated "
            f"{time.strftime('%Y-%m-%d %H:%M:%S')}, {len(log_paths)} log(s). Errors are roll errors against the "
            "level-ruler truth at its stamps (estimates interpolated), in degrees.</p>"
            + "".join(sections) + "</body></html>")
    index = Path(out_dir) / "index.html"
    index.write_text(page, encoding="utf-8")
    from tools.common import dumps_json

    (Path(out_dir) / "report.json").write_text(dumps_json(numbers), encoding="utf-8")
    written = [str(Path(final) / "index.html"), str(Path(final) / "report.json")] + written
    return {"out": final, "files": written, "numbers": numbers, "time_s": time.perf_counter() - t_start}


def run(args: argparse.Namespace) -> int:
    from tools.common import print_json

    res = write_report(list(args.logs), args.out, args.truth_topic, force=args.force)
    if args.json:
        print_json({"out": res["out"], "files": res["files"], "time_s": res["time_s"]})
    else:
        print(f"report: {res['files'][0]} ({len(res['files'])} files, {res['time_s']:.1f} s)")
    return 0
