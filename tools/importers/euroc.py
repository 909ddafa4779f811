"""Import an EuRoC MAV sequence folder (ASL format) into a fieldroll log.

Input (``SRC`` is the sequence folder holding ``mav0/``, or ``mav0`` itself)
--------------------------------------------------------------------------
* ``mav0/imu0/data.csv``: ``timestamp [ns], w_RS_S_x, w_RS_S_y, w_RS_S_z [rad/s], a_RS_S_x, a_RS_S_y,
  a_RS_S_z [m/s^2]`` in the IMU frame S (ADIS16448, 200 Hz);
* ``mav0/cam0/data.csv`` + ``mav0/cam0/data/<t_ns>.png`` and ``mav0/cam0/sensor.yaml`` (``T_BS`` = pose of the
  camera in S, pinhole ``intrinsics: [fu, fv, cu, cv]``, radial-tangential distortion);
* ground truth (``--gt``; default: the first ``groundtruth_openvins/*.csv`` beside ``mav0``, else
  ``mav0/state_groundtruth_estimate0/data.csv``): a CSV in the ASL column order ``t_ns, p_x, p_y, p_z,
  q_w, q_x, q_y, q_z, ...`` or a TUM text file ``t_s tx ty tz qx qy qz qw``; the pose of S in a world
  frame whose z axis is up.

Why OpenVINS' ground truth by default: at rest on the floor (first 4 s of V1_01_easy) the accelerometer's
gravity direction agrees with OpenVINS' vicon2gt attitude within 0.4 deg, with the original Vicon file
(``V1_01_easy_original.txt``) only within 3 deg of roll (measured by this importer's tests).

Body frame
----------
The IMU's x axis points up, so ``base_link`` is defined from the ground truth and the camera mount:
``z_base`` = world up expressed in S at the first ground-truth sample (the MAV rests on the floor), ``x_base``
= cam0's optical axis (from ``T_BS``) projected onto the plane normal to ``z_base`` (forward is where the
camera looks), ``y_base = z_base x x_base`` (left). The body is therefore level at the first ground-truth
sample (roll = pitch = 0 there by construction) and REP-103 afterwards. ``/tf_static`` carries
``base_link -> imu_link`` (rotation ``R_base_from_imu``, origin at the IMU) and ``base_link ->
camera_optical`` (``R_base_from_imu @ R_S_from_cam``); the IMU samples are written as recorded in S.

What is written
---------------
``/imu/data_raw`` (all samples), ``/camera/image_raw/compressed`` (the PNG bytes verbatim, format
``mono8; png compressed``), ``/camera/camera_info`` (at the first frame and every 20 frames),
``/tf_static``, ``/truth/inclinometer`` (roll/pitch of ``R_world_from_S @ R_S_from_base``, every ground
truth row decimated to at most 50 Hz) and metadata ``fieldroll.import``.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np

from logs import contract as c
from logs.writer import LogWriter
from tools.importers.common import (
    DEFAULT_TRUTH_MAX_HZ,
    ImportSummary,
    check_output,
    decimation_step,
    roll_pitch_from_R,
    tf_entry,
    write_import_metadata,
    write_merged,
)

IMAGE_FORMAT = "mono8; png compressed"
CAMERA_INFO_EVERY_FRAMES = 20


def find_mav0(src: str | os.PathLike[str]) -> Path:
    """The ``mav0`` folder of a sequence (``src`` may be the sequence folder or ``mav0``)."""
    p = Path(src)
    for cand in (p / "mav0", p):
        if (cand / "imu0" / "data.csv").is_file():
            return cand
    raise ValueError(f"{p}: not an EuRoC sequence (no mav0/imu0/data.csv)")


def default_gt_path(mav0: Path) -> Path:
    """OpenVINS' re-computed ground truth beside ``mav0`` if present, else the ASL state estimate."""
    ov = sorted((mav0.parent / "groundtruth_openvins").glob("*.csv"))
    if ov:
        return ov[0]
    asl = mav0 / "state_groundtruth_estimate0" / "data.csv"
    if asl.is_file():
        return asl
    raise ValueError(f"{mav0.parent}: no ground truth (looked for groundtruth_openvins/*.csv and "
                     "mav0/state_groundtruth_estimate0/data.csv); pass --gt FILE")


def _yaml_list(text: str, key: str, path: Path) -> list[float]:
    m = re.search(rf"^\s*{key}\s*:\s*\[([^\]]*)\]", text, flags=re.MULTILINE)
    if m is None:  # T_BS style: "T_BS:\n  cols: 4\n  rows: 4\n  data: [...]"
        m = re.search(rf"^\s*{key}\s*:\s*\n(?:\s+\w+\s*:.*\n)*?\s+data\s*:\s*\[([^\]]*)\]", text, flags=re.MULTILINE)
    if m is None:
        raise ValueError(f"{path}: field {key} missing")
    try:
        return [float(v) for v in m.group(1).replace("\n", " ").split(",") if v.strip()]
    except ValueError as e:
        raise ValueError(f"{path}: field {key}: {e}") from e


