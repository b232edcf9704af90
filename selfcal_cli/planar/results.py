"""Options and the frozen stage results of :mod:`selfcal_cli.planar.pipeline` (report.json figures)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..scene import MetricScene, Observations
from ..tracks import Tracks
from .autocalibration import AutocalibrationFit, AutocalibrationOptions
from .bundle import PlaneBundleState
from .homographies import HomographyOptions
from .initialisation import InitialisationOptions


@dataclass(frozen=True, kw_only=True)
class PlanarOptions:
    """Everything ``selfcal planar`` can set; ``free=None`` picks the default subset."""

    free: tuple[str, ...] | None = None
    camera_model: str = "auto"
    bundle: bool = True  # the final distortion-aware bundle adjustment
    search: bool = True  # the §4 initialisation search (else the default start only)
    weighting: str = "triggs"  # "triggs": eq. (12); "propagated": whiten by the propagated covariance of each H
    homography_distortion: str = "auto"  # "on", "off" or "auto": fit one radial undistortion with the homographies
    # "auto" keeps the undistortion when its likelihood ratio per non-key view exceeds this. The key view's
    # noise is shared by every pair, so the ratio is not chi-square(2); without distortion (§5 scenes) it is
    # ~1.5 per view (max ~5 in 100 scenes), for Zhang's lens ~440.
    distortion_test_threshold: float = 20.0
    homography: HomographyOptions = HomographyOptions()
    initialisation: InitialisationOptions = InitialisationOptions()
    autocalibration: AutocalibrationOptions = AutocalibrationOptions()
    max_initial_error_px: float = 50.0  # observations further than this from the initial model are dropped
    robust_scale_px: float = 2.0  # Cauchy scale of the first bundle pass
    outlier_px: float = 3.0  # after it, residuals above max(this, outlier_sigmas x sigma) are dropped
    outlier_sigmas: float = 5.0
    max_bundle_iterations: int = 100


@dataclass(frozen=True)
class HomographyStage:
    """Key view, the views kept (key first, indices into ``tracks.image_ids``) and their H."""

    tracks: Tracks
    key: int
    views: np.ndarray
    H_pixels: np.ndarray
    H: np.ndarray
    noise_variance: np.ndarray
    H_covariance: np.ndarray  # (m,9,9) of the standardised H entries (the key view: eps I)
    key_point: np.ndarray
    observation_ok: np.ndarray  # (M,) bool over tracks.observations: not an H outlier
    undistortion: np.ndarray  # (2,) (c1, c2) of distortion.undistort, zeros when not fitted
    distortion: dict  # what the distortion test decided, for the report
    per_view: list[dict]
    dropped: list[dict]
    seconds: float

    def report(self, names: list[str]) -> dict:
        return {"key_image": names[self.key], "num_views": len(self.views), "views": self.per_view,
                "dropped": self.dropped, "lens_distortion": self.distortion, "seconds": self.seconds}


@dataclass(frozen=True)
class AutocalibrationStage:
    free: tuple[str, ...]
    free_is_default: bool
    fit: AutocalibrationFit
    chosen_start: str
    attempts: list[dict]
    calibration: dict[str, float]
    calibration_std: dict[str, float]
    angular_spread_deg: float
    noise_variance: float
    weighting: str
    warnings: tuple[str, ...]
    seconds: float

    def report(self) -> dict:
        return {
            "free_parameters": list(self.free), "free_parameters_default": self.free_is_default,
            "calibration": self.calibration, "calibration_std": self.calibration_std,
            "triggs_parameters": self.fit.calibration, "cost": self.fit.cost, "prior_cost": self.fit.prior_cost,
            "iterations": self.fit.iterations, "converged": self.fit.converged, "stop_reason": self.fit.stop_reason,
            "chosen_start": self.chosen_start, "attempts": self.attempts,
            "angular_spread_deg": self.angular_spread_deg, "noise_variance_H": self.noise_variance,
            "weighting": self.weighting,
            "seconds": self.seconds,
        }


@dataclass(frozen=True)
class BundleStage:
    state: PlaneBundleState
    views: np.ndarray  # track-view index of each bundle view
    observations: Observations  # bundle observations (view: bundle view, point: plane point), COLMAP pixels
    free: tuple[str, ...]
    calibration_before: dict[str, float]
    calibration: dict[str, float]
    calibration_std: dict[str, float]
    distortion: dict[str, float]
    distortion_std: dict[str, float]
    rms_px_before: float
    rms_px: float
    median_px: float
    max_px: float
    iterations: int
    termination: str
    outliers_removed: int
    adjusted: bool
    seconds: float

    def report(self) -> dict:
        return {
            "adjusted": self.adjusted, "free_parameters": list(self.free),
            "calibration_before": self.calibration_before, "calibration_after": self.calibration,
            "calibration_std": self.calibration_std, "distortion": self.distortion,
            "distortion_std": self.distortion_std, "rms_px_before": self.rms_px_before, "rms_px": self.rms_px,
            "median_px": self.median_px, "max_px": self.max_px, "iterations": self.iterations,
            "termination": self.termination, "num_observations": len(self.observations),
            "outliers_removed": self.outliers_removed, "seconds": self.seconds,
        }


@dataclass(frozen=True)
class PlanarResult:
    scene: MetricScene
    homographies: HomographyStage
    autocalibration: AutocalibrationStage
    bundle: BundleStage
    report: dict = field(default_factory=dict)
