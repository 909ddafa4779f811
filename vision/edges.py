"""Edge maps for correlation-based scene matching: Sobel, Prewitt, Canny and the paper's 9-18-2 MLP.

The MLP edge detector follows the description in seed 001 (Moreira et al., after Braga et al. 2016): a
3x3 window of an Otsu-binarised image is fed to a 9-18-2 network with tanh activations that says "edge"
or "not edge"; it is trained on 24 edge and 2 non-edge 3x3 patterns by gradient descent with momentum
(momentum 0.85, learning rate 0.73, stop when the gradient norm falls below 1e-6). The patterns, the
initialisation and the update rule are ours (the paper does not list them); the training is deterministic
(:func:`train_mlp`, run by ``tools/train_mlp.py``) and its weights are shipped in
``vision/assets/mlp_edges.npz``.

Because the input is binary, the trained network is evaluated once on all 512 possible windows and the
image is classified through that lookup table (exactly the network's answer, without a per-pixel loop).

All functions take 8-bit grayscale images and return float32 edge maps of the same size.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

EDGE_METHODS = ("sobel", "prewitt", "canny", "mlp")
"""Edge detectors available to :func:`edge_map`."""

MLP_WEIGHTS_PATH = Path(__file__).resolve().parent / "assets" / "mlp_edges.npz"


@dataclass(frozen=True, slots=True)
class MlpTrainConfig:
    """Training settings of the paper's MLP edge network.

    learning_rate: 0.73 (paper). momentum: 0.85 (paper). min_grad: stop when the Euclidean norm of the
    gradient of the mean squared error falls below this (paper: 1e-6). max_epochs: hard stop (the paper
    reports 276 epochs). target: tanh target magnitude (+target for the true class, -target otherwise;
    below 1 so that the gradient can vanish). seed: initial weights ``U(-init_range, init_range)``.
    """

    learning_rate: float = 0.73
    momentum: float = 0.85
    min_grad: float = 1e-6
    max_epochs: int = 50000
    target: float = 0.9
    init_range: float = 0.5
    hidden: int = 18
    seed: int = 7


@dataclass(frozen=True, slots=True)
class MlpWeights:
    """A trained 9-H-2 tanh network: ``y = tanh(W2 @ tanh(W1 @ x + b1) + b2)``; x in {-1, +1}^9 (row-major
    3x3 window, white = +1); output 0 = edge, 1 = not edge."""

    W1: np.ndarray
    b1: np.ndarray
    W2: np.ndarray
    b2: np.ndarray
    epochs: int
    final_mse: float
    final_grad: float


def training_patterns() -> tuple[np.ndarray, np.ndarray]:
    """The 26 training patterns: (X (26, 9) in {-1,+1}, labels (26,) 1 = edge, 0 = not edge).

    Edge patterns (24), white pixels listed (the complement of each is in the set too, so both
    polarities appear): 8 axis boundaries (one or two whole rows/columns on one side), 8 diagonal
    boundaries (the 3- or 6-pixel triangle towards one corner), 8 corner blocks (a 2x2 block in one corner
    and its 5-pixel complement). Non-edge (2): all black, all white.
    """
    yy, xx = np.mgrid[-1:2, -1:2]
    pats: list[np.ndarray] = []
    for nx, ny in ((1, 0), (-1, 0), (0, 1), (0, -1)):  # axis boundaries, 3 or 6 pixels set
        proj = nx * xx + ny * yy
        pats += [proj > 0.5, proj > -0.5]
    for nx, ny in ((1, 1), (-1, 1), (1, -1), (-1, -1)):  # diagonal boundaries, 3 or 6 pixels set
        proj = nx * xx + ny * yy
        pats += [proj > 0.5, proj > -0.5]
    for cx, cy in ((1, 1), (-1, 1), (1, -1), (-1, -1)):  # 2x2 corner blocks and their complements
        block = (xx * cx >= 0) & (yy * cy >= 0)
        pats += [block, ~block]
    edges = np.array([p.reshape(9) for p in pats], dtype=bool)
    assert len({tuple(p) for p in edges}) == 24, "edge patterns must be distinct"
    non_edges = np.array([np.zeros(9, bool), np.ones(9, bool)])
    X = np.where(np.vstack([edges, non_edges]), 1.0, -1.0)
    labels = np.r_[np.ones(24, np.int64), np.zeros(2, np.int64)]
    return X, labels


def _forward(params: list[np.ndarray], X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    W1, b1, W2, b2 = params
    h = np.tanh(X @ W1.T + b1)
    return h, np.tanh(h @ W2.T + b2)


def train_mlp(config: MlpTrainConfig = MlpTrainConfig()) -> MlpWeights:
    """Train the 9-18-2 tanh network on :func:`training_patterns`, deterministically.

    Full-batch gradient descent with momentum on the mean squared error, in the form
    ``dW = momentum * dW_prev - learning_rate * (1 - momentum) * grad`` (the classic "gradient descent with
    momentum" rule of the paper's toolbox); stops at ``min_grad`` or ``max_epochs``. float64 throughout.
    """
    X, labels = training_patterns()
    T = np.where(np.eye(2)[1 - labels] > 0, config.target, -config.target)  # col 0 = edge
    rng = np.random.default_rng(config.seed)
    r = config.init_range
    params = [rng.uniform(-r, r, (config.hidden, 9)), rng.uniform(-r, r, config.hidden),
              rng.uniform(-r, r, (2, config.hidden)), rng.uniform(-r, r, 2)]
    velocity = [np.zeros_like(p) for p in params]
    n = X.shape[0] * 2
    grad_norm = float("inf")
    mse = float("inf")
    epoch = 0
    for epoch in range(1, config.max_epochs + 1):  # noqa: B007 (epoch is reported)
        h, y = _forward(params, X)
        err = y - T
        mse = float(np.mean(err**2))
        d2 = (2.0 / n) * err * (1.0 - y**2)  # dE/d(pre-activation of the output layer)
        d1 = (d2 @ params[2]) * (1.0 - h**2)
        grads = [d1.T @ X, d1.sum(0), d2.T @ h, d2.sum(0)]
        grad_norm = float(np.sqrt(sum(float(np.sum(g**2)) for g in grads)))
        if grad_norm < config.min_grad:
            break
        for i, g in enumerate(grads):
            velocity[i] = config.momentum * velocity[i] - config.learning_rate * (1.0 - config.momentum) * g
            params[i] = params[i] + velocity[i]
    W1, b1, W2, b2 = params
    return MlpWeights(W1, b1, W2, b2, epochs=epoch, final_mse=mse, final_grad=grad_norm)


def save_mlp(weights: MlpWeights, path: Path, config: MlpTrainConfig) -> None:
    """Write the weights (and the training settings that produced them) to an ``.npz``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, W1=weights.W1, b1=weights.b1, W2=weights.W2, b2=weights.b2,
             epochs=weights.epochs, final_mse=weights.final_mse, final_grad=weights.final_grad,
             learning_rate=config.learning_rate, momentum=config.momentum, min_grad=config.min_grad,
             target=config.target, init_range=config.init_range, seed=config.seed, hidden=config.hidden)


