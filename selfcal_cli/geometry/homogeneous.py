"""Homogeneous coordinates and Hartley normalisation.

Shapes follow the house style: points are rows, ``x (N,2)``, ``X (N,3)``,
homogeneous ``x_h (N,3)``, ``X_h (N,4)``.
"""

from __future__ import annotations

import numpy as np


def to_homogeneous(x: np.ndarray) -> np.ndarray:
    """Append a column of ones: ``(N,d) -> (N,d+1)``.

    >>> to_homogeneous(np.array([[1.0, 2.0]])).tolist()
    [[1.0, 2.0, 1.0]]
    """
    x = np.asarray(x, dtype=float)
    return np.concatenate([x, np.ones((*x.shape[:-1], 1))], axis=-1)


def from_homogeneous(x_h: np.ndarray) -> np.ndarray:
    """Divide by the last coordinate: ``(N,d+1) -> (N,d)``.

    >>> from_homogeneous(np.array([[2.0, 4.0, 2.0]])).tolist()
    [[1.0, 2.0]]
    """
    x_h = np.asarray(x_h, dtype=float)
    return x_h[..., :-1] / x_h[..., -1:]


def normalize_rows(a: np.ndarray) -> np.ndarray:
    """Scale every row to unit Euclidean norm (Hartley §9 normalises X_j so)."""
    a = np.asarray(a, dtype=float)
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def hartley_normalization(x: np.ndarray) -> np.ndarray:
    """Similarity T (d+1,d+1) with centroid 0 and mean distance sqrt(d).

    Hartley & Zisserman 2nd ed., §4.4.4. Apply as ``x_n = T @ x_h``.

    Parameters
    ----------
    x : (N, d) inhomogeneous points, or a batch (..., N, d) of point sets (then T is (..., d+1, d+1)).
    """
    x = np.asarray(x, dtype=float)
    if x.ndim < 2:
        raise ValueError(f"{x.shape=} but expected (N,d) or (...,N,d).")
    d = x.shape[-1]
    centroid = x.mean(axis=-2)
    mean_dist = np.linalg.norm(x - centroid[..., None, :], axis=-1).mean(axis=-1)
    scale = np.sqrt(d) / np.maximum(mean_dist, np.finfo(float).tiny)
    T = np.broadcast_to(np.eye(d + 1), x.shape[:-2] + (d + 1, d + 1)).copy()
    T[..., :d, :d] *= scale[..., None, None]
    T[..., :d, d] = -scale[..., None] * centroid
    return T


def skew_matrix(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[v]_x`` with ``[v]_x @ w == cross(v, w)``."""
    x, y, z = np.asarray(v, dtype=float)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def null_space_vector(A: np.ndarray) -> np.ndarray:
    """Unit right singular vector of the smallest singular value of A."""
    return np.linalg.svd(A)[2][-1]


def orthonormal_complement(v: np.ndarray) -> np.ndarray:
    """Basis (n, n-1) of the tangent space of the unit sphere at ``v``.

    Built from a Householder reflection, so it is smooth and well conditioned
    at every v. Used for minimal updates of homogeneous quantities
    (projective points and camera matrices) in bundle adjustment.
    """
    v = np.asarray(v, dtype=float)
    n = v.shape[-1]
    v = v / np.linalg.norm(v)
    e = np.zeros(n)
    e[0] = 1.0 if v[0] < 0 else -1.0  # reflect away from v to avoid cancellation
    u = v - e
    u /= np.linalg.norm(u)
    Q = np.eye(n) - 2.0 * np.outer(u, u)  # Q @ e = v, Q orthogonal
    return np.delete(Q, 0, axis=1)
