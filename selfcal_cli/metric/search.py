"""Search of the cheiral region for a plane at infinity with a PD conic (Hartley §9, §10 step 3).

Candidates v are sampled inside the bounded cheiral region (in the frame
centred on the points), each gives C = K K^T by eq. (6); those with C
positive definite are Cholesky-factored and the best few, by cost (5), are
refined by the 8-parameter LM of §7.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import EstimationError
from ..quasi_affine.cheiral import sample_cheiral_region
from ..quasi_affine.stage import CentredRegion
from .from_affine import calibration_from_plane
from .upgrade import UpgradeResult, pack, refine_upgrade, upgrade_residuals


@dataclass(frozen=True)
class PlaneSearchOptions:
    num_samples: int = 400  # candidate planes drawn from each cheiral region
    num_refined: int = 6  # best PD candidates refined by the §7 LM
    square_pixels: bool = False  # restrict K to fx = fy, skew 0 (Hartley footnote 2)
    centred_principal_point: bool = False  # also fix the principal point at the image centre (frame origin)


@dataclass(frozen=True)
class PlaneSearchResult:
    best: UpgradeResult
    det_sign: int
    num_candidates: int
    num_positive_definite: int
    refined_costs: tuple[float, ...]
    candidates: "PlaneCandidates | None" = None


@dataclass(frozen=True)
class PlaneCandidates:
    """Candidate planes scored by cost (5), best first: ``scored`` holds (cost, det_sign, K, v).

    They do not depend on the constraints on K (only the §7 refinement
    does), so re-calibrations under stronger constraints reuse them.
    """

    scored: tuple
    num_candidates: int
    num_positive_definite: int


def score_plane_candidates(
    P: np.ndarray,
    regions: list[CentredRegion],
    *,
    reference_view: int,
    options: PlaneSearchOptions,
    rng: np.random.Generator,
) -> PlaneCandidates:
    """Sample the cheiral regions and score the planes whose conic is positive definite (§8, §9)."""
    scored = []  # (cost, det_sign, K, v)
    num_candidates = num_pd = 0
    others = np.arange(len(P)) != reference_view
    for region in regions:
        samples = sample_cheiral_region(region.inequalities, options.num_samples, rng=rng)
        candidates = np.vstack([region.u_max_margin[None], samples])
        for u in candidates:
            v = region.to_projective(u)
            num_candidates += 1
            K, _ = calibration_from_plane(P, v, reference_view=reference_view)
            if K is None or not np.all(np.isfinite(K)):
                continue
            num_pd += 1
            cost = float(np.sum(upgrade_residuals(pack(K, v), P[others]) ** 2))
            scored.append((cost, region.det_sign, K, v))
    if not scored:
        raise EstimationError(
            "no plane at infinity in the cheiral region gives a positive-definite K K^T; the views may not "
            "determine the calibration (too few views, a critical motion, or outliers)"
        )
    scored.sort(key=lambda s: s[0])
    return PlaneCandidates(tuple(scored), num_candidates, num_pd)


def search_plane_at_infinity(
    P: np.ndarray,
    regions: list[CentredRegion],
    *,
    reference_view: int,
    options: PlaneSearchOptions,
    rng: np.random.Generator,
    candidates: PlaneCandidates | None = None,
) -> PlaneSearchResult:
    """Find (K, v) minimising cost (5) from candidates inside the cheiral regions.

    Parameters
    ----------
    P : (V,3,4) projective cameras, ``P[reference_view] = [I | 0]``.
    regions : the feasible cheiral regions, centred (one per sign case).
    candidates : scored candidates of an earlier search of the same frame
        (then no sampling); otherwise they are drawn here.
    """
    if candidates is None:
        candidates = score_plane_candidates(P, regions, reference_view=reference_view, options=options, rng=rng)
    refined = []
    for cost, det_sign, K, v in candidates.scored[: options.num_refined]:
        try:
            res = refine_upgrade(
                P, K, v, reference_view=reference_view, square_pixels=options.square_pixels,
                centred=options.centred_principal_point,
            )
        except np.linalg.LinAlgError:
            continue
        if np.all(np.isfinite(res.K)) and np.all(np.diag(res.K) > 0):
            refined.append((res, det_sign))
    if not refined:
        raise EstimationError("the §7 refinement of K and the plane at infinity diverged from every candidate")
    refined.sort(key=lambda r: r[0].cost)
    best, det_sign = refined[0]
    return PlaneSearchResult(
        best=best, det_sign=det_sign, num_candidates=candidates.num_candidates,
        num_positive_definite=candidates.num_positive_definite, refined_costs=tuple(r[0].cost for r in refined),
        candidates=candidates,
    )
