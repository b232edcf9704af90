"""Projective reconstruction (Hartley §6, §10 step 1) in normalised image coordinates.

Modules and public names: ``two_view`` (``ransac_options``, the one ``pycolmap.RANSACOptions``
builder; ``canonical_cameras``, ``transfer_error``), ``initial_pair`` (``pair_statistics``,
``is_rotation_like``), ``triangulation`` (``triangulate_dlt``, ``dlt_normal_matrices``,
``reprojection_errors``, ``signed_depths``), ``resection`` (``resection_dlt``, ``resection_ransac``),
``signs`` (``fix_signs``), ``bundle`` (``run_projective_bundle_adjustment``, ``ProjectiveBAOptions``),
``reconstruction`` (``run_projective_reconstruction``, ``ProjectiveOptions``). Import from the module;
this file imports nothing.
"""
