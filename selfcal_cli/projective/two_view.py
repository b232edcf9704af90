"""Two-view projective geometry: COLMAP's RANSAC options, F's canonical camera pair (§6), transfer errors.

All inputs are normalised image coordinates (see docs/conventions.md). The
Sampson errors of F and H are in :mod:`selfcal_cli.geometry.sampson`.
"""

from __future__ import annotations

import numpy as np
import pycolmap

from ..geometry.homogeneous import null_space_vector, skew_matrix, to_homogeneous


def ransac_options(max_error_px: float, seed: int, *, confidence: float | None = None,
                   min_num_trials: int | None = None, max_num_trials: int | None = None,
                   min_inlier_ratio: float | None = None) -> pycolmap.RANSACOptions:
    """COLMAP's RANSAC options for F and H with a pixel threshold and a fixed seed (repeatable runs).

    The one builder of ``pycolmap.RANSACOptions`` in selfcal: the options
    left at None keep pycolmap's defaults. pycolmap's floor of 1000 trials
    stays unless ``min_num_trials`` is given: with 100, the first all-inlier
    sample of a noisy pure rotation ended H's search with a rough H, and
    GRIC then preferred F (tests/test_run_scene_type.py).
    """
    options = pycolmap.RANSACOptions()
    options.max_error = max_error_px
    for name, value in (("confidence", confidence), ("min_num_trials", min_num_trials),
                        ("max_num_trials", max_num_trials), ("min_inlier_ratio", min_inlier_ratio)):
        if value is not None:
            setattr(options, name, value)
    options.random_seed = int(seed)
    return options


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


def transfer_error(H: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Distance (N,) from x2 to H x1."""
    p = to_homogeneous(x1) @ H.T
    return np.linalg.norm(p[:, :2] / p[:, 2:] - x2, axis=1)
