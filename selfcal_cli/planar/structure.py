"""Euclidean plane, poses and plane points from a planar autocalibration.

With the direction basis (x, y) in the key view's standardised frame and K
known, the key view sees the plane point (X, Y) at ``X x^ + Y y^ + o`` where
``x^ = x / |C x|``, ``y^ = y / |C y|`` (so ``C x^``, ``C y^`` are unit vectors,
eq. 8) and o is the image of the plane's origin, scaled so that the key
camera is at unit distance from it. Every view i then has the plane-to-image
homography ``G_i = H_i1 [x^ y^ o]``, and ``C G_i ~ [r1 r2 t_i]`` gives its
cam_from_world pose with the plane at z = 0 (the world frame of the output
model). Plane points are the back-projections ``G_i^{-1} x`` averaged over
each point's observations.
"""

from __future__ import annotations

import numpy as np

from .cost import inverse_calibration


def plane_to_key(K: np.ndarray, x: np.ndarray, y: np.ndarray, key_point: np.ndarray) -> np.ndarray:
    """G_1 (3,3): plane coordinates (X, Y, 1) -> key view standardised homogeneous pixels.

    ``key_point`` (3,) is the key-view image of the plane origin (e.g. the
    centroid of its points). The handedness is chosen so that the cameras are
    on the +z side of the plane.
    """
    C = inverse_calibration(K)
    xh = x / np.linalg.norm(C @ x)
    yh = y / np.linalg.norm(C @ y)
    o = np.asarray(key_point, float)
    o = o / np.linalg.norm(C @ o)
    if o[2] < 0:
        o = -o
    G = np.column_stack([xh, yh, o])
    # Camera centre z in the plane frame: -r3 . t with r3 = r1 ^ r2 (key view).
    r1, r2, t = C @ xh, C @ yh, C @ o
    if np.cross(r1, r2) @ t > 0:  # centre at z < 0: flip Y
        G[:, 1] = -G[:, 1]
    return G


def poses_from_homographies(K: np.ndarray, H: np.ndarray, G1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world R (m,3,3), t (m,3) of each view (plane z = 0 in the world).

    ``C H_i G_1 = mu_i [r1 r2 t_i]``; (r1, r2) is the nearest orthonormal pair
    (SVD), ``mu_i`` the mean column norm, signed so that the plane origin is
    in front (``t_z > 0``).
    """
    C = inverse_calibration(K)
    M = np.einsum("ab,mbc,cd->mad", C, H, G1)  # (m,3,3)
    mu = 0.5 * (np.linalg.norm(M[:, :, 0], axis=1) + np.linalg.norm(M[:, :, 1], axis=1))
    mu = mu * np.sign(M[:, 2, 2])
    M = M / mu[:, None, None]
    U, _, Vt = np.linalg.svd(M[:, :, :2], full_matrices=False)
    R12 = U @ Vt
    R = np.concatenate([R12, np.cross(R12[:, :, 0], R12[:, :, 1])[:, :, None]], axis=2)
    return R, M[:, :, 2].copy()


def plane_points_from_observations(
    K: np.ndarray, R: np.ndarray, t: np.ndarray, view: np.ndarray, point: np.ndarray, x_std: np.ndarray, num_points: int
) -> tuple[np.ndarray, np.ndarray]:
    """Plane coordinates P (N,2) averaged over each point's back-projections, and
    the spread (M,) of each observation's back-projection from that mean
    (in units of the plane, for outlier screening)."""
    G = np.einsum("ab,mbc->mac", K, np.stack([R[:, :, 0], R[:, :, 1], t], axis=2))  # plane -> std pixels
    Ginv = np.linalg.inv(G)
    xh = np.column_stack([x_std, np.ones(len(x_std))])
    p = np.einsum("mab,mb->ma", Ginv[view], xh)
    p = p[:, :2] / p[:, 2:]
    counts = np.bincount(point, minlength=num_points).astype(float)
    P = np.zeros((num_points, 2))
    np.add.at(P, point, p)
    P /= np.maximum(counts, 1.0)[:, None]
    return P, np.linalg.norm(p - P[point], axis=1)
