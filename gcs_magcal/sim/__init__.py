"""A simulated ArduPilot or PX4 vehicle on real MAVLink links (team brief §3).

``SimVehicle`` speaks MAVLink 2 over TCP, UDP and a pseudo-terminal, streams each firmware's
magnetometer messages from a seeded truth (seed eq. 3.6 error model, IGRF field), answers the
parameter protocol the way each firmware does, and injects link and sensor faults on demand.
"""

from gcs_magcal.sim.transport import FaultConfig
from gcs_magcal.sim.vehicle import SimVehicle

__all__ = ["FaultConfig", "SimVehicle"]
