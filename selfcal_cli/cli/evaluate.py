"""``selfcal evaluate``: errors of a COLMAP model against ``ground_truth.json``."""

from __future__ import annotations

import math
from pathlib import Path

import click

from .options import echo, overwrite_option

EVALUATION_NAME = "evaluation.json"


def project_folder(model_dir: Path) -> Path:
    """The folder a model belongs to: ``OUTPUT`` for ``OUTPUT/sparse/N`` (where report.json is), else the model's parent.

    >>> project_folder(Path("/out/sparse/0")).as_posix()
    '/out'
    >>> project_folder(Path("/models/mine")).as_posix()
    '/models'
    """
    model_dir = Path(model_dir).absolute()
    return model_dir.parent.parent if model_dir.parent.name == "sparse" else model_dir.parent


def read_report_beside(model_dir: Path) -> tuple[dict | None, Path | None]:
    """selfcal's ``report.json`` in the model's project folder (``MODEL/../../report.json``), if readable."""
    from ..errors import InputError
    from ..io.report import read_json

    path = model_dir.resolve().parent.parent / "report.json"
    if not path.is_file():
        return None, None
    try:
        return read_json(path, what="report"), path
    except InputError:
        return None, None


def skew_from_report(report: dict | None) -> float | None:
    """``report["calibration"]["skew"]``: COLMAP cameras hold no skew, selfcal's report does."""
    calibration = (report or {}).get("calibration")
    skew = calibration.get("skew") if isinstance(calibration, dict) else None
    return float(skew) if isinstance(skew, (int, float)) and math.isfinite(skew) else None


def report_K_errors(report: dict | None, gt_K) -> dict:
    """K errors of the other 3x3 K's in the report (e.g. ``upgrade.K``, ``full_K.K``, with skew)."""
    import numpy as np

    from ..evaluation.metrics import k_errors
    from ..geometry.camera import params_from_K

    out = {}
    for key, value in (report or {}).items():
        K = value.get("K") if isinstance(value, dict) else None
        try:
            K = np.asarray(K, dtype=float)
        except (TypeError, ValueError):
            continue
        if K.shape == (3, 3) and np.all(np.isfinite(K)) and K[2, 2] != 0:
            out[key] = k_errors(params_from_K(K), params_from_K(np.asarray(gt_K, float)))
    return out


def _fmt(value) -> str:
    return "n/a" if value is None or (isinstance(value, float) and not math.isfinite(value)) else f"{value:.6g}"


def summary_lines(result: dict) -> list[str]:
    """The human summary of :func:`evaluate_reconstruction`'s result."""
    K = result["K"]
    lines = [f"{'':6}{'estimated':>14}{'truth':>14}{'abs error':>14}{'rel error':>12}"]
    for name in ("fx", "fy", "cx", "cy", "skew"):
        lines.append(f"{name:6}{_fmt(K['estimated'][name]):>14}{_fmt(K['ground_truth'][name]):>14}"
                     f"{_fmt(K['abs_error'][name]):>14}{_fmt(K['rel_error'][name]):>12}")
    p = result["points"]
    lines += [
        f"focal length relative error {_fmt(K['focal_rel_error'])}, aspect fx/fy error {_fmt(K['aspect_error'])}",
        f"Delta1 (RMS 3-D point error after similarity) {_fmt(result['delta1'])} ground-truth units, "
        f"over {p['num_associated']}/{p['num_points']} points",
        f"camera centres RMS {_fmt(result['camera_center_rms'])}, rotations mean "
        f"{_fmt(result['rotation_error_deg']['mean'])} deg / max {_fmt(result['rotation_error_deg']['max'])} deg, "
        f"over {result['num_images_compared']}/{result['num_images_ground_truth']} images",
    ]
    return lines


@click.command("evaluate")
@click.option("--model", "model_dir", required=True, type=click.Path(path_type=Path),
              help="COLMAP model folder (e.g. OUTPUT/sparse/0).")
@click.option("--ground-truth", "ground_truth", required=True, type=click.Path(path_type=Path),
              help="ground_truth.json written by `selfcal simulate`.")
@click.option("--output", type=click.Path(path_type=Path, dir_okay=False), default=None,
              help=f"Where to save the errors [default: {EVALUATION_NAME} in the model's project folder, beside "
                   "report.json: OUTPUT/ for OUTPUT/sparse/N, else the model's parent folder].")
@overwrite_option
@click.pass_context
def evaluate(ctx: click.Context, model_dir: Path, ground_truth: Path, output: Path | None, overwrite: bool) -> None:
    """Compare a COLMAP model with ground truth: K errors, Hartley's Delta1, camera errors.

    The model's points are matched to the ground truth through their tracks
    (image name, keypoint index); a similarity (Umeyama) aligns them. The
    skew is read from MODEL/../../report.json when selfcal wrote one, and the
    other K's of that report (e.g. the 5-parameter upgrade K) are compared too.
    The errors are saved beside that report.json (OUTPUT/evaluation.json for
    OUTPUT/sparse/0) unless --output says otherwise.
    """
    from ..errors import OutputExistsError
    from ..evaluation.metrics import evaluate_reconstruction
    from ..io.model import read_model
    from ..io.report import read_json, write_report

    # Beside report.json, never inside sparse/ (COLMAP and selfcal expect only model folders there).
    output = output or project_folder(model_dir) / EVALUATION_NAME
    if output.exists() and not overwrite:
        raise OutputExistsError(f"{output} already exists; pass --overwrite to replace it")
    gt = read_json(ground_truth, what="ground truth")
    rec = read_model(model_dir)
    report, report_path = read_report_beside(model_dir)
    skew = skew_from_report(report)
    result = evaluate_reconstruction(rec, gt, skew=skew)
    result = {"model": str(model_dir), "ground_truth": str(ground_truth),
              "skew_from": str(report_path) if skew is not None else None, **result,
              "report_K": report_K_errors(report, gt["K"])}
    write_report(output, result)
    for line in summary_lines(result):
        echo(ctx, line)
    for key, errors in result["report_K"].items():
        rel = errors["rel_error"]
        echo(ctx, f"report {key}.K: fx {_fmt(rel['fx'])}, fy {_fmt(rel['fy'])} relative error; "
                  f"cx {_fmt(errors['abs_error']['cx'])}, cy {_fmt(errors['abs_error']['cy'])}, "
                  f"skew {_fmt(errors['abs_error']['skew'])} px")
    echo(ctx, f"wrote {output}")
