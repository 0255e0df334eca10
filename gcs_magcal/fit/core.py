"""fit(): samples in, a calibration and its quality out (the package's one entry point).

Pipeline: drop non-finite rows → refuse too few / unmoved samples → normalise → per candidate
model: start (ALS, else a sphere) → estimator → robust loop → covariance → model selection
(:mod:`~gcs_magcal.fit.select`) → anchor A = H·W → quality figures.
Methods: "minmax", "sphere", "ls" (eq. 3.14), "als" (bias-compensated), "ml" (default:
orthogonal-distance maximum likelihood started from ALS).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.calibration import Calibration
from gcs_magcal.fit import quality, select
from gcs_magcal.fit.algebraic import fit_ls, psi_terms, raw_moments
from gcs_magcal.fit.als import fit_als
from gcs_magcal.fit.directions import describe, missing_directions
from gcs_magcal.fit.errors import (
    FitError,
    InsufficientCoverageError,
    NotPositiveDefiniteError,
    TooFewSamplesError,
)
from gcs_magcal.fit.minmax import fit_minmax
from gcs_magcal.fit.ml import MLFit, ShapeModel, covariance, distances, refine
from gcs_magcal.fit.quadric import Ellipsoid, Normalisation, symmetric_sqrt
from gcs_magcal.fit.result import FitResult
from gcs_magcal.fit.robust import MAX_ROUNDS, inlier_mask
from gcs_magcal.fit.sphere import fit_sphere

METHODS = ("minmax", "sphere", "ls", "als", "ml")
#: finite samples needed per model (about twice its parameter count)
MIN_SAMPLES = {"offset": 8, "diagonal": 12, "full": 20}
#: the field inclination assumed for heading_error_deg when none is given (mid-latitudes)
DEFAULT_INCLINATION_DEG = 60.0
#: samples vary by less than this fraction of their magnitude: the vehicle was not rotated
_STILL_SPREAD = 0.05
#: above this many samples ML iterates on a fixed subsample, then polishes on all of them
_ML_SUBSAMPLE = 5_000
_ROUND_ITER = 8  # LM steps per robust round while the inliers still change
#: model selection stops refining a candidate whose predicted relative σ passes this (10 × its bar)
_GIVE_UP_REL_STD = 10 * select.REL_STD_MAX
_POLISH_ITER = 10  # stops earlier once converged: 2 steps on a full sphere
#: residuals below this fraction of the radius are never outliers (noise-free data has MAD ≈ 0)
_RESIDUAL_FLOOR = 1e-6
#: in units of the samples' RMS spread (a yaw-only ring is ~2.5): beyond this the centre is a guess
_MAX_EXTENT = 20.0
#: residual scatter above this fraction of the radius is not sensor noise: interference or a fault
_MAX_NOISE_RATIO = 0.3
_NATIVE_MODEL = {"minmax": "diagonal", "sphere": "offset", "ls": "full", "als": "full"}
_COVERAGE_HINT = "rotate the vehicle so the field is seen from the missing directions, or give --field-strength"


@dataclass
class _Candidate:
    fit: MLFit
    mask: NDArray[np.bool_]
    cov_n: NDArray[np.float64]
    noise_var_n: float
    worst_rel: float


def fit(samples_ut: ArrayLike, field_strength: float | None = None, model: str = "auto", *,
        method: str = "ml", noise_std: float | None = None, robust: bool = True,
        inclination_deg: float = DEFAULT_INCLINATION_DEG) -> FitResult:
    """Fit hard-iron offset b and soft-iron matrix A so that |A (raw − b)| ≈ H.

    ``samples_ut`` (N, 3) raw readings in µT in the frame the firmware calibrates in;
    ``field_strength`` H in µT (e.g. IGRF) or None to use the fitted radius; ``model`` "auto" |
    "full" | "diagonal" | "offset"; ``method`` one of :data:`METHODS`; ``noise_std`` σ in µT
    if known (else estimated); ``robust`` flags and excludes outliers; ``inclination_deg`` only
    shapes ``heading_error_deg``. Raises a :class:`FitError` subclass instead of returning a
    calibration that cannot be trusted.
    """
    if method not in METHODS:
        raise FitError(f"unknown fit method {method!r}", f"use one of {', '.join(METHODS)}")
    if model != "auto" and model not in select.MODELS:
        raise FitError(f"unknown model {model!r}", f"use auto or one of {', '.join(select.MODELS)}")
    if field_strength is not None and not (np.isfinite(field_strength) and field_strength > 0):
        raise FitError(f"field strength must be a positive number of µT, got {field_strength!r}")
    x_all = _as_samples(samples_ut)
    finite = np.all(np.isfinite(x_all), axis=1)
    x = x_all[finite]
    needed = MIN_SAMPLES["offset" if model == "auto" else model]
    if len(x) < needed:
        raise TooFewSamplesError(f"only {len(x)} usable samples; the fit needs at least {needed}",
                                 "keep rotating the vehicle to collect more samples")
    _refuse_unmoved(x, field_strength)

    norm = Normalisation.of(x)
    x_n = norm.apply(x)
    held_n = None if field_strength is None else field_strength / norm.scale
    noise_var_n = None if noise_std is None else (noise_std / norm.scale) ** 2
    # the quartic moments, shared by every candidate (ML on many samples starts from its subsample instead)
    terms = psi_terms(raw_moments(x_n)) if method != "ml" or len(x_n) <= _ML_SUBSAMPLE else None

    if model == "auto":
        plan = select.candidates(field_strength is not None) if method == "ml" else [(_NATIVE_MODEL[method], False)]
    else:
        plan = [(model, model == "offset" and field_strength is not None)]
    chosen, last, error = None, None, None
    selecting = model == "auto" and method == "ml"
    starts: dict[str, tuple[Ellipsoid, NDArray[np.bool_]]] = {}  # ML's start per model, radius held or not
    for i, (name, held) in enumerate(plan):
        if len(x) < MIN_SAMPLES[name]:
            continue
        # a candidate that model selection would refuse may stop early, unless it is the last
        # (whose uncertainty the coverage error reports)
        give_up = _GIVE_UP_REL_STD if selecting and i < len(plan) - 1 else None
        try:
            cand = _fit_candidate(x_n, terms, method, ShapeModel.of(name, held_n if held else None),
                                  noise_var_n, robust, give_up, starts)
        except FitError as err:
            if len(plan) == 1:  # nothing to fall back to
                raise
            error = err
            continue
        last = cand
        if not selecting or cand.worst_rel <= select.REL_STD_MAX:
            chosen = cand
            break
    if chosen is None:
        if last is None and error is not None and not isinstance(error, InsufficientCoverageError):
            raise error
        _raise_coverage(x_n, last, len(x))
    return _result(chosen, x, x_all, finite, norm, field_strength, method, inclination_deg)


def _as_samples(samples_ut: ArrayLike) -> NDArray[np.float64]:
    try:
        x = np.asarray(samples_ut, dtype=float)
    except (TypeError, ValueError) as err:
        raise FitError("samples must be numbers (N rows of x, y, z in µT)") from err
    if x.ndim != 2 or x.shape[1] != 3:
        raise FitError(f"samples must have shape (N, 3), got {x.shape}")
    return x


def _refuse_unmoved(x: NDArray[np.float64], field_strength: float | None) -> None:
    """All samples in one direction: nothing to fit, whatever the estimator."""
    mean = x.mean(axis=0)
    spread = float(np.sqrt(np.linalg.eigvalsh(np.cov(x.T))[-1]))
    ref = field_strength if field_strength is not None else float(np.linalg.norm(mean))
    if spread < _STILL_SPREAD * ref or spread == 0.0:
        seen = mean / np.linalg.norm(mean) if np.linalg.norm(mean) > 0 else np.zeros((0, 3))
        missing = missing_directions(np.atleast_2d(seen))
        raise InsufficientCoverageError(
            f"all {len(x)} samples point the same way (they vary by only {spread:.2g} µT): the vehicle was "
            f"not rotated; missing directions: {describe(missing)}",
            "rotate the vehicle through every orientation (each side down in turn)", missing)


def _estimate(x_n: NDArray[np.float64], terms: NDArray[np.float64] | None, method: str, model: ShapeModel,
              noise_var_n: float | None) -> Ellipsoid:
    """One run of the chosen estimator (ML: its ALS/sphere start; refined by the caller)."""
    if method == "minmax":
        return fit_minmax(x_n, model.name if model.name == "offset" else "diagonal")
    if method == "sphere":
        return fit_sphere(x_n)
    if method == "ls":
        return fit_ls(x_n, model.name)
    try:
        return fit_als(x_n, model.name, noise_var_n, terms)[0]
    except NotPositiveDefiniteError:
        if method == "als":
            raise
        return fit_sphere(x_n)  # ML can still start from a sphere when ALS is not an ellipsoid


def _fit_candidate(x_n: NDArray[np.float64], terms: NDArray[np.float64] | None, method: str, model: ShapeModel,
                   noise_var_n: float | None, use_robust: bool, give_up_rel_std: float | None = None,
                   starts: dict[str, tuple[Ellipsoid, NDArray[np.bool_]]] | None = None) -> _Candidate:
    """One model's fit: the estimator, then rounds of outlier rejection on its residuals. While
    the inliers still change, each round takes at most :data:`_ROUND_ITER` LM steps (a fit
    pulled by outliers that the next round drops need not be converged); on settled inliers LM
    converges (``give_up_rel_std``: :func:`~gcs_magcal.fit.ml.refine`'s early stop). ``starts``
    keeps ML's start per model name across the candidates of one fit: ALS does not know about a
    held radius, so both variants of a model start alike."""
    n = len(x_n)
    work = np.arange(n)
    if method == "ml" and n > _ML_SUBSAMPLE:
        work = np.sort(np.random.default_rng(0).choice(n, _ML_SUBSAMPLE, replace=False))
    xw = x_n[work]
    estimate: Callable[[NDArray[np.float64], NDArray[np.float64] | None, Ellipsoid | None, bool], MLFit]
    if method == "ml":
        starts = {} if starts is None else starts
        if model.name not in starts:
            starts[model.name] = _robust_start(xw, terms if len(xw) == n else None, model, noise_var_n, use_robust)
        start, start_mask = starts[model.name]

        def estimate(xs: NDArray[np.float64], _: NDArray[np.float64] | None, prev: Ellipsoid | None,
                     capped: bool) -> MLFit:
            if capped:
                return refine(xs, prev or start, model, _ROUND_ITER)
            return refine(xs, prev or start, model, give_up_rel_std=give_up_rel_std)
    else:
        def estimate(xs: NDArray[np.float64], t: NDArray[np.float64] | None, _: Ellipsoid | None,
                     capped: bool) -> MLFit:
            return refine(xs, _estimate(xs, t, method, model, noise_var_n), model, 0)  # Jacobian only

    mask = start_mask if method == "ml" else np.ones(len(xw), dtype=bool)
    capped = use_robust
    est = estimate(xw[mask], terms if mask.all() and len(xw) == n else None, None, capped)
    rounds = 0
    while use_robust and not est.gave_up:  # (not determined by these samples: more rounds would not change that)
        new = inlier_mask(distances(xw, est.ellipsoid), mask, _RESIDUAL_FLOOR * est.ellipsoid.radius)
        if np.array_equal(new, mask) or rounds >= MAX_ROUNDS:
            if not capped or est.iterations < _ROUND_ITER:  # converged (a linear estimate: 0 steps)
                break
            capped = False  # the inliers settled: converge on them, then look at the residuals again
        else:
            mask = new
            rounds += 1
        est = estimate(xw[mask], None, est.ellipsoid, capped)
    if len(xw) < n:  # polish on every sample
        full_mask = (inlier_mask(distances(x_n, est.ellipsoid), None, _RESIDUAL_FLOOR * est.ellipsoid.radius)
                     if use_robust else np.ones(n, dtype=bool))
        est = refine(x_n[full_mask], est.ellipsoid, model, _POLISH_ITER)
    else:
        full_mask = np.zeros(n, dtype=bool)
        full_mask[work[mask]] = True
    _check_extent(est.ellipsoid)
    dof = max(int(full_mask.sum()) - model.n_params, 1)
    noise_var = float(est.residuals @ est.residuals) / dof
    _check_pd(est.ellipsoid.shape)
    if np.sqrt(noise_var) > _MAX_NOISE_RATIO * est.ellipsoid.radius:
        raise FitError(f"the samples do not lie on an ellipsoid: their scatter is "
                       f"{100 * np.sqrt(noise_var) / est.ellipsoid.radius:.0f} % of its radius",
                       "move away from steel and electronics, check the sensor, and collect again")
    cov_n = covariance(est, noise_var)
    return _Candidate(est, full_mask, cov_n, noise_var,
                      select.worst_relative_std(cov_n, est.ellipsoid))


def _robust_start(x_n: NDArray[np.float64], terms: NDArray[np.float64] | None, model: ShapeModel,
                  noise_var_n: float | None, use_robust: bool) -> tuple[Ellipsoid, NDArray[np.bool_]]:
    """ALS (else sphere) start and its inliers, re-estimated on the inliers of its own residuals
    (cheap: it is linear). Without this, many gross outliers drag ML into a wrong minimum."""
    e = _estimate(x_n, terms, "ml", model, noise_var_n)
    mask = np.ones(len(x_n), dtype=bool)
    for _ in range(MAX_ROUNDS if use_robust else 0):
        new = inlier_mask(distances(x_n, e), mask, _RESIDUAL_FLOOR * e.radius)
        if np.array_equal(new, mask) or new.sum() < MIN_SAMPLES[model.name]:
            break
        mask = new
        e = _estimate(x_n[mask], None, "ml", model, noise_var_n)
    return e, mask


def _check_extent(e: Ellipsoid) -> None:
    """A radius or offset many times the samples' own spread: they are too flat to place a centre."""
    if not (e.radius <= _MAX_EXTENT and np.linalg.norm(e.offset) <= _MAX_EXTENT):
        raise InsufficientCoverageError("the samples are too flat to locate the centre of the field sphere",
                                        _COVERAGE_HINT)


def _check_pd(w: NDArray[np.float64]) -> None:
    symmetric_sqrt(w @ w)  # raises NotPositiveDefiniteError unless W is non-singular
    if np.linalg.eigvalsh(w)[0] <= 0:
        raise NotPositiveDefiniteError("the fitted matrix is not positive definite",
                                       "collect samples over more orientations")


def _raise_coverage(x_n: NDArray[np.float64], last: _Candidate | None, n: int) -> None:
    e = last.fit.ellipsoid if last is not None else None
    if e is None:
        try:
            e = fit_sphere(x_n)
        except NotPositiveDefiniteError:
            e = Ellipsoid(np.zeros(3), np.eye(3))
    y = (x_n - e.offset) @ e.shape
    missing = missing_directions(y / np.linalg.norm(y, axis=1)[:, None])
    detail = f" (best model still uncertain by {100 * last.worst_rel:.0f} %)" if last is not None else ""
    raise InsufficientCoverageError(
        f"the {n} samples do not cover enough directions to calibrate{detail}; missing directions: "
        f"{describe(missing)}", _COVERAGE_HINT, missing)


def _result(c: _Candidate, x: NDArray[np.float64], x_all: NDArray[np.float64], finite: NDArray[np.bool_],
            norm: Normalisation, field_strength: float | None, method: str, inclination_deg: float) -> FitResult:
    e_n = c.fit.ellipsoid
    if method == "ml" and c.fit.model.held_radius is None:
        # first-order curvature bias of orthogonal-distance fits: E|r u + e| ≈ r + σ²/r
        semi = np.linalg.inv(e_n.shape)
        semi -= c.noise_var_n / e_n.radius * np.eye(3)
        e_n = Ellipsoid(e_n.offset, np.linalg.inv(0.5 * (semi + semi.T)))
    e = norm.restore(e_n)
    radius = e.radius
    h_ut = field_strength if field_strength is not None else radius
    cal = Calibration(e.offset, h_ut * 0.5 * (e.shape + e.shape.T), h_ut)
    _check_pd(cal.matrix)
    scale = np.r_[np.full(3, norm.scale), np.full(6, h_ut / norm.scale)]
    cov = c.cov_n * np.outer(scale, scale)
    inliers = np.zeros(len(x_all), dtype=bool)
    inliers[np.flatnonzero(finite)[c.mask]] = True
    # A (x − b) on component rows (3, N): a (N, 3) @ (3, 3) product is BLAS-bound and slower
    v = np.ascontiguousarray(x[c.mask].T) - cal.offset[:, None]
    y = np.array([cal.matrix[i, 0] * v[0] + cal.matrix[i, 1] * v[1] + cal.matrix[i, 2] * v[2] for i in range(3)])
    norm_y = np.sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2])
    mag = norm_y - h_ut
    return FitResult(
        calibration=cal,
        method=method,
        model=c.fit.model.name,
        residual_rms=float(np.sqrt(np.mean(mag**2))),
        offset_std=np.sqrt(np.maximum(np.diag(cov)[:3], 0.0)),
        covariance=cov,
        heading_error_deg=quality.heading_error_deg(cal, cov, inclination_deg),
        inliers=inliers,
        n_nonfinite=int((~finite).sum()),
        noise_std=float(np.sqrt(c.noise_var_n) * norm.scale),
        fitted_radius=radius,
        radius_held=c.fit.model.held_radius is not None,
        worst_relative_std=c.worst_rel,
        missing_directions=missing_directions((y / norm_y).T),
        iterations=c.fit.iterations,
    )
