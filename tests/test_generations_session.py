"""Firmware generations and silent compass slots through the whole session.

* Real recordings (``recordings/``) with calibration parameters stripped from their complete
  parameter lists (re-framed: param_count and indices renumbered, real MAVLink framing)
  replay to a report: the fit uses the model the vehicle can hold, the plan writes only what
  it has, with and without --force. (Through the session with ``ParamsRead(complete=True)``
  and a decoder on the session's bound firmware, as the recording readers do.)
* A compass slot that the parameters list but that never streams (real PX4 SITL: SIH has one
  magnetometer, CAL_MAG1 holds an id too) is called silent after 5 s of vehicle time, left out
  of "every compass is covered", never planned, and reported — live over TCP and in replay.
"""

from __future__ import annotations

import io
import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_magcal import events as ev
from gcs_magcal.firmware import CalibrationUnknownError, MagDecoder
from gcs_magcal.firmware.messages import MessageEvents, message_types
from gcs_magcal.link import open_link
from gcs_magcal.report import build_report, format_report
from gcs_magcal.session.machine import CalibrationSession, SessionConfig, State
from gcs_magcal.session.runner import LiveOptions, SessionRunner
from gcs_magcal.sim import SimVehicle
from gcs_magcal.sim.truth import generate_truth

RECORDINGS = Path(__file__).resolve().parent.parent / "recordings"
AP_SOFT_IRON = r"^COMPASS_(DIA|ODI)\d?_[XYZ]$|^COMPASS_SCALE\d?$|^COMPASS_PRIO\d_ID$"  # ArduPilot 3.2
PX4_OFFDIAG = r"^CAL_MAG\d_[XYZ]ODIAG$|^CAL_MAG\d_PRIO$"  # PX4 1.10


def strip_params(src: Path, dst: Path, drop: str) -> set[str]:
    """Copy a tlog without the PARAM_VALUEs whose name matches ``drop``; the others get the new
    param_count and consecutive indices (value bytes kept as sent), so the list stays complete.
    Returns the names left in the list."""
    data = src.read_bytes()
    frames, pos = [], 0
    while pos + 8 < len(data):
        start = pos + 8
        if data[start] == mavlink.PROTOCOL_MARKER_V2:
            size = 12 + data[start + 1] + (13 if data[start + 2] & 1 else 0)
        else:
            size = 8 + data[start + 1]
        frames.append((data[pos:start], data[start:start + size]))
        pos = start + size
    parser = mavlink.MAVLink(None)
    decoded = [(stamp, frame, (parser.parse_buffer(frame) or [None])[0]) for stamp, frame in frames]
    listed = sorted({(m.param_index, m.param_id) for _, _, m in decoded
                     if m is not None and m.get_type() == "PARAM_VALUE" and m.param_index != 65535
                     and not re.match(drop, m.param_id)})
    index = {name: i for i, (_, name) in enumerate(listed)}
    out = bytearray()
    for stamp, frame, m in decoded:
        if m is not None and m.get_type() == "PARAM_VALUE":
            if re.match(drop, m.param_id):
                continue
            hdr = m.get_header()
            mav = mavlink.MAVLink(None, srcSystem=hdr.srcSystem, srcComponent=hdr.srcComponent)
            mav.seq = hdr.seq
            v2 = frame[0] == mavlink.PROTOCOL_MARKER_V2
            bits = frame[10:14] if v2 else frame[6:10]
            payload = bits + np.array([len(listed), index.get(m.param_id, 65535)], "<u2").tobytes() \
                + m.param_id.encode().ljust(16, b"\0") + bytes([m.param_type])
            frame = m._pack(mav, m.crc_extra, payload, force_mavlink1=not v2)
        out += stamp + frame
    dst.write_bytes(bytes(out))
    return {name for _, name in listed}


def first_pass(path: Path) -> tuple[dict[str, float], bool]:
    """The recording's final parameter values, and whether the whole list is in it (param_count
    known, every index seen): what a recording reader tells the session."""
    firmware = open_link(str(path)).firmware
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    params: dict[str, float] = {}
    seen: set[int] = set()
    count = None
    while (msg := conn.recv_match(type="PARAM_VALUE")) is not None:
        params[msg.param_id] = firmware.param_from_wire(msg.param_value, msg.param_type)
        count = msg.param_count
        if msg.param_index != 65535:
            seen.add(msg.param_index)
    return params, count is not None and len(seen) == count


def replay_session(path: Path, config: SessionConfig, complete: bool | None = None) -> CalibrationSession:
    params, whole = first_pass(path)
    link = open_link(str(path))
    session = CalibrationSession(link.firmware, config=config)
    session.handle(ev.Connected(link.firmware.name, 0))
    session.handle(ev.ParamsRead(params, complete=whole if complete is None else complete))
    source = MessageEvents(session.firmware, MagDecoder(session.firmware, {}))
    try:
        with link.subscribe(message_types(session.firmware), maxsize=100_000) as sub:
            while session.state is State.COLLECT and (msg := sub.get(timeout_s=5.0)) is not None:
                for event in source.events(msg):
                    session.handle(event)
    finally:
        link.close()
    if session.state is State.COLLECT:
        session.handle(ev.StopCollect("end of the recording"))
    return session


