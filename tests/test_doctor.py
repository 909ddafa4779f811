"""``fieldroll doctor`` on every real MCAP sample and on simulated logs with each injected fault."""

import json
import math

import pytest

from logs import contract as c
from logs.writer import LogWriter
from tools import faults as F
from tools.cli import main
from tools.doctor import DoctorConfig, diagnose

IMU_RATE_TOL_HZ = 0.5

# real files that meet the IMU contract without remapping (and so are replayable as they are)
REPLAYABLE_AS_IS = {"phidgets_imu_upside_down.mcap", "sparkfun_razor.mcap"}


def _codes(rep, severity=None):
    return {p.code for p in rep.problems if severity is None or p.severity == severity}


def _run_json(capsys, *argv):
    rc = main(["doctor", *argv, "--json"])
    out = capsys.readouterr().out
    return rc, json.loads(out)  # exactly one JSON object on stdout


def test_every_real_sample_file(data_dir, capsys):
    files = sorted((data_dir / "mcap_samples").rglob("*.mcap"))
    assert len(files) >= 12
    for f in files:
        rc, rep = _run_json(capsys, str(f))
        assert rep["path"] == str(f)
        assert rep["complete"] and not rep["truncated"] and rep["chunks_bad"] == 0, f
        assert rep["messages_read"] == rep["messages_expected"], f  # the summary's count, all read
        if f.name in REPLAYABLE_AS_IS:
            assert rc == 0 and rep["replayable"], (f, rep["reason"])
        else:
            assert rc == 1 and not rep["replayable"]
            assert c.TOPIC_IMU in rep["reason"] and "--remap" in rep["reason"]
        for p in rep["problems"]:
            assert "\n" not in p["line"]


def test_real_files_problems_are_found(data_dir):
    ms = data_dir / "mcap_samples"
    # the Razor's accelerometer clips at 2 g (19.64 m/s^2): saturated samples
    razor = diagnose(str(next(ms.rglob("sparkfun_razor.mcap"))))
    imu = {t.topic: t for t in razor.topics}[c.TOPIC_IMU]
    assert imu.saturated >= 10 and "saturated" in _codes(razor)
    assert any("19.640" in p.message for p in razor.problems if p.code == "saturated")
    # rosbag2's service-event channels cannot be decoded by mcap_ros2: reported, not fatal to the others
    svc = diagnose(str(next(ms.rglob("bag_with_topics_and_service_events.mcap"))))
    assert "undecodable_channel" in _codes(svc)
    assert {t.topic: t.count for t in svc.topics}["/test_topic1"] == 1
    # the AR.Drone recording has real one-second drop-outs
    drone = diagnose(str(next(ms.rglob("ardrone_imu.mcap"))), remap={"/ardrone/imu": c.TOPIC_IMU})
    t = {t.topic: t for t in drone.topics}[c.TOPIC_IMU]
    assert drone.replayable and t.gaps > 0 and 0.9 < t.max_gap_s < 1.1
    assert abs(t.rate_hz - 50.0) < IMU_RATE_TOL_HZ


def test_euroc_bag_remapped_is_replayable_with_camera(data_dir):
    bag = next((data_dir / "mcap_samples").rglob("bag.mcap"))
    rep = diagnose(str(bag), remap={"/imu0": c.TOPIC_IMU, "/cam0/image_raw/compressed": c.TOPIC_IMAGE_COMPRESSED})
    topics = {t.topic: t for t in rep.topics}
    assert rep.replayable
    assert abs(topics[c.TOPIC_IMU].rate_hz - 200.0) < IMU_RATE_TOL_HZ
    assert topics[c.TOPIC_IMAGE_COMPRESSED].count == 48 and topics[c.TOPIC_IMAGE_COMPRESSED].bad_frames == 0
    assert {"no_camera_info", "no_tf_static"} <= _codes(rep, "warning")


