"""Image files decoded by OpenCV on a few threads, in order.

OpenCV releases the GIL while it decodes, so two threads read two images at
once: the scan of a folder and the colouring of the points took half the
time on 2 cores. At most ``2 × workers`` decoded images are held at a time,
so a folder of thousands of photos costs a few images of memory.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TypeVar

import numpy as np

from ..parallel import available_cores

__all__ = ["map_in_order", "read_image", "read_images"]

T = TypeVar("T")
R = TypeVar("R")


def read_image(path: Path, flags: int) -> np.ndarray | None:
    """One image file decoded by OpenCV with ``flags``; None for a file it cannot decode (or that is gone)."""
    import cv2

    if not path.is_file():
        return None
    try:
        image = cv2.imread(str(path), flags)
    except cv2.error:
        return None
    return None if image is None or image.size == 0 else image


def map_in_order(fn: Callable[[T], R], items: Sequence[T], *, workers: int = -1) -> Iterator[R]:
    """``fn(item)`` for each of ``items`` in order, on up to ``workers`` threads (-1: every core this process
    may use); at most ``2 × workers`` results are held at a time. For work that releases the GIL (OpenCV)."""
    threads = min(available_cores() if workers <= 0 else int(workers), len(items))
    if threads <= 1:
        for item in items:
            yield fn(item)
        return
    with ThreadPoolExecutor(threads) as pool:
        pending: deque = deque()
        for item in items:
            pending.append(pool.submit(fn, item))
            if len(pending) >= 2 * threads:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def read_images(paths: Sequence[Path], flags: int, *, workers: int = -1) -> Iterator[tuple[Path, np.ndarray | None]]:
    """``(path, image)`` for each of ``paths`` in order; ``image`` is None for a file OpenCV cannot decode.

    ``workers``: decoding threads (-1: every core this process may use).
    """
    paths = [Path(p) for p in paths]
    yield from map_in_order(lambda path: (path, read_image(path, flags)), paths, workers=workers)
