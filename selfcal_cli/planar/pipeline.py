"""``run_planar``: Triggs' planar autocalibration from correspondences to a metric model.

Stages (each a ``run_<stage>`` returning a frozen result for report.json):

1. :func:`run_homographies` - tracks from the verified matches, a key view,
   MAGSAC + Sampson homographies H_i1 to every other view, standardised by the
   nominal calibration (§2.2, §5); views with poor homography support are
   dropped (they do not show the plane).
2. :func:`run_autocalibration` - eq. (12) by damped Gauss-Newton from the
   default start, the focal search of §4 / Appendix 1 and a two-phase start;
   the default free parameters follow the number of views (§2.2).
3. :func:`run_plane_bundle` - poses and plane points from the calibration,
   then a bundle adjustment with radial distortion over all views (beyond
   the paper: footnote 1, §6), K reported before and after.
"""

from __future__ import annotations

import time
import numpy as np

from ..errors import DegenerateConfigurationError, EstimationError, NotEnoughViewsError
from ..scene import MetricScene, Observations
from ..tracks import build_tracks
from .autocalibration import default_free_parameters, min_views_for
from .bundle import INTRINSIC_NAMES, PlaneBundleOptions, PlaneBundleState, bundle_adjust_plane, project_plane_points
from .camera_model import (MODEL_DISTORTION, colmap_intrinsics, pixel_calibration, pixel_calibration_std,
                           resolve_camera_model)
from .homographies import (choose_key_view, fit_homography, homography_covariance, homography_noise_variance,
                           standardised_key_homographies)
from .distortion import colmap_distortion_from_undistortion, fit_homographies_with_distortion, undistort
from .initialisation import calibrate_with_search
from .inputs import PlanarInput
from .results import AutocalibrationStage, BundleStage, HomographyStage, PlanarOptions, PlanarResult
from .structure import plane_points_from_observations, plane_to_key, poses_from_homographies


