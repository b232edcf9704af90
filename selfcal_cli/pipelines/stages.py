"""The base of every stage result: frozen, timed, and able to say its report figures.

A stage is a function ``run_<stage>(inputs, options, *, rng) -> <Stage>``;
its result is a frozen dataclass derived from :class:`StageResult`, and
``result.figures()`` is what goes into ``report["stages"][<stage>]``: the
counts, RMS figures and decisions of the stage, and always its ``seconds``.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["StageResult", "stage_figures"]


def stage_figures(**figures) -> dict:
    """The figures that are not None, in the order given (report.json keeps it).

    >>> stage_figures(num_points=3, margin=None, seconds=0.5)
    {'num_points': 3, 'seconds': 0.5}
    """
    return {k: v for k, v in figures.items() if v is not None}


@dataclass(frozen=True, kw_only=True)
class StageResult:
    """A stage's frozen result; subclasses add their fields and their :meth:`figures`."""

    seconds: float

    def figures(self) -> dict:
        """The stage's entry of ``report["stages"]`` (``seconds`` last)."""
        return {"seconds": self.seconds}
