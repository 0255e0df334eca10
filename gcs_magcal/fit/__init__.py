"""Hard- and soft-iron fitting: ``fit(samples_ut, field_strength=None, model="auto") -> FitResult``.

One algorithm per module: :mod:`minmax`, :mod:`sphere`, :mod:`algebraic` (LS, seed eq. 3.14),
:mod:`als` (adjusted LS), :mod:`ml` (orthogonal-distance ML), :mod:`quadric` (quadric → b, A),
:mod:`robust` (outliers), :mod:`select` (model="auto"), :mod:`quality` (covariance, heading),
:mod:`relative` (``fit_from_current``: fit relative to the calibration in force, keeping what the
samples cannot determine), :mod:`aided` (``fit_aided``: the gravity-referenced fit with the motor
term, for flights and heavy vehicles with attitude; :mod:`pairing` pairs a flight's streams).
"""

from gcs_magcal.fit.aided import AidedFitResult, fit_aided
from gcs_magcal.fit.core import DEFAULT_INCLINATION_DEG, METHODS, fit
from gcs_magcal.fit.errors import FitError, InsufficientCoverageError, NotPositiveDefiniteError, TooFewSamplesError
from gcs_magcal.fit.relative import fit_from_current
from gcs_magcal.fit.result import FitResult

__all__ = [
    "DEFAULT_INCLINATION_DEG",
    "METHODS",
    "AidedFitResult",
    "FitError",
    "FitResult",
    "InsufficientCoverageError",
    "NotPositiveDefiniteError",
    "TooFewSamplesError",
    "fit",
    "fit_aided",
    "fit_from_current",
]
