"""Calibration from a known plane at infinity (Hartley §8).

With the plane at infinity (v, 1) known, each camera P_i = [A_i | m_i]
gives the infinite homography from the reference view (P_0 = [I | 0]),
``B_i = alpha_i (A_i - m_i v^T)``, det B_i = 1 (this is A_i (I + t_i v^T)
of eq. (3)), and the dual image of the absolute conic C = K K^T satisfies
eq. (6): ``C B_i^{-T} = B_i C``, i.e. ``B_i C B_i^T = C``.
"""

from __future__ import annotations

import numpy as np

# Index pairs of the 6 independent entries (a, b, c, d, e, f) of symmetric C.
_SYM_INDEX = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]


def _duplication_matrix() -> np.ndarray:
    """D (9,6) with vec(C) = D @ c for c the 6 independent entries."""
    D = np.zeros((9, 6))
    for k, (i, j) in enumerate(_SYM_INDEX):
        D[3 * i + j, k] = 1.0
        D[3 * j + i, k] = 1.0
    return D


_DUP = _duplication_matrix()


def infinite_homographies(P: np.ndarray, v: np.ndarray) -> np.ndarray:
    """B_i (V,3,3) = alpha_i (A_i - m_i v^T), scaled to det B_i = 1; for a batch of planes v (k,3), (k,V,3,3)."""
    P, v = np.asarray(P, float), np.asarray(v, float)
    B = P[..., :3] - P[..., 3:] * v[..., None, None, :]
    return B / np.cbrt(np.linalg.det(B))[..., None, None]


def diac_from_homographies(B: np.ndarray) -> tuple[np.ndarray, float | np.ndarray]:
    """Least-squares C (3,3) of ``B_i C B_i^T = C`` over all views (eq. 6).

    Returns C (sign chosen so that trace C > 0) and the ratio of the two
    smallest singular values of the stacked system (small = well determined).
    For a batch B (k,V,3,3): C (k,3,3) and the ratios (k,).
    """
    B = np.asarray(B, float)
    kron = np.einsum("...nij,...nkl->...nikjl", B, B).reshape(B.shape[:-2] + (9, 9))
    A = ((kron - np.eye(9)) @ _DUP).reshape(B.shape[:-3] + (-1, 6))  # (..., 9V, 6)
    _, S, Vt = np.linalg.svd(A, full_matrices=False)
    c = Vt[..., -1, :]
    C = np.zeros(B.shape[:-3] + (3, 3))
    for k, (i, j) in enumerate(_SYM_INDEX):
        C[..., i, j] = C[..., j, i] = c[..., k]
    C = C * np.where(np.trace(C, axis1=-2, axis2=-1) < 0, -1.0, 1.0)[..., None, None]
    ratio = S[..., -1] / np.maximum(S[..., -2], np.finfo(float).tiny)
    return C, (float(ratio) if B.ndim == 3 else ratio)


def upper_cholesky(C: np.ndarray) -> np.ndarray | None:
    """Upper-triangular K (K[2,2] = 1) with ``C = K K^T``; None if C is not PD.

    The Cholesky factor of the flipped matrix J C J is flipped back:
    J C J = L L^T gives C = (J L J)(J L J)^T with J L J upper triangular.
    """
    J = np.eye(3)[::-1]
    try:
        L = np.linalg.cholesky(J @ C @ J)
    except np.linalg.LinAlgError:
        return None
    K = J @ L @ J
    return K / K[2, 2]


def calibration_from_plane(P: np.ndarray, v: np.ndarray, *, reference_view: int) -> tuple[np.ndarray | None, float]:
    """K from the plane at infinity (v, 1) by eq. (6) and Cholesky.

    Parameters
    ----------
    P : (V,3,4) cameras with ``P[reference_view] = [I | 0]``.
    v : (3,) plane vector.

    Returns
    -------
    K (3,3) or None when C is not positive definite, and the conditioning
    ratio from :func:`diac_from_homographies`.
    """
    others = np.arange(len(P)) != reference_view
    B = infinite_homographies(P[others], v)
    C, ratio = diac_from_homographies(B)
    return upper_cholesky(C), ratio


def calibrations_from_planes(P: np.ndarray, vs: np.ndarray, *, reference_view: int) -> np.ndarray:
    """:func:`calibration_from_plane` of every plane vector of ``vs`` (k,3) in one batch: K (k,3,3), NaN where C
    is not positive definite (the cheiral-region search scores hundreds of candidate planes)."""
    others = np.arange(len(P)) != reference_view
    C, _ = diac_from_homographies(infinite_homographies(np.asarray(P, float)[others], vs))
    K = np.full(C.shape, np.nan)
    for n in np.flatnonzero(np.all(np.isfinite(C), axis=(1, 2))):  # 3x3 Cholesky: its own PD test decides
        factor = upper_cholesky(C[n])
        if factor is not None:
            K[n] = factor
    return K
