"""The calibration passes: one pass per constraint set on K, in an explicit loop.

A pass runs §7-§8 and §5 on the projective work that :func:`prepare`-d
groups of views share (:class:`Prepared`). When the views do not
determine part of K, the pass ends with an :class:`Escalation` to a
stronger :class:`~.options.Constraints` set and the loop runs the next
pass on the same projective work:

1. the options' constraints (by default the full K);
2. square pixels and zero skew, when every relative rotation shares one
   axis (Hartley §11.3; §7 footnote 2);
3. also the principal point at the image centre, when with square pixels
   it is still undetermined (a short one-axis arc, Sturm's critical motions).

The last pass's result is the calibration; the earlier ones are recorded
in the report (``earlier_passes``) with the warnings that say why.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, replace

import numpy as np

from ...io.database import DatabaseContents
from ...metric.bundle import MetricBAResult, run_metric_bundle_adjustment
from ...geometry.camera_models import intrinsics_from_K, params_names
from ...metric.model_selection import cross_validate_models, jackknife_of
from ...projective.distortion import DivisionModel, polynomial_from_division
from ...scene import Intrinsics, MetricScene, Observations, view_components
from ...tracks import Tracks
from ..degeneracy import rotation_axis_spread
from ..stages import stage_figures
from .densify import densify
from .checks import (calibration_spread, check_consistent, check_plausible, consistency_limit,
                     plausibility_warnings, principal_point_undetermined)
from .metric import (PixelModel, fit_pixel_model, fitted_start, metric_ba_figures, principal_point_probe,
                     run_final_ba, without_reprojection_outliers)
from .options import SQUARE_PIXEL_MODELS, Constraints, EuclideanOptions
from .quasi_affine import Component
from .repair import repair_inconsistent_views
from .upgrade import initial_scene, main_candidates, one_axis_before_refinement, run_upgrade, upgrade_K

__all__ = ["Prepared", "Escalation", "Calibrated", "PassResult", "run_pass", "run_passes"]

logger = logging.getLogger("selfcal")


@dataclass(frozen=True)
class Prepared:
    """Everything up to the quasi-affine frames (§6, §9); it does not depend on the constraints on K.

    ``main`` is the largest group of views; ``others`` are groups that share
    no points with it (nor with each other) but were taken by the same camera.
    """

    db: DatabaseContents
    tracks: Tracks
    main: Component
    others: tuple[Component, ...]
    width: int
    height: int
    stages: dict  # figures of the shared stages (read_database ... other_components)
    warnings: tuple[str, ...]


@dataclass(frozen=True)
class Escalation:
    """Why a pass stopped and what the next one fixes: ``kind`` "single_axis" or "principal_point"."""

    kind: str
    message: str
    next: Constraints
    K: np.ndarray  # the K the pass saw (COLMAP pixels)
    std: dict  # its standard deviations (principal_point only)
    scene: MetricScene | None = None  # the pass's metric scene: a second start for the next one (principal_point)


@dataclass(frozen=True)
class Calibrated:
    """A pass that ran to the end: the written camera's BA and what led to it."""

    final: MetricBAResult
    full_scene: MetricScene  # the scene of the chosen pixel model (square pixels or the full K)
    K_upgrade: np.ndarray
    K_full: np.ndarray
    std_full: dict
    pixel_model: PixelModel | None  # None when square pixels were a constraint, not a test
    camera_model: str
    spread_deg: float | None
    jackknife_std: dict  # the written camera's delete-d jackknife std over folds of views ({} with too few views)
    skew_significant: bool = False  # the full K's skew is the camera's, and the written COLMAP model lacks it


@dataclass(frozen=True)
class PassResult:
    constraints: Constraints
    stages: dict  # this pass's own stage figures
    warnings: tuple[str, ...]  # this pass's own warnings
    escalation: Escalation | None = None
    calibrated: Calibrated | None = None


def _single_axis(spread: float, K_seen: np.ndarray, constraints: Constraints) -> Escalation:
    # Hartley §11.3: the scene may be stretched along the common axis, so
    # aspect and skew are free, and so is the full-K upgrade this pass
    # started from. Calibrate again from an upgrade with them fixed (§7 footnote 2).
    message = (
        f"all relative rotations share one axis (spread {spread:.2f} deg): the full K is not determined "
        f"(Hartley §11.3; it gave fx/fy = {K_seen[0, 0] / K_seen[1, 1]:.3f}); re-calibrated assuming square "
        "pixels and zero skew"
    )
    return Escalation("single_axis", message, replace(constraints, square_pixels=True), K_seen, {})


