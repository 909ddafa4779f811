"""`fieldroll register` (exact JSON keys of issue 3, exit codes); a smoke run of `fieldroll bench registration`."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from tools.cli import main

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
ROT_TOL_DEG = 0.05
KEYS_OK = ["ok", "detector", "rotation_deg", "matches", "inliers", "reprojection_rms_px", "homography", "time_ms"]
KEYS_CALIBRATED = ["roll_deg", "pitch_deg", "yaw_deg"]


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    d = tmp_path_factory.mktemp("reg")
    img = cv2.imread(str(DATA / "cwfid_carrot_field" / "images" / "002_image.png"))
    img = cv2.resize(img, (640, 477), interpolation=cv2.INTER_AREA)
    h, w = img.shape[:2]
    b = cv2.warpAffine(img, cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), -2.0, 1.0), (w, h))
    pa, pb, black = d / "a.png", d / "b.png", d / "black.png"
    cv2.imwrite(str(pa), img)
    cv2.imwrite(str(pb), b)
    cv2.imwrite(str(black), np.zeros_like(img))
    return pa, pb, black


def _run(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, dict]:
    rc = main(argv)
    return rc, json.loads(capsys.readouterr().out)


def test_register_json_uncalibrated(pair: tuple[Path, Path, Path], capsys: pytest.CaptureFixture[str]) -> None:
    pa, pb, _ = pair
    rc, out = _run(capsys, ["register", str(pa), str(pb), "--json"])
    assert rc == 0
    assert list(out) == KEYS_OK
    assert out["ok"] is True and out["detector"] == "orb"
    assert out["rotation_deg"] == pytest.approx(-2.0, abs=ROT_TOL_DEG)
    assert np.asarray(out["homography"]).shape == (3, 3)


def test_register_json_calibrated(pair: tuple[Path, Path, Path], capsys: pytest.CaptureFixture[str],
                                  tmp_path: Path) -> None:
    pa, pb, _ = pair
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"K": [[500, 0, 319.5], [0, 500, 238], [0, 0, 1]], "D": [0, 0, 0, 0, 0]}))
    rc, out = _run(capsys, ["register", str(pa), str(pb), "--camera-info", str(cam), "--json"])
    assert rc == 0
    assert list(out) == KEYS_OK[:3] + KEYS_CALIBRATED + KEYS_OK[3:]
    # default mount: a level camera looking along body x, so an image rotation is a body roll (sign: a
    # clockwise roll of the camera turns the content counter-clockwise, positive roll = right side down)
    assert out["roll_deg"] == pytest.approx(out["rotation_deg"], abs=ROT_TOL_DEG)


def test_register_failure_prints_json_and_exits_1(pair: tuple[Path, Path, Path],
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    pa, _, black = pair
    rc, out = _run(capsys, ["register", str(pa), str(black), "--json"])
    assert rc == 1
    assert out["ok"] is False and out["reason"]
    assert list(out)[:3] == ["ok", "reason", "detector"]
    assert out["rotation_deg"] is None  # NaN -> null


def test_register_bad_inputs(pair: tuple[Path, Path, Path], capsys: pytest.CaptureFixture[str],
                             tmp_path: Path) -> None:
    pa, pb, _ = pair
    assert main(["register", str(pa), str(tmp_path / "missing.png")]) == 1
    assert "missing.png" in capsys.readouterr().err
    tiny = tmp_path / "one.png"
    cv2.imwrite(str(tiny), np.full((1, 1), 128, np.uint8))
    assert main(["register", str(tiny), str(tiny)]) == 1  # before OpenCV's resize assertion (a traceback)
    err = capsys.readouterr().err.strip()
    assert err == f"fieldroll: error: {tiny}: 1x1 px is too small to register (at least 16x16)"
    assert main(["register", str(pa), str(pb), "--camera-pitch-deg", "nan"]) == 2
    assert "--camera-pitch-deg nan: must be a finite angle" in capsys.readouterr().err
    assert main(["register", str(pa), str(pb), "--camera-pitch-deg", "15"]) == 2  # without intrinsics: not ignored
    assert "give --camera-info" in capsys.readouterr().err
    (tmp_path / "notimg.png").write_bytes(b"not an image")
    rc, out = _run(capsys, ["register", str(pa), str(tmp_path / "notimg.png"), "--json"])  # JSON either way
    assert rc == 1 and out["ok"] is False and "notimg.png: not a readable image" in out["reason"]
    assert list(out)[:3] == ["ok", "reason", "detector"] and out["homography"][0] == [None, None, None]
    assert main(["register", str(pa), str(pb), "--detector", "nope"]) == 2  # bad usage (issue 2: exit 2)
    assert "nope" in capsys.readouterr().err
    for opt in (["--ratio", "5.0"], ["--max-features", "-3"]):  # the option named as typed (it had said "ratio: ...")
        assert main(["register", str(pa), str(pb), *opt]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"fieldroll: error: {opt[0]}: {opt[1]} must be")
    bad = tmp_path / "cam.json"
    bad.write_text('{"K": [1, 2, 3]}')
    assert main(["register", str(pa), str(pb), "--camera-info", str(bad)]) == 1
    assert "9" in capsys.readouterr().err
    bad.write_text("not json")  # says what it is not and what it takes (it had said "JSONDecodeError: ...")
    assert main(["register", str(pa), str(pb), "--camera-info", str(bad)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"fieldroll: error: {bad}: not a readable JSON camera info (") and "a .mcap log" in err
    assert "JSONDecodeError" not in err


def _camera_info_files(folder: Path, width: int, height: int) -> list[Path]:
    """The same intrinsics at ``width`` x ``height`` in each format ``--camera-info`` reads: a log, a ROS
    calibration YAML (image_width/image_height) and JSON (width/height, as in a CameraInfo message)."""
    from logs import contract as c
    from logs.writer import LogWriter

    K = [[500.0, 0.0, (width - 1) / 2], [0.0, 500.0, (height - 1) / 2], [0.0, 0.0, 1.0]]
    log, ros, js = folder / f"cam{width}.mcap", folder / f"cam{width}.yaml", folder / f"cam{width}.json"
    with LogWriter(log) as w:
        w.write_camera_info(c.TOPIC_CAMERA_INFO, 0, width, height, np.array(K))
    ros.write_text(f"image_width: {width}\nimage_height: {height}\ncamera_matrix:\n  rows: 3\n  cols: 3\n"
                   f"  data: {sum(K, [])}\ndistortion_coefficients:\n  data: [0, 0, 0, 0, 0]\n")
    js.write_text(json.dumps({"width": width, "height": height, "K": K, "D": [0, 0, 0, 0, 0]}))
    return [log, ros, js]


def test_register_refuses_camera_info_of_another_image_size(pair: tuple[Path, Path, Path], tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    """Intrinsics calibrated at 752x480 do not describe 640x477 images: one line naming the camera-info file and
    both sizes, exit 1, no angles (the reviewer got roll/pitch/yaw from the wrong model without a word)."""
    pa, pb, _ = pair
    for cam in _camera_info_files(tmp_path, 752, 480):
        assert main(["register", str(pa), str(pb), "--camera-info", str(cam)]) == 1, cam.suffix
        out, err = capsys.readouterr()
        assert out == ""
        assert err == (f"fieldroll: error: {cam}: camera info is for 752x480 images, {pa} is 640x477: use the "
                       "camera info of this camera at this resolution\n"), cam.suffix
    bad = tmp_path / "bad_size.json"
    bad.write_text(json.dumps({"width": "752", "height": 480, "K": [500, 0, 320, 0, 500, 240, 0, 0, 1]}))
    assert main(["register", str(pa), str(pb), "--camera-info", str(bad)]) == 1
    assert capsys.readouterr().err == (f"fieldroll: error: {bad}: image width and height must be integers >= 0, "
                                       "got '752' and 480\n")


def test_register_uses_camera_info_of_the_image_size(pair: tuple[Path, Path, Path], tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    pa, pb, _ = pair
    for cam in _camera_info_files(tmp_path, 640, 477):
        rc, out = _run(capsys, ["register", str(pa), str(pb), "--camera-info", str(cam), "--json"])
        assert rc == 0 and out["roll_deg"] == pytest.approx(out["rotation_deg"], abs=ROT_TOL_DEG), cam.suffix


GEOTIFF = DATA / "scene_matching" / "georef_rasters_geoapi" / "UTM2GTIF.tiff"  # 4 GeoTIFF tags libtiff warns about


@pytest.fixture
def opencv_warns() -> object:
    """OpenCV at its default log level, as when it was imported before the command ran (the CLI's environment
    setting only acts on a later import); the level is put back afterwards."""
    log = cv2.utils.logging
    before = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_WARNING)
    yield log
    log.setLogLevel(before)


def test_opencv_warnings_stay_off_stderr_unless_verbose(opencv_warns: Any, capfd: pytest.CaptureFixture[str]) -> None:
    """OpenCV's "[ WARN:0@...] ... TIFF_Warning" lines (libtiff on every GeoTIFF tag) are not fieldroll's output:
    stderr stays empty, and OpenCV's level is as it was after the command; -v shows them."""
    assert main(["register", str(GEOTIFF), str(GEOTIFF)]) == 0
    out, err = capfd.readouterr()
    assert out.startswith("rotation +0.000 deg") and err == ""
    assert opencv_warns.getLogLevel() == opencv_warns.LOG_LEVEL_WARNING
    assert main(["register", str(GEOTIFF), str(GEOTIFF), "-v"]) == 0
    assert "TIFF_Warning" in capfd.readouterr().err
    assert main(["-v", "register", str(GEOTIFF), str(GEOTIFF)]) == 0  # -v before the command works too
    assert "TIFF_Warning" in capfd.readouterr().err


