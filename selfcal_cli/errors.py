"""Typed errors. The CLI turns each into one line and a non-zero exit (docs/run.md, "Exit codes";
the machine's own failures, exit 5, are caught in cli/main.py).

Every message names the problem and, where there is one, the fix.
"""


class SelfcalError(Exception):
    """Base class of every error that is the user's input, not a bug."""

    exit_code = 2


class InputError(SelfcalError):
    """A path, file or option that cannot be used as given."""


class DatabaseError(InputError):
    """The file is not a usable COLMAP database."""


class OutputExistsError(InputError):
    """The output exists and ``--overwrite`` was not given."""


class NotEnoughViewsError(SelfcalError):
    """Too few views (or views with too little overlap) for the method."""

    exit_code = 3


class DegenerateConfigurationError(SelfcalError):
    """The geometry cannot determine the answer (planar scene, pure rotation, ...)."""

    exit_code = 3


class EstimationError(SelfcalError):
    """A solver ran but could not produce a trustworthy estimate."""

    exit_code = 4
