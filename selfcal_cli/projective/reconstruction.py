"""Incremental projective reconstruction (Hartley §6, §10 step 1).

Canonical cameras from F of the initial pair, DLT triangulation, DLT
resection (RANSAC) of the other views in order of how many reconstructed
points they see, new tracks triangulated as soon as two registered views
see them, and projective bundle adjustment with the Schur complement
(§4.4) as the model grows and at the end. Observations that contradict
cheirality or reproject badly after BA are rejected.

Everything runs in normalised image coordinates ``x_n = s (x - c)``
(a similarity, see :func:`image_normalization`); thresholds are given in
pixels and converted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components

from ..errors import DegenerateConfigurationError, NotEnoughViewsError
from ..scene import Observations
from .bundle import ProjectiveBAOptions, reject_outliers, run_projective_bundle_adjustment
from .initial_pair import DEFAULT_MIN_PARALLAX_RATIO, PairStatistics, covisibility, pair_statistics
from .resection import MIN_SAMPLE_SIZE, resection_ransac
from .signs import fix_signs
from .triangulation import reprojection_errors, triangulate_dlt
from .two_view import canonical_cameras


def image_normalization(width: int, height: int) -> np.ndarray:
    """T (3,3): pixels -> normalised coordinates, centre at 0, half-size ~1."""
    s = 2.0 / (width + height)
    return np.array([[s, 0.0, -s * width / 2.0], [0.0, s, -s * height / 2.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class ProjectiveOptions:
    max_reprojection_error_px: float = 4.0  # inlier threshold of resection and triangulation
    outlier_sigma_factor: float = 4.0  # after BA, reject errors above this many sigma ...
    min_outlier_threshold_px: float = 1.0  # ... but never below this many pixels
    min_resection_points: int = 12  # >= MIN_SAMPLE_SIZE, margin for RANSAC
    min_parallax_ratio: float = DEFAULT_MIN_PARALLAX_RATIO
    num_pairs_tested: int = 12  # best-connected pairs tested for the initial pair and for planarity
    planar_pair_fraction: float = 0.75  # this share of homography-like tested pairs means a degenerate scene
    ba_growth: float = 1.3  # global BA when the model grew by this factor
    intermediate_ba_iterations: int = 100
    # While the model grows a BA only keeps it consistent for the next
    # resections; Ceres' default tolerance (1e-6) is plenty for that.
    intermediate_ba_function_tolerance: float = 1e-6
    # Steps that lower the cost by less than 1e-10 of itself change nothing the
    # noise resolves; the default 1e-12 lets LM crawl along the 4-dof gauge.
    # Every BA but the first starts from a model already near its optimum,
    # hence the small initial damping.
    ba: ProjectiveBAOptions = field(default_factory=lambda: ProjectiveBAOptions(function_tolerance=1e-10,
                                                                                initial_lambda=1e-5))


@dataclass(frozen=True)
class ProjectiveResult:
    P: np.ndarray  # (V,3,4) normalised cameras; rows of unregistered views are NaN
    X_h: np.ndarray  # (T,4) points per track; NaN where not triangulated
    registered: np.ndarray  # (V,) bool
    registration_order: np.ndarray  # views in order of registration
    active: np.ndarray  # (M,) bool, observations kept in the final model
    T: np.ndarray  # (3,3) pixel -> normalised
    initial_pair: PairStatistics
    rms_px: float
    num_ba_runs: int
    num_rejected_observations: int
    ba_iterations: int
    seconds: float
    unregistered_reasons: dict[int, str]


class _State:
    """The growing reconstruction. Arrays are indexed by view and by track."""

    def __init__(self, obs: Observations, num_views: int, num_tracks: int, T: np.ndarray):
        self.obs = obs
        self.xn = (np.hstack([obs.x, np.ones((len(obs), 1))]) @ T.T)[:, :2]
        self.P = np.full((num_views, 3, 4), np.nan)
        self.X_h = np.full((num_tracks, 4), np.nan)
        self.registered = np.zeros(num_views, bool)
        self.triangulated = np.zeros(num_tracks, bool)
        self.active = np.ones(len(obs), bool)
        self.order: list[int] = []

    def usable(self) -> np.ndarray:
        """Observations of registered views on triangulated points, not rejected."""
        return self.active & self.registered[self.obs.view] & self.triangulated[self.obs.point]


def _select_initial_pair(state: _State, width: int, height: int, options: ProjectiveOptions,
                         rng: np.random.Generator) -> PairStatistics:
    obs = state.obs
    V = len(state.P)
    C = covisibility(obs.view, obs.point, V, len(state.X_h))
    # Start inside the largest group of views linked by well-matched pairs;
    # views outside it cannot be reached by resection anyway.
    strong = C >= 2 * options.min_resection_points
    _, label = connected_components(csr_matrix(strong), directed=False)
    links = np.bincount(label, weights=C.sum(axis=1))  # ties in size go to the better-matched group
    main = int(np.lexsort((links, np.bincount(label)))[-1])
    in_main = label == main
    C = np.where(np.outer(in_main, in_main), C, 0)
    iu = np.triu_indices(V, 1)
    order = np.argsort(-C[iu])[: options.num_pairs_tested]
    tested: list[PairStatistics] = []
    max_err = options.max_reprojection_error_px
    for k in order:
        a, b = int(iu[0][k]), int(iu[1][k])
        if C[a, b] < 2 * options.min_resection_points:
            break
        x1, x2 = _common(obs, a, b)
        tested.append(pair_statistics(x1, x2, a, b, max_error_px=max_err, seed=int(rng.integers(0, 2**31 - 1))))
    if not tested:
        raise NotEnoughViewsError(
            "no pair of images shares enough matched points to start a reconstruction; "
            "match more features (e.g. COLMAP exhaustive_matcher) or add overlapping views"
        )
    homography_like = [s for s in tested if s.F is None or s.parallax_ratio < options.min_parallax_ratio]
    ratios = ", ".join(f"{s.parallax_ratio:.1f}" for s in tested[:6])
    # One pair with parallax is not enough evidence against a plane: RANSAC on
    # a noisy planar pair can miss the homography. Decide on the tested pairs.
    if len(homography_like) >= options.planar_pair_fraction * len(tested):
        if np.mean([s.rotation_like for s in homography_like]) > 0.5:
            raise DegenerateConfigurationError(
                f"pure camera rotation: a homography conjugate to a rotation explains the matches of "
                f"{len(homography_like)}/{len(tested)} tested pairs (parallax ratios {ratios}, below {options.min_parallax_ratio:g}); a rotating camera "
                "gives no 3-D structure, so Hartley's method cannot calibrate it"
            )
        raise DegenerateConfigurationError(
            f"planar scene: one homography explains the matches of {len(homography_like)}/{len(tested)} tested "
            f"pairs (parallax ratios {ratios}, below {options.min_parallax_ratio:g}); use `selfcal planar` for views of a plane"
        )
    # The best-connected pair with parallax wins.
    return next(s for s in tested if s.F is not None and s.parallax_ratio >= options.min_parallax_ratio)


def _common(obs: Observations, a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates of the tracks seen by both views, in track order."""
    ia = np.flatnonzero(obs.view == a)
    ib = np.flatnonzero(obs.view == b)
    common, ka, kb = np.intersect1d(obs.point[ia], obs.point[ib], return_indices=True)
    return obs.x[ia[ka]], obs.x[ib[kb]]


