"""``fieldroll import FORMAT SRC -o OUT.mcap``: convert public benchmarks and logger exports to a field log.

Formats: ``broad`` (a BROAD trial ``.mat``), ``euroc`` (an EuRoC sequence folder), ``csv`` (a plain CSV of
IMU samples with units in the header). ROS 2 bags in MCAP need no import: ``fieldroll replay BAG.mcap
--remap /imu0:=/imu/data_raw`` reads them as they are.
"""

from __future__ import annotations

import argparse

HELP = "convert a BROAD trial, an EuRoC sequence or an IMU CSV into a field log (MCAP)"
EXAMPLE = "fieldroll import broad ../shared/data/broad_imu_attitude/07_undisturbed_fast_rotation_B.mat -o b07.mcap"
FORMATS = ("broad", "euroc", "csv")

EPILOG = """formats:
  broad  SRC = a BROAD trial .mat (imu_gyr, imu_acc, opt_quat [w,x,y,z] in ENU, movement mask);
         base_link = the IMU frame; truth = roll/pitch of opt_quat (NaN where untracked); the
         movement mask is stored as metadata fieldroll.import/eval_intervals_ns. The gyro is
         re-aligned: message k carries imu_gyr[k + N] with imu_acc[k] (--gyro-lag-samples N,
         default 1: BROAD's gyro lags motion capture by ~1.25 samples; 0 = as published).
  euroc  SRC = the sequence folder holding mav0/ (imu0, cam0, ground truth from
         groundtruth_openvins/*.csv or mav0/state_groundtruth_estimate0, or --gt FILE);
         base_link: z = world up seen by the IMU at the first ground-truth sample, x = cam0's
         optical axis made level; written to /tf_static with the camera mount.
  csv    SRC = a CSV with a header naming columns with unit suffixes, e.g.
           t_s,gyro_x_deg_s,gyro_y_deg_s,gyro_z_deg_s,accel_x_g,accel_y_g,accel_z_g,roll_deg,pitch_deg
         time t_s|t_ms|t_us|t_ns; gyro *_rad_s|*_deg_s; accel (specific force) *_m_s2|*_g;
         optional roll/pitch *_deg|*_rad (blank cell = no reading). 'name [unit]' also works.
         The IMU axes are base_link unless --mount-rpy-deg R P Y (R_base_from_imu, Z-Y-X) says otherwise.
An option of another format (e.g. --gt with csv) is an error, not ignored.
ROS 2 MCAP bags need no import: use `fieldroll replay BAG.mcap --remap OLD:=NEW`."""


def configure(p: argparse.ArgumentParser) -> None:
    from tools.common import finite_float, int_in, mcap_path, positive_float
    from tools.importers import MAX_GYRO_LAG_SAMPLES

    p.epilog = EPILOG
    p.add_argument("format", choices=FORMATS, metavar="FORMAT", help="broad | euroc | csv")
    p.add_argument("src", metavar="SRC", help="input file or folder")
    p.add_argument("-o", "--output", required=True, type=mcap_path, metavar="OUT.mcap", help="field log to write")
    p.add_argument("--force", action="store_true", help="overwrite OUT.mcap")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--truth-max-hz", type=positive_float, default=50.0, metavar="HZ",
                   help="decimate truth points to at most this rate (default 50)")
    p.add_argument("--gt", metavar="FILE", default=None, help="euroc: ground-truth file (ASL/OpenVINS CSV or TUM)")
    p.add_argument("--no-images", action="store_true", help="euroc: leave out cam0")
    p.add_argument("--gyro-lag-samples", type=int_in(0, MAX_GYRO_LAG_SAMPLES), default=None, metavar="N",
                   help="broad: pair accelerometer sample k with gyro sample k+N (default 1, the measured lag; "
                        "0 = as published)")
    p.add_argument("--mount-rpy-deg", type=finite_float, nargs=3, default=None, metavar=("R", "P", "Y"),
                   help="csv: IMU mounting R_base_from_imu as Z-Y-X Euler angles, deg (default 0 0 0)")


# Options that only one format reads: given with another format they would be silently ignored.
FORMAT_OPTIONS = {"gt": ("--gt", "euroc"), "no_images": ("--no-images", "euroc"),
                  "gyro_lag_samples": ("--gyro-lag-samples", "broad"), "mount_rpy_deg": ("--mount-rpy-deg", "csv")}


def check_format_options(args: argparse.Namespace) -> None:
    """Raise a one-line :class:`~tools.cli.UsageError` (exit 2) when an option of another format was given."""
    from tools.cli import UsageError

    for dest, (flag, fmt) in FORMAT_OPTIONS.items():
        value = getattr(args, dest)
        if fmt != args.format and value is not None and value is not False:  # 0 is a given value
            raise UsageError(f"{flag} applies to format {fmt} only, not {args.format}")


def run(args: argparse.Namespace) -> int:
    from tools.common import print_json
    from tools.importers.common import ImportSummary

    check_format_options(args)
    from logs.writer import check_output_path

    check_output_path(args.output, force=args.force, inputs=(args.src,))  # before reading anything
    summary: ImportSummary
    if args.format == "broad":
        from tools.importers.broad import BROAD_GYRO_LAG_SAMPLES, import_broad

        lag = BROAD_GYRO_LAG_SAMPLES if args.gyro_lag_samples is None else args.gyro_lag_samples
        summary = import_broad(args.src, args.output, force=args.force, truth_max_hz=args.truth_max_hz,
                               gyro_lag_samples=lag)
    elif args.format == "euroc":
        from tools.importers.euroc import import_euroc

        summary = import_euroc(args.src, args.output, force=args.force, gt_path=args.gt,
                               images=not args.no_images, truth_max_hz=args.truth_max_hz)
    else:
        from tools.importers.csv_imu import import_csv

        mount = (0.0, 0.0, 0.0) if args.mount_rpy_deg is None else tuple(args.mount_rpy_deg)
        summary = import_csv(args.src, args.output, force=args.force, mount_rpy_deg=mount,
                             truth_max_hz=args.truth_max_hz)
    if args.json:
        print_json(summary.to_dict())
        return 0
    print(f"wrote {summary.output} ({summary.format}, {summary.duration_s:.1f} s, IMU {summary.imu_hz:.1f} Hz, "
          f"truth {summary.truth_hz:.1f} Hz, {summary.truth_nan} NaN truth points)")
    for topic, n in sorted(summary.counts.items()):
        print(f"  {topic:32s} {n:8d}")
    print(f"  body frame: {summary.body_frame}")
    for note in summary.notes:
        print(f"  note: {note}")
    return 0
