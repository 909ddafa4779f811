"""``fieldroll simulate OUT.mcap``: write a realistic simulated field log (and its truth sidecar CSV)."""

from __future__ import annotations

import argparse
import dataclasses
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tools.simulator import SimConfig

HELP = "simulate a field log (camera, MEMS IMU, inclinometer truth) in the MCAP contract"
EXAMPLE = "fieldroll simulate field.mcap --duration-s 60 --seed 0 --headland-turn"


def _defaults() -> dict[str, object]:
    from tools.simulator import SimConfig

    return {f.name: f.default for f in dataclasses.fields(SimConfig)}


def configure(parser: argparse.ArgumentParser) -> None:
    from tools.common import mcap_path

    d = _defaults()
    parser.add_argument("out", type=mcap_path, metavar="OUT.mcap",
                        help="output log; OUT.truth.csv is written beside it")
    g = parser.add_argument_group("run")
    g.add_argument("--duration-s", type=float, default=d["duration_s"], help="log length, s (default %(default)s)")
    g.add_argument("--seed", type=int, default=d["seed"], help="random seed; same seed, same log (default %(default)s)")
    g.add_argument("--force", action="store_true", help="overwrite OUT.mcap and OUT.truth.csv")
    g.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    g.add_argument("--calibration", action="store_true",
                   help="write the installation calibration log instead (stand still, turn 180 deg on the spot, "
                        "stand still; IMU only) with the same MEMS errors as the field log of the same --seed, "
                        "--duration-s and --imu-hz; for fieldroll calibrate")
    g = parser.add_argument_group("sensors")
    g.add_argument("--imu-hz", type=float, default=d["imu_hz"], help="IMU rate, 100..400 Hz (default %(default)s)")
    g.add_argument("--camera-hz", type=float, default=d["camera_hz"],
                   help="camera rate, 1..10 Hz (default %(default)s)")
    g.add_argument("--jpeg-quality", type=int, default=d["jpeg_quality"],
                   help="JPEG quality 1..100 (default %(default)s)")
    g.add_argument("--width-px", type=int, default=d["width_px"], help="image width, px (default %(default)s)")
    g.add_argument("--height-px", type=int, default=d["height_px"], help="image height, px (default %(default)s)")
    g.add_argument("--focal-px", type=float, default=d["focal_px"],
                   help="focal length fx = fy, px (default %(default)s)")
    g.add_argument("--exposure-s", type=float, default=d["exposure_s"],
                   help="exposure time for motion blur, s; 0 = none (default %(default)s)")
    g.add_argument("--mount-pitch-deg", type=float, default=d["mount_pitch_deg"],
                   help="camera pitch below horizontal, deg (default %(default)s, as in the seed paper)")
    g.add_argument("--imu-error-scale", type=float, default=d["imu_error_scale"],
                   help="scale of every MEMS error (bias, random walk, noise, scale factor); 0 = ideal IMU "
                        "(default %(default)s)")
    g.add_argument("--no-odom", action="store_true", help="do not write /odom (speed and yaw rate at 20 Hz)")
    g = parser.add_argument_group("vehicle and field")
    g.add_argument("--speed-kmh", type=float, default=d["speed_kmh"],
                   help="forward speed, km/h (default %(default)s, as in the seed paper)")
    g.add_argument("--vibration", type=float, default=d["vibration"],
                   help="vibration scale (engine harmonic and chassis modes); 0 = none (default %(default)s)")
    g.add_argument("--headland-turn", action="store_true",
                   help="add a 180 deg U-turn at 20 deg/s centred in the run (needs >= 12 s)")
    g.add_argument("--roll-min-deg", type=float, default=d["roll_min_deg"],
                   help="lowest terrain roll, deg (default %(default)s)")
    g.add_argument("--roll-max-deg", type=float, default=d["roll_max_deg"],
                   help="highest terrain roll, deg (default %(default)s)")
    g.add_argument("--texture", nargs="+", metavar="IMG", default=None,
                   help="ground photo(s) tiled over the field instead of the procedural soil/crop-row texture")
    g.add_argument("--texture-m-per-px", type=float, default=d["texture_m_per_px"],
                   help="ground size of one photo pixel, m (default %(default)s)")
    g.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="set any other SimConfig parameter (listed below; repeatable; unknown names are rejected)")
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = _epilog(d)


