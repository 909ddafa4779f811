"""The field-log contract: reading what other tools wrote, writing what they can read, and recovering cut files."""

import math
import warnings
from pathlib import Path

import numpy as np
import pytest

from fusion.types import ImuSample
from logs import contract as c
from logs.errors import LogOpenError, LogWriteError
from logs.reader import LogReader, LogWarning, parse_remap, read_metadata, topic_summary
from logs.samples import CameraInfo, ImageFrame, Transform, Vector3Sample
from logs.writer import LogWriter

# Message counts of the real files, from ../shared/data/mcap_samples/README.txt
EXPECTED_COUNTS = {
    "rosbag2_test_resources/talker/talker.mcap": 20,
    "rosbag2_test_resources/cdr_test/cdr_test_0.mcap": 7,
    "rosbag2_test_resources/multiple_files/multiple_files_0.mcap": 1324,
    "rosbag2_test_resources/multiple_files/multiple_files_2.mcap": 529,
    "rosbag2_test_resources/test_bag_for_seek/test_bag_for_seek_0.mcap": 5,
    "converted_real_imu/robot_localization_test1/robot_localization_test1.mcap": 16806,
}


def test_every_sample_file_is_read(data_dir):
    files = sorted((data_dir / "mcap_samples").rglob("*.mcap"))
    assert len(files) >= 10
    for f in files:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LogWarning)
            rd = LogReader(f)
            n = sum(1 for _ in rd.records())
        assert rd.stats.complete and not rd.stats.truncated, f
        rel = str(f.relative_to(data_dir / "mcap_samples"))
        if rel in EXPECTED_COUNTS:
            assert n == EXPECTED_COUNTS[rel], rel


def test_undecodable_channel_is_skipped_with_warning(data_dir):
    f = next((data_dir / "mcap_samples").rglob("bag_with_topics_and_service_events.mcap"))
    with pytest.warns(LogWarning, match="cannot decode"):
        rd = LogReader(f)
        recs = list(rd.records())
    assert "/test_service1/_service_event" in rd.stats.undecodable
    assert {r.topic for r in recs} >= {"/test_topic1", "/test_topic2"}


def test_euroc_bag_with_remap_gives_contract_samples(data_dir):
    f = data_dir / "mcap_samples/euroc_v1_01_easy_first5s/bag/bag.mcap"
    remap = parse_remap(["/imu0:=/imu/data_raw", "/cam0/image_raw/compressed:=/camera/image_raw/compressed"])
    recs = list(LogReader(f, remap=remap).records([c.TOPIC_IMU, c.TOPIC_IMAGE_COMPRESSED]))
    imu = [r.value for r in recs if r.topic == c.TOPIC_IMU]
    img = [r.value for r in recs if r.topic == c.TOPIC_IMAGE_COMPRESSED]
    assert len(imu) == 941 and len(img) == 48
    assert isinstance(imu[0], ImuSample) and isinstance(img[0], ImageFrame)
    # EuRoC's IMU x axis points up: at the start |a_x| carries most of gravity
    assert 8.0 < abs(imu[0].accel_m_s2[0]) < 10.5
    stamps = [r.t_ns for r in recs]
    assert stamps == sorted(stamps), "records must come in sensor-time order"


def test_time_window_and_topic_filter(data_dir):
    f = data_dir / "mcap_samples/euroc_v1_01_easy_first5s/bag/bag.mcap"
    all_imu = list(LogReader(f).records(["/imu0"]))
    t0 = all_imu[0].t_ns
    win = list(LogReader(f).records(["/imu0"], start_ns=t0 + 1_000_000_000, end_ns=t0 + 2_000_000_000))
    assert 195 <= len(win) <= 205  # 200 Hz for one second
    assert all(t0 + 1e9 <= r.t_ns < t0 + 2e9 for r in win)


def _write_sample_log(path: Path, seconds: float = 3.0) -> None:
    with LogWriter(path, force=True) as w:
        w.write_tf_static(c.TOPIC_TF_STATIC, 0, [(c.FRAME_BASE, c.FRAME_IMU, [0, 0, 1.2], [0, 0, 0, 1])])
        w.write_camera_info(c.TOPIC_CAMERA_INFO, 0, 640, 480, np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1]]))
        n = int(seconds * 200)
        for i in range(n):
            t = 1_000_000_000 + i * 5_000_000
            w.write_imu(c.TOPIC_IMU, t, [0.01 * i, 0, 0], [0, 0, 9.81], log_time_ns=t + 1_000_000)
            if i % 40 == 0:
                w.write_compressed_image(c.TOPIC_IMAGE_COMPRESSED, t, b"\xff\xd8fake", "jpeg",
                                         log_time_ns=t + 50_000_000)
                w.write_vector3(c.TOPIC_TRUTH, t, [0.01, math.nan, 0.0])
        w.add_metadata("fieldroll.test", {"seconds": str(seconds)})


def test_round_trip_every_contract_type(tmp_path):
    p = tmp_path / "rt.mcap"
    _write_sample_log(p)
    rd = LogReader(p)
    recs = list(rd.records())
    kinds = {type(r.value) for r in recs}
    assert {ImuSample, ImageFrame, CameraInfo, Vector3Sample, list} <= kinds
    imu = [r.value for r in recs if r.topic == c.TOPIC_IMU]
    assert len(imu) == 600
    np.testing.assert_allclose(imu[10].gyro_rad_s, [0.1, 0, 0])
    truth = [r.value for r in recs if r.topic == c.TOPIC_TRUTH]
    assert truth[0].x == pytest.approx(0.01) and math.isnan(truth[0].y)
    tf = next(r.value for r in recs if r.topic == c.TOPIC_TF_STATIC)
    assert isinstance(tf[0], Transform) and tf[0].child == c.FRAME_IMU
    assert read_metadata(p)["fieldroll.test"] == {"seconds": "3.0"}
    summary = topic_summary(p)
    assert summary[c.TOPIC_IMU] == (c.TYPE_IMU, 600)
    # images arrive 50 ms after capture in log time but come out in capture-time order
    stamps = [r.t_ns for r in recs if r.t_ns > 0]
    assert stamps == sorted(stamps)


