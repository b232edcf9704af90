"""The small data types that stages hand to each other.

Views are indexed 0..V-1 inside a stage; ``image_ids`` maps them back to
the database. Points are indexed 0..N-1. One observation is one
(view, point, pixel) triple; ``keypoint`` remembers which database keypoint
it came from so that the written COLMAP model links back to the database.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Observations:
    """Flat, vectorised observations (M rows)."""

    view: np.ndarray  # (M,) int
    point: np.ndarray  # (M,) int
    x: np.ndarray  # (M,2) pixels, COLMAP convention
    keypoint: np.ndarray | None = None  # (M,) int, index of the keypoint in its image

    def __post_init__(self):
        m = len(self.view)
        if self.point.shape != (m,) or self.x.shape != (m, 2):
            raise ValueError(f"{self.view.shape=}, {self.point.shape=}, {self.x.shape=} but expected (M,), (M,), (M,2).")
        if self.keypoint is not None and self.keypoint.shape != (m,):
            raise ValueError(f"{self.keypoint.shape=} but expected ({m},).")

    def __len__(self) -> int:
        return len(self.view)

    def subset(self, mask: np.ndarray) -> "Observations":
        return Observations(
            self.view[mask], self.point[mask], self.x[mask], None if self.keypoint is None else self.keypoint[mask]
        )


@dataclass(frozen=True)
class Intrinsics:
    """One shared camera in a COLMAP model (``params`` in COLMAP's order).

    ``K`` (3,3) is the linear part, skew included; COLMAP models cannot hold
    skew, so ``K[0,1]`` may be non-zero only for ``model == "FULL_K"``, the
    internal five-parameter pinhole of Hartley's paper.
    """

    model: str
    width: int
    height: int
    params: np.ndarray

    @property
    def K(self) -> np.ndarray:
        from .metric.camera_models import K_from_intrinsics

        return K_from_intrinsics(self)


@dataclass(frozen=True)
class MetricScene:
    """A Euclidean reconstruction with one shared camera.

    R (V,3,3) and t (V,3) are cam_from_world; X (N,3) world points.
    """

    intrinsics: Intrinsics
    R: np.ndarray
    t: np.ndarray
    X: np.ndarray
    observations: Observations
    image_ids: np.ndarray  # (V,) database image ids
    image_names: list[str] = field(default_factory=list)
    colors: np.ndarray | None = None  # (N,3) uint8
