"""Export a calibration as parameter files other ground stations load.

* Mission Planner / MAVProxy ``.param``: ``NAME,value`` lines, ``#`` comments
  (Config → Full Parameter List → Load from file; MAVProxy ``param load``).
* QGroundControl ``.params``: a ``#`` header, then one tab-separated line per parameter:
  vehicle id, component id, name, value, MAV_PARAM_TYPE (Parameters → Tools → Load from file).

Values are those of the upload plan (firmware names, signs, units), so an exported file loaded
by hand gives exactly what ``gcs-magcal`` would have written. Loading a file by hand skips the
ArduPilot dev-id save (:mod:`gcs_magcal.upload.plan`), which the header says.
"""

from __future__ import annotations

import datetime as dt
from pathlib import Path

from gcs_magcal.upload.backup import format_value, write_param_file
from gcs_magcal.upload.plan import UploadPlan

_STACK = {"ardupilot": "ArduPilot", "px4": "PX4"}


def _header(plan: UploadPlan) -> list[str]:
    lines = [f"gcs-magcal compass calibration for {_STACK.get(plan.autopilot, plan.autopilot)}",
             f"exported {dt.datetime.now(dt.UTC):%Y-%m-%dT%H:%M:%SZ}"]
    if plan.commands:
        lines.append("loading this file by hand does not save COMPASS_DEV_ID; if the vehicle then reports "
                     "'Compass not calibrated', upload with gcs-magcal instead (it saves the device ids)")
    return lines


def export_mission_planner(path: Path, plan: UploadPlan) -> Path:
    """Write the plan's new values as a Mission Planner ``.param`` file."""
    return write_param_file(Path(path), plan.new_values, comments=_header(plan),
                            param_types={c.name: c.param_type for c in plan.changes})


def export_qgc(path: Path, plan: UploadPlan, *, target_system: int = 1, target_component: int = 1) -> Path:
    """Write the plan's new values as a QGroundControl ``.params`` file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"# {line}" for line in _header(plan)]
    lines += [f"# Onboard parameters for Vehicle {target_system}", "#",
              f"# Stack: {_STACK.get(plan.autopilot, plan.autopilot)}", "#",
              "# Vehicle-Id Component-Id Name Value Type"]
    lines += [f"{target_system}\t{target_component}\t{c.name}\t{format_value(c.new, c.param_type)}\t{c.param_type}"
              for c in plan.changes]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path
