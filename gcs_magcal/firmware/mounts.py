"""The mount in force over a log: when a compass's orientation changed, what changed it, and
whether the compass is external (which decides the parameter that sets its orientation).

ArduPilot rotates an external compass by COMPASS_ORIENTn and an internal one by
AHRS_ORIENTATION (ardupilot.md §2.1), so the mount in force needs COMPASS_EXTERNn. A log does
not always hold it (a recorder that read only the calibration parameters), and other evidence
decides then (ardupilot.md §1.6): the onboard calibrator re-fits in a new orientation
(MAG_CAL_REPORT SUCCESS with new_orientation ≠ old_orientation, saved as COMPASS_ORIENTn on
accept) only for an external compass with COMPASS_AUTO_ROT ≥ 2; it refuses an internal one
("Mag(k) internal bad orientation"). COMPASS_AUTO_ROT 3 is left out of that rule (the brief of
issue 19: with 3 the fix does not prove the compass external). PX4 says it in CAL_MAGn_ROT
itself (−1 = internal, px4-gcs-peers.md §2.1).

An orientation set mid-log changes the mount from then on, whatever set it: the onboard
calibrator's accept (ArduPilot AUTO_ROT), PX4's own calibration result, a ground station's
write, or a reboot with new parameters. :class:`MountLog` keeps each change (vehicle time,
parameter, old → new, cause) for the report; the session follows the new mount for the samples
after it (``CalibrationSession._follow_mounts``).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

#: a change this soon after the vehicle's clock started again came with the reboot
REBOOT_WINDOW_US = 20_000_000
#: COMPASS_AUTO_ROT's firmware default (HAL_COMPASS_AUTO_ROT_DEFAULT), when the log lacks it
AUTO_ROT_DEFAULT = 2
_INTERNAL_TEXT = re.compile(r"Mag\((\d+)\) internal bad orientation")


@dataclass(frozen=True)
class External:
    """Whether a compass is external (None: nothing in the log says) and which evidence decided."""

    external: bool | None
    evidence: str
    source: str = "param"  # param | onboard (the calibrator's fix or refusal) | none


@dataclass(frozen=True)
class MountChange:
    """One orientation change seen in the log."""

    stream_index: int
    param: str
    old: int
    new: int
    time_s: float | None  # vehicle time (s since boot) of the change, None if no time was seen yet
    cause: str  # onboard | onboard_px4 | reboot | write
    words: str  # what changed it, for the pilot

    def describe(self) -> str:
        when = "" if self.time_s is None else f" at {self.time_s:.1f} s"
        return f"{self.param} {self.old} → {self.new}{when}: {self.words}"


@dataclass
class MountLog:
    """Every mount change of a session, and the evidence on external compasses it gathered."""

    onboard: Any = None  # the session's OnboardLog: its results and state explain a change
    changes: list[MountChange] = field(default_factory=list)
    #: stream index → the onboard calibrator's fix that showed it external (kept across runs)
    fixed_by_onboard: dict[int, str] = field(default_factory=dict)
    _clock_us: int | None = None  # the latest vehicle time a parameter arrived at
    _rebooted_us: int | None = None  # when the vehicle's clock went back (a reboot): values read then are its

    def observe_param(self, firmware: Any, params: Mapping[str, float], name: str, value: float,
                      time_us: int | None = None) -> None:
        """A PARAM_VALUE ``name`` = ``value`` arrives; ``params`` still hold the values before it."""
        onboard = self.onboard
        self._note_onboard_fixes(firmware, params, onboard)
        if time_us is not None:
            if self._clock_us is not None and time_us + 1_000_000 < self._clock_us:
                self._rebooted_us = time_us  # the clock since boot started again
                self._clock_us = time_us
            self._clock_us = time_us if self._clock_us is None else max(self._clock_us, time_us)
        old = params.get(name)
        if old is None or int(old) == int(value) or time_us is None:
            return  # first read, no change, or before any reading (the parameters being read)
        index = self._orientation_slot(firmware, params, name)
        if index is None:
            return
        cause, words = self._cause(firmware, index, int(value), onboard)
        if cause == "write" and self._rebooted_us is not None and time_us - self._rebooted_us < REBOOT_WINDOW_US:
            cause, words = "reboot", "new values read after the vehicle rebooted (its clock started again)"
        time_s = None if time_us is None else time_us * 1e-6
        self.changes.append(MountChange(index, name, int(old), int(value), time_s, cause, words))

    def external(self, firmware: Any, params: Mapping[str, float], index: int) -> External:
        """Whether compass ``index`` is external, and the evidence that decided."""
        onboard = self.onboard
        slot = _slot(firmware, params, index)
        names = getattr(slot, "names", {}) or {}
        if firmware.name == "px4":
            param = names.get("rotation")
            value = params.get(param) if param else None
            if value is None:
                return External(None, f"{param or 'CAL_MAGn_ROT'} is not in the log", "none")
            return External(int(value) != -1, f"{param} = {int(value)}"
                            + (" (−1: internal)" if int(value) == -1 else " (≥ 0: external)"))
        param = names.get("external")
        if slot is not None and slot.external is not None:
            return External(bool(slot.external), f"{param} = {int(params[param])}")
        self._note_onboard_fixes(firmware, params, onboard)
        if index in self.fixed_by_onboard:
            return External(True, self.fixed_by_onboard[index], "onboard")
        for event in getattr(onboard, "events", []) or []:
            match = _INTERNAL_TEXT.search(getattr(event, "text", "") or "")
            if match and int(match.group(1)) == index:
                return External(False, f"the onboard calibrator said \"{match.group(0)}\"", "onboard")
        return External(None, f"{param or 'COMPASS_EXTERNn'} is not in the log and nothing else says: "
                              "taken as internal (AHRS_ORIENTATION)", "none")

    def summary(self, firmware: Any, params: Mapping[str, float], index: int) -> dict[str, Any]:
        """The report's ``rotation.mount`` object: ``external``, ``external_evidence`` and the
        ``changes`` of this compass (``param``, ``old``, ``new``, ``time_s``, ``cause``, ``words``)."""
        ext = self.external(firmware, params, index)
        return {"external": ext.external, "external_evidence": ext.evidence, "evidence_source": ext.source,
                "changes": [asdict(c) for c in self.changes if c.stream_index == index]}

    # -- evidence ---------------------------------------------------------------------------------
    def _note_onboard_fixes(self, firmware: Any, params: Mapping[str, float], onboard: Any) -> None:
        """Remember each compass the ArduPilot calibrator re-oriented (it may be cleared by a new run)."""
        if firmware.name != "ardupilot" or onboard is None:
            return
        auto_rot = params.get("COMPASS_AUTO_ROT")
        rot = AUTO_ROT_DEFAULT if auto_rot is None else int(auto_rot)
        if rot == 3:
            return
        for cid, result in (getattr(onboard, "results", {}) or {}).items():
            if result.succeeded and result.new_orientation != result.old_orientation:
                said = "COMPASS_AUTO_ROT" + (f" {rot}" if auto_rot is not None else f" not in the log, default {rot}")
                self.fixed_by_onboard.setdefault(int(cid), (
                    f"the onboard calibrator fixed its orientation ({result.old_orientation} → "
                    f"{result.new_orientation}), which it does only for an external compass ({said})"))

    @staticmethod
    def _orientation_slot(firmware: Any, params: Mapping[str, float], name: str) -> int | None:
        for slot in firmware.compass_slots(params):
            names = getattr(slot, "names", {}) or {}
            if name in (names.get("orientation"), names.get("rotation")):
                return slot.stream_index
        return None

    @staticmethod
    def _cause(firmware: Any, index: int, value: int, onboard: Any) -> tuple[str, str]:
        if onboard is not None and firmware.name == "ardupilot":
            result = (getattr(onboard, "results", {}) or {}).get(index)
            if result is not None and result.succeeded and result.new_orientation == value \
                    and result.old_orientation != value:
                how = "autosaved" if result.autosaved else "accepted (MAV_CMD_DO_ACCEPT_MAG_CAL)"
                return "onboard", (f"the onboard calibrator (COMPASS_AUTO_ROT) found {value} "
                                   f"(MAG_CAL_REPORT new_orientation), {how}")
        if onboard is not None and firmware.name == "px4" and getattr(onboard, "state", None) in ("started", "done"):
            return "onboard_px4", "PX4's own calibration saved it"
        return "write", "a parameter write in the log (a ground station's, or new values after a reboot)"


def _slot(firmware: Any, params: Mapping[str, float], index: int) -> Any:
    return next((s for s in firmware.compass_slots(params) if s.stream_index == index), None)
