"""Two-view projective geometry: F, its canonical camera pair, parallax tests.

All inputs are normalised image coordinates (see docs/conventions.md).
"""

from __future__ import annotations

from dataclasses import dataclass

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


def homography_sampson_sq(H: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Squared Sampson distances (N,) to ``x2 ~ H x1``: ``rᵀ (J Jᵀ)⁻¹ r`` of the 2 algebraic residuals (H&Z 4.2.6)."""
    h1 = to_homogeneous(x1)
    a, b, c = (h1 @ H.T).T
    u2, v2 = x2[:, 0], x2[:, 1]
    r = np.column_stack([u2 * c - a, v2 * c - b])
    J1 = np.column_stack([u2 * H[2, 0] - H[0, 0], u2 * H[2, 1] - H[0, 1], c, np.zeros_like(c)])
    J2 = np.column_stack([v2 * H[2, 0] - H[1, 0], v2 * H[2, 1] - H[1, 1], np.zeros_like(c), c])
    s11, s12, s22 = np.sum(J1 * J1, 1), np.sum(J1 * J2, 1), np.sum(J2 * J2, 1)
    det = np.maximum(s11 * s22 - s12 ** 2, np.finfo(float).tiny)
    return (s22 * r[:, 0] ** 2 - 2 * s12 * r[:, 0] * r[:, 1] + s11 * r[:, 1] ** 2) / det


def gric(e_sq: np.ndarray, sigma: float, *, d: int, k: int, r: int = 4, lambda3: float = 2.0) -> float:
    """Torr's GRIC (CVPR 1997) of a model of dimension ``d`` with ``k`` parameters on ``n = len(e_sq)`` data of dimension r.

    ``GRIC = Σ ρ(e²/σ²) + ln(r) d n + ln(r n) k`` with ``ρ(x) = min(x, λ3 (r − d))``.
    """
    n = len(e_sq)
    rho = np.minimum(e_sq / sigma ** 2, lambda3 * (r - d))
    return float(rho.sum() + np.log(r) * d * n + np.log(r * n) * k)


CHI2_1_MEDIAN = 0.4549364231195724  # median of chi-square with 1 degree of freedom


@dataclass(frozen=True)
class PairGeometry:
    """F and H of one image pair, the GRIC evidence between them, and the pair's kind.

    ``kind`` is "general" (F explains the matches better: parallax off any
    plane), "planar" (one homography explains them: a plane seen with
    parallax) or "no_parallax" (H is conjugate to a rotation and wins, or
    loses only by what a degenerate F gains from its free epipole: a pure
    rotation or a near-duplicate view). ``F_inliers`` is over the (evenly
    subsampled) correspondences that were fitted, ``sample`` their indices.
    """

    F: np.ndarray
    H: np.ndarray
    F_inliers: np.ndarray
    sample: np.ndarray
    sigma_px: float
    gric_F: float
    gric_H: float
    H_F_inlier_ratio: float
    rotation_like: bool
    kind: str

    @property
    def gric_excess_per_point(self) -> float:
        """(GRIC_H − GRIC_F) / n: how much better F explains each match (> 0 for parallax)."""
        return (self.gric_H - self.gric_F) / max(len(self.sample), 1)


def is_rotation_like(H: np.ndarray, *, tolerance: float = 0.02) -> bool:
    """Whether H (3,3) has eigenvalues of equal modulus (a conjugate of a rotation: a pure rotation's H ~ K R K⁻¹)."""
    det = np.linalg.det(H)
    if not np.isfinite(det) or det == 0:
        return False
    moduli = np.abs(np.linalg.eigvals(H / np.cbrt(det)))
    return bool(np.max(np.abs(moduli - 1.0)) < tolerance)


def pair_geometry(x1: np.ndarray, x2: np.ndarray, *, max_error_px: float, seed: int, max_points: int = 500,
                  min_sigma_px: float = 0.25, lambda3: float = 2.0, rotation_tolerance: float = 0.02,
                  degenerate_margin_per_point: float = 0.7) -> PairGeometry | None:
    """F and H by LO-RANSAC on a pair's matches (pixels, (N,2)), Torr's GRIC of each and the pair's kind.

    At most ``max_points`` evenly spaced matches are used (a statistic, not
    a fit). σ is estimated from the median Sampson error of the F inliers
    (χ²₁ median), floored at ``min_sigma_px``. With no parallax F is
    degenerate (F = [e']ₓ H for any e') and its free epipole absorbs part of
    the noise, so GRIC favours F by up to ~0.4 per point: a rotation-like H
    within ``degenerate_margin_per_point`` of F counts as "no_parallax".
    None when F or H cannot be fitted.
    """
    x1, x2 = np.asarray(x1, float), np.asarray(x2, float)
    sample = np.arange(len(x1))
    if len(x1) > max_points:
        sample = np.linspace(0, len(x1) - 1, max_points).astype(int)
    a, b = x1[sample], x2[sample]
    if len(a) < 8:
        return None
    ransac = ransac_options(max_error_px, seed)
    f = pycolmap.estimate_fundamental_matrix(a, b, ransac)
    h = pycolmap.estimate_homography_matrix(a, b, ransac)
    if f is None or h is None:
        return None
    F, H = np.asarray(f["F"]), np.asarray(h["H"])
    eF, eH = sampson_distance_sq(F, a, b), homography_sampson_sq(H, a, b)
    f_inl = eF < max_error_px ** 2
    sigma = max(min_sigma_px, float(np.sqrt(np.median(eF[f_inl]) / CHI2_1_MEDIAN)) if f_inl.any() else 1.0)
    gF = gric(eF, sigma, d=3, k=7, lambda3=lambda3)
    gH = gric(eH, sigma, d=2, k=8, lambda3=lambda3)
    ratio = float((f_inl & (eH < max_error_px ** 2)).sum() / max(int(f_inl.sum()), 1))
    rotation = is_rotation_like(H, tolerance=rotation_tolerance)
    if rotation and gH - gF < degenerate_margin_per_point * len(a):
        kind = "no_parallax"
    else:
        kind = "general" if gF < gH else "planar"
    return PairGeometry(F, H, f_inl, sample, sigma, gF, gH, ratio, rotation, kind)


def nearest_essential(E: np.ndarray) -> np.ndarray:
    """The closest essential matrix (two equal singular values, one zero) in Frobenius norm, unit norm."""
    U, S, Vt = np.linalg.svd(E)
    return U @ np.diag([1.0, 1.0, 0.0]) @ Vt / np.sqrt(2.0)


def quasi_euclidean_pair(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Canonical cameras of F (normalised by a nominal calibration K₀) in a near-metric frame.

    Beardsley, Zisserman & Murray (IJCV 1997): among the camera pairs
    ``P0 = [I | 0]``, ``P1 = [[e']ₓ F + e' aᵀ | λ e']`` that F allows (Hartley
    §6), choose the one closest to the metric pair ``[R | t]`` that the
    nearest essential matrix of F gives (R, t by cheirality of the inliers
    x1, x2 (N,2)). When K₀ is close to the true K, later views register with
    calibrated estimators and the projective bundle adjustment starts near
    its minimum in the directions that a dominant plane leaves weak.
    Returns P0, P1 (unit norm) and the median angle (degrees) between the
    rays of the inliers in the metric pair (a parallax measure under K₀).
    """
    E = nearest_essential(F)
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U = -U
    if np.linalg.det(Vt) < 0:
        Vt = -Vt
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    a, b = to_homogeneous(x1), to_homogeneous(x2)
    best = None
    for R in (U @ W @ Vt, U @ W.T @ Vt):
        for t in (U[:, 2], -U[:, 2]):
            # depths of the two rays by the midpoint method: z1 a ≈ R⁻¹(z2 b − t)
            Rb = b @ R  # rows R^T b
            A = np.stack([a, -Rb], axis=2)  # (N,3,2)
            rhs = -np.broadcast_to(R.T @ t, a.shape)
            ATA = np.einsum("nki,nkj->nij", A, A)
            ATb = np.einsum("nki,nk->ni", A, rhs)
            z = np.linalg.solve(ATA + 1e-12 * np.eye(2), ATb[:, :, None])[:, :, 0]
            score = int(np.sum((z[:, 0] > 0) & (z[:, 1] > 0)))
            if best is None or score > best[0]:
                best = (score, R, t)
    _, R, t = best
    e2 = null_space_vector(F.T)
    e2 = e2 / np.linalg.norm(e2)
    # P1 = [[e']x F + e' a^T | lam e'] closest to mu [R | t]: linear least squares in (a, lam) for the mu fitted
    M0 = skew_matrix(e2) @ F
    target = np.hstack([R, t[:, None]])
    # unknowns y = (a1, a2, a3, lam, nu) with  [M0 + e' a^T | lam e'] - nu target = 0,  nu fixed by the norm below
    A = np.zeros((12, 5))
    for i in range(3):
        for j in range(3):
            A[4 * i + j, j] = e2[i]
        A[4 * i + 3, 3] = e2[i]
    A[:, 4] = -target.ravel()
    rhs = -np.hstack([M0, np.zeros((3, 1))]).ravel()
    y = np.linalg.lstsq(A, rhs, rcond=None)[0]
    P1 = np.hstack([M0 + np.outer(e2, y[:3]), y[3] * e2[:, None]])
    if y[4] < 0:
        P1 = -P1
    rays1 = a / np.linalg.norm(a, axis=1, keepdims=True)
    rays2 = Rb / np.linalg.norm(Rb, axis=1, keepdims=True)
    angle = np.degrees(np.arccos(np.clip(np.sum(rays1 * rays2, axis=1), -1.0, 1.0)))
    P0 = np.hstack([np.eye(3), np.zeros((3, 1))])
    return P0, P1 / np.linalg.norm(P1), float(np.median(angle))
