"""``fieldroll batch``: same results in-process and on a 2-worker LocalCluster, a corrupt log is reported while the
rest completes, a rerun does no work, an incomplete or changed log is redone; the pure aggregation."""

from __future__ import annotations

import json
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest

from tools import batch as b

PROJECT = Path(__file__).resolve().parents[1]
DATA = PROJECT.parent / "shared" / "data"
SIM_DURATION_S = 4.0
N_LOGS = 2
# a real field photo as ground texture and a small frame keep the simulation cheap (the batch is under test here)
SIM_VIEW = {"textures": (str(DATA / "cwfid_carrot_field" / "images" / "001_image.png"),),
            "width_px": 320, "height_px": 240, "focal_px": 250.0}
ABS_TOL_DEG = 1e-12  # aggregation arithmetic on hand-made numbers


def _make_logs(folder: Path) -> list[Path]:
    from tools.simulator import SimConfig, simulate

    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for seed in range(N_LOGS):
        p = folder / ("machine_a" if seed == 0 else "machine_b") / f"day{seed}.mcap"
        p.parent.mkdir(exist_ok=True)
        simulate(SimConfig(duration_s=SIM_DURATION_S, seed=seed, **SIM_VIEW), p, force=True)
        paths.append(p)
    return paths


@pytest.fixture(scope="module")
def season(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    """Two short simulated logs plus a corrupt one (random bytes named .mcap), batched in-process once."""
    root = tmp_path_factory.mktemp("season")
    logs = _make_logs(root / "in")
    bad = root / "in" / "machine_b" / "broken.mcap"
    bad.write_bytes(random.Random(7).randbytes(20_000))
    out = root / "out_inproc"
    doc = b.run_batch([str(root / "in")], str(out), show_progress=False)
    return {"root": root, "logs": logs, "bad": bad, "out": out, "doc": doc}


def test_corrupt_log_reported_rest_completes(season: dict) -> None:
    res = season["doc"]["results"]
    assert res["n_logs"] == N_LOGS + 1
    assert res["n_ok"] == N_LOGS and res["n_failed"] == 1
    (fail,) = res["failures"]
    assert fail["input"] == str(season["bad"])
    assert str(season["bad"]) in fail["reason"] and "\n" not in fail["reason"]
    for lg in res["logs"]:
        if lg["ok"]:
            folder = season["out"] / "logs" / lg["name"]
            assert (folder / b.REPLAYED).is_file() and (folder / b.MANIFEST).is_file()
            ev = json.loads((folder / b.EVALUATE).read_text())
            assert ev["n_truth"] == lg["n_truth"] > 0
            assert set(ev["estimators"]) == set(lg["estimators"])
    assert not (season["out"] / "logs" / fail["name"]).exists()
    for e, st in res["estimators"].items():
        assert st["n_logs"] == N_LOGS, e
        assert st["n"] == sum(len_truth_rows(season["out"], lg["name"], e) for lg in res["logs"] if lg["ok"])
        assert sum(st["histogram"]["counts"]) == st["n"]
    assert (season["out"] / "batch.html").is_file() and (season["out"] / "batch.json").is_file()


def len_truth_rows(out: Path, name: str, estimator: str) -> int:
    stored = json.loads((out / "logs" / name / b.MANIFEST).read_text())
    return len(stored["abs_errors_deg"].get(estimator, []))


def test_pooled_numbers_match_per_log_evaluate(season: dict) -> None:
    """The pooled max/min equal the extremes of the per-log ``evaluate`` numbers (same truth points)."""
    res = season["doc"]["results"]
    for e, st in res["estimators"].items():
        per_log = [lg["estimators"][e] for lg in res["logs"] if lg["ok"] and e in lg["estimators"]]
        assert st["max_abs_deg"] == pytest.approx(max(p["max_abs_deg"] for p in per_log), abs=1e-9), e
        assert st["min_abs_deg"] == pytest.approx(min(p["min_abs_deg"] for p in per_log), abs=1e-9), e
        assert st["n"] == sum(p["n"] for p in per_log), e
        worst = [m["abs_error_deg"] for m in res["worst_moments"][e]]
        assert worst == sorted(worst, reverse=True) and worst[0] == st["max_abs_deg"], e
        assert res["worst_logs"][e][0]["mean_abs_deg"] == max(p["mean_abs_deg"] for p in per_log), e


def test_local_cluster_gives_identical_results(season: dict) -> None:
    out = season["root"] / "out_cluster"  # the batch extra (dask, distributed) is installed by `make test`
    doc = b.run_batch([str(season["root"] / "in")], str(out), scheduler="local", workers=2, show_progress=False)
    assert doc["run"]["workers"] == 2
    assert doc["run"]["n_done"] == N_LOGS and doc["run"]["n_failed"] == 1
    assert doc["results"] == season["doc"]["results"]
    on_disk = json.loads((out / "batch.json").read_text())
    assert on_disk["results"] == json.loads((season["out"] / "batch.json").read_text())["results"]


def test_rerun_does_no_work(season: dict) -> None:
    out = season["out"]
    replayed = sorted(out.glob("logs/*/" + b.REPLAYED))
    assert len(replayed) == N_LOGS
    before = {p: p.stat().st_mtime_ns for p in out.glob("logs/*/*")}
    doc = b.run_batch([str(season["root"] / "in")], str(out), show_progress=False)
    assert doc["run"]["n_skipped"] == N_LOGS and doc["run"]["n_done"] == 0
    assert doc["run"]["n_failed"] == 1  # failures are retried, and fail again
    assert {p: p.stat().st_mtime_ns for p in out.glob("logs/*/*")} == before
    assert doc["results"] == season["doc"]["results"]


def test_incomplete_or_changed_log_is_redone(season: dict, tmp_path: Path) -> None:
    import shutil

    src = season["logs"][0]
    work = tmp_path / "in"
    work.mkdir()
    a, c = work / "a.mcap", work / "c.mcap"
    shutil.copy(src, a)
    shutil.copy(src, c)
    out = tmp_path / "out"
    first = b.run_batch([str(work)], str(out), show_progress=False)
    assert first["run"]["n_done"] == 2
    (out / "logs" / b.log_name(str(a)) / b.EVALUATE).unlink()  # incomplete folder
    shutil.copy(season["logs"][1], c)  # same path, new content
    again = b.run_batch([str(work)], str(out), show_progress=False)
    assert [p["status"] for p in again["run"]["per_log"]] == [b.STATUS_DONE, b.STATUS_DONE]
    third = b.run_batch([str(work)], str(out), show_progress=False)
    assert third["run"]["n_skipped"] == 2


def test_cli_in_process_does_not_import_dask(season: dict, tmp_path: Path) -> None:
    code = (
        "import sys, json\n"
        "from tools.cli import main\n"
        f"rc = main(['batch', {str(season['logs'][0])!r}, '-o', {str(tmp_path / 'o')!r}, '--json'])\n"
        "print(json.dumps({'rc': rc, 'dask': any(m == 'dask' or m.startswith(('dask.', 'distributed'))"
        " for m in sys.modules)}))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], cwd=PROJECT, capture_output=True, text=True, timeout=120,
                          env={**os.environ})
    assert proc.returncode == 0, proc.stderr
    last = json.loads(proc.stdout.strip().splitlines()[-1])
    assert last == {"rc": 0, "dask": False}
    summary = json.loads(proc.stdout[: proc.stdout.rindex("{")])
    assert summary["n_logs"] == 1 and summary["n_done"] == 1


def test_cli_exit_code_with_failures(season: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from tools.cli import main

    rc = main(["batch", str(season["bad"]), "-o", str(tmp_path / "o")])
    assert rc == 1
    err = capsys.readouterr().err
    assert err.startswith("fieldroll: error: 1 of 1 logs failed")
    assert main(["batch", str(tmp_path / "missing"), "-o", str(tmp_path / "o")]) == 1
    # bad usage: --workers needs a scheduler
    assert main(["batch", str(season["bad"]), "-o", str(tmp_path / "o"), "--workers", "2"]) == 2


def test_discover_skips_our_outputs(tmp_path: Path) -> None:
    (tmp_path / "in" / "deep" / "er").mkdir(parents=True)
    keep = [tmp_path / "in" / "x.mcap", tmp_path / "in" / "deep" / "er" / "y.mcap"]
    skip = [tmp_path / "in" / "x_replayed.mcap", tmp_path / "in" / "deep" / "replayed.mcap",
            tmp_path / "in" / "z.mcap.tmp-123.mcap", tmp_path / "in" / "out" / "logs" / "x-1" / "q.mcap"]
    for p in keep + skip + [tmp_path / "in" / "notes.txt"]:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_bytes(b"x")
    found = b.discover([str(tmp_path / "in"), str(keep[0])], str(tmp_path / "in" / "out"))
    assert found == sorted(str(p) for p in keep)
    assert b.discover([str(skip[0])], str(tmp_path / "o")) == [str(skip[0])]  # named explicitly: taken
    with pytest.raises(ValueError, match="no such file"):
        b.discover([str(tmp_path / "nope")], str(tmp_path / "o"))


def test_log_names_and_keys() -> None:
    assert b.log_name("/a/day1.mcap") != b.log_name("/b/day1.mcap")
    assert b.log_name("/a/day1.mcap").startswith("day1-") and len(b.log_name("/a/day1.mcap")) == len("day1-") + 8
    k = b.content_key("f" * 64, "c" * 64, "0.1.0")
    assert k == b.content_key("f" * 64, "c" * 64, "0.1.0")
    assert len({k, b.content_key("e" * 64, "c" * 64, "0.1.0"), b.content_key("f" * 64, "d" * 64, "0.1.0"),
                b.content_key("f" * 64, "c" * 64, "0.1.1")}) == 4


def test_remap_is_part_of_the_content_key() -> None:
    k = b.content_key("f" * 64, "c" * 64, "0.1.0")
    assert b.content_key("f" * 64, "c" * 64, "0.1.0", ()) == k  # no remap: the key of a batch without --remap
    one = b.content_key("f" * 64, "c" * 64, "0.1.0", ["/imu0:=/imu/data_raw"])
    two = b.content_key("f" * 64, "c" * 64, "0.1.0", ["/imu0:=/imu/data_raw", "/cam:=/camera/image_raw"])
    assert len({k, one, two, b.content_key("f" * 64, "c" * 64, "0.1.0", ["/imu1:=/imu/data_raw"])}) == 4
    assert b.content_key("f" * 64, "c" * 64, "0.1.0", ["/cam:=/camera/image_raw", "/imu0:=/imu/data_raw"]) == two


def test_remap_reaches_every_replay_and_a_changed_remap_redoes_the_log(season: dict, tmp_path: Path) -> None:
    """``--remap`` as ``fieldroll replay --remap``: the replayed log holds the input under the new name (here the
    odometry, so the replay runs without it); a rerun with another remap, or none, replays again."""
    from logs.reader import topic_summary

    src = str(season["logs"][0])
    out = tmp_path / "out"
    first = b.run_batch([src], str(out), remap=["/odom:=/wheel/odom"], show_progress=False)
    assert first["run"]["n_done"] == 1 and first["remap"] == ["/odom:=/wheel/odom"]
    topics = topic_summary(out / "logs" / b.log_name(src) / b.REPLAYED)
    assert "/wheel/odom" in topics and "/odom" not in topics
    assert b.run_batch([src], str(out), remap=["/odom:=/wheel/odom"], show_progress=False)["run"]["n_skipped"] == 1
    assert b.run_batch([src], str(out), show_progress=False)["run"]["n_done"] == 1  # remap dropped: redone
    assert "/odom" in topic_summary(out / "logs" / b.log_name(src) / b.REPLAYED)
    assert b.run_batch([src], str(out), show_progress=False)["run"]["n_skipped"] == 1


def test_cli_remap_is_checked_as_replay_checks_it(season: dict, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from tools.cli import main

    for bad, words in ((["/imu0"], "OLD:=NEW"), (["/a:=/imu/data_raw", "/b:=/imu/data_raw"], "two remaps onto")):
        argv = ["batch", str(season["logs"][0]), "-o", str(tmp_path / "o")]
        with pytest.raises(SystemExit) as stop:  # argparse's usage error, as replay's
            main(argv + [a for item in bad for a in ("--remap", item)])
        assert stop.value.code == 2
        assert words in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


REAL_IMU = DATA / "mcap_samples" / "converted_real_imu"  # real ROS bags: IMU only, no level-ruler truth


def test_cli_a_real_bag_without_truth_is_replayed_and_not_a_failure(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """The reviewer's ardrone bag: without --remap it fails with the hint to use it; with it the log is replayed,
    has no truth to evaluate against and is reported as "replayed, no truth": not a failure (exit 0), not in the
    pooled statistics, in batch.json and in the HTML."""
    from logs.reader import topic_summary
    from tools.cli import main

    log = (REAL_IMU / "ardrone_imu" / "ardrone_imu.mcap").resolve()  # batch names inputs by their real path
    assert main(["batch", str(log), "-o", str(tmp_path / "plain")]) == 1
    assert "failed" in capsys.readouterr().out and "use --remap /ardrone/imu:=/imu/data_raw" in json.loads(
        (tmp_path / "plain" / "batch.json").read_text())["results"]["failures"][0]["reason"]
    out = tmp_path / "o"
    assert main(["batch", str(log), "-o", str(out), "--remap", "/ardrone/imu:=/imu/data_raw"]) == 0
    text = capsys.readouterr().out
    assert f"replayed, no truth: {log}" in text and "failed:" not in text
    res = json.loads((out / "batch.json").read_text())["results"]
    assert (res["n_logs"], res["n_ok"], res["n_no_truth"], res["n_failed"]) == (1, 0, 1, 0)
    assert res["failures"] == [] and res["estimators"] == {}  # nothing pooled
    (lg,) = res["logs"]
    assert lg["status"] == b.LOG_NO_TRUTH == "replayed, no truth" and lg["ok"] is True
    assert res["no_truth"] == [{"input": str(log), "name": lg["name"], "reason": lg["reason"]}]
    assert "/truth/inclinometer" in lg["reason"]
    assert topic_summary(out / "logs" / lg["name"] / b.REPLAYED)["/fieldroll/fused/rpy"][1] > 0  # estimates
    page = (out / "batch.html").read_text()
    assert "0 evaluated, 1 replayed without truth, 0 failed" in page and "<td>replayed, no truth" in page


def test_a_log_without_truth_stays_up_to_date_with_pages(tmp_path: Path) -> None:
    """A rerun skips it like an evaluated log (same status); --pages writes no page for it (nothing to evaluate)
    and does not make it incomplete."""
    log = str((REAL_IMU / "sparkfun_razor" / "sparkfun_razor.mcap").resolve())
    out = tmp_path / "out"
    first = b.run_batch([log], str(out), pages=True, show_progress=False)
    assert first["run"]["n_done"] == 1 and first["results"]["n_no_truth"] == 1 and first["results"]["n_failed"] == 0
    assert sorted(p.name for p in (out / "logs" / b.log_name(log)).iterdir()) == [b.REPLAYED, b.MANIFEST]
    again = b.run_batch([log], str(out), pages=True, show_progress=False)
    assert again["run"]["n_skipped"] == 1 and again["results"] == first["results"]
    assert "report/index.html" not in (out / "batch.html").read_text()  # no link to a page that is not there


def test_config_digest_is_of_the_resolved_configuration(tmp_path: Path) -> None:
    a, c = tmp_path / "a.toml", tmp_path / "c.toml"
    a.write_text("output_hz = 50.0\n")  # the default, written out
    c.write_text("# formatting and comments do not matter\noutput_hz   =   50.0\n")
    default = b.resolve_config(None)
    assert default[0] == ""
    assert b.resolve_config(str(a))[1] == b.resolve_config(str(c))[1] == default[1]
    c.write_text("output_hz = 25.0\n")
    assert b.resolve_config(str(c))[1] != default[1]
    c.write_text("output_hz = 25.0\nnot_a_key = 1\n")
    with pytest.raises(ValueError, match="not_a_key"):
        b.resolve_config(str(c))


def _result(path: str, errs: dict[str, list[float]], status: str = b.STATUS_DONE) -> b.LogResult:
    rows = {e: sorted(({"t_ns": i, "t_s": float(i), "actual_deg": 0.0, "measured_deg": v, "abs_error_deg": abs(v)}
                       for i, v in enumerate(vs)), key=lambda m: -m["abs_error_deg"]) for e, vs in errs.items()}
    return b.LogResult(path, b.log_name(path), status, evaluate={"n_truth": 3, "estimators": {}, "log": "x"},
                       abs_errors_deg={e: [abs(v) for v in vs] for e, vs in errs.items()}, worst_moments=rows,
                       timing_s={"work": random.random()})


def test_aggregate_statistics_and_ordering() -> None:
    rs = [_result("/l/a.mcap", {"fused": [0.12, -0.52, 0.23], "imu": [1.0]}),
          _result("/l/b.mcap", {"fused": [0.33, 0.33]}),
          b.LogResult("/l/c.mcap", "c-0", b.STATUS_FAILED, reason="LogOpenError: /l/c.mcap: bad magic")]
    agg = b.aggregate(rs)
    shuffled = rs[:]
    random.Random(3).shuffle(shuffled)
    assert b.aggregate(shuffled) == agg  # completion order never matters
    f = agg["estimators"]["fused"]
    pooled = [0.12, 0.52, 0.23, 0.33, 0.33]
    assert f["n"] == 5 and f["n_logs"] == 2
    assert f["mean_abs_deg"] == pytest.approx(sum(pooled) / 5, abs=ABS_TOL_DEG)
    assert f["max_abs_deg"] == pytest.approx(0.52, abs=ABS_TOL_DEG)
    assert f["min_abs_deg"] == pytest.approx(0.12, abs=ABS_TOL_DEG)
    assert f["percentiles_deg"]["p50"] == pytest.approx(0.33, abs=ABS_TOL_DEG)
    assert f["histogram"] == {"bin_deg": b.HIST_BIN_DEG, "counts": [0, 0, 1, 0, 1, 0, 2, 0, 0, 0, 1]}
    assert [w["input"] for w in agg["worst_logs"]["fused"]] == ["/l/b.mcap", "/l/a.mcap"]  # mean 0.33 > 0.29
    assert agg["worst_moments"]["fused"][0]["abs_error_deg"] == pytest.approx(0.52, abs=ABS_TOL_DEG)
    assert [m["input"] for m in agg["worst_moments"]["fused"][1:3]] == ["/l/b.mcap", "/l/b.mcap"]  # ties by path
    assert agg["failures"] == [{"input": "/l/c.mcap", "name": "c-0", "reason": "LogOpenError: /l/c.mcap: bad magic"}]
    assert agg["n_logs"] == 3 and agg["n_ok"] == 2 and agg["n_failed"] == 1
    assert "log" not in agg["logs"][0]  # evaluate's own path (differs per output folder) is left out
    assert "timing_s" not in json.dumps(agg)


def test_pages_are_part_of_complete(season: dict, tmp_path: Path) -> None:
    """With --pages the per-log report page is written and required: a missing page makes the log redo."""
    src = str(season["logs"][0])
    out = tmp_path / "out"
    first = b.run_batch([src], str(out), pages=True, show_progress=False)
    page = out / "logs" / b.log_name(src) / b.REPORT_DIR / "index.html"
    assert first["run"]["n_done"] == 1 and page.is_file()
    assert b.run_batch([src], str(out), show_progress=False)["run"]["n_skipped"] == 1  # pages not asked: up to date
    page.unlink()
    assert b.run_batch([src], str(out), pages=True, show_progress=False)["run"]["n_done"] == 1
    assert page.is_file()
    assert "report/index.html" in (out / "batch.html").read_text()


def test_aggregate_keeps_logs_without_truth_out_of_the_statistics() -> None:
    rs = [_result("/l/a.mcap", {"fused": [0.1, 0.3]}),
          b.LogResult("/l/n.mcap", "n-0", b.STATUS_SKIPPED, reason="no truth", no_truth=True),
          b.LogResult("/l/c.mcap", "c-0", b.STATUS_FAILED, reason="LogOpenError: bad magic")]
    agg = b.aggregate(rs)
    assert (agg["n_logs"], agg["n_ok"], agg["n_no_truth"], agg["n_failed"]) == (3, 1, 1, 1)
    assert agg["estimators"]["fused"]["n_logs"] == 1 and agg["estimators"]["fused"]["n"] == 2
    assert [lg["status"] for lg in agg["logs"]] == [b.LOG_EVALUATED, b.LOG_FAILED, b.LOG_NO_TRUTH]
    assert agg["no_truth"] == [{"input": "/l/n.mcap", "name": "n-0", "reason": "no truth"}]
    assert [f["input"] for f in agg["failures"]] == ["/l/c.mcap"]


def test_a_failure_reason_is_the_error_s_own_line() -> None:
    """fieldroll's own errors name the file, topic or field: their reason is that line (the reasons had begun
    "LogFormatError: ..."); any other exception keeps its class name, which a bare message would lose."""
    from logs.errors import LogFormatError

    assert b._one_line(LogFormatError("no IMU samples", path="/l/a.mcap")) == str(LogFormatError("no IMU samples",
                                                                                                path="/l/a.mcap"))
    assert not b._one_line(LogFormatError("no IMU samples", path="/l/a.mcap")).startswith("LogFormatError")
    assert b._one_line(KeyError("header")) == "KeyError: 'header'"
    assert b._one_line(RuntimeError("first\nsecond")) == "RuntimeError: first"
