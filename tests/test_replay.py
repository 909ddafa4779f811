"""``fieldroll replay`` / ``evaluate``: the output contract, a committed short simulated log replayed against a
committed expected CSV (change indicator), the TOML loader, CLI errors.

Regenerate the expected CSV after an intended change of the estimator or tracker:
``.venv/bin/python tests/test_replay.py --regenerate`` (and say why in the commit message).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tools.cli import main
from tools.config_io import from_dict, loads_config, to_toml
from tools.replay import (
    ESTIMATOR_NAMES,
    UNKNOWN_SIGMA_RAD,
    ReplayConfig,
    compute_estimates,
    replay,
    topic_rpy,
    topic_sigma,
)

HERE = Path(__file__).resolve().parent
SHORT_LOG = HERE / "data" / "replay_short.mcap"
EXPECTED_CSV = HERE / "data" / "replay_short_expected.csv"
CHANGE_TOL_RAD = 1e-7  # change indicator: anything above this is a behaviour change, not rounding
CSV_FIELDS = ("estimator", "t_ns", "roll_rad", "pitch_rad", "sigma_roll_rad")


def estimates_csv(log: Path) -> str:
    """The four estimators of a log as CSV text (estimator, t_ns, roll, pitch, sigma of roll)."""
    res = compute_estimates(str(log), ReplayConfig())
    from fusion.offline import states_series, vision_series

    series = {"vision": vision_series(res.vision), "imu": states_series("imu", res.imu_states),
              "fused": states_series("fused", res.fused_states), "smoothed": res.smoothed}
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(CSV_FIELDS)
    for name in ESTIMATOR_NAMES:
        s = series[name]
        for i in range(len(s)):
            w.writerow([name, int(s.t_ns[i]), repr(float(s.roll_rad[i])), repr(float(s.pitch_rad[i])),
                        repr(float(s.sigma_roll_rad[i]))])
    return out.getvalue()


def _rows(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text)))


@pytest.fixture(scope="module")
def replayed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:  # type: ignore[type-arg]
    out = tmp_path_factory.mktemp("replay") / "out.mcap"
    summary = replay(str(SHORT_LOG), str(out))
    return out, summary


def test_committed_log_replays_to_the_committed_expected_csv() -> None:
    assert SHORT_LOG.stat().st_size < 1_000_000
    got = _rows(estimates_csv(SHORT_LOG))
    want = _rows(EXPECTED_CSV.read_text())
    assert len(got) == len(want)
    assert {r["estimator"] for r in want} == set(ESTIMATOR_NAMES)
    for g, w in zip(got, want, strict=True):
        assert (g["estimator"], g["t_ns"]) == (w["estimator"], w["t_ns"])
        for k in ("roll_rad", "pitch_rad", "sigma_roll_rad"):
            a, b = float(g[k]), float(w[k])
            assert (math.isnan(a) and math.isnan(b)) or abs(a - b) <= CHANGE_TOL_RAD, (w["estimator"], w["t_ns"], k)


def test_output_contract(replayed) -> None:  # type: ignore[no-untyped-def]
    from logs.reader import LogReader, read_metadata, topic_summary

    out, summary = replayed
    topics = topic_summary(str(out))
    inputs = topic_summary(str(SHORT_LOG))
    for t, (typ, n) in inputs.items():  # every input message copied
        assert topics[t] == (typ, n)
    for e in ESTIMATOR_NAMES:
        assert topics[topic_rpy(e)][0] == "geometry_msgs/msg/Vector3Stamped"
        assert topics[topic_sigma(e)][0] == "geometry_msgs/msg/Vector3Stamped"
    assert topics["/fieldroll/fused/imu"][0] == "sensor_msgs/msg/Imu"
    assert topics["/fieldroll/diagnostics"][0] == "diagnostic_msgs/msg/DiagnosticArray"
    assert topics["/fieldroll/vision/quality"][1] == inputs["/camera/image_raw/compressed"][1]
    # 50 Hz outputs over ~3 s after levelling
    n_fused = topics[topic_rpy("fused")][1]
    assert 0.9 * 50 * (summary["duration_s"] - 1.0) <= n_fused <= 50 * summary["duration_s"] + 2
    meta = read_metadata(str(out))
    cfg = loads_config(meta["fieldroll.config"]["toml"], ReplayConfig)
    assert cfg == ReplayConfig()
    assert meta["fieldroll.version"]["version"]
    # the fused Imu orientation is a unit quaternion with a positive covariance, frame base_link
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    n = 0
    with open(out, "rb") as f:  # mcap's own reader with the ROS 2 decoder (Foxglove's and robot_localization's view)
        decoded = [m for _s, _c, _m, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/fieldroll/fused/imu"])]
    for msg in decoded:
        q = msg.orientation
        assert abs(math.sqrt(q.x**2 + q.y**2 + q.z**2 + q.w**2) - 1.0) < 1e-9
        assert msg.orientation_covariance[0] > 0 and msg.orientation_covariance[4] > 0
        # yaw relative to the start: 'not estimated' for robot_localization; the rate's variance from the gyro noise
        assert msg.orientation_covariance[8] == UNKNOWN_SIGMA_RAD**2
        est_cfg = ReplayConfig().estimator
        rate_var = est_cfg.imu.gyro_noise_rad_s_rthz**2 / est_cfg.timing.filter_period_s
        assert list(msg.angular_velocity_covariance) == pytest.approx([rate_var, 0, 0, 0, rate_var, 0, 0, 0, rate_var])
        assert msg.header.frame_id == "base_link" and msg.linear_acceleration_covariance[0] == -1
        n += 1
    assert n == topics["/fieldroll/fused/imu"][1]
    assert sum(1 for _ in LogReader(str(out)).records(["/fieldroll/fused/imu"])) == n

    assert summary["counters"]["vision_fused"] > 0


def test_evaluate_json_keys(replayed, capsys) -> None:  # type: ignore[no-untyped-def]
    out, _ = replayed
    assert main(["evaluate", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert set(res) >= {"log", "truth_topic", "n_truth", "estimators"}
    assert res["truth_topic"] == "/truth/inclinometer" and res["n_truth"] >= 2
    for name, st in res["estimators"].items():
        assert name in ESTIMATOR_NAMES
        assert set(st) == {"n", "mean_abs_deg", "max_abs_deg", "min_abs_deg", "rmse_deg", "p95_abs_deg", "tilt"}
        assert set(st["tilt"]) == {"rmse_deg", "mean_deg", "max_deg"}
        assert st["min_abs_deg"] <= st["mean_abs_deg"] <= st["max_abs_deg"]
    assert "floor" in res  # the simulated log has /truth/attitude_instantaneous


def test_evaluate_json_is_one_object_without_estimates_and_tilt_needs_truth_pitch(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    """A log without estimates: stdout is still exactly one JSON object (``estimators`` empty), the error one
    line on stderr, exit 1. Truth without pitch (NaN, e.g. a one-axis level ruler): no ``tilt`` key at all."""
    from logs import contract as c
    from logs.writer import LogWriter

    log = tmp_path / "t.mcap"
    t0 = 10**18
    with LogWriter(log) as w:
        for k in range(11):
            t = t0 + k * 100_000_000
            w.write_vector3(c.TOPIC_TRUTH, t, (0.02, math.nan, 0.0))
    assert main(["evaluate", str(log), "--json"]) == 1
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    assert res["estimators"] == {} and res["n_truth"] == 11
    err = cap.err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"fieldroll: error: {log}: no estimator output")
    with LogWriter(log, force=True) as w:
        for k in range(11):
            t = t0 + k * 100_000_000
            w.write_vector3(c.TOPIC_TRUTH, t, (0.02, math.nan, 0.0))
            w.write_vector3(topic_rpy("fused"), t, (0.03, 0.01, 0.0))
            w.write_vector3(topic_sigma("fused"), t, (0.01, 0.01, 0.01))
    assert main(["evaluate", str(log), "--json"]) == 0
    fused = json.loads(capsys.readouterr().out)["estimators"]["fused"]
    assert fused["mean_abs_deg"] == pytest.approx(math.degrees(0.01)) and "tilt" not in fused
    nan_truth = tmp_path / "n.mcap"  # a ruler that never read: not "run replay first" (the audit)
    with LogWriter(nan_truth) as w:
        for k in range(3):
            w.write_vector3(c.TOPIC_TRUTH, t0 + k * 100_000_000, (math.nan, math.nan, 0.0))
            w.write_vector3(topic_rpy("fused"), t0 + k * 100_000_000, (0.03, 0.01, 0.0))
    assert main(["evaluate", str(nan_truth)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"fieldroll: error: {nan_truth}, topic /truth/inclinometer: none of the 3 truth messages has a "
                   "finite roll to evaluate against"]
    with LogWriter(nan_truth, force=True) as w:  # 1e300 rad is no angle: ignored with a warning, not 5.7e301 deg
        for k in range(3):
            w.write_vector3(c.TOPIC_TRUTH, t0 + k * 100_000_000, (1e300 if k == 1 else 0.02, 0.0, 0.0))
            w.write_vector3(topic_rpy("fused"), t0 + k * 100_000_000, (0.03, 0.01, 0.0))
    with pytest.warns(UserWarning, match="1 truth reading\\(s\\) with \\|roll\\| > pi and 0 with"):
        assert main(["evaluate", str(nan_truth), "--json"]) == 0
    fused = json.loads(capsys.readouterr().out)["estimators"]["fused"]
    assert fused["n"] == 2 and fused["max_abs_deg"] == pytest.approx(math.degrees(0.01))


def test_evaluate_math_on_known_errors() -> None:
    from tools.evaluate import error_stats, tilt_stats

    e = np.radians([0.1, -0.2, 0.3, -0.4])
    st = error_stats(e)
    assert st["n"] == 4
    assert st["mean_abs_deg"] == pytest.approx(0.25)
    assert st["max_abs_deg"] == pytest.approx(0.4) and st["min_abs_deg"] == pytest.approx(0.1)
    assert st["rmse_deg"] == pytest.approx(math.sqrt((0.01 + 0.04 + 0.09 + 0.16) / 4))
    z = np.zeros(3)
    t = tilt_stats(z, z, np.radians([1.0, 0.0, 0.0]), np.radians([0.0, 2.0, 0.0]))
    assert t["max_deg"] == pytest.approx(2.0) and t["mean_deg"] == pytest.approx(1.0)


def test_replay_cli_errors(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "o.mcap"
    out.write_bytes(b"x")
    assert main(["replay", str(SHORT_LOG), "-o", str(out)]) == 1  # exists without --force
    assert "--force" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "missing.mcap"), "-o", str(out)]) == 1  # the missing input is said first
    assert capsys.readouterr().err.strip().endswith("missing.mcap: no such file")
    bad = tmp_path / "bad.toml"
    bad.write_text("output_hz = 50.0\n[estimator.accel]\nsigma_degrees = 1.0\n")
    assert main(["replay", str(SHORT_LOG), "-o", str(tmp_path / "p.mcap"), "--config", str(bad)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown key estimator.accel.sigma_degrees" in err[0]
    assert not (tmp_path / "p.mcap").exists()
    assert main(["evaluate", str(tmp_path / "missing.mcap")]) == 1
    # a malformed option value is bad usage (issue 2: exit 2), for every command that reads a log
    for cmd in ("replay", "evaluate", "doctor", "calibrate"):
        extra = ["-o", str(tmp_path / "r.mcap")] if cmd in ("replay", "calibrate") else []
        with pytest.raises(SystemExit) as e:
            main([cmd, str(SHORT_LOG), *extra, "--remap", "/a=/b"])
        assert e.value.code == 2
        assert "argument --remap: bad remap '/a=/b': expected OLD:=NEW" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:  # two topics onto one: which one is the IMU? (was silently the last)
        main(["replay", str(SHORT_LOG), "-o", str(tmp_path / "r.mcap"), "--remap", "/a:=/x", "--remap", "/b:=/x"])
    assert e.value.code == 2 and "argument --remap: two remaps onto /x" in capsys.readouterr().err
    summary = replay(str(SHORT_LOG), str(tmp_path / "n.mcap"), remap={"/nope": "/x"})  # a typo: said, not silent
    assert "--remap of /nope: no such topic in the log" in summary["warnings"]


SAMPLES = HERE.parent.parent / "shared" / "data" / "mcap_samples"


def test_replay_error_names_the_remap_for_a_real_log_with_another_imu_topic(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    """Logs written by other tools: an EuRoC bag (IMU on /imu0) gets the exact --remap that replays it, which then
    works; a rosbag2 test bag without any Imu topic lists what it has. One line each, no output left behind."""
    euroc = SAMPLES / "euroc_v1_01_easy_first5s" / "bag" / "bag.mcap"
    out = tmp_path / "o.mcap"
    assert main(["replay", str(euroc), "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("topic /imu/data_raw: no IMU samples; the log's sensor_msgs/msg/Imu "
                                             "topic is /imu0: use --remap /imu0:=/imu/data_raw"), err
    assert not out.exists()
    assert main(["replay", str(euroc), "-o", str(out), "--remap", "/imu0:=/imu/data_raw"]) == 0
    assert out.exists()
    talker = SAMPLES / "rosbag2_test_resources" / "talker" / "talker.mcap"
    assert main(["replay", str(talker), "-o", str(tmp_path / "t.mcap")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("no IMU samples (topics in the log: /parameter_events, /rosout, /topic; "
                                             "none is a sensor_msgs/msg/Imu); use --remap OLD:=NEW"), err


def _numeric_leaves(d: object, path: tuple = ()) -> list[tuple]:
    """Paths (keys and list indices) to every number of a to_dict()-ed configuration."""
    if isinstance(d, dict):
        return [p for k, v in d.items() for p in _numeric_leaves(v, (*path, k))]
    if isinstance(d, list):
        return [p for i, v in enumerate(d) for p in _numeric_leaves(v, (*path, i))]
    return [path] if isinstance(d, (int, float)) and not isinstance(d, bool) else []


INF_OK = {"estimator." + k for k in ("accel.lowpass_switch_m_s2", "accel.gate_chi2", "nhc.gate_chi2",
                                     "vision.gate_chi2", "accel.norm_gate_m_s2", "accel.turn_gate_rad_s",
                                     "accel.lowpass_norm_gate_m_s2", "accel.lowpass_max_sigma_rad")}
INF_OK |= {"tracker.max_keyframe_age_s", "tracker.max_hint_disagreement_rad", "estimator.imu.accel_clip_m_s2"}
"""Settings where inf means "never gate" / "no cap" / "first order only" / "no clipping": they must load."""
SIGNED = {"estimator.imu.accel_bias_m_s2", "tracker.register.seed"}
ZERO_OK = ("output_hz", "diagnostics_hz", "clock_step_min_s", "estimator.accel.lowpass_tau_s",
           "estimator.accel.lowpass_mode_tau_s", "estimator.vision.sigma_min_rad", "estimator.vision.yaw_sigma_rad",
           "estimator.imu.gyro_bias_sigma0_rad_s", "estimator.imu.gyro_scale_noise_rthz",
           "estimator.timing.gap_rate_sigma_rad_s", "tracker.paper_t1_s")
"""Settings where 0 is documented or handled (off, every step, known): they must load."""


def _get(d: dict, path: tuple) -> object:
    for p in path:
        d = d[p]
    return d


def _with(base: dict, path: tuple, value: object) -> dict:
    d = json.loads(json.dumps(base))
    node = d
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return d


def test_every_number_of_the_replay_config_is_checked_before_any_work() -> None:
    """Every numeric key (95 of them): NaN is refused, inf wherever it is not a "never gate", -1 wherever the number
    is not signed, and 1e300 / 1e-300 everywhere (outside 1e-12..1e9), by a one-line error naming the file and the
    key (they had reached the filter as NaN states, OverflowErrors, ZeroDivisionErrors or OpenCV errors)."""
    from tools.config_io import from_dict, to_dict

    base = to_dict(ReplayConfig())
    leaves = _numeric_leaves(base)
    assert len(leaves) > 90
    refused = 0
    for path in leaves:
        name = ".".join(str(p) for p in path if not isinstance(p, int))
        is_int = not isinstance(_get(base, path), float)
        for bad in (math.nan, math.inf, -1.0, 1e300, 1e-300):
            if (bad == math.inf and name in INF_OK) or (bad == -1.0 and name in SIGNED) or (is_int and bad == 1e-300):
                continue
            value = {-1.0: -1, 1e300: 10**12}.get(bad, bad) if is_int else bad
            with pytest.raises(ValueError) as e:
                from_dict(ReplayConfig, _with(base, path, value), src="bad.toml")
            msg = str(e.value)
            assert msg.startswith("bad.toml: ") and "\n" not in msg
            assert path[-1] in msg if isinstance(path[-1], str) else path[-2] in msg, (name, bad, msg)
            refused += 1
    assert refused > 400


def test_vibration_modes_must_be_resonant_and_below_the_filter_nyquist() -> None:
    """A 5 s filter period (Nyquist 0.1 Hz) with the 2.2 Hz chassis mode had failed as 'Failed to find a finite
    solution'; damping 100 as 'Singular matrix'. Both are now named."""
    for toml, msg in (("[estimator.timing]\nfilter_period_s = 5.0\n",
                       "estimator.vibration.modes[0].freq_hz: 2.2 is not below the filter's Nyquist frequency 0.1 Hz"),
                      ("[[estimator.vibration.modes]]\nfreq_hz = 2.2\ndamping = 100.0\nsigma_rad = 0.002\n",
                       "estimator.vibration.modes[0].damping: 100.0 must be < 1")):
        with pytest.raises(ValueError, match=re.escape(msg)):
            loads_config(toml, ReplayConfig, src="v.toml")


