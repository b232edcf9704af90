"""Comparison of reconstructions with ground truth.

Public names (``metrics``): ``evaluate_reconstruction``, ``k_errors``,
``associate_points``, ``rotation_angles_deg``, ``validate_ground_truth``.
"""

from .metrics import associate_points, evaluate_reconstruction, k_errors, rotation_angles_deg, validate_ground_truth

__all__ = ["associate_points", "evaluate_reconstruction", "k_errors", "rotation_angles_deg", "validate_ground_truth"]
