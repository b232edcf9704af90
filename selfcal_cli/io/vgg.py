"""Oxford VGG multi-view tracks -> a new COLMAP database.

Format (VGG multi-view data, e.g. the Model House, README-2D):

- ``<name>.corners``: one corner per line, ``x y`` in pixels with the centre
  of the top-left pixel at (0, 0);
- ``<name>.nview-corners``: one line per 3-D point, one column per view
  (views in the sorted order of the corner files): the corner index in
  that view, or ``*`` where the point is not seen (``-1`` is accepted too).

Pixel convention changes here, once: COLMAP keypoint = VGG corner + 0.5.

The database gets one shared camera with a nominal focal length (COLMAP's
guess 1.2 max(w, h), centred principal point, no prior), the keypoints, and
for every pair of views the matches that the tracks imply, as raw matches
and as a verified two-view geometry whose inliers are all the track
matches (config UNCALIBRATED; F from pycolmap's RANSAC on them). Pairs with
fewer than ``min_pair_matches`` (default 8, the 8-point minimum) get raw
matches and a DEGENERATE geometry without inliers, as COLMAP would leave them.
"""

from __future__ import annotations

import glob
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError

VGG_TO_COLMAP = 0.5  # x_colmap = x_vgg + 0.5
NOT_SEEN = -1


@dataclass(frozen=True)
class VggTracks:
    """Corners of V views (COLMAP pixels) and the (T,V) track table (-1 = not seen)."""

    corner_files: list[Path]
    corners: list[np.ndarray]  # (K_v,2) COLMAP convention
    tracks: np.ndarray  # (T,V) int, corner index or -1

    @property
    def num_views(self) -> int:
        return len(self.corners)


def corner_files_from_glob(pattern: str) -> list[Path]:
    """Corner files matching ``pattern``, sorted (the column order of the tracks file)."""
    files = sorted(Path(p) for p in glob.glob(str(pattern)) if Path(p).is_file())
    if not files:
        raise InputError(f"no corner files match {pattern} (e.g. --corners-glob 'DIR/house.*.corners')")
    return files


def read_corners(path: Path) -> np.ndarray:
    """``x y`` lines of a VGG ``.corners`` file as COLMAP pixels (N,2)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"corner file not found: {path}")
    rows = []
    with open(path, encoding="ascii", errors="replace") as fh:
        for number, line in enumerate(fh, start=1):
            fields = line.split()
            if not fields:
                continue
            try:
                if len(fields) < 2:
                    raise ValueError
                x, y = float(fields[0]), float(fields[1])
                if not (np.isfinite(x) and np.isfinite(y)):
                    raise ValueError
            except ValueError:
                raise InputError(f"{path}:{number}: expected 'x y' pixel coordinates, got {line.strip()[:60]!r}") from None
            rows.append((x, y))
    return np.array(rows, dtype=float).reshape(-1, 2) + VGG_TO_COLMAP


def read_tracks(path: Path, corner_counts: list[int]) -> np.ndarray:
    """The ``nview-corners`` table (T,V); ``*`` or -1 become -1."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"tracks file not found: {path}")
    V = len(corner_counts)
    tracks = []
    with open(path, encoding="ascii", errors="replace") as fh:
        for number, line in enumerate(fh, start=1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) != V:
                raise InputError(f"{path}:{number}: {len(fields)} columns but {V} corner files; "
                                 "give one corner file per view (--corners-glob)")
            row = []
            for v, field in enumerate(fields):
                try:
                    index = NOT_SEEN if field == "*" else int(field)
                except ValueError:
                    raise InputError(f"{path}:{number}: {field!r} is neither a corner index nor '*'") from None
                if index < NOT_SEEN or index >= corner_counts[v]:
                    raise InputError(f"{path}:{number}: corner {index} of view {v} is outside its "
                                     f"{corner_counts[v]} corners")
                row.append(index)
            tracks.append(row)
    if not tracks:
        raise InputError(f"{path} holds no tracks")
    return np.array(tracks, dtype=np.int64)


def read_vgg_tracks(corner_files: list[Path], tracks_path: Path) -> VggTracks:
    """Read the corner files (one per view, in track-column order) and the tracks file."""
    corners = [read_corners(p) for p in corner_files]
    tracks = read_tracks(tracks_path, [len(c) for c in corners])
    return VggTracks([Path(p) for p in corner_files], corners, tracks)


