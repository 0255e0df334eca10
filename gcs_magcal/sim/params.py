"""Parameter storage shared by both firmware personalities: names, types, values, persistence.

The store only keeps values; each firmware's own protocol module (params_ardupilot,
params_px4) decides how a PARAM_SET is converted, echoed and when it takes effect.
Persistence is a JSON file ``{"autopilot": ..., "params": {name: value}}`` rewritten after
every change, so a restarted vehicle boots with the values last set (like EEPROM/FRAM).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

# MAV_PARAM_TYPE values
UINT8, INT8, UINT16, INT16, UINT32, INT32, REAL32 = 1, 2, 3, 4, 5, 6, 9

INT_RANGES = {UINT8: (0, 255), INT8: (-128, 127), UINT16: (0, 65535), INT16: (-32768, 32767),
              UINT32: (0, 2**32 - 1), INT32: (-(2**31), 2**31 - 1)}


class ParamStore:
    """Ordered parameters with their MAV_PARAM_TYPE; optionally persisted to ``path``."""

    def __init__(self, autopilot: str, table: Iterable[tuple[str, int, float]],
                 path: str | Path | None = None, hidden: Iterable[str] = ()) -> None:
        self.autopilot = autopilot
        self.types: dict[str, int] = {}
        self.values: dict[str, float] = {}
        for name, ptype, default in table:
            if len(name) > 16:
                raise ValueError(f"parameter name {name!r} is longer than 16 characters")
            self.types[name] = ptype
            self.values[name] = float(default)
        self.hidden = frozenset(hidden)
        self.listed = [name for name in self.values if name not in self.hidden]
        self._index = {name: i for i, name in enumerate(self.listed)}
        self.path = Path(path) if path is not None else None
        self._loaded: set[str] = set()  # names whose value came from the saved file
        if self.path is not None and self.path.exists():
            self._load()

    def __contains__(self, name: str) -> bool:
        return name in self.values

    def index(self, name: str) -> int | None:
        """Position in the parameter list, None for a parameter readable only by name."""
        return self._index.get(name)

    @property
    def count(self) -> int:
        return len(self.listed)

    def set_initial(self, values: Mapping[str, float]) -> None:
        """Overlay boot values (truth's current calibration) unless a saved file already has them."""
        for name, value in values.items():
            if name not in self.values:
                raise KeyError(f"truth sets unknown parameter {name}")
            if name not in self._loaded:
                self.values[name] = float(value)

    def store(self, name: str, value: float) -> None:
        self.values[name] = float(value)
        self._save()

    def _load(self) -> None:
        data = json.loads(self.path.read_text(encoding="utf-8"))
        if data.get("autopilot") != self.autopilot:
            raise ValueError(f"{self.path} holds {data.get('autopilot')} parameters, not {self.autopilot}")
        self._loaded = {name for name in data.get("params", {}) if name in self.values}
        for name in self._loaded:
            self.values[name] = float(data["params"][name])

    def _save(self) -> None:
        if self.path is None:
            return
        tmp = self.path.with_suffix(self.path.suffix + ".tmp")
        tmp.write_text(json.dumps({"autopilot": self.autopilot, "params": self.values}, indent=1), encoding="utf-8")
        os.replace(tmp, self.path)

    def save_all(self) -> None:
        self._save()


def c_cast(value: float, ptype: int) -> float:
    """ArduPilot AP_Param::set_float: ints get value ± 0.01 truncated, clamped to the type's range."""
    if ptype == REAL32:
        return float(np.float32(value))  # stored as a C float
    lo, hi = INT_RANGES[ptype]
    nudged = value + (0.01 if value >= 0 else -0.01)
    return float(min(hi, max(lo, math.trunc(nudged))))


def param_name(param_id: str | bytes) -> str:
    """The name in a PARAM_* message's 16-char id (NUL-padded, not terminated when 16 long)."""
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return param_id.split("\x00", 1)[0]
