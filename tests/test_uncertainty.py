"""The reported standard deviations cover the truth (issue 9 item 4); benchmarks/bench_coverage.py runs 200 trials."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_coverage import KEYS, trial  # noqa: E402


@pytest.mark.slow
def test_three_sigma_covers_the_truth(tmp_path):
    """24 trials, 3-40 views, 0.5 and 2 px: |error| < 3σ for at least 95 % of the 96 parameters, and σ not inflated
    (median |z| within [0.3, 1.2]; a right σ gives 0.674)."""
    configs = [(v, n) for n in (0.5, 2.0) for v in (3, 8, 15, 40)]
    rows = [trial(k, *configs[k % len(configs)], tmp_path, "PINHOLE") for k in range(24)]
    assert all("z" in r for r in rows), [r.get("error") for r in rows]
    z = np.array([[r["z"][k] for k in KEYS] for r in rows])
    assert np.mean(z < 3.0) >= 0.95, z
    assert 0.3 < np.median(z) < 1.2, np.median(z)
