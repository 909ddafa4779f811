"""``fieldroll calibrate CAL.mcap -o imu.toml``: two-position accelerometer calibration of the mounted IMU.

The procedure (what a field engineer does when installing an inclinometer): the machine stands still with the
engine idling on any firm pad (it need not be level), turns about 180 deg on the spot, and stands still again
on the same pad. In each stand the mean specific force is ``f_i = g_i + b`` (gravity in the IMU frame plus the
bias). The turn is a rotation ``R`` (IMU frame, gyro-integrated between the stands, gyro bias from the stands'
mean rate) about the pad's normal, so ``g_2 = R^T g_1`` and ``f_1 - f_2 = (I - R^T) g_1``: the gravity component
perpendicular to the turn axis follows from the difference of the stands, and the bias perpendicular to the axis
from ``f_1 - g_1``. For a 180 deg turn this is the classic ``b = (f_1 + f_2) / 2``. The bias along the turn axis
(IMU z when mounted level) is not observable this way (it only changes ``|f|``, like the z scale factor and
local gravity) and does not affect roll or pitch: it is written as 0.

The result is a replay configuration (TOML) with ``[estimator.imu] accel_bias_m_s2``, subtracted from every
sample by the estimator: ``fieldroll replay field.mcap -o out.mcap --config imu.toml``. A simulated calibration
log with the same IMU as a simulated field log: ``fieldroll simulate cal.mcap --calibration --seed N`` (same
``--seed``, ``--duration-s`` and ``--imu-hz`` as the field log).
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

HELP = "two-position accelerometer calibration (stand, turn 180 deg, stand) -> replay config TOML"
EXAMPLE = "fieldroll calibrate cal.mcap -o imu.toml"


@dataclass(frozen=True, slots=True)
class CalibrationConfig:
    """How stands are found in the calibration log."""

    block_s: float = 0.5
    """Blocks of this length are classified as still or moving, s."""
    still_gyro_max_rad_s: float = math.radians(2.0)
    """A still block's mean |gyro| is below this, rad/s (MEMS bias up to ~0.5 deg/s plus idle vibration)."""
    still_accel_std_max_m_s2: float = 0.3
    """... and the standard deviation of |f| within the block below this, m/s^2."""
    min_still_s: float = 5.0
    """A stand lasts at least this long, s."""
    trim_s: float = 0.5
    """Trimmed at both ends of each stand (the turn's slow start and end), s."""
    min_turn_rad: float = math.radians(90.0)
    """The rotation between the stands must be at least this (180 deg is ideal; below 90 deg the difference
    of the stands is too small to separate gravity from the bias), rad."""
    max_axis_mismatch_rad: float = math.radians(1.0)
    """The gyro-integrated rotation between the stands may differ by at most this from a turn about base_link z
    (it measures the gyro's integration error plus any change of the ground under the machine), rad."""
    turn_angle_sigma_rel: float = 0.005
    """Relative 1-sigma of the gyro-integrated turn angle (MEMS scale factor), propagated into the bias sigma
    (the dominant term on a tilted pad: 1 deg of turn-angle error on a 1.5 deg pad is 0.002 m/s^2)."""


@dataclass(frozen=True, slots=True)
class AccelCalibration:
    """Result of :func:`two_position_calibration` (IMU frame; times relative to the first sample)."""

    accel_bias_m_s2: tuple[float, float, float]
    """Accelerometer bias perpendicular to the turn axis (its component along the axis is 0), m/s^2."""
    sigma_m_s2: tuple[float, float, float]
    """1-sigma of each bias component from the scatter of the stands' block means, m/s^2."""
    turn_rad: float
    """Gyro-integrated rotation between the stands, rad."""
    turn_axis: tuple[float, float, float]
    """Unit turn axis in the IMU frame (base_link z)."""
    axis_mismatch_rad: float
    """Angle between the gyro-integrated rotation and the turn about the axis, rad (a check)."""
    gyro_bias_rad_s: tuple[float, float, float]
    """Mean rate over both stands (the gyro bias), rad/s."""
    stand1_s: tuple[float, float]
    stand2_s: tuple[float, float]
    roll1_rad: float
    pitch1_rad: float
    """Attitude of the IMU frame in the first stand, from the bias-corrected gravity, rad."""

    def as_dict(self) -> dict[str, Any]:
        return {"accel_bias_m_s2": list(self.accel_bias_m_s2), "sigma_m_s2": list(self.sigma_m_s2),
                "turn_deg": math.degrees(self.turn_rad), "turn_axis": list(self.turn_axis),
                "axis_mismatch_deg": math.degrees(self.axis_mismatch_rad),
                "gyro_bias_deg_s": [math.degrees(v) for v in self.gyro_bias_rad_s],
                "stand1_s": list(self.stand1_s), "stand2_s": list(self.stand2_s),
                "roll1_deg": math.degrees(self.roll1_rad), "pitch1_deg": math.degrees(self.pitch1_rad),
                "bias_tilt_deg": [math.degrees(self.accel_bias_m_s2[1] / 9.80665),
                                  math.degrees(-self.accel_bias_m_s2[0] / 9.80665)]}