def load_mlp(path: Path = MLP_WEIGHTS_PATH) -> MlpWeights:
    """Read weights written by :func:`save_mlp` (``ValueError`` naming the file when missing/corrupt)."""
    try:
        with np.load(path) as z:
            w = MlpWeights(z["W1"], z["b1"], z["W2"], z["b2"], int(z["epochs"]), float(z["final_mse"]),
                           float(z["final_grad"]))
    except (OSError, KeyError) as e:
        raise ValueError(f"{path}: cannot read MLP edge weights ({e}); run `python -m tools.train_mlp`") from e
    if w.W1.shape[1] != 9 or w.W2.shape[0] != 2 or w.W2.shape[1] != w.W1.shape[0]:
        raise ValueError(f"{path}: MLP weights have shapes {w.W1.shape}/{w.W2.shape}, expected (H, 9)/(2, H)")
    return w


def mlp_lookup_table(weights: MlpWeights) -> np.ndarray:
    """(512,) bool: the network's edge decision for every binary 3x3 window; index bit ``3*i + j`` is the
    pixel at row i, column j of the window (1 = white)."""
    idx = np.arange(512)
    bits = (idx[:, None] >> np.arange(9)[None, :]) & 1
    _, y = _forward([weights.W1, weights.b1, weights.W2, weights.b2], np.where(bits > 0, 1.0, -1.0))
    return y[:, 0] > y[:, 1]


@lru_cache(maxsize=1)
def _shipped_lut() -> np.ndarray:
    return mlp_lookup_table(load_mlp())


_POW2_KERNEL = (2.0 ** np.arange(9, dtype=np.float32)).reshape(3, 3)


def otsu_binary(gray: np.ndarray) -> np.ndarray:
    """Otsu binarisation (uint8 0/1)."""
    _, b = cv2.threshold(gray, 0, 1, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return b


def mlp_edges(gray: np.ndarray, lut: np.ndarray | None = None) -> np.ndarray:
    """Edges by the MLP on the Otsu-binarised image (float32 0/1); ``lut`` from :func:`mlp_lookup_table`
    (default: the shipped weights)."""
    table = _shipped_lut() if lut is None else lut
    b = otsu_binary(gray).astype(np.float32)
    # filter2D correlates: pixel (y+i-1, x+j-1) gets weight 2^(3i+j), i.e. the window index above
    code = cv2.filter2D(b, cv2.CV_32F, _POW2_KERNEL, borderType=cv2.BORDER_REPLICATE)
    return table[np.rint(code).astype(np.int32)].astype(np.float32)


_PREWITT_X = np.array([[-1, 0, 1], [-1, 0, 1], [-1, 0, 1]], np.float32)


def edge_map(gray: np.ndarray, method: str) -> np.ndarray:
    """Edge map of an 8-bit grayscale image (float32, same size).

    ``sobel`` / ``prewitt``: gradient magnitude of the 3x3 operator (continuous, not thresholded, so that the
    correlation surface is smooth); ``canny``: binary Canny edges (0/1) with hysteresis thresholds from
    Otsu's threshold (high = Otsu, low = Otsu / 2) after a 5x5 Gaussian blur; ``mlp``: :func:`mlp_edges`.
    """
    if gray.ndim != 2 or gray.dtype != np.uint8:
        raise ValueError(f"edge_map needs an 8-bit grayscale image, got {gray.dtype} {gray.shape}")
    if method == "sobel":
        g = gray.astype(np.float32)
        return cv2.magnitude(cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3))
    if method == "prewitt":
        g = gray.astype(np.float32)
        return cv2.magnitude(cv2.filter2D(g, cv2.CV_32F, _PREWITT_X), cv2.filter2D(g, cv2.CV_32F, _PREWITT_X.T))
    if method == "canny":
        blur = cv2.GaussianBlur(gray, (5, 5), 0)
        otsu, _ = cv2.threshold(blur, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        return (cv2.Canny(blur, 0.5 * otsu, otsu) > 0).astype(np.float32)
    if method == "mlp":
        return mlp_edges(gray)
    raise ValueError(f"unknown edge method {method!r}; choose one of {', '.join(EDGE_METHODS)}")
