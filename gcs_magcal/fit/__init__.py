"""PLACEHOLDER until the fitter lands (issue 2): a plain sphere fit with the public contract."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcs_magcal.calibration import Calibration


@dataclass
class FitResult:
    calibration: Calibration
    residual_rms: float
    offset_std: np.ndarray
    inliers: np.ndarray


def fit(samples_ut, field_strength=None, model="auto") -> FitResult:
    x = np.asarray(samples_ut, dtype=float)
    ok = np.all(np.isfinite(x), axis=1)
    p = x[ok]
    G = np.c_[2 * p, np.ones(len(p))]
    sol = np.linalg.lstsq(G, (p**2).sum(1), rcond=None)[0]
    c = sol[:3]
    r = float(np.sqrt(sol[3] + c @ c))
    H = field_strength or r
    cal = Calibration(c, np.eye(3) * H / r, H)
    res = np.linalg.norm(cal.correct(p), axis=1) - H
    return FitResult(cal, float(np.sqrt(np.mean(res**2))), np.zeros(3), ok)
