"""Replay judges a recording's samples in bulk (``CalibrationSession.accept_samples``, coverage
``extend``); a live session one by one (``accept_sample``, coverage ``add``). On real recordings
— SITL's duplicated samples, a damaged copy with non-finite and saturated readings, the onboard
calibrator changing the calibration mid-log — both must accept the same samples, refuse the
others for the same reasons and keep the same coverage."""

from pathlib import Path

import numpy as np
import pytest

import gcs_magcal.replay as replay_module
from gcs_magcal.logs.recording import single_events

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"


def _damaged(tmp_path: Path) -> Path:
    """ardupilot_onboard_accept.tlog with some readings saturated (xmag at the int16 limit, the
    frame re-encoded by pymavlink as the vehicle's) and some frames recorded twice."""
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    src = mavutil.mavlink_connection(str(RECORDINGS / "ardupilot_onboard_accept.tlog"))
    out = tmp_path / "saturated.tlog"
    with open(out, "wb") as f:
        k = 0
        while (msg := src.recv_match()) is not None:
            if msg.get_type() == "BAD_DATA":
                continue
            buf = msg.get_msgbuf()
            if msg.get_type() == "RAW_IMU":
                k += 1
                if 300 <= k < 340:
                    msg.xmag = 32767
                    buf = msg.pack(mavlink2.MAVLink(None, srcSystem=msg.get_srcSystem(),
                                                    srcComponent=msg.get_srcComponent()))
                if 400 <= k < 420:  # the same frame twice: a duplicated timestamp
                    f.write(int(msg._timestamp * 1e6).to_bytes(8, "big") + bytes(buf))
            f.write(int(msg._timestamp * 1e6).to_bytes(8, "big") + bytes(buf))
    return out


def _outcome(session):
    return {index: (np.asarray(t.raw), np.asarray(t.times_us), dict(t.rejected), t.coverage.kept_ut, t.n_readings)
            for index, t in session.tracks.items()}


@pytest.mark.parametrize("name", ["ardupilot_onboard_accept.tlog", "flight_box_B_trim.tlog",
                                  "px4_onboard_cal_protocol.tlog", "saturated"])
def test_bulk_replay_accepts_as_one_by_one(name, tmp_path, monkeypatch):
    path = _damaged(tmp_path) if name == "saturated" else RECORDINGS / name
    bulk, _ = replay_module.replay(path)
    monkeypatch.setattr(replay_module, "events", lambda recording, progress=None: single_events(recording))
    single, _ = replay_module.replay(path)
    a, b = _outcome(bulk), _outcome(single)
    assert a.keys() == b.keys() and a
    for index in a:
        raw_a, times_a, rejected_a, kept_a, n_a = a[index]
        raw_b, times_b, rejected_b, kept_b, n_b = b[index]
        assert np.array_equal(raw_a, raw_b) and np.array_equal(times_a, times_b)
        assert rejected_a == rejected_b and n_a == n_b
        assert np.array_equal(kept_a, kept_b)
    if name == "saturated":
        assert a[0][2].get("saturated") == 40 and a[0][2].get("duplicate", 0) >= 20
