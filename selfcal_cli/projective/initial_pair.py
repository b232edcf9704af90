"""Choice of the initial pair and the scene-degeneracy tests that go with it.

A good initial pair has many common tracks and real parallax: its matches
must not all fit one homography. Parallax is measured without a pixel
threshold, as the ratio of the median homography transfer error to the
median Sampson error of F on the F inliers. When a homography explains the
pair (plane or pure rotation) that ratio is the noise's own, about 2-4;
real parallax makes it large (small-baseline real pairs of the Middlebury
temple give 14-31 at 0.05-0.08 px Sampson error, while an inlier-count
ratio at COLMAP's 4 px calls the same pairs planar). When every well-matched pair fits a
homography the scene is planar or the camera only rotated; the two are told
apart by the homography itself: for a pure rotation H ~ K R K^-1 is
conjugate to a rotation, so its eigenvalues (det-normalised) all have
modulus 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

from ..geometry.sampson import sampson_distance_sq_F as sampson_distance_sq
from .two_view import ransac_options, transfer_error

# COLMAP's two-view geometry default: a pair is planar/panoramic when a
# homography explains at least this fraction of the fundamental inliers.
DEFAULT_MAX_H_INLIER_RATIO = 0.8
# Median H error / median F error above this: the pair has parallax.
DEFAULT_MIN_PARALLAX_RATIO = 6.0


@dataclass(frozen=True)
class PairStatistics:
    view1: int
    view2: int
    num_common: int
    num_F_inliers: int
    H_inlier_ratio: float  # COLMAP's statistic, reported for reference
    parallax_ratio: float  # median H transfer error / median Sampson error (0 if unknown)
    rotation_like: bool  # H is conjugate to a rotation (pure rotation)
    F: np.ndarray | None  # pixel F, x2^T F x1 = 0
    F_inliers: np.ndarray | None  # bool, over the (sub)sampled correspondences


def covisibility(view: np.ndarray, point: np.ndarray, num_views: int, num_points: int) -> np.ndarray:
    """Number of common tracks (V,V) of every pair of views."""
    A = np.zeros((num_views, num_points), dtype=np.float32)
    A[view, point] = 1.0
    C = A @ A.T
    np.fill_diagonal(C, 0)
    return C.astype(np.int64)


def is_rotation_like(H: np.ndarray, *, tolerance: float = 0.02) -> bool:
    """Whether H (3,3) has eigenvalues of equal modulus (a conjugate of a rotation)."""
    det = np.linalg.det(H)
    if not np.isfinite(det) or det == 0:
        return False
    moduli = np.abs(np.linalg.eigvals(H / np.cbrt(det)))
    return bool(np.max(np.abs(moduli - 1.0)) < tolerance)


def pair_statistics(
    x1: np.ndarray, x2: np.ndarray, view1: int, view2: int, *, max_error_px: float, max_points: int = 500,
    seed: int = 0,
) -> PairStatistics:
    """F and H RANSAC on one pair's common tracks (pixels), and their support ratio.

    At most ``max_points`` evenly spaced correspondences are used: the ratio
    is a statistic, and RANSAC time grows with the number of points.
    """
    num_common = len(x1)
    if len(x1) > max_points:
        idx = np.linspace(0, len(x1) - 1, max_points).astype(int)
        x1, x2 = x1[idx], x2[idx]
    n = len(x1)
    ransac = ransac_options(max_error_px, seed)
    f = pycolmap.estimate_fundamental_matrix(x1, x2, ransac) if n >= 8 else None
    h = pycolmap.estimate_homography_matrix(x1, x2, ransac) if n >= 4 else None
    if f is None:
        return PairStatistics(view1, view2, num_common, 0, 1.0, 0.0, False, None, None)
    F = np.asarray(f["F"])
    f_inl = np.asarray(f["inlier_mask"], bool)
    if h is None:
        return PairStatistics(view1, view2, num_common, int(f_inl.sum()), 0.0, np.inf, False, F, f_inl)
    H = np.asarray(h["H"])
    h_err = transfer_error(H, x1, x2)
    ratio = float((h_err[f_inl] < max_error_px).sum() / max(f_inl.sum(), 1))
    f_med = np.median(np.sqrt(sampson_distance_sq(F, x1[f_inl], x2[f_inl])))
    parallax = float(np.median(h_err[f_inl]) / max(f_med, 1e-12))
    return PairStatistics(view1, view2, num_common, int(f_inl.sum()), ratio, parallax, is_rotation_like(H), F, f_inl)
