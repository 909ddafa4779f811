"""The start-up levelling's roll-axis gyro bias from the vision chain (pure math, no state).

The levelling (``timing.init_s`` of IMU samples, :meth:`fusion.estimator.Estimator._feed_init`) takes the mean
specific force (Hann-weighted by default, :func:`levelling_weight`) as the mean attitude over its window and moves it
to the window's end with the raw gyro. With the
roll-axis bias ``b`` unknown that move errs by ``b`` times the mean time from each sample to the end (about ``T/2``:
0.3 deg 1-sigma at the 0.6 deg/s prior and 1 s; ``fieldroll bench fusion --first-output`` measured 0.13-0.24 deg of
the first output's error on the simulated logs).

Frames registered during the levelling measure the roll *change* between them without that bias. A frame's roll
``v_k = roll(tau_k) + c_j`` (its rotation from its keyframe ``j`` composed onto the levelling's mean attitude, so
that a chain anchored a few degrees off does not mix its heading change into the roll; ``c_j`` the keyframe's
unknown offset), while the raw Euler roll
rate integrates to ``G(tau) = roll(tau) - roll(0) + b tau``. So ``y_k = G(tau_k) - v_k = a_j + b tau_k``: one line
per keyframe, the bias their common slope. The vibration is in both the chain and the gyro and cancels; what is
left is the registration noise and the gyro's white noise. :func:`chain_gyro_bias` fits that slope by weighted
least squares with the bias prior as one more observation, and gates the fit's residuals.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

GATE_P = 0.999
"""Probability of the fit's residual gate (99.9 %, as the filter's 1-dof gates)."""


@dataclass(frozen=True, slots=True)
class ChainBias:
    """The fitted Euler roll-rate bias with the prior (``bias_rad_s``, ``var_rad2_s2``) and from the frames alone
    (``bias_frames_rad_s``, ``var_frames_rad2_s2``: the measurement of it, for a prior over several bias axes);
    ``n`` frames on ``keyframes`` keyframes; ``chi2`` of the residuals (prior included) on ``dof`` degrees of
    freedom."""

    bias_rad_s: float
    var_rad2_s2: float
    bias_frames_rad_s: float
    var_frames_rad2_s2: float
    n: int
    keyframes: int
    chi2: float
    dof: int


def chi2_quantile(dof: int, p: float = GATE_P) -> float:
    """The chi-square quantile with ``dof`` degrees of freedom at probability ``p`` (SciPy's ``chdtri``;
    ``scipy.special`` is imported here, on first use: ``scipy.stats`` would add about 0.3 s to every replay)."""
    from scipy.special import chdtri

    return float(chdtri(dof, 1.0 - p))


def euler_roll_rate(gyro_rad_s: np.ndarray, roll_rad: float, pitch_rad: float) -> np.ndarray:
    """Z-Y-X Euler roll rate ``p + tan(pitch) (q sin(roll) + r cos(roll))`` of body rates (N, 3) at a fixed
    attitude (the levelling's: the attitude moves by tenths of a degree over the window)."""
    g = np.asarray(gyro_rad_s, float).reshape(-1, 3)
    return g[:, 0] + math.tan(pitch_rad) * (g[:, 1] * math.sin(roll_rad) + g[:, 2] * math.cos(roll_rad))


def rate_integral(t_s: np.ndarray, rate_rad_s: np.ndarray) -> np.ndarray:
    """Trapezoid integral (N,) of a rate from the first sample on (0 there), rad."""
    t = np.asarray(t_s, float)
    w = np.asarray(rate_rad_s, float)
    return np.concatenate(([0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(t))))


def levelling_weight(window: str, t_s: float, T_s: float) -> float:
    """Weight of a levelling sample ``t_s`` after the first of a levelling of nominal length ``T_s`` (``window`` one
    of ``fusion.config.LEVELLING_WINDOWS``): ``hann`` ``sin^2(pi t / T)`` inside ``(0, T)`` and 0 outside it (the
    sample that ends the levelling at or after ``T``, e.g. after a gap, gets none), ``boxcar`` 1."""
    if window == "boxcar":
        return 1.0
    if not 0.0 < t_s < T_s:
        return 0.0
    x = math.sin(math.pi * t_s / T_s)
    return x * x


def move_to_end_rad(t_s: np.ndarray, rate_rad_s: np.ndarray, bias_rad_s: float,
                    weights: np.ndarray | None = None) -> float:
    """The levelling's move from its (weighted) mean attitude to its end: the mean over samples, with the
    levelling's ``weights`` (None: equal), of the rate (less ``bias_rad_s``) integrated from each sample to the
    last, rad."""
    t = np.asarray(t_s, float)
    G = rate_integral(t, rate_rad_s)
    w = np.ones(len(t)) if weights is None else np.asarray(weights, float)
    W = float(w.sum())
    return float(G[-1] - (w @ G) / W) - bias_rad_s * float(t[-1] - (w @ t) / W)


def chain_gyro_bias(t_s: np.ndarray, rate_rad_s: np.ndarray, vis_t_s: np.ndarray, vis_roll_rad: np.ndarray,
                    vis_var_rad2: np.ndarray, vis_keyframe: np.ndarray, *, prior_sigma_rad_s: float,
                    gyro_noise_rad_s_rthz: float = 0.0) -> ChainBias | None:
    """The roll-axis gyro bias from the chain's frames inside the IMU samples' span (see the module docstring).

    ``t_s`` (N,) increasing sample times and ``rate_rad_s`` (N,) the raw Euler roll rate there
    (:func:`euler_roll_rate`); ``vis_*`` (M,) the frames' capture times, chain rolls, variances and keyframe ids.
    Frames outside ``[t_s[0], t_s[-1]]`` and keyframes with a single frame (no slope) are not used. Each frame's
    variance gets the gyro's white noise integrated from the keyframe's first used frame
    (``gyro_noise_rad_s_rthz**2 * dt``; the shared path's correlation is neglected). Frames with a non-finite value or
    a variance that is not > 0 are not used. Returns None when no keyframe has two usable frames, for a prior that is
    not finite and > 0, for non-finite rates, or when the fit is not finite. The result's ``chi2`` against
    :func:`chi2_quantile` (``dof``) is the caller's gate.
    """
    t = np.asarray(t_s, float)
    w = np.asarray(rate_rad_s, float)
    if (len(t) < 2 or len(t) != len(w) or not (math.isfinite(prior_sigma_rad_s) and prior_sigma_rad_s > 0.0)
            or not np.all(np.isfinite(w))):
        return None
    G = rate_integral(t, w)
    vt = np.asarray(vis_t_s, float)
    v_all = np.asarray(vis_roll_rad, float)
    var_all = np.asarray(vis_var_rad2, float)
    inside = (vt >= t[0]) & (vt <= t[-1]) & np.isfinite(v_all) & np.isfinite(var_all) & (var_all > 0.0)
    vt = vt[inside]
    v = v_all[inside]
    var = var_all[inside]
    key = np.asarray(vis_keyframe)[inside]
    keys, counts = np.unique(key, return_counts=True)
    keys = keys[counts >= 2]
    if len(keys) == 0:
        return None
    use = np.isin(key, keys)
    vt, v, var, key = vt[use], v[use], var[use], key[use]
    col = np.searchsorted(keys, key)
    t_first = np.array([vt[col == j].min() for j in range(len(keys))])
    var = var + gyro_noise_rad_s_rthz**2 * (vt - t_first[col])
    y = np.interp(vt, t, G) - v
    n, nk = len(vt), len(keys)
    A = np.zeros((n, nk + 1))
    A[np.arange(n), col] = 1.0
    A[:, nk] = vt - t[0]
    wt = 1.0 / var
    J0 = A.T @ (A * wt[:, None])  # the frames' information (each keyframe's two frames make it regular)
    rhs = A.T @ (wt * y)
    J = J0.copy()
    J[nk, nk] += 1.0 / prior_sigma_rad_s**2
    try:
        sol = np.linalg.solve(J, rhs)
        sol0 = np.linalg.solve(J0, rhs)
        var_b = float(np.linalg.inv(J)[nk, nk])
        var_b0 = float(np.linalg.inv(J0)[nk, nk])
    except np.linalg.LinAlgError:
        return None
    r = y - A @ sol
    b = float(sol[nk])
    chi2 = float(np.sum(wt * r * r) + b * b / prior_sigma_rad_s**2)
    out = (b, var_b, float(sol0[nk]), var_b0, chi2)
    if not all(math.isfinite(x) for x in out) or var_b <= 0.0 or var_b0 <= 0.0:
        return None
    return ChainBias(bias_rad_s=b, var_rad2_s2=var_b, bias_frames_rad_s=out[2], var_frames_rad2_s2=var_b0, n=n,
                     keyframes=nk, chi2=chi2, dof=n - nk)
