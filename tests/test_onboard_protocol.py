"""The onboard calibrator's protocol, message by message (gcs_magcal.firmware.onboard and sources).

Messages are real pymavlink frames, packed by the sending system (vehicle 1/1, ground station
255/190) and decoded again, so source ids, field types and extensions are as on a link.
"""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal import events as ev
from gcs_magcal.firmware import get_firmware
from gcs_magcal.firmware.messages import MessageEvents
from gcs_magcal.firmware.onboard import (
    MAV_CMD_DO_ACCEPT_MAG_CAL,
    MAV_CMD_DO_START_MAG_CAL,
    MAV_CMD_PREFLIGHT_CALIBRATION,
    OnboardLog,
    OnboardMonitor,
    version_from_flight_sw,
    version_from_text,
)

_PARSER = mavlink2.MAVLink(None)


def frame(msg, sysid: int = 1, compid: int = 1):
    """``msg`` as received from system ``sysid`` (packed and decoded by pymavlink)."""
    sender = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    return _PARSER.decode(bytearray(msg.pack(sender)))


def text(s: str, severity: int = 6):
    return frame(mavlink2.MAVLink_statustext_message(severity, s.encode()))


def ack(command: int, result: int):
    return frame(mavlink2.MAVLink_command_ack_message(command, result, 0, 0, 255, 190))


def command(command: int, *params: float):
    p = list(params) + [0.0] * (7 - len(params))
    return frame(mavlink2.MAVLink_command_long_message(1, 1, command, 0, *p), 255, 190)


def report(compass_id: int = 0, status: int = 4, fitness: float = 1.5, ofs=(-150.0, 80.0, 220.0),
           diag=(1.04, 0.96, 1.01), offdiag=(0.02, -0.01, 0.015), scale: float = 1.006, new_orientation: int = 0):
    return frame(mavlink2.MAVLink_mag_cal_report_message(compass_id, 7, status, 0, fitness, *ofs, *diag, *offdiag,
                                                         12.0, 0, new_orientation, scale))


def run(monitor: OnboardMonitor, messages) -> list:
    out = []
    for msg in messages:
        out.extend(monitor.observe(msg, from_vehicle=msg.get_srcSystem() == 1, time_us=1_000_000))
    return out


def kinds(events) -> list[str]:
    return [e.kind for e in events if isinstance(e, ev.OnboardEvent)]


def test_ardupilot_start_report_accept():
    monitor = OnboardMonitor("ardupilot")
    events = run(monitor, [command(MAV_CMD_DO_START_MAG_CAL, 0, 0, 0), ack(MAV_CMD_DO_START_MAG_CAL, 0),
                           report(), report(), command(MAV_CMD_DO_ACCEPT_MAG_CAL), ack(MAV_CMD_DO_ACCEPT_MAG_CAL, 0)])
    assert kinds(events) == ["started", "report", "accepted"]  # the identical repeat is dropped
    assert events[0].data["by_ground_station"] and events[0].data["compasses"] is None
    result = monitor.results[0]
    assert result.succeeded and result.fitness_mg == pytest.approx(1.5)
    # OFS is added by ArduPilot: b = −OFS, in µT
    np.testing.assert_allclose(result.offset_ut, [15.0, -8.0, -22.0], atol=1e-4)
    A = result.matrix()
    np.testing.assert_allclose(np.diag(A), np.array([1.04, 0.96, 1.01]) * 1.006, rtol=1e-6)
    assert A[0, 1] == pytest.approx(0.02 * 1.006, rel=1e-5) and A[0, 2] == pytest.approx(-0.01 * 1.006, rel=1e-5)
    assert A[1, 2] == pytest.approx(0.015 * 1.006, rel=1e-5)
    params = result.params(get_firmware("ardupilot").names({}, 0))
    assert params["COMPASS_OFS_X"] == pytest.approx(-150.0) and params["COMPASS_SCALE"] == pytest.approx(1.006)
    assert params["COMPASS_ODI_Y"] == pytest.approx(-0.01) and "COMPASS_ORIENT" not in params
    assert monitor.reboot_required