def find_stands(t_ns: np.ndarray, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray,
                cfg: CalibrationConfig) -> list[tuple[int, int]]:
    """Sample index ranges ``[i0, i1)`` of the still runs lasting at least ``cfg.min_still_s`` (trimmed)."""
    n = len(t_ns)
    if n < 2:
        return []
    dt = float(np.median(np.diff(t_ns))) * 1e-9
    if not dt > 0:
        raise ValueError("calibration log: IMU stamps do not increase")
    nb = max(int(round(cfg.block_s / dt)), 2)
    m = n // nb
    if m == 0:
        return []
    g = gyro_rad_s[: m * nb].reshape(m, nb, 3)
    fn = np.linalg.norm(accel_m_s2[: m * nb], axis=1).reshape(m, nb)
    still = (np.linalg.norm(g.mean(axis=1), axis=1) < cfg.still_gyro_max_rad_s) & (
        fn.std(axis=1) < cfg.still_accel_std_max_m_s2)
    runs = []
    i = 0
    trim = int(round(cfg.trim_s / dt))
    while i < m:
        if not still[i]:
            i += 1
            continue
        j = i
        while j < m and still[j]:
            j += 1
        i0, i1 = i * nb + trim, j * nb - trim
        if (i1 - i0) * dt >= cfg.min_still_s:
            runs.append((i0, i1))
        i = j
    return runs


def _float3(v: Iterable[float]) -> tuple[float, float, float]:
    """The three components of a 3-vector, as floats."""
    x, y, z = (float(c) for c in v)
    return x, y, z