def test_euroc_bag_as_recorded_gets_the_remaps_that_replay_it(data_dir):
    """The EuRoC bag keeps its own topic names (/imu0, /cam0/image_raw/compressed): doctor names the exact
    --remap for the IMU (as replay does) and for the camera, and after a wrong IMU remap names the log's topic."""
    bag = next((data_dir / "mcap_samples").rglob("bag.mcap"))
    rep = diagnose(str(bag))
    assert not rep.replayable and rep.reason.endswith("use --remap /imu0:=/imu/data_raw"), rep.reason
    cam = [p.message for p in rep.problems if p.code == "no_camera"]
    assert cam and cam[0].endswith("use --remap /cam0/image_raw/compressed:=/camera/image_raw/compressed"), cam
    wrong = diagnose(str(bag), remap={"/imu0": "/imu/data"})
    assert wrong.reason.endswith("use --remap /imu0:=/imu/data_raw instead of --remap /imu0:=/imu/data"), wrong.reason


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    p = tmp_path_factory.mktemp("doc") / "clean.mcap"
    F.small_log(p, duration_s=10.0)
    return p


def test_clean_simulated_log_has_no_problems(clean, capsys):
    rc, rep = _run_json(capsys, str(clean))
    assert rc == 0 and rep["replayable"] and rep["problems"] == []
    assert abs(rep["topics"][c.TOPIC_IMU]["rate_hz"] - 200.0) < IMU_RATE_TOL_HZ
    assert rep["topics"][c.TOPIC_IMAGE_COMPRESSED]["count"] == 50


FAULTS = {
    "nan": ([F.nan_imu(300)], "nonfinite", c.TOPIC_IMU),
    "clock_step": ([F.clock_step(4.0, -2.0)], "backwards", c.TOPIC_IMU),
    "imu_gap": ([F.imu_gap(5.0, 3.0)], "gap", c.TOPIC_IMU),
    "black": ([F.black_frames(2.0, 3.0)], "bad_frames", c.TOPIC_IMAGE_COMPRESSED),
    "garbage": ([F.garbage_frames(2.0, 3.0)], "bad_frames", c.TOPIC_IMAGE_COMPRESSED),
    "no_camera": ([F.no_camera()], "no_camera", None),
    "duplicate": ([F.duplicate(50)], "duplicate", c.TOPIC_IMU),
}


@pytest.mark.parametrize("name", sorted(FAULTS))
def test_each_message_fault_is_reported_and_log_stays_replayable(clean, tmp_path, name):
    faults, code, topic = FAULTS[name]
    bad = tmp_path / f"{name}.mcap"
    F.rewrite(clean, bad, faults)
    rep = diagnose(str(bad))
    assert rep.replayable, rep.reason
    hits = [p for p in rep.problems if p.code == code]
    assert hits and all(p.severity == "warning" for p in hits)
    assert topic is None or topic in {p.topic for p in hits}
    assert all(p.code != code for p in diagnose(str(clean)).problems)
    t = {t.topic: t for t in rep.topics}
    if name == "nan":
        assert t[c.TOPIC_IMU].nonfinite == 2000 // 300
    if name == "imu_gap":
        assert t[c.TOPIC_IMU].gaps == 1 and abs(t[c.TOPIC_IMU].max_gap_s - 3.0) < 0.01
    if name == "clock_step":
        assert abs(t[c.TOPIC_IMU].max_backwards_s - (2.0 - 1 / 200)) < 1e-6
    if name in ("black", "garbage"):
        assert t[c.TOPIC_IMAGE_COMPRESSED].bad_frames == 15  # 3 s at 5 Hz


def test_mostly_nan_imu_is_not_replayable(clean, tmp_path):
    bad = tmp_path / "allnan.mcap"
    F.rewrite(clean, bad, [F.nan_imu(1)])
    rep = diagnose(str(bad))
    assert not rep.replayable and "NaN/Inf" in rep.reason


@pytest.mark.parametrize("fraction", [0.2, 0.6, 0.97])
def test_truncated_log_is_replayable_with_a_warning(clean, tmp_path, capsys, fraction):
    cut = tmp_path / "cut.mcap"
    F.truncate(clean, cut, fraction)
    rc, rep = _run_json(capsys, str(cut))
    assert rc == 0 and rep["truncated"] and rep["bytes_lost"] > 0
    assert any(p["code"] == "truncated" for p in rep["problems"])


