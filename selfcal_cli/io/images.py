"""Image files decoded by OpenCV on a few threads, in order.

OpenCV releases the GIL while it decodes, so two threads read two images at
once: the scan of a folder and the colouring of the points took half the
time on 2 cores. At most ``2 × workers`` decoded images are held at a time,
so a folder of thousands of photos costs a few images of memory.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..parallel import available_cores

__all__ = ["read_images"]


def _read(path: Path, flags: int) -> np.ndarray | None:
    import cv2

    if not path.is_file():
        return None
    try:
        image = cv2.imread(str(path), flags)
    except cv2.error:
        return None
    return None if image is None or image.size == 0 else image


def read_images(paths: Sequence[Path], flags: int, *, workers: int = -1) -> Iterator[tuple[Path, np.ndarray | None]]:
    """``(path, image)`` for each of ``paths`` in order; ``image`` is None for a file OpenCV cannot decode.

    ``workers``: decoding threads (-1: every core this process may use).
    """
    paths = [Path(p) for p in paths]
    threads = min(available_cores() if workers <= 0 else int(workers), len(paths))
    if threads <= 1:
        for path in paths:
            yield path, _read(path, flags)
        return
    with ThreadPoolExecutor(threads) as pool:
        pending: deque = deque()
        for path in paths:
            pending.append((path, pool.submit(_read, path, flags)))
            if len(pending) >= 2 * threads:
                done, future = pending.popleft()
                yield done, future.result()
        while pending:
            done, future = pending.popleft()
            yield done, future.result()