def two_position_calibration(t_ns: np.ndarray, gyro_rad_s: np.ndarray, accel_m_s2: np.ndarray,
                             cfg: CalibrationConfig | None = None, *,
                             axis_imu: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 1.0)) -> AccelCalibration:
    """Accelerometer bias from the first and the last stand of a calibration recording (IMU frame arrays;
    see the module docstring). ``axis_imu``: base_link z in the IMU frame (the turn axis; ``R_base_from_imu^T
    e_z``, IMU z when mounted level). Raises ``ValueError`` (one line) when the log has no two stands or too small a
    turn between them."""
    from scipy.spatial.transform import Rotation

    cfg = cfg or CalibrationConfig()
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    w = np.asarray(gyro_rad_s, dtype=float).reshape(-1, 3)
    a = np.asarray(accel_m_s2, dtype=float).reshape(-1, 3)
    ok = np.all(np.isfinite(w), axis=1) & np.all(np.isfinite(a), axis=1)
    t, w, a = t[ok], w[ok], a[ok]
    stands = find_stands(t, w, a, cfg)
    if len(stands) < 2:
        raise ValueError(f"calibration log: found {len(stands)} stand(s) of >= {cfg.min_still_s:g} s; the procedure "
                         "needs a stand, a turn of about 180 deg and a second stand")
    (s0, s1), (e0, e1) = stands[0], stands[-1]
    b_g = np.concatenate([w[s0:s1], w[e0:e1]]).mean(axis=0)
    ax = np.asarray(axis_imu, dtype=float).reshape(3)
    ax = ax / np.linalg.norm(ax)
    # the turn is about the pad's normal (= base_link z: the machine stays on the pad), so only its angle is taken
    # from the gyro; the gyro-integrated rotation's own axis is a check (a rotation error perpendicular to the axis
    # of eps would bias the result by g * eps: 0.05 deg of integrated gyro noise is 0.008 m/s^2)
    dts = np.diff(t[s1 - 1: e0 + 1]) * 1e-9
    rates = 0.5 * (w[s1 - 1: e0] + w[s1: e0 + 1]) - b_g
    R_gyro = np.eye(3)
    for R_k in Rotation.from_rotvec(rates * dts[:, None]).as_matrix():
        R_gyro = R_gyro @ R_k
    psi = float(np.sum((rates @ ax) * dts))
    R = Rotation.from_rotvec(psi * ax).as_matrix()
    R_rel = R.T @ R_gyro
    mismatch = math.acos(max(-1.0, min(1.0, 0.5 * (float(np.trace(R_rel)) - 1.0))))
    if mismatch > cfg.max_axis_mismatch_rad:
        raise ValueError(f"calibration log: the rotation between the stands differs by {math.degrees(mismatch):.2f} "
                         f"deg from a turn about the base_link z axis (limit "
                         f"{math.degrees(cfg.max_axis_mismatch_rad):.1f} deg): not turned on the same flat pad?")
    rv_angle = abs(psi)
    if rv_angle < cfg.min_turn_rad:
        raise ValueError(f"calibration log: the machine turned {math.degrees(rv_angle):.1f} deg between the stands "
                         f"(at {(t[s1 - 1] - t[0]) * 1e-9:.1f}-{(t[e0] - t[0]) * 1e-9:.1f} s); "
                         f"need >= {math.degrees(cfg.min_turn_rad):.0f} deg (180 ideal)")
    axis = ax
    P = np.eye(3) - np.outer(axis, axis)
    f1, f2 = a[s0:s1].mean(axis=0), a[e0:e1].mean(axis=0)

    def solve(psi_rad: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        Mp_ = np.linalg.pinv(np.eye(3) - Rotation.from_rotvec(psi_rad * axis).as_matrix().T, rcond=1e-6)
        g1p = Mp_ @ (f1 - f2)
        return P @ f1 - g1p, g1p, Mp_

    bias, g1_perp, Mp = solve(psi)
    d_psi = cfg.turn_angle_sigma_rel * abs(psi)
    db_dpsi = (solve(psi + 1e-3)[0] - solve(psi - 1e-3)[0]) / 2e-3

    def mean_cov(x: np.ndarray) -> np.ndarray:
        dt = float(np.median(np.diff(t))) * 1e-9
        nb = max(int(round(1.0 / dt)), 2)  # 1 s block means: independent enough for the scatter
        m = len(x) // nb
        blocks = x[: m * nb].reshape(m, nb, 3).mean(axis=1)
        return np.cov(blocks.T) / max(m, 1) if m >= 2 else np.full((3, 3), math.nan)

    A1, A2 = P - Mp, Mp
    C = A1 @ mean_cov(a[s0:s1]) @ A1.T + A2 @ mean_cov(a[e0:e1]) @ A2.T + np.outer(db_dpsi, db_dpsi) * d_psi**2
    g_norm = 9.80665
    along = math.sqrt(max(g_norm**2 - float(g1_perp @ g1_perp), 0.0)) * (1.0 if f1 @ axis >= 0 else -1.0)
    g1 = g1_perp + along * axis
    roll1 = math.atan2(float(g1[1]), float(g1[2]))
    pitch1 = math.atan2(-float(g1[0]), math.hypot(float(g1[1]), float(g1[2])))
    t0 = t[0]
    return AccelCalibration(
        accel_bias_m_s2=_float3(bias), sigma_m_s2=_float3(math.sqrt(max(v, 0.0)) for v in np.diag(C)),
        turn_rad=rv_angle, turn_axis=_float3(axis),
        axis_mismatch_rad=mismatch, gyro_bias_rad_s=_float3(b_g),
        stand1_s=(float((t[s0] - t0) * 1e-9), float((t[s1 - 1] - t0) * 1e-9)),
        stand2_s=(float((t[e0] - t0) * 1e-9), float((t[e1 - 1] - t0) * 1e-9)),
        roll1_rad=roll1, pitch1_rad=pitch1)  # type: ignore[arg-type]


def calibrate_log(path: str, *, remap: dict[str, str] | None = None, cfg: CalibrationConfig | None = None,
                  axis_imu: tuple[float, float, float] | None = None) -> AccelCalibration:
    """:func:`two_position_calibration` of the IMU topic of a log; the turn axis (base_link z in the IMU frame)
    from the log's ``/tf_static`` IMU mount, else ``axis_imu``, else IMU z."""
    from fusion.conventions import R_from_quat_xyzw
    from logs import contract as c
    from logs.errors import LogFormatError
    from logs.reader import LogReader, remap_hint

    tp = c.InputTopics()
    topic = tp.imu
    rows = []
    axis = np.array([0.0, 0.0, 1.0])
    from_tf = False
    reader = LogReader(path, remap=remap)
    for r in reader.records([topic, tp.tf_static]):
        if r.topic == topic:
            rows.append(r.value)
            continue
        for tr in r.value:
            if tr.parent == c.FRAME_BASE and (tr.child == c.FRAME_IMU or "imu" in tr.child):
                axis = R_from_quat_xyzw(np.asarray(tr.quat_xyzw, dtype=float)).T @ np.array([0.0, 0.0, 1.0])
                from_tf = True
    if not rows:
        raise LogFormatError("no IMU samples" + remap_hint(topic, reader.stats.topic_types, c.TYPE_IMU, remap),
                             path=path, topic=topic)
    if axis_imu is not None and from_tf:
        raise ValueError(f"{path}: --up-axis given, but {tp.tf_static} has the IMU mount (the up axis comes from it); "
                         "drop --up-axis")
    if axis_imu is not None:
        axis = np.asarray(axis_imu, dtype=float)
        if axis.shape != (3,) or not np.all(np.isfinite(axis)) or np.linalg.norm(axis) == 0:
            raise ValueError(f"{path}: --up-axis must be three finite numbers, not all zero")
    t = np.array([s.t_ns for s in rows], dtype=np.int64)
    try:
        return two_position_calibration(t, np.array([s.gyro_rad_s for s in rows]),
                                        np.array([s.accel_m_s2 for s in rows]), cfg, axis_imu=axis)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from None


def config_toml(cal: AccelCalibration, base: Any = None, *, source: str = "") -> str:
    """Replay configuration TOML with the calibrated bias: only ``[estimator.imu] accel_bias_m_s2`` (+ comments)
    without ``base``, else the whole resolved ``base`` (a ReplayConfig) with the bias replaced."""
    import dataclasses

    from tools.config_io import to_toml

    b = cal.accel_bias_m_s2
    head = [f"# fieldroll calibrate {source}: two-position accelerometer calibration".rstrip(),
            f"# turn {math.degrees(cal.turn_rad):.1f} deg between stands at "
            f"{cal.stand1_s[0]:.1f}-{cal.stand1_s[1]:.1f} s "
            f"and {cal.stand2_s[0]:.1f}-{cal.stand2_s[1]:.1f} s; bias 1-sigma (m/s^2) "
            + ", ".join(f"{v:.4f}" for v in cal.sigma_m_s2),
            "# the bias component along the turn axis is not observable by this procedure and is written as 0"]
    if base is None:
        body = ["[estimator.imu]", "accel_bias_m_s2 = [" + ", ".join(repr(float(v)) for v in b) + "]"]
        return "\n".join(head + body) + "\n"
    imu = dataclasses.replace(base.estimator.imu, accel_bias_m_s2=tuple(float(v) for v in b))
    cfg = dataclasses.replace(base, estimator=dataclasses.replace(base.estimator, imu=imu))
    return "\n".join(head) + "\n" + to_toml(cfg)


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", metavar="CAL.mcap", help="calibration log: stand still, turn ~180 deg, stand still")
    p.add_argument("-o", "--output", metavar="OUT.toml", required=True,
                   help="replay configuration to write (use with fieldroll replay --config)")
    p.add_argument("--base", metavar="BASE.toml", help="replay configuration to start from (written out whole)")
    from tools.common import add_remap_option, finite_float

    add_remap_option(p)
    p.add_argument("--up-axis", nargs=3, type=finite_float, metavar=("X", "Y", "Z"), default=None,
                   help="base_link z (up) in the IMU frame when the log has no /tf_static IMU mount (default 0 0 1)")
    p.add_argument("--force", action="store_true", help="overwrite OUT.toml")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args: argparse.Namespace) -> int:
    from logs.reader import parse_remap
    from logs.writer import check_output_path
    from tools.cli import CliError
    from tools.common import print_json
    from tools.config_io import load_config, loads_config
    from tools.replay import ReplayConfig

    if not os.path.exists(args.log):
        raise CliError(f"{args.log}: no such file")
    # (the --base configuration may be the output: it is read before the output is written, an update in place)
    check_output_path(args.output, force=args.force, inputs=(args.log,))
    if args.up_axis is not None and not any(args.up_axis):
        from tools.cli import UsageError

        raise UsageError("--up-axis 0 0 0: not a direction")
    base = load_config(args.base, ReplayConfig) if args.base else None
    cal = calibrate_log(args.log, remap=parse_remap(args.remap),
                        axis_imu=None if args.up_axis is None else tuple(args.up_axis))
    text = config_toml(cal, base, source=os.path.basename(args.log))
    loads_config(text, ReplayConfig, src=args.output)  # what we write must load
    tmp = f"{args.output}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, args.output)
    if args.json:
        print_json({"log": args.log, "output": args.output, **cal.as_dict()})
        return 0
    b, s = cal.accel_bias_m_s2, cal.sigma_m_s2
    print(f"{args.log}: turn {math.degrees(cal.turn_rad):.1f} deg between stands {cal.stand1_s[0]:.1f}-"
          f"{cal.stand1_s[1]:.1f} s and {cal.stand2_s[0]:.1f}-{cal.stand2_s[1]:.1f} s")
    print("accelerometer bias (IMU frame, m/s^2): " + ", ".join(f"{v:+.4f} +- {e:.4f}" for v, e in zip(b, s,
                                                                                                      strict=True)))
    print(f"roll/pitch error it removes: {math.degrees(b[1] / 9.80665):+.3f} / "
          f"{math.degrees(-b[0] / 9.80665):+.3f} deg")
    print(f"wrote {args.output}")
    return 0
