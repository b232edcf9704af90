"""Hartley's Euclidean reconstruction from a COLMAP database, end to end.

Stages (each returns a frozen result; its figures go into report.json):
read database -> tracks -> projective (§6) -> quasi-affine (§9) ->
metric upgrade (§7-§8) -> metric BA with the full K (§5, §10 step 5) ->
BA in the requested COLMAP camera model -> outputs.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.stats import chi2

from ..errors import DegenerateConfigurationError, EstimationError, InputError, NotEnoughViewsError
from ..geometry.camera import max_triangulation_angle_deg, params_from_K
from ..io.database import DatabaseContents, read_database
from ..metric.bundle import MetricBAOptions, linearized_refinement, run_metric_bundle_adjustment
from ..geometry.camera_models import intrinsics_from_K
from ..metric.search import PlaneSearchOptions, score_plane_candidates
from ..metric.stage import euclidean_reconstruction, run_metric_upgrade
from ..projective.reconstruction import ProjectiveOptions, run_projective_reconstruction
from ..quasi_affine.stage import run_quasi_affine
from ..scene import Intrinsics, MetricScene, Observations, view_components
from ..tracks import build_tracks
from .degeneracy import rotation_axis_spread

logger = logging.getLogger("selfcal")

SUPPORTED_CAMERA_MODELS = ("PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
MIN_VIEWS = 3  # Hartley §8: two infinite homographies are needed for C = K K^T


@dataclass(frozen=True)
class EuclideanOptions:
    camera_model: str = "PINHOLE"
    projective: ProjectiveOptions = field(default_factory=ProjectiveOptions)
    search: PlaneSearchOptions = field(default_factory=PlaneSearchOptions)
    # A relative cost decrease of 1e-10 per step is far below what the noise
    # resolves; the BA's default (1e-12) crawls along flat valleys of K. (A cap
    # of 40 iterations saved 15 s on the temple but cost accuracy with 3 views.)
    metric_ba: MetricBAOptions = field(default_factory=lambda: MetricBAOptions(function_tolerance=1e-10, max_iterations=100))
    skew_significance: float = 3.0  # warn when |skew| exceeds this many standard deviations
    single_axis_threshold_deg: float = 2.0  # rotation axes spread below this: one-axis motion
    candidate_single_axis_threshold_deg: float = 0.5  # the same, before the §7 refinement (its cameras are rougher)
    max_plausible_aspect: float = 1.5  # fx/fy beyond [1/1.5, 1.5]: a false minimum, not a camera
    min_plausible_focal: float = 0.2  # of max(w, h): a field of view beyond 136 deg is no pinhole camera
    max_relative_focal_std: float = 0.05  # a focal std above this share is reported
    # Points whose rays meet at less than this have a depth the noise barely
    # fixes (a depth std above 1 % at 0.2 px and f = 1500); one such point can stall the metric BA
    # (COLMAP's mapper drops points below 1.5 deg). Kept if most points are such.
    min_triangulation_angle_deg: float = 1.0
    max_attempts: int = 3  # projective reconstructions tried when the plane search finds nothing
    max_other_components: int = 8
    other_component_samples: int = 100  # plane candidates per cheiral region of a further group of views  # groups of views besides the largest one, calibrated jointly with it
    max_principal_point_std: float = 0.05  # of max(w,h): above it the principal point counts as undetermined
    # The same limit applied at the BA's start (one linearisation). Along the
    # valley of a free principal point the std grows as the BA moves (the
    # temple's first 7 views: 52 px at the start, 775 px at the end), so the
    # start rarely flags what the end would not.
    early_check_margin: float = 1.0
    pixel_model_confidence: float = 0.99  # square pixels and zero skew kept below this chi-square quantile (2 dof) ...
    # ... or below BIC's penalty 2 ln(2M) of the 2 extra parameters, whichever is larger


@dataclass
class EuclideanOutcome:
    """What the command writes: the final scene, the full-K scene and the report."""

    scene: MetricScene
    full_k_scene: MetricScene
    database: DatabaseContents
    report: dict


def _select_camera(db: DatabaseContents) -> tuple[int, int, list[int], list[str]]:
    """Images of the most common image size (one shared K); warnings for the rest."""
    if not db.images:
        raise NotEnoughViewsError(f"{db.path} has no images; run COLMAP's feature_extractor on the image folder first")
    sizes: dict[tuple[int, int], list[int]] = {}
    for image in db.images.values():
        cam = db.cameras.get(image.camera_id)
        if cam is None:
            continue
        sizes.setdefault((cam.width, cam.height), []).append(image.image_id)
    if not sizes:
        raise InputError(f"{db.path}: no image refers to a camera in the cameras table; the database is inconsistent")
    (w, h), ids = max(sizes.items(), key=lambda kv: len(kv[1]))
    warnings = []
    if len(sizes) > 1:
        skipped = sum(len(v) for k, v in sizes.items() if k != (w, h))
        warnings.append(f"{skipped} images of other sizes were skipped; selfcal estimates one shared camera of {w}x{h}")
    return w, h, sorted(ids), warnings


def _subset_database(db: DatabaseContents, image_ids: list[int]) -> DatabaseContents:
    keep = set(image_ids)
    return DatabaseContents(
        path=db.path, cameras=db.cameras, images={i: db.images[i] for i in image_ids},
        keypoints={i: k for i, k in db.keypoints.items() if i in keep},
        two_view_geometries=[g for g in db.two_view_geometries if g.image_id1 in keep and g.image_id2 in keep],
    )


def _normalize_world(R: np.ndarray, t: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre the points and scale them to unit RMS radius (a similarity; gauge only)."""
    c = X.mean(axis=0)
    s = 1.0 / np.sqrt(np.mean(np.sum((X - c) ** 2, axis=1)))
    # x_cam = R X + t = R (X' / s + c) + t  =>  t' = s (R c + t)
    t_new = s * (np.einsum("vij,j->vi", R, c) + t)
    return t_new, s * (X - c)


