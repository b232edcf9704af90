"""The progress callback every long stage takes: ``progress(what, done, total)``.

The CLI passes one that draws a bar on stderr (or nothing with ``-q``);
library callers pass None or their own.
"""

from __future__ import annotations

from collections.abc import Callable

__all__ = ["Progress"]

Progress = Callable[[str, int, int], None]
