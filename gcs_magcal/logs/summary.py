"""What the first pass over a recording learnt (:class:`Recording`), and the rule that keeps a
simulator's own parameters out of everything the tool reads."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

_SIMULATOR_PREFIX = "SIM_"


def is_simulator_param(name: str) -> bool:
    """ArduPilot SITL's own parameters (``SIM_*``: the simulator's truth, not the vehicle's):
    the readers leave them out, so nothing outside ``gcs_magcal.sim`` ever reads them."""
    return name.startswith(_SIMULATOR_PREFIX)


def is_simulator_message(msg: Any) -> bool:
    """A PARAM_VALUE / PARAM_SET of a simulator parameter (see :func:`is_simulator_param`)."""
    name = getattr(msg, "param_id", None)
    if isinstance(name, bytes):
        name = name.decode("ascii", "replace")
    return isinstance(name, str) and is_simulator_param(name)


@dataclass
class Recording:
    """What the first pass learnt about a recording."""

    path: Path
    kind: str  # "tlog" | "dataflash"
    firmware: Any
    params: dict[str, float]  # the values in force at the end (the file's, updated by the log's)
    instances: set[int] = field(default_factory=set)  # magnetometer stream indices seen
    params_complete: bool = False  # the recording holds the vehicle's whole parameter list
    params_in_log: int = 0  # parameters the recording itself carried (PARAM_VALUE / PARM names)
    params_file: Path | None = None  # --params FILE
    initial_params: dict[str, float] = field(default_factory=dict)  # in force from the start (the file's)
    target_system: int = 0  # the vehicle's MAVLink system id (tlogs)
    target_component: int = 0
    damaged: int = 0  # damaged stretches skipped (resynchronisations, bad frames, reader complaints)
    #: the reader's own walk of the file from the first pass, reused by the second (tlogs)
    record_index: Any = field(default=None, repr=False, compare=False)

    @property
    def autopilot(self) -> str:
        return self.firmware.name

    @property
    def has_param_download(self) -> bool:
        """The recording itself carries parameters (a download, or PARM rows)."""
        return self.params_in_log > 0

    def decoder_firmware(self) -> Any:
        """The firmware mapping bound to this vehicle's parameter list (identity defaults for the
        calibration parameters its generation lacks, when the list is complete)."""
        bind = getattr(self.firmware, "for_vehicle", None)
        return bind(self.params, complete=self.params_complete) if bind is not None else self.firmware

    def describe(self) -> dict[str, Any]:
        """The report's ``recording`` entry: what was read and what was skipped."""
        return {"format": self.kind, "parameters_in_log": self.params_in_log,
                "parameter_list_complete": self.params_complete,
                "params_file": None if self.params_file is None else str(self.params_file),
                "damaged_stretches_skipped": self.damaged}
