"""Scene-matching benchmark: the paper's method comparison (seed 001, Fig. 6: time cost, average error, match
rate) on the real rasters in ``../shared/data/scene_matching``, with moving images cut from them by known
similarity transforms, plus the real UAV image pairs (no ground truth: inliers and round-trip consistency)
and the speed goal (640x480 moving image against a cached 1000x1000 reference, one thread).

Semi-synthetic protocol (documented choices, the paper does not give all of them):

* sources: ``spot`` = UTM2GTIF.tiff (SPOT pan, 10 m/px, Chicago) and ``farm`` = dji_0027_on_map.tif (UAV
  photo projected to the ground, 0.1 m/px, grass fields, half of it no-data);
* two reference resolutions: ``full`` (the raster) and ``half`` (downsampled 2x, like the paper's 500 m /
  1000 m references); the moving image is always cut from the full raster, so against ``half`` it carries
  detail the reference lacks;
* moving image: 640x480 px (``full``) or 320x240 px (``half``) at ``f`` ~ U(2, 3) times the reference's
  resolution (``scale`` = 1/f given to the matcher, exact), footprint entirely on valid pixels and, to
  keep the trials on land as the paper's flight locations, with >= 75 % "textured" pixels (31-px mean
  Sobel magnitude >= half the scene median); the featureless Lake Michigan footprints are a separate row;
* modes: ``aligned`` (no rotation), ``rotated`` (U(-10, 10) deg), ``bright_noise`` (rotated, plus gain
  U(0.7, 1.3), offset U(-30, 30) grey levels, Gaussian noise sigma 8);
* a match is *correct* when ok and the centre error <= ``MATCH_TOL_PX`` = 5 reference px; match rate =
  correct / trials; mean error over the correct matches; ``false`` = ok but wrong (a confident wrong fix).

Timing is wall time of ``match_scene`` (the reference features are prepared once and cached), on one
OpenCV thread. The machine is shared: timings are noisy.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

HELP = "scene matching: the paper's method comparison on real rasters + UAV pairs + the 200 ms goal"
EXAMPLE = "fieldroll bench scene --runs 20 --json > scene.json"

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "scene_matching"
SOURCES = {
    "spot": DATA / "georef_rasters_geoapi" / "UTM2GTIF.tiff",
    "farm": DATA / "dji_oblique_farmland_projectimagetomap" / "dji_0027_on_map.tif",
}
PAIRS_DIR = DATA / "uav_nadir_consecutive_pairs"
MATCH_TOL_PX = 5.0
MODES = ("aligned", "rotated", "bright_noise")
RESOLUTIONS = {"full": (1.0, (640, 480)), "half": (0.5, (320, 240))}
MAX_ROT_DEG = 10.0
TEXTURED_FRACTION = 0.75


@dataclass(frozen=True, slots=True)
class Trial:
    """One semi-synthetic moving image with its truth (reference px)."""

    source: str
    resolution: str
    mode: str
    moving: np.ndarray
    scale: float
    center_px: tuple[float, float]
    rotation_deg: float


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--runs", type=int, default=20, help="moving images per source x resolution x mode (20)")
    p.add_argument("--methods", default="all", help="comma-separated methods (default: all)")
    p.add_argument("--seed", type=int, default=2017, help="random seed of the trials (2017)")
    p.add_argument("--timing-runs", type=int, default=30, help="matches for the 1000x1000 speed goal (30)")
    p.add_argument("--scale-error", type=float, default=0.0,
                   help="given scale multiplied by U(1-e, 1+e), like an altitude error (default 0: exact)")
    p.add_argument("--skip-pairs", action="store_true", help="skip the real UAV pairs")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _resize_exact(img: np.ndarray, factor: float) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    h, w = img.shape[:2]
    nw, nh = round(w * factor), round(h * factor)
    out = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
    sx, sy = nw / w, nh / h
    return out, np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


def _textured(gray: np.ndarray, valid: np.ndarray) -> np.ndarray:
    import cv2

    from vision.edges import edge_map

    e = cv2.blur(edge_map(gray, "sobel"), (31, 31))
    thr = 0.5 * float(np.median(e[valid]))
    return (e >= thr) & valid


def make_trials(source: str, resolution: str, mode: str, n: int, rng: np.random.Generator,
                want_textured: bool = True) -> tuple[Any, list[Trial]]:
    """Reference (``vision.scene.Reference``) and ``n`` trials for one scenario."""
    import cv2

    from vision.scene import load_reference, reference_from_array

    full = load_reference(SOURCES[source])
    src = full.gray
    valid = full.mask > 0 if full.mask is not None else np.ones(src.shape, bool)
    valid = cv2.erode(valid.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    textured = _textured(src, valid)
    factor, (W, H) = RESOLUTIONS[resolution]
    if factor == 1.0:
        ref, A_ref_from_src = full, np.eye(3)
    else:
        g, A_ref_from_src = _resize_exact(src, factor)
        m = None if full.mask is None else cv2.resize(full.mask, (g.shape[1], g.shape[0]),
                                                      interpolation=cv2.INTER_NEAREST)
        ref = reference_from_array(g, geo=None, name=f"{source}@{resolution}", mask=m)
    Hr, Wr = ref.shape
    trials: list[Trial] = []
    attempts = 0
    while len(trials) < n:
        attempts += 1
        if attempts > 200 * n + 1000:
            raise RuntimeError(f"{source}/{resolution}: cannot place {n} footprints")
        f = float(rng.uniform(2.0, 3.0))
        a = 0.0 if mode == "aligned" else float(rng.uniform(-MAX_ROT_DEG, MAX_ROT_DEG))
        cx, cy = float(rng.uniform(0, Wr - 1)), float(rng.uniform(0, Hr - 1))
        M_mov_from_ref = np.vstack([cv2.getRotationMatrix2D((cx, cy), a, f), [0, 0, 1]])
        M_mov_from_ref[:2, 2] += [(W - 1) / 2.0 - cx, (H - 1) / 2.0 - cy]
        M_mov_from_src = M_mov_from_ref @ A_ref_from_src
        foot = cv2.warpAffine(valid.astype(np.uint8), M_mov_from_src[:2], (W, H), flags=cv2.INTER_NEAREST,
                              borderValue=0)
        if not foot.all():
            continue
        tex = cv2.warpAffine(textured.astype(np.uint8), M_mov_from_src[:2], (W, H), flags=cv2.INTER_NEAREST)
        frac = float(tex.mean())
        if want_textured and frac < TEXTURED_FRACTION or (not want_textured and frac > 0.1):
            continue
        mov: np.ndarray = cv2.warpAffine(src, M_mov_from_src[:2], (W, H), flags=cv2.INTER_LINEAR)
        if mode == "bright_noise":
            gain, off = rng.uniform(0.7, 1.3), rng.uniform(-30, 30)
            noisy = mov.astype(np.float32) * gain + off + rng.normal(0.0, 8.0, mov.shape).astype(np.float32)
            mov = np.clip(noisy, 0, 255).astype(np.uint8)
        trials.append(Trial(source, resolution, mode, mov, 1.0 / f, (cx, cy), a))
    return ref, trials


def _score(results: list[tuple[Any, Trial]]) -> dict[str, Any]:
    errs, rot_errs, times = [], [], []
    correct = false = failed = 0
    stages: dict[str, int] = {}
    for r, t in results:
        times.append(r.time_s)
        if r.ok and "stage" in r.detail:
            stages[r.detail["stage"]] = stages.get(r.detail["stage"], 0) + 1
        if not r.ok:
            failed += 1
            continue
        e = math.hypot(r.center_px[0] - t.center_px[0], r.center_px[1] - t.center_px[1])
        if e <= MATCH_TOL_PX:
            correct += 1
            errs.append(e)
            rot_errs.append(abs(math.degrees(r.rotation_rad) - t.rotation_deg))
        else:
            false += 1
    n = len(results)
    return {
        "trials": n, "match_rate": correct / n if n else float("nan"), "correct": correct, "false": false,
        "failed": failed, "mean_error_px": float(np.mean(errs)) if errs else float("nan"),
        "max_error_px": float(np.max(errs)) if errs else float("nan"),
        "mean_rot_error_deg": float(np.mean(rot_errs)) if rot_errs else float("nan"),
        "median_ms": float(np.median(times) * 1e3) if times else float("nan"), "ok_by_stage": stages,
    }


def _pairs(methods: list[str], cfg: Any) -> list[dict[str, Any]]:
    """Real UAV pairs X1/X2: the central half of one matched in the other, both ways; round-trip error of the
    moving centre (px) as the consistency measure."""
    from vision.scene import load_moving, match_scene, reference_from_array

    rows = []
    for a_path in sorted(PAIRS_DIR.glob("?1.JPG")):
        b_path = a_path.with_name(a_path.name[0] + "2.JPG")
        img = {"1": load_moving(a_path), "2": load_moving(b_path)}
        h, w = img["1"].shape
        x0, y0 = w // 4, h // 4
        C = np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1.0]])  # full_from_crop
        refs = {k: reference_from_array(v, name=f"{a_path.name[0]}{k}") for k, v in img.items()}
        for m in methods:
            fwd = match_scene(refs["1"], img["2"][y0:y0 + h // 2, x0:x0 + w // 2], method=m, config=cfg)
            bwd = match_scene(refs["2"], img["1"][y0:y0 + h // 2, x0:x0 + w // 2], method=m, config=cfg)
            rt = float("nan")
            if fwd.ok and bwd.ok:
                T12 = fwd.T_ref_from_moving @ np.linalg.inv(C)  # 1_from_2
                T21 = bwd.T_ref_from_moving @ np.linalg.inv(C)  # 2_from_1
                c = np.array([(w - 1) / 2.0, (h - 1) / 2.0, 1.0])
                rt = float(np.hypot(*((T21 @ T12 @ c) - c)[:2]))
            rows.append({"pair": a_path.name[0], "method": m, "ok": [fwd.ok, bwd.ok],
                         "score": [fwd.score, bwd.score], "inliers": [fwd.inliers, bwd.inliers],
                         "rotation_deg": [math.degrees(fwd.rotation_rad), math.degrees(bwd.rotation_rad)],
                         "roundtrip_px": rt, "ms": [fwd.time_s * 1e3, bwd.time_s * 1e3],
                         "reason": fwd.reason or bwd.reason})
    return rows


def _timing(methods: list[str], n: int, rng: np.random.Generator, cfg: Any) -> dict[str, Any]:
    """640x480 moving images against a cached 1000x1000 reference (the SPOT raster resized to 1000 px wide,
    top 1000 rows); moving images cut from it at f ~ U(2, 3), rotated, brightness + noise."""
    import cv2

    from vision.scene import clear_cache, load_reference, match_scene, prepare_reference, reference_from_array

    spot = load_reference(SOURCES["spot"]).gray
    big = np.ascontiguousarray(cv2.resize(spot, (1000, round(spot.shape[0] * 1000 / spot.shape[1])))[:1000])
    ref = reference_from_array(big, name="spot-1000")
    out: dict[str, Any] = {}
    movs = []
    for _ in range(n):
        f = rng.uniform(2, 3)
        a = rng.uniform(-10, 10)
        cx, cy = rng.uniform(200, 800), rng.uniform(200, 800)
        M: np.ndarray = cv2.getRotationMatrix2D((cx, cy), a, f)
        M[:, 2] += [319.5 - cx, 239.5 - cy]
        m = cv2.warpAffine(big, M, (640, 480), borderMode=cv2.BORDER_REFLECT).astype(np.float32)
        m = np.clip(m * rng.uniform(0.7, 1.3) + rng.uniform(-30, 30) + rng.normal(0, 8, m.shape), 0, 255)
        movs.append((m.astype(np.uint8), 1.0 / f, (cx, cy)))
    for meth in methods:
        clear_cache()  # so that prepare_ms is the method's own reference preparation
        t0 = time.perf_counter()
        prepare_reference(ref, meth, cfg)
        prep = time.perf_counter() - t0
        times, cpu, ok = [], [], 0
        for mov, s, (cx, cy) in movs:
            c0 = time.thread_time()
            r = match_scene(ref, mov, scale=s, method=meth, config=cfg)
            cpu.append(time.thread_time() - c0)
            times.append(r.time_s)
            ok += int(r.ok and math.hypot(r.center_px[0] - cx, r.center_px[1] - cy) <= MATCH_TOL_PX)
        out[meth] = {"median_ms": float(np.median(times) * 1e3), "p90_ms": float(np.percentile(times, 90) * 1e3),
                     "median_cpu_ms": float(np.median(cpu) * 1e3),
                     "prepare_ms": prep * 1e3, "match_rate": ok / n}
    return out


def run(args: argparse.Namespace) -> int:
    import cv2

    from tools.common import print_json, progress
    from vision.scene import METHODS, SceneMatchConfig, match_scene, prepare_reference

    cv2.setNumThreads(1)
    methods = list(METHODS) if args.methods == "all" else [m.strip() for m in args.methods.split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"--methods: unknown {', '.join(unknown)}; choose from {', '.join(METHODS)}")
    if args.runs < 1:
        raise ValueError("--runs must be >= 1")
    cfg = SceneMatchConfig()
    rng = np.random.default_rng(args.seed)
    scenarios: list[tuple[str, str, str, bool]] = [(s, r, m, True) for s in SOURCES for r in RESOLUTIONS for m in MODES]
    scenarios += [("spot", "full", "rotated", False)]  # featureless (lake) footprints
    by_method: dict[str, list[tuple[Any, Trial]]] = {m: [] for m in methods}
    table: list[dict[str, Any]] = []
    unavailable: dict[str, str] = {}
    for src, res, mode, textured in progress(scenarios, desc="scenarios"):
        ref, trials = make_trials(src, res, mode, args.runs, rng, want_textured=textured)
        gains = rng.uniform(1 - args.scale_error, 1 + args.scale_error, len(trials)) if args.scale_error else \
            np.ones(len(trials))
        for meth in methods:
            if meth in unavailable:
                continue
            try:
                prepare_reference(ref, meth, cfg)
            except LookupError as e:  # the detector is not in this build (e.g. BRISK: OpenCV contrib only)
                unavailable[meth] = str(e)
                continue
            results = [(match_scene(ref, t.moving, scale=t.scale * g, method=meth, config=cfg), t)
                       for t, g in zip(trials, gains, strict=True)]
            if textured:
                by_method[meth].extend(results)
            row = {"source": src if textured else f"{src}-lake", "resolution": res, "mode": mode, "method": meth}
            row.update(_score(results))
            table.append(row)
    summary = {m: _score(v) for m, v in by_method.items() if v}
    pairs = [] if args.skip_pairs else _pairs([m for m in methods if m not in unavailable], cfg)
    usable = [m for m in methods if m not in unavailable]
    timing_rng = np.random.default_rng(args.seed + 1)
    timing = _timing(usable, args.timing_runs, timing_rng, cfg) if args.timing_runs > 0 else {}
    out = {"config": {"runs": args.runs, "seed": args.seed, "match_tol_px": MATCH_TOL_PX, "threads": 1,
                      "scale_error": args.scale_error},
           "summary": summary, "scenarios": table, "pairs": pairs, "timing_1000": timing,
           "unavailable": unavailable}
    if args.json:
        print_json(out)
        return 0
    print(f"scene matching, {args.runs} moving images per scenario, match = error <= {MATCH_TOL_PX} ref px, "
          f"given-scale error +-{args.scale_error:.0%} (timings on a shared machine: noisy)")
    print(f"{'method':10} {'rate':>5} {'false':>5} {'err px':>7} {'max px':>7} {'rot err':>7} {'ms':>7}"
          "   (all land scenarios)")
    for m, s in summary.items():
        print(f"{m:10} {s['match_rate']:5.2f} {s['false']:5d} {s['mean_error_px']:7.2f} {s['max_error_px']:7.2f} "
              f"{s['mean_rot_error_deg']:7.2f} {s['median_ms']:7.1f}")
    for m, s in summary.items():
        if s["ok_by_stage"]:
            print(f"  {m}: successful results by stage {s['ok_by_stage']}")
    print("\nper scenario (rate / mean err px / median ms):")
    keys = sorted({(r["source"], r["resolution"], r["mode"]) for r in table}, key=lambda k: table.index(
        next(r for r in table if (r["source"], r["resolution"], r["mode"]) == k)))
    print(f"{'scenario':28} " + " ".join(f"{m:>15}" for m in summary))
    for k in keys:
        cells = []
        for m in summary:
            r = next((r for r in table if (r["source"], r["resolution"], r["mode"], r["method"]) == (*k, m)), None)
            cells.append(f"{r['match_rate']:.2f}/{r['mean_error_px']:.1f}/{r['median_ms']:.0f}" if r else "-")
        print(f"{'/'.join(k):28} " + " ".join(f"{c:>15}" for c in cells))
    if pairs:
        print("\nreal UAV pairs (central half matched both ways; inliers or NCC; round trip px):")
        for m in summary:
            rows = [r for r in pairs if r["method"] == m]
            ok = sum(all(r["ok"]) for r in rows)
            rts = [r["roundtrip_px"] for r in rows if all(r["ok"])]
            desc = " ".join(f"{r['pair']}:{'/'.join(f'{s:.0f}' if s >= 1 else f'{s:.2f}' for s in r['score'])}"
                            if all(r["ok"]) else f"{r['pair']}:fail" for r in rows)
            med = float(np.median(rts)) if rts else float("nan")
            print(f"  {m:10} both-ok {ok}/{len(rows)}  median round trip {med:.2f} px  {desc}")
    if timing:
        print("\n640x480 vs cached 1000x1000 reference, 1 thread (goal: default median <= 200 ms; wall time, and the "
              "thread's CPU time, which a loaded machine inflates less):")
        for m, t in timing.items():
            print(f"  {m:10} median {t['median_ms']:7.1f} ms  p90 {t['p90_ms']:7.1f} ms  "
                  f"cpu {t['median_cpu_ms']:7.1f} ms  "
                  f"prepare {t['prepare_ms']:7.0f} ms  rate {t['match_rate']:.2f}")
    for m, why in unavailable.items():
        print(f"  {m}: unavailable ({why})")
    return 0
