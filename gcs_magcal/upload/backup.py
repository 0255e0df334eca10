"""Parameter backups in Mission Planner's ``.param`` format, and reading them back.

A backup holds, for every parameter an upload is about to touch, the value the vehicle had just
before the first write: one ``NAME,value`` line each, comments starting with ``#`` (the format
Mission Planner and MAVProxy read and write). It is written atomically (temporary file, fsync,
rename) before anything is sent, so it exists even if the tool dies during the write.

:func:`gcs_magcal.logs.param_file.read_param_file` reads them back.
"""

from __future__ import annotations

import datetime as dt
import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np

BACKUP_DIR_ENV = "GCS_MAGCAL_BACKUP_DIR"
_INT_TYPES = {1, 2, 3, 4, 5, 6, 7, 8}


def default_backup_dir() -> Path:
    """``$GCS_MAGCAL_BACKUP_DIR``, else ``~/.local/share/gcs-magcal/backups``."""
    env = os.environ.get(BACKUP_DIR_ENV)
    return Path(env) if env else Path.home() / ".local" / "share" / "gcs-magcal" / "backups"


def format_value(value: float, param_type: int | None = None) -> str:
    """A value as text: integers bare, floats as the shortest decimal that reads back as the same
    float32 (the firmware's storage), e.g. ``1.05`` rather than ``1.0499999523162842``."""
    if param_type in _INT_TYPES or (param_type is None and float(value).is_integer() and abs(value) < 2**31):
        return str(round(value))
    return str(np.float32(value))


def write_param_file(path: Path, values: Mapping[str, float], *, comments: list[str] | tuple[str, ...] = (),
                     param_types: Mapping[str, int] | None = None) -> Path:
    """Write ``values`` as a Mission Planner ``.param`` file atomically; returns ``path``."""
    types = param_types or {}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"# {c}" for c in comments] + [f"{name},{format_value(v, types.get(name))}" for name, v in values.items()]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8", newline="\n") as out:
        out.write("\n".join(lines) + "\n")
        out.flush()
        os.fsync(out.fileno())
    os.replace(tmp, path)
    return path


def write_backup(values: Mapping[str, float], *, autopilot: str, target_system: int, url: str | None = None,
                 directory: Path | None = None, param_types: Mapping[str, int] | None = None,
                 now: dt.datetime | None = None) -> Path:
    """Save the vehicle's current ``values`` to a new timestamped backup file; returns its path."""
    stamp = (now or dt.datetime.now(dt.UTC)).astimezone(dt.UTC)
    directory = Path(directory) if directory is not None else default_backup_dir()
    base = f"gcs-magcal-backup-{autopilot}-sys{target_system}-{stamp:%Y%m%d-%H%M%S}Z"
    path = directory / f"{base}.param"
    serial = 2
    while path.exists():  # two uploads in one second must not overwrite each other's backup
        path = directory / f"{base}-{serial}.param"
        serial += 1
    comments = [
        "gcs-magcal parameter backup: the values before an upload",
        f"created {stamp:%Y-%m-%dT%H:%M:%SZ}",
        f"vehicle: {autopilot}, system id {target_system}" + (f", via {url}" if url else ""),
        f"restore with: gcs-magcal restore URL {path.name}",
    ]
    return write_param_file(path, values, comments=comments, param_types=param_types)

