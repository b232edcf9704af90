"""Camera resection: P from 3-D/2-D correspondences by DLT inside RANSAC."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Sutherland's DLT needs 6 points for the 11 dof of P (Hartley §6).
MIN_SAMPLE_SIZE = 6


def resection_dlt(X_h: np.ndarray, x: np.ndarray) -> np.ndarray:
    """P (3,4), ||P|| = 1, minimising the algebraic error of ``x ~ P X_h``.

    H&Z algorithm 7.1 (points normalised to unit norm, rows scaled).
    """
    X_h = np.asarray(X_h, float)
    X_h = X_h / np.linalg.norm(X_h, axis=1, keepdims=True)
    n = len(X_h)
    A = np.zeros((2 * n, 12))
    A[0::2, 4:8] = -X_h
    A[0::2, 8:12] = x[:, 1:2] * X_h
    A[1::2, 0:4] = X_h
    A[1::2, 8:12] = -x[:, 0:1] * X_h
    # The 12x12 normal matrix, not an SVD of the (2N,12) system: same null
    # vector, cost independent of N beyond one GEMM.
    return np.linalg.eigh(A.T @ A)[1][:, 0].reshape(3, 4)


def _batched_resection(X_h: np.ndarray, x: np.ndarray) -> np.ndarray:
    """resection_dlt for a batch of samples: X_h (B,n,4), x (B,n,2) -> (B,3,4)."""
    B, n, _ = X_h.shape
    A = np.zeros((B, 2 * n, 12))
    A[:, 0::2, 4:8] = -X_h
    A[:, 0::2, 8:12] = x[:, :, 1:2] * X_h
    A[:, 1::2, 0:4] = X_h
    A[:, 1::2, 8:12] = -x[:, :, 0:1] * X_h
    # Pad to a square system so the batched SVD returns the null vector.
    if 2 * n < 12:
        A = np.concatenate([A, np.zeros((B, 12 - 2 * n, 12))], axis=1)
    return np.linalg.svd(A)[2][:, -1].reshape(B, 3, 4)


def _errors(P: np.ndarray, X_h: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Reprojection errors (B,N) of N points for B hypotheses."""
    p = (X_h @ P.reshape(-1, 4).T).reshape(len(X_h), -1, 3)  # (N,B,3): one GEMM for every hypothesis
    with np.errstate(divide="ignore", invalid="ignore"):
        e = np.hypot(p[..., 0] / p[..., 2] - x[:, :1], p[..., 1] / p[..., 2] - x[:, 1:])
    return np.where(np.isfinite(e), e, np.inf).T


@dataclass(frozen=True)
class ResectionResult:
    P: np.ndarray | None
    inliers: np.ndarray  # (N,) bool
    num_trials: int


def resection_ransac(
    X_h: np.ndarray,
    x: np.ndarray,
    *,
    max_error: float,
    rng: np.random.Generator,
    confidence: float = 0.9999,
    max_trials: int = 2000,
    batch_size: int = 64,
) -> ResectionResult:
    """Robust DLT resection (RANSAC, minimal sample 6), refit on the inliers.

    Parameters
    ----------
    X_h : (N,4) homogeneous points; x : (N,2) their observations.
    max_error : inlier threshold on the reprojection error, in x's units.
    """
    X_h = np.asarray(X_h, float)
    X_h = X_h / np.linalg.norm(X_h, axis=1, keepdims=True)
    n = len(X_h)
    if n < MIN_SAMPLE_SIZE:
        return ResectionResult(None, np.zeros(n, bool), 0)
    best_inliers = np.zeros(n, bool)
    trials, needed = 0, max_trials
    while trials < min(needed, max_trials):
        idx = np.argsort(rng.random((batch_size, n)), axis=1)[:, :MIN_SAMPLE_SIZE]
        P = _batched_resection(X_h[idx], x[idx])
        inl = _errors(P, X_h, x) < max_error
        counts = inl.sum(1)
        k = int(np.argmax(counts))
        trials += batch_size
        if counts[k] > best_inliers.sum():
            best_inliers = inl[k]
            ratio = best_inliers.mean()
            denom = np.log(max(1e-12, 1.0 - ratio**MIN_SAMPLE_SIZE))
            needed = int(np.ceil(np.log(1.0 - confidence) / denom)) if denom < 0 else max_trials
    if best_inliers.sum() < MIN_SAMPLE_SIZE:
        return ResectionResult(None, best_inliers, trials)
    # Local optimisation: refit on inliers and re-score twice.
    inliers = best_inliers
    for _ in range(2):
        P = resection_dlt(X_h[inliers], x[inliers])
        new = _errors(P[None], X_h, x)[0] < max_error
        if new.sum() < MIN_SAMPLE_SIZE:
            break
        inliers = new
    P = resection_dlt(X_h[inliers], x[inliers])
    return ResectionResult(P, inliers, trials)
