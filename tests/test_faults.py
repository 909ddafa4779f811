"""The fault-injection suite: the estimator and replay under every fault of issue 8.

* Property test (hypothesis) of :class:`fusion.estimator.Estimator`: any sequence of finite and non-finite
  IMU samples, stamps (repeated, backwards, gaps, resets) and vision measurements leaves the output finite
  and every stored covariance symmetric positive definite.
* Replay of simulated logs with injected faults (see ``tools/faults.py``): replay succeeds where it should,
  no NaN in any estimate, and the error against the inclinometer stays within a stated bound of the clean
  run's error.
"""

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fusion.estimator import Estimator
from fusion.types import RollMeasurement

PROPERTY_EXAMPLES = 60
SYM_TOL = 1e-9  # relative asymmetry allowed in P
T0_NS = 1_000_000_000_000

_bad = st.sampled_from([math.nan, math.inf, -math.inf, 1e6, -1e6])
_gyro = st.floats(-2.0, 2.0)
_acc = st.floats(-15.0, 15.0)
_vec = st.tuples(_gyro, _gyro, _gyro)
_accv = st.tuples(_acc, _acc, st.floats(5.0, 14.0))

# stamp steps: nominal, jitter, repeated, backwards (small and a clock step), a gap, a long gap (reset)
_step_ns = st.sampled_from([5_000_000] * 6 + [4_000_000, 0, -3_000_000, -2_000_000_000, 300_000_000,
                                               3_000_000_000, 7_000_000_000])

_run = st.tuples(st.just("run"), st.integers(1, 300), _vec, _accv)  # n nominal samples, constant input
_imu = st.tuples(st.just("imu"), _step_ns, st.one_of(_vec, st.tuples(_bad, _gyro, _gyro)),
                 st.one_of(_accv, st.tuples(_acc, _bad, _acc)))
_roll = st.tuples(
    st.just("roll"),
    st.integers(-2_000_000_000, 200_000_000),  # capture time relative to the last IMU stamp
    st.one_of(st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), st.floats(-0.2, 0.2), _bad),
    st.one_of(st.floats(1e-8, 1e-2), st.floats(1e-8, 1e-2), st.sampled_from([0.0, -1.0, math.nan, math.inf])),
    st.sampled_from([True, True, True, False]),
    st.integers(0, 3),
)
events = st.lists(st.one_of(_run, _run, _imu, _roll), min_size=1, max_size=40)


def _check_state(s) -> None:
    if s.initialising:
        return
    for name in ("roll_rad", "pitch_rad", "sigma_roll_rad", "sigma_pitch_rad", "roll_inst_rad", "pitch_inst_rad",
                 "vision_offset_rad"):
        v = getattr(s, name)
        assert math.isfinite(v), (name, v)
    assert all(math.isfinite(b) for b in s.gyro_bias_rad_s)
    assert s.sigma_roll_rad > 0 and s.sigma_pitch_rad > 0


def _check_cov(P: np.ndarray) -> None:
    assert np.all(np.isfinite(P))
    scale = max(1e-300, float(np.abs(P).max()))
    assert float(np.abs(P - P.T).max()) <= SYM_TOL * scale
    assert float(np.linalg.eigvalsh(0.5 * (P + P.T)).min()) > 0.0


