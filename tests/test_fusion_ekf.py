"""Pure filter steps: Jacobians against finite differences, the core against filterpy, Joseph form, RTS with
control input against the batch solution, the vibration band model."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter, rts_smoother

from fusion import ekf, models
from fusion.config import EstimatorConfig, Vibration, VibrationMode
from fusion.smoother import rts_smooth

JAC_TOL = 1e-7
KIN_TOL_RAD = 1e-10
FILTERPY_TOL = 1e-12
SMOOTH_TOL = 1e-9
RNG_SEED = 20261215


def _rand_state(rng: np.random.Generator) -> np.ndarray:
    x = np.zeros(models.N_STATE)
    x[models.ROLL] = rng.uniform(-0.3, 0.3)
    x[models.PITCH] = rng.uniform(-0.3, 0.3)
    x[models.BX:models.BZ + 1] = rng.uniform(-0.01, 0.01, 3)
    x[models.C] = rng.uniform(-0.05, 0.05)
    x[models.CP] = rng.uniform(-0.05, 0.05)
    x[models.VY] = rng.uniform(-0.1, 0.1)
    x[models.BAY] = rng.uniform(-0.05, 0.05)
    return x


@pytest.mark.parametrize("active", [False, True])
def test_transition_jacobian_matches_finite_differences(active: bool) -> None:
    """Also with the lateral velocity integrated (``vel = (f_y, u)``: the non-holonomic constraint active)."""
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(50):
        x = _rand_state(rng)
        gyro = tuple(rng.uniform(-0.8, 0.8, 3))  # includes yaw rates of 20-45 deg/s
        vel = (float(rng.normal(0.0, 1.0)), float(rng.uniform(-3.0, 3.0))) if active else None
        dt = 0.02
        _, F = ekf.transition(x, gyro, dt, vel)
        eps = 1e-6
        F_num = np.zeros_like(F)
        for j in range(models.N_STATE):
            d = np.zeros(models.N_STATE)
            d[j] = eps
            xp, xm = ekf.transition(x + d, gyro, dt, vel)[0], ekf.transition(x - d, gyro, dt, vel)[0]
            F_num[:, j] = (xp - xm) / (2 * eps)
        assert np.max(np.abs(F - F_num)) < JAC_TOL
        if active:
            assert F[models.VY, models.ROLL] != 0.0 and F[models.VY, models.VY] == 1.0
            assert F[models.VY, models.BAY] == -dt
        else:
            assert not F[models.VY].any()


def test_lateral_velocity_integrates_the_specific_force() -> None:
    """Level-ruler physics of the lateral velocity: a body rolled by ``phi`` at rest reads ``f_y = g sin(phi)``
    and its v_y stays 0; a roll error ``e`` makes it grow as ``g e t``; turning at rate r with speed u needs the
    centripetal ``f_y = r u`` to keep v_y at 0."""
    from fusion.conventions import GRAVITY_M_S2

    phi, e, r, u, dt = math.radians(3.0), math.radians(0.5), 0.3, 2.0, 0.02
    x = np.zeros(models.N_STATE)
    x[models.ROLL] = phi
    for _ in range(50):
        x, _ = ekf.transition(x, (0.0, 0.0, 0.0), dt, (GRAVITY_M_S2 * math.sin(phi), 0.0))
    assert x[models.VY] == pytest.approx(0.0, abs=1e-12)
    x = np.zeros(models.N_STATE)
    x[models.ROLL] = phi - e
    for _ in range(50):  # 1 s
        x, _ = ekf.transition(x, (0.0, 0.0, 0.0), dt, (GRAVITY_M_S2 * math.sin(phi), 0.0))
    assert x[models.VY] == pytest.approx(GRAVITY_M_S2 * (math.sin(phi) - math.sin(phi - e)), rel=1e-9)
    x = np.zeros(models.N_STATE)
    x[models.BZ] = 0.01
    for _ in range(10):
        x, _ = ekf.transition(x, (0.0, 0.0, r + 0.01), dt, (r * u, u))
        x[models.ROLL] = x[models.PITCH] = 0.0  # (the turn's own kinematics are tested above)
    assert x[models.VY] == pytest.approx(0.0, abs=1e-12)


def test_chain_offsets_rotate_with_the_heading() -> None:
    """A world-fixed chain tilt about the initial forward axis (c = 1 mrad, c_p = 0), level, through a left turn
    of 90 deg at 20 deg/s: in body axes it becomes a pitch error c_p = -1 mrad (c' = r c_p, c_p' = -r c), and
    after 360 deg it is back; a roll/pitch-free heading change leaves the attitude and the biases alone."""
    x = np.zeros(models.N_STATE)
    x[models.C] = 1e-3
    r = math.radians(20.0)
    dt = 0.02
    n90 = int(round(math.radians(90.0) / (r * dt)))
    for k in range(4 * n90):
        x, _ = ekf.transition(x, (0.0, 0.0, r), dt)
        if k == n90 - 1:
            assert x[models.C] == pytest.approx(0.0, abs=KIN_TOL_RAD)
            assert x[models.CP] == pytest.approx(-1e-3, abs=KIN_TOL_RAD)
    assert x[models.C] == pytest.approx(1e-3, abs=KIN_TOL_RAD) and x[models.CP] == pytest.approx(0.0, abs=KIN_TOL_RAD)
    assert not x[:models.BZ + 1].any()


@pytest.mark.parametrize("model,arg", [(models.accel_tilt, np.array([0.3, -0.8, 9.7])),
                                       (models.vision_roll, 0.12), (models.vision_pitch, -0.03),
                                       (models.accel_pitch, np.array([0.3, -0.8, 9.7])), (models.nhc, 0.0),
                                       (models.zero_rate, np.array([0.01, -0.02, 0.005]))])
def test_measurement_jacobians_match_finite_differences(model, arg) -> None:  # type: ignore[no-untyped-def]
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(20):
        x = _rand_state(rng)
        y0, H = model(x, arg)
        eps = 1e-6
        for j in range(models.N_STATE):
            d = np.zeros(models.N_STATE)
            d[j] = eps
            # innovation = z - h(x): dy/dx = -H
            dy = (model(x + d, arg)[0] - model(x - d, arg)[0]) / (2 * eps)
            assert np.max(np.abs(-dy - H[:, j])) < JAC_TOL


def test_lever_arm_acceleration_is_alpha_cross_r_plus_centripetal() -> None:
    """The float form used at the accelerometer rate equals the vector formula alpha x r + omega x (omega x r)."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        alpha, omega, r = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        want = np.cross(alpha, r) + np.cross(omega, np.cross(omega, r))
        got = models.lever_arm_accel_m_s2(tuple(alpha), tuple(omega), tuple(r))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # a pure yaw rate about an IMU 1 m forward: centripetal -omega^2 r towards the axis, no tangential part
    assert models.lever_arm_accel_m_s2((0.0, 0.0, 0.0), (0.0, 0.0, 0.5), (1.0, 0.0, 0.0)) == (-0.25, 0.0, 0.0)