def _principal_point(K: np.ndarray, std: dict, constraints: Constraints, scene: MetricScene,
                     bent_deg: float | None = None) -> Escalation:
    # Even with square pixels a short single-axis arc leaves the principal
    # point free (Sturm's critical motions): fix it at the image centre.
    how = "" if bent_deg is None else (
        f": with it free, the square-pixel fit turned the one-axis motion into rotations about axes "
        f"{bent_deg:.1f} deg apart")
    message = (
        f"the principal point is not determined either{how} (cx {K[0, 2]:.0f} ± {std.get('cx', 0):.0f} px, "
        f"cy {K[1, 2]:.0f} ± {std.get('cy', 0):.0f} px); re-calibrated with it fixed at the image centre"
    )
    return Escalation("principal_point", message, replace(constraints, centred_principal_point=True), K, std, scene)


def _pixel_model(scene: MetricScene, constraints: Constraints, options: EuclideanOptions, stages: dict,
                 warm: MetricScene | None = None, *, noise_px: float | None = None):
    """:func:`_pixel_model_fit`, redone once without the outliers it leaves
    (:func:`~.metric.without_reprojection_outliers`, ``stages["metric_outliers"]``)."""
    full, model, escalation = _pixel_model_fit(scene, constraints, options, stages, warm, noise_px=noise_px)
    filtered = None if full is None else without_reprojection_outliers(full, scene, options)
    if filtered is None:
        return full, model, escalation
    t0 = time.perf_counter()
    refit = _pixel_model_fit(filtered[0], constraints, options, stages, warm, noise_px=noise_px)
    stages["metric_outliers"] = stage_figures(**filtered[1], seconds=time.perf_counter() - t0)
    return refit


def _pixel_model_fit(scene: MetricScene, constraints: Constraints, options: EuclideanOptions, stages: dict,
                     warm: MetricScene | None = None, *, noise_px: float | None = None):
    """The metric BA (§5) of the pass: (result, pixel model or None, None), or (None, None, Escalation).

    ``warm``: the scene of the pass that found the principal point free, a
    second start for the BA with it fixed at the centre.
    """
    ba_options = replace(constraints.metric_ba(options), noise_px=noise_px)
    if not constraints.square_pixels:
        # Square pixels first: that BA converges in a few tens of steps, while
        # the 5-parameter one crawls along flat valleys of fx or skew when the
        # views barely determine them. The full K is then fitted only when a
        # score test says the data ask for it.
        full, model = fit_pixel_model(scene, ba_options, options, stages)
        stages["pixel_model_test"] = model.figures
        return full, model, None
    if not constraints.centred_principal_point:
        stages["principal_point_probe"], undetermined = principal_point_probe(scene, ba_options, options)
        if undetermined is not None:
            return None, None, _principal_point(*undetermined, constraints, scene)
    full = run_metric_bundle_adjustment(scene, ba_options)
    stages["metric_ba"] = metric_ba_figures(full)
    if warm is not None:
        # Two starts: the new §7 upgrade with the centre imposed, and the free
        # fit moved to the centre. Along a single-axis valley the first can end
        # far down f (the temple's views 1-16: 1193 px, where this start kept
        # 1535); the lower cost is the better fit of the same tracks.
        other = run_metric_bundle_adjustment(centred_start(warm), ba_options)
        stages["metric_ba_warm_start"] = metric_ba_figures(other)
        kept = other.rms_reprojection_error_px < full.rms_reprojection_error_px
        stages["metric_ba"]["start"] = "earlier pass, principal point moved to the centre" if kept else "upgrade"
        full = other if kept else full
    if not constraints.centred_principal_point and not Constraints.of(options).square_pixels:
        # An earlier pass found one rotation axis, and a right K keeps it. A
        # free principal point that bends it slid along the valley (ten cropped
        # temple views: f 1244 for 1520, axes 12 deg apart after the BA, 0.41 before).
        bent = rotation_axis_spread(full.scene.R, view_components(full.scene.observations, len(full.scene.R)))
        if bent is not None and bent >= options.single_axis_threshold_deg:
            return None, None, _principal_point(full.scene.intrinsics.K, full.intrinsics_std, constraints, full.scene,
                                                bent_deg=bent)
    return full, None, None


