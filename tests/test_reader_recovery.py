"""Recovery from cut and corrupt logs: every complete chunk back, a bad chunk skipped (not the file), clear errors.

Also the writer's side: output under its name only when complete (tmp + rename, checked by killing a writer
subprocess) and chunks closed every second of log time (so a power cut loses about a second).
"""

import os
import signal
import struct
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
from mcap.reader import make_reader

from logs import contract as c
from logs.errors import LogError, LogOpenError
from logs.reader import LogReader
from logs.writer import LogWriter
from tools import faults as F

PROJECT = Path(__file__).resolve().parents[1]
IMU_HZ = 200.0
FLUSH_S = 1.0
# a chunk is closed by the first message at or after FLUSH_S of log time since the previous close
CHUNK_SPAN_MAX_S = FLUSH_S + 1.0 / IMU_HZ + 1e-9


def _read(path, **kw):
    """(records in file order, stats, warning texts)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rd = LogReader(path, **kw)
        recs = list(rd.records(sensor_order=False))
    return recs, rd.stats, [str(w.message) for w in caught]


def _key(r):
    return (r.topic, r.log_time_ns, r.t_ns)


@pytest.fixture(scope="module")
def log5(tmp_path_factory):
    """A 5 s contract log (IMU 200 Hz, camera 5 Hz): 5-6 zstd chunks closed by the flush interval."""
    p = tmp_path_factory.mktemp("rec") / "log5.mcap"
    F.small_log(p, duration_s=5.0, imu_hz=IMU_HZ, camera_hz=5.0)
    return p


def _chunks(path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary().chunk_indexes


def _chunk_keys(path, tmp_path, index):
    """Keys of the messages in chunk ``index``: file cut after it minus file cut before it."""
    data = Path(path).read_bytes()
    chunks = F.chunk_offsets(path)
    out = set()
    for sign, end in ((1, chunks[index][0] + chunks[index][1]), (-1, chunks[index][0])):
        p = tmp_path / f"part{sign}.mcap"
        p.write_bytes(data[:end])
        keys = {_key(r) for r in _read(p)[0]}
        out = out | keys if sign == 1 else out - keys
    return out


def test_chunks_close_every_second_of_log_time(log5):
    chunks = _chunks(log5)
    assert len(chunks) >= 5
    for ch in chunks:
        assert (ch.message_end_time - ch.message_start_time) / 1e9 <= CHUNK_SPAN_MAX_S


@pytest.mark.parametrize("fraction", [0.05, 0.3, 0.5, 0.77, 0.95, 0.999])
def test_truncated_file_gives_every_complete_chunk(log5, tmp_path, fraction):
    full, _, _ = _read(log5)
    cut = tmp_path / "cut.mcap"
    n_bytes = F.truncate(log5, cut, fraction)
    recs, st, warns = _read(cut)
    assert st.truncated and not st.complete
    assert any("truncated" in w and str(cut) in w for w in warns)
    # exactly the chunks that end before the cut come back, in order, unchanged
    complete = [ch for ch in _chunks(log5) if ch.chunk_start_offset + ch.chunk_length <= n_bytes]
    assert st.chunks_ok == len(complete)
    assert [_key(r) for r in recs] == [_key(r) for r in full[: len(recs)]]
    if complete:
        assert recs[-1].log_time_ns == complete[-1].message_end_time
    # what is lost is the chunk being written at the cut: at most about one second of log time
    lost_s = (full[-1].log_time_ns - (recs[-1].log_time_ns if recs else full[0].log_time_ns)) / 1e9
    cut_chunks = [ch for ch in _chunks(log5) if ch.chunk_start_offset + ch.chunk_length > n_bytes]
    if len(cut_chunks) == 1:  # cut inside the last chunk
        assert lost_s <= CHUNK_SPAN_MAX_S
    assert st.bytes_lost <= os.path.getsize(cut)


@pytest.mark.parametrize("cut_bytes", [1, 8])
def test_a_file_cut_inside_its_end_marker_is_read_whole_and_said(log5, tmp_path, cut_bytes):
    """Cut by 1-8 bytes (the end magic only, the footer intact): every record is read, and a warning says the file
    does not end as written (the audit: no warning before)."""
    full, _, _ = _read(log5)
    cut = tmp_path / "cut.mcap"
    data = log5.read_bytes()
    cut.write_bytes(data[:-cut_bytes])
    recs, st, warns = _read(cut)
    assert [_key(r) for r in recs] == [_key(r) for r in full] and st.complete
    assert sum("does not end with the MCAP end marker" in w for w in warns) == 1, warns
    _, _, warns_ok = _read(log5)
    assert not any("end marker" in w for w in warns_ok)


def test_truncated_at_every_chunk_boundary_loses_exactly_that_chunk(log5, tmp_path):
    data = log5.read_bytes()
    prev = 0
    for ch in _chunks(log5):
        end = ch.chunk_start_offset + ch.chunk_length
        a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
        a.write_bytes(data[:end])
        b.write_bytes(data[: end - 1])
        got_a = len(_read(a)[0])
        got_b = len(_read(b)[0])
        assert got_b == prev < got_a
        prev = got_a


def test_corrupt_zstd_chunk_is_skipped_not_the_file(log5, tmp_path):
    full, _, _ = _read(log5)
    bad = tmp_path / "bad.mcap"
    F.corrupt_chunk(log5, bad, 2, seed=1)
    recs, st, warns = _read(bad)
    ch = _chunks(log5)[2]
    lost = _chunk_keys(log5, tmp_path, 2)
    assert st.chunks_bad == 1 and st.chunks_ok == len(_chunks(log5)) - 1 and st.complete
    assert [_key(r) for r in recs] == [_key(r) for r in full if _key(r) not in lost]
    assert any("chunk at byte" in w and "skipped" in w for w in warns)
    assert st.lost_ranges_ns == [(ch.message_start_time, ch.message_end_time)]


def test_crc_error_in_uncompressed_chunk_is_detected_and_skipped(tmp_path):
    src = tmp_path / "plain.mcap"
    with LogWriter(src, compression="none") as w:
        for i in range(600):
            t = 1_000_000_000 + i * 5_000_000
            w.write_imu(c.TOPIC_IMU, t, [0.0, 0.0, 0.01 * i], [0.0, 0.0, 9.81])
    bad = tmp_path / "bad.mcap"
    F.corrupt_chunk(src, bad, 1, seed=3)
    recs, st, warns = _read(bad)
    assert st.chunks_bad == 1 and st.chunks_ok == len(F.chunk_offsets(src)) - 1
    assert any("CRC" in w or "crc" in w for w in warns)
    assert 0 < len(recs) < 600


def test_losing_the_chunk_that_defined_the_channels_keeps_the_rest(log5, tmp_path):
    """Channels/schemas are defined in the first chunk; the summary section still has them."""
    full, _, _ = _read(log5)
    bad = tmp_path / "bad0.mcap"
    F.corrupt_chunk(log5, bad, 0, seed=2)
    recs, st, _ = _read(bad)
    assert st.summary_ok and st.chunks_bad == 1
    assert len(recs) > 0.6 * len(full)
    assert {r.topic for r in recs} >= {c.TOPIC_IMU, c.TOPIC_IMAGE_COMPRESSED}


def test_corrupt_record_header_resyncs_at_the_next_chunk_even_without_summary(log5, tmp_path):
    data = bytearray(log5.read_bytes())
    chunks = F.chunk_offsets(log5)
    off = chunks[2][0]
    data[off] = 0x33  # unknown opcode
    data[off + 1: off + 9] = struct.pack("<Q", 1 << 40)
    cut = bytes(data[: chunks[-1][0] + chunks[-1][1]])  # also drop the summary and footer
    p = tmp_path / "resync.mcap"
    p.write_bytes(cut)
    recs, st, warns = _read(p)
    assert not st.summary_ok and st.resyncs == 1
    assert st.chunks_ok == len(chunks) - 1
    assert any(f"next valid chunk at byte {chunks[3][0]}" in w for w in warns)
    full, _, _ = _read(log5)
    assert {_key(r) for r in recs} < {_key(r) for r in full}


def test_random_bytes_never_give_invented_messages(log5, tmp_path):
    full = {(_key(r)) for r in _read(log5)[0]}
    for seed in range(4):
        p = tmp_path / f"rand{seed}.mcap"
        F.random_bytes(log5, p, 30, seed=seed)
        recs, st, _ = _read(p)
        # chunks carry CRCs: what comes back is original, the rest is counted as lost
        assert {_key(r) for r in recs} <= full
        assert st.chunks_ok + st.chunks_bad + st.resyncs >= 1


def test_empty_and_foreign_files_raise_one_line_errors_naming_the_file(tmp_path):
    cases = {
        "empty.mcap": b"",
        "text.mcap": b"hello, not a log\n",
        "png.mcap": b"\x89PNG\r\n\x1a\n" + bytes(100),
    }
    for name, content in cases.items():
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(LogOpenError) as ei:
            LogReader(p)
        msg = str(ei.value)
        assert name in msg and "\n" not in msg
    with pytest.raises(LogOpenError, match="directory"):
        LogReader(tmp_path)
    with pytest.raises(LogError, match="nope.mcap"):
        LogReader(tmp_path / "nope.mcap")


def test_magic_only_file_is_truncated_with_nothing_in_it(tmp_path):
    p = tmp_path / "magic.mcap"
    p.write_bytes(b"\x89MCAP0\r\n")
    recs, st, warns = _read(p)
    assert recs == [] and st.truncated and any("truncated" in w for w in warns)


_SLOW_WRITER = """
import sys, time
from logs import contract as c
from logs.writer import LogWriter
with LogWriter(sys.argv[1]) as w:
    for i in range(100000):
        t = 1_000_000_000 + i * 5_000_000
        w.write_imu(c.TOPIC_IMU, t, [0.0, 0.0, 0.0], [0.0, 0.0, 9.81])
        if i == 1000:
            print("flushed", flush=True)  # past 5 s of log time: several chunks are on disk
        if i > 1000:
            time.sleep(0.001)