def test_an_unknown_detector_in_a_config_file_names_the_file() -> None:
    """It had been refused only when the tracker started, without the file (the second audit)."""
    with pytest.raises(ValueError, match=r"^d\.toml: ReplayConfig: tracker\.register\.detector: 'nope' is not one of"):
        loads_config('[tracker.register]\ndetector = "nope"\n', ReplayConfig, src="d.toml")


def test_documented_zero_and_inf_settings_still_load_and_replay(tmp_path: Path) -> None:
    """The other side of the sweep (the reviewer: output_hz = 0, "every filter step", had become an error): every
    0 and inf that means something loads, and a replay with all of them completes."""
    from tools.config_io import from_dict, to_dict

    d = to_dict(ReplayConfig())
    for name in (*ZERO_OK, *INF_OK):
        path = tuple(name.split("."))
        d = _with(d, path, 0.0 if name in ZERO_OK else math.inf)
        from_dict(ReplayConfig, _with(to_dict(ReplayConfig()), path, _get(d, path)), src="ok.toml")  # each alone
    cfg = from_dict(ReplayConfig, d, src="ok.toml")
    assert cfg.output_hz == 0.0 and cfg.estimator.vision.gate_chi2 == math.inf
    summary = replay(str(SHORT_LOG), str(tmp_path / "o.mcap"), cfg)
    assert summary["vision_ok"] > 0