def _triangulate_new(state: _State, max_err_n: float) -> int:
    """Triangulate every track seen by >= 2 registered views; keep consistent ones."""
    obs = state.obs
    candidate = state.active & state.registered[obs.view] & ~state.triangulated[obs.point]
    counts = np.bincount(obs.point[candidate], minlength=len(state.X_h))
    tracks = np.flatnonzero(counts >= 2)
    if len(tracks) == 0:
        return 0
    sel = candidate & np.isin(obs.point, tracks)
    remap = -np.ones(len(state.X_h), dtype=np.int64)
    remap[tracks] = np.arange(len(tracks))
    X_new = triangulate_dlt(state.P, state.xn[sel], obs.view[sel], remap[obs.point[sel]], len(tracks))
    err = reprojection_errors(state.P, X_new, state.xn[sel], obs.view[sel], remap[obs.point[sel]])
    # Cheirality: depths (after the cameras' signs are fixed) must agree.
    w = np.einsum("mj,mj->m", state.P[obs.view[sel], 2], X_new[remap[obs.point[sel]]])
    worst = np.zeros(len(tracks))
    np.maximum.at(worst, remap[obs.point[sel]], err)
    pos = np.zeros(len(tracks))
    np.add.at(pos, remap[obs.point[sel]], np.sign(w))
    consistent = np.abs(pos) == counts[tracks]
    good = (worst < max_err_n) & consistent
    X_new = X_new * np.sign(pos)[:, None]
    state.X_h[tracks[good]] = X_new[good]
    state.triangulated[tracks[good]] = True
    return int(good.sum())