def test_kinematics_headland_turn_matches_euler_rates() -> None:
    """At 25 deg/s of yaw rate with roll and pitch, the rotation-based transition equals a fine RK4
    integration of fusion.conventions.euler_rates over the step (constant body rate)."""
    from fusion.conventions import euler_rates

    x = np.zeros(models.N_STATE)
    x[models.ROLL], x[models.PITCH] = math.radians(4.0), math.radians(-2.0)
    gyro = (0.01, -0.02, math.radians(25.0))
    dt = 0.01
    xn, _ = ekf.transition(x, gyro, dt)
    r, p = float(x[models.ROLL]), float(x[models.PITCH])
    n = 200
    h = dt / n

    def f(r_: float, p_: float) -> np.ndarray:
        return np.array(euler_rates(r_, p_, np.array(gyro))[:2])

    for _ in range(n):
        k1 = f(r, p)
        k2 = f(r + 0.5 * h * k1[0], p + 0.5 * h * k1[1])
        k3 = f(r + 0.5 * h * k2[0], p + 0.5 * h * k2[1])
        k4 = f(r + h * k3[0], p + h * k3[1])
        r, p = (np.array([r, p]) + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)).tolist()
    assert xn[models.ROLL] == pytest.approx(r, abs=KIN_TOL_RAD)
    assert xn[models.PITCH] == pytest.approx(p, abs=KIN_TOL_RAD)


