"""The autopilot's own calibrator as seen on the link: messages in, :class:`OnboardEvent` out.

Pure (no sockets). :class:`OnboardMonitor` reads what ArduPilot's CompassCalibrator and PX4's
mag_calibration say, from a live link or a tlog, and keeps per compass the latest real result.

ArduPilot (AP_Compass_Calibration.cpp, ``shared/reference/ardupilot.md`` §1.7–1.8):

* MAV_CMD_DO_START_MAG_CAL (42424; p1 compass mask, 0 = all; p2 retry; p3 autosave),
  DO_ACCEPT_MAG_CAL (42425) and DO_CANCEL_MAG_CAL (42426, p1 mask). The vehicle's COMMAND_ACK
  says whether it happened; a ground station's COMMAND_LONG in a tlog says who asked.
* MAG_CAL_PROGRESS: completion_pct, completion_mask (10 bytes, the 80-section geodesic grid of
  :mod:`gcs_magcal.coach.coverage`), attempt, cal_status.
* MAG_CAL_REPORT (repeated at the stream rate until accepted or cancelled): cal_status,
  fitness (RMS residual, mG), ofs (mG), diag, offdiag, scale_factor, orientation. ArduPilot's
  correction is ``corrected = s·M (raw + OFS)``, so in our convention ``corrected = A (raw − b)``
  the result is ``A = s·M`` (s only where the firmware honours it, 1/1.5 ≤ s ≤ 1.5) and
  ``b = −OFS`` (OFS is *added*), in µT: b = −OFS / 10.

PX4 (commander/mag_calibration.cpp, calibration_messages.h; observed in
``datasets/px4-sitl/README.md``):

* MAV_CMD_PREFLIGHT_CALIBRATION (241) with param2 = 1 starts; the same command with params 1–6
  all zero cancels, but only while a calibration runs (otherwise it means "RC calibration
  ended" and is ACCEPTED all the same).
* Progress, prompts and the outcome come only as ``[cal] …`` STATUSTEXT lines (started,
  pending sides, orientation detected, side done, progress <n>, calibration done / failed /
  cancelled), plus the un-prefixed ``Failed: …`` reason line.
* A cancel gets two COMMAND_ACKs: ACCEPTED from the calibration thread, then
  TEMPORARILY_REJECTED from the busy commander. The second is not a failure.
* PX4's MAG_CAL_REPORT is sent after parameter updates with cal_status SUCCESS and fitness 0
  as placeholders: it is **not** a result (it only names which sensor sits in which CAL_MAG
  slot, ``PX4Firmware.device_ids_from_reports``).

The firmware's version comes from AUTOPILOT_VERSION (``flight_sw_version`` = major·2²⁴ +
minor·2¹⁶ + patch·2⁸ + FIRMWARE_VERSION_TYPE) or the version STATUSTEXT
(``ArduCopter V4.7.0-dev (90700977)``): :class:`~gcs_magcal.events.FirmwareVersionEvent`.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gcs_magcal import events as ev
from gcs_magcal.calibration import Calibration
from gcs_magcal.firmware.base import FirmwareError

MAV_CMD_PREFLIGHT_CALIBRATION = 241
MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN = 246
MAV_CMD_DO_START_MAG_CAL = 42424
MAV_CMD_DO_ACCEPT_MAG_CAL = 42425
MAV_CMD_DO_CANCEL_MAG_CAL = 42426
_ARDUPILOT_KINDS = {MAV_CMD_DO_START_MAG_CAL: "started", MAV_CMD_DO_ACCEPT_MAG_CAL: "accepted",
                    MAV_CMD_DO_CANCEL_MAG_CAL: "cancelled"}
_COMMAND_NAMES = {MAV_CMD_DO_START_MAG_CAL: "DO_START_MAG_CAL", MAV_CMD_DO_ACCEPT_MAG_CAL: "DO_ACCEPT_MAG_CAL",
                  MAV_CMD_DO_CANCEL_MAG_CAL: "DO_CANCEL_MAG_CAL",
                  MAV_CMD_PREFLIGHT_CALIBRATION: "PREFLIGHT_CALIBRATION"}

MAV_RESULT_ACCEPTED = 0
MAV_RESULT_TEMPORARILY_REJECTED = 1
MAV_RESULT_IN_PROGRESS = 5
MAV_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
                    5: "IN_PROGRESS", 6: "CANCELLED"}

#: MAG_CAL_STATUS (common.xml; 8–10 from newer firmware): wire value → the report's word
MAG_CAL_STATUS = {0: "not_started", 1: "waiting_to_start", 2: "running_step_one", 3: "running_step_two",
                  4: "success", 5: "failed", 6: "bad_orientation", 7: "bad_radius", 8: "failed_offsets",
                  9: "failed_diag_scaling", 10: "failed_residuals_high"}
MAG_CAL_SUCCESS = 4
_MAG_CAL_FIRST_FAILURE = 5

_FIRMWARE_VERSION_TYPE = {0: "dev", 64: "alpha", 128: "beta", 192: "rc", 255: "official"}
_VERSION_TEXT = re.compile(
    r"^(?P<name>Ardu\w+|APM:\w+|AntennaTracker|Blimp|PX4)\s+v?(?P<version>\d+\.\d+(?:\.\d+)?[^\s(]*"
    r"(?:\s+(?!\()[^\s(]+)?)", re.IGNORECASE)

_PX4_TEXT = [  # (pattern, event kind, what the match means); first match wins
    (re.compile(r"^\[cal\] calibration started: (?P<protocol>\d+) (?P<sensor>\w+)"), "started"),
    (re.compile(r"^\[cal\] calibration done: (?P<sensor>\w+)"), "done"),
    (re.compile(r"^\[cal\] calibration failed: (?P<reason>.*)"), "failed"),
    (re.compile(r"^\[cal\] calibration cancelled"), "cancelled"),
    (re.compile(r"^\[cal\] (?P<side>\w+) side calibration: progress <(?P<pct>\d+)>"), "progress"),
    (re.compile(r"^\[cal\] progress <(?P<pct>\d+)>"), "progress"),
    (re.compile(r"^\[cal\] pending: (?P<pending>.*)"), "status"),
    (re.compile(r"^\[cal\] (?P<side>\w+) orientation detected"), "status"),
    (re.compile(r"^\[cal\] (?P<side>\w+) side done"), "status"),
    (re.compile(r"^\[cal\] (?P<side>\w+) side already completed"), "status"),
    (re.compile(r"^\[cal\] "), "status"),
]
#: PX4's side names (detect_orientation_str) → what the pilot is asked to hold down
PX4_SIDE_WORDS = {"back": "the tail down", "front": "the nose down", "left": "the left side down",
                  "right": "the right side down", "up": "it upside down", "down": "it level, right side up"}
#: PX4's side names → the attitude that puts that side down, (roll, pitch) degrees, ZYX Euler of body →
#: NED (detect_orientation: the side whose body axis carries the specific force +g or −g; "back" is
#: +x up, the tail down; "left" is +y up, the left side down; "down" is level)
PX4_SIDE_EULER_DEG = {"back": (0.0, 90.0), "front": (0.0, -90.0), "left": (-90.0, 0.0), "right": (90.0, 0.0),
                      "up": (180.0, 0.0), "down": (0.0, 0.0)}
_ARDUPILOT_MAG_TEXT = re.compile(r"^Mag\((?P<compass>\d+)\) ")
_MG_PER_UT = 10.0


def version_from_flight_sw(flight_sw_version: int) -> str:
    """AUTOPILOT_VERSION.flight_sw_version → ``"4.7.0 dev"`` (the type word left off when official)."""
    v = int(flight_sw_version) & 0xFFFFFFFF
    major, minor, patch, kind = v >> 24, (v >> 16) & 0xFF, (v >> 8) & 0xFF, v & 0xFF
    word = _FIRMWARE_VERSION_TYPE.get(kind, f"type {kind}")
    return f"{major}.{minor}.{patch}" + ("" if word == "official" else f" {word}")


def version_from_text(text: str) -> tuple[str, str] | None:
    """(name, version) of a version STATUSTEXT such as ``ArduSub V4.1.1 BETA5 (66c674c1)``."""
    match = _VERSION_TEXT.match(text.strip())
    if match is None:
        return None
    return match.group("name"), match.group("version").strip()


def _text(msg: Any) -> str:
    text = msg.text
    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    return str(text).rstrip("\x00").strip()


@dataclass(frozen=True)
class OnboardResult:
    """One ArduPilot MAG_CAL_REPORT, as the firmware reports it and in our convention."""

    compass_id: int
    cal_status: int
    fitness_mg: float
    ofs_mg: tuple[float, float, float]
    diag: tuple[float, float, float]
    offdiag: tuple[float, float, float]
    scale_factor: float
    orientation_confidence: float
    old_orientation: int
    new_orientation: int
    autosaved: bool
    time_us: int | None = None

    @property
    def status(self) -> str:
        return MAG_CAL_STATUS.get(self.cal_status, f"status {self.cal_status}")

    @property
    def succeeded(self) -> bool:
        return self.cal_status == MAG_CAL_SUCCESS

    @property
    def offset_ut(self) -> NDArray[np.float64]:
        """b = −OFS / 10 (ArduPilot adds OFS to the raw field)."""
        return -np.asarray(self.ofs_mg, dtype=float) / _MG_PER_UT

    @property
    def shape(self) -> NDArray[np.float64]:
        """M from diag / offdiag (x = M12, y = M13, z = M23)."""
        d, o = self.diag, self.offdiag
        return np.array([[d[0], o[0], o[1]], [o[0], d[1], o[2]], [o[1], o[2], d[2]]], dtype=float)

    def matrix(self, scale_honoured: bool = True) -> NDArray[np.float64]:
        """A = s·M as the firmware applies it (s = 1 where it would not honour the scale)."""
        return (self.scale_factor if scale_honoured else 1.0) * self.shape

    def calibration(self, field_strength_ut: float, scale_honoured: bool = True) -> Calibration:
        return Calibration(self.offset_ut, self.matrix(scale_honoured), float(field_strength_ut))

    def params(self, names: Mapping[str, Any]) -> dict[str, float]:
        """The COMPASS_* values the firmware saves on accept (``names``: the compass's roles →
        parameter names, ``ArduPilotFirmware.names``): OFS, DIA, ODI, SCALE, and ORIENT if changed."""
        out: dict[str, float] = {}
        for role, values in (("offset", self.ofs_mg), ("diagonal", self.diag), ("offdiagonal", self.offdiag)):
            for name, value in zip(names[role], values, strict=True):
                out[name] = float(np.float32(value))
        if names.get("scale"):
            out[names["scale"]] = float(np.float32(self.scale_factor))
        if self.new_orientation != self.old_orientation and names.get("orientation"):
            out[names["orientation"]] = float(self.new_orientation)
        return out

    def to_data(self) -> dict[str, Any]:
        """Plain values for :class:`OnboardEvent.data` (firmware units named in the keys, µT for b)."""
        return {"cal_status": self.cal_status, "status": self.status, "fitness_mg": self.fitness_mg,
                "ofs_mg": list(self.ofs_mg), "offset_ut": self.offset_ut.tolist(), "diag": list(self.diag),
                "offdiag": list(self.offdiag), "scale_factor": self.scale_factor,
                "orientation_confidence": self.orientation_confidence,
                "old_orientation": self.old_orientation, "new_orientation": self.new_orientation,
                "autosaved": self.autosaved}

    @classmethod
    def from_data(cls, compass_id: int, data: Mapping[str, Any], time_us: int | None = None) -> OnboardResult:
        return cls(int(compass_id), int(data["cal_status"]), float(data["fitness_mg"]),
                   tuple(float(v) for v in data["ofs_mg"]), tuple(float(v) for v in data["diag"]),
                   tuple(float(v) for v in data["offdiag"]), float(data["scale_factor"]),
                   float(data["orientation_confidence"]), int(data["old_orientation"]),
                   int(data["new_orientation"]), bool(data["autosaved"]), time_us)


def result_from_report(msg: Any, time_us: int | None = None) -> OnboardResult:
    """An ArduPilot MAG_CAL_REPORT message → :class:`OnboardResult` (extension fields may be absent)."""
    return OnboardResult(
        int(msg.compass_id), int(msg.cal_status), float(msg.fitness),
        (float(msg.ofs_x), float(msg.ofs_y), float(msg.ofs_z)),
        (float(msg.diag_x), float(msg.diag_y), float(msg.diag_z)),
        (float(msg.offdiag_x), float(msg.offdiag_y), float(msg.offdiag_z)),
        float(getattr(msg, "scale_factor", 0.0) or 1.0), float(getattr(msg, "orientation_confidence", 0.0)),
        int(getattr(msg, "old_orientation", 0)), int(getattr(msg, "new_orientation", 0)),
        bool(msg.autosaved), time_us)


def mask_compasses(mask: float) -> list[int] | None:
    """DO_START/ACCEPT/CANCEL_MAG_CAL param1 → compass indices (None: 0 = every compass)."""
    bits = int(mask)
    return None if bits == 0 else [i for i in range(8) if bits >> i & 1]


class OnboardMonitor:
    """Follows one vehicle's onboard calibrator (see the module docstring).

    :meth:`observe` takes every message of the link in order, with ``from_vehicle`` (the source
    is the target autopilot) and the latest vehicle time, and returns the events it means.
    ``results`` holds the latest real result per compass_id (ArduPilot MAG_CAL_REPORT); PX4's
    outcome is ``px4_outcome`` ("done" / "failed" / "cancelled", for every compass: its protocol
    names no compass). ``running``: a calibration is in progress as far as the link tells.
    """

    def __init__(self, autopilot: str) -> None:
        self.autopilot = autopilot
        self.results: dict[int, OnboardResult] = {}
        self.running = False
        self.reboot_required = False
        self.px4_outcome: str | None = None
        self._requested: dict[int, tuple[str, dict[str, Any]]] = {}  # command → (what, the request's data)
        self._last_report: dict[int, OnboardResult] = {}
        self._last_text = ""
        self._px4_reason = ""  # the un-prefixed "Failed: …" line that explains the next failure

    def text_says_nothing(self, text: str) -> bool:
        """Whether the vehicle's STATUSTEXT ``text`` (stripped as :meth:`observe` strips it) gives no
        event and changes nothing but the repeat check, in any state: not a version, not a reboot
        notice, not a compass's line (ArduPilot ``Mag(n) …``), not PX4's ``[cal]`` / ``Failed:``
        protocol. A bulk reader need not decode it; :meth:`note_text` keeps the repeat check."""
        if version_from_text(text) is not None:
            return False
        low = text.lower()
        if "requires reboot" in low or "reboot required" in low:
            return False
        if self.autopilot == "ardupilot":
            return _ARDUPILOT_MAG_TEXT.match(text) is None
        return not text.startswith("Failed:") and not any(pattern.match(text) for pattern, _ in _PX4_TEXT)

    def note_text(self, text: str) -> None:
        """A STATUSTEXT that says nothing (:meth:`text_says_nothing`), seen without :meth:`observe`."""
        self._last_text = text

    def observe(self, msg: Any, *, from_vehicle: bool, time_us: int | None = None) -> list[Any]:
        kind = msg.get_type()
        if kind == "COMMAND_LONG":
            if not from_vehicle:
                self._request(msg)
            return []
        if not from_vehicle:
            return []
        if kind == "COMMAND_ACK":
            return self._ack(msg, time_us)
        if kind == "STATUSTEXT":
            return self._statustext(_text(msg), time_us)
        if kind == "AUTOPILOT_VERSION":
            return [ev.FirmwareVersionEvent("", version_from_flight_sw(msg.flight_sw_version))]
        if self.autopilot != "ardupilot":
            return []  # PX4's MAG_CAL_REPORT is a placeholder, and it has no MAG_CAL_PROGRESS
        if kind == "MAG_CAL_PROGRESS":
            self.running = True
            data = {"completion_pct": int(msg.completion_pct), "completion_mask": [int(b) for b in msg.completion_mask],
                    "attempt": int(msg.attempt), "cal_status": int(msg.cal_status),
                    "status": MAG_CAL_STATUS.get(int(msg.cal_status), str(msg.cal_status))}
            return [ev.OnboardEvent(time_us, "progress", int(msg.compass_id), "", data)]
        if kind == "MAG_CAL_REPORT":
            result = result_from_report(msg, time_us)
            last = self._last_report.get(result.compass_id)
            if last is not None and _same_report(last, result):
                return []  # ArduPilot repeats the report until it is accepted or cancelled
            self._last_report[result.compass_id] = result
            if result.cal_status >= MAG_CAL_SUCCESS:
                self.results[result.compass_id] = result
            text = f"compass {result.compass_id}: {result.status.replace('_', ' ')}, fitness {result.fitness_mg:.2f} mG"
            return [ev.OnboardEvent(time_us, "report", result.compass_id, text, result.to_data())]
        return []

    # -- commands ------------------------------------------------------------------------------
    def _request(self, msg: Any) -> None:
        command = int(msg.command)
        p = [float(getattr(msg, f"param{i}")) for i in range(1, 8)]
        if command in _ARDUPILOT_KINDS:
            self._requested[command] = (_ARDUPILOT_KINDS[command], {"compasses": mask_compasses(p[0]),
                                                                    "retry": bool(p[1]), "autosave": bool(p[2])})
        elif command == MAV_CMD_PREFLIGHT_CALIBRATION:
            if p[1] == 1.0:
                self._requested[command] = ("start", {})
            elif not any(p[:6]):
                # a cancel only while a calibration runs; otherwise PX4 takes it for "RC cal ended"
                self._requested[command] = ("cancel" if self.running else "other", {})
            else:
                self._requested[command] = ("other", {})

    def _ack(self, msg: Any, time_us: int | None) -> list[Any]:
        command, result = int(msg.command), int(msg.result)
        if result == MAV_RESULT_IN_PROGRESS:
            return []
        requested = self._requested.get(command)
        if command in _ARDUPILOT_KINDS:
            self._requested.pop(command, None)
            what = _ARDUPILOT_KINDS[command]
            data = {"command": command, "result": result, "by_ground_station": requested is not None,
                    **(requested[1] if requested else {})}
            if result != MAV_RESULT_ACCEPTED:
                text = f"the autopilot refused {_COMMAND_NAMES[command]} ({MAV_RESULT_NAMES.get(result, result)})"
                return [ev.OnboardEvent(time_us, "refused", None, text, data)]
            if what == "started":
                self.running, self.reboot_required = True, True  # any attempt needs a reboot (§1.7)
                self.results.clear()
                self._last_report.clear()
            else:
                self.running = False
            return [ev.OnboardEvent(time_us, what, None, f"onboard calibration {what}", data)]
        if command != MAV_CMD_PREFLIGHT_CALIBRATION or requested is None:
            return []
        what = requested[0]
        if result == MAV_RESULT_ACCEPTED or what in ("cancel", "other"):
            # ACCEPTED: the [cal] lines tell what happened. After a cancel the busy commander adds a
            # TEMPORARILY_REJECTED of its own: not a failure (datasets/px4-sitl/README.md).
            if result == MAV_RESULT_ACCEPTED or what == "other":
                self._requested.pop(command, None)
            return []
        self._requested.pop(command, None)
        text = f"PX4 refused to start the calibration ({MAV_RESULT_NAMES.get(result, result)})"
        return [ev.OnboardEvent(time_us, "refused", None, text, {"command": command, "result": result})]

    # -- text ----------------------------------------------------------------------------------
    def _statustext(self, text: str, time_us: int | None) -> list[Any]:
        repeat = text == self._last_text
        self._last_text = text
        if self.text_says_nothing(text):  # the one rule a bulk reader skips texts by, on a link too
            return []
        version = version_from_text(text)
        if version is not None:
            return [] if repeat else [ev.FirmwareVersionEvent(*version)]
        if "requires reboot" in text.lower() or "reboot required" in text.lower():
            self.reboot_required = True
            return [] if repeat else [ev.OnboardEvent(time_us, "status", None, text, {"reboot_required": True})]
        if self.autopilot == "ardupilot":
            match = _ARDUPILOT_MAG_TEXT.match(text)
            if match is None or repeat:
                return []
            return [ev.OnboardEvent(time_us, "status", int(match.group("compass")), text, {})]
        if text.startswith("Failed:") and self.running:
            self._px4_reason = text[len("Failed:"):].strip()
            return [ev.OnboardEvent(time_us, "status", None, text, {"reason": self._px4_reason})]
        return self._px4_cal(text, time_us, repeat)

    def _px4_cal(self, text: str, time_us: int | None, repeat: bool) -> list[Any]:
        for pattern, kind in _PX4_TEXT:
            match = pattern.match(text)
            if match is None:
                continue
            data: dict[str, Any] = {k: v for k, v in match.groupdict().items() if v is not None}
            if "pct" in data:
                data["completion_pct"] = int(data.pop("pct"))
            if "pending" in data:
                data["pending"] = data["pending"].split()
            if kind == "started":
                if data.get("sensor") != "mag":
                    return []  # another sensor's calibration (accel, gyro …)
                self.running, self.reboot_required, self.px4_outcome = True, True, None
                self._px4_reason = ""
                self._requested.pop(MAV_CMD_PREFLIGHT_CALIBRATION, None)
            elif kind in ("done", "failed", "cancelled"):
                if not self.running:
                    return []
                self.running = False
                self.px4_outcome = kind
                if kind == "failed" and self._px4_reason:
                    data["reason"] = self._px4_reason  # "[cal] calibration failed: mag" names only the sensor
            elif not self.running or (repeat and kind == "status"):
                return []  # PX4 says "orientation detected" twice; and nothing is running
            return [ev.OnboardEvent(time_us, kind, None, text, data)]
        return []


def _same_report(a: OnboardResult, b: OnboardResult) -> bool:
    return (a.cal_status, a.fitness_mg, a.ofs_mg, a.diag, a.offdiag, a.scale_factor, a.new_orientation) == \
        (b.cal_status, b.fitness_mg, b.ofs_mg, b.diag, b.offdiag, b.scale_factor, b.new_orientation)


class OnboardLog:
    """What a session keeps of the onboard calibrator (fed :class:`OnboardEvent`, any source).

    ``results``: the latest real result per compass_id (ArduPilot; equal to the stream index,
    both are the priority index). ``state``: the run's last word (started, accepted, cancelled,
    refused; PX4 also done / failed). ``progress``: the latest progress event per compass.
    """

    def __init__(self) -> None:
        self.results: dict[int, OnboardResult] = {}
        self.progress: dict[int | None, ev.OnboardEvent] = {}
        self.state: str | None = None
        self.reason = ""
        self.accepted_ids: set[int] = set()
        self.accepted_all = False
        self.reboot_required = False
        self.events: list[ev.OnboardEvent] = []  # every event but progress (the first 1000)
        self.attempts: list[dict[str, Any]] = []  # one per start: {"outcome", "reason", "started_us"}

    def handle(self, event: ev.OnboardEvent) -> None:
        kind, data = event.kind, dict(event.data or {})
        if kind == "progress":
            self.progress[event.compass_id] = event
            return
        if len(self.events) < 1000:
            self.events.append(event)
        if kind == "report" and event.compass_id is not None and int(data.get("cal_status", 0)) >= MAG_CAL_SUCCESS:
            result = OnboardResult.from_data(event.compass_id, data, event.time_us)
            self.results[int(event.compass_id)] = result
            if self.attempts and self.attempts[-1]["outcome"] in ("not finished", "success"):
                self.attempts[-1]["outcome"] = "success" if all(r.succeeded for r in self.results.values()) \
                    else "failed"
        elif kind == "started":
            self.results.clear()
            self.progress.clear()
            self.accepted_ids, self.accepted_all, self.reason = set(), False, ""
            self.state, self.reboot_required = "started", True
            self.attempts.append({"outcome": "not finished", "reason": None, "started_us": event.time_us})
        elif kind == "accepted":
            self.state = "accepted"
            if self.attempts:
                self.attempts[-1]["outcome"] = "accepted"
            compasses = data.get("compasses")
            if compasses is None:
                self.accepted_all = True
            else:
                self.accepted_ids |= {int(c) for c in compasses}
        elif kind in ("cancelled", "done", "failed", "refused"):
            if kind == "cancelled" and self.state not in ("started", "accepted") and not self.results:
                return  # a cancel with nothing running (a ground station clearing stale reports)
            self.state = kind
            self.reason = str(data.get("reason") or ("" if kind in ("cancelled", "done") else event.text))
            if not self.attempts or self.attempts[-1]["outcome"] != "not finished":
                self.attempts.append({"outcome": kind, "reason": None, "started_us": None})
            self.attempts[-1].update(outcome=kind, reason=self.reason or None)
        elif kind == "status" and data.get("reboot_required"):
            self.reboot_required = True

    def finished(self, autopilot: str, indices: Any) -> bool:
        """The run has ended for every compass in ``indices``: ArduPilot reported a terminal status
        for each (or the run was cancelled / refused); PX4 said done, failed or cancelled."""
        if self.state in ("cancelled", "refused", "done", "failed"):
            return True
        if autopilot == "px4" or self.state is None:
            return False
        return all(int(i) in self.results for i in indices)

    @property
    def seen(self) -> bool:
        """Any onboard-calibrator traffic at all."""
        return bool(self.state or self.results or self.progress)

    def summary(self, firmware: Any, params: Mapping[str, float], index: int) -> dict[str, Any] | None:
        """The onboard side of compass ``index`` for the report (None: the calibrator never ran).

        Keys: ``status``, ``fitness_mg`` (the firmware's own figure; None on PX4, which reports
        none), ``calibration`` (a :class:`Calibration`, our convention, or None), ``params`` (what
        the firmware saves / saved), ``orientation``, ``accepted``, ``reason``, ``completion_pct``.
        """
        if not self.seen:
            return None
        progress = self.progress.get(index, self.progress.get(None))
        out: dict[str, Any] = {"status": self._run_status(), "fitness_mg": None, "calibration": None, "params": {},
                               "orientation": None, "accepted": False, "reason": self.reason or None,
                               "completion_pct": None if progress is None else progress.data.get("completion_pct"),
                               "attempts": [dict(a) for a in self.attempts]}
        if firmware.name == "px4":
            if self.state == "done":  # PX4 saved its result itself: it is the calibration now in force
                out["status"], out["accepted"] = "success", True
                try:
                    out["calibration"] = firmware.current_calibration(params, index)
                except (KeyError, ValueError, FirmwareError):  # the saved values were not read
                    out["calibration"] = None
                names = firmware.names(params, index)
                out["params"] = {n: float(params[n]) for role in ("offset", "scale", "offdiagonal")
                                 for n in names.get(role, ()) if n in params}
            return out
        result = self.results.get(index)
        if result is None:
            return out
        out.update({
            "status": result.status, "fitness_mg": result.fitness_mg,
            "calibration": result.calibration(float("nan"), firmware.scale_honoured(result.scale_factor)),
            "params": result.params(firmware.names(params, index)),
            "orientation": {"old": result.old_orientation, "new": result.new_orientation,
                            "confidence": result.orientation_confidence},
            "accepted": result.succeeded and (self.accepted_all or index in self.accepted_ids),
            "completion_pct": 100 if result.succeeded else out["completion_pct"],
        })
        if not result.succeeded:
            out["reason"] = f"the onboard calibrator ended with {result.status.replace('_', ' ')}"
        return out

    def _run_status(self) -> str:
        """A run without a result: how far it got."""
        return "not finished" if self.state in (None, "started") else str(self.state)