def load_camera(mav0: Path) -> dict[str, object]:
    """cam0 calibration: ``K`` (3x3 px), ``D`` (plumb_bob k1 k2 p1 p2 k3), size, ``T_S_cam`` (4x4)."""
    path = mav0 / "cam0" / "sensor.yaml"
    if not path.is_file():
        raise ValueError(f"{path}: missing (cam0 calibration)")
    text = path.read_text()
    T = np.array(_yaml_list(text, "T_BS", path))
    if T.size != 16:
        raise ValueError(f"{path}: field T_BS has {T.size} values, expected 16")
    fu, fv, cu, cv = _yaml_list(text, "intrinsics", path)
    dist = _yaml_list(text, "distortion_coefficients", path)
    w, h = (int(v) for v in _yaml_list(text, "resolution", path))
    model = re.search(r"^\s*distortion_model\s*:\s*(\S+)", text, flags=re.MULTILINE)
    if model is not None and model.group(1) not in ("radial-tangential", "radtan"):
        raise ValueError(f"{path}: field distortion_model {model.group(1)} not supported (radial-tangential only)")
    D = (list(dist) + [0.0] * 5)[:5]
    K = np.array([[fu, 0.0, cu], [0.0, fv, cv], [0.0, 0.0, 1.0]])
    return {"K": K, "D": D, "width": w, "height": h, "T_S_cam": T.reshape(4, 4)}


