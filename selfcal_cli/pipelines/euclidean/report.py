"""The report of Hartley's pipeline: the contract keys, then its own (upgrade, full K, passes, groups of views)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ...geometry.camera import rms_reprojection_error_px
from ...metric.bundle import MetricBAResult
from ...metric.priors import determined, prior_figures
from ...scene import view_components
from ..report import calibration_of, contract_fields
from .checks import outside_image
from .options import EuclideanOptions
from .passes import PassResult, Prepared

__all__ = ["METHOD", "euclidean_report", "component_figures", "calibration_std"]

logger = logging.getLogger("selfcal")
METHOD = "hartley-euclidean"


def calibration_std(std: dict) -> dict:
    """Standard deviations under the calibration keys (f shared by fx and fy; 0 for what the model fixes)."""
    out = {}
    for key in ("fx", "fy", "cx", "cy", "skew"):
        if key in std:
            out[key] = std[key]
        elif key in ("fx", "fy") and "f" in std:
            out[key] = std["f"]
        else:
            out[key] = 0.0
    return out


def honest_std(noise: dict, jackknife: dict) -> dict:
    """Per calibration key, the larger of the noise-only and the jackknife std (see calibration_std_method)."""
    a, b = calibration_std(noise), calibration_std(jackknife) if jackknife else {}
    return {k: max(a[k], b.get(k, 0.0)) for k in a}


def component_figures(result: MetricBAResult) -> list[dict]:
    """Images, points and RMS of each connected group of views in the final scene (largest first)."""
    scene = result.scene
    label = view_components(scene.observations, len(scene.R))
    per_obs = label[scene.observations.view]
    return [{"num_images": int((label == g).sum()),
             "num_points": int(len(np.unique(scene.observations.point[per_obs == g]))),
             "rms_reprojection_error_px": rms_reprojection_error_px(result.residuals_px[per_obs == g])}
            for g in range(int(label.max(initial=0)) + 1)]


def _record_escalation(report: dict, earlier: PassResult, options: EuclideanOptions) -> None:
    """Say in the report why ``earlier`` was redone under stronger constraints (the newest first)."""
    e = earlier.escalation
    report["warnings"].insert(0, e.message)
    if e.kind == "single_axis":
        report["degeneracy"]["unconstrained_full_K"] = e.K
    else:
        # A principal point fixed where it may not be hides how much f
        # depends on it: report f's spread with the principal point free.
        width, height = report["image_size"]
        f = report["calibration"]["fx"]
        f_std = e.std.get("f", 0.0)
        report["calibration_std_free_principal_point"] = {"f": f_std, "cx": e.std.get("cx", 0.0),
                                                          "cy": e.std.get("cy", 0.0)}
        outside = outside_image(e.K, width, height)
        moved = abs(e.K[0, 0] - f) > options.max_relative_focal_std * f
        # The free fit may leave one coordinate undetermined and still pin the other far from the centre
        # assumed (ten cropped temple views: cx 236 ± 318, cy 117 ± 16 for 180): f then takes up the difference.
        assumed = (report["calibration"]["cx"], report["calibration"]["cy"])
        sigmas = [abs(e.K[i, 2] - assumed[i]) / e.std[axis] for i, axis in enumerate(("cx", "cy"))
                  if e.std.get(axis, 0.0) > 0.0]
        contradicted = max(sigmas, default=0.0) > options.max_assumed_principal_point_sigma
        if f_std > options.max_relative_focal_std * f or outside or moved or contradicted:
            why = (f"with it free the fit put it at ({e.K[0, 2]:.0f}, {e.K[1, 2]:.0f}) with f = {e.K[0, 0]:.0f} px"
                   + (", outside the image" if outside else "")
                   + (f", {max(sigmas):.1f} std from the centre assumed" if contradicted else "")
                   + (f"; f's standard deviation was then {f_std:.0f} px" if f_std > options.max_relative_focal_std * f
                      else ""))
            report["warnings"].insert(1, (
                f"f = {f:.0f} px may be biased by the assumed principal point ({why}); images cropped off centre "
                "move it, so give COLMAP the focal length from another source if there is one"))
    # The seconds of the pass that a more constrained one replaced (the total is run_euclidean's).
    own = {name: figures["seconds"] for name, figures in earlier.stages.items() if "seconds" in figures}
    report.setdefault("earlier_passes", []).insert(0, {"camera": earlier.constraints.label, "seconds": own})


def determined_parameters(c, constraints, options: EuclideanOptions, stages: dict) -> dict:
    """Per parameter, whether the views determine it (posterior against prior, metric/priors.py).

    The written model's parameters from its BA's posterior; aspect and skew
    from the full 5-parameter K's when the written model has neither. A
    parameter a constraint fixed (square pixels, a centred principal point)
    is not determined by the views.
    """
    intr = c.final.scene.intrinsics
    out = {}
    if c.final.intrinsics_covariance is not None:
        out = determined(c.final.intrinsics_covariance, intr.model, intr.params, intr.width, intr.height,
                         options.priors, max_relative_focal_std=options.max_relative_focal_std)
    if c.pixel_model is not None and c.pixel_model.covariance_full is not None:
        K = c.K_full
        full = determined(c.pixel_model.covariance_full, "FULL_K", np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]]),
                          intr.width, intr.height, options.priors, max_relative_focal_std=options.max_relative_focal_std)
        for name in ("aspect", "skew"):
            out.setdefault(name, full[name])
    if constraints.square_pixels:
        out["aspect"] = out["skew"] = False
    if constraints.centred_principal_point:
        out["cx"] = out["cy"] = False
    # The focal length judged by its honest std (noise or folds of views), and
    # whatever only the lens model pins (passes._lens_model_trade_off).
    f_std = honest_std(c.final.intrinsics_std, c.jackknife_std)
    K = c.final.scene.intrinsics.K
    for name, value in (("f", K[0, 0]), ("fx", K[0, 0]), ("fy", K[1, 1])):
        if name in out:
            std = f_std.get("fx" if name == "f" else name, 0.0)
            out[name] = bool(out[name] and std <= options.max_relative_focal_std * value)
    for name in stages.get("camera_model_selection", {}).get("lens_model_trade_off", {}).get("not_determined", ()):
        out[name] = False
    return out


def euclidean_report(database_path: Path, prep: Prepared, passes: list[PassResult], options: EuclideanOptions,
                     seconds: float) -> dict:
    """report.json of the last pass, with the earlier passes' warnings and seconds."""
    last = passes[-1]
    c = last.calibrated
    final = c.final
    stages = {name: dict(figures) for name, figures in prep.stages.items()}
    stages.update(last.stages)
    warnings = list(prep.warnings) + list(last.warnings)
    for message in warnings:
        logger.warning("warning: %s", message)
    report = contract_fields(
        command="euclidean", method=METHOD, scene=final.scene, residuals_px=final.residuals_px,
        calibration=calibration_of(final.scene.intrinsics.K), calibration_std=honest_std(final.intrinsics_std, c.jackknife_std),
        stages=stages, warnings=warnings, seconds=seconds,
    )
    report.update({
        "database": str(database_path),
        "square_pixels_assumed": last.constraints.square_pixels,
        "principal_point_fixed_at_centre": last.constraints.centred_principal_point,
        "upgrade": {"K": c.K_upgrade},
        "full_K": {"K": c.K_full, "std": c.std_full,
                   "estimate": c.pixel_model.full_estimate if c.pixel_model else "square pixels assumed",
                   "skew_significant": c.skew_significant},
        "components": component_figures(final),
        "degeneracy": {"rotation_axis_spread_deg": c.spread_deg},
        "calibration_std_noise": calibration_std(final.intrinsics_std),
        "calibration_std_jackknife": calibration_std(c.jackknife_std) if c.jackknife_std else None,
        "calibration_std_method": (
            "the larger of the bundle adjustment's covariance (noise only) and a delete-d jackknife over "
            f"{options.model_selection_folds} folds of views (model error)" if c.jackknife_std else
            "the bundle adjustment's covariance (noise only: too few views for a jackknife over views)"),
        "priors": prior_figures(options.priors),
        "determined": determined_parameters(c, last.constraints, options, stages),
    })
    for earlier in reversed(passes[:-1]):
        _record_escalation(report, earlier, options)
    return report
