"""Projective to Euclidean upgrade: the 8-parameter LM of Hartley §7.

Unknowns are K (5 entries, K[2,2] = 1) and the plane vector v (3). For each
view i other than the reference (P_ref = [I | 0]) the matrix
``(A_i - m_i v^T) K = K'_i R_i`` (eq. 4) is split by RQ, and
``X_i = K^{-1} K'_i`` should be the identity. Cost (5) is
``sum_i ||alpha_i X_i - I||^2`` with alpha_i making the squares of the
diagonal of alpha_i X_i sum to 3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.camera import rq_batch
from ..optim.lm import LMOptions, levenberg_marquardt

_UPPER = np.triu_indices(3)


def pack(K: np.ndarray, v: np.ndarray, *, square_pixels: bool = False, centred: bool = False) -> np.ndarray:
    """The 8 parameters (fx, s, cx, fy, cy, v1, v2, v3), or 6 (f, cx, cy, v) for square pixels.

    Square pixels and zero skew is the restriction of Hartley's footnote 2;
    the pipeline uses it when the motion leaves the full K undetermined.
    """
    K = K / K[2, 2]
    if centred:  # square pixels, zero skew and the principal point at the origin
        return np.array([np.sqrt(abs(K[0, 0] * K[1, 1])), *v])
    if square_pixels:
        return np.array([np.sqrt(abs(K[0, 0] * K[1, 1])), K[0, 2], K[1, 2], *v])
    return np.array([K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2], *v])


def unpack(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`pack` (the length tells which parametrisation); p (n,) or a batch (k, n)."""
    p = np.asarray(p, float)
    q = np.atleast_2d(p)
    K = np.zeros((len(q), 3, 3))
    K[:, 2, 2] = 1.0
    n = q.shape[1]
    if n == 4:
        K[:, 0, 0] = K[:, 1, 1] = q[:, 0]
    elif n == 6:
        K[:, 0, 0] = K[:, 1, 1] = q[:, 0]
        K[:, 0, 2], K[:, 1, 2] = q[:, 1], q[:, 2]
    else:
        K[:, 0, 0], K[:, 0, 1], K[:, 0, 2], K[:, 1, 1], K[:, 1, 2] = q[:, :5].T
    v = q[:, n - 3:]
    return (K[0], v[0]) if p.ndim == 1 else (K, v)


def upgrade_residuals(p: np.ndarray, P_others: np.ndarray) -> np.ndarray:
    """Residual vector (6(V-1),) of cost (5): upper triangle of alpha_i X_i - I.

    ``p`` may be a batch (k, n) of parameter vectors; the result is then (k, 6(V-1)).
    """
    K, v = unpack(np.atleast_2d(p))
    k, m = len(K), len(P_others)
    A, e = P_others[None, :, :, :3], P_others[None, :, :, 3:]
    W = (A - e * v[:, None, None, :]) @ K[:, None]  # (k, V-1, 3, 3)
    K_i, _ = rq_batch(W.reshape(k * m, 3, 3))
    X = np.linalg.inv(K)[:, None] @ K_i.reshape(k, m, 3, 3)
    alpha = np.sqrt(3.0 / np.sum(np.diagonal(X, axis1=2, axis2=3) ** 2, axis=2))
    res = alpha[:, :, None, None] * X - np.eye(3)
    out = res[:, :, _UPPER[0], _UPPER[1]].reshape(k, -1)
    return out[0] if np.ndim(p) == 1 else out


def upgrade_jacobian(p: np.ndarray, P_others: np.ndarray, *, relative_step: float = 1e-4,
                     absolute_step: float = 1e-6) -> np.ndarray:
    """Forward differences of :func:`upgrade_residuals` with Hartley's §4.3 steps, in one batched call."""
    p = np.asarray(p, float)
    shifted = p + np.diag(np.maximum(np.abs(relative_step * p), absolute_step))
    f = upgrade_residuals(np.vstack([p, shifted]), P_others)
    return ((f[1:] - f[0]) / np.diag(shifted - p)[:, None]).T


@dataclass(frozen=True)
class UpgradeResult:
    K: np.ndarray  # (3,3), in the frame's (normalised) image coordinates
    v: np.ndarray  # (3,)
    cost: float
    initial_cost: float
    iterations: int


def refine_upgrade(
    P: np.ndarray, K0: np.ndarray, v0: np.ndarray, *, reference_view: int, options: LMOptions | None = None,
    square_pixels: bool = False,
    centred: bool = False,
) -> UpgradeResult:
    """Minimise cost (5) over (K, v) from a starting point (Hartley §7, §10 step 4)."""
    others = np.arange(len(P)) != reference_view
    P_others = np.asarray(P, float)[others]
    result = levenberg_marquardt(
        lambda p: upgrade_residuals(p, P_others),
        pack(K0, v0, square_pixels=square_pixels, centred=centred),
        jac=lambda p: upgrade_jacobian(p, P_others),  # Hartley's forward differences, batched
        # A relative cost decrease of 1e-12 is far below what the noise resolves.
        options=options or LMOptions(max_iterations=200, min_increment=1e-14, function_tolerance=1e-12),
    )
    K, v = unpack(result.x)
    # Upper-triangular K with a negative diagonal entry is the same conic;
    # keep the positive representative.
    D = np.diag(np.sign(np.diag(K)))
    K = K @ D
    return UpgradeResult(K=K / K[2, 2], v=v, cost=float(result.cost), initial_cost=float(result.initial_cost),
                         iterations=result.iterations)