def _stage_figures(**figures) -> dict:
    return {k: v for k, v in figures.items() if v is not None}


@dataclass(frozen=True)
class _Component:
    """One projective reconstruction and its quasi-affine frame (a connected group of views)."""

    proj: object
    reg: np.ndarray  # track-table view indices of the registered views
    pts: np.ndarray  # tracks triangulated in it
    sub: Observations  # its observations, indexed by position in reg and pts
    qa: object


@dataclass(frozen=True)
class _Prepared:
    """Everything up to the quasi-affine frames; it does not depend on K's constraints.

    ``main`` is the largest group of views; ``others`` are groups that share
    no points with it (nor with each other) but were taken by the same camera.
    """

    db: DatabaseContents
    tracks: object
    main: _Component
    others: list
    width: int
    height: int
    stages: dict
    warnings: list
    # Scored planes at infinity per group (0 = main): they do not depend on
    # the constraints on K, so later passes only re-run the §7 refinement.
    plane_candidates: dict = field(default_factory=dict)


def _component(proj, obs: Observations, num_tracks: int) -> _Component:
    """The registered views and triangulated tracks of ``proj``, and their quasi-affine frame (§9)."""
    V = len(proj.registered)
    reg = np.flatnonzero(proj.registered)
    pts = np.flatnonzero(~np.isnan(proj.X_h[:, 0]) & (np.bincount(obs.point[proj.active], minlength=num_tracks) >= 2))
    vmap = -np.ones(V, dtype=np.int64)
    vmap[reg] = np.arange(len(reg))
    pmap = -np.ones(num_tracks, dtype=np.int64)
    pmap[pts] = np.arange(len(pts))
    keep = proj.active & (pmap[obs.point] >= 0)
    sub = Observations(vmap[obs.view[keep]], pmap[obs.point[keep]], obs.x[keep], obs.keypoint[keep])
    x_n = (np.hstack([sub.x, np.ones((len(sub), 1))]) @ proj.T.T)[:, :2]  # the image coordinates of proj.P
    qa = run_quasi_affine(
        proj.P[reg], proj.X_h[pts], sub.view, sub.point, reference_view=int(vmap[proj.initial_pair.view1]),
        view_order=vmap[proj.registration_order], x=x_n,
    )
    return _Component(proj, reg, pts, sub, qa)


def _other_components(obs: Observations, taken: np.ndarray, num_tracks: int, width: int, height: int,
                      options: EuclideanOptions, rng) -> tuple[list[_Component], np.ndarray]:
    """Reconstruct the views the main group left out, group by group (the same camera: one K for all)."""
    others = []
    taken = taken.copy()
    while len(others) < options.max_other_components and (~taken).sum() >= MIN_VIEWS:
        rest = obs.subset(~taken[obs.view])
        try:
            proj = run_projective_reconstruction(rest, len(taken), num_tracks, width, height, options.projective, rng=rng)
        except (NotEnoughViewsError, DegenerateConfigurationError, EstimationError) as exc:
            logger.info("no further group of views: %s", exc)
            break
        taken |= proj.registered
        if proj.registered.sum() < MIN_VIEWS:
            continue
        try:
            others.append(_component(proj, rest, num_tracks))
        except EstimationError as exc:  # no quasi-affine frame: leave this group out
            logger.info("a group of %d views has no quasi-affine frame: %s", proj.registered.sum(), exc)
    return others, taken