def test_ardupilot_refused_start_and_failed_report():
    monitor = OnboardMonitor("ardupilot")
    events = run(monitor, [ack(MAV_CMD_DO_START_MAG_CAL, 4)])  # armed: MAV_RESULT_FAILED
    assert kinds(events) == ["refused"] and "FAILED" in events[0].text
    events = run(monitor, [ack(MAV_CMD_DO_START_MAG_CAL, 0), report(status=6, new_orientation=2)])
    assert kinds(events) == ["started", "report"]
    assert monitor.results[0].status == "bad_orientation"
    log = OnboardLog()
    for e in events:
        log.handle(e)
    summary = log.summary(get_firmware("ardupilot"), {}, 0)
    assert summary["status"] == "bad_orientation" and not summary["accepted"]
    assert "bad orientation" in summary["reason"] and summary["params"]["COMPASS_ORIENT"] == 2.0


def test_ardupilot_progress_carries_the_80_section_mask():
    from gcs_magcal.coach.coverage import mask_from_bytes

    mask = [0xFF, 0x01] + [0] * 8
    msg = frame(mavlink2.MAVLink_mag_cal_progress_message(1, 7, 2, 1, 42, mask, 0, 0, 0))
    (event,) = run(OnboardMonitor("ardupilot"), [msg])
    assert event.kind == "progress" and event.compass_id == 1 and event.data["completion_pct"] == 42
    assert np.count_nonzero(mask_from_bytes(event.data["completion_mask"])) == 9


def test_px4_protocol_and_its_quirks():
    """Started / failed with the un-prefixed reason; cancel with its two ACKs; a cancel when
    nothing runs is no cancel; PX4's MAG_CAL_REPORT placeholder is not a result."""
    monitor = OnboardMonitor("px4")
    events = run(monitor, [command(MAV_CMD_PREFLIGHT_CALIBRATION, 0, 1), ack(MAV_CMD_PREFLIGHT_CALIBRATION, 0),
                           text("[cal] calibration started: 2 mag"),
                           text("[cal] pending: back front left right up down"),
                           text("[cal] down orientation detected"), text("[cal] down orientation detected"),
                           text("Failed: This calibration requires rotation.", 2),
                           text("[cal] down side calibration: progress <3>"),
                           text("[cal] calibration failed: mag", 2), report(status=4, fitness=0.0)])
    assert kinds(events) == ["started", "status", "status", "status", "progress", "failed"]
    assert events[1].data["pending"] == ["back", "front", "left", "right", "up", "down"]
    assert events[2].data["side"] == "down" and events[4].data == {"side": "down", "completion_pct": 3}
    assert events[-1].data["reason"] == "This calibration requires rotation."
    assert monitor.results == {}
    events = run(monitor, [command(MAV_CMD_PREFLIGHT_CALIBRATION, 0, 1), ack(MAV_CMD_PREFLIGHT_CALIBRATION, 0),
                           text("[cal] calibration started: 2 mag"), command(MAV_CMD_PREFLIGHT_CALIBRATION),
                           ack(MAV_CMD_PREFLIGHT_CALIBRATION, 0), text("[cal] calibration cancelled", 2),
                           ack(MAV_CMD_PREFLIGHT_CALIBRATION, 1),  # the busy commander's: not a failure
                           command(MAV_CMD_PREFLIGHT_CALIBRATION), ack(MAV_CMD_PREFLIGHT_CALIBRATION, 0)])
    assert kinds(events) == ["started", "cancelled"]
    assert monitor.px4_outcome == "cancelled" and not monitor.running


def test_px4_refused_start_and_done():
    monitor = OnboardMonitor("px4")
    events = run(monitor, [command(MAV_CMD_PREFLIGHT_CALIBRATION, 0, 1), ack(MAV_CMD_PREFLIGHT_CALIBRATION, 2)])
    assert kinds(events) == ["refused"] and "DENIED" in events[0].text
    events = run(monitor, [text("[cal] calibration started: 2 mag"), text("[cal] left side done, rotate to a "
                                                                         "different side"),
                           text("[cal] progress <100>"), text("[cal] calibration done: mag")])
    assert kinds(events) == ["started", "status", "progress", "done"]
    assert events[1].data["side"] == "left" and events[2].data["completion_pct"] == 100
    # another sensor's calibration is not the magnetometer's
    assert run(OnboardMonitor("px4"), [text("[cal] calibration started: 2 accel")]) == []