def centred_start(scene: MetricScene) -> MetricScene:
    """``scene`` with a square-pixel camera of its f and the principal point at the image centre."""
    intr = scene.intrinsics
    K = intr.K.copy()
    K[0, 0] = K[1, 1] = (K[0, 0] + K[1, 1]) / 2.0
    K[0, 1] = 0.0
    K[0, 2], K[1, 2] = intr.width / 2.0, intr.height / 2.0
    return replace(scene, intrinsics=intrinsics_from_K(K, "SIMPLE_PINHOLE", intr.width, intr.height))


def _written_model(full: MetricBAResult, model: PixelModel | None, constraints: Constraints, options: EuclideanOptions,
                   stages: dict, warnings: list, *, db: DatabaseContents, division: DivisionModel,
                   one_axis: bool, rng: np.random.Generator) -> tuple[str, MetricScene, dict | None]:
    """The COLMAP model to write, the scene its BA starts from, and its camera's jackknife std over folds of
    views (None when the model was not cross-validated).

    ``--camera-model auto`` with enough views: cross-validation over views
    (metric/model_selection.py). Otherwise the requested model, with square
    pixels when the pixel-model test found the data do not ask for more.
    """
    camera_model = constraints.camera_model(options)
    scene, starts = full.scene, {}
    if division.lam != 0.0:
        # The pinhole stages saw undistorted points; the written model sees the database's own pixels.
        scene = with_database_pixels(full.scene, db)
        starts = radial_starts(full.scene.intrinsics, division)
    if options.camera_model == "auto" and len(full.scene.R) >= options.model_selection_min_views:
        t0 = time.perf_counter()
        # Under one-axis motion the lens-model trade-off needs every candidate's folds: no screening.
        spread = rotation_axis_spread(scene.R, view_components(scene.observations, len(scene.R)))
        general = not one_axis and (spread is None or spread >= options.single_axis_threshold_deg)
        selection = cross_validate_models(scene, constraints.candidates(options),
                                          constraints.model_selection(options, screen=general), rng=rng, starts=starts)
        stages["camera_model_selection"] = {**selection.figures(), "seconds": time.perf_counter() - t0}
        chosen = selection.scores[selection.chosen]
        jackknife = _lens_model_trade_off(selection, scene, one_axis, options, stages["camera_model_selection"],
                                          warnings)
        start = fitted_start(scene, chosen.fit.scene, max_error_px=options.densify_max_error_px,
                             min_angle_deg=options.densify_min_angle_deg)
        return selection.model, start, jackknife
    if model and model.square:
        # The data do not ask for aspect or skew (a score or likelihood-ratio
        # test): the written camera keeps square pixels rather than drift in a valley.
        camera_model = SQUARE_PIXEL_MODELS.get(camera_model, camera_model)
        if options.camera_model == "auto":  # too few views to cross-validate: no lens distortion either
            camera_model = "SIMPLE_PINHOLE"
        warnings.append(
            f"these views do not determine aspect ratio and skew (square pixels cost {model.figures['statistic']:.2f}"
            f" in chi-square, below {model.figures['threshold']:.2f}); the camera is written as {camera_model}"
        )
    elif options.camera_model == "auto":
        camera_model = "SIMPLE_PINHOLE" if constraints.square_pixels else "PINHOLE"
    if division.lam != 0.0 and options.camera_model == "auto":  # the division model found a lens distortion
        camera_model = {"SIMPLE_PINHOLE": "SIMPLE_RADIAL", "PINHOLE": "OPENCV"}.get(camera_model, camera_model)
    if camera_model in starts:
        scene = replace(scene, intrinsics=starts[camera_model])
    elif division.lam != 0.0:
        warnings.append(f"the images have radial distortion (division model λ = {division.lam:.3g}) that "
                        f"{camera_model} cannot hold; give --camera-model SIMPLE_RADIAL, RADIAL or OPENCV, or auto")
    return camera_model, scene, None


def significant_skew(model: PixelModel | None, K_full: np.ndarray, std_full: dict,
                     camera_model: str, options: EuclideanOptions) -> bool:
    """Whether the 5-parameter K has a skew the data ask for, which no COLMAP model can hold."""
    skew_std = std_full.get("skew", 0.0)
    # The chi-square of tens of thousands of correlated residuals finds "skew" in
    # any model error (entry-P10: -18.6 px, std 0.34); when the held-out views
    # do not even ask for an aspect ratio, it is not called the camera's.
    held_out_square = options.camera_model == "auto" and "f" in params_names(camera_model)
    return bool(model and not model.square and not held_out_square
                and abs(K_full[0, 1]) > options.skew_significance * max(skew_std, 1e-12))