def _prepare(database_path: Path, options: EuclideanOptions, *, rng, progress) -> _Prepared:
    """Read the database, build tracks, reconstruct projectively, solve the cheiral LP."""
    stages: dict[str, dict] = {}
    warnings: list[str] = []
    t0 = time.perf_counter()
    db = read_database(database_path)
    width, height, image_ids, w = _select_camera(db)
    warnings += w
    if len(image_ids) < MIN_VIEWS:
        raise NotEnoughViewsError(
            f"{database_path} has {len(image_ids)} image(s); Euclidean self-calibration needs at least {MIN_VIEWS} "
            "views of the scene taken with the same camera"
        )
    db = _subset_database(db, image_ids)
    if db.num_verified_pairs == 0:
        raise NotEnoughViewsError(
            f"{database_path} has no verified image pairs; run a COLMAP matcher (e.g. exhaustive_matcher) first"
        )
    stages["read_database"] = _stage_figures(
        num_images=len(image_ids), num_verified_pairs=db.num_verified_pairs, seconds=time.perf_counter() - t0
    )

    t = time.perf_counter()
    tracks = build_tracks(db)
    if tracks.num_tracks == 0:
        raise NotEnoughViewsError(f"{database_path}: the verified pairs give no point tracks; re-run the matcher")
    stages["tracks"] = _stage_figures(
        num_tracks=tracks.num_tracks, num_observations=len(tracks.observations),
        num_conflicting_tracks=tracks.num_conflicting_tracks, seconds=time.perf_counter() - t,
    )
    obs = tracks.observations
    V = len(tracks.image_ids)

    proj = run_projective_reconstruction(
        obs, V, tracks.num_tracks, width, height, options.projective, rng=rng,
        progress=(lambda k, n: progress("registering views", k, n)) if progress else None,
    )
    if proj.registered.sum() < MIN_VIEWS:
        raise NotEnoughViewsError(
            f"only {int(proj.registered.sum())} views could be registered in the projective reconstruction (need "
            f"{MIN_VIEWS}); the views overlap too little"
        )
    main = _component(proj, obs, tracks.num_tracks)
    stages["projective"] = _stage_figures(
        rms_px=proj.rms_px, num_registered_images=len(main.reg), num_points=len(main.pts),
        num_observations=len(main.sub),
        initial_pair=[db.images[int(tracks.image_ids[proj.initial_pair.view1])].name,
                      db.images[int(tracks.image_ids[proj.initial_pair.view2])].name],
        initial_pair_h_inlier_ratio=proj.initial_pair.H_inlier_ratio,
        initial_pair_parallax_ratio=proj.initial_pair.parallax_ratio, num_ba_runs=proj.num_ba_runs,
        ba_iterations=proj.ba_iterations, num_rejected_observations=proj.num_rejected_observations,
        seconds=proj.seconds,
    )
    qa = main.qa
    stages["quasi_affine"] = _stage_figures(
        num_feasible_sign_cases=len(qa.regions), det_sign=qa.regions[0].det_sign, margin=qa.regions[0].margin,
        v=qa.v, num_violating_observations=qa.num_violating_observations, seconds=qa.seconds,
    )
    # Views that share no points with the main group may form groups of their
    # own: each is reconstructed on its own, and all share the one K.
    t = time.perf_counter()
    others, taken = _other_components(obs, proj.registered, tracks.num_tracks, width, height, options, rng)
    if others:
        stages["other_components"] = _stage_figures(
            num_components=len(others), num_images=[len(c.reg) for c in others],
            num_points=[len(c.pts) for c in others], seconds=time.perf_counter() - t,
        )
    in_other = np.zeros(V, bool)
    for c in others:
        in_other[c.reg] = True
    for v, reason in proj.unregistered_reasons.items():
        if not in_other[v]:
            warnings.append(f"image {db.images[int(tracks.image_ids[v])].name} was not registered: {reason}")
    return _Prepared(db, tracks, main, others, width, height, stages, warnings)


def run_euclidean(
    database_path: Path,
    options: EuclideanOptions,
    *,
    rng: np.random.Generator,
    progress: Callable[[str, int, int], None] | None = None,
) -> EuclideanOutcome:
    """Self-calibrate and reconstruct from a COLMAP database (never written to).

    When the plane search finds no usable plane at infinity from one
    projective reconstruction, or the calibration ends in a false minimum,
    the projective stage is redone with other RANSAC draws, up to
    ``options.max_attempts`` times; the warnings say so. Runs stay
    repeatable for a given ``rng``.
    """
    if options.camera_model not in SUPPORTED_CAMERA_MODELS:
        raise InputError(f"camera model {options.camera_model!r} is not supported; use one of {', '.join(SUPPORTED_CAMERA_MODELS)}")
    t0 = time.perf_counter()
    failures: list[str] = []
    while True:
        try:
            prep = _prepare(database_path, options, rng=rng, progress=progress)
            outcome = _calibrate(database_path, options, prep, rng=rng, progress=progress)
            break
        except EstimationError as exc:
            failures.append(str(exc))
            if len(failures) == options.max_attempts:
                raise EstimationError(f"{exc} (in each of {len(failures)} projective reconstructions with different "
                                      "RANSAC draws)") from exc
            logger.info("attempt %d: %s; reconstructing again with other RANSAC draws", len(failures), exc)
    for k, reason in enumerate(failures):  # the attempts before the one that worked
        outcome.report["warnings"].insert(
            k, f"attempt {k + 1} failed ({reason}); the projective reconstruction was redone with other RANSAC draws")
    outcome.report["attempts"] = len(failures) + 1
    outcome.report["seconds"] = time.perf_counter() - t0
    return outcome


