"""``run_project``: an image folder to a calibrated COLMAP project.

Stages: features and matches (pycolmap, CPU) into ``PROJECT_DIR/database.db``
-> scene type (planar or general, from the pairs' evidence) -> the
calibration views (all, or N of them: :mod:`.subset_mapping`) -> Hartley's
pipeline (:func:`selfcal_cli.pipelines.euclidean.run_euclidean`) or Triggs'
(:func:`selfcal_cli.pipelines.planar.run_planar`) on them -> the database's
camera set to the calibration (prior-focal flag on) -> the models: selfcal's
own, or COLMAP's incremental or global mapper of every image with the
calibration fixed (:mod:`.mapping`) -> the project: ``sparse/0``,
``points.ply`` coloured from the images, ``report.json``, ``report.html`` and
``preview.png``.

The whole project is written into a temporary folder beside PROJECT_DIR
and renamed at the end, so a failed run leaves nothing behind and an
existing project is replaced only by a complete one. The image folder is
only read.
"""

from __future__ import annotations

import copy
import logging
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import Degeneracy, DegenerateConfigurationError, InputError, NotEnoughViewsError
from ..features.extract_match import FeatureOptions, FeatureResult, list_image_files, run_features
from ..io.database import DatabaseContents, read_database
from ..io.output import check_output_available, staged_output_dir
from ..metric.priors import CalibrationPriors
from ..parallel import Background, resolve_workers
from ..scene import MetricScene
from .camera_group import CameraGroup, choose_camera_group
from .euclidean.options import SUPPORTED_CAMERA_MODELS
from .outputs import REPORT_NAME, WrittenModels, finish_report, write_model_outputs
from .report import CONTRACT_KEYS
from .stages import Reported
from .scene_type import SceneTypeDecision, SceneTypeOptions, run_scene_type
from .subset_mapping import (ScaleOptions, ScalePlan, calibration_database, calibration_views_report,
                             check_scale_options, mapped_report, mapper_report, peak_rss_mb, plan_scale,
                             run_view_selection, subset_warnings)
from .view_selection import ViewSelection
from ..progress import Progress

logger = logging.getLogger("selfcal")


@dataclass(frozen=True, kw_only=True)
class RunOptions:
    features: FeatureOptions = field(default_factory=FeatureOptions)
    scene: SceneTypeOptions = field(default_factory=SceneTypeOptions)
    camera_model: str = "auto"  # auto: PINHOLE for general scenes, the planar pipeline's choice for planes
    priors: CalibrationPriors = field(default_factory=CalibrationPriors)  # of Hartley's pipeline (metric/priors.py)
    scale: ScaleOptions = field(default_factory=ScaleOptions)  # --calibration-views, --mapper (subset_mapping.py)
    preview: bool = True
    preview_size: tuple[int, int] = (960, 720)
    preview_timeout_s: float = 120.0
    text: bool = False  # write sparse/0 as text
    overwrite: bool = False
    seed: int | None = None  # recorded in the report (the rng itself is passed to run_project)


@dataclass(frozen=True)
class ProjectOutcome:
    project_dir: Path
    scene: MetricScene
    report: dict
    written: WrittenModels | None = None


def _check_paths(image_dir: Path, project_dir: Path, overwrite: bool) -> None:
    images, project = image_dir.resolve(), project_dir.resolve()
    if project == images or project in images.parents:
        raise InputError(f"the project folder {project_dir} holds the image folder {image_dir}; "
                         "give a project folder outside it (the images are never modified)")
    check_output_available(project_dir, overwrite=overwrite)


def calibrate_planar(database_path: Path, contents: DatabaseContents, options: RunOptions, *,
                     rng: np.random.Generator, progress: Progress | None) -> tuple[MetricScene, dict]:
    """Triggs' pipeline on the project database, then the relief test: (scene, its report)."""
    from .planar import PlanarOptions, input_from_contents, run_planar
    from .relief import ReliefOptions, refine_relief

    result = run_planar(input_from_contents(contents), PlanarOptions(camera_model=options.camera_model), rng=rng)
    # A scene called planar by its pairs may stand off its plane by more than the noise (a facade from afar).
    models = None if options.camera_model == "auto" else (options.camera_model,)
    return refine_relief(result, contents, ReliefOptions(models=models, workers=options.features.num_threads),
                         rng=rng)