def _skew_warning(K_full: np.ndarray, std_full: dict, camera_model: str) -> str:
    return (f"the camera has a significant skew ({K_full[0, 1]:.3g} px, std {std_full.get('skew', 0.0):.2g}); "
            f"COLMAP models cannot hold skew, so the {camera_model} model is fitted without it")


def _lens_model_trade_off(selection, scene: MetricScene, one_axis: bool, options: EuclideanOptions, figures: dict,
                          warnings: list) -> dict:
    """The chosen camera's jackknife std, widened where only the lens model pins f or the principal point.

    With every rotation about one axis and a narrow field of view, a shift of
    the principal point across the axis is nearly the same as turning each
    camera about the axis; f and the principal point are then fixed only
    weakly, and radial distortion can take up what the geometry leaves. Equally
    good lens models (and the chosen one without distortion) then disagree
    far beyond either's spread over folds of views: the VGG house,
    SIMPLE_RADIAL f 756 / cy 274 against SIMPLE_PINHOLE f 644 / cy 446; ten
    cropped temple views, cx 263 against 287-293 with a 6 px spread. Such a
    parameter is not determined; its std becomes the largest gap, and its
    value stays the estimate with the priors (a principal point fixed at the
    centre instead would bias f: 456 px for 1550 on the cropped temple). Under
    general motion the views determine K and the test is not made: a real
    lens (entry-P10 with k1 = -0.08) moves the pinhole's f for good reason.
    """
    chosen = selection.scores[selection.chosen]
    jackknife = chosen.jackknife_std()
    # One axis: found by an earlier pass (on its upgrade's rotations, before a
    # square-pixel BA could bend them: ten cropped temple views, 0.55 deg
    # there and 2.01 deg here), or by this scene's rotations.
    spread = rotation_axis_spread(scene.R, view_components(scene.observations, len(scene.R)))
    rivals = selection.rivals()
    if not rivals or not (one_axis or (spread is not None and spread < options.single_axis_threshold_deg)):
        return jackknife
    ours = _named_params(chosen)
    gaps: dict[str, float] = {}
    for rival in rivals:
        theirs, their_std = _named_params(rival), rival.jackknife_std()
        for name in ("f", "fx", "fy", "cx", "cy"):
            if name in ours and name in theirs:
                gap = abs(ours[name] - theirs[name])
                if gap > 3.0 * np.hypot(jackknife.get(name, 0.0), their_std.get(name, 0.0)):
                    gaps[name] = max(gaps.get(name, 0.0), gap)
    for name, gap in gaps.items():
        jackknife[name] = max(jackknife.get(name, 0.0), gap)
    undetermined = list(gaps) + ([n for n in ours if n.startswith("k")] if gaps else [])
    figures["lens_model_trade_off"] = {"rivals": [r.model for r in rivals], "gaps_px": gaps,
                                       "rotation_axis_spread_deg": spread, "not_determined": undetermined}
    if gaps:
        shown = ", ".join(f"{n} by up to {gap:.0f}" for n, gap in gaps.items())
        what = [w for w, keys in (("the focal length", ("f", "fx", "fy")), ("the principal point", ("cx", "cy")))
                if set(keys) & set(gaps)]
        warnings.append(
            f"the views rotate about one axis and the lens model decides the calibration: {chosen.model} and "
            f"{', '.join(r.model for r in rivals)} disagree far beyond their spread over folds of views ({shown} px), "
            f"so {' and '.join(what)} {'are' if len(what) > 1 else 'is'} not determined; the written values are the "
            "estimate with the priors, the std the gap")
    return jackknife


def _named_params(score) -> dict:
    intr = score.fit.scene.intrinsics
    return {n: float(v) for n, v in zip(params_names(intr.model), intr.params)}


def with_database_pixels(scene: MetricScene, db: DatabaseContents) -> MetricScene:
    """The scene with its observations' pixels read again from the database keypoints (no undistortion)."""
    obs = scene.observations
    x = obs.x.copy()
    for v, image_id in enumerate(scene.image_ids):
        sel = obs.view == v
        x[sel] = db.keypoints[int(image_id)][obs.keypoint[sel]]
    return replace(scene, observations=Observations(obs.view, obs.point, x, obs.keypoint))


