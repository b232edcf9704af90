"""Features and matches of an image folder with pycolmap (SIFT on the CPU).

Public names:

- ``extract_match``: ``run_features``, ``FeatureOptions``, ``FeatureResult``, ``ImageGroup``,
  ``list_image_files``, ``scan_images``, ``IMAGE_SUFFIXES``, ``MATCHERS``
"""

from .extract_match import (IMAGE_SUFFIXES, MATCHERS, FeatureOptions, FeatureResult, ImageGroup, list_image_files,
                            run_features, scan_images)

__all__ = ["IMAGE_SUFFIXES", "MATCHERS", "FeatureOptions", "FeatureResult", "ImageGroup", "list_image_files",
           "run_features", "scan_images"]
