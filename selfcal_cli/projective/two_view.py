"""Two-view projective geometry: F, its canonical camera pair, parallax tests.

All inputs are normalised image coordinates (see docs/conventions.md).
"""

from __future__ import annotations

import numpy as np
import pycolmap

from ..geometry.homogeneous import hartley_normalization, null_space_vector, skew_matrix, to_homogeneous


def ransac_options(max_error_px: float, seed: int) -> pycolmap.RANSACOptions:
    """COLMAP's RANSAC options for F and H with a pixel threshold and a fixed seed (repeatable runs).

    pycolmap's floor of 1000 trials stays: with 100, the first all-inlier
    sample of a noisy pure rotation ended H's search with a rough H, and
    GRIC then preferred F (tests/test_run_scene_type.py).
    """
    options = pycolmap.RANSACOptions()
    options.max_error = max_error_px
    options.random_seed = int(seed)
    return options


def fundamental_eight_point(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """F (3,3), ||F|| = 1, rank 2, with ``x2_h^T F x1_h = 0``.

    Normalised 8-point algorithm (Hartley & Zisserman, algorithm 11.1);
    minimal sample 8, any N >= 8 in least squares.
    """
    x1, x2 = np.asarray(x1, float), np.asarray(x2, float)
    if x1.shape != x2.shape or x1.ndim != 2 or x1.shape[1] != 2 or len(x1) < 8:
        raise ValueError(f"{x1.shape=} and {x2.shape=} but expected two (N,2), N >= 8.")
    T1, T2 = hartley_normalization(x1), hartley_normalization(x2)
    a = to_homogeneous(x1) @ T1.T
    b = to_homogeneous(x2) @ T2.T
    A = (b[:, :, None] * a[:, None, :]).reshape(-1, 9)
    F = null_space_vector(A).reshape(3, 3)
    U, S, Vt = np.linalg.svd(F)
    F = U @ np.diag([S[0], S[1], 0.0]) @ Vt
    F = T2.T @ F @ T1
    return F / np.linalg.norm(F)


def sampson_distance_sq(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Squared Sampson distance (N,) of correspondences to F (H&Z eq. 11.9)."""
    a, b = to_homogeneous(x1), to_homogeneous(x2)
    Fa, Ftb = a @ F.T, b @ F
    num = np.einsum("ij,ij->i", b, Fa) ** 2
    den = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Ftb[:, 0] ** 2 + Ftb[:, 1] ** 2
    return num / np.maximum(den, np.finfo(float).tiny)


def canonical_cameras(F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera pair ``P0 = [I|0]``, ``P1 = [[e']_x F + e' a^T | e']`` of F.

    Hartley §6 (F = [p']_x M gives (I|0), (M|p')); H&Z result 9.14. The
    free vector a is chosen so that the left 3x3 of P1 is well conditioned
    (a = e' makes M = [e']_x F + e' e'^T of full rank).
    """
    e2 = null_space_vector(F.T)  # left epipole: e2^T F = 0
    e2 = e2 / np.linalg.norm(e2)
    M = skew_matrix(e2) @ F + np.outer(e2, e2) * np.linalg.norm(F)
    P0 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P1 = np.hstack([M, e2[:, None]])
    return P0, P1 / np.linalg.norm(P1)


def homography_dlt(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """H (3,3) with ``x2 ~ H x1`` by the normalised DLT (H&Z algorithm 4.2)."""
    T1, T2 = hartley_normalization(x1), hartley_normalization(x2)
    a = to_homogeneous(x1) @ T1.T
    b = to_homogeneous(x2) @ T2.T
    zeros = np.zeros_like(a)
    rows1 = np.hstack([zeros, -b[:, 2:3] * a, b[:, 1:2] * a])
    rows2 = np.hstack([b[:, 2:3] * a, zeros, -b[:, 0:1] * a])
    H = null_space_vector(np.vstack([rows1, rows2])).reshape(3, 3)
    return np.linalg.solve(T2, H @ T1)


def transfer_error(H: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Distance (N,) from x2 to H x1."""
    p = to_homogeneous(x1) @ H.T
    return np.linalg.norm(p[:, :2] / p[:, 2:] - x2, axis=1)
