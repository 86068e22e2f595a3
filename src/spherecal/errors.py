"""Errors a user can act on.

Every error raised on purpose by spherecal derives from :class:`SpherecalError` and carries a
message that names the argument (or file / line), what was expected, what was found and what to do.
The command line maps them to exit codes: :class:`InputError` -> 2 (bad usage or input),
:class:`InsufficientDataError` -> 3 (the data cannot support a fit).
"""

from __future__ import annotations


class SpherecalError(Exception):
    """Base class of the errors spherecal raises on purpose."""

    exit_code = 1


class InputError(SpherecalError, ValueError):
    """The input is malformed: wrong shape, unreadable file, bad option value."""

    exit_code = 2


class InsufficientDataError(SpherecalError):
    """The readings are valid but cannot determine a calibration (too few, constant, collinear).

    Parameters
    ----------
    message : str
        Why, and what to record instead.
    reasons : tuple of str
        The names of the refusal rules that held (``changed``, ``undetermined``...; empty for a
        refusal before the rules), kept as the attribute ``reasons``.
    changes : tuple
        The changes of the calibration found along the recording (:class:`spherecal.quality.Change`),
        when that is why, kept as the attribute ``changes``.
    segments : tuple
        The recording's stationary stretches (first row, last row + 1, part), kept as ``segments``.
    """

    exit_code = 3

    def __init__(self, message: str = "", *, reasons: tuple = (), changes: tuple = (), segments: tuple = ()):
        super().__init__(message)
        self.reasons = tuple(reasons)
        self.changes = tuple(changes)
        self.segments = tuple(segments)

    def __reduce__(self):  # across processes (the live page's worker, a fleet's) with its reasons
        return (type(self), (str(self),), {"reasons": self.reasons, "changes": self.changes, "segments": self.segments})