@settings(max_examples=PROPERTY_EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(events)
def test_estimator_stays_finite_and_P_symmetric_pd(evs):
    est = Estimator(store_history=True)
    t = T0_NS
    rng = np.random.default_rng(0)
    for ev in evs:
        kind = ev[0]
        if kind == "run":
            _, n, g, a = ev
            for _ in range(n):
                t += 5_000_000
                out = est.feed_imu(t, np.add(g, rng.normal(0, 1e-3, 3)), np.add(a, rng.normal(0, 1e-2, 3)))
                if out is not None:
                    _check_state(out)
        elif kind == "imu":
            _, dt, g, a = ev
            t += dt
            out = est.feed_imu(t, g, a)
            if out is not None:
                _check_state(out)
        else:
            _, rel, roll, var, ok, kf = ev
            m = RollMeasurement(t_ns=t + rel, ok=ok, roll_rad=roll, var_rad2=var, keyframe_id=kf)
            est.feed_roll(m)
        _check_state(est.state)
    h = est.history()
    for P in list(h["P"]) + list(h["P_pred"]):
        _check_cov(P)
    assert len(h["x"]) == 0 or np.all(np.isfinite(h["x"]))


def test_nan_every_few_hundred_samples_does_not_poison_the_estimator():
    """The anchors' failure mode: one NaN and the state is NaN for ever. Ours rejects and counts."""
    est = Estimator()
    t = T0_NS
    rng = np.random.default_rng(1)
    roll = 0.03
    f = 9.80665 * np.array([0.0, math.sin(roll), math.cos(roll)])
    n_bad = 0
    for i in range(6000):
        t += 5_000_000
        g, a = rng.normal(0, 1e-3, 3), f + rng.normal(0, 0.02, 3)
        if i % 300 == 299:
            g[i % 3] = math.nan if (i // 300) % 2 else math.inf
            n_bad += 1
        est.feed_imu(t, g, a)
    s = est.state
    _check_state(s)
    assert s.counters.imu_nonfinite == n_bad
    assert abs(s.roll_rad - roll) < math.radians(0.5)


# ==========================================================================================================
# Replay of simulated logs with injected faults
# ==========================================================================================================
import os  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from logs.reader import LogReader, LogWarning  # noqa: E402
from logs.samples import Vector3Sample  # noqa: E402
from tools import faults as F  # noqa: E402

PROJECT = Path(__file__).resolve().parents[1]
SIM_DURATION_S = 13.0
SIM_SEED = 3
FAULT_AT_S = 3.0  # faults start here (the filter has converged by then)
FAULT_LEN_S = 3.0  # "several seconds" of bad frames; the IMU gap of the issue is 3 s
RECOVERY_S = 3.0  # after a fault ends, the estimate must be back to the clean run's accuracy within this
NOOP_TOL_DEG = 0.02  # faults that must change nothing (rejected NaN samples, duplicated messages)
RECOVERED_TOL_DEG = 0.15  # mean abs error after recovery vs the clean run at the same truth points
DEGRADED_TOL_DEG = 0.10  # with vision out, fused may not be worse than the clean IMU-only estimator + this
CAUSAL_TOL_DEG = 1e-9  # the causal fused estimate before a cut is the clean one, exactly


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """(work dir, clean log, clean replay output, first log time ns)."""
    from tools.simulator import SimConfig, simulate

    work = tmp_path_factory.mktemp("faults")
    clean = work / "clean.mcap"
    simulate(SimConfig(duration_s=SIM_DURATION_S, seed=SIM_SEED), clean)
    out = work / "clean.out.mcap"
    _replay_ok(clean, out)
    t_first = next(iter(LogReader(clean).iter_raw()))[2].log_time
    return work, clean, out, t_first


def _replay_ok(src: Path, out: Path) -> dict:
    from tools.replay import replay

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # LogWarnings about the injected damage are expected
        summary = replay(str(src), str(out), force=True)
    assert out.exists()
    return summary


def _points(out: Path, t_first: int) -> dict[str, dict[float, float]]:
    """estimator -> {truth time rel s: |roll error| deg} at the inclinometer points."""
    from tools.evaluate import evaluate_log

    p = evaluate_log(str(out), points=True)["points"]
    rel = [round((t - t_first) / 1e9, 3) for t in p["t_ns"]]
    res = {}
    for e in ("vision", "imu", "fused", "smoothed"):
        if f"{e}_roll_rad" in p:
            err = np.degrees(np.abs(np.array(p[f"{e}_roll_rad"]) - np.array(p["truth_roll_rad"])))
            res[e] = {t: float(v) for t, v in zip(rel, err, strict=True) if math.isfinite(v)}
    return res


def _assert_no_nan_estimates(out: Path, summary: dict) -> None:
    """No NaN/Inf in any estimate field ('unknown' is a finite sigma, tools.replay.UNKNOWN_SIGMA_RAD), and replay's
    last-line guard (which drops non-finite rolls and replaces other non-finite fields) was never needed."""
    assert summary["nonfinite_replaced"] == {}, summary["nonfinite_replaced"]
    n = 0
    for r in LogReader(out).records(sensor_order=False):
        if r.topic.startswith("/fieldroll/") and isinstance(r.value, Vector3Sample):
            n += 1
            for f in "xyz":
                assert math.isfinite(getattr(r.value, f)), (r.topic, f, r.t_ns)
    assert n > 0


def _mean_over(pts: dict[float, float], keep) -> tuple[float, int]:
    v = [e for t, e in pts.items() if keep(t)]
    return (float(np.mean(v)) if v else math.nan), len(v)


MESSAGE_FAULTS = {
    # name: (faults, window start s, window end s, kind)
    "nan_inf_every_300": ([F.nan_imu(300)], 0.0, SIM_DURATION_S, "noop"),
    "duplicated_messages": ([F.duplicate(50)], 0.0, SIM_DURATION_S, "noop"),
    "clock_step_back_2s": ([F.clock_step(FAULT_AT_S, -2.0)], FAULT_AT_S, FAULT_AT_S + 2.0, "imu"),
    "imu_gap_3s": ([F.imu_gap(FAULT_AT_S, 3.0)], FAULT_AT_S, FAULT_AT_S + 3.0, "imu"),
    "undecodable_frames": ([F.garbage_frames(FAULT_AT_S, FAULT_LEN_S)], FAULT_AT_S, FAULT_AT_S + FAULT_LEN_S,
                           "vision"),
    "black_frames": ([F.black_frames(FAULT_AT_S, FAULT_LEN_S)], FAULT_AT_S, FAULT_AT_S + FAULT_LEN_S, "vision"),
    "no_camera": ([F.no_camera()], 0.0, SIM_DURATION_S, "vision"),
}
# known defects, each a strict xfail so it turns red when fixed (see the reliability note)
KNOWN_ACCURACY = {
}
KNOWN_NAN: dict[str, str] = {}


def _replayed(sim, name):
    """(summary, output path) of the replay of the clean log with fault ``name``; cached per module."""
    work, clean, _, _ = sim
    cache = sim_cache.setdefault(str(work), {})
    if name not in cache:
        faults = MESSAGE_FAULTS[name][0]
        src, out = work / f"{name}.mcap", work / f"{name}.out.mcap"
        F.rewrite(clean, src, faults, force=True)
        cache[name] = (_replay_ok(src, out), out)
    return cache[name]


sim_cache: dict[str, dict[str, tuple[dict, Path]]] = {}


@pytest.mark.parametrize("name", sorted(MESSAGE_FAULTS))
def test_replay_under_message_fault_has_no_nan(sim, name, request):
    if name in KNOWN_NAN:
        request.applymarker(pytest.mark.xfail(reason=KNOWN_NAN[name], strict=True))
    summary, out = _replayed(sim, name)
    _assert_no_nan_estimates(out, summary)
    if name == "nan_inf_every_300":
        assert summary["counters"]["imu_nonfinite"] == int(SIM_DURATION_S * 200) // 300
    # exactly one IMU clock step detected (and re-mapped) where one was injected, none elsewhere
    assert summary["counters"]["imu_clock_steps"] == (1 if name == "clock_step_back_2s" else 0)


@pytest.mark.parametrize("name", sorted(MESSAGE_FAULTS))
def test_replay_under_message_fault_error_vs_clean(sim, name, request):
    if name in KNOWN_ACCURACY:
        request.applymarker(pytest.mark.xfail(reason=KNOWN_ACCURACY[name], strict=True))
    _, _, clean_out, t_first = sim
    _, start_s, end_s, kind = MESSAGE_FAULTS[name]
    _, out = _replayed(sim, name)
    ref, got = _points(clean_out, t_first), _points(out, t_first)
    if kind == "noop":
        for e in ("fused", "smoothed"):
            for t, err in ref[e].items():
                assert abs(got[e][t] - err) <= NOOP_TOL_DEG, (e, t)
        return
    if kind == "vision":
        # degraded mode: with vision out the fused estimate is never worse than having no camera at all
        fused_mean = float(np.mean(list(got["fused"].values())))
        imu_clean = float(np.mean(list(ref["imu"].values())))
        assert fused_mean <= imu_clean + DEGRADED_TOL_DEG, (fused_mean, imu_clean)
    # before the fault the causal estimate is the clean one; after the fault + RECOVERY_S it is as good again
    for t in [t for t in ref["fused"] if t < start_s - 0.5]:
        assert abs(got["fused"][t] - ref["fused"][t]) <= CAUSAL_TOL_DEG
    if end_s + RECOVERY_S < SIM_DURATION_S - 1.0:
        for e in ("fused", "smoothed"):
            m_got, n = _mean_over(got[e], lambda t: t > end_s + RECOVERY_S)
            m_ref, n_ref = _mean_over(ref[e], lambda t: t > end_s + RECOVERY_S)
            assert n == n_ref >= 2, (e, n, n_ref)
            assert m_got <= m_ref + RECOVERED_TOL_DEG, (e, m_got, m_ref)


@pytest.mark.parametrize("fraction", [0.3, 0.7])
def test_replay_of_truncated_log_gives_the_clean_causal_estimate(sim, fraction):
    work, clean, clean_out, t_first = sim
    src, out = work / f"cut{fraction}.mcap", work / f"cut{fraction}.out.mcap"
    F.truncate(clean, src, fraction)
    summary = _replay_ok(src, out)
    _assert_no_nan_estimates(out, summary)
    ref, got = _points(clean_out, t_first), _points(out, t_first)
    assert len(got["fused"]) >= 2
    last = max(got["fused"])
    for t, err in got["fused"].items():
        if t < last - 1.0:  # the last second may lack the vision frames the clean run had
            assert abs(err - ref["fused"][t]) <= CAUSAL_TOL_DEG, t


def test_replay_skips_a_corrupt_chunk_and_recovers(sim):
    work, clean, clean_out, t_first = sim
    src, out = work / "crc.mcap", work / "crc.out.mcap"
    chunks = F.chunk_offsets(clean)
    k = next(i for i, (off, n) in enumerate(chunks) if i > 0 and off > 0.25 * os.path.getsize(clean))
    F.corrupt_chunk(clean, src, k)
    summary = _replay_ok(src, out)
    _assert_no_nan_estimates(out, summary)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rd = LogReader(src)
        list(rd.iter_raw())
    (lo, hi), = rd.stats.lost_ranges_ns
    start_s, end_s = (lo - t_first) / 1e9, (hi - t_first) / 1e9
    ref, got = _points(clean_out, t_first), _points(out, t_first)
    m_got, n = _mean_over(got["fused"], lambda t: t > end_s + RECOVERY_S)
    m_ref, _ = _mean_over(ref["fused"], lambda t: t > end_s + RECOVERY_S)
    assert n >= 2 and m_got <= m_ref + RECOVERED_TOL_DEG, (start_s, end_s, m_got, m_ref)


def test_replay_runs_imu_only_when_the_first_chunk_is_lost(sim):
    work, clean, clean_out, t_first = sim
    src, out = work / "chunk0.mcap", work / "chunk0.out.mcap"
    F.corrupt_chunk(clean, src, 0)
    summary = _replay_ok(src, out)
    _assert_no_nan_estimates(out, summary)
    assert any("camera optical transform" in w for w in summary["warnings"]), summary["warnings"]
    assert summary["vision_ok"] == 0
    # IMU-only: the fused estimate is as good as the clean run's IMU-only estimator (same tolerance as above)
    ref, got = _points(clean_out, t_first), _points(out, t_first)
    fused_mean = float(np.mean(list(got["fused"].values())))
    assert fused_mean <= float(np.mean(list(ref["imu"].values()))) + DEGRADED_TOL_DEG


def test_replay_of_empty_and_random_files_fails_with_one_line(sim, tmp_path, capsys):
    from tools.cli import main

    work, clean, _, _ = sim
    empty = tmp_path / "empty.mcap"
    F.empty(empty)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(np.random.default_rng(0).bytes(5000))
    for src in (empty, junk):
        out = tmp_path / "o.mcap"
        assert main(["replay", str(src), "-o", str(out)]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("fieldroll: error:") and src.name in err[0]
        assert not out.exists() and not list(tmp_path.glob("o.mcap.tmp-*"))


def test_existing_output_is_kept_without_force(sim, capsys):
    from tools.cli import main

    work, clean, clean_out, _ = sim
    before = clean_out.read_bytes()
    assert main(["replay", str(clean), "-o", str(clean_out)]) == 1
    assert "exists" in capsys.readouterr().err and clean_out.read_bytes() == before


INTERRUPT_ATTEMPTS = 5  # replays started until one is signalled before its output was renamed


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL])
def test_interrupted_replay_leaves_no_file_under_the_output_name(sim, sig):
    """A replay signalled while its temporary file still exists (so before the rename) leaves no output. The
    temporary file seen right after the signal was sent proves the order; a run where the poll loop was starved
    until after the rename proves nothing and is repeated (up to INTERRUPT_ATTEMPTS)."""
    work, clean, _, _ = sim
    for attempt in range(INTERRUPT_ATTEMPTS):
        out = work / f"killed{int(sig)}-{attempt}.mcap"
        proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "replay", str(clean), "-o", str(out)],
                                cwd=PROJECT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            deadline = time.monotonic() + 120
            while not list(work.glob(f"{out.name}.tmp-*")) and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.01)
            assert proc.poll() is None, "replay finished before it could be interrupted"
            proc.send_signal(sig)
            before_rename = bool(list(work.glob(f"{out.name}.tmp-*")))
            proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        tmps = list(work.glob(f"{out.name}.tmp-*"))
        if before_rename:
            assert not out.exists()
            if sig != signal.SIGKILL:  # Ctrl-C exits 130, a polite kill 143 (128 + SIGTERM); both clean up
                assert proc.returncode == {signal.SIGINT: 130, signal.SIGTERM: 143}[sig] and tmps == []
        for t in tmps:  # kill -9 cannot clean up; the leftover is a temporary name, never the output's
            t.unlink()
        if out.exists():
            out.unlink()
        if before_rename:
            return
    pytest.fail(f"no replay was signalled before its rename in {INTERRUPT_ATTEMPTS} attempts")


