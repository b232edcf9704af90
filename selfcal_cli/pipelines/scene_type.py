"""Planar or general scene: the evidence of the verified image pairs.

For every well-matched pair a fundamental matrix F and a homography H are
fitted to its verified matches, and Torr's GRIC (geometric robust
information criterion; P. Torr, "An assessment of information criteria for
motion model selection", CVPR 1997, and "Bundle adjustment without
correspondence", 1998) says which model explains them better:

    GRIC = sum_i rho(e_i^2 / sigma^2) + lambda1 d n + lambda2 k,
    rho(x) = min(x, lambda3 (r - d)),  lambda1 = ln r,  lambda2 = ln(r n),

with r = 4 (two image points), d = 3, k = 7 for F and d = 2, k = 8 for H,
and e the Sampson distance to the model's variety. A pair is

- *planar*: H wins and H is no conjugate of a rotation (the plane seen with parallax);
- *no parallax*: H ~ K R K^-1 (pure rotation or near-duplicate views) and
  H wins or loses only by the margin that a degenerate F gains by fitting
  noise with its free epipole: it says nothing about the scene, only about
  the motion;
- *general*: F wins.

The scene is planar when the planar pairs are at least ``planar_share`` of
the pairs with parallax, and "rotation" when no pair has parallax. COLMAP's
own two-view configurations (PLANAR, PANORAMIC, PLANAR_OR_PANORAMIC against
CALIBRATED/UNCALIBRATED, i.e. its H/F inlier ratio test) and the H/F
inlier ratio are reported beside it as further evidence.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..geometry.sampson import sampson_distance_sq_F, sampson_distance_sq_H
from ..io.database import DatabaseContents
from ..projective.initial_pair import is_rotation_like
from ..projective.two_view import ransac_options

SCENE_TYPES = ("planar", "general")
COLMAP_PLANAR_CONFIGS = ("PLANAR", "PANORAMIC", "PLANAR_OR_PANORAMIC")
CHI2_1_MEDIAN = 0.4549364231195724  # median of chi-square with 1 degree of freedom


@dataclass(frozen=True, kw_only=True)
class SceneTypeOptions:
    override: str | None = None  # "planar" or "general": skip the decision (the evidence is still reported)
    max_pairs: int = 150  # the best-matched pairs examined
    min_matches: int = 15  # a pair with fewer verified matches is not examined
    max_points_per_pair: int = 500  # evenly spaced matches per pair (a statistic, not a fit)
    max_error_px: float = 4.0  # RANSAC threshold of the F and H fits (COLMAP's default)
    planar_share: float = 0.6  # planar pairs / pairs with parallax needed for "planar"
    min_sigma_px: float = 0.25  # floor of the noise level estimated from the F residuals
    gric_lambda3: float = 2.0
    rotation_tolerance: float = 0.02  # eigenvalue-modulus tolerance of is_rotation_like
    # With no parallax F is degenerate (F = [e']x H for any e') and its free epipole absorbs part of the
    # noise, so GRIC favours F by up to ~0.4 per point; a rotation-like H within this margin counts as "no parallax".
    degenerate_margin_per_point: float = 0.7


@dataclass(frozen=True)
class PairEvidence:
    image1: str
    image2: str
    num_matches: int
    colmap_config: str
    H_F_inlier_ratio: float
    sigma_px: float
    gric_F: float
    gric_H: float
    H_rotation_like: bool
    kind: str  # "planar", "general" or "no_parallax"


@dataclass(frozen=True)
class SceneTypeDecision:
    scene: str  # "planar", "general" or "rotation"
    source: str  # "evidence" or "override"
    reason: str
    planar_share: float  # planar / (planar + general) pairs; nan when none has parallax
    num_pairs: int
    counts: dict[str, int]
    colmap_planar_share: float  # share of examined pairs COLMAP classed PLANAR / PANORAMIC / PLANAR_OR_PANORAMIC
    median_H_F_inlier_ratio: float
    pairs: tuple[PairEvidence, ...] = field(default_factory=tuple)
    seconds: float = 0.0

    def report(self) -> dict:
        return {
            "scene": self.scene, "source": self.source, "reason": self.reason,
            "evidence": {
                "criterion": "GRIC (Torr 1997) of F against H per pair; H pairs conjugate to a rotation have no parallax",
                "planar_share": self.planar_share, "num_pairs": self.num_pairs, "counts": self.counts,
                "colmap_planar_share": self.colmap_planar_share,
                "median_H_F_inlier_ratio": self.median_H_F_inlier_ratio,
                "pairs": [vars(p) for p in self.pairs],
            },
            "seconds": self.seconds,
        }


def gric(e_sq: np.ndarray, sigma: float, *, d: int, k: int, r: int = 4, lambda3: float = 2.0) -> float:
    """Torr's GRIC of a model of dimension ``d`` with ``k`` parameters on ``n = len(e_sq)`` data of dimension r."""
    n = len(e_sq)
    rho = np.minimum(e_sq / sigma ** 2, lambda3 * (r - d))
    return float(rho.sum() + np.log(r) * d * n + np.log(r * n) * k)


