"""Plain replay points to ``--flight`` only for a flight: the vehicle climbed while armed (or
drawing current). A still vehicle is not a flight, however much its altitude estimate wanders.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gcs_magcal.cli import main
from gcs_magcal.fit.pairing import Series
from gcs_magcal.logs.recording import scan
from gcs_magcal.session.flight import VehicleState, read_vehicle_state

RECORDINGS = Path(__file__).resolve().parent.parent / "recordings"
NOTE = "this is a flight log"


def test_the_still_px4_sitl_session_is_not_called_a_flight(capsys: pytest.CaptureFixture[str]):
    """Real PX4 SITL, disarmed and level on the ground for 125 s: its GPS altitude wanders by
    more than the 3 m a climb needs, which used to make replay call it a flight log."""
    path = RECORDINGS / "px4_onboard_cal_protocol.tlog"
    main(["replay", str(path)])
    assert NOTE not in capsys.readouterr().out
    main(["replay", str(path), "--json"])
    assert "flight_log" not in json.loads(capsys.readouterr().out)
    assert not read_vehicle_state(scan(path)).is_flight


def test_a_real_sitl_flight_still_gets_the_note(capsys: pytest.CaptureFixture[str]):
    main(["replay", str(RECORDINGS / "flight_box_B_trim.tlog"), "--json"])
    assert json.loads(capsys.readouterr().out)["flight_log"] is True


def _state(times_s, height_m, armed, current_a=None) -> VehicleState:
    t = np.asarray(times_s, dtype=float)
    return VehicleState(current_a=None if current_a is None else Series.of(t, current_a),
                        height_m=Series.of(t, height_m), armed=Series.of(t, armed))


def test_a_climb_counts_only_while_powered():
    t = np.arange(10.0)
    up = np.linspace(0.0, 20.0, 10)
    assert _state(t, up, np.ones(10)).is_flight
    # armed on the bench, then carried up 20 m disarmed: not a flight
    assert not _state(t, up, [1, 1, 0, 0, 0, 0, 0, 0, 0, 0]).is_flight
    # never armed but drawing flight current (a DataFlash log without arming rows)
    assert _state(t, up, np.zeros(10), current_a=np.full(10, 20.0)).is_flight
    # armed and still: no climb
    assert not _state(t, np.full(10, 0.4), np.ones(10)).is_flight


def test_an_old_dataflash_log_with_timems_rows_reads_its_state():
    """ArduPilot 3.2 DataFlash rows carry TimeMS, not TimeUS (this used to be a traceback)."""
    state = read_vehicle_state(scan(RECORDINGS / "ardupilot_dataflash_3_2.bin"))
    assert not state.is_flight


def test_damaged_dataflash_state_rows_are_left_out_not_a_traceback(tmp_path: Path):
    """Plain replay reads the vehicle state of a log whose positions climbed; a damaged FMT gives
    BAT / POS rows other columns or text (fuzz-style damage): those rows are left out."""
    from dataflash_support import dataflash_maker

    path = tmp_path / "odd_state.bin"
    log = dataflash_maker().DataFlashWriter(path)
    log.define("BAT", "QBN", "TimeUS,Inst,Curr")  # Curr as text
    log.define("POS", "Qf", "TimeUS,Alt")  # no RelHomeAlt
    log.define("CTUN", "Qf", "TimeUS,ThO")
    log.define("MAG", "QBhhh", "TimeUS,I,MagX,MagY,MagZ")
    for k in range(20):
        log.write("MAG", 1000 + k, 0, 100, 200, 300)
        log.write("BAT", 1000 + k, 0, "junk")
        log.write("POS", 1000 + k, 10.0 * k)
        log.write("CTUN", 1000 + k, 0.5)
    log.close()
    state = read_vehicle_state(scan(path))
    assert state.current_a is None and state.height_m is None and len(state.throttle.values) == 20
    assert not state.is_flight
