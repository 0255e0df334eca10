"""FitResult: a calibration and everything known about how far to trust it."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs_magcal.calibration import Calibration


@dataclass(frozen=True, eq=False)
class FitResult:
    """Outcome of :func:`gcs_magcal.fit.fit`.

    ``covariance`` is 9 × 9 in the order (b_x, b_y, b_z, A_xx, A_yy, A_zz, A_xy, A_xz, A_yz), µT²
    for b and dimensionless for A (A = H·W with H held fixed); parameters the model does not fit
    (and the scale direction when the radius is held) have zero variance. ``residual_rms`` is of
    |corrected| − H over the inliers; ``noise_std`` the RMS orthogonal distance (σ̂, µT);
    ``fitted_radius`` the raw ellipsoid's mean radius det(W)^(−1/3) before anchoring to H.
    """

    calibration: Calibration
    method: str
    model: str
    residual_rms: float
    offset_std: NDArray[np.float64]
    covariance: NDArray[np.float64]
    heading_error_deg: float
    inliers: NDArray[np.bool_]
    n_nonfinite: int
    noise_std: float
    fitted_radius: float
    radius_held: bool = False  # the raw radius was held at the given field strength
    worst_relative_std: float = 0.0  # the figure model selection compares with its limit
    missing_directions: tuple[str, ...] = field(default_factory=tuple)
    iterations: int = 0
    kept_parameters: tuple[str, ...] = ()  # taken from a prior calibration (fit_from_current), in words

    @property
    def matrix_std(self) -> NDArray[np.float64]:
        """1σ of A's entries (3 × 3, symmetric; 0 where the model does not fit one), from the covariance."""
        sd = np.sqrt(np.maximum(np.diag(self.covariance)[3:9], 0.0))
        return np.array([[sd[0], sd[3], sd[4]], [sd[3], sd[1], sd[5]], [sd[4], sd[5], sd[2]]])

    @property
    def n_used(self) -> int:
        """Inlier samples the calibration rests on."""
        return int(self.inliers.sum())

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary (the CLI's --json report uses these names)."""
        return {
            "method": self.method,
            "model": self.model,
            "radius_held": self.radius_held,
            **self.calibration.to_dict(),
            "residual_rms_ut": self.residual_rms,
            "offset_std_ut": self.offset_std.tolist(),
            "matrix_std": self.matrix_std.tolist(),
            "heading_error_deg": self.heading_error_deg,
            "noise_std_ut": self.noise_std,
            "fitted_radius_ut": self.fitted_radius,
            "samples": len(self.inliers),
            "inliers": self.n_used,
            "n_nonfinite": self.n_nonfinite,
            "worst_relative_std": self.worst_relative_std,
            "missing_directions": list(self.missing_directions),
        }