"""


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT])
def test_interrupted_writer_leaves_no_file_under_the_output_name(tmp_path, sig):
    out = tmp_path / "out.mcap"
    # the child's SIGINT back to its default: a test run started in the background by a shell without job control
    # inherits SIGINT ignored, and Python then installs no KeyboardInterrupt handler
    proc = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(out)], cwd=PROJECT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        assert proc.stdout.readline().strip() == "flushed"
        time.sleep(0.05)
        proc.send_signal(sig)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert not out.exists()
    tmps = list(tmp_path.glob("out.mcap.tmp-*"))
    if sig == signal.SIGINT:
        # Ctrl-C: the with-block exits with KeyboardInterrupt and removes its temporary file
        assert proc.returncode != 0 and tmps == []
    else:
        # kill -9: the temporary file stays, and it is a readable log cut at a chunk boundary
        assert len(tmps) == 1
        recs, st, _ = _read(tmps[0])
        assert st.truncated and st.chunks_ok >= 5 and len(recs) >= 1000


def test_reader_stats_reset_between_passes(log5):
    rd = LogReader(log5)
    a = sum(1 for _ in rd.records())
    b = sum(1 for _ in rd.records())
    assert a == b == rd.stats.messages


def test_fast_decoding_equals_mcap_ros2_on_real_files(data_dir, monkeypatch):
    """The struct-based decoders (Imu, Odometry, CompressedImage) give exactly mcap_ros2's typed values."""
    import numpy as np

    import logs.reader as R

    names = ["sparkfun_razor.mcap", "bag.mcap", "robot_localization_test1.mcap"]
    seen: dict[str, int] = {}
    for name in names:
        f = next((data_dir / "mcap_samples").rglob(name))
        fast = list(LogReader(f).records())
        with monkeypatch.context() as m:
            m.setattr(R, "_FAST_DECODERS", {})
            slow = list(LogReader(f).records())
        assert len(fast) == len(slow)
        for a, b in zip(fast, slow, strict=True):
            assert a.t_ns == b.t_ns and a.topic == b.topic and a.type_name == b.type_name
            if b.type_name == c.TYPE_IMU:
                assert np.array_equal(a.value.gyro_rad_s, b.value.gyro_rad_s)
                assert np.array_equal(a.value.accel_m_s2, b.value.accel_m_s2)
            elif b.type_name in (c.TYPE_ODOMETRY, c.TYPE_COMPRESSED_IMAGE):
                assert a.value == b.value
            seen[b.type_name] = seen.get(b.type_name, 0) + 1
    assert seen[c.TYPE_IMU] > 900 and seen[c.TYPE_ODOMETRY] > 1000 and seen[c.TYPE_COMPRESSED_IMAGE] >= 40