def run_homographies(inp: PlanarInput, options: PlanarOptions, *, rng: np.random.Generator) -> HomographyStage:
    """Tracks, key view and the standardised H_i1 of every view that sees the plane.

    Raises
    ------
    NotEnoughViewsError
        Fewer than 3 views share enough points with the key view.
    DegenerateConfigurationError
        Too few views remain because their matches do not fit one homography
        (the images do not show one dominant plane).
    """
    t0 = time.perf_counter()
    ho = options.homography
    tracks = build_tracks(inp.contents)
    obs = tracks.observations
    names = [inp.contents.images[int(i)].name for i in tracks.image_ids]
    V = len(tracks.image_ids)
    if V < 2 or len(obs) == 0:
        raise NotEnoughViewsError(f"{V} matched views; planar autocalibration needs at least 3 views of the plane")
    key = choose_key_view(obs.view, obs.point, V)
    table = np.full((tracks.num_tracks, V), -1, dtype=np.int64)
    table[obs.point, obs.view] = np.arange(len(obs))
    ok = np.ones(len(obs), dtype=bool)
    std = inp.standardisation
    views, Hs, per_view, dropped, fits = [key], [np.eye(3)], [], [], []
    poor_support = 0
    for v in range(V):
        if v == key:
            continue
        common = np.flatnonzero((table[:, key] >= 0) & (table[:, v] >= 0))
        x1, x2 = obs.x[table[common, key]], obs.x[table[common, v]]
        if len(common) < ho.min_correspondences:
            dropped.append({"image": names[v], "reason": f"shares {len(common)} points with the key view "
                                                         f"(needs {ho.min_correspondences})"})
            continue
        fit = fit_homography(x1, x2, ho, rng=rng, standardisation=std)
        if fit is None or fit.inliers.sum() < ho.min_inliers or fit.support < ho.min_inlier_ratio:
            poor_support += 1
            support = 0.0 if fit is None else fit.support
            dropped.append({"image": names[v], "reason": f"poor homography support: {support:.0%} of "
                                                         f"{len(common)} matches fit one plane"})
            continue
        ok[table[common[~fit.inliers], v]] = False
        views.append(v)
        Hs.append(fit.H)
        fits.append((x1[fit.inliers], x2[fit.inliers]))
        per_view.append({"image": names[v], "correspondences": int(len(common)), "inliers": int(fit.inliers.sum()),
                         "support": fit.support, "rms_px": fit.rms_px})
    if len(views) < 3:
        detail = "; ".join(f"{d['image']}: {d['reason']}" for d in dropped[:3])
        if poor_support and poor_support >= len(dropped) / 2:
            raise DegenerateConfigurationError(
                f"only {len(views)} of {V} views support a homography with the key view {names[key]} ({detail}); "
                "the images do not show one dominant plane (or their matches are unreliable, e.g. on a repetitive "
                "pattern: try --corners chessboard)"
            )
        raise NotEnoughViewsError(f"only {len(views)} of {V} views of the plane are usable ({detail}); "
                                  "planar autocalibration needs at least 3")
    c = np.zeros(2)
    pairs = [(std.points(a), std.points(b)) for a, b in fits]
    distortion_report = {"mode": options.homography_distortion, "fitted": False}
    if options.homography_distortion not in ("on", "off", "auto"):
        raise ValueError(f"{options.homography_distortion=} but expected 'on', 'off' or 'auto'.")
    if options.homography_distortion != "off":
        H0 = np.array([std.T @ H @ std.T_inv for H in Hs[1:]])
        joint = fit_homographies_with_distortion(pairs, H0)
        ratio = joint.statistic / len(pairs)
        use = options.homography_distortion == "on" or ratio > options.distortion_test_threshold
        distortion_report.update(fitted=bool(use), c1_c2=joint.c, likelihood_ratio_per_view=ratio,
                                 rms_sampson_px_before=joint.rms_before * std.focal,
                                 rms_sampson_px_after=joint.rms_after * std.focal)
        if use:
            c = joint.c
            Hs = [np.eye(3)] + [std.T_inv @ H @ std.T for H in joint.H]
            pairs = [(undistort(a, c), undistort(b, c)) for a, b in pairs]
    key_x = undistort(std.points(obs.x[table[table[:, key] >= 0, key]]), c)
    key_point = np.append(key_x.mean(axis=0), 1.0)
    H = standardised_key_homographies(np.array(Hs), std, key_point)
    eps = np.array([homography_noise_variance(H[k], a, b) for k, (a, b) in enumerate(pairs, 1)])
    eps = np.concatenate([[eps.mean()], eps])
    cov = np.stack([eps[0] * np.eye(9)] + [homography_covariance(H[k], a, b) for k, (a, b) in enumerate(pairs, 1)])
    return HomographyStage(tracks=tracks, key=key, views=np.array(views), H_pixels=np.array(Hs), H=H,
                           noise_variance=eps, H_covariance=cov, key_point=key_point, observation_ok=ok, undistortion=c,
                           distortion=distortion_report, per_view=per_view,
                           dropped=dropped, seconds=time.perf_counter() - t0)


