"""Homographies of a distorted lens: one radial undistortion shared by all views.

Triggs ignores lens distortion but notes that it "can be corrected ... by a
bundled adjustment over all the inter-image homographies" (footnote 1) and
that "distortion can be handled during homography estimation" (§6). Here the
measured standardised points are undistorted by

    x_u = x_d (1 + c1 |x_d|^2 + c2 |x_d|^4)

about the image centre (the nominal principal point), and (c1, c2) are fitted
jointly with every key-view homography by minimising the Sampson error of the
undistorted correspondences. A radial map is not a homography, so with views
in general position (c1, c2) are determined; only the part of it that mimics
a change of focal length remains weak. The autocalibration then runs on the
undistorted homographies, and the final bundle adjustment starts from the
matching COLMAP distortion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse
from scipy.optimize import least_squares

from ..geometry.sampson import sampson_residuals_H


@dataclass(frozen=True)
class DistortedHomographies:
    """H (m-1,3,3) from the undistorted key view to each undistorted view, in
    standardised coordinates; ``c`` (2,) the undistortion; the rms Sampson
    distance (standardised units) before and after; ``statistic`` the
    likelihood-ratio test of c = 0, ``(RSS_0 - RSS_1) / sigma^2`` (about
    chi-square with 2 dof when the lens does not distort)."""

    H: np.ndarray
    c: np.ndarray
    rms_before: float
    rms_after: float
    statistic: float


def undistort(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """``x (N,2) * (1 + c1 r^2 + c2 r^4)`` in standardised coordinates."""
    r2 = np.sum(x * x, axis=1, keepdims=True)
    return x * (1.0 + c[0] * r2 + c[1] * r2 * r2)


def colmap_distortion_from_undistortion(c: np.ndarray, f: float) -> tuple[float, float]:
    """First-order COLMAP ``(k1, k2)`` (normalised camera coordinates, x_d =
    x_u (1 + k1 r^2 + k2 r^4)) of the undistortion ``c`` in standardised units,
    for a focal length f in standardised units: the series inverse
    ``k1 = -c1 f^2``, ``k2 = (3 c1^2 - c2) f^4``."""
    return float(-c[0] * f**2), float((3.0 * c[0] ** 2 - c[1]) * f**4)


def fit_homographies_with_distortion(
    pairs: list[tuple[np.ndarray, np.ndarray]], H0: np.ndarray, *, tolerance: float = 1e-12, max_evaluations: int = 200
) -> DistortedHomographies:
    """Joint Sampson fit of (c1, c2) and the homographies.

    Parameters
    ----------
    pairs : for each non-key view, (x_key (N_i,2), x_view (N_i,2)) standardised inlier correspondences.
    H0 : (m-1,3,3) initial homographies (standardised), e.g. :func:`fit_homography`'s.
    """
    n = len(pairs)
    H0 = np.asarray(H0, float) / np.asarray(H0, float)[:, 2:3, 2:3]
    sizes = [len(a) for a, _ in pairs]
    offsets = np.concatenate([[0], np.cumsum(sizes)]) * 2

    def residuals(p):
        c = p[:2]
        out = np.empty(offsets[-1])
        for i, (a, b) in enumerate(pairs):
            h = np.append(p[2 + 8 * i: 10 + 8 * i], 1.0)
            out[offsets[i]:offsets[i + 1]] = sampson_residuals_H(h, undistort(a, c), undistort(b, c))
        return out

    sparsity = scipy.sparse.lil_matrix((offsets[-1], 2 + 8 * n), dtype=int)
    sparsity[:, :2] = 1
    for i in range(n):
        sparsity[offsets[i]:offsets[i + 1], 2 + 8 * i: 10 + 8 * i] = 1
    p0 = np.concatenate([[0.0, 0.0]] + [H.ravel()[:8] for H in H0])
    # Start from the per-view Sampson optima so that RSS_0 is the c = 0 minimum.
    r0 = residuals(p0)
    res = least_squares(residuals, p0, jac_sparsity=sparsity, method="trf", x_scale="jac", xtol=tolerance,
                        ftol=tolerance, gtol=tolerance, max_nfev=max_evaluations)
    H = np.stack([np.append(res.x[2 + 8 * i: 10 + 8 * i], 1.0).reshape(3, 3) for i in range(n)])
    rss0, rss1 = float(r0 @ r0), float(res.fun @ res.fun)
    sigma2 = rss1 / max(len(r0) - len(p0), 1)
    return DistortedHomographies(H=H, c=res.x[:2].copy(), rms_before=float(np.sqrt(np.mean(r0**2))),
                                 rms_after=float(np.sqrt(np.mean(res.fun**2))),
                                 statistic=(rss0 - rss1) / max(sigma2, np.finfo(float).tiny))
