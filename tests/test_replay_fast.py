"""The fast tlog reader against the reference (the tlog replayed as a link, pymavlink per frame).

On every tlog in recordings/ the two must give the same events in the same order: every sample
with the same time, stream, raw and streamed field, and the same known/unknown verdict and
reason; the same attitudes, positions, parameters and onboard-calibrator events between them.
"""

from pathlib import Path

import numpy as np
import pytest

from gcs_magcal import events as ev
from gcs_magcal.link.tlog import reference_events
from gcs_magcal.logs import tlog as tlog_reader
from gcs_magcal.logs.recording import scan, single_events

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"
TLOGS = sorted(RECORDINGS.glob("*.tlog"))


def _flat(events):
    for event in events:
        if isinstance(event, ev.SampleBatch):
            yield from event.events()
        else:
            yield event


def _same(fast, slow):
    assert type(fast) is type(slow), (fast, slow)
    if isinstance(fast, ev.SampleEvent):
        a, b = fast.sample, slow.sample
        assert (a.time_us, a.instance, a.calibration_known, a.reason) == (b.time_us, b.instance,
                                                                          b.calibration_known, b.reason)
        assert np.array_equal(a.streamed_ut, b.streamed_ut)
        assert np.array_equal(a.raw_ut, b.raw_ut)
    elif isinstance(fast, ev.AttitudeEvent):
        assert fast.time_us == slow.time_us
        np.testing.assert_allclose(fast.q_wxyz, slow.q_wxyz, rtol=0, atol=1e-12)
    elif isinstance(fast, ev.PositionEvent):
        assert (fast.lat_deg, fast.lon_deg, fast.alt_m) == pytest.approx((slow.lat_deg, slow.lon_deg, slow.alt_m),
                                                                         rel=1e-12)
    else:
        assert repr(fast) == repr(slow)


def _assert_as_reference(fast, recording):
    """The fast reader's events ``fast`` are the reference reader's, event for event."""
    slow = list(reference_events(recording))
    assert len(fast) == len(slow)
    for a, b in zip(fast, slow, strict=True):
        _same(a, b)


def _fast_events_as_reference(recording):
    """The fast reader's events of ``recording`` (batches flattened), checked against the reference's."""
    fast = list(_flat(tlog_reader.events(recording)))
    _assert_as_reference(fast, recording)
    return fast


@pytest.mark.parametrize("path", TLOGS, ids=[p.name for p in TLOGS])
def test_fast_reader_gives_the_reference_events(path):
    recording = scan(path)
    fast = _fast_events_as_reference(recording)
    assert sum(isinstance(e, ev.SampleEvent) for e in fast) > 100