def _orient_second_camera(state: _State, a: int, b: int) -> None:
    """Choose the sign of P_b so that the depths of the common points agree (§9)."""
    obs = state.obs
    sel = state.registered[obs.view] & np.isin(obs.view, [a, b])
    counts = np.bincount(obs.point[sel], minlength=len(state.X_h))
    tracks = np.flatnonzero(counts == 2)
    sel &= np.isin(obs.point, tracks)
    remap = -np.ones(len(state.X_h), dtype=np.int64)
    remap[tracks] = np.arange(len(tracks))
    X = triangulate_dlt(state.P, state.xn[sel], obs.view[sel], remap[obs.point[sel]], len(tracks))
    w = np.einsum("mj,mj->m", state.P[obs.view[sel], 2], X[remap[obs.point[sel]]])
    product = np.ones(len(tracks))
    np.multiply.at(product, remap[obs.point[sel]], np.sign(w))
    if np.sum(product) < 0:
        state.P[b] = -state.P[b]


def _bundle(
    state: _State, options: ProjectiveOptions, fixed_view: int, scale: float, *, final: bool = True
) -> tuple[float, int, int]:
    """Global projective BA on the usable observations, then outlier rejection.

    While the model grows, a BA only has to keep it consistent for the next
    resections, so it runs at most ``intermediate_ba_iterations``.
    """
    use = state.usable()
    views = np.flatnonzero(state.registered)
    tracks = np.flatnonzero(state.triangulated)
    vmap = -np.ones(len(state.P), dtype=np.int64)
    vmap[views] = np.arange(len(views))
    tmap = -np.ones(len(state.X_h), dtype=np.int64)
    tmap[tracks] = np.arange(len(tracks))
    idx = np.flatnonzero(use)
    sub = Observations(vmap[state.obs.view[idx]], tmap[state.obs.point[idx]], state.xn[idx])
    result = run_projective_bundle_adjustment(
        state.P[views], state.X_h[tracks], sub,
        replace(options.ba, pixel_scale=1.0 / scale,
                max_iterations=options.ba.max_iterations if final else options.intermediate_ba_iterations,
                function_tolerance=options.ba.function_tolerance if final else options.intermediate_ba_function_tolerance),
        fixed_views=(int(vmap[fixed_view]),), gauge_view=int(vmap[state.order[1]]),
    )
    state.P[views] = result.P
    state.X_h[tracks] = result.X_h
    # Reject reprojection outliers (sigma estimated robustly) and cheirality violations.
    outlier = reject_outliers(
        result.residuals_px, sigma_factor=options.outlier_sigma_factor,
        min_threshold_px=options.min_outlier_threshold_px,
    )
    P_fixed, X_fixed, violating = fix_signs(
        state.P[views], state.X_h[tracks], sub.view, sub.point, view_order=vmap[np.array(state.order)]
    )
    state.P[views], state.X_h[tracks] = P_fixed, X_fixed
    bad = outlier | violating
    state.active[idx[bad]] = False
    # Tracks left with fewer than two observations are no longer points.
    counts = np.bincount(state.obs.point[state.usable()], minlength=len(state.X_h))
    state.triangulated &= counts >= 2
    return float(result.rms_px_final), int(bad.sum()), int(result.iterations)