def test_transition_through_pitch_90_is_exact_and_finite() -> None:
    """Pitching at 1 rad/s for 3 s (through +90 deg and over): the up direction follows the exact rotation,
    the state and Jacobian stay finite, pitch stays within [-90, 90] deg (the Euler-rate form diverges)."""
    from fusion.conventions import R_world_from_body, gravity_dir_body

    x = np.zeros(models.N_STATE)
    x[models.ROLL] = math.radians(3.0)
    gyro = (0.0, 1.0, 0.0)
    dt = 0.02
    R = R_world_from_body(float(x[models.ROLL]), 0.0, 0.0)
    w = np.array(gyro) * dt
    a = float(np.linalg.norm(w))
    K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / a
    R_step = np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K
    for _ in range(150):
        x, F = ekf.transition(x, gyro, dt)
        R = R @ R_step
        assert np.all(np.isfinite(x)) and np.all(np.isfinite(F))
        assert abs(x[models.PITCH]) <= math.pi / 2
        up_true = R.T @ np.array([0.0, 0.0, 1.0])
        up_est = gravity_dir_body(float(x[models.ROLL]), float(x[models.PITCH]))
        assert np.max(np.abs(up_est - up_true)) < KIN_TOL_RAD * 100


def test_core_equals_filterpy_kalman_filter() -> None:
    """Same numbers as filterpy's KalmanFilter given the same F, Q, H, R (control input carried by B u =
    f(x, u) - F x; z passed as a column because filterpy 2.0.0 turns the state into a matrix for a 1-D z)."""
    rng = np.random.default_rng(RNG_SEED)
    cfg = EstimatorConfig()
    x = _rand_state(rng)
    P = np.diag([0.01, 0.01, 1e-4, 1e-4, 1e-4, 0.003, 0.003, 0.01, 1e-3])
    kf = KalmanFilter(dim_x=models.N_STATE, dim_z=2)
    kf.x = x.reshape(-1, 1).copy()
    kf.P = P.copy()
    for k in range(200):
        gyro = tuple(rng.normal(0, 0.2, 3))
        dt = 0.02
        vel = (float(rng.normal(0.0, 0.5)), 2.0) if k >= 100 else None  # the lateral velocity inactive, then active
        x_new, P_new, F = ekf.predict(x, P, gyro, dt, cfg, vel)
        Q = ekf.process_noise(x, dt, cfg, active=vel is not None)
        kf.F, kf.Q = F, Q
        kf.B = np.eye(models.N_STATE)
        kf.predict(u=(x_new - F @ x).reshape(-1, 1))
        x, P = x_new, P_new
        assert np.max(np.abs(kf.x.ravel() - x)) < FILTERPY_TOL
        assert np.max(np.abs(kf.P - P)) < FILTERPY_TOL
        if k % 5 == 0:
            f = np.array([rng.normal(0, 0.5), rng.normal(0, 0.5), 9.8])
            y, H = models.accel_tilt(x, f)
            R = np.eye(2) * 0.02**2
            x, P, _ = ekf.update(x, P, y, H, R)
            kf.update((y + H @ kf.x.ravel()).reshape(2, 1), R=R, H=H)
            assert kf.x.shape == (models.N_STATE, 1)
            assert np.max(np.abs(kf.x.ravel() - x)) < FILTERPY_TOL
            assert np.max(np.abs(kf.P - P)) < FILTERPY_TOL
        if k % 5 == 2 and vel is not None:
            y, H = models.nhc(x)
            R = np.array([[0.05**2]])
            x, P, _ = ekf.update(x, P, y, H, R)
            kf.update((y + H @ kf.x.ravel()).reshape(1, 1), R=R, H=H)
            assert np.max(np.abs(kf.x.ravel() - x)) < FILTERPY_TOL
            assert np.max(np.abs(kf.P - P)) < FILTERPY_TOL


