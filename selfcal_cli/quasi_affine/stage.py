"""The quasi-affine stage (Hartley §9, §10 step 2)."""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from ..projective.signs import fix_signs
from .cheiral import CheiralSolution, max_margin_centred, quasi_affine_transform, run_cheiral_lp


def reference_frame(P_ref: np.ndarray) -> np.ndarray:
    """G (4,4) with ``P_ref @ G = [I | 0]``; points transform by G^-1.

    G is affine (last row (0,0,0,1)), so it keeps the depths ``P X`` and
    the last coordinates of the points; it fixes the global sign that
    depth positivity alone leaves free.
    """
    A, m = P_ref[:, :3], P_ref[:, 3]
    A_inv = np.linalg.inv(A)
    G = np.eye(4)
    G[:3, :3] = A_inv
    G[:3, 3] = -A_inv @ m
    return G


@dataclass(frozen=True)
class QuasiAffineResult:
    P: np.ndarray  # (V,3,4) projective cameras, P[reference_view] = [I|0], depths > 0
    X_h: np.ndarray  # (N,4) projective points, unit norm
    reference_view: int
    solutions: tuple[CheiralSolution, ...]  # feasible LP solutions, best margin first
    num_violating_observations: int
    points_center: np.ndarray  # (3,) centroid of the quasi-affine points, in this frame
    seconds: float

    @property
    def H(self) -> np.ndarray:
        return quasi_affine_transform(self.solutions[0].v)


def run_quasi_affine(
    P: np.ndarray, X_h: np.ndarray, view: np.ndarray, point: np.ndarray, *, reference_view: int,
    view_order: np.ndarray | None = None,
) -> QuasiAffineResult:
    """Fix cheirality signs, move to the frame of the reference camera and solve the LP.

    Parameters
    ----------
    P : (V,3,4), X_h : (N,4) a projective reconstruction; view, point : (M,)
        its observations (violating ones should have been removed already).
    """
    start = time.perf_counter()
    P, X_h, violating = fix_signs(P, X_h, view, point, view_order=view_order)
    G = reference_frame(P[reference_view])
    P = P @ G
    X_h = X_h @ np.linalg.inv(G).T
    P = P / np.linalg.norm(P, axis=(1, 2), keepdims=True)
    P[reference_view] = np.hstack([np.eye(3), np.zeros((3, 1))])
    X_h = X_h / np.linalg.norm(X_h, axis=1, keepdims=True)
    first = run_cheiral_lp(P, X_h)
    # The centroid of the quasi-affine points, mapped back into this frame;
    # the region is bounded about it (Hartley §9), so the LP is solved again
    # there for a true maximal margin.
    Hq = quasi_affine_transform(first[0].v)
    Xq = X_h @ Hq.T
    center_h = np.linalg.solve(Hq, np.append((Xq[:, :3] / Xq[:, 3:]).mean(axis=0), 1.0))
    center = center_h[:3] / center_h[3]
    solutions = []
    for sol in first:
        out = max_margin_centred(sol.inequalities, center)
        if out is not None and sol.inequalities.contains(out[0]).all():
            solutions.append(replace(sol, v=out[0], margin=out[1]))
        else:
            solutions.append(sol)
    solutions.sort(key=lambda s: -s.margin)
    return QuasiAffineResult(
        P=P, X_h=X_h, reference_view=reference_view, solutions=tuple(solutions),
        num_violating_observations=int(violating.sum()), points_center=center,
        seconds=time.perf_counter() - start,
    )