def pair_evidence(x1: np.ndarray, x2: np.ndarray, names: tuple[str, str], colmap_config: str,
                  options: SceneTypeOptions, *, rng: np.random.Generator) -> PairEvidence | None:
    """F and H by RANSAC on one pair's matches (pixels, (N,2)), their GRIC and the pair's kind.

    None when F or H cannot be fitted (too few points).
    """
    import pycolmap

    num_matches = len(x1)
    if len(x1) > options.max_points_per_pair:
        idx = np.linspace(0, len(x1) - 1, options.max_points_per_pair).astype(int)
        x1, x2 = x1[idx], x2[idx]
    ransac = ransac_options(options.max_error_px, int(rng.integers(0, 2**31 - 1)))
    f = pycolmap.estimate_fundamental_matrix(x1, x2, ransac)
    h = pycolmap.estimate_homography_matrix(x1, x2, ransac)
    if f is None or h is None:
        return None
    F, H = np.asarray(f["F"]), np.asarray(h["H"])
    eF, eH = sampson_distance_sq_F(F, x1, x2), sampson_distance_sq_H(H, x1, x2)
    f_inl = eF < options.max_error_px ** 2
    sigma = max(options.min_sigma_px, float(np.sqrt(np.median(eF[f_inl]) / CHI2_1_MEDIAN)) if f_inl.any() else 1.0)
    gF = gric(eF, sigma, d=3, k=7, lambda3=options.gric_lambda3)
    gH = gric(eH, sigma, d=2, k=8, lambda3=options.gric_lambda3)
    ratio = float((f_inl & (eH < options.max_error_px ** 2)).sum() / max(int(f_inl.sum()), 1))
    rotation = is_rotation_like(H, tolerance=options.rotation_tolerance)
    if rotation and gH - gF < options.degenerate_margin_per_point * len(x1):
        kind = "no_parallax"
    else:
        kind = "general" if gF < gH else "planar"
    return PairEvidence(image1=names[0], image2=names[1], num_matches=num_matches, colmap_config=colmap_config,
                        H_F_inlier_ratio=ratio, sigma_px=sigma, gric_F=gF, gric_H=gH, H_rotation_like=rotation,
                        kind=kind)


def run_scene_type(contents: DatabaseContents, options: SceneTypeOptions = SceneTypeOptions(), *,
                   rng: np.random.Generator, image_ids: list[int] | None = None) -> SceneTypeDecision:
    """Decide planar against general from the best-matched pairs among ``image_ids`` (default: all).

    Raises
    ------
    ValueError
        ``options.override`` is neither None nor one of ``SCENE_TYPES``.
    """
    if options.override is not None and options.override not in SCENE_TYPES:
        raise ValueError(f"{options.override=} but expected None or one of {SCENE_TYPES}.")
    t0 = time.perf_counter()
    keep = set(contents.images) if image_ids is None else set(int(i) for i in image_ids)
    geometries = [g for g in contents.two_view_geometries if g.image_id1 in keep and g.image_id2 in keep
                  and len(g.matches) >= options.min_matches]
    geometries.sort(key=lambda g: -len(g.matches))
    pairs = []
    for g in geometries[:options.max_pairs]:
        kp1, kp2 = contents.keypoints[g.image_id1], contents.keypoints[g.image_id2]
        names = (contents.images[g.image_id1].name, contents.images[g.image_id2].name)
        ev = pair_evidence(kp1[g.matches[:, 0]], kp2[g.matches[:, 1]], names, g.config, options, rng=rng)
        if ev is not None:
            pairs.append(ev)
    counts = {kind: sum(p.kind == kind for p in pairs) for kind in ("planar", "general", "no_parallax")}
    parallax = counts["planar"] + counts["general"]
    share = counts["planar"] / parallax if parallax else float("nan")
    colmap_share = float(np.mean([p.colmap_config in COLMAP_PLANAR_CONFIGS for p in pairs])) if pairs else float("nan")
    median_ratio = float(np.median([p.H_F_inlier_ratio for p in pairs])) if pairs else float("nan")
    if not pairs:
        scene, reason = "general", f"no pair has {options.min_matches} verified matches to compare F and H"
    elif parallax == 0:
        scene, reason = "rotation", (f"all {len(pairs)} examined pairs fit a homography conjugate to a rotation: "
                                     "the camera only rotated (or the views are near-duplicates), so there is no "
                                     "parallax to calibrate from")
    elif share >= options.planar_share:
        scene, reason = "planar", (f"{counts['planar']} of {parallax} pairs with parallax are explained by a "
                                   f"homography (GRIC), {share:.0%} >= {options.planar_share:.0%}")
    else:
        scene, reason = "general", (f"{counts['general']} of {parallax} pairs with parallax need a fundamental "
                                    f"matrix (GRIC); only {share:.0%} fit a homography")
    source = "evidence"
    if options.override is not None:
        reason = f"--scene {options.override} given (the evidence says {scene}: {reason})"
        scene, source = options.override, "override"
    return SceneTypeDecision(scene=scene, source=source, reason=reason, planar_share=share, num_pairs=len(pairs),
                             counts=counts, colmap_planar_share=colmap_share, median_H_F_inlier_ratio=median_ratio,
                             pairs=tuple(pairs), seconds=time.perf_counter() - t0)