def test_joseph_update_keeps_P_symmetric_positive_definite() -> None:
    rng = np.random.default_rng(RNG_SEED)
    cfg = EstimatorConfig()
    x = _rand_state(rng)
    P = np.diag([1e-2, 1e-2, 1e-4, 1e-4, 1e-4, 1e-2, 1e-2, 1e-2, 1e-3])
    for _ in range(2000):
        x, P, _ = ekf.predict(x, P, tuple(rng.normal(0, 0.3, 3)), 0.02, cfg)
        # nearly noise-free measurements are where the simple (I - KH) P form loses symmetry/PD
        y, H = models.vision_roll(x, x[models.ROLL] + x[models.C] + rng.normal(0, 1e-5))
        x, P, nis = ekf.update(x, P, y, H, np.array([[1e-12]]))
        assert math.isfinite(nis)
        assert np.array_equal(P, P.T)
        assert np.min(np.linalg.eigvalsh(P)) > 0.0


def _linear_system(rng: np.random.Generator, N: int, with_control: bool):  # type: ignore[no-untyped-def]
    F = np.array([[1.0, 0.1], [0.0, 1.0]])
    Q = np.diag([1e-4, 1e-3])
    H = np.array([[1.0, 0.0]])
    R = np.array([[0.05]])
    u = rng.normal(0, 0.3, (N, 2)) if with_control else np.zeros((N, 2))
    m0, P0 = np.zeros(2), np.eye(2)
    xt = rng.multivariate_normal(m0, P0)
    zs = []
    for k in range(N):
        if k > 0:
            xt = F @ xt + u[k] + rng.multivariate_normal(np.zeros(2), Q)
        zs.append(H @ xt + rng.normal(0, math.sqrt(R[0, 0]), 1))
    return F, Q, H, R, u, m0, P0, np.array(zs)


def _forward(F, Q, H, R, u, m0, P0, zs):  # type: ignore[no-untyped-def]
    N = len(zs)
    xf, Pf, xp, Pp, Fs = [], [], [], [], []
    x, P = m0.copy(), P0.copy()
    for k in range(N):
        if k > 0:
            x, P = F @ x + u[k], F @ P @ F.T + Q
        xp.append(x.copy())
        Pp.append(P.copy())
        Fs.append(F)
        x, P, _ = ekf.update(x, P, zs[k] - H @ x, H, R)
        xf.append(x.copy())
        Pf.append(P.copy())
    return [np.array(a) for a in (xf, Pf, xp, Pp, Fs)]


def _batch(F, Q, H, R, u, m0, P0, zs):  # type: ignore[no-untyped-def]
    """Batch MAP solution (whitened least squares over all states): the exact smoother."""
    N, n = len(zs), 2
    rows, rhs = [], []

    def add(block_cols: list[tuple[int, np.ndarray]], r: np.ndarray, cov: np.ndarray) -> None:
        Li = np.linalg.inv(np.linalg.cholesky(cov))
        m = len(r)
        A = np.zeros((m, N * n))
        for k, B in block_cols:
            A[:, k * n:(k + 1) * n] = B
        rows.append(Li @ A)
        rhs.append(Li @ r)

    add([(0, np.eye(n))], m0, P0)
    for k in range(1, N):
        add([(k, np.eye(n)), (k - 1, -F)], u[k], Q)
    for k in range(N):
        add([(k, H)], zs[k], R)
    sol = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    return sol.reshape(N, n)


