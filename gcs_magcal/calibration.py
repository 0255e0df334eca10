"""The calibration model: ``corrected = A @ (raw - b)``.

This is the seed chapter's error model Ĥ = A_d h + b + ε (eq. 3.7) inverted: the sensor sees
the true field h distorted by A_d (scale, non-orthogonality, soft iron) and shifted by the
combined bias b, so the fitter returns b and A = H · Q^{1/2} with Q from the ellipsoid
constraint (eq. 3.12, (Ĥ − b)ᵀ Q (Ĥ − b) = 1 after normalising by H²). A is symmetric positive
definite (the unique SPD root, so no rotation is introduced relative to the sensor axes), and
|A (raw − b)| ≈ H on the calibrated sphere. The seed's normalised matrix ("n.u.", Figure 5.39)
is A / H.

All fields are in microtesla (1 µT = 10 mG = 0.01 G).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

_BLOCK = 4096  # samples corrected at once (see Calibration.correct)


@dataclass(frozen=True, eq=False)
class Calibration:
    """Hard-iron offset ``offset`` (b, µT), soft-iron matrix ``matrix`` (A) and field strength H (µT)."""

    offset: NDArray[np.float64]
    matrix: NDArray[np.float64]
    field_strength: float

    def __post_init__(self) -> None:
        offset = np.asarray(self.offset, dtype=float).reshape(3)
        matrix = np.asarray(self.matrix, dtype=float).reshape(3, 3)
        if not (np.all(np.isfinite(offset)) and np.all(np.isfinite(matrix))):
            raise ValueError("calibration offset and matrix must be finite")
        object.__setattr__(self, "offset", offset)
        object.__setattr__(self, "matrix", matrix)
        object.__setattr__(self, "field_strength", float(self.field_strength))

    @classmethod
    def identity(cls, field_strength: float = 50.0) -> Calibration:
        """No correction: b = 0, A = I."""
        return cls(np.zeros(3), np.eye(3), field_strength)

    def correct(self, raw_ut: ArrayLike) -> NDArray[np.float64]:
        """Map raw readings (N, 3) or (3,) to the corrected field: A (raw − b)."""
        raw = np.asarray(raw_ut, dtype=float)
        if raw.ndim != 2 or len(raw) <= _BLOCK:
            return (raw - self.offset) @ self.matrix.T
        # a long session's samples in blocks: one BLAS product over all of them is several times
        # slower on a busy machine (its threads wait for cores; its temporaries are fresh memory)
        out = np.empty_like(raw)
        for start in range(0, len(raw), _BLOCK):
            np.matmul(raw[start:start + _BLOCK] - self.offset, self.matrix.T, out=out[start:start + _BLOCK])
        return out

    def uncorrect(self, corrected_ut: ArrayLike) -> NDArray[np.float64]:
        """Inverse of :meth:`correct`: raw = A⁻¹ corrected + b."""
        corrected = np.asarray(corrected_ut, dtype=float)
        return np.linalg.solve(self.matrix, corrected.T).T + self.offset

    @property
    def normalized_matrix(self) -> NDArray[np.float64]:
        """A / H, the seed's normalised matrix (n.u.)."""
        return self.matrix / self.field_strength

    def to_dict(self) -> dict[str, Any]:
        return {
            "offset_ut": self.offset.tolist(),
            "matrix": self.matrix.tolist(),
            "field_strength_ut": self.field_strength,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Calibration:
        return cls(
            np.asarray(data["offset_ut"], dtype=float),
            np.asarray(data["matrix"], dtype=float),
            float(data["field_strength_ut"]),
        )