_CLI_FIELDS = {"duration_s", "seed", "imu_hz", "camera_hz", "jpeg_quality", "width_px", "height_px", "focal_px",
               "exposure_s", "mount_pitch_deg", "imu_error_scale", "odom", "speed_kmh", "vibration", "headland_turn",
               "roll_min_deg", "roll_max_deg", "textures", "texture_m_per_px"}


def _epilog(defaults: dict[str, object]) -> str:
    import textwrap

    items = [f"{k}={v!r}" for k, v in defaults.items() if k not in _CLI_FIELDS]
    body = textwrap.fill(", ".join(items), width=100, initial_indent="  ", subsequent_indent="  ")
    return ("other parameters for --set (units in the names; meaning and defaults documented in\n"
            "tools.simulator.SimConfig; all are recorded in the log's fieldroll.simulation metadata):\n" + body)


def _parse_set(items: list[str], defaults: dict[str, object]) -> dict[str, object]:
    """``["gyro_noise_rad_s_rthz=3e-4", ...]`` -> typed overrides; unknown names and bad values raise ValueError."""
    import json

    out: dict[str, object] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not name:
            raise ValueError(f"--set {item!r}: expected NAME=VALUE")
        if name not in defaults:
            raise ValueError(f"--set {item!r}: unknown SimConfig parameter {name!r}")
        default = defaults[name]
        try:
            if isinstance(default, bool):
                low = text.strip().lower()
                if low not in ("true", "false", "1", "0"):
                    raise ValueError("expected true or false")
                value: object = low in ("true", "1")
            elif isinstance(default, int):
                value = int(text)
            elif isinstance(default, float):
                value = float(text)
            elif isinstance(default, tuple):
                value = tuple(json.loads(text)) if text.strip().startswith("[") else tuple(text.split(","))
            else:
                value = text
        except ValueError as e:
            raise ValueError(f"--set {item!r}: bad value for {name} ({type(default).__name__}): {e}") from None
        out[name] = value
    return out


def config_from_args(args: argparse.Namespace) -> SimConfig:
    """The :class:`~tools.simulator.SimConfig` of parsed ``fieldroll simulate`` arguments (``--set`` last)."""
    from tools.simulator import SimConfig

    base = dict(
        duration_s=args.duration_s, seed=args.seed, imu_hz=args.imu_hz, camera_hz=args.camera_hz,
        jpeg_quality=args.jpeg_quality, width_px=args.width_px, height_px=args.height_px, focal_px=args.focal_px,
        exposure_s=args.exposure_s, mount_pitch_deg=args.mount_pitch_deg, imu_error_scale=args.imu_error_scale,
        odom=not args.no_odom,
        speed_kmh=args.speed_kmh, vibration=args.vibration, headland_turn=args.headland_turn,
        roll_min_deg=args.roll_min_deg, roll_max_deg=args.roll_max_deg,
        textures=tuple(args.texture or ()), texture_m_per_px=args.texture_m_per_px,
    )
    base.update(_parse_set(list(getattr(args, "set", []) or []), _defaults()))
    return SimConfig(**base)  # type: ignore[arg-type]


def run(args: argparse.Namespace) -> int:
    from tools.cli import usage_errors
    from tools.common import print_json
    from tools.simulator import simulate, simulate_calibration

    with usage_errors():  # an option's value the simulator's configuration refuses (e.g. --imu-hz 50)
        cfg = config_from_args(args)
    if getattr(args, "calibration", False):
        summary = simulate_calibration(cfg, args.out, force=args.force)
    else:
        summary = simulate(cfg, args.out, force=args.force, progress=not args.json)
    if args.json:
        print_json(summary.as_dict())
        return 0
    mb = summary.bytes / 1e6
    print(f"wrote {summary.path} ({mb:.1f} MB, {summary.duration_s:g} s simulated in {summary.wall_time_s:.1f} s)")
    print(f"truth  {summary.truth_csv}")
    width = max(len(t) for t in summary.messages)
    for topic, n in sorted(summary.messages.items()):
        print(f"  {topic:<{width}}  {n:>7d} messages")
    return 0
