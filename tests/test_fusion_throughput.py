"""The compiled fast path of the streaming estimator equals its references (behaviour, not speed: the speed is
measured by ``fieldroll bench fusion``).

* every numba kernel equals its own uncompiled source (``.py_func``) on random inputs;
* the covariance prediction written out for the sparse ``F`` equals the matrix form ``F P F^T + Q`` with
  :func:`fusion.ekf.process_noise`;
* a whole estimator run (vision, delayed measurements, odometry, bad samples, a gap, the band model on and
  off) gives the same outputs compiled and with ``NUMBA_DISABLE_JIT=1`` (the same source as plain Python).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fusion import ekf, estimator, models
from fusion.config import EstimatorConfig

ROOT = Path(__file__).resolve().parents[1]
FAST_TOL = 1e-12
"""Compiled vs uncompiled, sparse vs matrix products: equal up to floating-point rounding order."""
RNG_SEED = 20261216

needs_jit = pytest.mark.skipif(not ekf.compile_kernels(),
                               reason="numba not installed or disabled: nothing compiled to compare")


def _rand_state(rng: np.random.Generator) -> np.ndarray:
    x = rng.uniform(-0.05, 0.05, models.N_STATE)
    x[models.ROLL], x[models.PITCH] = rng.uniform(-1.2, 1.2, 2)
    return x


def _rand_spd(rng: np.random.Generator) -> np.ndarray:
    A = rng.normal(0.0, 0.05, (models.N_STATE, models.N_STATE))
    return A @ A.T + np.diag(rng.uniform(1e-8, 1e-3, models.N_STATE))


def _assert_same(a: object, b: object) -> None:
    if isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b)
        for u, v in zip(a, b, strict=True):
            _assert_same(u, v)
    else:
        np.testing.assert_allclose(np.asarray(a, dtype=float), np.asarray(b, dtype=float), rtol=0.0, atol=FAST_TOL)


def test_predict_kernel_equals_the_matrix_form() -> None:
    rng = np.random.default_rng(RNG_SEED)
    cfg = EstimatorConfig()
    for k in range(200):
        x, P = _rand_state(rng), _rand_spd(rng)
        gyro = tuple(rng.normal(0.0, 0.5, 3).tolist())
        dt = float(rng.uniform(0.005, 0.05))
        vel = (float(rng.normal(0.0, 1.0)), float(rng.uniform(0.0, 3.0))) if k % 2 else None
        xp, Pp, F = ekf.predict(x, P, gyro, dt, cfg, vel)
        xt, Ft = ekf.transition(x, gyro, dt, vel)
        np.testing.assert_array_equal(xp, xt)
        np.testing.assert_array_equal(F, Ft)
        # the sparsity the written-out product relies on: bias rows identity, roll/pitch rows zero beyond the
        # biases, the chain-offset rows without a b_x column
        eye = np.eye(models.N_STATE)
        assert np.array_equal(F[models.BX:models.BZ + 1], eye[models.BX:models.BZ + 1])
        assert not F[:2, models.BZ + 1:].any() and not F[models.C:, models.BX].any()
        assert F[models.C:, models.ROLL].any() and F[models.C, models.CP] != 0.0  # the rotation is there
        ref = F @ P @ F.T + ekf.process_noise(x, dt, cfg, gyro, active=vel is not None)
        np.testing.assert_allclose(Pp, ref, rtol=0.0, atol=FAST_TOL)
        _, _, _, rate_r, rate_p = ekf._predict_step(x, P, gyro, dt, cfg, vel)
        assert rate_r == (xp[models.ROLL] - x[models.ROLL]) / dt and rate_p == (xp[models.PITCH] - x[models.PITCH]) / dt


@needs_jit
def test_compiled_kernels_equal_their_source() -> None:
    rng = np.random.default_rng(RNG_SEED + 1)
    band = ekf.band_model(EstimatorConfig().vibration, 0.02)
    for _ in range(100):
        x, P = _rand_state(rng), _rand_spd(rng)
        g = rng.normal(0.0, 0.5, 3).tolist()
        dt = float(rng.uniform(0.005, 0.05))
        for vel in (False, True):
            fy, u = float(rng.normal(0.0, 1.0)), float(rng.uniform(0.0, 3.0))
            args = (x, *g, dt, fy, u, vel)
            _assert_same(ekf._transition_kernel(*args), ekf._transition_kernel.py_func(*args))
            args = (x, P, *g, dt, 1e-6, 1e-9, 1e-5, fy, u, vel, 4e-4, 1e-2, 1e-8)
            _assert_same(ekf._predict_kernel(*args), ekf._predict_kernel.py_func(*args))
        y0, y1, var = *rng.normal(0.0, 0.02, 2).tolist(), float(rng.uniform(1e-6, 1e-2))
        for i in (models.PITCH, models.VY):
            _assert_same(ekf._update_unit(x, P, i, y0, var), ekf._update_unit.py_func(x, P, i, y0, var))
        _assert_same(ekf._update_roll_pitch(x, P, y0, y1, var), ekf._update_roll_pitch.py_func(x, P, y0, y1, var))
        s1 = rng.normal(0.0, 0.01, (band.n + 1, 2))
        s2 = s1.copy()
        rr, rp = rng.normal(0.0, 0.05, 2).tolist()
        par = np.array([1.0 / band.S, 0.02, 10.0, 3.0])
        for advance, band_step, chk0 in ((True, True, (0.0, 0.0, 0.0)), (True, True, (9.9, 4.0, 0.0)),
                                         (True, True, (3.1, 2.0, 1.0)), (True, False, (0.0, 0.0, 1.0)),
                                         (False, False, (0.0, 0.0, 0.0))):
            c1, c2 = np.array(chk0), np.array(chk0)
            a = estimator._output_kernel(123, x, P, *g, dt, 0.3, 1e-4, 1e-6, s1, band.M_step, 1e-6, rr, rp,
                                         advance, band_step, 5, band.HA, par, c1)
            b = estimator._output_kernel.py_func(123, x, P, *g, dt, 0.3, 1e-4, 1e-6, s2, band.M_step, 1e-6, rr,
                                                 rp, advance, band_step, 5, band.HA, par, c2)
            assert a[0] == b[0] == 123 and a[14] == b[14]
            assert a[14] == (5 | estimator.FLAG_VIBRATION_OFF if c1[2] else 5)
            _assert_same(a[1:14] + a[15:], b[1:14] + b[15:])
            np.testing.assert_allclose(s1, s2, rtol=0.0, atol=FAST_TOL)  # the band state stepped in place alike
            np.testing.assert_allclose(c1, c2, rtol=0.0, atol=FAST_TOL)  # and the validity test
    # the update's contract on bad numbers holds for the compiled kernel: the same objects back, NIS NaN
    x, P = _rand_state(rng), _rand_spd(rng)
    xb, Pb, nis = ekf._update_roll_pitch(x, P, float("nan"), 0.0, 1e-4)
    assert xb is x and Pb is P and np.isnan(nis)
    xb, Pb, nis = ekf._update_unit(x, P, models.VY, float("nan"), 1e-4)
    assert xb is x and Pb is P and np.isnan(nis)


def test_unit_update_equals_the_matrix_form() -> None:
    """The written-out 1-dof update of one state (non-holonomic constraint, window pitch) equals ekf.update."""
    rng = np.random.default_rng(RNG_SEED + 2)
    for _ in range(100):
        x, P = _rand_state(rng), _rand_spd(rng)
        for i, model, arg in ((models.VY, models.nhc, 0.0), (models.PITCH, models.accel_pitch,
                                                              np.array([0.3, -0.2, 9.7]))):
            y, H = model(x, arg)
            var = float(rng.uniform(1e-6, 1e-2))
            ref = ekf.update(x, P, y, H, np.array([[var]]))
            _assert_same(ekf._update_unit(x, P, i, float(y[0]), var), ref)


_RUN = r"""
import dataclasses, json, math, sys
import numpy as np
from fusion import ekf
from fusion.config import EstimatorConfig
from fusion.offline import ImuArrays, run_filter, synthetic_scenario
out = {}
sc = synthetic_scenario(seed=4, duration_s=12.0, camera_hz=5.0, headland_turn=True)
t, g = sc.imu.t_ns.copy(), sc.imu.gyro_rad_s.copy()
g[700] = np.nan          # non-finite sample
g[800, 1] = 1e3          # out of range
t[900] = t[899]          # backwards stamp
t[1500:] += 400_000_000  # a gap
imu = ImuArrays(t, g, sc.imu.accel_m_s2)
base = EstimatorConfig()
for name, cfg in (("band", base), ("noband", dataclasses.replace(base, vibration=dataclasses.replace(
        base.vibration, enabled=False)))):
    states, est = run_filter(imu, sc.rolls, cfg=cfg, odom=sc.odom, store_history=True)
    out[name] = [[s.t_ns, s.flags, *s[1:11], *s.gyro_bias_rad_s, s.vision_offset_rad, *s.rate_rad_s, *s.counters]
                 for s in states]
    out[name + "_state"] = [v if math.isfinite(v) else None for v in est.state[1:11]]
    h = est.history()
    out[name + "_hist"] = [h["x"].tolist(), h["P"].tolist(), h["yaw_rad"].tolist()]