def test_imu_tuples_carry_the_imu_samples_values(data_dir, monkeypatch):
    """records(imu_tuples=True): the same IMU values as plain float tuples, on the fast path and off it."""
    import numpy as np

    import logs.reader as R

    f = next((data_dir / "mcap_samples").rglob("robot_localization_test1.mcap"))
    ref = [r for r in LogReader(f).records() if r.type_name == c.TYPE_IMU]
    for fast in (True, False):
        with monkeypatch.context() as m:
            if not fast:
                m.setattr(R, "_FAST_DECODERS", {})
            got = [r for r in LogReader(f).records(imu_tuples=True) if r.type_name == c.TYPE_IMU]
        assert len(got) == len(ref) > 1000
        for a, b in zip(got, ref, strict=True):
            assert isinstance(a.value, R.ImuTuple) and a.t_ns == b.t_ns == a.value.t_ns
            assert np.array(a.value.gyro_rad_s).tobytes() == b.value.gyro_rad_s.tobytes()
            assert np.array(a.value.accel_m_s2).tobytes() == b.value.accel_m_s2.tobytes()


def test_fast_decoders_reject_what_they_cannot_read():
    """Big-endian or cut bytes give None (the generic decoder then reads or rejects the message)."""
    import logs.reader as R

    for dec in R._FAST_DECODERS.values():
        assert dec(b"") is None
        assert dec(b"\x00\x00\x00\x00" + bytes(40)) is None  # big-endian encapsulation
        assert dec(b"\x00\x01\x00\x00" + b"\x01\x00\x00\x00\x00\x00\x00\x00\x05\x00\x00\x00ab") is None


def test_chunk_records_equal_mcap_breakup_chunk(data_dir):
    """logs.reader's chunk parser returns the same records as mcap's breakup_chunk."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader, breakup_chunk

    import logs.reader as R

    for name in ["bag.mcap", "robot_localization_test1.mcap"]:
        f = next((data_dir / "mcap_samples").rglob(name))
        with open(f, "rb") as fh:
            chunks = [r for r in StreamReader(fh, skip_magic=False, emit_chunks=True).records if isinstance(r, Chunk)]
        assert chunks
        for ch in chunks:
            assert R._chunk_records(ch) == breakup_chunk(ch, validate_crc=True)
