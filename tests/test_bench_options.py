"""Options of the benchmarks that change what they measure: the crop canopy and a replay configuration
(``fieldroll bench fusion --canopy-height-m/--config``, ``bench registration --sim-canopy-height-m``,
``bench replay-speed --config``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tools.bench import fusion as bf
from tools.cli import main
from tools.replay import ReplayConfig
from vision.config import TrackerConfig


def test_canopy_cases_are_other_logs() -> None:
    flat = bf.CASES[0]
    (canopy,) = bf.with_canopy([flat], 0.4)
    assert canopy == dict(flat, canopy_height_m=0.4) and "canopy_height_m" not in flat
    assert bf.with_canopy([flat], 0.0) == [flat]
    assert bf.sim_path("/w", flat, 60.0) != bf.sim_path("/w", canopy, 60.0)  # never the flat log's cache
    assert bf.sim_path("/w", canopy, 60.0).endswith("_canopy0.4m.mcap")


def test_calibration_keeps_the_base_configuration() -> None:
    """The oracle calibration replaces only the accelerometer bias of the ``--config`` it starts from."""
    base = ReplayConfig(tracker=TrackerConfig(min_inliers_keep=60))
    cfg, bias = bf.calibrated_config(bf.CASES[0], 60.0, base)
    assert cfg.tracker.min_inliers_keep == 60
    assert cfg.estimator.imu.accel_bias_m_s2 == pytest.approx(tuple(bias))
    assert cfg.estimator.imu.accel_bias_m_s2 != base.estimator.imu.accel_bias_m_s2


@pytest.mark.parametrize("argv", [["bench", "fusion", "--workdir", "W", "--canopy-height-m", "-1"],
                                  ["bench", "fusion", "--workdir", "W", "--canopy-height-m", "nan"],
                                  ["bench", "registration", "--sim-dir", "W", "--sim-canopy-height-m", "-0.1"]])
def test_bad_canopy_height_is_usage(argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:  # argparse: a usage error, exit 2
        main([str(tmp_path / "w") if a == "W" else a for a in argv])
    assert e.value.code == 2
    assert "canopy-height-m" in capsys.readouterr().err  # refused for the value, not for another option


def test_every_bench_takes_workdir_for_its_folder_of_logs() -> None:
    """The benches had named their folder of cached logs --workdir (fusion, replay-speed), --work (anchors, faults)
    and --sim-dir (registration): --workdir works for each, the old names stay as aliases."""
    from tools.cli import build_parser

    parser = build_parser()
    for bench, dest in (("fusion", "workdir"), ("replay-speed", "workdir"), ("anchors", "work"), ("faults", "work"),
                        ("registration", "sim_dir")):
        for opt in ("--workdir", {"work": "--work", "sim_dir": "--sim-dir"}.get(dest, "--workdir")):
            args = parser.parse_args(["bench", bench, opt, "somewhere"])
            assert str(getattr(args, dest)) == "somewhere", (bench, opt)


def test_bad_config_fails_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[tracker]\nmin_inliers_keep = -3\n")
    for cmd in (["bench", "fusion"], ["bench", "replay-speed"]):
        assert main([*cmd, "--workdir", str(tmp_path / "w"), "--config", str(bad)]) == 1
        assert "bad.toml" in capsys.readouterr().err
        assert not (tmp_path / "w").exists() or not any((tmp_path / "w").iterdir())  # nothing simulated


def test_every_registration_mode_is_a_valid_tracker_configuration() -> None:
    from tools.bench.registration import SIM_MODES, tracker_config

    cfgs = {m: tracker_config(m) for m in SIM_MODES}  # each validated by TrackerConfig/RegisterConfig
    assert cfgs["keyframe"] == TrackerConfig()
    assert cfgs["keyframe-refine0.5"].register.refine_threshold_px == 0.5
    assert cfgs["keyframe-refine0.5"].register.detector == TrackerConfig().register.detector  # the rest default
    assert cfgs["keyframe-1pass"].predict_refine_passes == 0
