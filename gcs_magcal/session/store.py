"""Where sessions live on disk.

Each live session gets a folder ``<sessions dir>/<UTC time>-<autopilot or "session">/`` holding
``session.tlog`` (every frame received and sent, written as it arrives by the link's
TlogWriter, so a crash or a lost link loses at most the last second) and, at the end,
``report.json``. The sessions dir is ``$GCS_MAGCAL_SESSIONS_DIR`` if set, else
``~/.local/share/gcs-magcal/sessions`` (beside the upload module's ``backups``).

A resumed session's folder also holds ``resumed_from.json``: the tlogs of every earlier session
of the chain, oldest first. Each session's tlog keeps only its own frames (nothing is copied),
so resuming re-reads the whole chain (:func:`resume_chain`) and a resume of a resume loses no
sample. Paths are stored relative to the folder as well, so a sessions dir moved as a whole
still resumes.

Exports (:func:`export_plan`) write an upload plan as the parameter files other ground
stations load (Mission Planner ``.param``, QGroundControl ``.params``).
"""

from __future__ import annotations

import datetime as dt
import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from gcs_magcal.errors import InputError

SESSIONS_DIR_ENV = "GCS_MAGCAL_SESSIONS_DIR"
TLOG_NAME = "session.tlog"
REPORT_NAME = "report.json"
CHAIN_NAME = "resumed_from.json"


class ResumeError(InputError):
    """A session that cannot be resumed without losing samples."""


class ExportError(InputError):
    """An export file that cannot be written."""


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


def resume_chain(tlog: Path) -> list[Path]:
    """Every tlog a resume of ``tlog`` re-reads, oldest first, ending with ``tlog`` itself.

    ``tlog`` is a session's ``session.tlog`` (its folder's ``resumed_from.json`` lists the
    earlier ones) or any other recording (then it stands alone). A missing earlier tlog is an
    error rather than a silently smaller sample set.
    """
    tlog = Path(tlog)
    chain_file = tlog.parent / CHAIN_NAME
    if tlog.name != TLOG_NAME or not chain_file.exists():
        return [tlog]
    try:
        entries = json.loads(chain_file.read_text())["tlogs"]
        earlier = [(Path(e["path"]), Path(e["relative"])) for e in entries]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ResumeError(f"{chain_file} is unreadable ({err}), so the sessions {tlog} continues are unknown",
                          hint=f"repair {chain_file}, or delete it to resume from {tlog} alone") from None
    chain = []
    for absolute, relative in earlier:
        found = next((p for p in (Path(os.path.normpath(tlog.parent / relative)), absolute) if p.is_file()), None)
        if found is None:
            raise ResumeError(f"{tlog} continues the session in {absolute}, which is missing: resuming without "
                              f"it would lose its samples",
                              hint=f"put that session folder back where it was, or delete {chain_file} to resume "
                                   f"from {tlog} alone")
        chain.append(found)
    return [*chain, tlog]


def write_chain(folder: Path, tlogs: Sequence[Path]) -> Path:
    """Record in ``folder`` that its session continues ``tlogs`` (oldest first)."""
    folder = Path(folder)
    entries = [{"path": str(Path(t).resolve()), "relative": os.path.relpath(Path(t).resolve(), folder.resolve())}
               for t in tlogs]
    path = folder / CHAIN_NAME
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"tlogs": entries}, indent=2) + "\n")
    tmp.replace(path)
    return path


def check_export_path(path: Path) -> Path:
    """Fail early (before any session work) when an export file could not be written."""
    path = Path(path)
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if path.is_dir() or not parent.is_dir() or not os.access(parent, os.W_OK) or (
            path.exists() and not os.access(path, os.W_OK)):
        raise ExportError(f"cannot write the export file {path}",
                          hint="give a file path in a folder you can write to")
    return path


def export_plan(plan: Any, *, param_path: Path | None = None, qgc_path: Path | None = None,
                target_system: int = 1, target_component: int = 1) -> dict[str, str]:
    """Write ``plan`` (an :class:`~gcs_magcal.upload.plan.UploadPlan`) as a Mission Planner
    ``.param`` and/or a QGroundControl ``.params`` file; returns ``{"param"|"qgc": path}``."""
    from gcs_magcal.upload.export import export_mission_planner, export_qgc

    written: dict[str, str] = {}
    writers = {"param": (param_path, lambda path: export_mission_planner(path, plan)),
               "qgc": (qgc_path, lambda path: export_qgc(path, plan, target_system=target_system,
                                                         target_component=target_component))}
    for kind, (path, write) in writers.items():
        if path is None:
            continue
        try:
            written[kind] = str(write(Path(path)))
        except OSError as err:
            raise ExportError(f"cannot write the export file {path} ({err.strerror or err})",
                              hint="give a file path in a folder you can write to") from None
    return written
