"""Scene matching (seed 001): georeference, the MLP edge network, and semi-synthetic registration of real
rasters (known similarity transforms), the real UAV pairs, failures with reasons, and the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from vision import detectors, edges, scene

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "scene_matching"
SPOT = DATA / "georef_rasters_geoapi" / "UTM2GTIF.tiff"
ORTHO = DATA / "georef_rasters_geoapi" / "Ortho-DroneMapper_center100.tif"
FARM = DATA / "dji_oblique_farmland_projectimagetomap" / "dji_0027_on_map.tif"
PAIRS = DATA / "uav_nadir_consecutive_pairs"

CENTER_TOL_PX = 1.0  # hybrid centre error, reference px (goal: mean <= 1.5)
ROT_TOL_DEG = 0.5
SCALE_TOL = 0.01  # relative
EDGE_CENTER_TOL_PX = 2.0  # translation-only correlation methods, aligned images
WORLD_TOL_M = 1e-6
# Real pair D (640x480, terraced mountains): a similarity is only an approximation (parallax), so the forward
# and backward fits disagree by a few px; measured 0.4-8.8 px over all pairs and matcher variants (brute
# force, FLANN 32/64/128 checks). A wrong match is off by tens to hundreds of px.
ROUNDTRIP_TOL_PX = 10.0
PAIR_ROT_TOL_DEG = 1.0
PAIR_SCALE_TOL = 0.02


@pytest.fixture(scope="module")
def spot() -> scene.Reference:
    return scene.load_reference(SPOT)


def _moving(src: np.ndarray, f: float, angle_deg: float, cx: float, cy: float, size: tuple[int, int],
            photometric: np.random.Generator | None = None) -> np.ndarray:
    """Moving image = reference turned by angle (CCW as displayed) and magnified f times about (cx, cy)."""
    W, H = size
    M = cv2.getRotationMatrix2D((cx, cy), angle_deg, f)
    M[:, 2] += [(W - 1) / 2.0 - cx, (H - 1) / 2.0 - cy]
    img = cv2.warpAffine(src, M, (W, H), flags=cv2.INTER_LINEAR)
    if photometric is not None:
        r = photometric
        noisy = img.astype(np.float32) * r.uniform(0.7, 1.3) + r.uniform(-30, 30) + r.normal(0, 8, img.shape)
        img = np.clip(noisy, 0, 255).astype(np.uint8)
    return img


# ------------------------------------------------------------------------------------------- georeference
def test_geotiff_georeference_spot(spot: scene.Reference) -> None:
    g = spot.geo
    assert g is not None and g.crs == "EPSG:26716"
    # tie point (444650, 4640510) is the top-left corner (PixelIsArea); pixel (0, 0) centre is 5 m inside
    assert g.pixel_to_world(0.0, 0.0) == pytest.approx((444655.0, 4640505.0), abs=WORLD_TOL_M)
    assert g.pixel_to_world(-0.5, -0.5) == pytest.approx((444650.0, 4640510.0), abs=WORLD_TOL_M)
    assert g.pixel_to_world(10.0, 20.0) == pytest.approx((444755.0, 4640305.0), abs=WORLD_TOL_M)
    assert spot.shape == (929, 699) and spot.mask is None


def test_geotiff_crs_and_nodata_of_other_rasters() -> None:
    ortho = scene.load_reference(ORTHO)
    assert ortho.geo is not None and ortho.geo.crs == "EPSG:32613"
    import tifffile  # the pixel size as the file's ModelPixelScale tag states it, read independently

    with tifffile.TiffFile(ORTHO) as tif:
        scale_x_m = tif.pages[0].tags["ModelPixelScaleTag"].value[0]
    assert ortho.geo.a == pytest.approx(scale_x_m) and 0.01 < scale_x_m < 1.0
    farm = scene.load_reference(FARM)  # LZW: pixels via OpenCV, tags via tifffile
    assert farm.geo is not None and farm.geo.crs == "EPSG:32632" and farm.geo.a == pytest.approx(0.1)
    assert farm.mask is not None and 0.3 < float(np.mean(farm.mask > 0)) < 0.7  # GDAL_NODATA = 0 triangle


def test_world_file_round_trip_and_override(tmp_path: Path) -> None:
    geo = scene.GeoTransform(0.5, 0.1, 1000.0, -0.05, -0.5, 2000.0)
    wf = tmp_path / "ref.tfw"
    scene.write_world_file(wf, geo)
    lines = wf.read_text().split()
    assert [float(v) for v in lines] == [0.5, -0.05, 0.1, -0.5, 1000.0, 2000.0]  # ESRI order A, D, B, E, C, F
    back = scene.read_world_file(wf)
    assert (back.a, back.b, back.c, back.d, back.e, back.f) == (0.5, 0.1, 1000.0, -0.05, -0.5, 2000.0)
    xw, yw = back.pixel_to_world(12.0, 34.0)
    assert back.world_to_pixel(xw, yw) == pytest.approx((12.0, 34.0), abs=1e-9)
    # an explicit world file wins over the GeoTIFF tags (the CRS of the tags is kept)
    ref = scene.load_reference(SPOT, world=wf)
    assert ref.geo is not None and ref.geo.a == 0.5 and ref.geo.crs == "EPSG:26716"
    # a sidecar beside a PNG is found automatically
    png = tmp_path / "ref.png"
    cv2.imwrite(str(png), spot_pixels())
    scene.write_world_file(tmp_path / "ref.pgw", geo)
    assert scene.load_reference(png).geo == geo


def spot_pixels() -> np.ndarray:
    return scene.load_reference(SPOT).gray


def test_bad_world_file_names_the_file(tmp_path: Path) -> None:
    wf = tmp_path / "bad.jgw"
    wf.write_text("1\n0\n0\n-1\n5\n")
    with pytest.raises(ValueError, match="bad.jgw"):
        scene.read_world_file(wf)
    for txt in ("nan\n0\n0\n-1\n5\n6\n", "0\n0\n0\n0\n5\n6\n"):  # NaN / zero pixel size: "world (nan, ...)" before
        wf.write_text(txt)
        with pytest.raises(ValueError, match=r"bad\.jgw: georeference .* is not a finite, invertible"):
            scene.read_world_file(wf)


# ---------------------------------------------------------------------------------------------------- MLP
def test_mlp_training_is_deterministic_and_reproduces_shipped_weights() -> None:
    w = edges.train_mlp()
    shipped = edges.load_mlp()
    for a, b in ((w.W1, shipped.W1), (w.b1, shipped.b1), (w.W2, shipped.W2), (w.b2, shipped.b2)):
        assert np.array_equal(a, b)
    assert w.W1.shape == (18, 9) and w.W2.shape == (2, 18)
    assert w.final_grad < edges.MlpTrainConfig().min_grad  # stopped by the paper's gradient criterion
    X, labels = edges.training_patterns()
    assert X.shape == (26, 9) and int(labels.sum()) == 24
    lut = edges.mlp_lookup_table(w)
    codes = ((X > 0).astype(int) << np.arange(9)).sum(1)
    assert np.array_equal(lut[codes], labels == 1)  # all 26 training patterns classified correctly


def test_mlp_edges_mark_both_sides_of_a_step() -> None:
    img = np.zeros((20, 30), np.uint8)
    img[:, 15:] = 200
    e = edges.mlp_edges(img)
    assert e[:, 14].all() and e[:, 15].all()  # the 3x3 window straddles the step on both sides
    assert not e[:, :13].any() and not e[:, 17:].any()


# ------------------------------------------------------------------------------------------- registration
def test_hybrid_recovers_rotated_scaled_noisy_crops_of_spot(spot: scene.Reference) -> None:
    rng = np.random.default_rng(11)
    for _ in range(3):
        f, a = rng.uniform(2, 3), rng.uniform(-10, 10)
        cx, cy = rng.uniform(200, 320), rng.uniform(200, 750)
        mov = _moving(spot.gray, f, a, cx, cy, (640, 480), photometric=rng)
        r = scene.match_scene(spot, mov, scale=1.0 / f)
        assert r.ok, r.reason
        assert math.hypot(r.center_px[0] - cx, r.center_px[1] - cy) <= CENTER_TOL_PX
        assert math.degrees(r.rotation_rad) == pytest.approx(a, abs=ROT_TOL_DEG)
        assert r.scale == pytest.approx(1.0 / f, rel=SCALE_TOL)
        assert r.world == pytest.approx(spot.geo.pixel_to_world(*r.center_px))
        assert r.inliers >= 10 and r.method == "hybrid"


def test_hybrid_on_half_resolution_farm_reference_with_detail_it_lacks() -> None:
    """The reference is the farm raster at half resolution; the moving image comes from the full raster
    (2-3x finer than the reference, grass texture the reference does not resolve)."""
    farm = scene.load_reference(FARM)
    half = cv2.resize(farm.gray, (429, 437), interpolation=cv2.INTER_AREA)
    sx, sy = 429 / 858, 437 / 874
    mask = cv2.resize(farm.mask, (429, 437), interpolation=cv2.INTER_NEAREST)
    ref = scene.reference_from_array(half, mask=mask, name="farm-half")
    rng = np.random.default_rng(3)
    for cx_full, cy_full in ((500.0, 250.0), (560.0, 330.0)):
        f_full, a = rng.uniform(1.0, 1.5), rng.uniform(-10, 10)
        mov = _moving(farm.gray, f_full, a, cx_full, cy_full, (320, 240), photometric=rng)
        r = scene.match_scene(ref, mov, scale=1.0 / (f_full / sx))
        assert r.ok, r.reason
        cx, cy = (cx_full + 0.5) * sx - 0.5, (cy_full + 0.5) * sy - 0.5
        assert math.hypot(r.center_px[0] - cx, r.center_px[1] - cy) <= CENTER_TOL_PX
        assert math.degrees(r.rotation_rad) == pytest.approx(a, abs=ROT_TOL_DEG)


@pytest.mark.parametrize("method", edges.EDGE_METHODS)
def test_edge_correlation_methods_find_aligned_crops(spot: scene.Reference, method: str) -> None:
    mov = _moving(spot.gray, 2.5, 0.0, 260.0, 420.0, (640, 480))
    r = scene.match_scene(spot, mov, scale=0.4, method=method)
    assert r.ok, r.reason
    assert math.hypot(r.center_px[0] - 260.0, r.center_px[1] - 420.0) <= EDGE_CENTER_TOL_PX
    assert r.rotation_rad == 0.0 and r.inliers == 0 and 0.15 <= r.score <= 1.0


def test_keypoint_methods_match_or_say_why(spot: scene.Reference) -> None:
    ref = scene.reference_from_array(spot.gray[350:750, 50:450], name="spot-crop")  # 400x400: keeps MSER fast
    cx, cy = 200.0, 200.0
    mov = _moving(ref.gray, 2.2, 5.0, cx, cy, (480, 360))
    for method in scene.KEYPOINT_METHODS:
        r = scene.match_scene(ref, mov, scale=1 / 2.2, method=method)
        if method not in detectors.available():
            assert not r.ok and "not in this build" in r.reason
        elif method in ("sift", "orb", "surf"):
            assert r.ok, (method, r.reason)
            assert math.hypot(r.center_px[0] - cx, r.center_px[1] - cy) <= CENTER_TOL_PX
        else:  # other detectors: a result either way, never an exception; a success must be right
            assert r.ok or r.reason
            if r.ok:
                assert math.hypot(r.center_px[0] - cx, r.center_px[1] - cy) <= 5.0


def test_featureless_and_tiny_images_fail_with_reasons(spot: scene.Reference) -> None:
    flat = np.full((480, 640), 120, np.uint8)
    for method in ("hybrid", "sobel", "sift"):
        r = scene.match_scene(spot, flat, scale=0.4, method=method)
        assert not r.ok and r.reason and r.T_ref_from_moving is None and r.world is None
        assert all(math.isnan(v) for v in r.center_px)
    r = scene.match_scene(spot, np.zeros((20, 20), np.uint8), scale=0.2)
    assert not r.ok and "too small" in r.reason
    with pytest.raises(ValueError, match="unknown scene-matching method"):
        scene.match_scene(spot, flat, method="vgg19")
    with pytest.raises(ValueError, match="scale"):
        scene.match_scene(spot, flat, scale=-1.0)


def test_reference_features_are_cached(spot: scene.Reference) -> None:
    scene.prepare_reference(spot, "sobel")
    a = scene._edge_reference(spot, "sobel")
    assert scene._edge_reference(spot, "sobel") is a
    other = scene.reference_from_array(spot.gray[:500], name="top")
    assert other.key != spot.key and scene._edge_reference(other, "sobel") is not a


def test_real_uav_pair_is_consistent_both_ways() -> None:
    img1, img2 = scene.load_moving(PAIRS / "D1.JPG"), scene.load_moving(PAIRS / "D2.JPG")
    h, w = img1.shape
    crop = (slice(h // 4, h // 4 + h // 2), slice(w // 4, w // 4 + w // 2))
    C = np.array([[1, 0, w // 4], [0, 1, h // 4], [0, 0, 1.0]])
    fwd = scene.match_scene(scene.reference_from_array(img1), img2[crop])
    bwd = scene.match_scene(scene.reference_from_array(img2), img1[crop])
    assert fwd.ok and bwd.ok, (fwd.reason, bwd.reason)
    assert fwd.inliers >= 50 and bwd.inliers >= 50
    assert math.degrees(fwd.rotation_rad + bwd.rotation_rad) == pytest.approx(0.0, abs=PAIR_ROT_TOL_DEG)
    assert fwd.scale * bwd.scale == pytest.approx(1.0, abs=PAIR_SCALE_TOL)
    T12 = fwd.T_ref_from_moving @ np.linalg.inv(C)
    T21 = bwd.T_ref_from_moving @ np.linalg.inv(C)
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0, 1.0])
    assert float(np.hypot(*((T21 @ T12 @ c) - c)[:2])) <= ROUNDTRIP_TOL_PX


# ---------------------------------------------------------------------------------------------------- CLI
def test_cli_json_and_exit_codes(tmp_path: Path, spot: scene.Reference, capsys: pytest.CaptureFixture[str]) -> None:
    from tools.cli import main

    mov = tmp_path / "uav.png"
    cv2.imwrite(str(mov), _moving(spot.gray, 2.5, -4.0, 250.0, 500.0, (640, 480)))
    assert main(["scene-match", str(SPOT), str(mov), "--scale", "0.4", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"ok", "reason", "method", "center_px", "world", "crs", "rotation_deg", "scale", "score",
                        "time_ms"}
    assert out["ok"] and out["crs"] == "EPSG:26716" and out["rotation_deg"] == pytest.approx(-4.0, abs=ROT_TOL_DEG)
    assert out["world"] == pytest.approx([444655.0 + 10 * 250.0, 4640505.0 - 10 * 500.0], abs=10 * CENTER_TOL_PX)
    flat = tmp_path / "flat.png"
    cv2.imwrite(str(flat), np.full((480, 640), 90, np.uint8))
    assert main(["scene-match", str(SPOT), str(flat), "--scale", "0.4", "--json"]) == 1
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] is False and out["reason"] and out["center_px"] == [None, None] and out["world"] is None
    assert main(["scene-match", str(SPOT), str(tmp_path / "missing.png")]) == 1
    assert "missing.png" in capsys.readouterr().err
    assert main(["scene-match", str(SPOT), str(flat), "--scale", "1e6"]) == 2  # bad usage (OpenCV ran out of memory)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "larger than 16384 px on a side" in err[0], err


def test_bench_trials_carry_the_true_transform() -> None:
    """The benchmark's semi-synthetic truth (moving image cut from the full raster, half-resolution
    reference) agrees with an independent registration to well under a pixel."""
    from tools.bench.scene import make_trials

    ref, trials = make_trials("spot", "half", "rotated", 2, np.random.default_rng(1))
    for t in trials:
        assert t.moving.shape == (240, 320) and 1 / 3 <= t.scale <= 1 / 2 and abs(t.rotation_deg) <= 10.0
        r = scene.match_scene(ref, t.moving, scale=t.scale)
        assert r.ok, r.reason
        assert math.hypot(r.center_px[0] - t.center_px[0], r.center_px[1] - t.center_px[1]) <= CENTER_TOL_PX
        assert math.degrees(r.rotation_rad) == pytest.approx(t.rotation_deg, abs=ROT_TOL_DEG)
