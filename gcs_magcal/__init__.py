"""gcs_magcal: ground-station magnetometer calibration for ArduPilot and PX4 over MAVLink."""

import os

__version__ = "0.1.0"

# Our products are small (a few thousand rows by ≤ 20 columns); OpenBLAS's worker threads only
# busy-wait on them, costing several times the CPU of one thread on a loaded machine. Set before
# numpy is first imported; a user's own setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from gcs_magcal.calibration import Calibration
from gcs_magcal.fit import FitResult, fit

__all__ = ["Calibration", "FitResult", "__version__", "fit"]
