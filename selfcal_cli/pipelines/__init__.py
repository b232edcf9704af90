"""The orchestration layer: every command's stages, their reports and their outputs.

- ``euclidean`` (package): Hartley's pipeline in the paper's order (``run_euclidean``,
  ``run_euclidean_project``)
- ``planar`` (package): Triggs' pipeline (``run_planar``, ``run_planar_project``, ``PlanarInput``)
- ``run``: ``selfcal run``, an image folder to a COLMAP project (``run_project``)
- ``scene_type``: planar or general, from the image pairs (``run_scene_type``)
- ``import_tracks``: ``selfcal import-tracks`` (``import_vgg_tracks``)
- ``camera_group``: the one camera-group policy (``choose_camera_group``, ``subset_database``)
- ``stages``: ``StageResult``, the base of every stage's frozen result
- ``report``: the report contract (``CONTRACT_KEYS``, docs/report.md)
- ``outputs``: writing the models, point cloud and report (``write_outputs``)
- ``degeneracy``: the single-axis rotation test (Hartley §11.3)
- ``view_selection``: the calibration views (``select_calibration_views``)
- ``subset_mapping``: ``--calibration-views`` / ``--mapper`` (``ScaleOptions``, ``plan_scale``)
- ``mapping``: COLMAP's mappers with the calibration fixed (``run_colmap_mapper``, ``write_mapped_outputs``)
- ``intrinsics_refinement``: the camera refined over all mapped images (``refine_intrinsics``)
- ``mapped_euclidean``: ``selfcal euclidean --calibration-views N --mapper M`` (``run_euclidean_database``)

Import from the module; this file imports nothing, so that ``selfcal --help`` stays fast.
"""
