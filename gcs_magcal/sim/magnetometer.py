"""One simulated magnetometer: the seed chapter's complete error model (eq. 3.6).

    Ĥ = S · M · (A_s · h + b_h) + b_s + ε                                      (3.6)
      = A_d · h + b + ε,   A_d = S M A_s,   b = S M b_h + b_s                   (3.7)

with h the true field in the sensor's axes, S = diag(s) the scale factors, M = N⁻¹ the
non-orthogonality correction of the sensor's axis directions N, A_s the (symmetric) soft iron,
b_h the hard iron, b_s the sensor offset and ε white Gaussian noise (σ per axis). The sensor is
mounted with R_mount (sensor → body, :func:`~gcs_magcal.sim.frames.sensor_rotation`), so it
sees h = R_mountᵀ · h_body. Readings clip at ±range (saturation).

All fields in µT.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from gcs_magcal.calibration import Calibration
from gcs_magcal.sim.frames import sensor_rotation


class Magnetometer:
    """A compass chip on the vehicle, built from one compass entry of the truth dict."""

    def __init__(self, spec: Mapping[str, Any], rng: np.random.Generator) -> None:
        self.device_id = int(spec["device_id"])
        self.orientation = int(spec.get("orientation", 0))
        # the physical mounting (truth ``mount_matrix``, set by complete_truth from the autopilot's
        # enum); what the firmware is told (COMPASS_ORIENTn / CAL_MAGn_ROT) may differ
        mount = spec.get("mount_matrix")
        self.r_mount = sensor_rotation(self.orientation) if mount is None else np.asarray(mount, dtype=float)
        self.scale = np.asarray(spec["scale"], dtype=float).reshape(3)
        self.nonorthogonality = np.asarray(spec["nonorthogonality"], dtype=float).reshape(3, 3)
        self.soft_iron = np.asarray(spec["soft_iron"], dtype=float).reshape(3, 3)
        self.hard_iron_ut = np.asarray(spec["hard_iron_ut"], dtype=float).reshape(3)
        self.sensor_offset_ut = np.asarray(spec["sensor_offset_ut"], dtype=float).reshape(3)
        self.noise_std_ut = float(spec.get("noise_std_ut", 0.0))
        self.range_ut = float(spec.get("range_ut", 1600.0))
        #: the field the motor / battery current adds at the compass, body axes, per amp (truth
        #: ``motor_mg_per_a``): h_body + k · I, before the chip's distortion (SITL does the same)
        self.motor_ut_per_a = np.asarray(spec.get("motor_mg_per_a", (0.0, 0.0, 0.0)), dtype=float).reshape(3) / 10.0
        sm = np.diag(self.scale) @ self.nonorthogonality
        #: eq. 3.7 in sensor axes: Ĥ = A_d h + b
        self.distortion = sm @ self.soft_iron
        self.bias_ut = sm @ self.hard_iron_ut + self.sensor_offset_ut
        self._rng = rng
        self._stuck_axis: int | None = None

    def read(self, field_body_ut: ArrayLike, current_a: float = 0.0) -> NDArray[np.float64]:
        """One reading in sensor axes (µT) for the true field in body axes and the battery current."""
        h_sensor = self.r_mount.T @ (np.asarray(field_body_ut, dtype=float) + self.motor_ut_per_a * current_a)
        reading = self.distortion @ h_sensor + self.bias_ut
        if self.noise_std_ut > 0.0:
            reading = reading + self._rng.normal(0.0, self.noise_std_ut, 3)
        reading = np.clip(reading, -self.range_ut, self.range_ut)
        if self._stuck_axis is not None:
            reading[self._stuck_axis] = self.range_ut
        return reading

    def saturate(self, axis: int | None) -> None:
        """Pin one axis (0..2) at +range, as a chip driven past full scale does; None releases it."""
        if axis is not None and axis not in (0, 1, 2):
            raise ValueError(f"axis must be 0, 1 or 2, not {axis}")
        self._stuck_axis = axis

    def calibration(self, frame: str, field_strength_ut: float) -> Calibration:
        """The symmetric calibration that maps this chip's readings back onto the true sphere.

        frame "sensor" (PX4 fits SCALED_IMU axes) or "body" (ArduPilot fits after
        COMPASS_ORIENT): in body axes the model is raw_body = R A_d Rᵀ h_body + R b. With
        D the distortion in that frame, Q = D⁻ᵀ D⁻¹ (seed eq. 3.11) and A = Q^{1/2} (the SPD
        root), |A (raw − b)| = |h| exactly; A·D is then a rotation (the part of
        non-orthogonality no magnitude-only fit can see, :meth:`residual_rotation_deg`).
        """
        d, b = self._frame(frame)
        d_inv = np.linalg.inv(d)
        eigval, eigvec = np.linalg.eigh(d_inv.T @ d_inv)
        a = eigvec @ np.diag(np.sqrt(eigval)) @ eigvec.T
        return Calibration(b, 0.5 * (a + a.T), field_strength_ut)

    def residual_rotation_deg(self, frame: str) -> float:
        """Angle of the rotation A·D left over by the symmetric calibration (degrees)."""
        d, _ = self._frame(frame)
        u = self.calibration(frame, 1.0).matrix @ d
        return float(np.degrees(np.arccos(np.clip((np.trace(u) - 1.0) / 2.0, -1.0, 1.0))))

    def _frame(self, frame: str) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if frame == "sensor":
            return self.distortion, self.bias_ut
        if frame == "body":
            return self.r_mount @ self.distortion @ self.r_mount.T, self.r_mount @ self.bias_ut
        raise ValueError(f"frame must be 'sensor' or 'body', not {frame!r}")
