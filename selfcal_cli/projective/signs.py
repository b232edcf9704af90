"""Cheirality signs of a projective reconstruction (Hartley §9, after [6]).

For a reconstruction of a real scene there are signs eps_i, eta_j = ±1
with ``eps_i * eta_j * (P_i X_j)[2] > 0`` for every observation. We find
them by majority vote, then fold them into P and X, so that every depth
``w_ij = (P_i X_j)[2]`` is positive; observations that still disagree
contradict cheirality and are outliers.
"""

from __future__ import annotations

import numpy as np

from .triangulation import signed_depths


def _sign(a: np.ndarray) -> np.ndarray:
    return np.where(a >= 0, 1.0, -1.0)


def fix_signs(
    P: np.ndarray,
    X_h: np.ndarray,
    view: np.ndarray,
    point: np.ndarray,
    *,
    view_order: np.ndarray | None = None,
    num_rounds: int = 5,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flip cameras and points so that depths are positive.

    Parameters
    ----------
    P : (V,3,4) cameras, X_h : (N,4) points; view, point : (M,) observations.
    view_order : views in the order they were registered; the first keeps
        its sign, and each later one is voted on by the points already seen.

    Returns
    -------
    P, X_h with signs folded in, and a bool mask (M,) of observations whose
    depth is still not positive.
    """
    P = np.array(P, float)
    X_h = np.array(X_h, float)
    V, N = len(P), len(X_h)
    s = _sign(signed_depths(P, X_h, view, point))  # sign of w_ij
    eps = np.zeros(V)
    eta = np.zeros(N)
    order = np.unique(view) if view_order is None else np.asarray(view_order)
    for i in order:
        sel = view == i
        known = eta[point[sel]] != 0
        if known.any():
            eps[i] = _sign(np.sum(eta[point[sel][known]] * s[sel][known]))
        else:
            eps[i] = 1.0
        new = point[sel][~known]
        eta[new] = eps[i] * s[sel][~known]
    # Majority refinement: alternate between point and view votes.
    for _ in range(num_rounds):
        votes_eta = np.bincount(point, weights=eps[view] * s, minlength=N)  # sums of ±1: exact
        new_eta = np.where(votes_eta != 0, _sign(votes_eta), eta)
        votes_eps = np.bincount(view, weights=new_eta[point] * s, minlength=V)
        new_eps = np.where(votes_eps != 0, _sign(votes_eps), eps)
        if np.array_equal(new_eta, eta) and np.array_equal(new_eps, eps):
            break
        eta, eps = new_eta, new_eps
    eps[eps == 0] = 1.0
    eta[eta == 0] = 1.0
    P *= eps[:, None, None]
    X_h *= eta[:, None]
    violating = signed_depths(P, X_h, view, point) <= 0
    return P, X_h, violating
