"""Two-position accelerometer calibration: the simulated calibration scenario and ``fieldroll calibrate``."""

from __future__ import annotations

import argparse
import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fusion import conventions as cv
from logs import contract as c
from logs.errors import LogWriteError
from logs.reader import LogReader, read_metadata
from tools import calibrate
from tools import simulator as sim
from tools.config_io import load_config
from tools.replay import ReplayConfig

G = 9.80665
EXACT_BIAS_TOL_M_S2 = 1e-9  # noise-free synthetic stands, exact rotation
EXACT_TILT_TOL_RAD = 1e-9
BIAS_TOL_M_S2 = 0.005  # simulated MEMS IMU (scale factor, noise, bias walk); measured <= 0.003 on seeds 0-7
PAD_TILT_TOL_DEG = 0.03  # first stand's attitude against the simulated pad (measured <= 0.018 deg)
KIN_FD_RATE_TOL_RAD_S = 1e-4  # analytic body rate vs finite-difference rotation at 100 Hz (second order)
DURATION_S = 30.0


def _synthetic(turn_rad: float, bias: np.ndarray, roll_rad: float, pitch_rad: float, *, rate_hz: float = 100.0,
               still_s: float = 8.0, turn_s: float = 10.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stands and a constant-rate turn about the IMU z axis with exact gravity (no noise)."""
    n1, n2 = int(still_s * rate_hz), int(turn_s * rate_hz)
    t = np.arange(2 * n1 + n2, dtype=np.int64) * int(round(1e9 / rate_hz))
    w = np.zeros((len(t), 3))
    w[n1:n1 + n2, 2] = turn_rad / turn_s
    g1 = G * cv.gravity_dir_body(roll_rad, pitch_rad)
    psi = np.clip((np.arange(len(t)) - n1 + 0.5) / n2, 0.0, 1.0) * turn_rad  # trapezoid-consistent angle
    f = np.array([cv.rot_z(float(p)).T @ g1 for p in psi]) + bias
    return t, w, f


def test_exact_two_position_solution_180_and_120_deg() -> None:
    bias = np.array([0.031, -0.047, 0.0])
    for turn_deg in (180.0, 120.0, -150.0):
        t, w, f = _synthetic(math.radians(turn_deg), bias, math.radians(1.3), math.radians(-0.8))
        cal = calibrate.two_position_calibration(t, w, f)
        np.testing.assert_allclose(cal.accel_bias_m_s2, bias, atol=EXACT_BIAS_TOL_M_S2)
        assert abs(cal.roll1_rad - math.radians(1.3)) < EXACT_TILT_TOL_RAD
        assert abs(cal.pitch1_rad - math.radians(-0.8)) < EXACT_TILT_TOL_RAD
        assert math.isclose(math.degrees(cal.turn_rad), abs(turn_deg), abs_tol=1e-6)


def test_bias_along_the_turn_axis_is_not_claimed() -> None:
    t, w, f = _synthetic(math.pi, np.array([0.02, 0.01, 0.3]), 0.01, 0.0)
    cal = calibrate.two_position_calibration(t, w, f)
    assert cal.accel_bias_m_s2[2] == 0.0
    np.testing.assert_allclose(cal.accel_bias_m_s2[:2], (0.02, 0.01), atol=EXACT_BIAS_TOL_M_S2)


def test_refuses_a_log_without_two_stands_or_with_a_small_turn() -> None:
    t, w, f = _synthetic(math.pi, np.zeros(3), 0.0, 0.0, still_s=3.0)
    with pytest.raises(ValueError, match="stand"):
        calibrate.two_position_calibration(t, w, f)
    t, w, f = _synthetic(math.radians(45.0), np.zeros(3), 0.0, 0.0)
    with pytest.raises(ValueError, match="turned 45.0 deg"):
        calibrate.two_position_calibration(t, w, f)


def test_refuses_a_rotation_that_is_not_about_the_mount_axis() -> None:
    t, w, f = _synthetic(math.pi, np.zeros(3), 0.0, 0.0)
    with pytest.raises(ValueError, match="base_link z"):
        calibrate.two_position_calibration(t, w, f, axis_imu=(math.sin(0.1), 0.0, math.cos(0.1)))


def test_calibration_kinematics_rates_are_exact_derivatives() -> None:
    cfg = sim.SimConfig(duration_s=DURATION_S, seed=3)
    scen = sim.CalibrationScenario()
    t = np.arange(0.0, DURATION_S, 0.01)
    kin, info = sim.calibration_kinematics(cfg, scen, t)
    R = kin.R_world_from_body
    W = np.einsum("nji,njk->nik", R[:-1], R[1:] - R[:-1]) / 0.01
    w_fd = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=1)
    w_mid = 0.5 * (kin.omega_body_rad_s[1:] + kin.omega_body_rad_s[:-1])
    assert np.abs(w_fd - w_mid).max() < KIN_FD_RATE_TOL_RAD_S
    # the turn is 180 deg about the pad normal: the second stand has the opposite roll and pitch
    assert math.isclose(kin.roll_rad[0], info["pad_roll_rad"], abs_tol=1e-12)
    assert math.isclose(kin.roll_rad[-1], -info["pad_roll_rad"], abs_tol=1e-9)
    assert math.isclose(kin.pitch_rad[-1], -info["pad_pitch_rad"], abs_tol=1e-9)


def test_calibration_scenario_rejects_too_short_a_log() -> None:
    with pytest.raises(ValueError, match="too short"):
        sim.calibration_kinematics(sim.SimConfig(duration_s=15.0), sim.CalibrationScenario(), np.zeros(1))


@pytest.fixture(scope="module")
def cal_logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[sim.SimConfig, Path]]:
    d = tmp_path_factory.mktemp("cal")
    out = {}
    for name, cfg in (("level", sim.SimConfig(duration_s=DURATION_S, seed=5)),
                      ("yawed", sim.SimConfig(duration_s=DURATION_S, seed=6, imu_mount_yaw_deg=90.0,
                                              imu_mount_roll_deg=2.0))):
        p = d / f"{name}.mcap"
        sim.simulate_calibration(cfg, p)
        out[name] = (cfg, p)
    return out


def _true_bias(cfg: sim.SimConfig) -> np.ndarray:
    n = int(math.floor(cfg.duration_s * cfg.imu_hz + 1e-9))
    return sim.draw_imu_errors(cfg, n).accel_bias_m_s2.mean(axis=0)


def test_simulated_calibration_log_has_the_field_logs_imu(cal_logs: dict) -> None:
    cfg, p = cal_logs["level"]
    recs = list(LogReader(str(p)).records())
    topics = {r.topic for r in recs}
    assert c.TOPIC_IMU in topics and c.TOPIC_TF_STATIC in topics
    assert c.TOPIC_IMAGE_COMPRESSED not in topics and c.TOPIC_TRUTH not in topics
    n_imu = sum(r.topic == c.TOPIC_IMU for r in recs)
    assert n_imu == int(math.floor(cfg.duration_s * cfg.imu_hz + 1e-9))  # same count -> same drawn MEMS errors
    meta = read_metadata(str(p))
    assert sim.SimConfig.from_metadata(meta[sim.METADATA_NAME]) == cfg
    assert float(meta[sim.METADATA_CALIBRATION]["turn_s"]) == sim.CalibrationScenario().turn_s


@pytest.mark.parametrize("name", ["level", "yawed"])
def test_calibrate_recovers_the_simulated_bias(cal_logs: dict, name: str) -> None:
    cfg, p = cal_logs[name]
    cal = calibrate.calibrate_log(str(p))
    R_bi, _ = sim.imu_mount(cfg)
    axis = R_bi.T @ np.array([0.0, 0.0, 1.0])
    b = _true_bias(cfg)
    b_perp = b - axis * (axis @ b)  # the procedure observes the bias perpendicular to the turn axis only
    np.testing.assert_allclose(cal.accel_bias_m_s2, b_perp, atol=BIAS_TOL_M_S2)
    assert np.linalg.norm(b_perp) > 2 * BIAS_TOL_M_S2  # the test means something: the bias is well above the tol
    np.testing.assert_allclose(cal.turn_axis, axis, atol=1e-12)
    if name == "level":
        info = read_metadata(str(p))[sim.METADATA_CALIBRATION]
        assert abs(math.degrees(cal.roll1_rad - float(info["pad_roll_rad"]))) < PAD_TILT_TOL_DEG
        assert abs(math.degrees(cal.pitch1_rad - float(info["pad_pitch_rad"]))) < PAD_TILT_TOL_DEG


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    calibrate.configure(p)
    return p.parse_args(list(argv))


def test_cli_writes_a_replay_config(cal_logs: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg, p = cal_logs["level"]
    out = tmp_path / "imu.toml"
    assert calibrate.run(_args(str(p), "-o", str(out))) == 0
    rc = load_config(out, ReplayConfig)
    cal = calibrate.calibrate_log(str(p))
    assert rc.estimator.imu.accel_bias_m_s2 == cal.accel_bias_m_s2
    assert rc.output_hz == ReplayConfig().output_hz  # only the bias is set
    assert set(tomllib.loads(out.read_text())) == {"estimator"}
    assert "wrote" in capsys.readouterr().out
    with pytest.raises(LogWriteError, match="exists"):
        calibrate.run(_args(str(p), "-o", str(out)))
    before = p.read_bytes()
    with pytest.raises(LogWriteError, match="output would overwrite the input"):  # the log itself, even --force
        calibrate.run(_args(str(p), "-o", str(p), "--force"))
    assert p.read_bytes() == before
    base = tmp_path / "base.toml"
    base.write_text("output_hz = 25.0\n")
    assert calibrate.run(_args(str(p), "-o", str(out), "--base", str(base), "--force", "--json")) == 0
    rc2 = load_config(out, ReplayConfig)
    assert rc2.output_hz == 25.0 and rc2.estimator.imu.accel_bias_m_s2 == cal.accel_bias_m_s2
    assert dataclasses.replace(rc2, output_hz=50.0) == rc
    # the base updated in place (read before the output is written): not "would overwrite the input"
    assert calibrate.run(_args(str(p), "-o", str(base), "--base", str(base), "--force")) == 0
    assert load_config(base, ReplayConfig) == rc2


def test_cli_refuses_an_output_in_a_missing_folder_before_any_work(cal_logs: dict, tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str],
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """As replay, simulate and import: one line naming the output and its missing folder, exit 1, no work done
    (the calibration is never computed), no temporary file anywhere."""
    from tools.cli import main

    _, p = cal_logs["level"]

    def no_work(*a: object, **k: object) -> None:
        raise AssertionError("calibrated a log whose output cannot be written")

    monkeypatch.setattr(calibrate, "calibrate_log", no_work)
    out = tmp_path / "nodir" / "imu3.toml"
    assert main(["calibrate", str(p), "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert err == f"fieldroll: error: {out}: output folder {tmp_path / 'nodir'} does not exist\n"
    assert sorted(tmp_path.iterdir()) == []


def test_cli_one_line_error_for_a_field_log_without_stands(tmp_path: Path) -> None:
    cfg = sim.SimConfig(duration_s=6.0, seed=0, camera_hz=1.0, width_px=64, height_px=48)
    p = tmp_path / "field.mcap"
    sim.simulate(cfg, p)
    with pytest.raises(ValueError, match=r"field\.mcap: calibration log: found 0 stand"):
        calibrate.run(_args(str(p), "-o", str(tmp_path / "x.toml")))
    assert not (tmp_path / "x.toml").exists()


def test_simulate_cli_calibration_flag(cal_logs: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tools import simulate

    p = argparse.ArgumentParser()
    simulate.configure(p)
    out = tmp_path / "cal.mcap"
    assert simulate.run(p.parse_args([str(out), "--calibration", "--seed", "5", "--duration-s", str(DURATION_S)])) == 0
    assert "wrote" in capsys.readouterr().out
    meta = read_metadata(str(out))
    assert sim.METADATA_CALIBRATION in meta
    assert sim.SimConfig.from_metadata(meta[sim.METADATA_NAME]) == sim.SimConfig(duration_s=DURATION_S, seed=5)
    # the CLI log is the API's log of the same configuration (the "level" fixture: seed 5, same duration)
    assert calibrate.calibrate_log(str(out)) == calibrate.calibrate_log(str(cal_logs["level"][1]))


REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "mcap_samples" / "converted_real_imu"


def test_real_outdoor_drive_is_refused_not_miscalibrated(tmp_path: Path) -> None:
    """A real Clearpath Husky recording (IMU mounted y-up, 395 s outdoors): it has stands, but the first and the
    last are 270 s of driving apart, on different ground and with the gyro integrated over the whole drive; the
    procedure must refuse it rather than write a bias."""
    log = REAL / "robot_localization_test1" / "robot_localization_test1.mcap"
    out = tmp_path / "imu.toml"
    with pytest.raises(ValueError, match=r"robot_localization_test1\.mcap: calibration log: the rotation between the "
                                         r"stands differs by"):
        calibrate.run(_args(str(log), "-o", str(out), "--remap", "/imu/data:=/imu/data_raw", "--up-axis", "0", "1",
                            "0"))
    assert not out.exists()
    with pytest.raises(ValueError, match="found 0 stand"):  # hand-moved sensor: never still for 5 s
        calibrate.calibrate_log(str(REAL / "sparkfun_razor" / "sparkfun_razor.mcap"))
    from logs.errors import LogFormatError

    with pytest.raises(LogFormatError, match=r"ardrone_imu\.mcap, topic /imu/data_raw: no IMU samples; the log's "
                                         r"sensor_msgs/msg/Imu topic is /ardrone/imu: use --remap "
                                         r"/ardrone/imu:=/imu/data_raw$"):
        calibrate.calibrate_log(str(REAL / "ardrone_imu" / "ardrone_imu.mcap"))


def test_up_axis_is_refused_when_the_log_has_the_imu_mount(cal_logs: dict) -> None:
    """Two sources for the turn axis would be ambiguous: with a /tf_static IMU mount, --up-axis is an error."""
    _, p = cal_logs["level"]
    with pytest.raises(ValueError, match="--up-axis given"):
        calibrate.calibrate_log(str(p), axis_imu=(0.0, 0.0, 1.0))
