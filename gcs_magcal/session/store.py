"""Where sessions live on disk.

Each live session gets a folder ``<sessions dir>/<UTC time>-<autopilot or "session">/`` holding
``session.tlog`` (every frame received and sent, written as it arrives by the link's
TlogWriter, so a crash or a lost link loses at most the last second) and, at the end,
``report.json``. The sessions dir is ``$GCS_MAGCAL_SESSIONS_DIR`` if set, else
``~/.local/share/gcs-magcal/sessions`` (beside the upload module's ``backups``).
"""

from __future__ import annotations

import datetime as dt
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

SESSIONS_DIR_ENV = "GCS_MAGCAL_SESSIONS_DIR"
TLOG_NAME = "session.tlog"
REPORT_NAME = "report.json"


def default_sessions_dir() -> Path:
    env = os.environ.get(SESSIONS_DIR_ENV)
    return Path(env).expanduser() if env else Path.home() / ".local" / "share" / "gcs-magcal" / "sessions"


def new_session_dir(base: Path | None = None, label: str = "session") -> Path:
    """A fresh, uniquely named folder for one session (created)."""
    base = Path(base) if base is not None else default_sessions_dir()
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    for n in range(1000):
        path = base / (f"{stamp}-{label}" if n == 0 else f"{stamp}-{label}-{n}")
        try:
            path.mkdir(parents=True, exist_ok=False)
            return path
        except FileExistsError:
            continue
    raise RuntimeError(f"cannot create a session folder under {base}")


def write_report(folder: Path, report: Mapping[str, Any]) -> Path:
    path = Path(folder) / REPORT_NAME
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    tmp.replace(path)
    return path
