"""Zhang's planar calibration data (``data1..5.txt`` image corners, ``Model.txt`` model plane).

Corners are in OpenCV's pixel convention (centre of the top-left pixel at
(0, 0)); they become COLMAP pixels here, once: ``x + 0.5``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["read_zhang_views"]


def read_zhang_views(folder: str | Path) -> tuple[list[np.ndarray], np.ndarray]:
    """Zhang's ``data1..5.txt`` (image corners, OpenCV convention -> +0.5) and ``Model.txt``.

    Returns the per-view corners (256,2) in COLMAP pixels and the model
    plane points (256,2) (for comparisons only; autocalibration does not use them).
    """
    folder = Path(folder)
    files = sorted(folder.glob("data*.txt"), key=lambda p: int("".join(ch for ch in p.stem if ch.isdigit()) or 0))
    if not files:
        raise InputError(f"no dataN.txt corner files in {folder}")
    views = [np.loadtxt(f).reshape(-1, 2) + 0.5 for f in files]
    model = np.loadtxt(folder / "Model.txt").reshape(-1, 2) if (folder / "Model.txt").is_file() else np.zeros((0, 2))
    return views, model