def run_autocalibration(hom: HomographyStage, inp: PlanarInput, options: PlanarOptions) -> AutocalibrationStage:
    """Triggs' §4 algorithm on the key homographies.

    Raises
    ------
    NotEnoughViewsError
        Fewer views than the free parameters need, ``m >= ceil((n + 4) / 2)``.
    """
    t0 = time.perf_counter()
    m = len(hom.views)
    free = tuple(options.free) if options.free is not None else default_free_parameters(m)
    need = min_views_for(len(free))
    if m < need:
        raise NotEnoughViewsError(
            f"{m} views of the plane but free parameters {','.join(free)} need at least {need} "
            f"(Triggs: m >= ceil((n + 4) / 2)); add views or free fewer parameters with --free"
        )
    eps = float(hom.noise_variance.mean())
    if options.weighting not in ("triggs", "propagated"):
        raise ValueError(f"{options.weighting=} but expected 'triggs' or 'propagated'.")
    # Noise-free data have no covariance to whiten by; eq. (12) is exact there.
    propagated = options.weighting == "propagated" and eps > 0 and np.all(np.linalg.eigvalsh(hom.H_covariance)[:, -1] > 0)
    search = calibrate_with_search(hom.H, free, noise_variance=eps, options=options.initialisation,
                                   fit_options=options.autocalibration, search=options.search,
                                   H_covariance=hom.H_covariance if propagated else None)
    fit = search.fit
    theta = fit.q
    cov = np.zeros((5, 5))
    idx = [i for i, name in enumerate(("f", "a", "s", "u0", "v0")) if name in free]
    cov[np.ix_(idx, idx)] = eps * fit.q_covariance_unit
    calib = pixel_calibration(theta, inp.standardisation)
    calib_std = pixel_calibration_std(theta, cov, inp.standardisation)
    warnings = list(search.warnings)
    rel = calib_std["fx"] / calib["fx"]
    if "f" in free and rel > options.initialisation.max_relative_focal_std:
        warnings.append(f"the focal length is poorly constrained (predicted std {rel:.0%}); add views with more "
                        "varied orientations")
    attempts = [{"start": a.start, "f": a.fit.calibration["f"], "cost": a.fit.cost, "prior_cost": a.fit.prior_cost,
                 "iterations": a.fit.iterations, "plausible": a.plausible, "problems": list(a.problems)}
                for a in search.attempts]
    return AutocalibrationStage(
        free=free, free_is_default=options.free is None, fit=fit, chosen_start=search.chosen, attempts=attempts,
        calibration=calib, calibration_std=calib_std, angular_spread_deg=search.angular_spread_deg,
        noise_variance=eps, weighting="propagated" if propagated else "triggs", warnings=tuple(warnings),
        seconds=time.perf_counter() - t0,
    )


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) if len(r) else float("nan")