def _calibrate(database_path: Path, options: EuclideanOptions, prep: _Prepared, *, rng: np.random.Generator,
               progress) -> EuclideanOutcome:
    """Everything after the quasi-affine frames, for one set of constraints on K.

    A pass that finds the views do not determine part of K calls itself with
    that part fixed, on the same projective work.
    """
    t0 = time.perf_counter()
    stages = {name: dict(figures) for name, figures in prep.stages.items()}
    warnings = list(prep.warnings)
    db, tracks, main = prep.db, prep.tracks, prep.main
    proj, width, height = main.proj, prep.width, prep.height

    T_inv = np.linalg.inv(proj.T)

    def single_axis_pass(spread: float, K_seen: np.ndarray) -> EuclideanOutcome:
        # Hartley §11.3: the scene may be stretched along the common axis, so
        # aspect and skew are free, and so is the full-K upgrade this pass
        # started from. Calibrate again from an upgrade with them fixed (§7 footnote 2).
        message = (
            f"all relative rotations share one axis (spread {spread:.2f} deg): the full K is not determined "
            f"(Hartley §11.3; it gave fx/fy = {K_seen[0, 0] / K_seen[1, 1]:.3f}); re-calibrated assuming square "
            "pixels and zero skew"
        )
        logger.info(message)
        constrained = replace(options, search=replace(options.search, square_pixels=True))
        outcome = _calibrate(database_path, constrained, prep, rng=rng, progress=progress)
        outcome.report["warnings"].insert(0, message)
        outcome.report["degeneracy"]["unconstrained_full_K"] = K_seen
        return _after_earlier_pass(outcome, "full K", stages)

    def centred_pass(K: np.ndarray, std: dict) -> EuclideanOutcome:
        # Even with square pixels a short single-axis arc leaves the principal
        # point free (Sturm's critical motions): fix it at the image centre.
        message = (
            f"the principal point is not determined either (cx {K[0, 2]:.0f} ± {std.get('cx', 0):.0f} px, "
            f"cy {K[1, 2]:.0f} ± {std.get('cy', 0):.0f} px); re-calibrated with it fixed at the image centre"
        )
        logger.info(message)
        constrained = replace(options, search=replace(options.search, centred_principal_point=True))
        outcome = _calibrate(database_path, constrained, prep, rng=rng, progress=progress)
        outcome.report["warnings"].insert(0, message)
        # A principal point fixed where it may not be hides how much f
        # depends on it: report f's spread with the principal point free.
        f = outcome.report["calibration"]["fx"]
        f_std = std.get("f", 0.0)
        outcome.report["calibration_std_free_principal_point"] = {"f": f_std, "cx": std.get("cx", 0.0),
                                                                  "cy": std.get("cy", 0.0)}
        outside = _outside_image(K, width, height)
        moved = abs(K[0, 0] - f) > options.max_relative_focal_std * f
        if f_std > options.max_relative_focal_std * f or outside or moved:
            why = (f"with it free the fit put it at ({K[0, 2]:.0f}, {K[1, 2]:.0f}) with f = {K[0, 0]:.0f} px"
                   + (", outside the image" if outside else "")
                   + (f"; f's standard deviation was then {f_std:.0f} px" if f_std > options.max_relative_focal_std * f else ""))
            outcome.report["warnings"].insert(1, (
                f"f = {f:.0f} px may be biased by the assumed principal point ({why}); images cropped off centre "
                "move it, so give COLMAP the focal length from another source if there is one"))
        return _after_earlier_pass(outcome, "square pixels, free principal point", stages)

    t = time.perf_counter()
    if 0 not in prep.plane_candidates:
        prep.plane_candidates[0] = score_plane_candidates(
            main.qa.P, list(main.qa.regions), reference_view=main.qa.reference_view, options=options.search, rng=rng)
    candidates = prep.plane_candidates[0]
    if not options.search.square_pixels:
        # The best candidate plane's cameras already show an exact one-axis
        # motion (a stricter test than the one below): no §7 refinement of a
        # full K the views cannot determine.
        _, _, K_c, v_c = candidates.scored[0]
        spread = rotation_axis_spread(euclidean_reconstruction(main.qa.P, main.qa.X_h, K_c, v_c)[0])
        if spread is not None and spread < options.candidate_single_axis_threshold_deg:
            K_seen = T_inv @ K_c
            stages["metric_upgrade"] = _stage_figures(num_candidates=candidates.num_candidates,
                                                      one_axis_before_refinement=True, seconds=time.perf_counter() - t)
            return single_axis_pass(spread, K_seen / K_seen[2, 2])
    up = run_metric_upgrade(main.qa, options.search, rng=rng, candidates=candidates)
    K_upgrade = T_inv @ up.K
    K_upgrade /= K_upgrade[2, 2]
    stages["metric_upgrade"] = _stage_figures(
        cost=up.cost, initial_cost=up.initial_cost, rms_upgrade_residual=up.rms_upgrade_residual,
        num_candidates=up.num_candidates, num_positive_definite=up.num_positive_definite,
        num_refined=up.num_refined, lm_iterations=up.iterations, det_sign=up.det_sign, reflected=up.reflected,
        seconds=time.perf_counter() - t,
    )

    if not options.search.square_pixels:
        # The upgrade's rotations already show a one-axis motion: no BA of a K
        # that the views cannot determine (the check after the BA stays).
        spread = rotation_axis_spread(up.R)
        if spread is not None and spread < options.single_axis_threshold_deg:
            return single_axis_pass(spread, K_upgrade)

    square = options.search.square_pixels
    centred = options.search.centred_principal_point
    if centred:  # the principal point is the image centre, exactly
        K_upgrade[0, 2], K_upgrade[1, 2] = width / 2.0, height / 2.0
    ba_options = replace(options.metric_ba, fixed_intrinsics=options.metric_ba.fixed_intrinsics + ("cx", "cy")) if centred \
        else options.metric_ba
    camera_model = SQUARE_PIXEL_MODELS.get(options.camera_model, options.camera_model) if square else options.camera_model

    t_norm, X_norm, sub, dropped = _euclidean_points(up.R, up.t, up.X, main.sub, options)
    stages["metric_upgrade"].update(dropped)
    if dropped["num_beyond_plane_at_infinity"]:
        warnings.append(f"{dropped['num_beyond_plane_at_infinity']} points lay beyond the recovered plane at infinity "
                        "and were dropped")
    parts = [(up.R, t_norm, X_norm, sub, tracks.image_ids[main.reg])]
    K_norm = proj.T @ K_upgrade
    K_norm /= K_norm[2, 2]
    t = time.perf_counter()
    for k, comp in enumerate(prep.others, start=1):
        part = _other_component_part(comp, K_norm, options, rng, prep.plane_candidates, k)
        if isinstance(part, str):
            warnings.append(part)
        else:
            parts.append((*part, tracks.image_ids[comp.reg]))
    if prep.others:
        stages["other_components_upgrade"] = _stage_figures(num_joined=len(parts) - 1, seconds=time.perf_counter() - t)
    R_all, t_all, X_all, obs_all, ids_all = _joint(parts)
    scene = MetricScene(
        intrinsics=intrinsics_from_K(K_upgrade, "SIMPLE_PINHOLE", width, height) if square else
        Intrinsics("FULL_K", width, height, np.array([params_from_K(K_upgrade)[k] for k in ("fx", "fy", "cx", "cy", "skew")])),
        R=R_all, t=t_all, X=X_all, observations=obs_all, image_ids=ids_all,
        image_names=[db.images[int(i)].name for i in ids_all],
    )

    if square:
        if not centred:
            # A principal point the views leave free shows as a valley the BA
            # would crawl along (100 steps): linearise once at the start and
            # stop when its spread already exceeds what the final check allows.
            t_probe = time.perf_counter()
            probe = linearized_refinement(scene, ba_options)
            limit = options.early_check_margin * options.max_principal_point_std * max(width, height)
            pp_std = max(probe.intrinsics_std.get("cx", 0.0), probe.intrinsics_std.get("cy", 0.0))
            stages["principal_point_probe"] = _stage_figures(
                std=probe.intrinsics_std, limit=limit, seconds=time.perf_counter() - t_probe)
            if pp_std > limit:
                return centred_pass(Intrinsics(scene.intrinsics.model, width, height, probe.params).K,
                                    probe.intrinsics_std)
        full = run_metric_bundle_adjustment(scene, ba_options)
        stages["metric_ba"] = _metric_ba_figures(full)
        selection = None
    else:
        # Square pixels first: that BA converges in a few tens of steps, while
        # the 5-parameter one crawls along flat valleys of fx or skew when the
        # views barely determine them. The full K is then fitted only when a
        # score test says the data ask for it.
        full, selection = _fit_pixel_model(scene, ba_options, options, stages)
        stages["pixel_model_test"] = selection["figures"]
    full_scene = full.scene
    K_full = selection["K_full"] if selection else full_scene.intrinsics.K
    if selection and selection["square"]:
        # The data do not ask for aspect or skew (a score or likelihood-ratio
        # test): the written camera keeps square pixels rather than drift in a valley.
        camera_model = SQUARE_PIXEL_MODELS.get(camera_model, camera_model)
        warnings.append(
            f"these views do not determine aspect ratio and skew (square pixels cost {selection['figures']['statistic']:.2f}"
            f" in chi-square, below {selection['figures']['threshold']:.2f}); the camera is written as {camera_model}"
        )
    full_std = selection["std_full"] if selection else full.intrinsics_std
    skew_std = full_std.get("skew", 0.0)
    if selection and not selection["square"] and abs(K_full[0, 1]) > options.skew_significance * max(skew_std, 1e-12):
        warnings.append(
            f"the camera has a significant skew ({K_full[0, 1]:.3g} px, std {skew_std:.2g}); COLMAP models cannot "
            f"hold skew, so the {options.camera_model} model is fitted without it"
        )

    model_intr = intrinsics_from_K(full_scene.intrinsics.K, camera_model, width, height)
    final = run_metric_bundle_adjustment(
        MetricScene(model_intr, full_scene.R, full_scene.t, full_scene.X, full_scene.observations,
                    full_scene.image_ids, full_scene.image_names),
        ba_options,
    )
    stages["final_ba"] = _stage_figures(
        camera_model=camera_model, rms_px_initial=final.rms_px_initial, rms_px=final.rms_px_final,
        iterations=final.iterations, params=final.scene.intrinsics.params, std=final.intrinsics_std,
        seconds=final.seconds,
    )

    spread = rotation_axis_spread(final.scene.R, view_components(final.scene.observations, len(final.scene.R)))
    if spread is not None and spread < options.single_axis_threshold_deg and not square:
        return single_axis_pass(spread, K_full)
    if square and not centred and _principal_point_undetermined(final, width, height, options):
        return centred_pass(final.scene.intrinsics.K, final.intrinsics_std)

    K_final = final.scene.intrinsics.K
    calib = params_from_K(K_final)
    std = final.intrinsics_std
    _check_plausible(K_final, width, height, options)
    warnings += _plausibility_warnings(K_final, K_full, std, options)
    report = {
        "method": "hartley-euclidean",
        "database": str(database_path),
        "image_size": [width, height],
        "camera_model": camera_model,
        "square_pixels_assumed": square,
        "principal_point_fixed_at_centre": centred,
        "calibration": calib,
        "calibration_std": _calibration_std(camera_model, std),
        "camera_params": dict(zip(_param_names(camera_model), final.scene.intrinsics.params)),
        "upgrade": {"K": K_upgrade},
        "full_K": {"K": K_full, "std": full_std,
                   "estimate": selection["full_estimate"] if selection else "square pixels assumed"},
        "stages": stages,
        "num_registered_images": len(final.scene.R),
        "components": _component_figures(final),
        "num_points": int(len(final.scene.X)),
        "degeneracy": {"rotation_axis_spread_deg": spread},
        "warnings": warnings,
        "seconds": time.perf_counter() - t0,
    }
    for message in warnings:
        logger.warning("warning: %s", message)
    return EuclideanOutcome(scene=final.scene, full_k_scene=full_scene, database=db, report=report)


