"""Metric stages: the upgrade from projective to Euclidean (Hartley §7–§8) and the final metric BA (§5, §10 step 5).

Public names of ``camera_models``: ``MODELS``, ``params_names``, ``K_from_intrinsics``,
``intrinsics_from_K``, ``project_normalized``, ``project_normalized_jacobians``.
Public names of ``bundle``: ``MetricBAOptions``, ``MetricBAResult``, ``run_metric_bundle_adjustment``,
``metric_residuals``. The other modules of the package state their own names; import from the
module (``from selfcal_cli.metric.bundle import ...``), this file imports nothing so that the
modules stay independent.
"""