def test_config_round_trip_and_type_errors() -> None:
    cfg = ReplayConfig()
    assert loads_config(to_toml(cfg), ReplayConfig) == cfg
    with pytest.raises(ValueError, match="expected a number, got \"fast\""):
        from_dict(ReplayConfig, {"output_hz": "fast"})
    with pytest.raises(ValueError, match="expected an integer, got true$"):  # as the TOML spells it, not True
        from_dict(ReplayConfig, {"tracker": {"max_failures_before_reset": True}})
    with pytest.raises(ValueError, match="expected true/false"):
        from_dict(ReplayConfig, {"estimator": {"accel": {"enabled": 1}}})
    c2 = loads_config("[[estimator.vibration.modes]]\nfreq_hz = 2.0\ndamping = 0.3\nsigma_rad = 0.002\n",
                      ReplayConfig)
    assert len(c2.estimator.vibration.modes) == 1 and c2.estimator.vibration.modes[0].freq_hz == 2.0


ENCODER_SEED = 4
ENCODER_CASES = 50


def test_fast_cdr_encoders_give_the_dynamic_encoders_bytes() -> None:
    """logs.writer's hand-written Vector3Stamped/Imu/DiagnosticArray encoders against mcap_ros2's dynamic encoder."""
    from mcap_ros2._dynamic import serialize_dynamic

    from logs import contract as c
    from logs.writer import encode_diagnostic_array, encode_imu, encode_vector3_stamped

    enc_v = serialize_dynamic(c.TYPE_VECTOR3_STAMPED, c.msgdef(c.TYPE_VECTOR3_STAMPED))[c.TYPE_VECTOR3_STAMPED]
    enc_i = serialize_dynamic(c.TYPE_IMU, c.msgdef(c.TYPE_IMU))[c.TYPE_IMU]
    enc_d = serialize_dynamic(c.TYPE_DIAGNOSTIC_ARRAY, c.msgdef(c.TYPE_DIAGNOSTIC_ARRAY))[c.TYPE_DIAGNOSTIC_ARRAY]
    rng = np.random.default_rng(ENCODER_SEED)
    frames = ["", "a", "imu", "base_link", "camera_optical_frame", "x" * 17]
    for k in range(ENCODER_CASES):
        t = int(rng.integers(-5 * 10**9, 2 * 10**18))
        fid = frames[k % len(frames)]
        v = rng.normal(size=3).tolist()
        v[k % 3] = [math.nan, math.inf, 0.0][k % 3] if k % 5 == 0 else v[k % 3]
        hdr = c.header(t, fid)
        want = enc_v({"header": hdr, "vector": dict(zip("xyz", v, strict=True))})
        assert encode_vector3_stamped(t, fid, v) == bytes(want), (t, fid)
        q, g, a = rng.normal(size=4).tolist(), rng.normal(size=3).tolist(), rng.normal(size=3).tolist()
        covs = [rng.normal(size=9).tolist() for _ in range(3)]
        want = enc_i({"header": hdr, "orientation": dict(zip("xyzw", q, strict=True)),
                      "orientation_covariance": covs[0], "angular_velocity": dict(zip("xyz", g, strict=True)),
                      "angular_velocity_covariance": covs[1], "linear_acceleration": dict(zip("xyz", a, strict=True)),
                      "linear_acceleration_covariance": covs[2]})
        assert encode_imu(t, fid, q, covs[0], g, covs[1], a, covs[2]) == bytes(want), (t, fid)
        statuses = [(int(rng.integers(0, 4)), frames[(k + j) % len(frames)], "m" * int(rng.integers(0, 9)),
                     "hw" * j, [(f"k{i}" * (i % 3), "v" * int(rng.integers(0, 7)))
                                for i in range(int(rng.integers(0, 4)))])
                    for j in range(k % 3)]
        want = enc_d({"header": hdr, "status": [{"level": lv, "name": nm, "message": ms, "hardware_id": hw,
                                                 "values": [{"key": kk, "value": vv} for kk, vv in vals]}
                                                for lv, nm, ms, hw, vals in statuses]})
        assert encode_diagnostic_array(t, fid, statuses) == bytes(want), (t, fid, statuses)