def test_a_log_cut_before_its_first_chunk_says_so(data_dir, tmp_path, capsys):
    """Nothing recoverable (the first 30 kB of a real recording, inside its first chunk): the headline reason is the
    cut, not a missing IMU topic with a remap hint."""
    src = next((data_dir / "mcap_samples").rglob("phidgets_imu_upside_down.mcap"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[:30000])
    rc, rep = _run_json(capsys, str(cut))
    assert rc == 1 and rep["truncated"]
    assert rep["reason"] == "/imu/data_raw: no message recovered: the file is cut before its first complete chunk"


def test_corrupt_chunk_is_reported(clean, tmp_path):
    bad = tmp_path / "crc.mcap"
    F.corrupt_chunk(clean, bad, 3)
    rep = diagnose(str(bad))
    assert rep.replayable and rep.chunks_bad == 1 and "bad_chunk" in _codes(rep)
    assert "missing_messages" in _codes(rep)  # the summary promised more than was read


def test_empty_and_foreign_files_exit_1_with_one_line(tmp_path, capsys):
    e = tmp_path / "empty.mcap"
    F.empty(e)
    assert main(["doctor", str(e)]) == 1
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert cap.out == "" and len(err) == 1 and "empty.mcap" in err[0] and "empty file" in err[0]
    rc, rep = _run_json(capsys, str(tmp_path / "missing.mcap"))
    assert rc == 1 and "no such file" in rep["reason"]


def test_missing_camera_info_and_tf_static(tmp_path):
    p = tmp_path / "bare.mcap"
    with LogWriter(p) as w:
        for i in range(400):
            t = 10**9 + i * 5_000_000
            w.write_imu(c.TOPIC_IMU, t, [0, 0, 0], [0, 0, 9.81])
            if i % 40 == 0:
                w.write_compressed_image(c.TOPIC_IMAGE_COMPRESSED, t, b"\xff\xd8garbage", "jpeg")
    rep = diagnose(str(p))
    assert rep.replayable
    assert {"no_camera_info", "no_tf_static", "bad_frames"} <= _codes(rep, "warning")


def test_our_output_with_nan_estimates_is_an_error(tmp_path):
    p = tmp_path / "out.mcap"
    with LogWriter(p) as w:
        for i in range(100):
            t = 10**9 + i * 20_000_000
            w.write_imu(c.TOPIC_IMU, t, [0, 0, 0], [0, 0, 9.81])
            w.write_vector3("/fieldroll/fused/rpy", t, (math.nan if i == 50 else 0.01, 0.0, 0.0))
    rep = diagnose(str(p))
    assert rep.is_output and not rep.replayable
    assert "/fieldroll/fused/rpy" in rep.reason and "NaN" in rep.reason
    said = [p.message for p in rep.problems if p.code == "replay_output"]
    assert said and said[0].startswith("a fieldroll replay output (100 messages on /fieldroll/* topics)"), said


def test_saturation_threshold_from_config(clean):
    rep = diagnose(str(clean), config=DoctorConfig(accel_range_m_s2=9.0))
    assert {t.topic: t for t in rep.topics}[c.TOPIC_IMU].saturated > 1000


def test_lost_first_chunk_with_the_static_transforms_is_reported(clean, tmp_path):
    """The one-off /tf_static and camera_info live in the first chunk; without the camera transform replay
    cannot run vision and runs IMU-only, so the doctor says replayable with a warning naming the topic."""
    bad = tmp_path / "chunk0.mcap"
    F.corrupt_chunk(clean, bad, 0)
    rep = diagnose(str(bad))
    assert rep.replayable, rep.reason
    assert {"bad_chunk", "no_tf_static", "no_camera_tf"} <= _codes(rep, "warning")
    assert any(p.code == "no_camera_tf" and p.topic == c.TOPIC_TF_STATIC for p in rep.problems)