def calibrate_general(database_path: Path, contents: DatabaseContents, options: RunOptions, *,
                      rng: np.random.Generator, progress: Progress | None) -> tuple[MetricScene, dict]:
    """Hartley's pipeline on the project database: (scene, its report)."""
    from .euclidean import EuclideanOptions, run_euclidean

    model = options.camera_model  # "auto": Hartley's pipeline cross-validates the COLMAP models
    euclidean = EuclideanOptions(camera_model=model, priors=options.priors, workers=options.features.num_threads)
    outcome = run_euclidean(database_path, euclidean, rng=rng, progress=progress)
    return outcome.scene, outcome.report


# The pipeline of each scene type. Both calibrate the camera group of :func:`~.camera_group.choose_camera_group`,
# as the scene-type decision did. Looked up at each call, so that a test may put another pipeline in.
PIPELINES: dict[str, Callable[..., tuple[MetricScene, dict]]] = {"planar": calibrate_planar,
                                                                  "general": calibrate_general}


class _Superseded(Exception):
    """The scene-type decision came back other than "general" while Hartley's pipeline ran beside it."""


class _Attempt:
    """Hartley's pipeline run beside the decision on its own copy of the generator: its value, or the exception
    it raised (raised again by :meth:`get`, only if asked for), or ``superseded`` when the decision stopped it.

    Any exception, not only selfcal's: Hartley's pipeline now also runs on scenes that the decision then calls
    planar, where it never ran before, and whatever it meets there must not stop Triggs' pipeline. The copy keeps
    the caller's generator where the serial program has it when the decision is not "general" (Triggs' pipeline
    then draws what it draws on one core), however far Hartley's got; :meth:`get` moves it on as if that
    pipeline had run in the caller."""

    def __init__(self, fn: Callable[[np.random.Generator], tuple], rng: np.random.Generator):
        self._rng, self._own = rng, copy.deepcopy(rng)
        self.value, self.error, self.superseded = None, None, False
        try:
            self.value = fn(self._own)
        except _Superseded:
            self.superseded = True
        except Exception as exc:  # kept, and raised at get() only if the general result is used
            self.error = exc

    def get(self) -> tuple:
        self._rng.bit_generator.state = self._own.bit_generator.state
        if self.error is not None:
            raise self.error
        return self.value


def _stopped_by_decision(job: Background, progress: Progress | None) -> Progress:
    """``progress`` for Hartley's pipeline beside the decision: it stops that pipeline (:class:`_Superseded`)
    at its next call once the decision says "planar" or "rotation". On a facade seen from afar the pipeline
    does not meet its own planar test soon: entry-P10 at a quarter of its size went through three attempts
    (about 50 s) before Triggs' pipeline could start, its decision ready after one second."""
    def watched(stage: str, done: int, total: int) -> None:
        if job.done() and job.result().scene != "general":
            raise _Superseded(job.result().reason)
        if progress:
            progress(stage, done, total)
    return watched


def _calibrate_with_fallback(decision: SceneTypeDecision, database_path: Path, contents: DatabaseContents,
                             options: RunOptions, *, rng: np.random.Generator, progress: Progress | None,
                             general: _Attempt | None = None) -> tuple[str, MetricScene, dict, tuple[str, ...]]:
    """Run the decided pipeline; when the decision came from the evidence and the pipeline finds the
    scene degenerate for it (a plane for Hartley, no plane for Triggs), run the other one, with a warning that
    says so. ``general``: Hartley's pipeline already run on these views (beside the decision), used instead of
    running it again. Returns (pipeline used, scene, its report, warnings)."""
    def calibrate(kind: str) -> tuple[MetricScene, dict]:
        if kind == "general" and general is not None and not general.superseded:
            return general.get()
        return PIPELINES[kind](database_path, contents, options, rng=rng, progress=progress)

    first = decision.scene
    try:
        return (first, *calibrate(first), ())
    except DegenerateConfigurationError as exc:
        if decision.source == "override":
            raise
        other = "general" if first == "planar" else "planar"
        if first == "general" and exc.reason is not Degeneracy.PLANAR:
            raise
        message = f"the {first} pipeline found the scene degenerate ({exc}); used the {other} pipeline instead"
        logger.info(message)
        return (other, *calibrate(other), (message,))


def _stage_seconds(report: dict) -> dict:
    return {name: stage.get("seconds") for name, stage in report.get("stages", {}).items() if isinstance(stage, dict)}