out["jit"] = ekf.JIT  # (set by the first kernel call)
print(json.dumps(out))
"""


def _run(disable_jit: bool) -> dict:  # type: ignore[type-arg]
    env = dict(os.environ, NUMBA_DISABLE_JIT="1" if disable_jit else "0")
    res = subprocess.run([sys.executable, "-c", _RUN], capture_output=True, text=True, check=True, cwd=ROOT, env=env)
    return json.loads(res.stdout)


@needs_jit
def test_estimator_compiled_equals_plain_python() -> None:
    fast, plain = _run(False), _run(True)
    assert fast["jit"] and not plain["jit"]
    for name in ("band", "noband"):
        a, b = np.array(fast[name], dtype=float), np.array(plain[name], dtype=float)
        assert a.shape == b.shape and a.shape[0] > 400
        np.testing.assert_array_equal(a[:, :2], b[:, :2])  # stamps and flags
        np.testing.assert_array_equal(a[:, -len(estimator.Counters._fields):], b[:, -len(estimator.Counters._fields):])
        np.testing.assert_allclose(a, b, rtol=0.0, atol=FAST_TOL)
        assert a[:, 1].astype(int).any()  # the faults and vision flagged something
        np.testing.assert_allclose(np.array(fast[name + "_state"], dtype=float),
                                   np.array(plain[name + "_state"], dtype=float), rtol=0.0, atol=FAST_TOL)
        for u, v in zip(fast[name + "_hist"], plain[name + "_hist"], strict=True):
            np.testing.assert_allclose(np.array(u), np.array(v), rtol=0.0, atol=FAST_TOL)
    counters = dict(zip(estimator.Counters._fields, fast["band"][-1][-len(estimator.Counters._fields):], strict=True))
    for key in ("imu_nonfinite", "imu_out_of_range", "imu_backwards", "gaps", "vision_fused", "accel_fused"):
        assert counters[key] > 0, key


def test_vibration_off_band_state_stays_zero() -> None:
    """Without the band model the output kernel's vibration is 0: vibration-free = instantaneous attitude."""
    cfg = EstimatorConfig()
    cfg = dataclasses.replace(cfg, vibration=dataclasses.replace(cfg.vibration, enabled=False))
    est = estimator.Estimator(cfg)
    rng = np.random.default_rng(RNG_SEED + 2)
    states = []
    for i in range(600):
        st = est.feed_imu(1_000_000_000 + i * 5_000_000, rng.normal(0.0, 0.01, 3).tolist(),
                          (rng.normal(0.0, 0.05, 3) + [0.0, 0.0, 9.81]).tolist())
        if st is not None:
            states.append(st)
    assert len(states) >= 90
    assert all(s.roll_rad == s.roll_inst_rad and s.pitch_rad == s.pitch_inst_rad for s in states)
    assert all(s.sigma_roll_rad == s.sigma_roll_inst_rad for s in states)