def test_evaluate_ignores_components_with_unknown_sigma(tmp_path: Path) -> None:
    """A component written with sigma UNKNOWN_SIGMA_RAD is 'not estimated': evaluate must not score it."""
    from logs import contract as c
    from logs.writer import LogWriter
    from tools.evaluate import evaluate_log
    from tools.replay import UNKNOWN_SIGMA_RAD

    log = tmp_path / "u.mcap"
    t0, roll = 10**18, 0.02
    with LogWriter(log) as w:
        for k in range(11):
            t = t0 + k * 100_000_000
            w.write_vector3(c.TOPIC_TRUTH, t, (roll, 0.0, 0.0))
            # fused: right roll, pitch 0.5 rad but marked unknown; imu: wrong roll (0.0) marked unknown
            w.write_vector3(topic_rpy("fused"), t, (roll, 0.5, 0.0))
            w.write_vector3(topic_sigma("fused"), t, (0.01, UNKNOWN_SIGMA_RAD, UNKNOWN_SIGMA_RAD))
            w.write_vector3(topic_rpy("imu"), t, (0.0, 0.0, 0.0))
            w.write_vector3(topic_sigma("imu"), t, (UNKNOWN_SIGMA_RAD, 0.01, 0.01))
    res = evaluate_log(str(log))
    assert res["estimators"]["fused"]["mean_abs_deg"] == pytest.approx(0.0, abs=1e-9)
    assert "tilt" not in res["estimators"]["fused"]  # pitch unknown: no tilt (absent, not null)
    assert "imu" not in res["estimators"]


def test_evaluate_makes_up_no_value_in_an_output_gap_and_wraps_roll(tmp_path: Path) -> None:
    """Truth points inside a 5 s gap of the vision output (frames that failed) are left out for vision, not
    interpolated across it (a reviewer's 1 Hz log read 0.44 ... 2.35 deg there where vision gave nothing); roll
    near +-180 deg is compared on the circle (179.9 deg against -179.9 deg is 0.2 deg off, not 359.8)."""
    from logs import contract as c
    from logs.writer import LogWriter
    from tools.evaluate import evaluate_log

    log = tmp_path / "g.mcap"
    t0, roll = 10**18, 0.02
    with LogWriter(log) as w:
        for k in range(21):  # truth every 0.5 s over 10 s
            w.write_vector3(c.TOPIC_TRUTH, t0 + k * 500_000_000, (roll, 0.0, 0.0))
        for k in range(51):  # vision at 5 Hz, nothing from 2 s to 7 s, and a wrong roll at the gap's ends
            t = t0 + k * 200_000_000
            if 2_000_000_000 < t - t0 < 7_000_000_000:
                continue
            wrong = t - t0 in (2_000_000_000, 7_000_000_000)
            w.write_vector3(topic_rpy("vision"), t, (roll + (0.1 if wrong else 0.0), 0.0, 0.0))
            w.write_vector3(topic_sigma("vision"), t, (0.01, 0.01, 1e3))
    res = evaluate_log(str(log))["estimators"]["vision"]
    assert res["n"] == 21 - 9  # 2.5 ... 6.5 s left out; 2.0 and 7.0 s are outputs themselves
    first = tmp_path / "f.mcap"  # a truth point on the first output, the next output beyond a gap: an output itself
    with LogWriter(first) as w:
        for k, t in enumerate((0, 5_000_000_000, 5_200_000_000)):
            w.write_vector3(c.TOPIC_TRUTH, t0 + t, (roll, 0.0, 0.0))
            w.write_vector3(topic_rpy("vision"), t0 + t, (roll + 0.01 * k, 0.0, 0.0))
            w.write_vector3(topic_sigma("vision"), t0 + t, (0.01, 0.01, 1e3))
    assert evaluate_log(str(first))["estimators"]["vision"]["n"] == 3
    assert res["max_abs_deg"] == pytest.approx(math.degrees(0.1), rel=1e-9)
    wrap = tmp_path / "w.mcap"
    with LogWriter(wrap) as w:
        for k in range(11):
            t = t0 + k * 100_000_000
            w.write_vector3(c.TOPIC_TRUTH, t, (math.radians(179.9), 0.0, 0.0))
            w.write_vector3(topic_rpy("fused"), t, (math.radians(-179.9 if k % 2 else 179.95), 0.0, 0.0))
            w.write_vector3(topic_sigma("fused"), t, (0.01, 0.01, 1e3))
    res = evaluate_log(str(wrap))["estimators"]["fused"]
    assert res["n"] == 11 and res["max_abs_deg"] == pytest.approx(0.2, abs=1e-9)