def test_a_calibration_written_mid_log_splits_the_batches(tmp_path):
    """Samples after a PARAM_VALUE that changes COMPASS_OFS_X are un-applied with the new value."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from gcs_magcal.logs.records import read_buffer, walk_records

    source = RECORDINGS / "ardupilot_3compass_tumble.tlog"
    buf = read_buffer(source)
    starts, lengths, _ = walk_records(buf)
    records = [buf[s - 8:s + n].tobytes() for s, n in zip(starts.tolist(), lengths.tolist(), strict=True)]
    middle = len(records) // 2
    vehicle = scan(source)
    mav = mavlink2.MAVLink(None, srcSystem=vehicle.target_system, srcComponent=vehicle.target_component)
    write = mav.param_value_encode(b"COMPASS_OFS_X", 123.0, 9, 0, 65535).pack(mav)
    path = tmp_path / "change.tlog"
    path.write_bytes(b"".join(records[:middle]) + records[middle][:8] + write + b"".join(records[middle:]))
    recording = scan(path)
    fast = _fast_events_as_reference(recording)
    at = next(k for k, e in enumerate(fast) if isinstance(e, ev.ParamEvent) and e.value == 123.0)
    before = next(e.sample for e in reversed(fast[:at]) if isinstance(e, ev.SampleEvent) and e.sample.instance == 0)
    after = next(e.sample for e in fast[at:] if isinstance(e, ev.SampleEvent) and e.sample.instance == 0)
    old = {e.name: e.value for e in fast[:at] if isinstance(e, ev.ParamEvent)}  # in force just before
    new = old | {"COMPASS_OFS_X": 123.0}
    firmware = recording.firmware
    np.testing.assert_allclose(before.raw_ut, firmware.unapply(before.streamed_ut, old, 0), atol=1e-9)
    np.testing.assert_allclose(after.raw_ut, firmware.unapply(after.streamed_ut, new, 0), atol=1e-9)
    # ArduPilot adds COMPASS_OFS (mG): raising it lowers the raw field the streamed one came from
    assert not np.allclose(after.raw_ut, firmware.unapply(after.streamed_ut, old, 0), atol=1.0)


def test_resume_reads_single_events():
    recording = scan(RECORDINGS / "px4_2compass_tumble.tlog")
    assert not any(isinstance(e, ev.SampleBatch) for e in single_events(recording))


def test_a_non_finite_attitude_is_dropped_without_a_warning(tmp_path):
    """Fuzz case R4: an ATTITUDE with an infinite roll printed numpy's RuntimeWarning."""
    import warnings

    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from gcs_magcal.logs.records import message_ids, read_buffer, walk_records

    source = RECORDINGS / "px4_2compass_tumble.tlog"
    buf = read_buffer(source)
    starts, lengths, _ = walk_records(buf)
    _, msgid = message_ids(buf, starts)
    records = [buf[s - 8:s + n].tobytes() for s, n in zip(starts.tolist(), lengths.tolist(), strict=True)]
    k = int(np.flatnonzero(msgid == mavlink2.MAVLINK_MSG_ID_ATTITUDE)[len(records) // 10 % 50])
    parser = mavlink2.MAVLink(None)
    old = parser.decode(bytearray(records[k][8:]))
    mav = mavlink2.MAVLink(None, srcSystem=old.get_srcSystem(), srcComponent=old.get_srcComponent())
    bad = mav.attitude_encode(old.time_boot_ms, float("inf"), old.pitch, old.yaw, 0, 0, 0).pack(mav)
    path = tmp_path / "inf.tlog"
    path.write_bytes(b"".join(records[:k]) + records[k][:8] + bad + b"".join(records[k + 1:]))
    recording = scan(path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fast = list(_flat(tlog_reader.events(recording)))
    _assert_as_reference(fast, recording)


SMALL_WINDOWS = ["ardupilot_onboard_accept.tlog", "px4_onboard_cal_protocol.tlog", "flight_box_B_trim.tlog",
                 "ardusub-small.tlog"]


@pytest.mark.parametrize("name", SMALL_WINDOWS)
def test_small_stretches_give_the_reference_events(name, monkeypatch):
    """The file read in 64 KB stretches (a long log's stretches in miniature): every stretch's
    records, batches and one-by-one messages join up as the reference's single stream."""
    monkeypatch.setattr(tlog_reader, "WINDOW_BYTES", 1 << 16)
    recording = scan(RECORDINGS / name)
    fast = _fast_events_as_reference(recording)
    # the second pass reuses the first pass's walk; walking the file again gives the same
    assert recording.record_index is not None
    recording.record_index = None
    again = list(_flat(tlog_reader.events(recording)))
    assert len(again) == len(fast)
    for a, b in zip(again, fast, strict=True):
        _same(a, b)


def _with_param_at(source, tmp_path, fractions, name, value):
    """``source`` with a vehicle PARAM_VALUE ``name`` = ``value`` inserted at each fraction of its records."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from gcs_magcal.logs.records import read_buffer, walk_records

    buf = read_buffer(source)
    starts, lengths, _ = walk_records(buf)
    records = [buf[s - 8:s + n].tobytes() for s, n in zip(starts.tolist(), lengths.tolist(), strict=True)]
    vehicle = scan(source)
    mav = mavlink2.MAVLink(None, srcSystem=vehicle.target_system, srcComponent=vehicle.target_component)
    write = mav.param_value_encode(name.encode(), value, 9, 0, 65535).pack(mav)
    for at in sorted((int(f * len(records)) for f in fractions), reverse=True):
        records.insert(at, records[at][:8] + write)
    path = tmp_path / f"{source.stem}_{name}.tlog"
    path.write_bytes(b"".join(records))
    return path


@pytest.mark.parametrize("fraction", [0.02, 0.5])
def test_motor_compensation_switched_on_follows_the_current(tmp_path, monkeypatch, fraction):
    """COMPASS_MOT_X set during a flight (MOTCT 2: per amp): from then on each sample is un-applied
    with the battery current in force when it came. Before it, the reader follows only the motor
    state each stretch ends with (the un-apply does not depend on it); that state must be the
    reference's when the switch comes."""
    monkeypatch.setattr(tlog_reader, "WINDOW_BYTES", 1 << 16)
    path = _with_param_at(RECORDINGS / "ardupilot_flight.tlog", tmp_path, [fraction], "COMPASS_MOT_X", 25.0)
    recording = scan(path)
    fast = _fast_events_as_reference(recording)
    from gcs_magcal.firmware.base import MotorState
    from gcs_magcal.firmware.decoder import apply_affine

    at = next(k for k, e in enumerate(fast) if isinstance(e, ev.ParamEvent) and e.name == "COMPASS_MOT_X")
    after = [e.sample for e in fast[at:] if isinstance(e, ev.SampleEvent) and e.sample.instance == 0]
    idle = recording.decoder_firmware().unapply_affine(recording.params, 0, motor=MotorState(0.0, 0.0, False))
    streamed = np.array([s.streamed_ut for s in after])
    motor_term = np.abs(np.array([s.raw_ut for s in after]) - apply_affine(idle, streamed))
    assert motor_term.max() > 1.0  # µT: the current was flowing, so the test follows a motor state


def test_status_texts_read_in_bulk_keep_the_repeat_rule(tmp_path):
    """Status texts that say nothing (EKF lane switches …) are read in bulk, not by pymavlink;
    one between two equal compass lines must still make the second one news, as on a link."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from gcs_magcal.logs.records import read_buffer, walk_records

    source = RECORDINGS / "ardupilot_onboard_accept.tlog"
    buf = read_buffer(source)
    starts, lengths, _ = walk_records(buf)
    records = [buf[s - 8:s + n].tobytes() for s, n in zip(starts.tolist(), lengths.tolist(), strict=True)]
    vehicle = scan(source)
    mav = mavlink2.MAVLink(None, srcSystem=vehicle.target_system, srcComponent=vehicle.target_component)
    line, noise = b"Mag(0) good orientation: 0 0.7", b"EKF3 IMU0 switching to compass 1"
    texts = [line, noise, line, line, noise, noise, line]  # news: 1st, 3rd (after noise), 7th
    at = len(records) // 2
    for k, text in enumerate(texts):
        records.insert(at + 2 * k, records[at + 2 * k][:8] + mav.statustext_encode(6, text).pack(mav))
    path = tmp_path / "texts.tlog"
    path.write_bytes(b"".join(records))
    fast = _fast_events_as_reference(scan(path))
    said = [e for e in fast if isinstance(e, ev.OnboardEvent) and e.text == line.decode()]
    assert len(said) == 3
