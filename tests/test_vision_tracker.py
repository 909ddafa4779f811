"""Calibrated registration roll on simulator frames (exact poses) and the streaming tracker."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from fusion.conventions import NS_PER_S, euler_from_R
from tools.simulator import SimConfig, Trajectory, camera_mount, render_ground_view, texture_for
from vision.config import TrackerConfig
from vision.register import register_pair
from vision.tracker import RollTracker

ROLL_TOL_DEG = 0.05  # the goal for the roll change between frame and keyframe
DELTA_MEDIAN_TOL_DEG = 0.02
CFG = SimConfig(duration_s=12.0, seed=3, vibration=1.0)
SHORTCUT_FRAMES = 14  # 2.8 s at 5 Hz: the keyframe changes as its ground leaves the view


@pytest.fixture(scope="module")
def sim() -> tuple[Trajectory, np.ndarray, list[tuple[int, np.ndarray]]]:
    """Ten frames at 5 Hz rendered at exact poses (2 s of driving over uneven ground)."""
    traj = Trajectory(CFG)
    tex = texture_for(CFG)
    frames = []
    for i in range(10):
        t_s = 1.0 + 0.2 * i
        R_wc, p_wc = traj.camera_pose(t_s)
        bgr = render_ground_view(tex, CFG.K(), R_wc, p_wc, CFG.width_px, CFG.height_px)
        frames.append((int(CFG.start_ns + round(t_s * NS_PER_S)), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)))
    R_bo, _ = camera_mount(CFG)
    return traj, R_bo, frames


def _truth(traj: Trajectory, t_ns: int) -> np.ndarray:
    return traj.sample([(t_ns - CFG.start_ns) / NS_PER_S]).R_world_from_body[0]


def test_calibrated_pair_on_simulator_frames(sim: tuple) -> None:
    traj, R_bo, frames = sim
    for i, j in [(0, 1), (0, 2), (4, 6)]:
        (ta, ga), (tb, gb) = frames[i], frames[j]
        kin = traj.sample([(ta - CFG.start_ns) / NS_PER_S])
        r = register_pair(ga, gb, K=CFG.K(), R_body_from_cam=R_bo,
                          attitude_a_rad=(float(kin.roll_inst_rad[0]), float(kin.pitch_inst_rad[0])))
        assert r.ok, r.reason
        want = np.degrees(euler_from_R(_truth(traj, ta).T @ _truth(traj, tb)))
        got = np.degrees([r.roll_rad, r.pitch_rad, r.yaw_rad])
        np.testing.assert_allclose(got, want, atol=ROLL_TOL_DEG)


def test_keyframe_tracker_follows_the_roll(sim: tuple) -> None:
    traj, R_bo, frames = sim
    kin0 = traj.sample([(frames[0][0] - CFG.start_ns) / NS_PER_S])
    tr = RollTracker(TrackerConfig(), K=CFG.K(), D=None, image_size=(640, 480), R_base_from_optical=R_bo,
                     initial_roll_rad=float(kin0.roll_inst_rad[0]), initial_pitch_rad=float(kin0.pitch_inst_rad[0]))
    deltas, ids = [], []
    for t_ns, g in frames:
        m = tr.feed(t_ns, g)
        assert m.ok, m.reason
        assert m.t_ns == t_ns and m.method.startswith("keyframe-homography")
        assert m.var_rad2 > 0 and math.isfinite(m.var_rad2)
        R_true = _truth(traj, t_ns)
        roll_true = euler_from_R(R_true)[0]
        assert math.degrees(m.roll_rad - roll_true) == pytest.approx(0.0, abs=ROLL_TOL_DEG)
        if m.keyframe_t_ns != t_ns:
            d_true = euler_from_R(_truth(traj, m.keyframe_t_ns).T @ R_true)[0]
            deltas.append(math.degrees(m.delta_roll_rad - d_true))
            assert m.inliers >= TrackerConfig().register.min_inliers
            assert m.keyframe_age_s == pytest.approx((t_ns - m.keyframe_t_ns) / NS_PER_S)
        ids.append(m.keyframe_id)
    assert len(deltas) >= 8
    assert np.median(np.abs(deltas)) <= DELTA_MEDIAN_TOL_DEG
    assert ids == sorted(ids)  # keyframe ids only grow


def test_failures_are_results_and_tracking_resumes(sim: tuple) -> None:
    _, R_bo, frames = sim
    tr = RollTracker(TrackerConfig(max_failures_before_reset=2), K=CFG.K(), D=None, image_size=(640, 480),
                     R_base_from_optical=R_bo)
    assert tr.feed(*frames[0]).ok
    black = np.zeros((480, 640), np.uint8)
    for k in range(4):
        m = tr.feed(frames[0][0] + (k + 1) * 1000, black)
        assert not m.ok and m.reason and math.isnan(m.roll_rad)
    sky = tr.feed(frames[1][0], frames[1][1], attitude_hint=(0.0, -1.3))  # nose up 75 deg: camera sees sky
    assert not sky.ok and "no ground" in sky.reason
    m = tr.feed(*frames[1])
    assert m.ok, m.reason
    with pytest.raises(ValueError, match="size"):
        tr.feed(frames[2][0], np.zeros((10, 10), np.uint8))


def test_paper_mode_accumulates_inplane_angles(sim: tuple) -> None:
    traj, R_bo, frames = sim
    tr = RollTracker(TrackerConfig(mode="paper", paper_t2_s=1.0), K=None, D=None, image_size=(640, 480),
                     R_base_from_optical=R_bo, initial_roll_rad=0.01)
    total, loops = 0.01, set()
    for t_ns, g in frames:
        m = tr.feed(t_ns, g)
        assert m.ok, m.reason
        assert m.method.startswith("paper-")
        assert math.isnan(m.pitch_rad)  # uncalibrated: roll only
        total += m.extra.get("rotation_rad", 0.0)
        assert m.roll_rad == pytest.approx(total, abs=1e-12)  # delta_i = delta_{i-1} + theta_i
        loops.add(m.keyframe_id)
    assert len(loops) >= 2  # a new original image every T2


def test_keyframe_mode_needs_intrinsics() -> None:
    with pytest.raises(ValueError, match="intrinsics"):
        RollTracker(TrackerConfig(), K=None, D=None, image_size=(640, 480), R_base_from_optical=np.eye(3))
    with pytest.raises(ValueError, match="mode"):
        TrackerConfig(mode="slam")
    for bad in (0, 101, 2.5):
        with pytest.raises(ValueError, match="predict_coarse_iterations"):
            TrackerConfig(predict_coarse_iterations=bad)  # type: ignore[arg-type]
    for bad in (-1, 1.5):  # 1.5 would become 1 level in the first pass and 0 in the half-resolution one
        with pytest.raises(ValueError, match="predict_levels"):
            TrackerConfig(predict_levels=bad)  # type: ignore[arg-type]
    for bad in (-1, 4, 0.5):
        with pytest.raises(ValueError, match="predict_refine_passes"):
            TrackerConfig(predict_refine_passes=bad)  # type: ignore[arg-type]
    # the half-resolution first pass only seeds a full-resolution pass: without one it would set the accuracy
    with pytest.raises(ValueError, match="predict_coarse_half.*predict_refine_passes >= 1"):
        TrackerConfig(predict_coarse_half=True, predict_refine_passes=0)
    assert TrackerConfig(predict_coarse_half=True).predict_coarse_half
    for bad in (0, 3, 8, -2):
        with pytest.raises(ValueError, match="downsample"):
            TrackerConfig(downsample=bad)
    with pytest.raises(ValueError, match="max_tilt_change_rad"):
        TrackerConfig(max_tilt_change_rad=math.nan)
    with pytest.raises(ValueError, match="cannot be downsampled"):
        RollTracker(TrackerConfig(downsample=4), K=CFG.K(), D=None, image_size=(3, 480), R_base_from_optical=np.eye(3))


@pytest.mark.parametrize("downsample", [1, 2])
def test_predicted_tracking_keeps_the_keyframe(sim: tuple, downsample: int) -> None:
    """2 s of driving: the predicted path holds one keyframe (the global ratio test changed it every ~2
    frames), registering frames without detecting them, at the same accuracy; on the frames as rendered and on
    frames shrunk to half their size (``TrackerConfig.downsample``: intrinsics and corner grid scaled with them)."""
    traj, R_bo, frames = sim
    kin0 = traj.sample([(frames[0][0] - CFG.start_ns) / NS_PER_S])
    ids: dict[bool, list[int]] = {}
    for predict in (True, False):
        tr = RollTracker(TrackerConfig(predict=predict, downsample=downsample), K=CFG.K(), D=None,
                         image_size=(640, 480), R_base_from_optical=R_bo, initial_roll_rad=float(kin0.roll_inst_rad[0]),
                         initial_pitch_rad=float(kin0.pitch_inst_rad[0]))
        ids[predict] = []
        for k, (t_ns, g) in enumerate(frames):
            m = tr.feed(t_ns, g)
            assert m.ok, m.reason
            ids[predict].append(m.keyframe_id)
            roll_true = euler_from_R(_truth(traj, t_ns))[0]
            assert math.degrees(m.roll_rad - roll_true) == pytest.approx(0.0, abs=ROLL_TOL_DEG)
            if predict and k > 0:
                assert m.extra["path"] == 1.0 and m.extra["features"] == 0.0  # no detection in the frame
    changes = {p: int(np.count_nonzero(np.diff(v))) for p, v in ids.items()}
    assert changes[True] == 0
    assert changes[False] >= 2


def _distort(img: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """The image a camera with distortion ``D`` would see of the pinhole render ``img``."""
    from vision.geometry import undistort_points_px

    h, w = img.shape
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    und = undistort_points_px(np.c_[uu.ravel(), vv.ravel()], K, D).reshape(h, w, 2)
    return cv2.remap(img, und[..., 0], und[..., 1], cv2.INTER_LINEAR)


LENS_D = np.array([-0.25, 0.08, 0.0, 0.0, 0.0])  # barrel distortion of a wide-angle lens


@pytest.mark.parametrize(("downsample", "full_pass"), [(2, True), (2, False), (1, True), (4, True)])
def test_tracker_with_lens_distortion_follows_the_roll(sim: tuple, downsample: int, full_pass: bool) -> None:
    traj, R_bo, frames = sim
    K = CFG.K()
    kin0 = traj.sample([(frames[0][0] - CFG.start_ns) / NS_PER_S])
    cfg = TrackerConfig(downsample=downsample, full_resolution_pass=full_pass)
    tr = RollTracker(cfg, K=K, D=LENS_D, image_size=(640, 480), R_base_from_optical=R_bo,
                     initial_roll_rad=float(kin0.roll_inst_rad[0]), initial_pitch_rad=float(kin0.pitch_inst_rad[0]))
    refined = []
    for t_ns, g in frames[:6]:
        m = tr.feed(t_ns, _distort(g, K, LENS_D))
        assert m.ok, m.reason
        roll_true = euler_from_R(_truth(traj, t_ns))[0]
        assert math.degrees(m.roll_rad - roll_true) == pytest.approx(0.0, abs=ROLL_TOL_DEG)
        refined.append(m.extra.get("refined_points", 0.0))
        if m.extra.get("path") == 1.0:  # the last full-resolution pass, where configured, on the sharp frames
            assert m.extra["full_pass"] == (1.0 if full_pass and downsample > 1 else 0.0)
    assert min(refined[1:]) >= 50


IMPULSE_FRACTION_EACH = 0.03  # 3 % of the pixels set to 0 and 3 % to 255: salt-and-pepper noise


@pytest.mark.parametrize(("downsample", "full_pass"), [(2, True), (2, False), (1, True)])
def test_impulse_noise_is_filtered_before_the_frames_are_shrunk(sim: tuple, downsample: int,
                                                                 full_pass: bool) -> None:
    """Salt-and-pepper frames: the automatic median prefilter finds the impulses only on the frame as fed (block
    means smear them below its threshold), so the tracker filters before it shrinks, with or without the last
    pass; it follows the roll as on clean frames."""
    traj, R_bo, frames = sim
    kin0 = traj.sample([(frames[0][0] - CFG.start_ns) / NS_PER_S])
    tr = RollTracker(TrackerConfig(downsample=downsample, full_resolution_pass=full_pass), K=CFG.K(), D=None,
                     image_size=(640, 480), R_base_from_optical=R_bo, initial_roll_rad=float(kin0.roll_inst_rad[0]),
                     initial_pitch_rad=float(kin0.pitch_inst_rad[0]))
    rng = np.random.default_rng(5)
    for t_ns, g in frames:
        noisy = g.copy()
        u = rng.random(g.shape)
        noisy[u < IMPULSE_FRACTION_EACH] = 0
        noisy[u > 1.0 - IMPULSE_FRACTION_EACH] = 255
        m = tr.feed(t_ns, noisy)
        assert m.ok, m.reason
        roll_true = euler_from_R(_truth(traj, t_ns))[0]
        assert math.degrees(m.roll_rad - roll_true) == pytest.approx(0.0, abs=ROLL_TOL_DEG)


def test_sky_mask_of_a_distorted_image_matches_the_pinhole_mask() -> None:
    from vision.geometry import undistort_points_px
    from vision.images import ground_mask

    R_bo = camera_mount(CFG)[0]
    K = CFG.K()
    from fusion.conventions import R_world_from_body

    R_wo = R_world_from_body(0.2, 0.1) @ R_bo  # rolled: the horizon crosses the image off-centre
    pin = ground_mask((640, 480), K, R_wo)
    dist = ground_mask((640, 480), K, R_wo, D=LENS_D)
    # pixel (u, v) of the distorted image sees the ray of pixel undistort(u, v) of the pinhole image
    uu, vv = np.meshgrid(np.arange(640, dtype=np.float32), np.arange(480, dtype=np.float32))
    und = undistort_points_px(np.c_[uu.ravel(), vv.ravel()], K, LENS_D).reshape(480, 640, 2)
    inside = (und[..., 0] >= 0) & (und[..., 0] <= 639) & (und[..., 1] >= 0) & (und[..., 1] <= 479)
    want = cv2.remap(pin, und[..., 0], und[..., 1], cv2.INTER_NEAREST)
    disagree = np.mean((want != dist)[inside])
    assert disagree < 0.002  # boundary pixels only
    assert np.mean(pin != dist) > 0.01  # and the distortion does move the horizon


def test_reanchor_is_flagged_for_the_estimator(sim: tuple) -> None:
    from pathlib import Path

    from vision.images import read_gray

    _, R_bo, frames = sim
    photo = read_gray(str(Path(__file__).resolve().parents[1].parent / "shared" / "data" / "maize_croprow_video"
                          / "images" / "test_1139.jpg"))
    photo = cv2.resize(photo, (640, 480), interpolation=cv2.INTER_AREA)  # another scene: cannot register
    tr = RollTracker(TrackerConfig(max_failures_before_reset=2), K=CFG.K(), D=None, image_size=(640, 480),
                     R_base_from_optical=R_bo)
    assert tr.feed(frames[0][0] - 200_000_000, photo).ok  # the first keyframe
    ms = [tr.feed(*frames[k], attitude_hint=(0.01, 0.02)) for k in (0, 1)]
    assert not ms[0].ok and "reanchored" not in ms[0].extra
    assert not ms[1].ok and ms[1].extra["reanchored"] == 1.0 and "re-anchored" in ms[1].reason
    m = tr.feed(*frames[2], attitude_hint=(0.01, 0.02))
    assert m.ok, m.reason
    assert m.extra["reanchored"] == 1.0 and m.keyframe_id == 1 and m.keyframe_t_ns == frames[1][0]
    m2 = tr.feed(*frames[3], attitude_hint=(0.01, 0.02))
    assert m2.ok and "reanchored" not in m2.extra


def test_keyframe_without_enough_usable_points_is_skipped_with_the_same_result(monkeypatch: pytest.MonkeyPatch) -> None:
    """When the keyframe's corners that the prediction keeps in view (at a usable scale) are already fewer than
    ``min_inliers_keep``, its registration would be weak whatever the tracking gives; the tracker registers the
    candidate straight away. Same measurements as registering the old keyframe first, with fewer registrations."""
    import vision.tracker as vt

    cfg = SimConfig(duration_s=12.0, seed=1, vibration=1.0)
    traj, tex = Trajectory(cfg), texture_for(cfg)
    frames = []
    for i in range(SHORTCUT_FRAMES):
        t_s = 1.0 + 0.2 * i
        R_wc, p_wc = traj.camera_pose(t_s)
        bgr = render_ground_view(tex, cfg.K(), R_wc, p_wc, cfg.width_px, cfg.height_px)
        frames.append((int(cfg.start_ns + round(t_s * NS_PER_S)), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)))
    R_bo, _ = camera_mount(cfg)
    kin0 = traj.sample([1.0])
    real = vt.register_predicted
    runs: dict[bool, tuple[list[tuple[float, ...]], int]] = {}
    for shortcut in (True, False):
        calls = [0]

        def counted(*a: object, calls: list[int] = calls, **k: object) -> object:
            calls[0] += 1
            return real(*a, **k)  # type: ignore[arg-type]

        monkeypatch.setattr(vt, "register_predicted", counted)
        if not shortcut:  # no precomputed points: the tracker registers against the old keyframe first, as before
            monkeypatch.setattr(vt, "usable_points", lambda *a, **k: None)
        tr = RollTracker(TrackerConfig(), K=cfg.K(), D=None, image_size=(640, 480), R_base_from_optical=R_bo,
                         initial_roll_rad=float(kin0.roll_inst_rad[0]), initial_pitch_rad=float(kin0.pitch_inst_rad[0]))
        out = []
        for t_ns, g in frames:
            m = tr.feed(t_ns, g)
            out.append((float(m.ok), m.roll_rad, m.pitch_rad, m.yaw_rad, m.var_rad2, float(m.keyframe_id),
                        float(m.inliers)))
        runs[shortcut] = (out, calls[0])
    assert runs[True][0] == runs[False][0]
    assert max(o[5] for o in runs[True][0]) >= 1  # the keyframe changed
    assert runs[True][1] < runs[False][1]  # and at least once the doomed registration was skipped


def test_a_duplicated_frame_is_not_registered_again(sim: tuple) -> None:
    """A message written twice (same stamp) or a reordered one: a failed measurement, the tracker's state (and so
    every later measurement) as if it had not come."""
    _, R_bo, frames = sim
    a = RollTracker(TrackerConfig(), K=CFG.K(), D=None, image_size=(640, 480), R_base_from_optical=R_bo)
    b = RollTracker(TrackerConfig(), K=CFG.K(), D=None, image_size=(640, 480), R_base_from_optical=R_bo)
    out_a = [a.feed(*f) for f in frames[:6]]
    out_b = []
    for k, f in enumerate(frames[:6]):
        out_b.append(b.feed(*f))
        if k == 2:
            dup = b.feed(*f)
            assert not dup.ok and "duplicate or out of order" in dup.reason
            old = b.feed(*frames[1])
            assert not old.ok and "duplicate or out of order" in old.reason
    assert [m.roll_rad for m in out_a] == [m.roll_rad for m in out_b]


def test_relevel_tilts_the_chain_and_keeps_its_differences(sim: tuple) -> None:
    """``RollTracker.relevel``: the chain's attitude at its last frame becomes the given one; the next frame's roll
    moves by the same tilt, so its change from the last frame is unchanged."""
    _, R_bo, frames = sim
    a = RollTracker(TrackerConfig(), K=CFG.K(), D=None, image_size=(640, 480), R_base_from_optical=R_bo)
    b = RollTracker(TrackerConfig(), K=CFG.K(), D=None, image_size=(640, 480), R_base_from_optical=R_bo)
    for f in frames[:3]:
        ma, mb = a.feed(*f), b.feed(*f)
    assert b.chain_t_ns == frames[2][0]
    Rc = b.relevel(mb.roll_rad + 0.02, mb.pitch_rad - 0.01)
    assert Rc is not None and np.allclose(Rc @ Rc.T, np.eye(3))
    # every part of the chain moved by the same world rotation: keyframe, promotion candidate, last attitude
    assert a._candidate is not None and b._candidate is not None and b._candidate is not b._kf
    for x, y in ((a._kf, b._kf), (a._candidate, b._candidate)):
        assert np.allclose(Rc @ x.R_world_from_body, y.R_world_from_body, atol=1e-12)
    na, nb = a.feed(*frames[3]), b.feed(*frames[3])
    assert na.ok and nb.ok
    assert (nb.roll_rad - 0.02) == pytest.approx(na.roll_rad, abs=1e-4)
    assert (nb.roll_rad - 0.02) - mb.roll_rad == pytest.approx(na.roll_rad - ma.roll_rad, abs=1e-4)
    assert RollTracker(TrackerConfig(), K=CFG.K(), D=None, image_size=(640, 480),
                       R_base_from_optical=R_bo).relevel(0.0, 0.0) is None  # no keyframe yet


def test_sky_mask_is_a_function_of_the_rounded_attitude(sim: tuple) -> None:
    """Hints within one rounding step (a quarter of a degree) give the very same mask, whichever came first (the
    corners, and so the registrations, do not depend on noise upstream: a rejected IMU sample changed the hint by
    thousandths of a degree and a frame's roll by 0.02 deg when the mask was that of the first hint of its step)."""
    from vision.tracker import MASK_STEP_RAD

    _, R_bo, _ = sim
    lo, hi = -0.45 * MASK_STEP_RAD, 0.45 * MASK_STEP_RAD  # one rounding step, ~2 px of horizon apart
    masks = []
    for order in ((lo, hi), (hi, lo)):
        tr = RollTracker(TrackerConfig(), K=CFG.K(), D=None, image_size=(640, 480), R_base_from_optical=R_bo)
        masks.append([tr._mask(r, 0.0).copy() for r in order])
    assert all(np.array_equal(masks[0][0], m) for pair in masks for m in pair)


def test_first_keyframe_and_reanchor_take_the_hint_and_relevel_from_there(sim: tuple) -> None:
    """A first frame that fails leaves the first keyframe to a later frame: it starts at that frame's hint, not the
    constructor's older attitude. After a re-anchor ``relevel`` levels the new chain from its own keyframe."""
    _, R_bo, frames = sim
    rough, good = math.radians(3.0), math.radians(0.5)
    tr = RollTracker(TrackerConfig(), K=CFG.K(), D=None, image_size=(640, 480), R_base_from_optical=R_bo,
                     initial_roll_rad=rough)
    assert not tr.feed(frames[0][0], np.full((480, 640), 128, np.uint8), attitude_hint=(rough, 0.0)).ok
    assert tr.chain_t_ns is None and tr.relevel(good, 0.0) is None
    m = tr.feed(frames[1][0], frames[1][1], attitude_hint=(good, 0.0))
    assert m.ok and m.roll_rad == pytest.approx(good, abs=1e-9)

    tr = RollTracker(TrackerConfig(max_failures_before_reset=1), K=CFG.K(), D=None, image_size=(640, 480),
                     R_base_from_optical=R_bo, initial_roll_rad=rough)
    for f in frames[:2]:
        assert tr.feed(*f, attitude_hint=(rough, 0.0)).ok
    other = np.ascontiguousarray(frames[5][1][::-1, ::-1])  # not this keyframe's ground: registration fails
    lost = tr.feed(frames[2][0], other, attitude_hint=(math.radians(-2.0), 0.0))
    assert not lost.ok and lost.extra.get("reanchored") and tr.chain_t_ns == frames[2][0]
    assert tr.relevel(good, 0.0) is not None
    from fusion.conventions import euler_from_R

    assert euler_from_R(tr._kf.R_world_from_body)[0] == pytest.approx(good, abs=1e-9)


def test_a_camera_clock_reset_is_registered(sim: tuple) -> None:
    """Stamps more than CLOCK_RESET_NS before the last registered frame: a clock reset (a driver restart), not a
    reordered message; the frames are registered."""
    from vision.tracker import CLOCK_RESET_NS

    _, R_bo, frames = sim
    tr = RollTracker(TrackerConfig(), K=CFG.K(), D=None, image_size=(640, 480), R_base_from_optical=R_bo)
    for f in frames[:3]:
        assert tr.feed(*f).ok
    back = 10 * CLOCK_RESET_NS
    assert all(tr.feed(t - back, g).ok for t, g in frames[3:6])


@pytest.mark.parametrize("downsample", [1, 2])
def test_a_ground_matched_upside_down_is_refused_by_the_tilt_check(sim: tuple, downsample: int) -> None:
    """The same ground turned by 180 deg in the image (ORB is rotation invariant, so it matches) decomposes into a
    body that rolled over: ``max_tilt_change_rad`` refuses it, so the chain keeps its keyframe; without the check
    it would be accepted as a new attitude."""
    _, R_bo, frames = sim
    flipped = np.ascontiguousarray(frames[3][1][::-1, ::-1])
    got = {}
    for limit in (TrackerConfig().max_tilt_change_rad, math.pi):
        tr = RollTracker(TrackerConfig(downsample=downsample, max_tilt_change_rad=limit), K=CFG.K(), D=None,
                         image_size=(640, 480), R_base_from_optical=R_bo)
        for f in frames[:2]:
            assert tr.feed(*f).ok
        got[limit] = tr.feed(frames[2][0], flipped), tr.keyframe_id
    refused, kf_id = got[TrackerConfig().max_tilt_change_rad]
    assert not refused.ok and kf_id == 0
    unchecked, _ = got[math.pi]
    assert unchecked.ok and abs(math.degrees(unchecked.delta_roll_rad)) > 90.0


def test_a_registration_the_imu_contradicts_by_a_degree_is_refused(sim: tuple) -> None:
    """``max_hint_disagreement_rad``: a roll change since the keyframe that the levelled attitude hints contradict
    by more than 1 deg is a false registration (a 1 Hz log lost four frames, then registered a frame 5 m on as a
    +2.4 deg roll change). Hints that agree, hints from the estimator's levelling (``hint_levelled=False``) and the
    check switched off (inf) leave the same frames registered."""
    traj, R_bo, frames = sim

    def true_roll(t_ns: int) -> float:
        return float(traj.sample([(t_ns - CFG.start_ns) / NS_PER_S]).roll_inst_rad[0])

    def tracker(**kw: float) -> RollTracker:
        return RollTracker(TrackerConfig(**kw), K=CFG.K(), D=None, image_size=(640, 480), R_base_from_optical=R_bo,
                           initial_roll_rad=true_roll(frames[0][0]))

    off = math.radians(1.5)
    tr = tracker()
    for k, (t, g) in enumerate(frames[:5]):
        m = tr.feed(t, g, attitude_hint=(true_roll(t) + (off if k == 3 else 0.0), 0.0))
        if k == 3:
            assert not m.ok and "false registration" in (m.reason or ""), m.reason
        else:
            assert m.ok, m.reason
    for kw, levelled in (({}, False), ({"max_hint_disagreement_rad": math.inf}, True)):
        tr = tracker(**kw)
        for t, g in frames[:5]:
            assert tr.feed(t, g, attitude_hint=(true_roll(t) + off, 0.0), hint_levelled=levelled).ok