def test_evaluate_text_lists_the_points_of_a_short_log_and_summarises_a_long_one(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    """Up to 100 truth points (a field test like the paper's: 59) the text lists each; a motion-capture log's
    thousands are summarised unless --points; a log never replayed gets only the one-line error."""
    from logs import contract as c
    from logs.writer import LogWriter

    def log(n: int, estimates: bool = True) -> Path:
        p = tmp_path / f"n{n}{estimates}.mcap"
        with LogWriter(p) as w:
            for k in range(n):
                t = 10**18 + k * 100_000_000
                w.write_vector3(c.TOPIC_TRUTH, t, (0.02, 0.0, 0.0))
                if estimates:
                    w.write_vector3(topic_rpy("fused"), t, (0.021, 0.0, 0.0))
                    w.write_vector3(topic_sigma("fused"), t, (0.01, 0.01, 1e3))
        return p

    def rows(out: str) -> int:
        return sum(1 for ln in out.splitlines() if re.match(r"^\s*\d+\s+\d+\.\d\d\s", ln))

    assert main(["evaluate", str(log(100))]) == 0
    assert rows(capsys.readouterr().out) == 100
    long_log = log(101)
    assert main(["evaluate", str(long_log)]) == 0
    out = capsys.readouterr().out
    assert rows(out) == 0 and "(the 101 points: --points lists them)" in out and "fused" in out
    assert main(["evaluate", str(long_log), "--points"]) == 0
    assert rows(capsys.readouterr().out) == 101
    assert main(["evaluate", str(log(10, estimates=False))]) == 1
    got = capsys.readouterr()
    assert got.out == "" and "run `fieldroll replay` first" in got.err


CLOCK_SEED = 5
CLOCK_JITTER_NS = 3_000_000  # receive-time jitter of the simulated transport
CLOCK_DRIFT = 100e-6  # 100 ppm sensor clock drift: never a step


def test_clock_step_remap_follows_drift_and_undoes_steps() -> None:
    from tools.replay import ClockStepRemap

    rng = np.random.default_rng(CLOCK_SEED)
    remap = ClockStepRemap(min_step_ns=500_000_000)
    t_true = np.arange(0, 120 * 10**9, 5_000_000)  # 120 s at 200 Hz on the log clock
    step_ns = np.where(t_true >= 30 * 10**9, -2 * 10**9, 0) + np.where(t_true >= 80 * 10**9, 3 * 10**9, 0)
    stamps = (t_true * (1 + CLOCK_DRIFT)).astype(np.int64) + step_ns
    logt = t_true + 1_000_000 + rng.integers(0, CLOCK_JITTER_NS, len(t_true))
    out = np.array([remap(int(s), int(lt)) for s, lt in zip(stamps, logt, strict=True)])
    assert [st for _, st in remap.steps] == pytest.approx([-2e9, 3e9], abs=2 * CLOCK_JITTER_NS)
    # after re-mapping, the stamps are the sensor's own (drifting) clock without the steps
    err = out - (t_true * (1 + CLOCK_DRIFT)).astype(np.int64)
    assert np.max(np.abs(err)) <= 2 * CLOCK_JITTER_NS
    assert np.all(np.diff(out) > 0)


if __name__ == "__main__" and "--regenerate" in sys.argv:
    EXPECTED_CSV.write_text(estimates_csv(SHORT_LOG))
    print(f"wrote {EXPECTED_CSV}")


def _messages_by_mcap(path: Path) -> list[tuple[str, int, int, bytes]]:
    """(topic, log time, publish time, data) of every message, read by mcap's own indexed reader (summary,
    chunk and message indexes), sorted."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        rd = make_reader(f)
        out = [(ch.topic, m.log_time, m.publish_time, bytes(m.data)) for _s, ch, m in rd.iter_messages()]
        stats = rd.get_summary().statistics
    assert stats is not None and stats.message_count == len(out)
    return sorted(out)


@pytest.mark.parametrize("rename", [False, True])
def test_output_holds_every_input_message_for_mcaps_indexed_reader(tmp_path: Path, rename: bool) -> None:
    """The input copy (whole chunks when the channel ids allow, else message by message with --remap) is read
    back by mcap's indexed reader: every input message, same bytes and times, and the statistics add up."""
    remap = {"/odom": "/wheel/odom"} if rename else None
    out = tmp_path / "out.mcap"
    summary = replay(str(SHORT_LOG), str(out), remap=remap)
    written = summary["messages_written"]
    assert (written["input_chunks_copied_whole"] == 0) == rename
    want = [((remap or {}).get(t, t), lt, pt, d) for t, lt, pt, d in _messages_by_mcap(SHORT_LOG)]
    got = _messages_by_mcap(out)
    assert written["input_messages"] == len(want)
    copied = [m for m in got if not m[0].startswith("/fieldroll/")]
    assert sorted(copied) == sorted(want)
    assert sum(1 for m in got if m[0] == "/fieldroll/fused/rpy") == written["/fieldroll/fused/rpy"] > 0
    _check_message_indexes(out)


def test_replaying_a_replay_output_replaces_its_estimates(tmp_path: Path, replayed) -> None:  # type: ignore[no-untyped-def]
    """An earlier replay's output as the input ("replay again with another config"): its /fieldroll/* messages
    are not copied, so the output holds one set of estimates, message for message the same as a replay of the
    original log, and the summary says what was dropped."""
    first, first_summary = replayed
    again = tmp_path / "again.mcap"
    summary = replay(str(first), str(again))
    dropped = sum(v for k, v in first_summary["messages_written"].items() if k.startswith("/fieldroll/"))
    assert summary["messages_written"]["input_estimates_dropped"] == dropped > 0
    assert any("already carries" in w and str(dropped) in w for w in summary["warnings"])
    assert summary["messages_written"]["input_messages"] == first_summary["messages_written"]["input_messages"]
    assert _messages_by_mcap(again) == _messages_by_mcap(first)


def test_the_inputs_metadata_is_kept(tmp_path: Path, replayed) -> None:  # type: ignore[no-untyped-def]
    """The input's provenance (here the simulation's parameters) is in the output as it was; a replay of a replay
    keeps the earlier replay's configuration as input.fieldroll.config next to its own."""
    from logs.reader import read_metadata

    first, _ = replayed
    src, out = read_metadata(str(SHORT_LOG)), read_metadata(str(first))
    assert src and all(out[name] == data for name, data in src.items())
    assert {"fieldroll.config", "fieldroll.version"} <= set(out)
    again = tmp_path / "again.mcap"
    replay(str(first), str(again))
    meta = read_metadata(str(again))
    assert meta["input.fieldroll.config"] == out["fieldroll.config"]
    assert all(meta[name] == data for name, data in src.items())
    third = tmp_path / "third.mcap"  # the first replay's configuration is still there after two more
    replay(str(again), str(third))
    assert read_metadata(str(third))["input.input.fieldroll.config"] == out["fieldroll.config"]


def test_output_angles_stay_within_plus_minus_180_deg_on_a_real_recording(tmp_path: Path) -> None:
    """The AR.Drone recording (real, 92 s, rolls past +-180 deg): roll and yaw of every estimate topic are wrapped
    to [-180, 180] deg (the fused and smoothed roll read -182.8 and -187.1 deg before)."""
    from logs.reader import LogReader

    drone = SAMPLES / "converted_real_imu" / "ardrone_imu" / "ardrone_imu.mcap"
    out = tmp_path / "d.mcap"
    replay(str(drone), str(out), remap={"/ardrone/imu": "/imu/data_raw"})
    topics = [topic_rpy(e) for e in ("imu", "fused", "smoothed")] + ["/fieldroll/fused/rpy_instantaneous"]
    vals = [(r.value.x, r.value.z) for r in LogReader(str(out)).records(topics)]
    assert len(vals) > 4 * 50 * 50  # 50 Hz outputs on four topics over most of the 92 s (it has drop-outs)
    assert max(max(abs(x), abs(z)) for x, z in vals) <= math.pi
    assert max(abs(x) for x, _ in vals) > math.radians(170)  # the recording does roll that far


def test_a_log_written_under_another_extension_is_a_usage_error(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    """``simulate x.txt`` had written an MCAP log named x.txt (and x.txt.truth.csv), which batch, report and Foxglove
    do not find as a log; replay, simulate and import refuse such a name before any work (exit 2)."""
    for argv in (["replay", str(SHORT_LOG), "-o", str(tmp_path / "out.txt")], ["simulate", str(tmp_path / "x.txt")],
                 ["import", "csv", str(SHORT_LOG), "-o", str(tmp_path / "y.log")],
                 ["simulate", str(tmp_path / "run.MCAP")]):  # (batch's *.mcap and the truth CSV's name go by case)
        with pytest.raises(SystemExit) as stop:  # argparse's usage error
            main(argv)
        assert stop.value.code == 2, argv
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.endswith("an MCAP log's name ends in .mcap"), err
    assert list(tmp_path.iterdir()) == []


def test_a_real_accelerometer_that_clips_is_named_in_the_warnings(tmp_path: Path) -> None:
    """The real SparkFun Razor recording (a +-2 g accelerometer, shaken by hand: ``fieldroll doctor`` reports its
    clip at +-19.640 m/s^2): the replay's estimator finds the level on x and y, counts the samples at it and says
    so in one warning naming the topic (it had fused them as valid samples without a word)."""
    razor = SAMPLES / "converted_real_imu" / "sparkfun_razor" / "sparkfun_razor.mcap"
    s = replay(str(razor), str(tmp_path / "r.mcap"))
    assert s["counters"]["accel_clipped"] >= 5 and s["counters"]["accel_clipped_windows"] >= 3
    (w,) = [w for w in s["warnings"] if "clipped" in w]
    assert w.startswith("/imu/data_raw: the accelerometer clipped in ") and "x +-19.640, y +-19.640 m/s^2" in w


def test_a_1_hz_camera_that_loses_frames_does_not_carry_a_false_registration(tmp_path: Path) -> None:
    """A reviewer's log: a 1 Hz camera loses the frames at 1-4 s; the frame at 5 s, 5 m from its keyframe, matched
    crop rows as a +2.4 deg roll change and the whole vision output stayed 2.6 deg off (mean 2.56 deg). The attitude
    hints refuse it (``TrackerConfig.max_hint_disagreement_rad``): the chain re-anchors and the vision output meets
    the issue's vision-only goal (mean <= 0.30 deg)."""
    from tools.evaluate import evaluate_log
    from tools.simulator import SimConfig, simulate

    log, out = tmp_path / "c1.mcap", tmp_path / "c1.replay.mcap"
    simulate(SimConfig(duration_s=40.0, seed=3, camera_hz=1.0), log)
    summary = replay(str(log), str(out))
    assert summary["vision_failed"] >= 1
    vision = evaluate_log(str(out))["estimators"]["vision"]
    assert vision["mean_abs_deg"] <= 0.30, vision


def test_frames_without_camera_info_say_so(tmp_path: Path) -> None:
    """The EuRoC bag has camera frames but no CameraInfo: the replay runs IMU-only and says which is missing."""
    euroc = SAMPLES / "euroc_v1_01_easy_first5s" / "bag" / "bag.mcap"
    summary = replay(str(euroc), str(tmp_path / "e.mcap"),
                     remap={"/imu0": "/imu/data_raw", "/cam0/image_raw/compressed": "/camera/image_raw/compressed"})
    assert "48 camera frames but no usable /camera/camera_info (the intrinsics): vision not run" in summary["warnings"]


def test_an_accelerometer_in_g_is_an_error_and_a_gyro_in_deg_s_a_warning(tmp_path: Path) -> None:
    """Some ROS drivers publish g or deg/s. An accelerometer in g made every attitude wrong (a reviewer's copy of a
    simulated log: imu 54 deg mean) while doctor said replayable and replay printed counters only: now replay refuses
    it in one line naming the topic, and doctor says why it is not replayable; a gyro far too fast for a vehicle
    (median 115 deg/s and more) is warned about."""
    from logs import contract as c
    from logs.errors import LogFormatError
    from logs.writer import LogWriter
    from tools.doctor import diagnose

    def log(name: str, gyro_scale: float, accel_scale: float) -> Path:
        p = tmp_path / name
        rng = np.random.default_rng(1)
        with LogWriter(p) as w:
            for k in range(3 * 200):
                g = rng.normal(0.0, 0.05, 3) + np.array([0.0, 0.0, 0.5])  # turning at 0.5 rad/s (29 deg/s)
                w.write_imu(c.TOPIC_IMU, 10**18 + k * 5_000_000, g * gyro_scale,
                            np.array([0.0, 0.3, 9.80665]) * accel_scale)
        return p

    in_g = log("g.mcap", 1.0, 1.0 / 9.80665)
    with pytest.raises(LogFormatError, match=r"topic /imu/data_raw.*median norm 1 m/s\^2.*in g\?"):
        replay(str(in_g), str(tmp_path / "o.mcap"))
    assert not (tmp_path / "o.mcap").exists()
    rep = diagnose(str(in_g))
    assert not rep.replayable and "in g?" in rep.reason
    in_deg = log("d.mcap", math.degrees(1.0), 1.0)
    summary = replay(str(in_deg), str(tmp_path / "d.out.mcap"))
    assert any("angular_velocity: median norm" in w and "in deg/s?" in w for w in summary["warnings"])
    assert "units" in {p.code for p in diagnose(str(in_deg)).problems}
    fine = replay(str(log("ok.mcap", 1.0, 1.0)), str(tmp_path / "ok.out.mcap"))
    assert not any("median norm" in w for w in fine["warnings"])


def _restamped_imu(src: Path, dst: Path, stamp: Any) -> None:
    """``src`` with each IMU sample at ``stamp(t_ns)`` (None: dropped), every other message as it was, written in
    log-time order as a recorder writes."""
    from logs import contract as c
    from logs.reader import LogReader
    from logs.writer import LogWriter

    imu = [r for r in LogReader(str(src)).records([c.TOPIC_IMU])]
    raw = [x for x in LogReader(str(src)).iter_raw() if x[0] != c.TOPIC_IMU]
    new_t = [stamp(r.t_ns) for r in imu]
    merged = sorted([(t, 0, i) for i, t in enumerate(new_t) if t is not None]
                    + [(x[2].log_time, 1, i) for i, x in enumerate(raw)])
    with LogWriter(dst) as w:
        for t, kind, i in merged:
            if kind == 0:
                v = imu[i].value
                w.write_imu(c.TOPIC_IMU, t, v.gyro_rad_s, v.accel_m_s2, log_time_ns=t)
            else:
                topic, _type, msg, sch = raw[i]
                assert sch is not None
                w.write_raw(topic, sch.name, sch.encoding, sch.data, "cdr", msg.data, msg.log_time, msg.publish_time)


def test_an_imu_stamping_its_samples_in_batches_keeps_its_samples(tmp_path: Path) -> None:
    """Many drivers stamp every sample of a FIFO read with the read time. A simulated 20 s log's IMU re-stamped in
    batches of two (t // 10 ms * 10 ms): the estimator dropped every repeated stamp (half the samples) and
    the offline re-levelling found no window (its median sample interval was 0; a reviewer measured vision 0.062 ->
    0.113 deg mean on a 60 s log). Now every sample is used, spread over its batch interval, and the outputs stay
    next to the original log's."""
    from tools.evaluate import evaluate_log
    from tools.simulator import SimConfig, simulate

    src = tmp_path / "src.mcap"
    simulate(SimConfig(duration_s=20.0, seed=0), src)
    batched = tmp_path / "batched.mcap"
    q = 10_000_000
    _restamped_imu(src, batched, lambda t: t // q * q)
    base = replay(str(src), str(tmp_path / "base.out.mcap"))
    got = replay(str(batched), str(tmp_path / "batched.out.mcap"))
    assert got["counters"]["imu_accepted"] >= base["counters"]["imu_accepted"] - 2
    assert any("spread evenly over the interval" in w for w in got["warnings"])
    assert not any("not re-levelled" in w for w in got["warnings"])
    e0 = evaluate_log(str(tmp_path / "base.out.mcap"))["estimators"]
    e1 = evaluate_log(str(tmp_path / "batched.out.mcap"))["estimators"]
    for name in ("vision", "fused", "smoothed"):
        assert abs(e1[name]["mean_abs_deg"] - e0[name]["mean_abs_deg"]) < BATCH_MEAN_TOL_DEG, (name, e0, e1)
    # a 6 s IMU outage in such a log is one gap and a reset, not the batch after it spread over the outage
    gap = tmp_path / "gap.mcap"
    t0 = SimConfig().start_ns
    _restamped_imu(src, gap, lambda t: None if 8e9 <= t - t0 < 14e9 else t // q * q)
    counters = replay(str(gap), str(tmp_path / "gap.out.mcap"))["counters"]
    assert counters["gaps"] == 1 and counters["resets"] == 1, counters


def test_a_camera_running_through_an_imu_gap_keeps_registering(tmp_path: Path) -> None:
    """A reviewer's log: the IMU drops out for 6 s while the camera keeps running. The tracker's hint was the last
    fused state extrapolated with its last rate, and the hint check refused 18 good frames as false registrations
    (vision 0.143 -> 0.469 deg mean). A hint older than a filter gap is not compared."""
    from tools.evaluate import evaluate_log
    from tools.simulator import SimConfig, simulate

    src, cut = tmp_path / "src.mcap", tmp_path / "cut.mcap"
    simulate(SimConfig(duration_s=30.0, seed=1), src)
    t0 = SimConfig().start_ns
    _restamped_imu(src, cut, lambda t: None if 12e9 <= t - t0 < 18e9 else t)
    summary = replay(str(cut), str(tmp_path / "cut.out.mcap"))
    assert summary["vision_failed"] == 0, summary["vision_failed"]
    assert evaluate_log(str(tmp_path / "cut.out.mcap"))["estimators"]["vision"]["mean_abs_deg"] <= 0.30


BATCH_MEAN_TOL_DEG = 0.02  # the re-spaced samples are up to 5 ms off their true times


def test_the_imu_mount_of_a_log_without_tf_static_comes_from_the_configuration(tmp_path: Path) -> None:
    """Many bags have no static transform for the IMU (a reviewer's Husky log: IMU mounted y-up). An IMU yawed by
    90 deg on a vehicle standing at 3 deg roll, 1 deg pitch: without a mount its roll reads the vehicle's pitch; with
    ``imu_mount_rpy_deg`` the vehicle's roll is estimated. A log with the mount in /tf_static keeps the log's."""
    from fusion.conventions import R_world_from_body, quat_xyzw_from_R
    from logs import contract as c
    from logs.writer import LogWriter
    from tools.evaluate import evaluate_log

    roll, pitch = math.radians(3.0), math.radians(1.0)
    R_bi = R_world_from_body(0.0, 0.0, math.radians(90.0))  # base_link <- IMU
    f_imu = R_bi.T @ (R_world_from_body(roll, pitch, 0.0).T @ np.array([0.0, 0.0, 9.80665]))

    def log(name: str, tf: bool) -> Path:
        p = tmp_path / name
        rng = np.random.default_rng(2)
        with LogWriter(p) as w:
            if tf:
                q = quat_xyzw_from_R(R_bi)
                w.write_tf_static(c.TOPIC_TF_STATIC, 10**18, [(c.FRAME_BASE, c.FRAME_IMU, (0.0, 0.0, 0.0), q)])
            for k in range(10 * 200):
                t = 10**18 + k * 5_000_000
                w.write_imu(c.TOPIC_IMU, t, rng.normal(0.0, 1e-3, 3), f_imu + rng.normal(0.0, 0.01, 3))
                if k % 200 == 100:
                    w.write_vector3(c.TOPIC_TRUTH, t, (roll, pitch, 0.0))
        return p

    bare = log("bare.mcap", tf=False)
    mounted = ReplayConfig(imu_mount_rpy_deg=(0.0, 0.0, 90.0))
    for cfg, want_err in ((ReplayConfig(), True), (mounted, False)):
        out = tmp_path / "out.mcap"
        summary = replay(str(bare), str(out), cfg, force=True)
        err = evaluate_log(str(out))["estimators"]["fused"]["mean_abs_deg"]
        assert (err > 1.0 if want_err else err < 0.1), (cfg.imu_mount_rpy_deg, err, summary["warnings"])
        assert any("imu_mount_rpy_deg" in w for w in summary["warnings"]) == want_err
    with_tf = replay(str(log("tf.mcap", tf=True)), str(tmp_path / "tf.out.mcap"),
                     ReplayConfig(imu_mount_rpy_deg=(0.0, 0.0, -90.0)))
    assert any("configuration ignored" in w for w in with_tf["warnings"])
    assert evaluate_log(str(tmp_path / "tf.out.mcap"))["estimators"]["fused"]["mean_abs_deg"] < 0.1


def test_a_wrong_remap_gets_a_hint_naming_the_logs_own_topic(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    """A remap applies to the log's own names: after a wrong --remap /imu0:=/imu/data the hint names /imu0, not
    the renamed /imu/data (following that hint failed again)."""
    euroc = SAMPLES / "euroc_v1_01_easy_first5s" / "bag" / "bag.mcap"
    assert main(["replay", str(euroc), "-o", str(tmp_path / "o.mcap"), "--remap", "/imu0:=/imu/data"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith(
        "the log's sensor_msgs/msg/Imu topic is /imu0 (renamed /imu/data): use --remap /imu0:=/imu/data_raw instead of "
        "--remap /imu0:=/imu/data"), err


def _check_message_indexes(path: Path) -> None:
    """Every chunk's message index entries point at a Message record of that channel and log time."""
    import io as _io
    import struct

    from mcap.data_stream import ReadDataStream
    from mcap.reader import make_reader
    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import get_chunk_data_stream

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
        assert summary is not None and summary.chunk_indexes
        entries = 0
        for ci in summary.chunk_indexes:
            f.seek(ci.chunk_start_offset + 9)
            chunk = Chunk.read(ReadDataStream(_io.BytesIO(f.read(ci.chunk_length - 9))))
            stream, n = get_chunk_data_stream(chunk, validate_crc=True)
            data = stream.read(n)
            for cid, off in ci.message_index_offsets.items():
                f.seek(off)
                opcode, length = struct.unpack("<BQ", f.read(9))
                mi = MessageIndex.read(ReadDataStream(_io.BytesIO(f.read(length))))
                assert opcode == 0x07 and mi.channel_id == cid
                for t, pos in mi.records:
                    op, _ln, ch, _seq, lt = struct.unpack_from("<BQHIQ", data, pos)
                    assert (op, ch, lt) == (0x05, cid, t)
                    entries += 1
        assert entries == summary.statistics.message_count


def test_vision_output_uses_the_relevelled_chain_and_the_filters_do_not() -> None:
    """``relevel_chain`` (default on) re-levels the vision chain against the accelerometer over the whole log for
    the vision output (the paper's chain alone); the causal fused and imu estimates and the smoother over the fused
    filter must not see it."""
    import dataclasses

    on = compute_estimates(str(SHORT_LOG), ReplayConfig())
    off = compute_estimates(str(SHORT_LOG), dataclasses.replace(ReplayConfig(), relevel_chain=False))
    assert on.chain_level is not None and off.chain_level is None
    assert on.vision_series is not None and off.vision_series is None
    assert [s.roll_rad for s in on.fused_states] == [s.roll_rad for s in off.fused_states]
    assert [s.roll_rad for s in on.imu_states] == [s.roll_rad for s in off.imu_states]
    assert np.array_equal(on.smoothed.roll_rad, off.smoothed.roll_rad)
    from fusion.offline import vision_series

    plain = vision_series(off.vision, ReplayConfig().estimator)
    assert len(plain) == len(on.vision_series) > 0
    # the levelling moves the chain by a constant world tilt: a non-zero, bounded change of the vision roll
    d = np.abs(np.asarray(on.vision_series.roll_rad) - np.asarray(plain.roll_rad))
    assert 0.0 < float(d.max()) < math.radians(3.0)


def test_replay_speed_parts_cover_a_replay(tmp_path: Path) -> None:
    """``fieldroll bench replay-speed --parts``: every part is timed (positive CPU time), the vision parts come from
    a replay that ran the tracker, and the scratch output is removed."""
    import shutil

    from tools.bench.replay_speed import replay_parts

    log = tmp_path / "short.mcap"
    shutil.copy(SHORT_LOG, log)
    parts = replay_parts(str(log), repeats=1)
    assert set(parts) == {"read_decode_s", "copy_input_s", "imu_estimators_s", "smoother_s", "write_estimates_s",
                          "replay_s", "image_decode_s", "tracker_s", "rest_s"}
    assert all(math.isfinite(v) for v in parts.values())
    assert all(v > 0.0 for k, v in parts.items() if k != "rest_s")
    assert parts["tracker_s"] < parts["replay_s"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["short.mcap"]


def test_levelling_frames_only_in_keyframe_mode() -> None:
    """The tracker starts during the levelling (its frames fit the gyro bias) only in keyframe mode: the paper mode's
    rolls are not rotations from a keyframe. In keyframe mode the first fused output comes with a fit."""
    import dataclasses

    from vision.config import TrackerConfig

    key = compute_estimates(str(SHORT_LOG), ReplayConfig())
    paper = compute_estimates(str(SHORT_LOG), dataclasses.replace(ReplayConfig(), tracker=TrackerConfig(mode="paper")))
    assert key.counters["vision_levelling"] >= 2 and key.counters["levelling_bias_fits"] == 1
    assert paper.counters["vision_levelling"] == 0 and paper.counters["levelling_bias_fits"] == 0
    assert any(m.reason == "before IMU levelling or camera_info" for m in paper.vision)
