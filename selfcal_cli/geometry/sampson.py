"""Sampson errors: the first-order geometric error of a correspondence to F or H.

One module for every caller (projective initial pair, the planar-or-general
decision, the planar homographies and their distortion fit). Points are
rows ``x1, x2 (N,2)`` in any one coordinate frame; the distances come out
in that frame's units.

- F: ``x2_h^T F x1_h = 0``, Hartley & Zisserman 2nd ed. eq. (11.9).
- H: ``x2 ~ H x1``, the algebraic error (two rows of ``x2_h ^ H x1_h``)
  whitened by its first-order covariance over the four coordinates
  (H&Z §4.2.6), so that ``|r_i|^2`` is point i's Sampson distance.
"""

from __future__ import annotations

import numpy as np

from .homogeneous import to_homogeneous

__all__ = ["sampson_distance_sq_F", "sampson_residuals_H", "sampson_distance_sq_H"]


def sampson_distance_sq_F(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Squared Sampson distances (N,) of correspondences x1, x2 (N,2) to F (3,3) (H&Z eq. 11.9).

    Batched: F (..., 3, 3) with x1, x2 (..., N, 2) give (..., N), one F per point set (the division-model
    search scores every λ of a pair at once).

    >>> F = np.array([[0.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # a pure x-translation: y2 = y1
    >>> sampson_distance_sq_F(F, np.array([[0.0, 0.0]]), np.array([[5.0, 2.0]])).tolist()
    [2.0]
    """
    a, b = to_homogeneous(x1), to_homogeneous(x2)
    Fa, Ftb = a @ np.swapaxes(F, -1, -2), b @ F
    num = np.sum(b * Fa, axis=-1) ** 2
    den = Fa[..., 0] ** 2 + Fa[..., 1] ** 2 + Ftb[..., 0] ** 2 + Ftb[..., 1] ** 2
    return num / np.maximum(den, np.finfo(float).tiny)


def sampson_residuals_H(h: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Sampson residuals of ``x2 ~ H x1``: (2N,) for h (9,), or (b,2N) for a batch h (b,9).

    Point i's two residuals are ``r[2i:2i+2]``; ``|r_i|^2`` is its Sampson distance.
    """
    h = np.asarray(h, float)
    single = h.ndim == 1
    H = h.reshape(-1, 3, 3)
    p = np.column_stack([x1, np.ones(len(x1))])
    a = np.einsum("bij,nj->bni", H, p)  # (b,N,3): rows H_k . p
    a1, a2, a3 = a[..., 0], a[..., 1], a[..., 2]
    xp, yp = x2[:, 0], x2[:, 1]
    e1, e2 = yp * a3 - a2, a1 - xp * a3
    # J = d e / d(x, y, x', y'); S = J J^T (2x2, per point) in closed form.
    j11 = yp * H[:, 2, 0, None] - H[:, 1, 0, None]
    j12 = yp * H[:, 2, 1, None] - H[:, 1, 1, None]
    j21 = H[:, 0, 0, None] - xp * H[:, 2, 0, None]
    j22 = H[:, 0, 1, None] - xp * H[:, 2, 1, None]
    s11 = j11 * j11 + j12 * j12 + a3 * a3
    s12 = j11 * j21 + j12 * j22
    s22 = j21 * j21 + j22 * j22 + a3 * a3
    tiny = np.finfo(float).tiny
    l11 = np.sqrt(np.maximum(s11, tiny))
    l21 = s12 / l11
    l22 = np.sqrt(np.maximum(s22 - l21 * l21, tiny))
    r1 = e1 / l11
    r = np.stack([r1, (e2 - l21 * r1) / l22], axis=-1).reshape(len(H), -1)
    return r[0] if single else r


def sampson_distance_sq_H(H: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Squared Sampson distances (N,) of correspondences x1, x2 (N,2) to ``x2 ~ H x1`` (H&Z §4.2.6).

    >>> H = np.diag([1.0, 1.0, 1.0])
    >>> sampson_distance_sq_H(H, np.array([[0.0, 0.0]]), np.array([[2.0, 0.0]])).round(12).tolist()
    [2.0]
    """
    r = sampson_residuals_H(np.asarray(H, float).ravel(), np.asarray(x1, float), np.asarray(x2, float))
    return np.sum(r.reshape(-1, 2) ** 2, axis=1)
