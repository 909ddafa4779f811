"""``fieldroll bench replay-speed``: ``fieldroll replay`` of a 60 s simulated log (5 Hz camera) against real time
and against a bare OpenCV loop over the same frames (decode, ORB detect, match with ratio test, MAGSAC
homography), both on one core. Goals (issue 4): replay >= 15x real time and no slower than the bare loop.

Both are measured as CPU time of this process (``time.process_time``) and wall time; on a shared machine
only the CPU figures mean anything. OpenCV is limited to one thread (``cv2.setNumThreads(1)``).
The goal compares the first replay of the process (what ``fieldroll replay`` costs, numba's import and kernel
cache load included). ``--warm`` also replays the log a second time in the same process and reports it as
``replay_warm_cpu_s`` (an embedded estimator pays the once-per-process costs once).
``--parts`` then times the parts of a replay one by one in the same (warm) process, best of 3 each
(:func:`replay_parts`): what each costs on its own, i.e. where the floor of ``fieldroll replay`` lies.
"""

from __future__ import annotations

import argparse
import math
import os
import time
from typing import Any

HELP = "replay speed vs real time and vs a bare OpenCV ORB+MAGSAC loop over the same frames"
EXAMPLE = "fieldroll bench replay-speed --workdir /tmp/fieldroll-bench --json"


def bare_opencv_loop(path: str) -> dict[str, Any]:
    """Decode each frame, ORB (500 features), BFMatcher kNN + ratio 0.8 against the previous frame, MAGSAC."""
    import cv2
    import numpy as np

    from logs.reader import LogReader

    frames = [r.value for r in LogReader(path).records(["/camera/image_raw/compressed"])]
    orb = cv2.ORB_create(500)  # type: ignore[attr-defined]  # not in cv2's stubs
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    c0, w0 = time.process_time(), time.perf_counter()
    prev = None
    ok = 0
    for fr in frames:
        img = cv2.imdecode(np.frombuffer(fr.data, np.uint8), cv2.IMREAD_GRAYSCALE)
        kp, des = orb.detectAndCompute(img, None)
        if prev is not None and des is not None and prev[1] is not None:
            pairs = bf.knnMatch(des, prev[1], k=2)
            good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < 0.8 * n.distance]
            if len(good) >= 8:
                a = np.array([kp[m.queryIdx].pt for m in good], np.float32)
                b = np.array([prev[0][m.trainIdx].pt for m in good], np.float32)
                H, _ = cv2.findHomography(a, b, cv2.USAC_MAGSAC, 2.0)
                ok += H is not None
        prev = (kp, des)
    return {"frames": len(frames), "registered": ok, "cpu_s": time.process_time() - c0,
            "wall_s": time.perf_counter() - w0}