def _enough_parallax(R: np.ndarray, t: np.ndarray, X: np.ndarray, sub: Observations, finite: np.ndarray,
                     options: EuclideanOptions) -> np.ndarray:
    """Mask of the points whose rays meet at no less than the minimum triangulation angle.

    Unless that would drop more than half of the points (a short baseline
    throughout: then every point counts).
    """
    angle = max_triangulation_angle_deg(R, t, np.where(finite[:, None], X, 0.0), sub.view, sub.point)
    keep = ~finite | (angle >= options.min_triangulation_angle_deg)
    if (~keep).sum() > 0.5 * finite.sum():
        return np.ones(len(keep), bool)
    return keep


def _euclidean_points(R: np.ndarray, t: np.ndarray, X: np.ndarray, sub: Observations, options: EuclideanOptions):
    """Drop points beyond the plane at infinity and points without parallax; centre and scale the world.

    Returns the new t, X, observations and the numbers dropped.
    """
    finite = ~np.isnan(X).any(axis=1)
    beyond = int((~finite).sum())
    enough = _enough_parallax(R, t, X, sub, finite, options)
    low = int((finite & ~enough).sum())
    finite &= enough
    new_index = -np.ones(len(X), dtype=np.int64)
    new_index[finite] = np.arange(finite.sum())
    keep = finite[sub.point]
    sub = Observations(sub.view[keep], new_index[sub.point[keep]], sub.x[keep], sub.keypoint[keep])
    t_norm, X_norm = _normalize_world(R, t, X[finite])
    return t_norm, X_norm, sub, {"num_beyond_plane_at_infinity": beyond, "num_low_parallax_points_dropped": low}


