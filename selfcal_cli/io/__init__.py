"""I/O at the edges: COLMAP database and model, PLY, JSON reports, VGG tracks, Zhang's corners.

Public names (imported lazily, so that reading a database does not load
pycolmap or OpenCV):

- ``database``: ``read_database``, ``DatabaseContents`` (read-only, COLMAP 3.8 and 4.x)
- ``model``: ``write_model``, ``read_model``, ``build_reconstruction``
- ``ply``: ``write_ply``, ``read_ply``, ``sample_colors``
- ``images``: ``read_images`` (OpenCV on threads, in order), ``image_damage`` (a truncated or damaged JPEG/PNG)
- ``report``: ``write_report``, ``to_jsonable``, ``read_json``
- ``output``: ``staged_output_dir``, ``staged_output_file``, ``check_output_available``, ``check_writable_folder``,
  ``remove_stale_staging`` (staging folders of killed runs)
- ``vgg``: ``read_vgg_tracks``, ``corner_files_from_glob``
- ``zhang``: ``read_zhang_views``
- ``project_db``: ``write_calibrated_cameras`` (selfcal's own project database)
- ``database_subset``: ``write_subset_database``, ``copy_database`` (new files only)
"""

from __future__ import annotations

import importlib

_PUBLIC = {
    "read_database": "database",
    "DatabaseContents": "database",
    "write_model": "model",
    "read_model": "model",
    "build_reconstruction": "model",
    "write_ply": "ply",
    "read_ply": "ply",
    "sample_colors": "ply",
    "read_images": "images",
    "image_damage": "images",
    "write_report": "report",
    "to_jsonable": "report",
    "read_json": "report",
    "staged_output_dir": "output",
    "staged_output_file": "output",
    "check_output_available": "output",
    "check_writable_folder": "output",
    "remove_stale_staging": "output",
    "read_vgg_tracks": "vgg",
    "corner_files_from_glob": "vgg",
    "read_zhang_views": "zhang",
    "write_calibrated_cameras": "project_db",
    "write_subset_database": "database_subset",
    "copy_database": "database_subset",
}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    if name in _PUBLIC:
        return getattr(importlib.import_module(f".{_PUBLIC[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