def test_doctor_accepts_our_clean_output(sim):
    from tools.doctor import DoctorConfig, diagnose

    _, _, clean_out, _ = sim
    rep = diagnose(str(clean_out), config=DoctorConfig(check_images=False))
    assert rep.is_output and rep.replayable, rep.reason
    assert not [p for p in rep.problems if p.severity == "error"]


def test_an_interrupt_swallowed_on_its_way_up_still_discards_the_output(tmp_path):
    """The CLI's SIGINT handler also sets logs.abort: a writer whose block then ends without an exception (the
    KeyboardInterrupt was raised in a finaliser, where Python only prints it) removes its temporary file instead of
    publishing the output."""
    from logs.abort import clear_abort, request_abort
    from logs.writer import LogWriter

    out = tmp_path / "o.mcap"
    try:
        with LogWriter(out) as w:
            w.write_vector3("/x", 1, (0.0, 0.0, 0.0))
            request_abort()
    finally:
        clear_abort()
    assert not out.exists() and not list(tmp_path.glob("o.mcap.tmp-*"))
    with LogWriter(out):  # the switch cleared: the next writer publishes
        pass
    assert out.exists()


def _set_fault(topic: str, edit) -> F.Fault:  # type: ignore[no-untyped-def]
    def fault(m: F.Msg) -> list[F.Msg]:
        if m.topic == topic:
            edit(m.value)
        return [m]

    return fault