def _features(image_dir: Path, database_path: Path, options: RunOptions, *, rng: np.random.Generator,
              progress: Progress | None) -> tuple[FeatureResult, DatabaseContents, CameraGroup]:
    """SIFT features and verified matches into ``database_path``; the database read back and its camera group."""
    features = run_features(image_dir, database_path, options.features, rng=rng, progress=progress)
    contents = read_database(database_path)
    contents.path = image_dir  # what messages name: the database is a staging file until the project is complete
    if contents.num_verified_pairs == 0:
        raise NotEnoughViewsError(
            f"no two images of {image_dir} matched ({features.num_images} images, {features.num_keypoints} SIFT "
            f"features, {features.num_pairs_matched} pairs with raw matches, none verified); the images must "
            "overlap")
    return features, contents, choose_camera_group(contents)


@dataclass(frozen=True)
class _Calibrated:
    """The calibration of the chosen views: pipeline used, its scene and report, the views, the seconds, and
    the warning when the other pipeline had to be used."""

    used: str
    scene: MetricScene
    inner: dict
    selection: ViewSelection
    plan: ScalePlan
    seconds: float
    warnings: tuple[str, ...] = ()


def _scene_type_task(contents: DatabaseContents, options: SceneTypeOptions, seed: int, image_ids: list[int],
                     workers: int) -> SceneTypeDecision:
    return run_scene_type(contents, options, rng=np.random.default_rng(seed), image_ids=image_ids, workers=workers)


def _scene_type_beside(*args) -> SceneTypeDecision:
    """:func:`_scene_type_task` in its forked process, at a lower priority than the calibration beside it.

    Its result is asked for once Hartley's pipeline is done (or stops at its planar test), so it is not on the
    critical path; at the same priority it took half a core from the tested pairs' two workers (COLMAP's mapper
    does not pay for the decision at all)."""
    os.nice(10)
    return _scene_type_task(*args)


def _decided(job: Background) -> SceneTypeDecision:
    decision = job.result()
    logger.info("scene type: %s (%s)", decision.scene, decision.reason)
    if decision.scene == "rotation":
        raise DegenerateConfigurationError(f"pure rotation: {decision.reason}", reason=Degeneracy.PURE_ROTATION)
    return decision


def _calibrate_views(plan: ScalePlan, selection: ViewSelection, database_path: Path, contents: DatabaseContents,
                     options: RunOptions, *, rng: np.random.Generator,
                     progress: Progress | None) -> tuple[SceneTypeDecision, _Calibrated]:
    """The scene type of the calibration views ``selection`` (the pairs among them) and its pipeline on them.

    On more than one core the decision is made in a forked process while Hartley's pipeline already runs on
    the views here (most scenes are general): its result is kept when the decision is "general"; otherwise
    it is stopped at its next progress call after the decision (:func:`_stopped_by_decision`) and the decided
    pipeline runs. Both draw from their own generator, so one core or two give the same calibration.
    """
    seed = int(rng.integers(0, 2**31 - 1))
    ids, workers = list(selection.image_ids), options.features.num_threads
    beside = resolve_workers(workers, 2) > 1 and options.scene.override != "planar"
    # Beside Hartley's pipeline the decision fits its pairs in its one process; alone, on every core (at result()).
    job = Background(_scene_type_beside if beside else _scene_type_task, contents, options.scene, seed, ids,
                     1 if beside else workers, workers=workers if beside else 1)
    t0 = time.perf_counter()
    with calibration_database(database_path, contents, selection) as (path, subset):
        try:
            general = None
            if beside:
                general = _Attempt(lambda own: PIPELINES["general"](path, subset, options, rng=own,
                                                                    progress=_stopped_by_decision(job, progress)),
                                   rng)
            decision = _decided(job)
        finally:
            job.cancel()
        used, scene, inner, warnings = _calibrate_with_fallback(decision, path, subset, options, rng=rng,
                                                                progress=progress, general=general)
    return decision, _Calibrated(used, scene, inner, selection, plan, time.perf_counter() - t0, warnings)


