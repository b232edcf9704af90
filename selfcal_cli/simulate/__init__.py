"""Synthetic scenes with ground truth, and the COLMAP databases made from them.

Public names:

- ``general``: ``GeneralSceneOptions``, ``GeneralScene``, ``make_general_scene``
  (Hartley §11.2 scenes; pure numpy)
- ``database_writer``: ``write_simulated_database``, ``write_ground_truth``,
  ``VerificationOptions``, ``verify_pair``, ``write_new_database``
"""

from .general import GeneralScene, GeneralSceneOptions, make_general_scene

__all__ = ["GeneralScene", "GeneralSceneOptions", "make_general_scene"]