def _nan_imu_mount(v) -> None:  # type: ignore[no-untyped-def]
    for tr in v.transforms:
        if tr.child_frame_id == "imu_link":
            tr.transform.rotation.x = math.nan


def _zero_k(v) -> None:  # type: ignore[no-untyped-def]
    v.k = [0.0] * 9


def _nan_speed(v) -> None:  # type: ignore[no-untyped-def]
    v.twist.twist.linear.x = math.nan


def _half_size_frame(v) -> None:  # type: ignore[no-untyped-def]
    import cv2

    img = cv2.imdecode(np.frombuffer(bytes(v.data), np.uint8), cv2.IMREAD_GRAYSCALE)
    v.data = cv2.imencode(".jpg", cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2)))[1].tobytes()


def _nan_d(v) -> None:  # type: ignore[no-untyped-def]
    v.d = [math.nan] * len(v.d)


def _huge_speed_once(v) -> None:  # type: ignore[no-untyped-def]
    if v.header.stamp.sec % 4 == 0 and v.header.stamp.nanosec < 50_000_000:
        v.twist.twist.linear.x = 1e300


def _far_imu_mount(v) -> None:  # type: ignore[no-untyped-def]
    for tr in v.transforms:
        if tr.child_frame_id == "imu_link":
            tr.transform.translation.x = 1e300


