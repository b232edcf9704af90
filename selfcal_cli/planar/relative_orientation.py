"""Relative orientation of two calibrated views of a plane (Triggs, Appendix 1).

Camera 1 is ``P_1 = (I | 0)``, camera 2 is ``P_2 = R (I | -t)`` and the plane
is ``n . X = 1/zeta`` in camera 1's frame (``n`` the outward normal, away from
camera 1). The calibrated image-1-to-image-2 homography is then

    H = R (I - zeta t n^T).

Its SVD ``H = U S V^T`` gives both solutions directly: normalised by the
middle singular value, ``t ^ n`` is the middle right singular vector ``v_2``,
``n = b v_1 -+ a v_3`` with ``(a, b) ~ (sqrt(1 - s_3^2), sqrt(s_1^2 - 1))`` and
``zeta = s_1 - s_3``. Only ``zeta t n^T`` is recoverable, so ``|t| = |n| = 1``
and ``zeta`` is the inverse plane distance in units of the baseline.

The routine below is the paper's ``homog_to_Rt`` listing, with U and V made
proper rotations first (the derivation takes them so). It requires camera 2
on camera 1's side of the plane (``det H > 0``, i.e. ``zeta n . t < 1``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PlanarRelativeOrientation:
    """One of the two solutions: cam2_from_cam1 rotation R (3,3), the unit
    baseline t (3,) (camera 2's centre in camera 1's frame), the unit outward
    plane normal n (3,) with n[2] > 0 and the inverse plane distance zeta."""

    R: np.ndarray
    t: np.ndarray
    n: np.ndarray
    zeta: float


def normalise_calibrated_homography(H: np.ndarray, x1: np.ndarray | None = None) -> np.ndarray:
    """Scale H (..., 3, 3) so that its middle singular value is 1 and its sign
    makes ``x2^T H x1 > 0``, i.e. ``(H x1)_3 > 0`` for a point ``x1`` (3,) in
    front of camera 1 (default the optical axis (0, 0, 1)).

    Appendix 1: "the 'correct' normalization for H is H := H / s_2".
    """
    H = np.asarray(H, dtype=float)
    x1 = np.array([0.0, 0.0, 1.0]) if x1 is None else np.asarray(x1, float)
    s = np.linalg.svd(H, compute_uv=False)
    H = H / s[..., 1, None, None]
    sign = np.sign(np.einsum("...j,j->...", H[..., 2, :], x1))
    sign = np.where(sign == 0, 1.0, sign)
    return H * sign[..., None, None]


def _unitize(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norm = np.hypot(a, b)
    norm = np.where(norm == 0, 1.0, norm)
    return a / norm, b / norm


def plane_normals_from_homography(H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Both plane normals and the in-plane direction ``t ^ n`` in camera 1.

    Vectorised over a leading axis; this is all the focal-length search of §4
    needs ("we only need the two orthogonal directions v_2 ~ t ^ n and
    a v_1 +- b v_3 ~ n ^ (t ^ n)").

    Parameters
    ----------
    H : (..., 3, 3) calibrated homographies, any scale and sign.

    Returns
    -------
    n1, n2 : (..., 3) unit normals ``b v_1 - a v_3`` and ``b v_1 + a v_3``,
        signed so that ``n[2] >= 0``.
    v2 : (..., 3) unit middle right singular vector, parallel to ``t ^ n``
        (orthogonal to both normals).
    """
    H = np.asarray(H, dtype=float)
    _, S, Vt = np.linalg.svd(H)
    s1 = S[..., 0] / S[..., 1]
    s3 = S[..., 2] / S[..., 1]
    # Noise can push s1 below 1 or s3 above 1 when the views barely differ.
    a1 = np.sqrt(np.clip(1.0 - s3**2, 0.0, None))
    b1 = np.sqrt(np.clip(s1**2 - 1.0, 0.0, None))
    a, b = _unitize(a1, b1)
    v1, v2, v3 = Vt[..., 0, :], Vt[..., 1, :], Vt[..., 2, :]
    n1 = b[..., None] * v1 - a[..., None] * v3
    n2 = b[..., None] * v1 + a[..., None] * v3
    n1 = n1 * np.where(n1[..., 2:] < 0, -1.0, 1.0)
    n2 = n2 * np.where(n2[..., 2:] < 0, -1.0, 1.0)
    return n1, n2, v2


def relative_orientation_from_homography(
    H: np.ndarray, x1: np.ndarray | None = None
) -> tuple[PlanarRelativeOrientation, PlanarRelativeOrientation]:
    """The two relative orientations of Triggs' Appendix 1 (``homog_to_Rt``).

    Parameters
    ----------
    H : (3, 3) calibrated image-1-to-image-2 homography ``K_2^{-1} H' K_1``.
    x1 : (3,) optional calibrated point of image 1 on the plane, used to fix
        the sign of H (``x2^T H x1 > 0``); default the optical axis.

    Returns
    -------
    Two :class:`PlanarRelativeOrientation`; each satisfies
    ``R (I - zeta t n^T) = H / s_2`` (up to noise).
    """
    H = np.asarray(H, dtype=float)
    if H.shape != (3, 3):
        raise ValueError(f"{H.shape=} but expected (3,3).")
    Hn = normalise_calibrated_homography(H, x1)
    U, S, Vt = np.linalg.svd(Hn)
    # Make U and V rotations (Appendix 1 takes them so); flipping the sign of a
    # pair (u_k, v_k) leaves H unchanged.
    if np.linalg.det(U) < 0:
        U[:, 2], Vt[2] = -U[:, 2], -Vt[2]
    if np.linalg.det(Vt) < 0:  # det H > 0 here, so det U det V > 0 after the flip
        U[:, 1], Vt[1] = -U[:, 1], -Vt[1]
    s1, s3 = S[0], S[2]
    zeta = s1 - s3
    a1 = np.sqrt(max(1.0 - s3**2, 0.0))
    b1 = np.sqrt(max(s1**2 - 1.0, 0.0))
    a, b = _unitize(a1, b1)
    c, d = _unitize(1.0 + s1 * s3, a1 * b1)
    e, f = _unitize(-b / s1, -a / max(s3, np.finfo(float).tiny))
    v1, v3 = Vt[0], Vt[2]
    solutions = []
    for sign in (1.0, -1.0):
        n = b * v1 - sign * a * v3
        t = e * v1 + sign * f * v3
        R = U @ np.array([[c, 0.0, sign * d], [0.0, 1.0, 0.0], [-sign * d, 0.0, c]]) @ Vt
        if n[2] < 0:
            n, t = -n, -t
        solutions.append(PlanarRelativeOrientation(R=R, t=t, n=n, zeta=float(zeta)))
    return solutions[0], solutions[1]