def run_projective_reconstruction(
    obs: Observations,
    num_views: int,
    num_tracks: int,
    width: int,
    height: int,
    options: ProjectiveOptions,
    *,
    rng: np.random.Generator,
    progress: Callable[[int, int], None] | None = None,
) -> ProjectiveResult:
    """Hartley §10 step 1: register views one by one in a projective frame.

    Parameters
    ----------
    obs : observations of the tracks, pixels (COLMAP convention).
    progress : called as ``progress(num_registered, num_views)``.
    """
    start = time.perf_counter()
    T = image_normalization(width, height)
    scale = T[0, 0]  # pixels -> normalised units
    max_err_n = options.max_reprojection_error_px * scale
    state = _State(obs, num_views, num_tracks, T)

    pair = _select_initial_pair(state, width, height, options, rng)
    a, b = pair.view1, pair.view2
    F_n = np.linalg.inv(T).T @ pair.F @ np.linalg.inv(T)
    P0, P1 = canonical_cameras(F_n / np.linalg.norm(F_n))
    state.P[a], state.P[b] = P0, P1
    state.registered[[a, b]] = True
    state.order = [a, b]
    _orient_second_camera(state, a, b)
    _triangulate_new(state, max_err_n)
    if state.triangulated.sum() < options.min_resection_points:
        raise DegenerateConfigurationError(
            f"the initial pair (images {a} and {b}) triangulates only {int(state.triangulated.sum())} points; "
            "the matches are too few or too noisy"
        )
    num_ba, rejected, iterations = 0, 0, 0
    rms, r, it = _bundle(state, options, a, scale)
    num_ba, rejected, iterations = 1, r, it
    last_ba_size = 2
    failed: dict[int, str] = {}
    if progress:
        progress(2, num_views)

    while True:
        usable_pts = state.active & state.triangulated[obs.point] & ~state.registered[obs.view]
        counts = np.bincount(obs.view[usable_pts], minlength=num_views)
        counts[list(failed)] = 0
        view = int(np.argmax(counts))
        if counts[view] < max(options.min_resection_points, MIN_SAMPLE_SIZE):
            break
        sel = np.flatnonzero(usable_pts & (obs.view == view))
        res = resection_ransac(state.X_h[obs.point[sel]], state.xn[sel], max_error=max_err_n, rng=rng)
        if res.P is None or res.inliers.sum() < options.min_resection_points:
            failed[view] = f"resection found {int(res.inliers.sum())} inliers among {len(sel)} points"
            continue
        P = res.P
        w = np.einsum("j,mj->m", P[2], state.X_h[obs.point[sel]])
        if np.sum(np.sign(w[res.inliers])) < 0:
            P = -P
        state.P[view] = P
        state.registered[view] = True
        state.order.append(view)
        state.active[sel[~res.inliers]] = False
        _triangulate_new(state, max_err_n)
        failed = {}  # new points may rescue views that failed before
        if state.registered.sum() >= options.ba_growth * last_ba_size:
            rms, r, it = _bundle(state, options, a, scale, final=False)
            num_ba, rejected, iterations = num_ba + 1, rejected + r, iterations + it
            last_ba_size = int(state.registered.sum())
        if progress:
            progress(int(state.registered.sum()), num_views)

    # Final refinement: BA, re-triangulate what the rejections freed, BA again.
    for _ in range(2):
        rms, r, it = _bundle(state, options, a, scale)
        num_ba, rejected, iterations = num_ba + 1, rejected + r, iterations + it
        if _triangulate_new(state, max_err_n) == 0 and r == 0:
            break
    rms, r, it = _bundle(state, options, a, scale)
    num_ba, rejected, iterations = num_ba + 1, rejected + r, iterations + it

    reasons = {}
    for v in np.flatnonzero(~state.registered):
        seen = int(np.sum(state.triangulated[obs.point[obs.view == v]]))
        reasons[int(v)] = failed.get(int(v), f"sees {seen} reconstructed points (needs {options.min_resection_points})")
    usable = state.usable()
    return ProjectiveResult(
        P=state.P, X_h=state.X_h, registered=state.registered.copy(), registration_order=np.array(state.order),
        active=usable, T=T, initial_pair=pair, rms_px=rms, num_ba_runs=num_ba,
        num_rejected_observations=rejected, ba_iterations=iterations, seconds=time.perf_counter() - start,
        unregistered_reasons=reasons,
    )