@pytest.mark.parametrize("name, topic, edit, expect", [
    ("nan_D", "/camera/camera_info", _nan_d, "distortion D [nan, nan, nan, nan, nan] is not finite"),
    ("huge_odom", "/odom", _huge_speed_once, "with a NaN/Inf speed or one above 100 m/s ignored"),
    ("far_mount", "/tf_static", _far_imu_mount, "no base_link -> imu transform"),
    ("half_frames", "/camera/image_raw/compressed", _half_size_frame, "frame(s) not of camera_info's size"),
    ("nan_mount", "/tf_static", _nan_imu_mount, "no base_link -> imu transform"),
    ("zero_K", "/camera/camera_info", _zero_k, "is not a camera matrix (uncalibrated?): skipped"),
    ("nan_odom", "/odom", _nan_speed, "/odom: 260 message(s) with a NaN/Inf speed or one above 100 m/s ignored"),
])
def test_bad_static_inputs_are_refused_and_reported_never_reach_the_state(sim, name, topic, edit, expect):
    """The robustness audit's NaN inputs outside the IMU samples: a NaN mount quaternion (the transform message is
    refused as undecodable: no NaN mount), an uncalibrated K = 0 (the camera_info is skipped: no vision, no
    'Singular matrix'), NaN odometry speeds (ignored and counted; the offline levelling had failed with 'SVD did
    not converge'), frames not of camera_info's size (each fails; the first had aborted the replay). Each replay
    completes with finite estimates and says what it refused."""
    work, clean, _, _ = sim
    bad, out = work / f"{name}.mcap", work / f"{name}.out.mcap"
    F.rewrite(clean, bad, [_set_fault(topic, edit)], force=True)
    summary = _replay_ok(bad, out)
    assert any(expect in w for w in summary["warnings"]), summary["warnings"]
    vals = [r.value for r in LogReader(out).records(["/fieldroll/fused/rpy", "/fieldroll/smoothed/rpy"])]
    assert vals and all(math.isfinite(v.x) and math.isfinite(v.y) for v in vals)


