"""``selfcal evaluate``: errors of a COLMAP model against ``ground_truth.json``."""

from __future__ import annotations

import math
from pathlib import Path

import click

from .options import echo, overwrite_option

EVALUATION_NAME = "evaluation.json"


def skew_from_report(model_dir: Path) -> tuple[float | None, Path | None]:
    """The skew in ``MODEL/../../report.json`` (selfcal's output layout), if any.

    COLMAP cameras hold no skew, so selfcal keeps it in its report.
    """
    from ..errors import InputError
    from ..io.report import read_json

    path = model_dir.resolve().parent.parent / "report.json"
    if not path.is_file():
        return None, None
    try:
        report = read_json(path, what="report")
    except InputError:
        return None, None
    skew = (report.get("calibration") or {}).get("skew") if isinstance(report.get("calibration"), dict) else None
    if isinstance(skew, (int, float)) and math.isfinite(skew):
        return float(skew), path
    return None, None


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
              help=f"Where to save the errors [default: MODEL/../{EVALUATION_NAME}].")
@overwrite_option
@click.pass_context
def evaluate(ctx: click.Context, model_dir: Path, ground_truth: Path, output: Path | None, overwrite: bool) -> None:
    """Compare a COLMAP model with ground truth: K errors, Hartley's Delta1, camera errors.

    The model's points are matched to the ground truth through their tracks
    (image name, keypoint index); a similarity (Umeyama) aligns them. The
    skew is read from MODEL/../../report.json when selfcal wrote one.
    """
    from ..errors import OutputExistsError
    from ..evaluation.metrics import evaluate_reconstruction
    from ..io.model import read_model
    from ..io.report import read_json, write_report

    output = output or model_dir.parent / EVALUATION_NAME
    if output.exists() and not overwrite:
        raise OutputExistsError(f"{output} already exists; pass --overwrite to replace it")
    gt = read_json(ground_truth, what="ground truth")
    rec = read_model(model_dir)
    skew, report_path = skew_from_report(model_dir)
    result = evaluate_reconstruction(rec, gt, skew=skew)
    result = {"model": str(model_dir), "ground_truth": str(ground_truth),
              "skew_from": str(report_path) if report_path else None, **result}
    write_report(output, result)
    for line in summary_lines(result):
        echo(ctx, line)
    echo(ctx, f"wrote {output}")
