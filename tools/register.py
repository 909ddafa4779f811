"""``fieldroll register IMAGE_A IMAGE_B``: register two images and print the rotation between them."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

HELP = "register two images: in-plane rotation (and calibrated roll/pitch/yaw with --camera-info)"
EXAMPLE = "fieldroll register a.jpg b.jpg --camera-info field.mcap --json"


def configure(p: argparse.ArgumentParser) -> None:
    from tools.common import positive_float
    from vision.config import ESTIMATORS, MODELS, RegisterConfig

    d = RegisterConfig()
    p.add_argument("image_a", metavar="IMAGE_A", help="reference image (any format OpenCV reads)")
    p.add_argument("image_b", metavar="IMAGE_B", help="image registered against IMAGE_A")
    p.add_argument("--detector", default=d.detector, help=f"feature detector (default {d.detector}); "
                   "see vision.detectors: orb, sift, surf, fast, harris, mineigen, mser")
    p.add_argument("--model", choices=MODELS, default=d.model, help=f"transform model (default {d.model})")
    p.add_argument("--estimator", choices=ESTIMATORS, default=d.estimator,
                   help=f"robust estimator (default {d.estimator})")
    p.add_argument("--ratio", type=float, default=d.ratio, help=f"ratio-test threshold (default {d.ratio})")
    p.add_argument("--threshold-px", type=positive_float, default=d.threshold_px,
                   help=f"inlier threshold, px (default {d.threshold_px})")
    p.add_argument("--max-features", type=int, default=d.max_features,
                   help=f"keypoint budget per image (default {d.max_features})")
    p.add_argument("--median", choices=("auto", "on", "off"), default=d.median_prefilter,
                   help=f"3x3 median prefilter (default {d.median_prefilter}: only on frames with impulse noise)")
    p.add_argument("--camera-info", metavar="FILE",
                   help="intrinsics: a log (.mcap: first CameraInfo, mount from /tf_static), a ROS calibration "
                        "YAML (camera_matrix, distortion_coefficients) or JSON {\"K\": [9], \"D\": [...]}; "
                        "an image size in it (width/height, image_width/image_height) must be the images'")
    p.add_argument("--camera-pitch-deg", type=float, default=None,
                   help="mount when the file has none: camera looking forward, pitched down by this (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def _flat(node: Any) -> list[float]:
    if isinstance(node, dict):
        node = node.get("data", [])
    return [float(v) for v in np.asarray(node, dtype=float).ravel()]


def _size(path: str, width: Any, height: Any) -> tuple[int, int] | None:
    """``(width, height)`` of the images the camera info is for; ``None`` when it does not say (absent, or 0 as in
    a CameraInfo message that leaves it unset)."""
    from tools.cli import CliError

    if width is None or height is None:
        return None
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (width, height)):
        raise CliError(f"{path}: image width and height must be integers >= 0, got {width!r} and {height!r}")
    return (width, height) if width and height else None


def load_camera(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, tuple[int, int] | None]:
    """(K 3x3, D, R_base_from_optical or None, (width, height) of the calibrated images or None) from a log, a ROS
    calibration YAML (``image_width``/``image_height``) or a JSON file (``width``/``height`` as in a CameraInfo
    message, or the YAML's names)."""
    from tools.cli import CliError

    p = Path(path)
    if not p.exists():
        raise CliError(f"{path}: no such file")
    if p.suffix.lower() == ".mcap":
        from logs import contract as c
        from logs.reader import LogReader
        from logs.samples import CameraInfo

        K = D = None
        R_bo = None
        size = None
        transforms: dict[str, Any] = {}
        for rec in LogReader(p).records({c.TOPIC_CAMERA_INFO, c.TOPIC_TF_STATIC}):
            if isinstance(rec.value, CameraInfo) and K is None:
                K, D = np.asarray(rec.value.K, float).reshape(3, 3), np.asarray(rec.value.D, float).ravel()
                size = _size(path, int(rec.value.width), int(rec.value.height))
            elif isinstance(rec.value, list):
                for tr in rec.value:
                    transforms[tr.child] = tr
        if K is None:
            raise CliError(f"{path}: no CameraInfo on {c.TOPIC_CAMERA_INFO}")
        assert D is not None  # set with K
        R_bo = _chain(transforms, c.FRAME_BASE, c.FRAME_CAMERA_OPTICAL)
        return K, D, R_bo, size
    text = p.read_text()
    try:
        if p.suffix.lower() in (".yaml", ".yml"):
            import yaml  # optional: only for ROS calibration files

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as e:  # noqa: BLE001 - any parse error becomes one line naming the file
        kind = "ROS calibration YAML" if p.suffix.lower() in (".yaml", ".yml") else "JSON"
        raise CliError(f"{path}: not a readable {kind} camera info ({' '.join(str(e).split())}); --camera-info takes a "
                       ".mcap log, a ROS calibration .yaml or a JSON file") from e
    if not isinstance(data, dict):
        raise CliError(f"{path}: camera info must be a mapping")
    k = data.get("K", data.get("k", data.get("camera_matrix")))
    if k is None:
        raise CliError(f"{path}: no K / camera_matrix field")
    K = np.asarray(_flat(k), float)
    if K.size != 9:
        raise CliError(f"{path}: K has {K.size} values, expected 9")
    D = np.asarray(_flat(data.get("D", data.get("d", data.get("distortion_coefficients", [])))), float)
    R = data.get("R_base_from_optical")
    R_bo = None if R is None else np.asarray(_flat(R), float).reshape(3, 3)
    size = _size(path, data.get("width", data.get("image_width")), data.get("height", data.get("image_height")))
    return K.reshape(3, 3), D, R_bo, size


def _chain(transforms: dict[str, Any], parent: str, child: str) -> np.ndarray | None:
    """R_parent_from_child by walking child -> parent through the static transforms (None if absent)."""
    from fusion.conventions import R_from_quat_xyzw

    R = np.eye(3)
    frame = child
    for _ in range(16):
        if frame == parent:
            return R
        tr = transforms.get(frame)
        if tr is None:
            return None
        R = R_from_quat_xyzw(tr.quat_xyzw) @ R
        frame = tr.parent
    return None


MIN_IMAGE_PX = 16
"""Smaller images are refused before OpenCV sees them (a 1x1 image failed inside cv2.resize)."""


def registration_json(r: Any) -> dict[str, Any]:
    """The JSON object of issue 3 for a :class:`vision.register.Registration`."""
    out: dict[str, Any] = {"ok": bool(r.ok)}
    if not r.ok:
        out["reason"] = r.reason
    out["detector"] = r.detector
    out["rotation_deg"] = math.degrees(r.rotation_rad)
    if r.calibrated:
        out["roll_deg"] = math.degrees(r.roll_rad)
        out["pitch_deg"] = math.degrees(r.pitch_rad)
        out["yaw_deg"] = math.degrees(r.yaw_rad)
    out["matches"] = int(r.matches)
    out["inliers"] = int(r.inliers)
    out["reprojection_rms_px"] = float(r.reprojection_rms_px)
    out["homography"] = np.asarray(r.H_b_from_a, float).tolist()
    out["time_ms"] = 1e3 * float(r.time_s)
    return out


def run(args: argparse.Namespace) -> int:
    from fusion.conventions import R_CAMBODY_FROM_OPTICAL, rot_y
    from tools.cli import CliError, UsageError, usage_errors
    from tools.common import print_json
    from vision import detectors
    from vision.config import RegisterConfig
    from vision.images import read_gray
    from vision.register import register_pair

    if args.detector not in detectors.available():
        raise UsageError(f"--detector {args.detector!r}: choose one of {', '.join(detectors.available())}")
    with usage_errors({"ratio": "--ratio", "threshold_px": "--threshold-px", "max_features": "--max-features",
                       "model": "--model", "estimator": "--estimator", "median_prefilter": "--median"}):
        cfg = RegisterConfig(detector=args.detector, model=args.model, estimator=args.estimator, ratio=args.ratio,
                             threshold_px=args.threshold_px, max_features=args.max_features,
                             median_prefilter=args.median)
    from vision.errors import ImageDecodeError
    from vision.register import Registration

    try:
        a, b = read_gray(args.image_a), read_gray(args.image_b)
        for path, img in ((args.image_a, a), (args.image_b, b)):
            if min(img.shape[:2]) < MIN_IMAGE_PX:
                raise ImageDecodeError(f"{path}: {img.shape[1]}x{img.shape[0]} px is too small to register (at least "
                                       f"{MIN_IMAGE_PX}x{MIN_IMAGE_PX})")
    except ImageDecodeError as e:
        if args.json:  # issue 3: the JSON is printed either way (not registered: ok false and the reason)
            print_json(registration_json(Registration(False, str(e), cfg.detector, cfg.model, cfg.estimator)))
        raise
    K = D = R_bo = None
    if args.camera_info:
        K, D, R_bo, size = load_camera(args.camera_info)
        for path, img in ((args.image_a, a), (args.image_b, b)):
            if size is not None and (img.shape[1], img.shape[0]) != size:  # undistorting with another model
                raise CliError(f"{args.camera_info}: camera info is for {size[0]}x{size[1]} images, {path} is "
                               f"{img.shape[1]}x{img.shape[0]}: use the camera info of this camera at this resolution")
    if args.camera_pitch_deg is not None and not (math.isfinite(args.camera_pitch_deg)
                                                  and -90.0 < args.camera_pitch_deg < 90.0):
        raise UsageError(f"--camera-pitch-deg {args.camera_pitch_deg}: must be a finite angle within (-90, 90)")
    if args.camera_pitch_deg is not None and not args.camera_info:  # it was silently ignored
        raise UsageError("--camera-pitch-deg: the mount needs intrinsics too; give --camera-info")
    if R_bo is None and args.camera_pitch_deg is not None:
        R_bo = rot_y(math.radians(args.camera_pitch_deg)) @ R_CAMBODY_FROM_OPTICAL
    try:
        import cv2

        cv2.setNumThreads(1)
        r = register_pair(a, b, config=cfg, K=K, D=D, R_body_from_cam=R_bo)
    except ImportError as e:  # e.g. --detector surf before vision/surf.py exists
        raise CliError(f"--detector {args.detector}: {e}") from e
    if args.json:
        print_json(registration_json(r))
    else:
        if r.ok:
            rot_deg = round(math.degrees(r.rotation_rad), 3) + 0.0  # (no "-0.000")
            line = (f"rotation {rot_deg:+.3f} deg (CCW as displayed); {r.inliers}/{r.matches} "
                    f"inliers, rms {r.reprojection_rms_px:.2f} px, {1e3 * r.time_s:.1f} ms")
            if r.calibrated:
                line += (f"\nroll {math.degrees(r.roll_rad):+.3f} deg, pitch {math.degrees(r.pitch_rad):+.3f} deg, "
                         f"yaw {math.degrees(r.yaw_rad):+.3f} deg (body, B relative to A)")
            print(line)
        else:
            print(f"not registered: {r.reason}")
    return 0 if r.ok else 1
