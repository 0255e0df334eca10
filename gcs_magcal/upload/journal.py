"""The write journal: a ``<backup>.pending`` file that exists exactly while an upload is unfinished.

It is created (atomically, after the backup) before the first PARAM_SET and rewritten after every
parameter whose state changes; it is removed only when the upload is complete and read back, or
fully rolled back. So if the tool is killed, the link dies for good or the laptop's battery runs
out, the next run finds the journal (:func:`find_interrupted`) and tells the pilot which
parameters may be half-written and how to put the backup back.
"""

from __future__ import annotations

import datetime as dt
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from gcs_magcal.upload.backup import default_backup_dir

SUFFIX = ".pending"


def journal_path(backup_path: Path) -> Path:
    backup_path = Path(backup_path)
    return backup_path.with_name(backup_path.name + SUFFIX)


class Journal:
    """The pending-write record of one upload."""

    def __init__(self, backup_path: Path, *, url: str | None, autopilot: str, target_system: int,
                 old: Mapping[str, float | None], new: Mapping[str, float]) -> None:
        self.path = journal_path(backup_path)
        self._data = {
            "backup": str(Path(backup_path).resolve()),
            "url": url,
            "autopilot": autopilot,
            "target_system": target_system,
            "started": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "phase": "writing",
            "old": dict(old),
            "new": dict(new),
            "states": {name: "old" for name in new},
        }
        self._save()

    def update(self, states: Mapping[str, str], phase: str | None = None) -> None:
        """Record per-parameter states ("old" / "new" / "unknown") and the phase."""
        self._data["states"].update(states)
        if phase:
            self._data["phase"] = phase
        self._save()

    def finish(self) -> None:
        """The upload ended in a known, consistent state: remove the journal."""
        self.path.unlink(missing_ok=True)

    def _save(self) -> None:
        tmp = self.path.with_name(self.path.name + ".tmp")
        with open(tmp, "w", encoding="utf-8") as out:
            json.dump(self._data, out, indent=1)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, self.path)


@dataclass(frozen=True)
class InterruptedUpload:
    """An upload that never finished, found on disk."""

    journal_path: Path
    backup_path: Path
    url: str | None
    started: str
    phase: str
    states: dict[str, str]

    @property
    def uncertain(self) -> list[str]:
        """Parameters that may hold the new value (written or unknown)."""
        return [n for n, s in self.states.items() if s != "old"]

    def message(self) -> str:
        """What happened and what to do, for the pilot."""
        names = ", ".join(self.uncertain) or "none confirmed yet"
        return (f"an upload started {self.started} via {self.url or 'an unknown link'} did not finish "
                f"(stopped while {self.phase}); these parameters may hold new values: {names}. "
                f"To put the vehicle back as it was, run: gcs-magcal restore URL {self.backup_path} "
                f"— or calibrate again and upload a complete calibration.")


def find_interrupted(directory: Path | None = None) -> list[InterruptedUpload]:
    """Every unfinished upload journal in ``directory`` (default: the backup directory), oldest first."""
    directory = Path(directory) if directory is not None else default_backup_dir()
    if not directory.is_dir():
        return []
    found = []
    for path in sorted(directory.glob(f"*{SUFFIX}")):
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            found.append(InterruptedUpload(path, Path(data["backup"]), data.get("url"), data.get("started", "?"),
                                           data.get("phase", "?"), dict(data.get("states", {}))))
        except (OSError, ValueError, KeyError, TypeError):
            # A journal we cannot parse still means an unfinished upload: report it, never hide it.
            backup = path.with_name(path.name[: -len(SUFFIX)])
            found.append(InterruptedUpload(path, backup, None, "?", "unreadable journal", {}))
    return found


def clear_for_backup(backup_path: Path) -> bool:
    """Remove the journal of ``backup_path`` (after a successful restore); True if one existed."""
    path = journal_path(backup_path)
    existed = path.exists()
    path.unlink(missing_ok=True)
    return existed