def load_imu(mav0: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(t_ns, gyro_rad_s, accel_m_s2)`` of ``imu0/data.csv``."""
    path = mav0 / "imu0" / "data.csv"
    rows = _read_numeric_csv(path, 7)
    t_ns = np.array([int(r[0]) for r in rows], dtype=np.int64)
    vals = np.array([[float(v) for v in r[1:]] for r in rows])
    if np.any(np.diff(t_ns) <= 0):
        i = int(np.argmax(np.diff(t_ns) <= 0))
        raise ValueError(f"{path}: row {i + 2}: timestamps not increasing")
    return t_ns, vals[:, 0:3], vals[:, 3:6]


def _read_numeric_csv(path: Path, min_cols: int, numeric_cols: int | None = None) -> list[list[str]]:
    """The data rows (at least ``min_cols`` columns) of a EuRoC-style CSV as strings; the first ``numeric_cols``
    (default ``min_cols``) must be numbers (a ValueError naming file, line and column)."""
    if not path.is_file():
        raise ValueError(f"{path}: missing")
    out = []
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = [p.strip() for p in s.replace(",", " ").split()]
            if len(parts) < min_cols:
                raise ValueError(f"{path}: line {lineno}: {len(parts)} columns, expected {min_cols}")
            for k, v in enumerate(parts[:min_cols if numeric_cols is None else numeric_cols]):
                try:
                    float(v)
                except ValueError:
                    raise ValueError(f"{path}: line {lineno}, column {k + 1}: {v!r} is not a number") from None
            out.append(parts)
    if not out:
        raise ValueError(f"{path}: no data rows")
    return out


def load_groundtruth(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """``(t_ns, quat_xyzw)`` of ``R_world_from_S`` from an ASL/OpenVINS CSV or a TUM text file."""
    p = Path(path)
    if p.suffix.lower() == ".csv":
        rows = _read_numeric_csv(p, 8)
        t_ns = np.array([int(r[0]) for r in rows], dtype=np.int64)
        q = np.array([[float(v) for v in r[4:8]] for r in rows])[:, [1, 2, 3, 0]]  # wxyz -> xyzw
    else:
        rows = _read_numeric_csv(p, 8)
        # TUM stamps are seconds with ~10 us resolution: round to the microsecond
        t_ns = np.array([int(round(float(r[0]) * 1e6)) * 1000 for r in rows], dtype=np.int64)
        q = np.array([[float(v) for v in r[4:8]] for r in rows])
    if np.any(np.diff(t_ns) <= 0):
        raise ValueError(f"{p}: ground-truth timestamps not increasing")
    n = np.linalg.norm(q, axis=1)
    if np.any(~np.isfinite(n)) or np.any(np.abs(n - 1.0) > 1e-2):
        i = int(np.argmax(~np.isfinite(n) | (np.abs(n - 1.0) > 1e-2)))
        raise ValueError(f"{p}: row {i + 1}: quaternion is not unit (norm {n[i]:.4f})")
    return t_ns, q


def base_from_imu(R_world_from_S0: np.ndarray, R_S_from_cam: np.ndarray) -> np.ndarray:
    """``R_base_from_imu`` of the level body frame defined in the module docstring."""
    z_S = R_world_from_S0.T @ np.array([0.0, 0.0, 1.0])  # world up in S at rest
    axis_S = R_S_from_cam[:, 2]  # optical axis in S
    x_S = axis_S - z_S * float(z_S @ axis_S)
    nx = float(np.linalg.norm(x_S))
    if nx < 0.1:
        raise ValueError("camera optical axis is (nearly) vertical at the first ground-truth sample; "
                         "cannot define forward")
    x_S /= nx
    y_S = np.cross(z_S, x_S)
    R_S_from_base = np.column_stack([x_S, y_S, z_S])
    return R_S_from_base.T


def import_euroc(src: str | os.PathLike[str], out: str | os.PathLike[str], *, force: bool = False,
                 gt_path: str | os.PathLike[str] | None = None, images: bool = True,
                 truth_max_hz: float = DEFAULT_TRUTH_MAX_HZ) -> ImportSummary:
    """Convert an EuRoC sequence ``src`` into the field log ``out`` (``.mcap``)."""
    from scipy.spatial.transform import Rotation

    out_p = check_output(out)
    mav0 = find_mav0(src)
    t_imu, gyro, accel = load_imu(mav0)
    gt_p = Path(gt_path) if gt_path is not None else default_gt_path(mav0)
    t_gt, q_gt = load_groundtruth(gt_p)
    cam = load_camera(mav0)
    T_S_cam = np.asarray(cam["T_S_cam"])
    R_S_from_cam, p_cam_in_S = T_S_cam[:3, :3], T_S_cam[:3, 3]
    R_world_from_S = Rotation.from_quat(q_gt).as_matrix()
    R_base_from_imu = base_from_imu(R_world_from_S[0], R_S_from_cam)
    R_base_from_cam = R_base_from_imu @ R_S_from_cam

    gt_hz = 1e9 / float(np.median(np.diff(t_gt)))
    step = decimation_step(gt_hz, truth_max_hz)
    idx = np.arange(0, len(t_gt), step)
    roll, pitch = roll_pitch_from_R(R_world_from_S[idx] @ R_base_from_imu.T)

    frames: list[tuple[int, Path]] = []
    if images:
        for r in _read_numeric_csv(mav0 / "cam0" / "data.csv", 2, numeric_cols=1):
            fp = mav0 / "cam0" / "data" / r[1]
            if not fp.is_file():
                raise ValueError(f"{fp}: frame listed in cam0/data.csv is missing (use --no-images to skip cam0)")
            frames.append((int(r[0]), fp))

    K = np.asarray(cam["K"])
    width, height, D = int(cam["width"]), int(cam["height"]), list(cam["D"])  # type: ignore[call-overload]

    with LogWriter(out_p, force=force) as w:
        def image_writer(i: int, t: int, fp: Path) -> Callable[[], None]:
            def _write() -> None:
                if i % CAMERA_INFO_EVERY_FRAMES == 0:
                    w.write_camera_info(c.TOPIC_CAMERA_INFO, t, width, height, K, D,
                                        frame_id=c.FRAME_CAMERA_OPTICAL)
                w.write_compressed_image(c.TOPIC_IMAGE_COMPRESSED, t, fp.read_bytes(), IMAGE_FORMAT,
                                         frame_id=c.FRAME_CAMERA_OPTICAL)
            return _write

        write_import_metadata(w, {
            "format": "euroc", "source": str(Path(src)), "ground_truth": str(gt_p),
            "body_frame": "z = world up in S at the first GT sample, x = cam0 optical axis projected level",
            "R_base_from_imu": R_base_from_imu.tolist(), "truth_step_samples": step,
        })
        t0 = int(min(t_imu[0], frames[0][0] if frames else t_imu[0]))
        tfs = [tf_entry(c.FRAME_BASE, c.FRAME_IMU, R_base_from_imu)]
        if images:
            tfs.append(tf_entry(c.FRAME_BASE, c.FRAME_CAMERA_OPTICAL, R_base_from_cam, R_base_from_imu @ p_cam_in_S))
        w.write_tf_static(c.TOPIC_TF_STATIC, t0, tfs)
        others = [(t, image_writer(i, t, fp)) for i, (t, fp) in enumerate(frames)]
        n_nan = write_merged(w, (t_imu, gyro, accel), (t_gt[idx], roll, pitch), others)
        counts = dict(w.counts)
    imu_hz = 1e9 / float(np.median(np.diff(t_imu)))
    notes = [f"ground truth: {gt_p.name} ({len(t_gt)} rows at {gt_hz:.1f} Hz)",
             f"camera frames: {len(frames)}"]
    return ImportSummary(
        format="euroc", source=os.fspath(src), output=out_p, counts=counts,
        duration_s=float((t_imu[-1] - t_imu[0]) / 1e9), imu_hz=imu_hz, truth_hz=gt_hz / step, truth_nan=n_nan,
        body_frame="z = world up in S at the first GT sample (at rest), x = cam0 optical axis projected level, "
                   "y = z x x",
        R_base_from_imu=R_base_from_imu.tolist(), notes=notes,
    )