def run_plane_bundle(hom: HomographyStage, auto: AutocalibrationStage, inp: PlanarInput,
                     options: PlanarOptions) -> BundleStage:
    """Poses and plane points from the calibration, then the final bundle adjustment.

    Raises
    ------
    EstimationError
        Fewer than 4 plane points are seen by two views after outlier removal.
    """
    t0 = time.perf_counter()
    std = inp.standardisation
    fit = auto.fit
    obs = hom.tracks.observations
    model, distortion_free = resolve_camera_model(options.camera_model, auto.free)
    free = auto.free + (distortion_free if options.bundle else ())
    bundle_view = np.full(len(hom.tracks.image_ids), -1)
    bundle_view[hom.views] = np.arange(len(hom.views))
    keep = hom.observation_ok & (bundle_view[obs.view] >= 0)
    R, t = poses_from_homographies(fit.K, hom.H, plane_to_key(fit.K, fit.x, fit.y, hom.key_point))
    theta0 = np.concatenate([fit.q, np.zeros(4)])
    k1, k2 = colmap_distortion_from_undistortion(hom.undistortion, float(np.exp(fit.q[0])))
    modelled = MODEL_DISTORTION[model] if options.bundle else MODEL_DISTORTION[model][:2]
    theta0[5] = k1 if "k1" in modelled else 0.0
    theta0[6] = k2 if "k2" in modelled else 0.0
    F = std.focal

    def select(mask):
        """Observations of tracks still seen twice; bundle views, point numbers, track ids."""
        counts = np.bincount(obs.point[mask], minlength=hom.tracks.num_tracks)
        mask = mask & (counts[obs.point] >= 2)
        track_ids, point = np.unique(obs.point[mask], return_inverse=True)
        return mask, bundle_view[obs.view[mask]], point, track_ids, std.points(obs.x[mask])

    def initial_points(view, point, x_std, n):
        return plane_points_from_observations(fit.K, R, t, view, point, undistort(x_std, hom.undistortion), n)[0]

    keep, view, point, track_ids, x_std = select(keep)
    if len(track_ids) < 4:
        raise EstimationError(f"only {len(track_ids)} plane points are seen by two usable views; 4 are needed")
    state = PlaneBundleState(theta0, R, t, initial_points(view, point, x_std, len(track_ids)))
    r0 = project_plane_points(state, view, point) - x_std
    rms_before = _rms(r0) * F
    far = np.linalg.norm(r0, axis=1) * F > options.max_initial_error_px
    removed = int(far.sum())
    if far.any():
        keep[np.flatnonzero(keep)[far]] = False
        keep, view, point, track_ids, x_std = select(keep)
        if len(track_ids) < 4:
            raise EstimationError("fewer than 4 plane points agree with the initial calibration and poses "
                                  f"(within {options.max_initial_error_px:g} px); the matches do not fit one plane")
        state = PlaneBundleState(theta0, R, t, initial_points(view, point, x_std, len(track_ids)))
    iterations, termination, theta_cov = 0, "not run", np.zeros((9, 9))
    if options.bundle:
        robust = PlaneBundleOptions(free=free, max_iterations=options.max_bundle_iterations, loss="cauchy",
                                    loss_scale=options.robust_scale_px / F)
        res = bundle_adjust_plane(view, point, x_std, state, robust)
        d = np.linalg.norm(res.residuals, axis=1) * F
        bad = d > max(options.outlier_px, options.outlier_sigmas * np.median(d) / 1.1774)  # Rayleigh median 1.1774 sigma
        state = res.state
        if bad.any():
            removed += int(bad.sum())
            keep[np.flatnonzero(keep)[bad]] = False
            old_ids = track_ids
            keep, view, point, track_ids, x_std = select(keep)
            if len(track_ids) < 4:
                raise EstimationError("fewer than 4 plane points remain after removing outliers")
            state = PlaneBundleState(state.theta, state.R, state.t, state.P[np.searchsorted(old_ids, track_ids)])
        res = bundle_adjust_plane(view, point, x_std, state,
                                  PlaneBundleOptions(free=free, max_iterations=options.max_bundle_iterations))
        state, theta_cov = res.state, res.theta_covariance
        iterations, termination = res.iterations, res.termination
    theta_std = np.sqrt(np.maximum(np.diag(theta_cov), 0.0))
    r = (project_plane_points(state, view, point) - x_std) * F
    d = np.linalg.norm(r, axis=1)
    calib = pixel_calibration(state.theta, std)
    calib_std = pixel_calibration_std(state.theta, theta_cov[:5, :5], std) if options.bundle else auto.calibration_std
    names = INTRINSIC_NAMES[5:]
    distortion = {k: float(state.theta[5 + i]) for i, k in enumerate(names) if k in free or state.theta[5 + i] != 0}
    distortion_std = {k: float(theta_std[5 + i]) for i, k in enumerate(names) if k in free}
    ob = Observations(view=view, point=point, x=obs.x[keep], keypoint=obs.keypoint[keep])
    return BundleStage(
        state=state, views=hom.views, observations=ob, free=free, calibration_before=auto.calibration,
        calibration=calib, calibration_std=calib_std, distortion=distortion, distortion_std=distortion_std,
        rms_px_before=rms_before, rms_px=_rms(r), median_px=float(np.median(d)), max_px=float(d.max()),
        iterations=iterations, termination=termination, outliers_removed=removed, adjusted=options.bundle,
        seconds=time.perf_counter() - t0,
    )