_WARM_UP_PROBE = """
import json
from fusion import ekf
from fusion.estimator import Estimator, warm_up
from tools.replay import ReplayConfig, compute_estimates

loaded_before = ekf.JIT is not None
warm_up()
sigs = lambda: {name: len(ns[name].signatures) for ns, name, _ in ekf._KERNELS if hasattr(ns[name], "signatures")}
after_warm_up = sigs()
compute_estimates("tests/data/replay_short.mcap", ReplayConfig())  # vision, accelerometer, odometry, smoother
print(json.dumps({"loaded_before": loaded_before, "after_warm_up": after_warm_up, "after_replay": sigs()}))
"""


@needs_jit
def test_warm_up_loads_every_kernel_a_replay_uses() -> None:
    """``fusion.estimator.warm_up()`` in a fresh process loads the compiled kernels, so that a controller's first
    filter step does not stall for them (``fieldroll bench fusion`` measures the stall): a whole replay afterwards
    (vision, accelerometer, odometry) needs no kernel that it did not load."""
    r = subprocess.run([sys.executable, "-c", _WARM_UP_PROBE], cwd=ROOT, capture_output=True, text=True, check=True)
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["loaded_before"] is False  # importing fusion loads nothing
    assert got["after_warm_up"] and any(got["after_warm_up"].values())
    assert got["after_replay"] == got["after_warm_up"]
