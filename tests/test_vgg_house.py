"""Real tracks: the VGG Model House through import-tracks and euclidean.

The house is a near-critical sequence: the supplied cameras rotate about
one axis to within 1.7 deg, which leaves the full K undetermined (Hartley
§11.3 found k_u/k_v = 0.57 on his house). selfcal must fit the tracks to
sub-pixel accuracy, detect the single-axis motion and fall back to square
pixels and zero skew.
"""

from __future__ import annotations

import json

import numpy as np
import pycolmap
from click.testing import CliRunner

from selfcal_cli.cli.main import cli


def test_house_end_to_end(vgg_house_dir, tmp_path):
    runner = CliRunner()
    db = tmp_path / "house.db"
    r = runner.invoke(cli, ["-q", "import-tracks", "--corners-glob", str(vgg_house_dir / "2D" / "house.*.corners"),
                            "--tracks", str(vgg_house_dir / "2D" / "house.nview-corners"), "--output", str(db)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(cli, ["-q", "euclidean", "--database", str(db), "--output", str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert report["num_registered_images"] == 10
    assert report["num_points"] > 600
    assert report["stages"]["final_ba"]["rms_px"] < 1.0  # corners are integer-ish Harris positions
    assert report["square_pixels_assumed"] is True
    assert any("share one axis" in w for w in report["warnings"])
    rec = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0"))
    assert rec.compute_mean_reprojection_error() < 1.0
    # The principal point's x is determined by the motion even here (supplied cameras: 388-480 px).
    assert 370 < report["calibration"]["cx"] < 430
    assert np.isfinite(report["calibration_std"]["fx"])