def offline(**kw) -> SessionConfig:
    return SessionConfig(live_fit=False, compasses_seen=True, **kw)


# ---------------------------------------------------------------------------------------------
# stripped recordings


@pytest.mark.parametrize("force", [False, True])
def test_ardupilot_recording_without_soft_iron_parameters_calibrates_offsets(tmp_path, force):
    tlog = tmp_path / "ardupilot_3_2.tlog"
    listed = strip_params(RECORDINGS / "ardupilot_3compass_tumble.tlog", tlog, AP_SOFT_IRON)
    assert "COMPASS_OFS2_X" in listed and "COMPASS_DIA2_X" not in listed
    params, whole = first_pass(tlog)
    assert whole and not [n for n in params if re.match(AP_SOFT_IRON, n)]

    with pytest.raises(CalibrationUnknownError, match="COMPASS_DIA_X"):  # incomplete list: unknown, as before
        replay_session(tlog, offline(compasses=frozenset({0, 1, 2}), force=force), complete=False)

    session = replay_session(tlog, offline(compasses=frozenset({0, 1, 2}), force=force))
    assert session.state is State.REVIEW, session.failure
    truth = json.loads((RECORDINGS / "ardupilot_3compass_tumble.json").read_text())
    for outcome in session.outcomes:
        assert outcome.fit is not None and outcome.fit.model == "offset"
        assert any("holds offsets only" in w for w in outcome.warnings)
        assert set(outcome.params) <= listed and outcome.params
    # compass 1 had no soft iron in force, so its offsets are un-applied exactly
    one = session.outcomes[1]
    assert one.accepted
    assert np.linalg.norm(one.fit.calibration.offset - truth["compasses"][1]["calibration"]["offset_ut"]) < 1.0
    assert session.plan is not None and set(session.plan.names) <= listed
    assert not [n for n in session.plan.names if re.match(AP_SOFT_IRON, n)]
    report = build_report("ardupilot", session.outcomes)
    assert "holds offsets only" in format_report(report)


@pytest.mark.parametrize("force", [[], ["--force"]])
def test_replay_command_on_a_recording_without_soft_iron_parameters(tmp_path, capsys, force):
    """The issue's case end to end: exit 4 ("COMPASS_DIA_X … not read") before; now a report."""
    from gcs_magcal.cli import main

    tlog = tmp_path / "ardupilot_3_2.tlog"
    listed = strip_params(RECORDINGS / "ardupilot_3compass_tumble.tlog", tlog, AP_SOFT_IRON)
    assert main(["replay", str(tlog), "--json", *force]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["firmware"]["complete_param_list"] is True
    assert [c["model"] for c in report["compasses"]] == ["offset"] * 3
    for c in report["compasses"]:
        assert set(c["params"]) <= listed


def test_px4_recording_without_offdiagonals_fits_a_diagonal(tmp_path):
    tlog = tmp_path / "px4_1_10.tlog"
    listed = strip_params(RECORDINGS / "px4_2compass_tumble.tlog", tlog, PX4_OFFDIAG)
    session = replay_session(tlog, offline(compasses=frozenset({0, 1}), force=True))
    assert session.state is State.REVIEW, session.failure
    for outcome in session.outcomes:
        assert outcome.fit.model == "diagonal"
        assert np.allclose(outcome.fit.calibration.matrix, np.diag(np.diag(outcome.fit.calibration.matrix)))
        assert outcome.params and set(outcome.params) <= listed
    assert session.plan is not None and not [n for n in session.plan.names if "ODIAG" in n or "PRIO" in n]


# ---------------------------------------------------------------------------------------------
# silent slots


def sih_like_truth() -> dict:
    """One internal magnetometer in CAL_MAG0, and CAL_MAG1 holding an id with no sensor behind it
    (what first-boot autoconfig leaves on PX4 SITL with SIH)."""
    truth = generate_truth("px4", seed=4)
    mag = dict(truth["compasses"][1], slot=0, instance=0)
    mag["current_params"] = {"CAL_MAG1_ID": 197644, "CAL_MAG1_PRIO": 50}
    return {"autopilot": "px4", "field_ned_ut": truth["field_ned_ut"], "position": truth["position"],
            "compasses": [mag]}


def test_a_silent_slot_does_not_hold_a_live_session_open(tmp_path, monkeypatch):
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))
    with SimVehicle("px4", truth=sih_like_truth(), motion="tumble", speed=8.0, seed=4) as sim:
        url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
        said = io.StringIO()
        options = LiveOptions(url=url, config=SessionConfig(max_collect_s=240.0), sessions_dir=tmp_path / "s")
        runner = SessionRunner(options, out=said, prompt=lambda _question: False)
        result = runner.run()
    text = said.getvalue()
    session = result.session
    assert session.tracks[1].silent and not session.tracks[0].silent
    assert "the coach says every compass is covered" in text, text[-3000:]
    silent = result.report["compasses"][1]
    assert silent["silent"] and not silent["accepted"] and not silent["params"]
    assert silent["reasons"] == ["compass 1 (CAL_MAG1, id 197644) sends no readings: left out"]
    assert result.report["compasses"][0]["accepted"]
    assert result.report["firmware"]["complete_param_list"] is True  # a live download is whole
    assert not [n for n in session.plan.names if n.startswith("CAL_MAG1_")]
    shutil.copy(result.tlog, tmp_path / "sih.tlog")

    # replayed: the same rule, in vehicle time (silent once 5 s of compass 0 have passed)
    replayed = replay_session(tmp_path / "sih.tlog", SessionConfig(live_fit=False))
    assert set(replayed.tracks) == {0, 1} and replayed.tracks[1].silent
    assert replayed.outcomes[1].silent and replayed.outcomes[0].fit is not None
    assert "SILENT" in format_report(build_report("px4", replayed.outcomes))
    from gcs_magcal.replay import replay

    by_command, _ = replay(tmp_path / "sih.tlog")  # the command lists every compass the parameters name
    assert [o.silent for o in by_command.outcomes] == [False, True] and by_command.plan is not None


