"""The exception family: one root, subclasses that are also built-ins.

Callers may catch :class:`StereoError` for anything the program reports to a
user, or the built-in (``ValueError``, ``OSError``, ``RuntimeError``) they
already handle. The command line turns any of them into one line on stderr and
exit status 2.
"""


class StereoError(Exception):
    """Root of every error the program reports to its user."""


class ConfigError(StereoError, ValueError):
    """A configuration file or value is wrong (unknown key, type, range)."""


class InputError(StereoError, ValueError):
    """Input data is malformed: array shapes, NaNs, files, CSV columns."""


class InputFileError(InputError, OSError):
    """An input file is missing, unreadable or truncated."""


class DegenerateError(StereoError, ValueError):
    """The geometry of the input cannot determine the answer (collinear,
    coplanar or coincident points, a rank-deficient system)."""


class NotEnoughMatchesError(StereoError, RuntimeError):
    """Too few correspondences (or too few survive) for the next stage."""


class QualityError(StereoError, RuntimeError):
    """The run's self-assessment says its result is wrong (a ``failed``
    verdict of :mod:`stereo.quality`); the message names the figure."""


class OutOfMemoryError(StereoError, MemoryError):
    """A stage ran out of memory; the message names the stage and what to change."""


def first_line(exc: BaseException) -> str:
    """``exc`` as one line: its message's first line, or its type's name."""
    lines = str(exc).strip().splitlines()
    return lines[0] if lines else type(exc).__name__