def _other_component_part(comp: _Component, K_norm: np.ndarray, options: EuclideanOptions, rng,
                          plane_candidates: dict, key: int):
    """A further group of views upgraded with its own plane at infinity and the main group's K.

    Its own §7 upgrade finds the plane at infinity; its Euclidean frame is
    then built with the shared K, so the joint BA starts from one camera.
    Returns (R, t, X, observations), or a warning when the group is left out.
    """
    try:
        # Only its plane at infinity is used (K is the main group's): a lighter search.
        search = replace(options.search, num_samples=options.other_component_samples, num_refined=2)
        up = run_metric_upgrade(comp.qa, search, rng=rng, candidates=plane_candidates.get(key))
        plane_candidates.setdefault(key, up.candidates)
    except EstimationError as exc:
        return f"a group of {len(comp.reg)} views that shares no points with the main one was left out: {exc}"
    R, t, X, _ = euclidean_reconstruction(comp.qa.P, comp.qa.X_h, K_norm, up.v)
    if np.isnan(X).all():
        return f"a group of {len(comp.reg)} views was left out: its plane at infinity passes through every point"
    t_norm, X_norm, sub, _ = _euclidean_points(R, t, X, comp.sub, options)
    return R, t_norm, X_norm, sub


def _joint(parts: list) -> tuple:
    """One scene of several groups of views (no point shared across groups): stacked, indices offset."""
    R = np.concatenate([p[0] for p in parts])
    t = np.concatenate([p[1] for p in parts])
    X = np.concatenate([p[2] for p in parts])
    ids = np.concatenate([p[4] for p in parts])
    v_off = np.cumsum([0] + [len(p[0]) for p in parts])
    p_off = np.cumsum([0] + [len(p[2]) for p in parts])
    obs = [p[3] for p in parts]
    joint = Observations(
        np.concatenate([o.view + v_off[k] for k, o in enumerate(obs)]),
        np.concatenate([o.point + p_off[k] for k, o in enumerate(obs)]),
        np.concatenate([o.x for o in obs]), np.concatenate([o.keypoint for o in obs]),
    )
    return R, t, X, joint, ids