def test_rts_with_control_input_equals_batch_solution_and_filterpy_does_not() -> None:
    rng = np.random.default_rng(RNG_SEED)
    sysm = _linear_system(rng, 60, with_control=True)
    xf, Pf, xp, Pp, Fs = _forward(*sysm)
    xs, _ = rts_smooth(xf, Pf, xp, Pp, Fs)
    xb = _batch(*sysm)
    assert np.max(np.abs(xs - xb)) < SMOOTH_TOL
    # filterpy's rts_smoother rebuilds the prediction as F @ x and so ignores the control input
    F, Q = sysm[0], sysm[1]
    xs_fp, _, _, _ = rts_smoother(xf[:, :, None], Pf, np.array([F] * len(xf)), np.array([Q] * len(xf)))
    assert np.max(np.abs(xs_fp[:, :, 0] - xb)) > 100 * SMOOTH_TOL


def test_rts_batched_gains_equal_the_per_step_recursion_and_the_floor_still_applies() -> None:
    """rts_smooth solves all gains at once and floors eigenvalues only when one would fall below the floor: on a
    consistent system it gives the per-step recursion's numbers exactly; where the difference form goes negative
    (a prediction covariance smaller than the propagated one, as cancellation does after a gap's inflation) the
    floored per-step recursion runs and no smoothed variance is negative."""
    from fusion import smoother

    rng = np.random.default_rng(RNG_SEED + 2)
    xf, Pf, xp, Pp, Fs = _forward(*_linear_system(rng, 40, with_control=True))
    xs, Ps = rts_smooth(xf, Pf, xp, Pp, Fs)
    xr, Pr = smoother._backward(xf, Pf, xp, Pp, None, floor=True, F=Fs)
    assert np.linalg.eigvalsh(Pr[:-1]).min() >= smoother._VAR_FLOOR  # so rts_smooth kept its batched result
    assert np.array_equal(xs, xr) and np.array_equal(Ps, Pr)
    # 1-D: C = P0/Pp = 2, P_0|N = 1 + 4 (0.01 - 0.5) = -0.96 without the floor
    one = np.ones((2, 1, 1))
    xs1, Ps1 = rts_smooth(np.zeros((2, 1)), np.array([[[1.0]], [[0.01]]]), np.zeros((2, 1)),
                          np.array([[[1.0]], [[0.5]]]), one)
    assert Ps1[0, 0, 0] == smoother._VAR_FLOOR and Ps1[1, 0, 0] == 0.01  # (V floor V^T with V = +-1: exact)


def test_rts_without_control_equals_filterpy() -> None:
    rng = np.random.default_rng(RNG_SEED + 1)
    sysm = _linear_system(rng, 40, with_control=False)
    xf, Pf, xp, Pp, Fs = _forward(*sysm)
    xs, Ps = rts_smooth(xf, Pf, xp, Pp, Fs)
    xs_fp, Ps_fp, _, _ = rts_smoother(xf[:, :, None], Pf, Fs, np.array([sysm[1]] * len(xf)))
    assert np.max(np.abs(xs - xs_fp[:, :, 0])) < SMOOTH_TOL
    assert np.max(np.abs(Ps - Ps_fp)) < SMOOTH_TOL


