"""Rauch-Tung-Striebel smoother over the filter's *stored* predictions.

The attitude filter is driven by the gyro as a control input, so the prediction of step k+1 is
``f(x_k, u_k)``, not ``F_k x_k``. filterpy 2.0.0's ``rts_smoother`` recomputes the prediction as
``F @ x`` and therefore ignores the control input; a gyro-driven smoother built on it is wrong by the whole
integrated rate. Here the backward pass uses the predictions the forward pass actually made:

``C_k = P_k|k F_{k+1}^T P_{k+1|k}^-1``,
``x_k|N = x_k|k + C_k (x_{k+1|N} - x_{k+1|k})``,
``P_k|N = P_k|k + C_k (P_{k+1|N} - P_{k+1|k}) C_k^T``.
"""

from __future__ import annotations

import math

import numpy as np

_VAR_FLOOR = 1e-14
"""Smallest eigenvalue allowed in a smoothed covariance (rad^2, (rad/s)^2: far below any real variance)."""


def rts_smooth(x_post: np.ndarray, P_post: np.ndarray, x_pred: np.ndarray, P_pred: np.ndarray,
               F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smooth a forward pass.

    Parameters
    ----------
    x_post, P_post : (N, n), (N, n, n) filtered state and covariance after step k's updates.
    x_pred, P_pred : (N, n), (N, n, n) prediction of step k from step k-1 (row 0 unused).
    F : (N, n, n) Jacobian of the transition from step k-1 to step k (row 0 unused).

    Returns
    -------
    (x_smooth, P_smooth) : (N, n), (N, n, n).
    """
    x_post = np.asarray(x_post, dtype=float)
    P_post = np.asarray(P_post, dtype=float)
    N = x_post.shape[0]
    if N >= 2:
        # the gains C_k = P_k|k F_{k+1}^T P_{k+1|k}^-1 do not depend on the smoothed values: all in one batched
        # solve; then the recursion, and the covariance floor (below) only where it is needed
        try:
            C_all = np.swapaxes(np.linalg.solve(np.swapaxes(P_pred[1:], 1, 2),
                                                np.swapaxes(P_post[:-1] @ np.swapaxes(F[1:], 1, 2), 1, 2)), 1, 2)
        except np.linalg.LinAlgError:
            C_all = None  # a singular prediction covariance: the per-step pseudo-inverse path
        if C_all is not None:
            xs, Ps = _backward(x_post, P_post, x_pred, P_pred, C_all, floor=False)
            try:
                low = float(np.linalg.eigvalsh(Ps[:-1]).min())  # the last row is P_post[-1] as it is
            except np.linalg.LinAlgError:
                low = -math.inf  # non-finite values: the per-step path (as before this shortcut)
            if low >= _VAR_FLOOR * (1.0 + 1e-6):  # (eigvalsh and the per-step eigh differ in the last bits: at the
                return xs, Ps  # floor itself the per-step path decides, as before this shortcut)
    return _backward(x_post, P_post, x_pred, P_pred, None, floor=True, F=F)


def _backward(x_post: np.ndarray, P_post: np.ndarray, x_pred: np.ndarray, P_pred: np.ndarray,
              C_all: np.ndarray | None, *, floor: bool, F: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The RTS backward recursion with the gains ``C_all`` (N-1, n, n), or computed per step from ``F`` (None).
    ``floor``: the eigenvalues of each smoothed covariance are floored at ``_VAR_FLOOR`` before the next step uses
    it (without, :func:`rts_smooth` keeps the result only when no floor would have applied: the same numbers)."""
    xs = np.array(x_post, dtype=float, copy=True)
    Ps = np.array(P_post, dtype=float, copy=True)
    N = xs.shape[0]
    for k in range(N - 2, -1, -1):
        Pp = P_pred[k + 1]
        if C_all is not None:
            C = C_all[k]
        else:
            assert F is not None
            B = (P_post[k] @ F[k + 1].T).T
            try:
                C = np.linalg.solve(Pp.T, B).T  # P_post F^T Pp^-1 (Pp symmetric)
            except np.linalg.LinAlgError:
                C = (np.linalg.pinv(Pp.T) @ B).T
        xs[k] = x_post[k] + C @ (xs[k + 1] - x_pred[k + 1])
        Pk = P_post[k] + C @ (Ps[k + 1] - Pp) @ C.T
        Pk = 0.5 * (Pk + Pk.T)
        if floor:
            # the difference form loses positive definiteness by cancellation where Pp is huge next to P_post
            # (after an IMU gap's inflation): floor the eigenvalues instead of emitting a negative variance
            w, V = np.linalg.eigh(Pk)
            if w[0] < _VAR_FLOOR:
                Pk = (V * np.maximum(w, _VAR_FLOOR)) @ V.T
        Ps[k] = Pk
    return xs, Ps
