"""selfcal's own project database: image ids in name order, and the calibrated camera.

COLMAP's extraction writes each image when its features are done, so on
several threads the image ids follow the threads' timing: two runs on the
same folder numbered 0000.jpg and 0001.jpg the other way round, COLMAP's
matcher (which orders a pair by id) then kept other matches for those pairs,
and the same ``--seed`` gave another calibration (entry-P10's principal point
2.8 and 7.2 px from the truth). :func:`number_images_by_name` renumbers
them, before matching, in (camera, name) order.

``PROJECT_DIR/database.db`` is written by selfcal's feature stage, never a
user's file, so it is updated here in place with sqlite3: the cameras of
the calibrated images get the calibrated model and parameters and
``prior_focal_length = 1``. COLMAP's mapper then starts from these
intrinsics (and keeps them with ``--Mapper.ba_refine_focal_length 0
--Mapper.ba_refine_principal_point 0 --Mapper.ba_refine_extra_params 0``).
The ``cameras`` table is the same in COLMAP 3.8 and 4.x.
"""

from __future__ import annotations

import sqlite3
from contextlib import closing
from pathlib import Path

import numpy as np

from ..io.database import CAMERA_MODEL_NAMES
from ..io.model import colmap_camera_params
from ..scene import Intrinsics

MODEL_IDS = {name: model_id for model_id, name in CAMERA_MODEL_NAMES.items()}


# The pose-prior columns of COLMAP 3.8's `images` table (src/base/database.cc).
COLMAP38_IMAGE_PRIOR_COLUMNS = ("prior_qw", "prior_qx", "prior_qy", "prior_qz", "prior_tx", "prior_ty", "prior_tz")


def add_colmap38_image_columns(path: Path) -> None:
    """Add COLMAP 3.8's (empty) ``images.prior_*`` columns to a database we created."""
    with closing(sqlite3.connect(str(path))) as conn:
        have = {row[1] for row in conn.execute("PRAGMA table_info(images)")}
        if not have:  # no images table: nothing 3.8 would read
            return
        with conn:
            for column in COLMAP38_IMAGE_PRIOR_COLUMNS:
                if column not in have:
                    conn.execute(f"ALTER TABLE images ADD COLUMN {column} REAL")


def write_calibrated_cameras(database_path: str | Path, camera_ids: list[int], intrinsics: Intrinsics) -> list[int]:
    """Set ``camera_ids`` in ``database_path`` to ``intrinsics`` with the prior-focal flag.

    Parameters
    ----------
    database_path : selfcal's project database (modified in place).
    camera_ids : database cameras of the calibrated images.
    intrinsics : a COLMAP model, or ``FULL_K`` (written as PINHOLE without its skew).

    Returns
    -------
    The camera ids that were updated.

    Raises
    ------
    ValueError
        A camera id is not in the database, or its size differs from ``intrinsics``.
    """
    model, params = colmap_camera_params(intrinsics)
    if model not in MODEL_IDS:
        raise ValueError(f"{model=} is not a COLMAP camera model ({', '.join(MODEL_IDS)}).")
    blob = np.ascontiguousarray(params, dtype=np.float64).tobytes()
    updated = []
    with closing(sqlite3.connect(database_path)) as conn, conn:
        for camera_id in sorted({int(c) for c in camera_ids}):
            row = conn.execute("SELECT width, height FROM cameras WHERE camera_id = ?", (camera_id,)).fetchone()
            if row is None:
                raise ValueError(f"camera {camera_id} is not in {database_path}.")
            if (int(row[0]), int(row[1])) != (int(intrinsics.width), int(intrinsics.height)):
                raise ValueError(f"camera {camera_id} is {row[0]}x{row[1]} but the calibration is for "
                                 f"{intrinsics.width}x{intrinsics.height}.")
            conn.execute("UPDATE cameras SET model = ?, params = ?, prior_focal_length = 1 WHERE camera_id = ?",
                         (MODEL_IDS[model], blob, camera_id))
            updated.append(camera_id)
    # pycolmap 4 wrote this database; with the 3.8 columns back, the Debian
    # COLMAP 3.8 mapper can carry on from it as well.
    add_colmap38_image_columns(Path(database_path))
    return updated


CAMERA_SENSOR = 0  # COLMAP's SensorType::CAMERA (frame_data.sensor_type, pose_priors.corr_sensor_type)


def _renumber(conn: sqlite3.Connection, table: str, column: str, mapping: dict[int, int], where: str = "") -> None:
    """``table.column``: old -> new ids, through ids above every id there is (no key meets another)."""
    (largest,) = conn.execute(f"SELECT MAX({column}) FROM {table}").fetchone()
    offset = max(largest or 0, max(mapping.values())) + 1
    conn.executemany(f"UPDATE {table} SET {column} = ? WHERE {column} = ?{where}",
                     [(new + offset, old) for old, new in mapping.items()])
    conn.executemany(f"UPDATE {table} SET {column} = ? WHERE {column} = ?{where}",
                     [(new, new + offset) for new in mapping.values()])


def number_images_by_name(database_path: str | Path) -> dict[int, int]:
    """Renumber the images of a freshly extracted project database 1..N in (camera id, name) order, with their
    keypoints, descriptors, frames and pose priors; the frames 1..F in the order of their first image.

    Returns
    -------
    The ids that changed, old -> new.

    Raises
    ------
    ValueError
        The database already holds matches (their pair ids would be wrong).
    """
    with closing(sqlite3.connect(str(database_path))) as conn:
        tables = {row[0] for row in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        for table in ("matches", "two_view_geometries"):
            if table in tables and conn.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]:
                raise ValueError(f"{database_path} already has {table}; images are renumbered before matching")
        rows = conn.execute("SELECT image_id FROM images ORDER BY camera_id, name").fetchall()
        images = {old: new for new, (old,) in enumerate(rows, start=1) if old != new}
        if not images:
            return {}
        with conn:
            for table in ("images", "keypoints", "descriptors"):
                if table in tables:
                    _renumber(conn, table, "image_id", images)
            if "frame_data" in tables:
                _renumber(conn, "frame_data", "data_id", images, f" AND sensor_type = {CAMERA_SENSOR}")
                first = conn.execute("SELECT frame_id FROM frame_data GROUP BY frame_id ORDER BY MIN(data_id)").fetchall()
                frames = {old: new for new, (old,) in enumerate(first, start=1) if old != new}
                if frames:
                    _renumber(conn, "frames", "frame_id", frames)
                    _renumber(conn, "frame_data", "frame_id", frames)
            if "pose_priors" in tables:
                _renumber(conn, "pose_priors", "corr_data_id", images, f" AND corr_sensor_type = {CAMERA_SENSOR}")
    return images