def test_firmware_version():
    assert version_from_flight_sw((4 << 24) | (7 << 16) | (0 << 8) | 0) == "4.7.0 dev"
    assert version_from_flight_sw((1 << 24) | (14 << 16) | (3 << 8) | 255) == "1.14.3"
    assert version_from_text("ArduCopter V4.7.0-dev (90700977)") == ("ArduCopter", "4.7.0-dev")
    assert version_from_text("ArduSub V4.1.1 BETA5 (66c674c1)") == ("ArduSub", "4.1.1 BETA5")
    assert version_from_text("APM:Copter V3.2.1 (36b405fb)") == ("APM:Copter", "3.2.1")
    assert version_from_text("PX4 v1.14.0") == ("PX4", "1.14.0")
    assert version_from_text("ArduPilot Ready") is None
    msg = frame(mavlink2.MAVLink_autopilot_version_message(0, (4 << 24) | (5 << 16) | (7 << 8) | 255, 0, 0, 0,
                                                           [0] * 8, [0] * 8, [0] * 8, 0, 0, 0))
    events = run(OnboardMonitor("ardupilot"), [msg, text("ArduPlane V4.5.7 (2a3dc4b7)")])
    assert events == [ev.FirmwareVersionEvent("", "4.5.7"), ev.FirmwareVersionEvent("ArduPlane", "4.5.7")]


def test_message_events_count_only_the_vehicle():
    """Another system's STATUSTEXT / ACK is not the vehicle's; a GCS's command to it is seen."""
    firmware = get_firmware("ardupilot")

    class NoSamples:
        def decode(self, msg):
            return None

    source = MessageEvents(firmware, NoSamples(), target_system=1)
    other = frame(mavlink2.MAVLink_command_ack_message(MAV_CMD_DO_START_MAG_CAL, 0, 0, 0, 255, 190), 2, 1)
    assert list(source.events(other)) == []
    assert list(source.events(command(MAV_CMD_DO_START_MAG_CAL, 1))) == []
    (started,) = source.events(ack(MAV_CMD_DO_START_MAG_CAL, 0))
    assert started.kind == "started" and started.data["compasses"] == [0] and started.data["by_ground_station"]


def test_status_line_in_words_and_the_default_choice():
    from gcs_magcal.session.onboard_driver import default_choice, status_line

    log = OnboardLog()
    monitor = OnboardMonitor("px4")
    for event in run(monitor, [text("[cal] calibration started: 2 mag"),
                               text("[cal] pending: left right up down")]):
        log.handle(event)
    assert status_line(log, "px4", [0]) == "onboard: hold the left side down, still (4 sides left)"
    for event in run(monitor, [text("[cal] left orientation detected"), text("[cal] left side done, rotate to a "
                                                                            "different side")]):
        log.handle(event)
    assert status_line(log, "px4", [0]).startswith("onboard: hold the right side down")
    ap = OnboardLog()
    mask = [0xFF] + [0] * 9
    ap.handle(ev.OnboardEvent(1, "started", None, "", {}))
    ap.handle(ev.OnboardEvent(2, "progress", 0, "", {"completion_pct": 64, "completion_mask": mask}))
    for e in run(OnboardMonitor("ardupilot"), [report(compass_id=1)]):
        ap.handle(e)
    assert status_line(ap, "ardupilot", [0, 1]) == "onboard 0: 64% · 1: success"

    def compass(ours_ok, ours_deg, status, onboard_deg):
        return {"accepted": ours_ok, "heading_error_deg": ours_deg,
                "onboard": {"status": status, "offset_ut": [0, 0, 0], "heading_error_deg": onboard_deg}}

    assert default_choice([compass(True, 0.3, "success", 0.1)]) == "onboard"
    assert default_choice([compass(True, 0.3, "success", 0.5)]) == "ours"
    assert default_choice([compass(True, 0.3, "success", 0.3)]) == "ours"  # a tie goes to ours
    assert default_choice([compass(True, 0.3, "failed", 0.1)]) == "ours"
    assert default_choice([compass(False, 0.3, "success", 0.9)]) == "onboard"
    assert default_choice([compass(False, 0.3, "bad_orientation", 0.1)]) == "cancel"