def _models(cal: _Calibrated, tmp: Path, image_dir: Path, contents: DatabaseContents, group: CameraGroup,
            options: RunOptions, *, rng: np.random.Generator, progress: Progress | None):
    """The calibration into the project database, then the models: ``(written, updated cameras, mapping stage)``."""
    from ..io.project_db import write_calibrated_cameras
    from .mapping import run_colmap_mapper, write_mapped_outputs

    database_path = tmp / "database.db"
    cameras = {contents.images[int(i)].camera_id for i in cal.scene.image_ids}
    if cal.plan.mapper == "selfcal":
        updated = write_calibrated_cameras(database_path, sorted(cameras), cal.scene.intrinsics)
        # One model per group of views (sparse/0 the largest); the point cloud and preview are sparse/0's.
        return write_model_outputs(tmp, cal.scene, database=contents, text=options.text, image_path=image_dir), \
            updated, None
    updated = write_calibrated_cameras(database_path, sorted(cameras | set(group.camera_ids)), cal.scene.intrinsics)
    mapping_options = replace(options.scale.mapping, num_threads=options.features.num_threads,
                              colmap_log=options.features.colmap_log)
    mapping = run_colmap_mapper(cal.plan.mapper, database_path, [contents.images[i].name for i in group.image_ids],
                                mapping_options, rng=rng, progress=progress, seed=cal.scene, seed_database=contents)
    if mapping.refinement is not None and mapping.refinement.refined:  # the database holds the written camera
        updated = write_calibrated_cameras(database_path, sorted(cameras | set(group.camera_ids)),
                                           mapping.scenes[0].intrinsics)
    return write_mapped_outputs(tmp, mapping, database=contents, text=options.text, image_path=image_dir), updated, \
        mapping


def _mapper_figures(cal: _Calibrated, mapping, written: WrittenModels) -> dict:
    """``report["mapper"]`` of selfcal's own models (``mapping`` None) or of COLMAP's mapper's."""
    registered = len({int(i) for s in written.scenes for i in s.image_ids})
    if mapping is None:
        return mapper_report("selfcal", num_images=len(cal.selection.image_ids), num_registered_images=registered)
    return mapper_report(cal.plan.mapper, num_images=mapping.num_images, num_registered_images=registered,
                         seconds=mapping.seconds, intrinsics=mapping.intrinsics)


def _preview(scene0: MetricScene, tmp: Path, options: RunOptions):
    """``preview.png`` of sparse/0 (a failure is its ``warning``), or None with ``options.preview`` off."""
    from ..render.preview import render_preview

    if not options.preview:
        return None
    return render_preview(scene0.X, scene0.colors, scene0.R, scene0.t, scene0.intrinsics.K,
                          (scene0.intrinsics.width, scene0.intrinsics.height), tmp / "preview.png",
                          size=options.preview_size, timeout=options.preview_timeout_s)


@dataclass(frozen=True)
class _RunResults:
    """What the stages of :func:`run_project` returned, from which its report is built."""

    features: FeatureResult
    group: CameraGroup
    decision: SceneTypeDecision
    cal: _Calibrated
    inner: dict  # the calibration's report, with the project's database, the seed and (selfcal's) models
    written: WrittenModels
    updated: list[int]
    mapping: object | None  # the MappingStage of COLMAP's mapper (None: selfcal's own models)
    preview: object | None  # the PreviewResult (None: no preview asked for)
    outputs_seconds: float


def _inner_report(cal: _Calibrated, written: WrittenModels, mapping, project_dir: Path, seed: int | None) -> dict:
    """A new dict: the calibration's report with the project's database (not its staging path) and the seed;
    with selfcal's own models, their number and COLMAP's mean reprojection error."""
    inner = {**cal.inner, **({"database": str(project_dir / "database.db")} if "database" in cal.inner else {}),
             "seed": seed}
    if mapping is None:
        inner.update(num_models=len(written.scenes), mean_reprojection_error_px=written.mean_reprojection_error_px)
    return inner


def _run_stages(r: _RunResults) -> Reported:
    """``report["stages"]`` and the warnings of the run, in order."""
    f, cal, mapping, preview = r.features, r.cal, r.mapping, r.preview
    stages = (
        Reported.stage("scan", {"seconds": f.scan_seconds})
        + Reported.stage("feature_extraction", {"seconds": f.extraction_seconds, "num_keypoints": f.num_keypoints})
        + Reported.stage("matching", f.matching_figures())
        + Reported.stage("view_selection", cal.selection)
        + Reported.stage("scene_type", {"seconds": r.decision.seconds})
        + Reported.stage("calibration", {"seconds": cal.seconds, "pipeline": cal.used,
                                         "stages": _stage_seconds(r.inner)})
        + (Reported.stage("mapping", mapping) if mapping else Reported())
        + Reported.stage("outputs", {"seconds": r.outputs_seconds})
        + Reported.stage("preview", {"seconds": preview.seconds if preview else 0.0,
                                     "written": bool(preview and preview.path)}))
    warnings = [*f.warnings, *r.group.warnings, *subset_warnings(cal.selection, cal.plan), *cal.warnings,
                *r.inner.get("warnings", []), *(mapping.warnings if mapping else ()),
                *([preview.warning] if preview and preview.warning else [])]
    return stages + Reported.warning(*dict.fromkeys(warnings))


