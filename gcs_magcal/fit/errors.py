"""Why a fit was refused: named errors instead of a garbage calibration.

All are :class:`~gcs_magcal.errors.InputError` (exit code INPUT): the samples, not the tool, are
the problem, and the hint says what to collect next.
"""

from __future__ import annotations

from gcs_magcal.errors import InputError


class FitError(InputError):
    """The samples cannot give a trustworthy calibration."""


class TooFewSamplesError(FitError):
    """Fewer finite samples than the model has parameters (plus a margin)."""


class InsufficientCoverageError(FitError):
    """The samples do not span enough directions; ``missing`` names the unseen ones."""

    def __init__(self, message: str, hint: str | None = None, missing: tuple[str, ...] = ()) -> None:
        super().__init__(message, hint)
        self.missing = missing


class NotPositiveDefiniteError(FitError):
    """The fitted quadric is not an ellipsoid (or the matrix came out indefinite)."""
