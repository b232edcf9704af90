"""Points for the tracks the calibration did not use, triangulated with the calibrated cameras.

The projective stage works on a grid-selected subset of the tracks
(:mod:`selfcal_cli.projective.track_selection`); once K and the poses are
known, the others are triangulated linearly (DLT in normalised camera
coordinates) and kept under COLMAP's mapper filters: every observation
within the reprojection threshold, in front of its camera, and rays that
meet at no less than a minimum triangulation angle.
"""

from __future__ import annotations

import numpy as np

from ..geometry.camera import max_triangulation_angle_deg
from ..geometry.camera_models import normalized_from_pixels, project_normalized
from ..projective.triangulation import triangulate_dlt
from ..scene import Intrinsics, Observations

__all__ = ["triangulate_calibrated"]


def triangulate_calibrated(intr: Intrinsics, R: np.ndarray, t: np.ndarray, obs: Observations, num_points: int, *,
                           max_error_px: float, min_angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Points X (N,3) of ``obs`` (pixels; views index R (V,3,3), t (V,3)) and the mask (N,) of those kept.

    A point is kept when it has two or more observations, all reproject
    within ``max_error_px`` with positive depth, and its rays meet at
    ``min_angle_deg`` or more.
    """
    y = normalized_from_pixels(intr.model, intr.params, obs.x)
    P = np.concatenate([R, t[:, :, None]], axis=2)  # normalised cameras [R | t]
    X_h = triangulate_dlt(P, y, obs.view, obs.point, num_points)
    with np.errstate(divide="ignore", invalid="ignore"):
        X = X_h[:, :3] / X_h[:, 3:]
    Xc = np.einsum("mij,mj->mi", R[obs.view], X[obs.point]) + t[obs.view]
    with np.errstate(divide="ignore", invalid="ignore"):
        pix = project_normalized(intr.model, intr.params, Xc[:, :2] / Xc[:, 2:])
    err = np.linalg.norm(pix - obs.x, axis=1)
    good_obs = np.isfinite(err) & (err < max_error_px) & (Xc[:, 2] > 0)
    count = np.bincount(obs.point, minlength=num_points)
    bad = np.bincount(obs.point, weights=~good_obs, minlength=num_points)
    keep = (count >= 2) & (bad == 0) & np.all(np.isfinite(X), axis=1)
    angle = max_triangulation_angle_deg(R, t, np.where(keep[:, None], X, 0.0), obs.view, obs.point)
    keep &= angle >= min_angle_deg
    return X, keep