def radial_starts(intr: Intrinsics, division: DivisionModel) -> dict[str, Intrinsics]:
    """Each radial COLMAP model at the scene's K with COLMAP's k1 (and k2) fitted to the division model."""
    K = intr.K
    radius = float(np.hypot(intr.width, intr.height) / 2.0)
    out = {}
    for model, terms in (("SIMPLE_RADIAL", 1), ("RADIAL", 2), ("OPENCV", 2)):
        base = intrinsics_from_K(K, model, intr.width, intr.height)
        k = polynomial_from_division(division, float((K[0, 0] + K[1, 1]) / 2.0), (K[0, 2], K[1, 2]),
                                     num_terms=terms, max_radius_px=radius)
        params = base.params.copy()
        first = 4 if model == "OPENCV" else 3
        params[first:first + terms] = k
        out[model] = replace(base, params=params)
    return out


def _final_ba_figures(final: MetricBAResult, camera_model: str) -> dict:
    return stage_figures(
        camera_model=camera_model, rms_reprojection_error_px_initial=final.rms_reprojection_error_px_initial,
        rms_reprojection_error_px=final.rms_reprojection_error_px, iterations=final.iterations,
        params=final.scene.intrinsics.params, std=final.intrinsics_std, seconds=final.seconds,
    )


def _repaired_views(full: MetricBAResult | None, prep: Prepared, constraints: Constraints, options: EuclideanOptions,
                    stages: dict, warnings: list) -> MetricScene | None:
    """The metric scene with the views that the shared K cannot explain registered again with it (repair.py),
    when the metric BA fails the consistency check and the repair passes it; else None."""
    limit = consistency_limit(float(np.sqrt(2.0) * prep.main.proj.rms_px), options)
    if full is None or full.rms_reprojection_error_px <= limit:
        return None
    t0 = time.perf_counter()
    repair = repair_inconsistent_views(full, limit, constraints.metric_ba(options),
                                       max_error_px=options.projective.max_reprojection_error_px)
    if repair is None:
        return None
    stages["view_repair"] = stage_figures(
        views=list(repair.views), view_rms_px=list(repair.view_rms_px), others_rms_px=repair.others_rms_px,
        rms_reprojection_error_px_before=full.rms_reprojection_error_px,
        rms_reprojection_error_px=repair.result.rms_reprojection_error_px,
        num_observations_dropped=repair.num_observations_dropped, seconds=time.perf_counter() - t0)
    warnings.append(
        f"one K could not explain {len(repair.views)} view(s) of the projective reconstruction ({', '.join(repair.views)}: "
        f"{', '.join(f'{r:.1f}' for r in repair.view_rms_px)} px; views that see little but one plane let it drift); "
        f"they were registered again with the calibrated camera (metric RMS {full.rms_reprojection_error_px:.2f} -> "
        f"{repair.result.rms_reprojection_error_px:.2f} px)")
    return repair.result.scene


def _densified(scene: MetricScene, tracks, options: EuclideanOptions) -> tuple[MetricScene, dict | None]:
    """The scene with the tracks the calibration left out (COLMAP's filters), and the stage's figures (None:
    densify is off, or the scene has no keypoints to take the tracks from)."""
    if not options.densify or scene.observations.keypoint is None:
        return scene, None
    return densify(scene, tracks, max_error_px=options.densify_max_error_px,
                   min_angle_deg=options.densify_min_angle_deg)


