"""Parameter files: Mission Planner / MAVProxy ``.param`` (``NAME,value`` or ``NAME value``) and
QGroundControl ``.params`` (tab-separated vehicle id, component id, name, value, type), as
backups, exports and ``--params FILE`` hold them."""

from __future__ import annotations

import math
from pathlib import Path

from gcs_magcal.errors import InputError


class ParamFileError(InputError):
    """A parameter file that cannot be read."""


def read_param_file(path: Path) -> dict[str, float]:
    """Parameters from a Mission Planner ``.param`` or QGroundControl ``.params`` file, in file order."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise ParamFileError(f"cannot read parameter file {path}: {err}",
                             hint="give the path of a .param file written by gcs-magcal or Mission Planner") from err
    values: dict[str, float] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split("\t") if "\t" in line else line.replace(",", " ").split()
        fields = [f.strip() for f in fields if f.strip()]
        if len(fields) >= 4 and fields[0].isdigit() and fields[1].isdigit():  # QGC: sys comp name value type
            name, text_value = fields[2], fields[3]
        elif len(fields) >= 2:
            name, text_value = fields[0], fields[1]
        else:
            raise ParamFileError(f"{path}, line {number}: expected NAME,value but found {line!r}",
                                 hint="each line of a .param file is NAME,value; comments start with #")
        try:
            value = float(text_value)
        except ValueError:
            value = math.nan
        if not math.isfinite(value) or not name.isascii() or len(name) > 16:
            raise ParamFileError(f"{path}, line {number}: {line!r} is not a valid parameter and value",
                                 hint="parameter names are at most 16 ASCII characters and values are numbers")
        values[name] = value
    if not values:
        raise ParamFileError(f"{path} holds no parameters", hint="check that this is the right file")
    return values
