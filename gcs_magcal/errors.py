"""The tool's error hierarchy and exit codes.

Every error a user can cause or meet (a lost link, a corrupt tlog, a refused parameter, a fit
that cannot be trusted) is a :class:`GcsMagcalError`: one clear sentence, an optional hint of
what to try, and the exit code the command line returns for it.
"""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    """Exit codes of ``gcs-magcal`` (documented in docs/report.md)."""

    OK = 0
    REFUSED = 1  # the fit was refused by the gate, or verification failed
    USAGE = 2  # bad command line
    LINK = 3  # could not connect, or the link was lost
    INPUT = 4  # unreadable or unusable input file / samples
    UPLOAD = 5  # a parameter write failed (rolled back or state reported)
    INTERRUPTED = 130  # Ctrl-C


class GcsMagcalError(Exception):
    """Base class: ``str(err)`` is one sentence for the user; ``hint`` says what to try."""

    exit_code: ExitCode = ExitCode.REFUSED

    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message)
        self.hint = hint


class InputError(GcsMagcalError):
    """Input that cannot be used: a corrupt file, NaN samples, unknown format."""

    exit_code = ExitCode.INPUT


class LinkError(GcsMagcalError):
    """No vehicle heard, or the link was lost."""

    exit_code = ExitCode.LINK


class UploadError(GcsMagcalError):
    """A parameter write did not complete as planned."""

    exit_code = ExitCode.UPLOAD