def replay_parts(path: str, cfg: Any = None, repeats: int = 3) -> dict[str, float]:
    """CPU time (best of ``repeats``) of each part of a replay of ``path``, measured on its own in this (warm)
    process: reading and decoding the input records, the raw copy of the input (a separate pass here; the replay
    copies while it reads), the two IMU estimators (imu and fused, every IMU sample and the odometry, with the log's
    IMU mount), the RTS smoother, writing the
    estimate topics, and from one full replay the image decoding and the tracker; ``replay_s`` is that full (warm)
    replay and ``rest_s`` what the parts leave of it (the fused filter's vision updates with their re-propagation
    over the latency, levelling the chain, the replay loop's own dispatch and its re-ordering merge)."""
    from fusion.estimator import Estimator
    from fusion.offline import smoothed_series
    from logs import contract as c
    from logs.reader import LogReader
    from logs.writer import LogWriter
    from tools import replay as rp

    cfg = cfg if cfg is not None else rp.ReplayConfig()
    tp = c.InputTopics()
    wanted = {tp.imu, tp.image_compressed, tp.image_raw, tp.camera_info, tp.tf_static, tp.odom}
    scratch = path.replace(".mcap", ".parts.mcap")

    def best(fn: Any) -> float:
        out = math.inf
        for _ in range(repeats):
            c0 = time.process_time()
            fn()
            out = min(out, time.process_time() - c0)
        return out

    def copy() -> None:
        with LogWriter(scratch, force=True) as w:
            for _ in LogReader(path).iter_raw(set(), copy_to=rp._InputCopy(w)):
                pass

    recs = list(LogReader(path).records({tp.imu, tp.odom, tp.tf_static}, imu_tuples=True))
    R_imu, p_imu, _ = rp._mounts([x for r in recs if r.topic == tp.tf_static for x in r.value])
    feed = [r for r in recs if r.topic != tp.tf_static]

    def estimators() -> Any:
        # as the replay runs them: the log's IMU mount and lever arm, the odometry (the constraint) fed in order
        a = Estimator(cfg.estimator, R_body_from_imu=R_imu, p_imu_in_body_m=p_imu, use_vision=False)
        b = Estimator(cfg.estimator, R_body_from_imu=R_imu, p_imu_in_body_m=p_imu, store_history=True)
        for r in feed:
            s = r.value
            if r.topic == tp.imu:
                a.feed_imu(r.t_ns, s.gyro_rad_s, s.accel_m_s2)
                b.feed_imu(r.t_ns, s.gyro_rad_s, s.accel_m_s2)
            else:
                a.feed_odom(r.t_ns, s.speed_m_s)
                b.feed_odom(r.t_ns, s.speed_m_s)
        return b

    fused = estimators()
    res = rp.compute_estimates(path, cfg)

    def write() -> None:
        with LogWriter(scratch, force=True) as w:
            rp._write_estimates(w, res, cfg)

    parts = {"read_decode_s": best(lambda: sum(1 for _ in LogReader(path).records(wanted, sensor_order=False,
                                                                                    imu_tuples=True))),
             "copy_input_s": best(copy), "imu_estimators_s": best(estimators),
             "smoother_s": best(lambda: smoothed_series(fused)), "write_estimates_s": best(write)}
    c0 = time.process_time()
    s = rp.replay(path, scratch, cfg, force=True)
    parts["replay_s"] = time.process_time() - c0
    parts["image_decode_s"] = s["cpu_s"]["vision_decode"]
    parts["tracker_s"] = s["cpu_s"]["vision_decode_track"] - s["cpu_s"]["vision_decode"]
    if os.path.exists(scratch):
        os.remove(scratch)
    parts["rest_s"] = parts["replay_s"] - sum(v for k, v in parts.items() if k != "replay_s")
    return parts


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--workdir", default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "fieldroll-bench"),
                   help="where the simulated log is cached")
    p.add_argument("--duration-s", type=float, default=60.0, help="simulated log length, s")
    p.add_argument("--config", metavar="FILE.toml", help="replay configuration for every replay of the bench (default: "
                   "the defaults), e.g. the tracker's speed setting [tracker] predict_refine_passes = 0")
    p.add_argument("--warm", action="store_true", help="also time a second replay in the same process")
    p.add_argument("--parts", action="store_true", help="also time the parts of a replay one by one (warm process)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    import cv2

    from tools.bench.fusion import CASES, ensure_sim
    from tools.common import print_json
    from tools.config_io import load_config
    from tools.replay import ReplayConfig, replay

    cfg = load_config(args.config, ReplayConfig) if args.config else ReplayConfig()  # before any work: a bad file fails
    cv2.setNumThreads(1)
    os.makedirs(args.workdir, exist_ok=True)
    p = ensure_sim(args.workdir, CASES[0], args.duration_s)
    out = p.replace(".mcap", ".speed.mcap")
    c0, w0 = time.process_time(), time.perf_counter()
    summ = replay(p, out, cfg, force=True)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    bare = bare_opencv_loop(p)
    warm = None
    if args.warm:
        c1 = time.process_time()
        replay(p, out, cfg, force=True)
        warm = time.process_time() - c1
    parts = replay_parts(p, cfg) if args.parts else None
    res = {"log": p, "config": args.config, "duration_s": summ["duration_s"], "images": summ["images"],
           "replay_cpu_s": cpu, "replay_wall_s": wall, "replay_realtime_factor_cpu": summ["duration_s"] / cpu,
           "replay_realtime_factor_wall": summ["duration_s"] / wall,
           "replay_vision_mean_s_per_frame": summ["vision_wall_s_mean"],
           "replay_cpu_split_s": summ["cpu_s"], "bare_opencv": bare,
           "replay_vs_bare_cpu": cpu / bare["cpu_s"] if bare["cpu_s"] > 0 else None,
           "goal_15x_realtime": summ["duration_s"] / cpu >= 15.0,
           "goal_not_slower_than_bare": cpu <= bare["cpu_s"],
           "replay_warm_cpu_s": warm,
           "replay_warm_vs_bare_cpu": warm / bare["cpu_s"] if warm and bare["cpu_s"] > 0 else None,
           "replay_parts_cpu_s": parts,
           "note": "CPU time of this process; wall times are noise on a shared machine"}
    if args.json:
        print_json(res)
    else:
        print(f"replay of {res['duration_s']:.1f} s ({res['images']} frames): {cpu:.2f} s CPU "
              f"({res['replay_realtime_factor_cpu']:.1f}x real time), wall {wall:.2f} s; bare OpenCV loop "
              f"{bare['cpu_s']:.2f} s CPU ({bare['registered']}/{bare['frames']} registered); "
              f"replay/bare = {res['replay_vs_bare_cpu']:.2f}")
        if warm is not None:
            print(f"second replay in the same process: {warm:.2f} s CPU "
                  f"(replay/bare = {res['replay_warm_vs_bare_cpu']:.2f})")
        sp = summ["cpu_s"]
        rest = sp["read_copy_estimate_track"] - sp["vision_decode_track"] - sp["smoother"]
        print(f"replay CPU split (main thread): decode {sp['vision_decode']:.2f} s + track "
              f"{sp['vision_decode_track'] - sp['vision_decode']:.2f} s, smoother {sp['smoother']:.2f} s, "
              f"read + copy + imu/fused estimators {rest:.2f} s, writing estimates {sp['write_estimates']:.2f} s")
        if parts is not None:
            print("parts of a warm replay, each on its own (CPU s): "
                  + ", ".join(f"{k[:-2].replace('_', ' ')} {v:.3f}" for k, v in parts.items()))
    return 0