def track_pair_matches(tracks: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
    """Matches (M,2) of corner indices for every pair of views i < k that share tracks."""
    V = tracks.shape[1]
    pairs = {}
    for i in range(V):
        for k in range(i + 1, V):
            both = (tracks[:, i] >= 0) & (tracks[:, k] >= 0)
            if both.any():
                pairs[(i, k)] = np.column_stack([tracks[both, i], tracks[both, k]])
    return pairs


def image_name(corner_file: Path, image_ext: str) -> str:
    """``house.000.corners`` -> ``house.000.pgm`` (with image_ext ``.pgm``)."""
    name = Path(corner_file).name
    stem = name[: -len(".corners")] if name.endswith(".corners") else Path(name).stem
    return stem + image_ext


@dataclass(frozen=True)
class ImportSummary:
    """What :func:`import_vgg_tracks` wrote."""

    num_images: int
    num_tracks: int
    num_keypoints: int
    num_pairs: int
    num_pairs_verified: int
    num_matches: int
    num_f_inliers: int  # track matches within the RANSAC F's max error (all are stored as inliers)
    num_keypoints_outside: int  # keypoints outside [0, width] x [0, height]
    image_names: list[str]
    image_ids: list[int]


def import_vgg_tracks(
    data: VggTracks,
    database_path: Path,
    *,
    width: int,
    height: int,
    camera_model: str = "SIMPLE_PINHOLE",
    image_ext: str = ".pgm",
    min_pair_matches: int = 8,
    seed: int = 0,
) -> ImportSummary:
    """Write the NEW COLMAP database ``database_path`` from VGG tracks (module docstring)."""
    from ..simulate.database_writer import (
        PairMatches,
        VerificationOptions,
        VerifiedPair,
        default_camera,
        write_new_database,
    )
    import pycolmap

    if camera_model not in ("SIMPLE_PINHOLE", "PINHOLE"):
        raise InputError(f"--camera-model must be SIMPLE_PINHOLE or PINHOLE, not {camera_model}")
    if width < 1 or height < 1:
        raise InputError(f"--width and --height must be positive (got {width}x{height})")
    options = VerificationOptions()
    rng = np.random.default_rng(seed)
    pairs, num_f_inliers = [], 0
    for (i, k), matches in track_pair_matches(data.tracks).items():
        if len(matches) < min_pair_matches:
            pairs.append(PairMatches(i, k, matches, VerifiedPair("DEGENERATE", None, None, np.zeros(len(matches), bool))))
            continue
        ransac = pycolmap.RANSACOptions()
        ransac.max_error = options.max_error_px
        ransac.confidence = options.confidence
        ransac.random_seed = int(rng.integers(0, 2**31 - 1))
        result = pycolmap.estimate_fundamental_matrix(data.corners[i][matches[:, 0]], data.corners[k][matches[:, 1]], ransac)
        F = None if result is None else np.asarray(result["F"], float)
        num_f_inliers += 0 if result is None else int(result["num_inliers"])
        config = "UNCALIBRATED" if F is not None else "DEGENERATE"
        pairs.append(PairMatches(i, k, matches, VerifiedPair(config, F, None, np.full(len(matches), F is not None))))
    names = [image_name(p, image_ext) for p in data.corner_files]
    if len(set(names)) != len(names):
        raise InputError("two corner files give the same image name; rename them or change --image-ext")
    image_ids = write_new_database(database_path, default_camera(width, height, camera_model), names, data.corners, pairs)
    all_corners = np.concatenate(data.corners) if data.corners else np.zeros((0, 2))
    outside = (all_corners < 0).any(axis=1) | (all_corners[:, 0] > width) | (all_corners[:, 1] > height)
    verified = [p for p in pairs if p.verified.config == "UNCALIBRATED"]
    return ImportSummary(
        num_images=data.num_views,
        num_tracks=len(data.tracks),
        num_keypoints=len(all_corners),
        num_pairs=len(pairs),
        num_pairs_verified=len(verified),
        num_matches=int(sum(len(p.matches) for p in pairs)),
        num_f_inliers=num_f_inliers,
        num_keypoints_outside=int(outside.sum()),
        image_names=names,
        image_ids=image_ids,
    )