def _run_report(r: _RunResults, *, image_dir: Path, project_dir: Path, options: RunOptions, started: float) -> dict:
    """``report.json`` of the project, built from the run's results: the contract keys (of the pipeline that
    ran, or of COLMAP's mapper's models), then run's own; ``started`` the run's perf_counter at its start."""
    inner, reported = r.inner, _run_stages(r)
    report = {key: inner.get(key) for key in CONTRACT_KEYS}
    report.update(command="run", stages=reported.figures(), warnings=list(reported.warnings), seed=options.seed)
    report.update({
        "image_dir": str(image_dir.resolve()),
        "project_dir": str(project_dir.resolve()),
        "scene_type": {**r.decision.report(), "pipeline_used": r.cal.used},
        "num_images": r.features.num_images,
        "database_cameras_calibrated": r.updated,
        "features": r.features.report(),
        "calibration_report": inner,
    })
    if r.mapping is not None:
        report.update(mapped_report(inner, r.written, command="run", reported=reported, seed=options.seed,
                                    refinement=r.mapping.refinement))
    report.update(calibration_views=calibration_views_report(r.cal.selection, options.scale.calibration_views),
                  mapper=_mapper_figures(r.cal, r.mapping, r.written))
    finish_report(report, r.written)
    report["seconds"] = time.perf_counter() - started
    report["peak_rss_mb"] = peak_rss_mb()
    return report


def run_project(image_dir: str | Path, project_dir: str | Path, options: RunOptions = RunOptions(), *,
                rng: np.random.Generator, progress: Progress | None = None) -> ProjectOutcome:
    """Features -> scene type -> calibration -> the COLMAP project in ``project_dir``.

    Raises
    ------
    InputError
        The image folder is missing or empty; the project exists and
        ``options.overwrite`` is off; the project folder would hold the images.
    NotEnoughViewsError
        Fewer than 3 readable images (of one size), or no image pair matched.
    DegenerateConfigurationError
        The camera only rotated, or the chosen pipeline finds the scene degenerate.
    """
    from .report_page import write_report_and_page

    t0 = time.perf_counter()
    image_dir, project_dir = Path(image_dir), Path(project_dir)
    if options.camera_model not in SUPPORTED_CAMERA_MODELS:
        raise InputError(f"camera model {options.camera_model!r} is not one of {', '.join(SUPPORTED_CAMERA_MODELS)}")
    check_scale_options(options.scale)
    files = list_image_files(image_dir)
    if len(files) < 3:
        raise NotEnoughViewsError(f"{image_dir} has {len(files)} image(s); self-calibration needs at least 3 views")
    _check_paths(image_dir, project_dir, options.overwrite)
    with staged_output_dir(project_dir, overwrite=options.overwrite) as tmp:
        database_path = tmp / "database.db"
        features, contents, group = _features(image_dir, database_path, options, rng=rng, progress=progress)
        options.priors.check_image(group.width, group.height)  # now, not after the scene-type decision
        plan = plan_scale(options.scale, len(group.image_ids))
        selection = run_view_selection(contents, group, plan, options.scale.selection)
        decision, cal = _calibrate_views(plan, selection, database_path, contents, options, rng=rng,
                                         progress=progress)
        t_out = time.perf_counter()
        written, updated, mapping = _models(cal, tmp, image_dir, contents, group, options, rng=rng, progress=progress)
        outputs_seconds = time.perf_counter() - t_out - (mapping.seconds if mapping else 0.0)
        preview = _preview(written.scenes[0], tmp, options)
        inner = _inner_report(cal, written, mapping, project_dir, options.seed)
        results = _RunResults(features, group, decision, cal, inner, written, updated, mapping, preview,
                              outputs_seconds)
        report = _run_report(results, image_dir=image_dir, project_dir=project_dir, options=options, started=t0)
        write_report_and_page(tmp / REPORT_NAME, report, written.scenes)
    return ProjectOutcome(project_dir=project_dir, scene=written.scenes[0], report=report, written=written)