def _scene(inp: PlanarInput, hom: HomographyStage, ba: BundleStage, model: str) -> MetricScene:
    """The metric scene: plane points at z = 0, poses, one COLMAP camera (skew dropped)."""
    image_ids = hom.tracks.image_ids[ba.views]
    names = [inp.contents.images[int(i)].name for i in image_ids]
    X = np.column_stack([ba.state.P, np.zeros(len(ba.state.P))])
    intr = colmap_intrinsics(model, ba.calibration, ba.distortion, inp.width, inp.height)
    colors = None
    if inp.colors is not None:
        obs = ba.observations
        total = np.zeros((len(X), 3))
        count = np.zeros(len(X))
        for v, image_id in enumerate(image_ids):
            rows = np.flatnonzero(obs.view == v)
            c = inp.colors.get(int(image_id))
            if c is None or len(rows) == 0:
                continue
            np.add.at(total, obs.point[rows], c[obs.keypoint[rows]].astype(float))
            np.add.at(count, obs.point[rows], 1.0)
        colors = np.full((len(X), 3), 128, np.uint8)
        seen = count > 0
        colors[seen] = np.clip(np.rint(total[seen] / count[seen, None]), 0, 255).astype(np.uint8)
    return MetricScene(intrinsics=intr, R=ba.state.R, t=ba.state.t, X=X, observations=ba.observations,
                       image_ids=image_ids, image_names=names, colors=colors)


def run_planar(inp: PlanarInput, options: PlanarOptions = PlanarOptions(), *, rng: np.random.Generator) -> PlanarResult:
    """Homographies -> autocalibration -> bundle adjustment -> metric scene and report.

    ``report["calibration"]`` is the final K in COLMAP pixels (after the
    bundle adjustment when it runs); ``report["autocalibration"]`` holds
    Triggs' estimate before it.
    """
    t0 = time.perf_counter()
    model, _ = resolve_camera_model(options.camera_model, options.free or ())
    hom = run_homographies(inp, options, rng=rng)
    auto = run_autocalibration(hom, inp, options)
    model, _ = resolve_camera_model(options.camera_model, auto.free)
    ba = run_plane_bundle(hom, auto, inp, options)
    scene = _scene(inp, hom, ba, model)
    names = [inp.contents.images[int(i)].name for i in hom.tracks.image_ids]
    warnings = list(inp.warnings)
    warnings += [f"view {d['image']} dropped: {d['reason']}" for d in hom.dropped]
    warnings += list(auto.warnings)
    if "s" in auto.free and abs(ba.calibration["skew"]) > 0:
        warnings.append(f"skew {ba.calibration['skew']:.3g} px is not representable in COLMAP's {model}; "
                        "the written camera has none")
    report = {
        "command": "planar",
        "method": "Triggs 1998, Autocalibration from planar scenes (ECCV), + distortion-aware bundle adjustment",
        "input": {"source": inp.source, "path": str(inp.contents.path), "num_images": len(inp.contents.images),
                  "width": inp.width, "height": inp.height,
                  "nominal_calibration": {"focal": inp.standardisation.focal, "cx": inp.standardisation.cx,
                                          "cy": inp.standardisation.cy}},
        "pixel_convention": "COLMAP: the centre of the top-left pixel is (0.5, 0.5)",
        "calibration": ba.calibration,
        "calibration_std": ba.calibration_std,
        "camera_model": model,
        "camera_params": scene.intrinsics.params,
        "distortion": ba.distortion,
        "free_parameters": list(auto.free),
        "free_parameters_default": auto.free_is_default,
        "K_before_bundle": ba.calibration_before,
        "K_after_bundle": ba.calibration if ba.adjusted else None,
        "num_views": len(ba.views),
        "num_points": len(scene.X),
        "num_observations": len(ba.observations),
        "residuals": {"rms_px": ba.rms_px, "median_px": ba.median_px, "max_px": ba.max_px},
        "iterations": {"autocalibration": auto.fit.iterations, "bundle": ba.iterations},
        "stages": {"homographies": hom.report(names), "autocalibration": auto.report(), "bundle": ba.report()},
        "warnings": warnings,
        "seconds": time.perf_counter() - t0,
    }
    return PlanarResult(scene=scene, homographies=hom, autocalibration=auto, bundle=ba, report=report)