def test_schemas_are_full_ros2msg_names(tmp_path):
    p = tmp_path / "s.mcap"
    _write_sample_log(p, 0.5)
    types = set(topic_summary(p)[t][0] for t in topic_summary(p))
    assert all(t.count("/") == 2 and "/msg/" in t for t in types)
    for t in c.known_types():
        text = c.msgdef(t)
        assert "MSG: " in text or t.startswith("std_msgs")


def test_truncated_file_recovers_complete_chunks(tmp_path):
    p = tmp_path / "full.mcap"
    _write_sample_log(p, seconds=5.0)
    full = sum(1 for r in LogReader(p).records([c.TOPIC_IMU]))
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with pytest.warns(LogWarning, match="truncated"):
        rd = LogReader(cut)
        got = sum(1 for _ in rd.records([c.TOPIC_IMU]))
    assert rd.stats.truncated and not rd.stats.complete
    # chunks are flushed every second of log time: a cut loses at most about a second (+ the cut chunk)
    assert got >= full * 0.6 - 2 * 200, (got, full)
    assert got < full


def test_writer_refuses_to_overwrite_and_is_atomic(tmp_path):
    p = tmp_path / "o.mcap"
    _write_sample_log(p, 0.2)
    with pytest.raises(LogWriteError, match="exists"):
        LogWriter(p)
    before = p.read_bytes()
    with pytest.raises(RuntimeError):
        with LogWriter(p, force=True) as w:
            w.write_imu(c.TOPIC_IMU, 0, [0, 0, 0], [0, 0, 9.81])
            raise RuntimeError("interrupted")
    assert p.read_bytes() == before, "a failed write must not touch the existing output"
    assert not list(tmp_path.glob("*.tmp-*"))


def test_open_errors_name_the_file(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogOpenError, match="empty.mcap.*empty"):
        LogReader(empty)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    with pytest.raises(LogOpenError, match="junk.mcap.*not an MCAP"):
        LogReader(junk)
    with pytest.raises(LogOpenError, match="missing.mcap"):
        LogReader(tmp_path / "missing.mcap")


def _write_mixed_log(path: Path, *, fast: bool) -> None:
    """Typed, dict-encoded and raw messages interleaved over several small chunks (seeded values)."""
    rng = np.random.default_rng(7)
    with LogWriter(path, chunk_bytes=4096) as w:
        if not fast:
            w._fast = None  # the public mcap add_message path
        else:
            assert w._fast is not None, "the fast message path did not attach to this mcap version"
        w.write_tf_static(c.InputTopics().tf_static, 0, [("base_link", "imu_link", (0.1, 0, 0.2), (0, 0, 0, 1))])
        for k in range(400):
            t = 1_000_000_000 + k * 5_000_000 + (3_000_000 if k % 7 == 3 else 0)  # some out-of-order log times
            w.write_imu("/imu/data_raw", t, rng.normal(size=3), rng.normal(size=3))
            if k % 10 == 0:
                w.write_vector3("/truth/attitude", t, rng.normal(size=3))
                blob = bytes(rng.integers(0, 255, k % 50, dtype=np.uint8))
                if fast:  # the copy loop's path: channel resolved once
                    w.write_channel("/raw/blob", w.channel_id("/raw/blob", "", "", b"", "cdr"), blob, t, t)
                else:
                    w.write_raw("/raw/blob", "", "", b"", "cdr", blob, t, t)
            if k % 50 == 0:
                w.write_diagnostics("/diag", t, "x", 0, "ok", {"k": k})
                w.write_float64("/f", t, float(k))


def test_fast_message_path_writes_the_same_bytes_as_mcap(tmp_path):
    """LogWriter's direct chunk appends (_FastMessages, write_channel) give exactly mcap's add_message output."""
    a, b = tmp_path / "fast.mcap", tmp_path / "slow.mcap"
    _write_mixed_log(a, fast=True)
    _write_mixed_log(b, fast=False)
    assert a.read_bytes() == b.read_bytes()
    rd = LogReader(a)
    assert sum(1 for _ in rd.iter_raw()) == rd.stats.summary_messages == 1 + 400 + 2 * 40 + 2 * 8


def test_an_output_that_is_a_folder_or_the_input_is_refused_before_any_work(tmp_path) -> None:
    """The robustness audit: ``-o`` naming a folder left a full-size OUT.tmp-PID after the rename failed."""
    from logs.errors import LogWriteError
    from logs.writer import LogWriter, check_output_path

    folder = tmp_path / "outd"
    folder.mkdir()
    with pytest.raises(LogWriteError, match="outd: output is a folder"):
        LogWriter(folder, force=True)
    log = tmp_path / "in.mcap"
    log.write_bytes(b"x")
    link = tmp_path / "link.mcap"
    link.symlink_to(log)
    with pytest.raises(LogWriteError, match="output would overwrite the input"):
        check_output_path(link, force=True, inputs=(log,))
    check_output_path(tmp_path / "new.mcap", force=False, inputs=(log,))  # a new name passes
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.mcap", "link.mcap", "outd"]