def test_one_bad_transform_drops_only_itself(sim):
    """A zero quaternion on an unused frame (base_link -> gps_link) in the /tf_static message: that transform is
    dropped with a warning naming file and topic, the IMU and camera mounts of the same message are kept (the
    reviewer: refusing the whole message had switched vision off and taken the IMU as aligned)."""
    import types

    work, clean, _, _ = sim

    def add_bad(v) -> None:  # type: ignore[no-untyped-def]
        t0 = v.transforms[0]
        ns = types.SimpleNamespace
        v.transforms.append(ns(header=ns(stamp=ns(sec=t0.header.stamp.sec, nanosec=t0.header.stamp.nanosec),
                                         frame_id=t0.header.frame_id), child_frame_id="gps_link",
                               transform=ns(translation=ns(x=0.0, y=0.0, z=1.0),
                                            rotation=ns(x=0.0, y=0.0, z=0.0, w=0.0))))

    bad_log, out = work / "gps.mcap", work / "gps.out.mcap"
    F.rewrite(clean, bad_log, [_set_fault("/tf_static", add_bad)], force=True)
    with pytest.warns(LogWarning, match=r"gps\.mcap: topic /tf_static: transform base_link -> gps_link .* dropped"):
        from tools.replay import replay

        summary = replay(str(bad_log), str(out), force=True)
    assert summary["vision_ok"] > 0 and not any("aligned" in w or "vision off" in w for w in summary["warnings"])


def test_a_contract_topic_of_another_type_is_one_line_naming_it(sim, capsys):
    """A --remap of odometry onto the IMU topic had ended in an AttributeError traceback; doctor said replayable."""
    from tools.cli import main

    work, clean, _, _ = sim
    remap = ["--remap", "/odom:=/imu/data_raw", "--remap", "/imu/data_raw:=/imu/other"]
    assert main(["replay", str(clean), "-o", str(work / "t.mcap"), *remap]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "topic /imu/data_raw" in err[0] and err[0].endswith(
        "carries nav_msgs/msg/Odometry, the contract's type is sensor_msgs/msg/Imu"), err
    assert not (work / "t.mcap").exists()
    assert main(["doctor", str(clean), *remap]) == 1
    assert "replayable: NO (/imu/data_raw: carries nav_msgs/msg/Odometry" in capsys.readouterr().out
