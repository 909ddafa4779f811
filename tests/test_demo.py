"""``fieldroll demo``: one JSON object with --json, and an earlier demo's outputs kept unless --force (issue 8)."""

import json
from pathlib import Path

import pytest

from tools.cli import main


def test_demo_json_is_one_object_and_an_earlier_demo_is_kept_without_force(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "d"
    assert main(["demo", "-o", str(out), "--duration-s", "6", "--json"]) == 0
    cap = capsys.readouterr()
    doc = json.loads(cap.out)  # the whole of stdout: the replay's own lines went to stderr
    assert set(doc["estimators"]) == {"vision", "imu", "fused", "smoothed"}
    assert "wrote" in cap.err and Path(doc["report"]).is_file()
    log = out / "field.mcap"
    before = log.stat().st_mtime_ns
    assert main(["demo", "-o", str(out), "--duration-s", "6"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("pass --force to overwrite") and str(log) in err[0]
    assert log.stat().st_mtime_ns == before
    assert main(["demo", "-o", str(out), "--duration-s", "6", "--force"]) == 0
    assert "vision only, field test" in capsys.readouterr().out
    assert main(["demo", "-o", str(tmp_path / "e"), "--duration-s", "nan"]) == 2  # bad usage, before any work
    assert "duration_s = nan" in capsys.readouterr().err and not (tmp_path / "e").exists()