def _component_figures(result) -> list[dict]:
    """Images, points and RMS of each connected group of views in the final scene (largest first)."""
    scene = result.scene
    label = view_components(scene.observations, len(scene.R))
    per_obs = label[scene.observations.view]
    sq = np.sum(np.square(result.residuals_px), axis=1)
    return [{"num_images": int((label == g).sum()), "num_points": int(len(np.unique(scene.observations.point[per_obs == g]))),
             "rms_px": float(np.sqrt(np.mean(sq[per_obs == g]) / 2.0))} for g in range(int(label.max(initial=0)) + 1)]


def _after_earlier_pass(outcome: EuclideanOutcome, camera: str, stages: dict) -> EuclideanOutcome:
    """Record the seconds of a pass that a more constrained one replaced (the total is run_euclidean's)."""
    own = {name: figures["seconds"] for name, figures in stages.items()
           if name not in PREPARE_STAGES and "seconds" in figures}
    outcome.report.setdefault("earlier_passes", []).insert(0, {"camera": camera, "seconds": own})
    return outcome


# Stages of _prepare, run once and shared by the re-calibration passes.
PREPARE_STAGES = ("read_database", "tracks", "projective", "quasi_affine", "other_components")


def _check_plausible(K: np.ndarray, width: int, height: int, options: EuclideanOptions) -> None:
    """Raise EstimationError for a written K that no camera has (a false minimum, not a calibration).

    run_euclidean then redoes the projective reconstruction with other RANSAC draws.
    """
    fx, fy = K[0, 0], K[1, 1]
    aspect = fx / fy if fy != 0 else np.inf
    size = max(width, height)
    if not (min(fx, fy) > options.min_plausible_focal * size
            and 1.0 / options.max_plausible_aspect <= aspect <= options.max_plausible_aspect):
        raise EstimationError(
            f"the calibration ended in a false minimum (fx {fx:.1f}, fy {fy:.1f} px for a {width}x{height} image): the "
            "views are close to a critical motion for self-calibration (narrow field of view, few rotation axes); "
            "add views that rotate about other axes, or give the focal length to COLMAP instead"
        )


def _plausibility_warnings(K: np.ndarray, K_full: np.ndarray, std: dict, options: EuclideanOptions) -> list[str]:
    """Flag a calibration that the views do not pin down or that looks like a false minimum."""
    out = []
    for name, K_ in (("written", K), ("full 5-parameter", K_full)):
        aspect = K_[0, 0] / K_[1, 1]
        if not (1.0 / options.max_plausible_aspect <= aspect <= options.max_plausible_aspect):
            out.append(
                f"the {name} K has an implausible aspect ratio fx/fy = {aspect:.3f}: probably a false minimum of a "
                "near-critical sequence (narrow field of view, few rotation axes); do not trust this calibration"
            )
    for key in ("fx", "fy", "f"):
        value = K[0, 0] if key in ("fx", "f") else K[1, 1]
        if key in std and std[key] > options.max_relative_focal_std * value:
            out.append(f"{key} is poorly determined ({value:.1f} ± {std[key]:.1f} px)")
    return out


def _outside_image(K: np.ndarray, width: int, height: int) -> bool:
    """Whether K's principal point lies outside the image."""
    return not (0 <= K[0, 2] <= width and 0 <= K[1, 2] <= height)


def _principal_point_undetermined(final, width: int, height: int, options: EuclideanOptions) -> bool:
    """Principal point outside the image or with a std above a share of its size."""
    K = final.scene.intrinsics.K
    std = final.intrinsics_std
    limit = options.max_principal_point_std * max(width, height)
    return _outside_image(K, width, height) or std.get("cx", 0.0) > limit or std.get("cy", 0.0) > limit


