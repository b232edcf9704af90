"""Offscreen pictures of a reconstruction (Open3D, always in a subprocess).

Public names (imported lazily, so that ``python -m selfcal_cli.render.preview``
runs the module once):

- ``preview``: ``render_preview``, ``PreviewResult``, ``view_from_cameras``
"""

from __future__ import annotations

import importlib

_PUBLIC = {"render_preview": "preview", "PreviewResult": "preview", "view_from_cameras": "preview"}
__all__ = sorted(_PUBLIC)


def __getattr__(name: str):
    if name in _PUBLIC:
        return getattr(importlib.import_module(f".{_PUBLIC[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
