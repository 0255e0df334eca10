"""gcs_magcal: ground-station magnetometer calibration for ArduPilot and PX4 over MAVLink."""

__version__ = "0.1.0"

from gcs_magcal.calibration import Calibration
from gcs_magcal.fit import FitResult, fit

__all__ = ["Calibration", "FitResult", "__version__", "fit"]
