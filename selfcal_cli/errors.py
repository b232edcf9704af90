"""Typed errors. The CLI turns each into one line and a non-zero exit (docs/guide.md, "When something
goes wrong"; the machine's own failures, exit 5, are caught in cli/main.py).

Every message names the problem and, where there is one, the fix. A degenerate configuration also
carries its :class:`Degeneracy`, which callers test instead of the message.
"""

import copy
from enum import StrEnum
from functools import partial


class SelfcalError(Exception):
    """Base class of every error that is the user's input, not a bug."""

    exit_code = 2

    def with_detail(self, detail: str) -> "SelfcalError":
        """The same error, of the same type and with the same attributes, its message followed by ``(detail)``."""
        new = copy.copy(self)
        new.args = (f"{self} ({detail})",)
        return new


class InputError(SelfcalError):
    """A path, file or option that cannot be used as given."""


class DatabaseError(InputError):
    """The file is not a usable COLMAP database."""


class OutputExistsError(InputError):
    """The output exists and ``--overwrite`` was not given."""


class NotEnoughViewsError(SelfcalError):
    """Too few views (or views with too little overlap) for the method."""

    exit_code = 3


class Degeneracy(StrEnum):
    """Why the geometry cannot determine the answer."""

    PLANAR = "planar"  # the views see one plane: Hartley's method needs 3-D structure (use Triggs')
    PURE_ROTATION = "pure_rotation"  # no pair has parallax: neither method can calibrate
    NO_DOMINANT_PLANE = "no_dominant_plane"  # too few views support one homography: Triggs' method cannot
    WEAK_INITIAL_PAIR = "weak_initial_pair"  # the best pair triangulates too few points to start


class DegenerateConfigurationError(SelfcalError):
    """The geometry cannot determine the answer; ``reason`` says which degeneracy."""

    exit_code = 3

    def __init__(self, message: str, *, reason: Degeneracy):
        super().__init__(message)
        self.reason = reason

    def __reduce__(self):  # pickled whole across a worker process's pipe, reason included
        return partial(type(self), reason=self.reason), self.args


class EstimationError(SelfcalError):
    """A solver ran but could not produce a trustworthy estimate."""

    exit_code = 4
