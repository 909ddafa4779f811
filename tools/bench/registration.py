"""``fieldroll bench registration``: accuracy, failures and speed of image registration.

Sections (each re-runnable with one command; timing figures depend on the machine load):

1. **Paper section 3.1** on real field photos (the maize stills and the carrot-field images, resized to
   ``--width`` px): the target is the original rotated by 2 deg (alternately +2 and -2, to check the sign)
   about the image centre and cropped to its central ``CROP`` part, then scaled (0.6, 0.8, 1.2, 1.4),
   salted with salt-and-pepper noise (density 0.02-0.08) or brightened (+-30, +-50 grey levels);
   ``--runs`` runs per condition (the runs cycle through the images; noise is re-drawn each run, seeded).
   Per detector and condition: mean absolute angle error of the registered runs, failures (not
   registered, or an error above ``GROSS_DEG``), median time per pair (both images detected) and per
   frame against a cached reference.
2. **Ratio sweep** of the default detector over the same conditions (``--ratios``): the basis of the
   default ``ratio``.
3. **Oxford graf** 1->2 and 1->3 (real, ground-truth homographies): mean corner error in pixels.
4. **Speed**: a new 640x480 frame against a keyframe whose features are cached, one OpenCV thread (the predicted
   path as the tracker runs it by default: on half-resolution frames with the last full-resolution pass).
5. **Simulator** (``tools.simulator``): the tracker in ``keyframe`` mode (calibrated, predicted tracking) and the
   variants of :data:`SIM_MODES` (e.g. ``keyframe-fullres`` on the frames as rendered, ``keyframe-global`` the first
   tracker: every frame detected and ratio-test matched) and ``paper`` mode
   on straight runs (seeds 0-3, 60 s) and on runs with the 180 deg headland turn: median error of the
   roll change between frame and keyframe, NIS of ``var_rad2``, accumulated false roll over 90 deg (and
   180 deg) of yaw, keyframe changes per minute, drift of the composed roll after each straight run and
   the tracker's CPU time per frame. ``--sections sim --sim-dir DIR`` caches the simulated logs;
   ``--sim-canopy-height-m`` runs them under a crop canopy (``SimConfig.canopy_height_m``).
6. **Real video** (``maize_croprow_video/1.mp4``: 4.6 s at 60 fps, forward-oblique over maize rows; crops stand out
   of the ground plane, motion blur; no truth): the robustness of the predicted path of every predicted tracker
   configuration of section 5 on frame pairs at 60, 20 and 5 fps and through the tracker (:func:`video_section`).

Plots like the paper's Figures 6-8 (MAE and time against scale / noise / brightness) go to ``--out DIR``
together with ``registration.json`` and ``registration.txt``.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

HELP = "registration benchmark: paper 3.1 (2 deg under scale/noise/brightness), ratio sweep, Oxford graf, speed"
EXAMPLE = "fieldroll bench registration --runs 100 --out out/bench_registration"

ANGLE_DEG = 2.0
CROP = 0.8
GROSS_DEG = 0.5
SCALES = (0.6, 0.8, 1.2, 1.4)
NOISES = (0.02, 0.04, 0.06, 0.08)
BRIGHTNESS = (-50, -30, 30, 50)
DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


SIM_MODES: dict[str, dict[str, Any]] = {
    "keyframe": {},  # default: predicted (local) tracking against the keyframe, global matching as fallback
    "keyframe-global": {"predict": False, "min_inliers_keep": 60, "downsample": 1},  # the first tracker: every
    # frame detected and ratio-test matched, its keyframe threshold, the frames as rendered
    "paper": {"mode": "paper", "downsample": 1},  # the paper's chain on the frames as rendered
    "keyframe-fullres": {"downsample": 1},  # the predicted path on the frames as rendered (the default until
    # TrackerConfig.downsample)
    "keyframe-ds2": {"full_resolution_pass": False},  # on half-resolution frames only, without the last pass
    "keyframe-ds4": {"downsample": 4},  # on quarter-resolution frames, then the last full-resolution pass
    "keyframe-1pass": {"predict_refine_passes": 0, "predict_coarse_iterations": 30},  # the speed setting: the
    # predicted path without its re-warp pass
    "keyframe-half": {"predict_coarse_half": True},  # the first (coarse) pass on half of the tracked resolution
    "keyframe-keep60": {"min_inliers_keep": 60},  # keyframes kept down to 60 inliers (e.g. under a crop canopy)
    "keyframe-refine0.5": {"register": {"refine_threshold_px": 0.5}},  # a tighter refit: one plane of two under a
    # crop canopy; better on the simulator, worse on the real video (RegisterConfig.refine_threshold_px)
}
"""Tracker configurations compared by the simulator section (``TrackerConfig`` keyword arguments; ``register``: a dict
of ``RegisterConfig`` keyword arguments, see :func:`tracker_config`)."""
SECTIONS = ("paper", "ratio", "graf", "speed", "sim", "video")
VIDEO = DATA / "maize_croprow_video" / "1.mp4"
VIDEO_STEPS = (1, 3, 12)
"""Frame steps of the video section's pairs: 60, 20 and 5 fps (5 fps: the simulated logs' default camera rate)."""
VIDEO_HFOV_DEG = 70.0
VIDEO_MOUNT_PITCH_DEG = 30.0
"""Assumed intrinsics (horizontal field of view, square pixels, centred) and camera pitch of the maize video, whose
calibration is unknown: they only position the expected ground normal and the sky mask of the tracker."""


def tracker_config(mode: str) -> Any:
    """The ``TrackerConfig`` of a :data:`SIM_MODES` entry."""
    from vision.config import TrackerConfig, config_from_dict

    return config_from_dict(TrackerConfig, SIM_MODES[mode], where=f"SIM_MODES[{mode!r}]")


def default_images() -> list[Path]:
    maize = sorted((DATA / "maize_croprow_video" / "images").glob("*.jpg"))
    carrot = sorted((DATA / "cwfid_carrot_field" / "images").glob("*.png"))
    return maize + carrot


def configure(p: argparse.ArgumentParser) -> None:
    from tools.common import nonnegative_float

    p.add_argument("--images", nargs="+", metavar="IMG", help="field photos (default: maize stills + carrot images)")
    p.add_argument("--runs", type=int, default=100, help="runs per condition (default 100)")
    p.add_argument("--detectors", nargs="+", help="detectors to compare (default: every registered one)")
    p.add_argument("--ratios", nargs="*", type=float, default=[0.6, 0.7, 0.8, 0.9],
                   help="ratio-test thresholds swept with the default detector (default 0.6 0.7 0.8 0.9; none: skip)")
    p.add_argument("--width", type=int, default=640, help="photos are resized to this width, px (default 640)")
    p.add_argument("--speed-runs", type=int, default=50, help="frames timed per detector in the speed section")
    p.add_argument("--sections", nargs="+", default=list(SECTIONS), choices=list(SECTIONS),
                   help="sections to run (default all)")
    p.add_argument("--sim-seeds", nargs="+", type=int, default=[0, 1, 2, 3], help="simulator seeds (default 0-3)")
    p.add_argument("--sim-duration-s", type=float, default=60.0, help="length of each straight simulated run, s")
    p.add_argument("--sim-modes", nargs="+", choices=list(SIM_MODES), help="tracker configurations of the simulator "
                   "and video sections (default all: keyframe = predicted tracking on half-resolution frames with a "
                   "last full-resolution pass, keyframe-fullres = on the frames as rendered, keyframe-ds2 = without "
                   "the last pass, keyframe-ds4 = on quarter resolution, keyframe-1pass = without its re-warp pass, "
                   "keyframe-half = its first pass on half of the tracked resolution, "
                   "keyframe-keep60 = min_inliers_keep 60, keyframe-refine0.5 = a 0.5 px refit threshold, "
                   "keyframe-global = the first tracker, paper)")
    p.add_argument("--sim-canopy-height-m", type=nonnegative_float, default=0.0, metavar="M",
                   help="simulator section under a crop canopy this high (SimConfig.canopy_height_m; default 0: flat)")
    p.add_argument("--workdir", "--sim-dir", dest="sim_dir", metavar="DIR",
                   help="where simulated logs are cached (default OUT/sim or a temp dir)")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise and crop offsets (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("-o", "--out", "--output", dest="out", metavar="DIR",
                   help="write registration.json, registration.txt and the figures here")


# ---------------------------------------------------------------------------------------------- conditions
def conditions() -> list[tuple[str, float]]:
    """(experiment, value) of every condition; ``("rotation", 0)`` is the plain 2 deg rotation."""
    out: list[tuple[str, float]] = [("rotation", 0.0)]
    out += [("scale", s) for s in SCALES]
    out += [("noise", d) for d in NOISES]
    out += [("brightness", float(b)) for b in BRIGHTNESS]
    return out


def salt_and_pepper(img: np.ndarray, density: float, rng: np.random.Generator) -> np.ndarray:
    """MATLAB ``imnoise(I, 'salt & pepper', d)``: a fraction ``d`` of the pixels set to 0 or 255 (half each)."""
    out = img.copy()
    u = rng.random(img.shape)
    out[u < density / 2] = 0
    out[(u >= density / 2) & (u < density)] = 255
    return out


def make_target(img: np.ndarray, angle_deg: float, experiment: str, value: float, rng: np.random.Generator,
                offset_px: tuple[int, int] = (0, 0)) -> np.ndarray:
    """The paper's target image: ``img`` rotated by ``angle_deg`` (CCW as displayed) about its centre,
    the central ``CROP`` window cut out (shifted by ``offset_px``), then the condition applied."""
    import cv2

    h, w = img.shape[:2]
    M = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle_deg, 1.0)
    rot = cv2.warpAffine(img, M, (w, h), flags=cv2.INTER_LINEAR)
    cw, ch = int(w * CROP), int(h * CROP)
    x0, y0 = (w - cw) // 2 + offset_px[0], (h - ch) // 2 + offset_px[1]
    b = np.ascontiguousarray(rot[y0:y0 + ch, x0:x0 + cw])
    if experiment == "scale":
        b = cv2.resize(b, (round(cw * value), round(ch * value)), interpolation=cv2.INTER_LINEAR)
    elif experiment == "noise":
        b = salt_and_pepper(b, value, rng)
    elif experiment == "brightness":
        b = np.clip(b.astype(np.int16) + int(value), 0, 255).astype(np.uint8)
    return b


def load_images(paths: list[Path], width: int) -> list[tuple[str, np.ndarray]]:
    import cv2

    from vision.images import read_gray

    out = []
    for p in paths:
        g = read_gray(str(p))
        h = round(g.shape[0] * width / g.shape[1])
        out.append((p.name, cv2.resize(g, (width, h), interpolation=cv2.INTER_AREA)))
    return out


# ---------------------------------------------------------------------------------------------- section 1/2
def run_conditions(images: list[tuple[str, np.ndarray]], detector: str, runs: int, seed: int, *,
                   overrides: dict[str, Any] | None = None, progress_desc: str = "") -> dict[str, Any]:
    """Every condition x ``runs`` for one detector; returns per-condition statistics."""
    from tools.common import progress
    from vision.config import RegisterConfig
    from vision.register import detect_features, prepare, register_features

    cfg = RegisterConfig(detector=detector, **(overrides or {}))
    ref: dict[str, Any] = {}
    ref_ms: list[float] = []
    for name, img in images:
        t0 = time.perf_counter()
        ga = prepare(img, cfg)
        ref[name] = (ga, detect_features(ga, cfg, prepared=True))
        ref_ms.append(1e3 * (time.perf_counter() - t0))
    ref_med_ms = statistics.median(ref_ms)
    out: dict[str, Any] = {}
    conds = conditions()
    for ci, (experiment, value) in enumerate(progress(conds, desc=progress_desc or detector, unit="cond")):
        rng = np.random.default_rng([seed, ci])  # stable per condition (str hashes vary between processes)
        errs, frame_ms, cpu_ms, fails, inl, mat = [], [], [], 0, [], []
        reasons: dict[str, int] = {}
        for k in range(runs):
            name, img = images[k % len(images)]
            angle = ANGLE_DEG if k % 2 == 0 else -ANGLE_DEG
            off = (int(rng.integers(-8, 9)), int(rng.integers(-8, 9)))
            b = make_target(img, angle, experiment, value, rng, off)
            t0, c0 = time.perf_counter(), time.process_time()
            gb = prepare(b, cfg)
            fb = detect_features(gb, cfg, prepared=True)
            ga, fa = ref[name]
            r = register_features(fa, fb, (img.shape[1], img.shape[0]), (b.shape[1], b.shape[0]), config=cfg,
                                  images=(ga, gb))
            frame_ms.append(1e3 * (time.perf_counter() - t0))
            cpu_ms.append(1e3 * (time.process_time() - c0))
            inl.append(r.inliers)
            mat.append(r.matches)
            err = math.degrees(r.rotation_rad) - angle if r.ok else math.nan
            if not r.ok or abs(err) > GROSS_DEG:
                fails += 1
                key = r.reason if not r.ok else f"|error| > {GROSS_DEG} deg"
                reasons[key.split(" (")[0]] = reasons.get(key.split(" (")[0], 0) + 1
            else:
                errs.append(err)
        med = statistics.median(frame_ms)
        out[f"{experiment}:{value:g}"] = {
            "experiment": experiment, "value": value, "runs": runs, "registered": len(errs), "failures": fails,
            "mae_deg": float(np.mean(np.abs(errs))) if errs else math.nan,
            "max_abs_error_deg": float(np.max(np.abs(errs))) if errs else math.nan,
            "mean_error_deg": float(np.mean(errs)) if errs else math.nan,
            "frame_ms_median": med, "pair_ms_median": med + ref_med_ms,
            "frame_cpu_ms_median": statistics.median(cpu_ms),
            "matches_mean": float(np.mean(mat)), "inliers_mean": float(np.mean(inl)), "failure_reasons": reasons,
        }
    return out


# ---------------------------------------------------------------------------------------------- section 3
def graf(detector: str) -> dict[str, Any]:
    """Mean corner error (px) of the estimated homography against the Oxford ground truth, 1->2 and 1->3."""
    from vision.geometry import image_corners_px
    from vision.images import read_gray
    from vision.register import register_pair

    d = DATA / "oxford_graf_homography"
    a = read_gray(str(d / "img1.ppm"))
    res: dict[str, Any] = {}
    for j in (2, 3):
        b = read_gray(str(d / f"img{j}.ppm"))
        H_gt = np.loadtxt(d / f"H1to{j}p")
        r = register_pair(a, b, detector=detector)
        c = image_corners_px(a.shape[1], a.shape[0])
        err = math.nan
        if np.all(np.isfinite(r.H_b_from_a)):
            pe = np.c_[c, np.ones(4)] @ r.H_b_from_a.T
            pg = np.c_[c, np.ones(4)] @ H_gt.T
            err = float(np.mean(np.linalg.norm(pe[:, :2] / pe[:, 2:] - pg[:, :2] / pg[:, 2:], axis=1)))
        res[f"1->{j}"] = {"ok": r.ok, "reason": r.reason, "inliers": r.inliers, "matches": r.matches,
                          "mean_corner_error_px": err, "time_ms": 1e3 * r.time_s}
    return res


# ---------------------------------------------------------------------------------------------- section 4
PREDICTION_ERROR_DEG = 0.5
PREDICTION_ERROR_PX = 3.0
"""Error of the prediction in the speed section's predicted path: the frame-to-frame motion at 5 Hz changes
by less than this between frames on the simulator logs (constant-velocity prediction)."""


def speed(detector: str, runs: int, seed: int) -> dict[str, Any]:
    """Median ms to register a new 640x480 frame against a cached keyframe (and whole pairs).

    ``frame``: the global path (detect the new frame, ratio-test matching, MSAC, LK refinement:
    :func:`vision.register.register_features`). ``predicted``: the tracker's path with its default settings
    (:func:`vision.register.register_predicted`: no detection in the new frame, which is shrunk by
    ``TrackerConfig.downsample`` and given the last full-resolution pass; the keyframe's corners are tracked from a
    prediction that is off by up to ``PREDICTION_ERROR_DEG`` / ``PREDICTION_ERROR_PX``), with the keyframe's shrunk
    image and corners (:func:`vision.register.track_points`) cached like its features.
    """
    import cv2

    from vision.config import RegisterConfig, TrackerConfig
    from vision.images import downsample_gray, downsample_transform
    from vision.register import (
        TRACK_CELL_PX,
        detect_features,
        prepare,
        register_features,
        register_predicted,
        track_points,
    )

    cv2.setNumThreads(1)
    cfg = RegisterConfig(detector=detector)
    tcfg = TrackerConfig(register=cfg)
    f = tcfg.downsample
    S = downsample_transform(f)
    size = (640 // f, 480 // f)
    imgs = [cv2.resize(g, (640, 480), interpolation=cv2.INTER_AREA)
            for _, g in load_images(default_images(), 640)]
    rng = np.random.default_rng(seed)
    frame, pair, cpu, oks, pcpu, pwall, poks, perr = [], [], [], 0, [], [], 0, []
    for k in range(runs):
        a = imgs[k % len(imgs)]
        ang = float(rng.uniform(-3, 3))
        M: np.ndarray = cv2.getRotationMatrix2D((319.5, 239.5), ang, 1.0)
        M[:, 2] += rng.uniform(-10, 10, 2)
        b = cv2.warpAffine(a, M, (640, 480))
        t0 = time.perf_counter()
        ga = prepare(a, cfg)
        fa = detect_features(ga, cfg, prepared=True)
        t1, c1 = time.perf_counter(), time.thread_time()
        gb = prepare(b, cfg)
        fb = detect_features(gb, cfg, prepared=True)
        r = register_features(fa, fb, (640, 480), (640, 480), config=cfg, images=(ga, gb))
        t2, c2 = time.perf_counter(), time.thread_time()
        frame.append(1e3 * (t2 - t1))
        cpu.append(1e3 * (c2 - c1))
        pair.append(1e3 * (t2 - t0))
        oks += int(r.ok)
        # predicted path as the tracker runs it (TrackerConfig.downsample, full_resolution_pass): the keyframe's shrunk
        # image and corners cached with the keyframe; the prediction is off a little
        ga_s = downsample_gray(ga, f)
        pts = track_points(ga_s, max_points=tcfg.predict_max_points, cell_px=TRACK_CELL_PX // f)
        Mp = cv2.getRotationMatrix2D((319.5, 239.5), ang + float(rng.uniform(-1, 1)) * PREDICTION_ERROR_DEG, 1.0)
        Mp[:, 2] = M[:, 2] + rng.uniform(-1, 1, 2) * PREDICTION_ERROR_PX
        H_pred = S @ np.vstack([Mp, [0.0, 0.0, 1.0]]) @ np.linalg.inv(S)
        t3, c3 = time.perf_counter(), time.thread_time()
        gb = prepare(b, cfg)
        gb_s = downsample_gray(gb, f)
        full = (ga, gb, f) if tcfg.full_pass_active else None
        rp = register_predicted(pts, ga_s, gb_s, H_pred, size, size, full=full, **tcfg.predict_options())
        t4, c4 = time.perf_counter(), time.thread_time()
        pwall.append(1e3 * (t4 - t3))
        pcpu.append(1e3 * (c4 - c3))
        poks += int(rp.ok and rp.inliers >= tcfg.min_inliers_keep)
        if rp.ok:
            perr.append(abs(math.degrees(rp.rotation_rad) - ang))
    return {"frame_ms_median": statistics.median(frame), "pair_ms_median": statistics.median(pair),
            "frame_cpu_ms_median": statistics.median(cpu), "frame_cpu_ms_min": min(cpu),
            "runs": runs, "registered": oks,
            "predicted_ms_median": statistics.median(pwall), "predicted_cpu_ms_median": statistics.median(pcpu),
            "predicted_cpu_ms_min": min(pcpu), "predicted_registered": poks,
            "predicted_abs_err_mean_deg": float(np.mean(perr)) if perr else math.nan}


# ---------------------------------------------------------------------------------------------- section 5
def simulated_log(out_dir: Path, *, seed: int, turn: bool, duration_s: float, canopy_height_m: float = 0.0) -> Path:
    """A simulator log (cached in ``out_dir``): a straight run or one with the 180 deg headland turn, over a flat
    field or under a crop canopy ``canopy_height_m`` high (``SimConfig.canopy_height_m``)."""
    from tools.simulator import SimConfig, simulate

    canopy = f"_canopy{canopy_height_m:g}m" if canopy_height_m > 0 else ""
    path = out_dir / f"sim_{'turn' if turn else 'straight'}_seed{seed}_{duration_s:g}s{canopy}.mcap"
    if not path.exists():
        simulate(SimConfig(duration_s=duration_s, seed=seed, headland_turn=turn, canopy_height_m=canopy_height_m),
                 path, force=True)
    return path


def track_log(path: Path, config: Any) -> dict[str, np.ndarray]:
    """Run a :class:`vision.tracker.RollTracker` over a simulated log and compare with the exact truth.

    Returns per-frame arrays: ``t_s``, ``ok``, ``delta_err_rad`` (frame-vs-keyframe roll change minus the
    true change between the two capture times), ``roll_err_rad`` (composed roll minus the true roll,
    relative to the first frame), ``var_rad2``, ``yaw_true_rad``, ``keyframe_id``, ``inliers``, ``ms``
    (wall), ``cpu_ms`` (thread CPU time of ``feed``), ``predicted`` (1 when the predicted path registered
    the frame), ``reanchored``.
    """
    from fusion.conventions import euler_from_R
    from logs import contract as c
    from logs.reader import LogReader, read_metadata
    from tools.simulator import METADATA_NAME, SimConfig, Trajectory, camera_mount
    from vision.images import decode_image
    from vision.tracker import RollTracker

    scfg = SimConfig.from_metadata(read_metadata(path)[METADATA_NAME])
    traj = Trajectory(scfg)
    R_bo, _ = camera_mount(scfg)

    def truth(t_ns: int) -> Any:
        return traj.sample([(t_ns - scfg.start_ns) / 1e9])

    rows: dict[str, list[float]] = {k: [] for k in ("t_s", "ok", "delta_err_rad", "roll_err_rad", "var_rad2",
                                                    "yaw_true_rad", "keyframe_id", "inliers", "ms", "rms_px",
                                                    "points", "cpu_ms", "predicted", "reanchored")}
    tracker = None
    err0 = None
    for rec in LogReader(path).records({c.TOPIC_IMAGE_COMPRESSED}):
        f = rec.value
        kin = truth(f.t_ns)
        if tracker is None:
            tracker = RollTracker(config, K=scfg.K(), D=None, image_size=(scfg.width_px, scfg.height_px),
                                  R_base_from_optical=R_bo, initial_roll_rad=float(kin.roll_inst_rad[0]),
                                  initial_pitch_rad=float(kin.pitch_inst_rad[0]))
        g = decode_image(f.data, f.format)
        t0, c0 = time.perf_counter(), time.thread_time()
        m = tracker.feed(f.t_ns, g)
        rows["ms"].append(1e3 * (time.perf_counter() - t0))
        rows["cpu_ms"].append(1e3 * (time.thread_time() - c0))
        rows["predicted"].append(m.extra.get("path", 0.0))
        rows["reanchored"].append(m.extra.get("reanchored", 0.0))
        R_t = kin.R_world_from_body[0]
        kf = truth(m.keyframe_t_ns).R_world_from_body[0] if m.keyframe_t_ns else R_t
        d_true = euler_from_R(kf.T @ R_t)[0]
        is_kf_itself = m.keyframe_t_ns == f.t_ns
        roll_err = m.roll_rad - float(kin.roll_inst_rad[0])
        if err0 is None and m.ok:
            err0 = roll_err
        rows["t_s"].append((f.t_ns - scfg.start_ns) / 1e9)
        rows["ok"].append(float(m.ok and not is_kf_itself))
        rows["delta_err_rad"].append(m.delta_roll_rad - d_true if m.ok and not is_kf_itself else math.nan)
        rows["roll_err_rad"].append(roll_err - (err0 or 0.0) if m.ok else math.nan)
        rows["var_rad2"].append(m.var_rad2)
        rows["yaw_true_rad"].append(float(kin.yaw_rad[0]))
        rows["keyframe_id"].append(m.keyframe_id)
        rows["inliers"].append(m.inliers)
        rows["rms_px"].append(m.reprojection_rms_px)
        rows["points"].append(m.extra.get("refined_points", 0.0) or m.inliers)
    out = {k: np.asarray(v, float) for k, v in rows.items()}
    out["turn_start_s"] = np.asarray(
        (scfg.duration_s - (math.pi / math.radians(scfg.turn_yaw_rate_deg_s) + scfg.turn_ramp_s)) / 2
        if scfg.headland_turn else math.nan)
    return out


def _false_roll_deg(tr: dict[str, np.ndarray], yaw_span_deg: float) -> float:
    """Change of the composed roll error from the turn start until the yaw has turned ``yaw_span_deg``."""
    ts = float(tr["turn_start_s"])
    t, err, yaw = tr["t_s"], tr["roll_err_rad"], tr["yaw_true_rad"]
    good = np.isfinite(err)
    i0 = int(np.argmin(np.where(good, np.abs(t - ts), np.inf)))
    turned = np.abs(yaw - yaw[i0]) >= math.radians(yaw_span_deg) - 1e-9
    idx = np.nonzero(turned & good & (t >= t[i0]))[0]
    if idx.size == 0:
        return math.nan
    return math.degrees(err[idx[0]] - err[i0])


def sim_section(out_dir: Path, seeds: list[int], duration_s: float, modes: list[str] | None = None,
                canopy_height_m: float = 0.0) -> dict[str, Any]:
    """Calibrated roll on simulator logs: frame-vs-keyframe error, NIS, false roll in the headland turn,
    keyframe changes per minute and drift of the composed roll over the straight runs."""
    import cv2

    cv2.setNumThreads(1)
    res: dict[str, Any] = {"seeds": seeds, "straight_duration_s": duration_s, "canopy_height_m": canopy_height_m,
                           "modes": {}}
    for mode in modes or list(SIM_MODES):
        cfg = tracker_config(mode)
        d_err, nis, ms, cpu, kf_changes, frames, drift = [], [], [], [], 0, 0, []
        turn_kf, turn_frames, predicted, reanchors = 0, 0, [], 0
        turns: list[dict[str, float]] = []
        for seed in seeds:
            tr = track_log(simulated_log(out_dir, seed=seed, turn=False, duration_s=duration_s,
                                         canopy_height_m=canopy_height_m), cfg)
            ok = np.isfinite(tr["delta_err_rad"])
            d_err += list(tr["delta_err_rad"][ok])
            nis += list(tr["delta_err_rad"][ok] ** 2 / tr["var_rad2"][ok])
            ms += list(tr["ms"])
            cpu += list(tr["cpu_ms"])
            predicted += list(tr["predicted"])
            reanchors += int(np.sum(tr["reanchored"]))
            kf_changes += int(np.count_nonzero(np.diff(tr["keyframe_id"]) != 0))
            fin = tr["roll_err_rad"][np.isfinite(tr["roll_err_rad"])]
            drift.append(round(math.degrees(float(fin[-1])), 4) if fin.size else math.nan)
            frames += len(tr["t_s"])
            tt = track_log(simulated_log(out_dir, seed=seed, turn=True, duration_s=20.0,
                                         canopy_height_m=canopy_height_m), cfg)
            turn_kf += int(np.count_nonzero(np.diff(tt["keyframe_id"]) != 0))
            turn_frames += len(tt["t_s"])
            cpu += list(tt["cpu_ms"])
            turns.append({"seed": seed, "false_roll_90deg_deg": _false_roll_deg(tt, 90.0),
                          "false_roll_180deg_deg": _false_roll_deg(tt, 179.0),
                          "failures": int(np.count_nonzero(~np.isfinite(tt["roll_err_rad"])))})
        a = np.abs(np.degrees(d_err)) if d_err else np.array([math.nan])
        nis_a = np.asarray(nis) if nis else np.array([math.nan])
        straight_min = len(seeds) * duration_s / 60.0
        res["modes"][mode] = {
            "frames": frames, "registered": len(d_err), "keyframe_changes": kf_changes,
            "keyframe_changes_per_min": kf_changes / straight_min if straight_min > 0 else math.nan,
            "turn_keyframe_changes_per_min": turn_kf / (len(seeds) * 20.0 / 60.0) if seeds else math.nan,
            "delta_roll_abs_err_median_deg": float(np.median(a)),
            "delta_roll_abs_err_p95_deg": float(np.percentile(a, 95)),
            "delta_roll_abs_err_max_deg": float(np.max(a)),
            "nis_mean": float(np.mean(nis_a)), "nis_frac_above_3.84": float(np.mean(nis_a > 3.84)),
            "frame_ms_median": float(np.median(ms)) if ms else math.nan,
            "frame_cpu_ms_median": float(np.median(cpu)) if cpu else math.nan,
            "predicted_fraction": float(np.mean(predicted)) if predicted else math.nan,
            "reanchors": reanchors, "turns": turns,
            "straight_drift_deg": drift,
            "straight_drift_abs_mean_deg": float(np.nanmean(np.abs(drift))) if drift else math.nan,
        }
    return res


def video_section(modes: list[str] | None = None) -> dict[str, Any]:
    """The predicted path on real frames (:data:`VIDEO`, resized to 640 px wide). Without truth, robustness only:

    * ``pairs``: consecutive pairs of every ``step``-th frame (:data:`VIDEO_STEPS`), each registered by
      :func:`vision.tracker.register_pair_predicted` with each mode's settings (its ``downsample`` included) from
      one prediction, the previous pair's homography with the default settings (constant velocity, as the tracker
      predicts): pairs registered, median inliers (0 for a failed pair), median CPU ms per pair (corner detection
      included);
    * ``tracker``: :class:`vision.tracker.RollTracker` over every frame (60 fps) with the assumed intrinsics and
      mount (:data:`VIDEO_HFOV_DEG`, :data:`VIDEO_MOUNT_PITCH_DEG`): frames registered, of them on the predicted
      path, median inliers of the registered frames, keyframes.
    """
    import cv2

    from fusion.conventions import R_CAMBODY_FROM_OPTICAL, rot_y
    from vision.config import TrackerConfig
    from vision.images import read_video_gray
    from vision.tracker import RollTracker, register_pair_predicted

    cv2.setNumThreads(1)
    names = [m for m in (modes or list(SIM_MODES)) if SIM_MODES[m].get("predict", True)
             and SIM_MODES[m].get("mode", "keyframe") == "keyframe"]
    cfgs = {m: tracker_config(m) for m in names}
    base = TrackerConfig()
    frames = read_video_gray(str(VIDEO), width_px=640)
    h, w = frames[0].shape
    res: dict[str, Any] = {"video": str(VIDEO), "frames": len(frames), "size_px": [w, h], "pairs": {}, "tracker": {}}

    for step in VIDEO_STEPS:
        seq = frames[::step]
        H_pred = np.eye(3)
        inl: dict[str, list[int]] = {m: [] for m in names}
        cpu: dict[str, list[float]] = {m: [] for m in names}
        for a, b in zip(seq[:-1], seq[1:], strict=True):
            got = {}
            for m, cfg in cfgs.items():
                c0 = time.process_time()
                got[m] = r, _ = register_pair_predicted(cfg, a, b, H_pred)
                cpu[m].append(1e3 * (time.process_time() - c0))
                inl[m].append(r.inliers if r.ok else 0)
            ref = got["keyframe"] if "keyframe" in got else register_pair_predicted(base, a, b, H_pred)  # default's
            if ref[0].ok:
                H_pred = ref[1]
        res["pairs"][f"step{step}"] = {
            "fps": 60.0 / step, "pairs": len(seq) - 1,
            "modes": {m: {"registered": int(np.count_nonzero(inl[m])), "inliers_median": float(np.median(inl[m])),
                          "cpu_ms_median": float(np.median(cpu[m]))} for m in names}}
    f_px = w / (2.0 * math.tan(math.radians(VIDEO_HFOV_DEG) / 2.0))
    K = np.array([[f_px, 0.0, (w - 1) / 2.0], [0.0, f_px, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    R_bo = rot_y(math.radians(VIDEO_MOUNT_PITCH_DEG)) @ R_CAMBODY_FROM_OPTICAL
    for m, cfg in cfgs.items():
        tr = RollTracker(cfg, K=K, D=None, image_size=(w, h), R_base_from_optical=R_bo)
        ok = pred = 0
        inliers, kfs = [], set()
        for i, g in enumerate(frames):
            meas = tr.feed(int(round(i * 1e9 / 60.0)), g)
            kfs.add(meas.keyframe_id)
            if meas.ok and meas.inliers > 0:  # registered against a keyframe (not the first frame, which is one)
                ok += 1
                pred += meas.extra.get("path") == 1.0
                inliers.append(meas.inliers)
        res["tracker"][m] = {"frames": len(frames), "registered": ok, "predicted": pred,
                             "inliers_median": float(np.median(inliers)) if inliers else math.nan,
                             "keyframes": len(kfs)}
    return res


# ---------------------------------------------------------------------------------------------- output
def _table(results: dict[str, Any]) -> str:
    lines = []
    conds = [f"{e}:{v:g}" for e, v in conditions()]
    paper = results.get("paper", {})
    if paper:
        lines.append(f"Paper 3.1: |error| (deg) of the {ANGLE_DEG:g} deg rotation, mean over registered runs; "
                     f"failures in [ ] (not registered or |error| > {GROSS_DEG} deg); runs = {results['runs']}")
        lines.append("detector   " + " ".join(f"{c:>14}" for c in conds) + "   frame_ms  pair_ms")
        for det, res in paper.items():
            if "skipped" in res:
                lines.append(f"{det:<10} skipped: {res['skipped']}")
                continue
            cells = []
            for c in conds:
                s = res[c]
                cells.append(f"{s['mae_deg']:8.4f} [{s['failures']:3d}]")
            fm = statistics.median(res[c]["frame_ms_median"] for c in conds)
            pm = statistics.median(res[c]["pair_ms_median"] for c in conds)
            lines.append(f"{det:<10} " + " ".join(f"{x:>14}" for x in cells) + f"   {fm:8.1f} {pm:8.1f}")
    ratio = results.get("ratio", {})
    if ratio:
        lines.append("")
        lines.append(f"Ratio sweep ({results['default_detector']}): total failures / worst-condition MAE (deg)")
        for rt, res in ratio.items():
            fails = sum(s["failures"] for s in res.values())
            worst = max((s["mae_deg"] for s in res.values() if math.isfinite(s["mae_deg"])), default=math.nan)
            least = min(s["inliers_mean"] for s in res.values())
            least_c = min(res, key=lambda k: res[k]["inliers_mean"])
            per = ", ".join(f"{k}={s['failures']}" for k, s in res.items() if s["failures"])
            lines.append(f"  ratio {rt}: failures {fails:4d}  worst MAE {worst:.4f}  mean inliers "
                         f"{np.mean([s['inliers_mean'] for s in res.values()]):6.1f} (fewest {least:.1f} at "
                         f"{least_c})  {per}")
    g = results.get("graf", {})
    if g:
        lines.append("")
        lines.append("Oxford graf: mean corner error (px) [inliers]")
        for det, res in g.items():
            if "skipped" in res:
                lines.append(f"  {det:<10} skipped: {res['skipped']}")
                continue
            text = "  ".join(f"{k}: {v['mean_corner_error_px']:8.2f} [{v['inliers']:4d}]" for k, v in res.items())
            lines.append(f"  {det:<10} {text}")
    sim = results.get("sim", {})
    if sim:
        lines.append("")
        lines.append(f"Simulator (seeds {sim['seeds']}, straight {sim['straight_duration_s']:g} s + a 20 s log with "
                     "the 180 deg headland turn each): roll change frame vs keyframe, |error| deg; "
                     "NIS = err^2 / var_rad2")
        for mode, r in sim["modes"].items():
            lines.append(f"  {mode:<15} median {r['delta_roll_abs_err_median_deg']:.4f}  p95 "
                         f"{r['delta_roll_abs_err_p95_deg']:.4f}  max {r['delta_roll_abs_err_max_deg']:.4f}  "
                         f"({r['registered']}/{r['frames']} frames)  NIS mean {r['nis_mean']:.2f}, "
                         f"{100 * r['nis_frac_above_3.84']:.1f} % > 3.84")
            lines.append(f"  {'':<15} keyframe changes {r['keyframe_changes_per_min']:.1f}/min straight, "
                         f"{r['turn_keyframe_changes_per_min']:.1f}/min in the turn logs; straight-run drift "
                         f"(deg after {sim['straight_duration_s']:g} s) {r['straight_drift_deg']} "
                         f"(mean |.| {r['straight_drift_abs_mean_deg']:.4f}); per frame {r['frame_cpu_ms_median']:.1f} "
                         f"ms CPU median, {100 * r['predicted_fraction']:.0f} % predicted; re-anchors {r['reanchors']}")
            for t in r["turns"]:
                lines.append(f"      turn seed {t['seed']}: accumulated false roll "
                             f"{t['false_roll_90deg_deg']:+.3f} deg over 90 deg of yaw, "
                             f"{t['false_roll_180deg_deg']:+.3f} deg over 180 deg ({t['failures']} failed frames)")
    vid = results.get("video", {})
    if vid:
        lines.append("")
        lines.append(f"Real video ({Path(vid['video']).name}, {vid['frames']} frames at 60 fps, {vid['size_px'][0]}x"
                     f"{vid['size_px'][1]}; no truth): predicted path on consecutive pairs from one prediction, "
                     "registered pairs / median inliers / CPU ms per pair")
        for pr in vid["pairs"].values():
            text = "   ".join(f"{m} {r['registered']}/{pr['pairs']} {r['inliers_median']:.0f} {r['cpu_ms_median']:.2f}"
                               for m, r in pr["modes"].items())
            lines.append(f"  {pr['fps']:4.0f} fps: {text}")
        for m, r in vid["tracker"].items():
            lines.append(f"  tracker {m}: {r['registered']}/{r['frames']} frames registered against a keyframe, "
                         f"{r['predicted']} on the predicted path, median inliers {r['inliers_median']:.0f}, "
                         f"{r['keyframes']} keyframes")
    sp = results.get("speed", {})
    if sp:
        lines.append("")
        lines.append("Speed, 640x480, one OpenCV thread: median ms per new frame vs cached keyframe (wall, CPU) / "
                     "per pair (wall) / per new frame on the tracker's predicted path (no detection in the frame); "
                     "wall times include waiting for the shared CPU")
        for det, res in sp.items():
            if "skipped" in res:
                lines.append(f"  {det:<10} skipped: {res['skipped']}")
                continue
            lines.append(f"  {det:<10} frame {res['frame_ms_median']:7.1f} wall "
                         f"{res['frame_cpu_ms_median']:7.1f} cpu (min {res['frame_cpu_ms_min']:6.1f})   "
                         f"pair {res['pair_ms_median']:7.1f}   "
                         f"({res['registered']}/{res['runs']} registered)   predicted "
                         f"{res['predicted_ms_median']:6.1f} wall {res['predicted_cpu_ms_median']:6.1f} cpu "
                         f"(min {res['predicted_cpu_ms_min']:5.1f}; {res['predicted_registered']}/{res['runs']} "
                         f"with >= min_inliers_keep inliers, |err| {res['predicted_abs_err_mean_deg']:.4f} deg)")
    return "\n".join(lines)


def _plots(results: dict[str, Any], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    paper = {d: r for d, r in results.get("paper", {}).items() if "skipped" not in r}
    for fig_no, (experiment, values, xlabel) in enumerate(
            [("scale", SCALES, "scale"), ("noise", NOISES, "salt-and-pepper density"),
             ("brightness", BRIGHTNESS, "brightness change (grey levels)")], start=6):
        fig, ax = plt.subplots(figsize=(7, 4))
        ax2 = ax.twinx()
        for i, (det, res) in enumerate(paper.items()):
            keys = [f"{experiment}:{float(v):g}" for v in values]
            mae = [res[k]["mae_deg"] for k in keys]
            tms = [res[k]["pair_ms_median"] for k in keys]
            color = f"C{i}"
            ax.plot(values, mae, "o-", color=color, label=f"{det} MAE")
            ax2.plot(values, tms, "s--", color=color, alpha=0.5, label=f"{det} time")
            for v, k in zip(values, keys, strict=True):
                if res[k]["failures"]:
                    ax.annotate(f"{res[k]['failures']}F", (v, 0), color=color, fontsize=7,
                                xytext=(0, 4 + 8 * i), textcoords="offset points")
        ax.set_ylim(bottom=0.0)  # failures are annotated on the x axis
        ax.set_xlabel(xlabel)
        ax.set_ylabel("mean |angle error| (deg)")
        ax2.set_ylabel("median time per pair (ms)")
        ax2.set_yscale("log")
        ax.set_title(f"{ANGLE_DEG:g} deg rotation under {experiment} (cf. paper Fig. {fig_no}); nF = failures")
        ax.legend(loc="upper left", fontsize=7, ncol=2)
        fig.tight_layout()
        f = out / f"fig{fig_no}_{experiment}.png"
        fig.savefig(f, dpi=110)
        plt.close(fig)
        files.append(str(f))
    return files


def run(args: argparse.Namespace) -> int:
    import cv2

    from tools.cli import CliError, UsageError
    from tools.common import dumps_json, print_json
    from vision import detectors
    from vision.config import RegisterConfig

    cv2.setNumThreads(1)
    paths = [Path(p) for p in args.images] if args.images else default_images()
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise CliError(f"--images: not found: {', '.join(missing)}")
    if args.runs < 1:
        raise UsageError("--runs must be >= 1")
    default = RegisterConfig().detector
    dets = args.detectors or detectors.available()
    unknown = [d for d in dets if d not in detectors.available()]
    if unknown:
        raise UsageError(f"--detectors: unknown {', '.join(unknown)}; choose from {', '.join(detectors.available())}")
    skipped: dict[str, str] = {}
    usable = []
    for d in dets:
        try:
            detectors.create(d)
            usable.append(d)
        except ImportError as e:  # surf while vision/surf.py is absent
            skipped[d] = f"not importable ({e})"
    images = load_images(paths, args.width)
    results: dict[str, Any] = {"runs": args.runs, "images": [n for n, _ in images], "width_px": args.width,
                               "default_detector": default, "default_ratio": RegisterConfig().ratio,
                               "angle_deg": ANGLE_DEG, "gross_deg": GROSS_DEG, "opencv": cv2.__version__,
                               "threads": 1}
    t0 = time.perf_counter()
    if "paper" in args.sections:
        results["paper"] = {d: {"skipped": s} for d, s in skipped.items()}
        for d in usable:
            results["paper"][d] = run_conditions(images, d, args.runs, args.seed)
    if "ratio" in args.sections and args.ratios:
        results["ratio"] = {f"{rt:g}": run_conditions(images, default, args.runs, args.seed, overrides={"ratio": rt},
                                                      progress_desc=f"ratio {rt:g}") for rt in args.ratios}
    if "graf" in args.sections:
        results["graf"] = {d: {"skipped": s} for d, s in skipped.items()}
        for d in usable:
            results["graf"][d] = graf(d)
    if "speed" in args.sections:
        results["speed"] = {d: {"skipped": s} for d, s in skipped.items()}
        for d in usable:
            results["speed"][d] = speed(d, args.speed_runs, args.seed)
    if "sim" in args.sections:
        import tempfile

        sim_dir = Path(args.sim_dir) if args.sim_dir else (Path(args.out) / "sim" if args.out else None)
        if sim_dir is None:
            sim_dir = Path(tempfile.mkdtemp(prefix="fieldroll_sim_"))
        sim_dir.mkdir(parents=True, exist_ok=True)
        results["sim"] = sim_section(sim_dir, list(args.sim_seeds), args.sim_duration_s, args.sim_modes,
                                     args.sim_canopy_height_m)
    if "video" in args.sections:
        results["video"] = video_section(args.sim_modes)
    results["wall_s"] = time.perf_counter() - t0
    table = _table(results)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        if "paper" in results:
            results["figures"] = _plots(results, out)
        (out / "registration.json").write_text(dumps_json(results) + "\n")
        (out / "registration.txt").write_text(table + "\n")
    if args.json:
        print_json(results)
    else:
        print(table)
    return 0
