"""Reports: a replayed simulated log gives a self-contained page whose numbers equal `fieldroll evaluate --json`."""

import json
import subprocess
import sys

import pytest

from tools.evaluate import evaluate_log
from tools.replay import replay
from tools.report import write_report
from tools.simulator import SimConfig, simulate


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    d = tmp_path_factory.mktemp("report")
    raw, out = d / "f.mcap", d / "f_replayed.mcap"
    simulate(SimConfig(duration_s=8.0, seed=3), raw)
    replay(str(raw), str(out))
    return out


def test_report_files_and_numbers_equal_evaluate(replayed, tmp_path):
    res = write_report([str(replayed)], str(tmp_path / "r"))
    index = tmp_path / "r" / "index.html"
    assert index.is_file() and (tmp_path / "r" / "report.json").is_file()
    pngs = sorted((tmp_path / "r").glob("*.png"))
    assert {p.stem.split("_")[-1] for p in pngs} >= {"roll", "error", "health"}
    page = index.read_text()
    assert page.count("data:image/png;base64,") == len(pngs), "every figure is embedded (opens offline)"
    assert "src='http" not in page and 'src="http' not in page
    assert "Table 1" in page and "Average error" in page
    numbers = json.loads((tmp_path / "r" / "report.json").read_text())
    cli = subprocess.run([sys.executable, "-m", "tools.cli", "evaluate", str(replayed), "--json"],
                         capture_output=True, text=True, check=True)
    assert numbers["logs"][0]["evaluate"] == json.loads(cli.stdout)
    assert res["numbers"]["logs"][0]["evaluate"]["n_truth"] == evaluate_log(str(replayed))["n_truth"]


def test_table1_rows_match_truth_points(replayed, tmp_path):
    res = write_report([str(replayed)], str(tmp_path / "r"))
    ev = res["numbers"]["logs"][0]["evaluate"]
    table = res["numbers"]["logs"][0]["table1"]["fused"]
    errs = [r["abs_error_deg"] for r in table]
    assert len(table) == ev["estimators"]["fused"]["n"]
    assert max(errs) == pytest.approx(ev["estimators"]["fused"]["max_abs_deg"], abs=1e-6)
    assert sum(errs) / len(errs) == pytest.approx(ev["estimators"]["fused"]["mean_abs_deg"], abs=1e-6)


def test_report_folder_is_never_overwritten_without_force_and_appears_only_when_complete(replayed, tmp_path):
    """Issue 8's output rules for the report folder: an existing one is kept unless --force; with --force it is
    replaced as a whole (no stale figures of another log); a failure on any log leaves no folder at all; a folder
    holding other files is never replaced."""
    from logs.errors import LogError
    from tools.cli import main

    out = tmp_path / "r"
    assert main(["report", str(replayed), "-o", str(out)]) == 0
    stale = out / "other_roll.png"
    stale.write_bytes(b"an earlier report's figure")
    before = (out / "index.html").read_bytes()
    assert main(["report", str(replayed), "-o", str(out)]) == 1  # exists, no --force
    assert (out / "index.html").read_bytes() == before and stale.exists()
    assert main(["report", str(replayed), "-o", str(out), "--force"]) == 0
    assert not stale.exists() and (out / "index.html").is_file()
    # a bad log among the inputs: no folder, no temporary folder
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap")
    with pytest.raises(LogError, match="bad.mcap"):
        write_report([str(replayed), str(bad)], str(tmp_path / "r2"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.mcap", "r"]
    # --force replaces only a report's own files
    (out / "notes.txt").write_text("mine")
    with pytest.raises(LogError, match="not a fieldroll report \\(notes.txt\\)"):
        write_report([str(replayed)], str(out), force=True)
    assert (out / "notes.txt").read_text() == "mine" and (out / "index.html").is_file()


def test_a_failed_swap_puts_the_earlier_report_back(replayed, tmp_path, monkeypatch):
    """The reviewer: an error (or Ctrl-C) between the two renames of --force had left only OUT.old-PID."""
    import os

    import tools.report as rp

    out = tmp_path / "r"
    write_report([str(replayed)], str(out))
    before = (out / "index.html").read_bytes()
    real = os.replace
    calls = []

    def flaky(src, dst):  # the second rename (new report into place) is interrupted
        calls.append((src, dst))
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(src, dst)

    monkeypatch.setattr(rp.os, "replace", flaky)
    with pytest.raises(KeyboardInterrupt):
        write_report([str(replayed)], str(out), force=True)
    monkeypatch.setattr(rp.os, "replace", real)
    assert (out / "index.html").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]  # no .tmp-PID, no .old-PID


def test_two_logs_of_one_name_keep_both_figure_sets_and_a_raw_log_is_refused(replayed, tmp_path):
    """The second audit: d1/x.mcap and d2/x.mcap had written one set of PNGs (the second over the first); a log
    never replayed gave an empty report with exit 0 (evaluate refuses it)."""
    import shutil

    from logs.errors import LogError

    a, b = tmp_path / "d1" / "x.mcap", tmp_path / "d2" / "x.mcap"
    for p in (a, b):
        p.parent.mkdir()
        shutil.copy(replayed, p)
    res = write_report([str(a), str(b)], str(tmp_path / "r"))
    pngs = sorted(p.name for p in (tmp_path / "r").glob("*.png"))
    assert {n.split("_")[0] for n in pngs} == {"x", "x-2"} and len(res["files"]) == 2 + len(pngs)
    raw = tmp_path / "raw.mcap"
    simulate(SimConfig(duration_s=2.0, seed=1), raw)
    with pytest.raises(LogError, match="raw.mcap: no estimator output in this log"):
        write_report([str(raw)], str(tmp_path / "r3"))
    assert not (tmp_path / "r3").exists()


def test_a_missing_parent_folder_is_refused_and_not_created(replayed, tmp_path, monkeypatch, capsys):
    """As replay, simulate and import refuse an output in a missing folder: a typo in the parent creates no new
    tree (the report folder itself is created, as always). One line naming the output and the missing folder."""
    from tools.cli import main

    out = tmp_path / "nodir" / "sub"
    assert main(["report", str(replayed), "-o", str(out)]) == 1
    assert capsys.readouterr().err == f"fieldroll: error: {out}: output folder {tmp_path / 'nodir'} does not exist\n"
    assert sorted(tmp_path.iterdir()) == []
    monkeypatch.chdir(tmp_path)
    assert main(["report", str(replayed), "-o", "here"]) == 0  # a relative name in the current folder
    assert (tmp_path / "here" / "index.html").is_file()
