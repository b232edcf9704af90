"""Inputs of the planar stage: views of one camera and their correspondences.

Every source (a COLMAP database, an image folder, known correspondences
such as Zhang's corner files) becomes a :class:`PlanarInput`: an in-memory
:class:`~selfcal_cli.io.database.DatabaseContents` (cameras, images,
keypoints in COLMAP pixels, verified matches) plus the nominal calibration
used to standardise the pixels (§5). A user's database is read read-only
through :func:`selfcal_cli.io.database.read_database`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, NotEnoughViewsError
from ..io.database import CameraRecord, DatabaseContents, ImageRecord, TwoViewGeometryRecord, read_database
from .homographies import Standardisation

# COLMAP's feature extractor guesses f = 1.2 max(w, h) without EXIF.
DEFAULT_FOCAL_FACTOR = 1.2


@dataclass(frozen=True)
class PlanarInput:
    """Views of the plane taken with one camera.

    ``contents`` holds them as a COLMAP database would; ``standardisation``
    the nominal calibration (focal, image centre); ``colors`` maps an image
    id to the RGB (K,3) of its keypoints (None when no images were read);
    ``linked_database`` is true when ``contents`` is a database on disk whose
    keypoint indices the output model should keep.
    """

    contents: DatabaseContents
    standardisation: Standardisation
    width: int
    height: int
    source: str
    linked_database: bool
    colors: dict[int, np.ndarray] | None = None
    warnings: tuple[str, ...] = field(default_factory=tuple)


def nominal_focal_of(camera: CameraRecord) -> float:
    """The camera's focal parameter (COLMAP's guess or prior), or 1.2 max(w, h)."""
    if len(camera.params) and camera.params[0] > 0:
        return float(camera.params[0])
    return DEFAULT_FOCAL_FACTOR * max(camera.width, camera.height)


def _single_camera(contents: DatabaseContents, where: str) -> CameraRecord:
    used = sorted({img.camera_id for img in contents.images.values()})
    if not used:
        raise NotEnoughViewsError(f"{where} has no images; run COLMAP's feature_extractor first")
    sizes = {(contents.cameras[c].width, contents.cameras[c].height) for c in used if c in contents.cameras}
    if len(sizes) != 1:
        raise InputError(
            f"{where} has images of {len(sizes)} sizes {sorted(sizes)}; planar autocalibration assumes one camera "
            "with constant intrinsics (Triggs §1)"
        )
    return contents.cameras[used[0]]


def input_from_database(path: str | Path, *, nominal_focal: float | None = None) -> PlanarInput:
    """Read a COLMAP database (never modified) as a :class:`PlanarInput`.

    Raises
    ------
    InputError, DatabaseError
        Missing file, not a COLMAP database, images of several sizes.
    NotEnoughViewsError
        No images or no verified pairs.
    """
    contents = read_database(path)
    camera = _single_camera(contents, str(path))
    warnings = []
    if len({img.camera_id for img in contents.images.values()}) > 1:
        warnings.append("the images have several database cameras of one size; they are treated as one camera")
    if contents.num_verified_pairs == 0:
        raise NotEnoughViewsError(
            f"{path} has no verified image pairs; run a COLMAP matcher (e.g. exhaustive_matcher) first"
        )
    f = nominal_focal or nominal_focal_of(camera)
    std = Standardisation(float(f), camera.width / 2.0, camera.height / 2.0)
    return PlanarInput(contents=contents, standardisation=std, width=camera.width, height=camera.height,
                       source="database", linked_database=True, warnings=tuple(warnings))


def contents_from_correspondences(
    keypoints: list[np.ndarray], names: list[str], width: int, height: int, *,
    pairs: list[tuple[int, int, np.ndarray]] | None = None, focal: float | None = None,
) -> DatabaseContents:
    """In-memory database of views with keypoints (K_v,2) in COLMAP pixels.

    ``pairs`` are (view1, view2, matches (M,2) keypoint indices); by default
    every view is matched to every other by keypoint index (the same row is
    the same plane point, as in Zhang's ``dataN.txt`` or chessboard corners).
    """
    if len(keypoints) != len(names):
        raise ValueError(f"{len(keypoints)=} but expected {len(names)} (one array per name).")
    f = focal or DEFAULT_FOCAL_FACTOR * max(width, height)
    camera = CameraRecord(1, "SIMPLE_PINHOLE", int(width), int(height), np.array([f, width / 2.0, height / 2.0]), False)
    images = {v + 1: ImageRecord(v + 1, name, 1) for v, name in enumerate(names)}
    kps = {v + 1: np.asarray(k, float).reshape(-1, 2) for v, k in enumerate(keypoints)}
    if pairs is None:
        pairs = []
        for i in range(len(keypoints)):
            for j in range(i + 1, len(keypoints)):
                n = min(len(kps[i + 1]), len(kps[j + 1]))
                idx = np.arange(n)
                pairs.append((i, j, np.column_stack([idx, idx])))
    geometries = [
        TwoViewGeometryRecord(image_id1=i + 1, image_id2=j + 1, matches=np.asarray(m, np.int64).reshape(-1, 2),
                              config="PLANAR", F=None, H=None)
        for i, j, m in pairs
    ]
    return DatabaseContents(path=Path("<memory>"), cameras={1: camera}, images=images, keypoints=kps,
                            two_view_geometries=geometries)


def input_from_correspondences(
    keypoints: list[np.ndarray], width: int, height: int, *, names: list[str] | None = None,
    nominal_focal: float | None = None, pairs: list[tuple[int, int, np.ndarray]] | None = None,
    source: str = "correspondences", colors: dict[int, np.ndarray] | None = None, warnings: tuple[str, ...] = (),
) -> PlanarInput:
    """A :class:`PlanarInput` from per-view keypoints (COLMAP pixels) and matches.

    Without ``pairs``, row k of every view is the same plane point.
    """
    names = names or [f"view_{v:03d}" for v in range(len(keypoints))]
    contents = contents_from_correspondences(keypoints, names, width, height, pairs=pairs, focal=nominal_focal)
    f = float(contents.cameras[1].params[0])
    return PlanarInput(contents=contents, standardisation=Standardisation(f, width / 2.0, height / 2.0),
                       width=int(width), height=int(height), source=source, linked_database=False,
                       colors=colors, warnings=tuple(warnings))


def read_zhang_views(folder: str | Path) -> tuple[list[np.ndarray], np.ndarray]:
    """Zhang's ``data1..5.txt`` (image corners, OpenCV convention -> +0.5) and ``Model.txt``.

    Returns the per-view corners (256,2) in COLMAP pixels and the model
    plane points (256,2) (for comparisons only; autocalibration does not use them).
    """
    folder = Path(folder)
    files = sorted(folder.glob("data*.txt"), key=lambda p: int("".join(ch for ch in p.stem if ch.isdigit()) or 0))
    if not files:
        raise InputError(f"no dataN.txt corner files in {folder}")
    views = [np.loadtxt(f).reshape(-1, 2) + 0.5 for f in files]
    model = np.loadtxt(folder / "Model.txt").reshape(-1, 2) if (folder / "Model.txt").is_file() else np.zeros((0, 2))
    return views, model
