"""Features and matches of image folders: pycolmap SIFT into a COLMAP database, or OpenCV for planes.

Public names:

- ``extract_match``: ``run_features``, ``FeatureOptions``, ``FeatureResult``, ``ImageGroup``,
  ``list_image_files``, ``scan_images``, ``IMAGE_SUFFIXES``, ``MATCHERS``
- ``planar_images`` (OpenCV, imported from the module): ``sift_correspondences``,
  ``chessboard_correspondences``, ``read_images``, ``SiftMatchOptions``, ``ImageCorrespondences``
"""

from .extract_match import (IMAGE_SUFFIXES, MATCHERS, FeatureOptions, FeatureResult, ImageGroup, list_image_files,
                            run_features, scan_images)

__all__ = ["IMAGE_SUFFIXES", "MATCHERS", "FeatureOptions", "FeatureResult", "ImageGroup", "list_image_files",
           "run_features", "scan_images"]