def _metric_ba_figures(result) -> dict:
    return _stage_figures(
        camera_model=result.scene.intrinsics.model, rms_px_initial=result.rms_px_initial, rms_px=result.rms_px_final,
        iterations=result.iterations, termination=result.termination, K=result.scene.intrinsics.K,
        std=result.intrinsics_std, seconds=result.seconds,
    )


def _fit_pixel_model(scene: MetricScene, ba_options: MetricBAOptions, options: EuclideanOptions, stages: dict):
    """Square pixels and zero skew, or the full K: fit the first, test, fit the second only if needed.

    The test is Rao's score test at the square-pixel optimum (one undamped
    Gauss–Newton solve of the 5-parameter BA; its predicted decrease in units
    of the noise variance is chi-square with 2 dof under square pixels). When
    it rejects, the full K is fitted from the square-pixel optimum and the
    likelihood ratio of the two fits decides.
    Returns the chosen BA result and the selection (``square``, ``K_full``,
    ``std_full``, ``full_estimate``, ``figures``).
    """
    intr = scene.intrinsics
    w, h = intr.width, intr.height
    sq = run_metric_bundle_adjustment(replace(scene, intrinsics=intrinsics_from_K(intr.K, "SIMPLE_PINHOLE", w, h)),
                                      ba_options)
    f, cx, cy = np.asarray(sq.scene.intrinsics.params)[:3]
    as_full_k = replace(sq.scene, intrinsics=Intrinsics("FULL_K", w, h, np.array([f, f, cx, cy, 0.0])))
    t = time.perf_counter()
    lin = linearized_refinement(as_full_k, ba_options)
    score = lin.decrease / max(lin.sigma_px, 1e-12) ** 2
    # The 5-parameter K must also pay BIC's price of its 2 extra parameters,
    # 2 ln(2M): with tens of thousands of points a 0.4 % aspect (the temple's
    # true fx/fy) is "significant", yet the fx of the full fit was then 3σ
    # and 5.7 % off while square pixels were 0.3 % off.
    n = 2 * sq.num_observations
    threshold = max(float(chi2.ppf(options.pixel_model_confidence, df=2)), 2.0 * np.log(n))
    figures = {"test": "score", "score": float(score), "threshold": threshold,
               "chi2_quantile": float(chi2.ppf(options.pixel_model_confidence, df=2)), "bic_penalty": 2.0 * np.log(n),
               "rms_px_square": sq.rms_px_final, "seconds": time.perf_counter() - t}
    if score < threshold:
        K_lin = Intrinsics("FULL_K", w, h, lin.params).K
        stages["metric_ba"] = _metric_ba_figures(sq)
        figures.update(statistic=float(score), square_pixels_accepted=True)
        return sq, {"square": True, "K_full": K_lin, "std_full": lin.intrinsics_std, "figures": figures,
                    "full_estimate": "one Gauss-Newton step from the square-pixel optimum (score test accepted square pixels)"}
    # The data ask for aspect or skew, so the square-pixel fit distorted the
    # structure: start the full K from the upgrade, and from the square-pixel
    # optimum only if that one still fits better (a local minimum in a valley).
    full = run_metric_bundle_adjustment(scene, ba_options)
    stages["square_pixel_ba"] = _metric_ba_figures(sq)
    if sq.rms_px_final < full.rms_px_final:
        restart = run_metric_bundle_adjustment(as_full_k, ba_options)
        figures["restarted_from_square_pixels"] = bool(restart.rms_px_final < full.rms_px_final)
        full = min(full, restart, key=lambda r: r.rms_px_final)
    stages["metric_ba"] = _metric_ba_figures(full)
    n = 2 * full.num_observations
    sigma2 = max(full.sigma_px or full.rms_px_final, 1e-12) ** 2
    delta = n * (sq.rms_px_final**2 - full.rms_px_final**2) / sigma2
    accepted = bool(delta < threshold)
    figures.update(test="score, then likelihood ratio", delta_chi2=float(delta), statistic=float(delta),
                   square_pixels_accepted=accepted)
    return (sq if accepted else full), {
        "square": accepted, "K_full": full.scene.intrinsics.K, "std_full": full.intrinsics_std, "figures": figures,
        "full_estimate": "bundle adjustment with the full K",
    }


def _param_names(model: str) -> list[str]:
    from ..geometry.camera_models import params_names

    return list(params_names(model))


# With square pixels assumed, the written model must not free the aspect again.
SQUARE_PIXEL_MODELS = {"PINHOLE": "SIMPLE_PINHOLE", "OPENCV": "RADIAL"}


def _calibration_std(model: str, std: dict) -> dict:
    """Standard deviations under the calibration keys (f shared by fx and fy)."""
    out = {}
    for key in ("fx", "fy", "cx", "cy", "skew"):
        if key in std:
            out[key] = std[key]
        elif key in ("fx", "fy") and "f" in std:
            out[key] = std["f"]
        else:
            out[key] = 0.0
    return out