def test_silence_is_decided_after_five_seconds_of_vehicle_time():
    from gcs_magcal.firmware import Sample, get_firmware

    params = {"CAL_MAG0_ID": 197388, "CAL_MAG1_ID": 197644, "CAL_MAG2_ID": 0, "CAL_MAG3_ID": 0}
    session = CalibrationSession(get_firmware("px4"), config=SessionConfig(live_fit=False))
    session.handle(ev.Connected("px4", 1))
    session.handle(ev.ParamsRead(params))
    rng = np.random.default_rng(0)
    for n in range(300):
        t_us = 1_000_000 + n * 20_000  # 50 Hz from t = 1 s
        d = rng.normal(size=3)
        raw = 50.0 * d / np.linalg.norm(d)
        session.handle(ev.SampleEvent(Sample(t_us, 0, raw, raw, True)))
        assert session.tracks[1].silent == (n * 0.02 >= 5.0), n
    session.handle(ev.SampleEvent(Sample(7_000_000, 1, raw, raw, True)))  # it speaks after all
    assert not session.tracks[1].silent


def test_the_parameter_client_says_whether_the_list_is_whole():
    """Only a whole list (param_count known, every index seen) may show a parameter absent."""
    with SimVehicle("px4", seed=2) as sim:
        link = open_link(f"tcp:127.0.0.1:{sim.listen_tcp()}")
        try:
            link.params.fetch_all(timeout_s=0.05, allow_partial=True)  # cut short: not whole
            assert not link.params.complete
            link.params.fetch_all(timeout_s=30.0)
            assert link.params.complete and "CAL_MAG0_XODIAG" in link.params.cache
        finally:
            link.close()


def test_a_session_of_silent_compasses_only_ends_and_says_so():
    """--compass 1 on the SIH-like vehicle: compass 0 streams, the chosen one never does."""
    from gcs_magcal.firmware import Sample, get_firmware

    params = {"CAL_MAG0_ID": 197388, "CAL_MAG1_ID": 197644, "CAL_MAG2_ID": 0, "CAL_MAG3_ID": 0}
    session = CalibrationSession(get_firmware("px4"), config=SessionConfig(compasses=frozenset({1})))
    session.handle(ev.Connected("px4", 1))
    session.handle(ev.ParamsRead(params))
    raw = np.array([20.0, 0.0, 45.0])
    for n in range(400):
        session.handle(ev.SampleEvent(Sample(n * 20_000, 0, raw, raw, True)))
    assert session.state is State.REVIEW and session.plan is None
    assert session.transitions[-2].reason == "no compass being calibrated sends readings"
    assert session.outcomes[0].silent


@pytest.mark.parametrize(("autopilot", "version", "model"), [
    ("ardupilot", "3.2", "offset"), ("px4", "1.10", "diagonal")])  # 3.6: the mapping tests, DataFlash 3.6
def test_old_firmware_calibrates_live_over_tcp(tmp_path, monkeypatch, autopilot, version, model):
    """The simulated generation's own parameter list, over a real link: the fit holds what the
    vehicle can, only its parameters are written, and the field verifies."""
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))
    with SimVehicle(autopilot, firmware_version=version, motion="tumble", speed=8.0, seed=3) as sim:
        listed = set(sim.store.listed)
        options = LiveOptions(url=f"tcp:127.0.0.1:{sim.listen_tcp()}", config=SessionConfig(max_collect_s=240.0),
                              yes=True, sessions_dir=tmp_path / "s")
        said = io.StringIO()
        result = SessionRunner(options, out=said).run()
    assert result.exit_code == 0, said.getvalue()[-3000:]
    assert result.report["firmware"]["complete_param_list"] is True
    assert {c["model"] for c in result.report["compasses"]} == {model}
    assert result.report["uploaded"] and result.report["verified"]
    assert result.session.plan.names and set(result.session.plan.names) <= listed
