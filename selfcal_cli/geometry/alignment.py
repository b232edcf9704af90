"""Similarity alignment of point sets (Horn 1987 / Umeyama 1991)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Similarity:
    """``x_b = scale * R @ x_a + t``; named b_from_a where it is used."""

    scale: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, X: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(X, float) @ self.R.T + self.t


def umeyama(X_src: np.ndarray, X_dst: np.ndarray) -> Similarity:
    """Least-squares similarity taking ``X_src (N,3)`` onto ``X_dst (N,3)``.

    Umeyama, PAMI 1991, eqs. (40)-(42); the closed form Hartley §11.2 uses
    (via Horn) to measure Δ1.
    """
    X_src = np.asarray(X_src, dtype=float)
    X_dst = np.asarray(X_dst, dtype=float)
    if X_src.shape != X_dst.shape or X_src.ndim != 2 or X_src.shape[1] != 3 or len(X_src) < 3:
        raise ValueError(f"{X_src.shape=} and {X_dst.shape=} but expected two (N,3), N >= 3.")
    mu_s, mu_d = X_src.mean(0), X_dst.mean(0)
    A, B = X_src - mu_s, X_dst - mu_d
    cov = B.T @ A / len(A)
    U, S, Vt = np.linalg.svd(cov)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt))])
    R = U @ D @ Vt
    var_s = (A**2).sum() / len(A)
    scale = float(np.trace(np.diag(S) @ D) / var_s)
    t = mu_d - scale * R @ mu_s
    return Similarity(scale, R, t)