def test_bench_registration_smoke(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    imgs = [str(DATA / "maize_croprow_video" / "images" / "test_1289.jpg"),
            str(DATA / "cwfid_carrot_field" / "images" / "003_image.png")]
    rc = main(["bench", "registration", "--images", *imgs, "--runs", "2", "--detectors", "orb", "--ratios",
               "--sections", "paper", "--json", "--out", str(tmp_path)])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    res = out["paper"]["orb"]
    assert len(res) == 13  # rotation + 4 scales + 4 noise densities + 4 brightness changes
    for cond in res.values():
        assert cond["runs"] == 2
        assert cond["failures"] + cond["registered"] == 2
        if cond["registered"]:
            assert math.isfinite(cond["mae_deg"])
    assert (tmp_path / "registration.json").exists() and (tmp_path / "fig6_scale.png").exists()


def test_an_opencv_error_is_one_line_without_a_traceback() -> None:
    """The CLI's last resort for inputs OpenCV refuses (cv2.error): one line, OpenCV's source path left out."""
    from tools.cli import _is_opencv_error, _opencv_message

    with pytest.raises(cv2.error) as e:
        cv2.resize(np.zeros((4, 4), np.uint8), (0, 0), fx=0.0, fy=0.0)
    assert _is_opencv_error(e.value) and not _is_opencv_error(ValueError("x"))
    msg = _opencv_message(e.value)
    assert "\n" not in msg and ".cpp" not in msg and "resize" in msg, msg