def run_pass(prep: Prepared, constraints: Constraints, options: EuclideanOptions, candidates: dict, *,
             rng: np.random.Generator, warm: MetricScene | None = None) -> PassResult:
    """§7-§8 and §5 under one constraint set; ``candidates`` caches the scored planes across passes.

    ``warm``: the scene of the pass before when it found the principal point
    free (:func:`_pixel_model`). Square pixels the options did not ask for:
    an earlier pass found one rotation axis.

    Raises EstimationError: no plane at infinity, or the calibration ends in a false minimum.
    """
    stages, warnings = {}, []
    main, width, height = prep.main, prep.width, prep.height
    square, centred = constraints.square_pixels, constraints.centred_principal_point

    def escalate(escalation: Escalation) -> PassResult:
        return PassResult(constraints, stages, tuple(warnings), escalation=escalation)

    t = time.perf_counter()
    candidates_main = main_candidates(main, constraints, options, candidates, rng=rng)
    if not square:
        spread, K_seen = one_axis_before_refinement(main, candidates_main)
        if spread is not None and spread < options.candidate_single_axis_threshold_deg:
            stages["metric_upgrade"] = stage_figures(num_candidates=candidates_main.num_candidates,
                                                     one_axis_before_refinement=True, seconds=time.perf_counter() - t)
            return escalate(_single_axis(spread, K_seen, constraints))
    up = run_upgrade(main, candidates_main, constraints, options, rng=rng, t0=t)
    stages["metric_upgrade"] = up.figures()
    if not square:
        # The upgrade's rotations already show a one-axis motion: no BA of a K
        # that the views cannot determine (the check after the BA stays).
        spread = rotation_axis_spread(up.result.R)
        if spread is not None and spread < options.single_axis_threshold_deg:
            return escalate(_single_axis(spread, up.K, constraints))
    K_upgrade = upgrade_K(up, constraints, width, height)
    names = {i: image.name for i, image in prep.db.images.items()}
    scene = initial_scene(up, K_upgrade, main, prep.others, names, prep.tracks.image_ids, width, height, constraints,
                          options, candidates, stages, warnings, rng=rng)

    # The projective fit's σ̂ weighs the priors from the start: the upgrade's residuals are pixels, so their σ̂
    # weighed them up to 20 times too much until a second BA with the solution's σ̂ (entry-P10: 9 more iterations).
    noise = prep.main.proj.noise_px if np.isfinite(prep.main.proj.noise_px) else None
    full, model, escalation = _pixel_model(scene, constraints, options, stages, warm, noise_px=noise)
    repaired = _repaired_views(full, prep, constraints, options, stages, warnings)
    if repaired is not None:  # the pixel-model choice again, on views one K explains
        full, model, escalation = _pixel_model(repaired, constraints, options, stages, warm, noise_px=noise)
    if escalation is not None:
        return escalate(escalation)
    # The metric BA of the chosen pixel model, skew included (the written COLMAP model may not hold skew, which
    # is no false minimum). Checked before the model selection, densify and final BA, which do not change it:
    # on entry-P10 cropped they took 25 s of the 30 s of an attempt that ended here.
    check_consistent(full.rms_reprojection_error_px, float(np.sqrt(2.0) * main.proj.rms_px), options)
    K_full, std_full = (model.K_full, model.std_full) if model else (full.scene.intrinsics.K, full.intrinsics_std)
    camera_model, start, jackknife = _written_model(full, model, constraints, options, stages, warnings, db=prep.db,
                                                    division=main.proj.distortion.model, rng=rng,
                                                    one_axis=square and not Constraints.of(options).square_pixels)
    skewed = significant_skew(model, K_full, std_full, camera_model, options)
    warnings += [_skew_warning(K_full, std_full, camera_model)] if skewed else []

    written, densified = _densified(start, prep.tracks, options)
    stages.update({"densify": densified} if densified is not None else {})
    final = run_final_ba(written, camera_model, constraints.metric_ba(options), options, stages)
    if jackknife is None and len(final.scene.R) >= options.model_selection_min_views:
        jackknife = jackknife_of(final.scene, constraints.model_selection(options), rng=rng)
    stages["final_ba"] = _final_ba_figures(final, camera_model)
    spread = rotation_axis_spread(final.scene.R, view_components(final.scene.observations, len(final.scene.R)))
    if spread is not None and spread < options.single_axis_threshold_deg and not square:
        return escalate(_single_axis(spread, K_full, constraints))
    std = calibration_spread(final, jackknife,
                             stages.get("camera_model_selection", {}).get("lens_model_trade_off", {}))
    if square and not centred and principal_point_undetermined(final, width, height, options, std):
        return escalate(_principal_point(final.scene.intrinsics.K, std, constraints, full.scene))
    K_final = final.scene.intrinsics.K
    check_plausible(K_final, width, height, options)
    warnings += plausibility_warnings(K_final, K_full, std, options)
    calibrated = Calibrated(final, full.scene, K_upgrade, K_full, std_full, model, camera_model, spread,
                            jackknife or {}, skewed)
    return PassResult(constraints, stages, tuple(warnings), calibrated=calibrated)


def run_passes(prep: Prepared, options: EuclideanOptions, *, rng: np.random.Generator) -> list[PassResult]:
    """The passes from the options' constraints until one runs to the end (the last of the list)."""
    candidates: dict = {}  # scored planes at infinity per group of views (0 = the main one)
    passes = [run_pass(prep, Constraints.of(options), options, candidates, rng=rng)]
    while passes[-1].escalation is not None:  # each escalation fixes more of K, so this ends
        escalation = passes[-1].escalation
        if escalation.next == passes[-1].constraints:
            raise RuntimeError(f"pass {escalation.next.label!r} escalated to itself")
        logger.info(escalation.message)
        passes.append(run_pass(prep, escalation.next, options, candidates, rng=rng, warm=escalation.scene))
    return passes