def test_band_model_stationary_sigma_and_separation() -> None:
    """The discretised oscillator has the configured stationary angle sigma, and the band filter recovers a
    vibration of known spectrum from the rate better than its own amplitude (causal) and better still smoothed."""
    import scipy.linalg

    vib = Vibration(modes=(VibrationMode(2.2, 0.25, math.radians(0.12)),))
    bm = ekf.band_model(vib, 0.02)
    A, Q = bm.A[1:, 1:], bm.Q[1:, 1:]
    P = scipy.linalg.solve_discrete_lyapunov(A, Q)
    assert math.sqrt(P[0, 0]) == pytest.approx(math.radians(0.12), rel=1e-6)
    from fusion.offline import _mode_noise

    rng = np.random.default_rng(RNG_SEED)
    n = 5000
    v = _mode_noise(rng, n, 0.02, 2.2, 0.25, math.radians(0.12))
    t = np.arange(n) * 0.02
    base_rate = math.radians(1.0) * np.sin(2 * math.pi * 0.1 * t)  # slow vehicle rate (terrain)
    v_prev = np.concatenate([[0.0], v[:-1]])
    rates = base_rate + (v - v_prev) / 0.02 + rng.normal(0, math.radians(0.05), n)
    s_pred, s_post, vib_f = ekf.band_filter(bm, rates)
    vib_s = ekf.band_smooth(bm, s_pred, s_post)
    e_f = np.mean(np.abs(vib_f[500:, 0] - v[500:]))
    e_s = np.mean(np.abs(vib_s[500:, 0] - v[500:]))
    amp = np.mean(np.abs(v[500:]))
    assert e_f < 0.8 * amp  # causal: better than not separating at all (error = amp)
    assert e_s < 0.8 * e_f  # offline: better than causal (measured: e_f 0.55 amp, e_s 0.64 e_f)


def test_fusion_imports_no_io_opencv_or_plotting() -> None:
    code = ("import sys, fusion, fusion.config, fusion.conventions, fusion.ekf, fusion.estimator, fusion.models, "
            "fusion.offline, fusion.smoother, fusion.types; "
            "bad = [m for m in ('cv2', 'mcap', 'mcap_ros2', 'matplotlib', 'logs', 'vision', 'tools') "
            "if m in sys.modules]; "
            "print(','.join(bad)); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, f"fusion imported: {r.stdout.strip()} {r.stderr.strip()}"


FAST_TOL = 1e-12
"""Fast private paths vs the pure functions: equal up to floating-point rounding order."""


def _rand_spd(rng: np.random.Generator) -> np.ndarray:
    A = rng.normal(0.0, 0.05, (models.N_STATE, models.N_STATE))
    return A @ A.T + np.diag(rng.uniform(1e-8, 1e-3, models.N_STATE))


def test_fast_roll_pitch_update_equals_the_pure_update() -> None:
    """(The compiled prediction against its matrix form: tests/test_fusion_throughput.py.)"""
    rng = np.random.default_rng(RNG_SEED + 1)
    cfg = EstimatorConfig()
    for _ in range(200):
        x, P = _rand_state(rng), _rand_spd(rng)
        gyro = tuple(rng.normal(0.0, 0.5, 3))
        xp, Pp, _ = ekf.predict(x, P, gyro, 0.02, cfg)
        f = rng.normal(0.0, 1.0, 3) + np.array([0.0, 0.0, 9.81])
        y, H = models.accel_tilt(xp, f)
        var = float(rng.uniform(1e-6, 1e-2))
        x_ref, P_ref, nis_ref = ekf.update(xp, Pp, y, H, np.eye(2) * var)
        x_f, P_f, nis_f = ekf._update_roll_pitch(xp, Pp, float(y[0]), float(y[1]), var)
        np.testing.assert_allclose(x_f, x_ref, rtol=0.0, atol=FAST_TOL)
        np.testing.assert_allclose(P_f, P_ref, rtol=0.0, atol=FAST_TOL)
        assert np.array_equal(P_f, P_f.T)
        assert nis_f == pytest.approx(nis_ref, rel=1e-9)
    # the same contract on bad numbers: not applied, NIS NaN
    x, P = _rand_state(rng), _rand_spd(rng)
    for y0, var in ((math.nan, 1e-4), (0.1, -1.0)):
        xb, Pb, nis = ekf._update_roll_pitch(x, P, y0, 0.0, var)
        assert xb is x and Pb is P and math.isnan(nis)
