"""One flight, two files: the tlog and the DataFlash log of one real ArduPilot SITL flight
(recordings/flight_box_A_trim.tlog and flight_box_A_dataflash_trim.bin) ingested into a real
DuckDB file are one flight with two linked sources; a disagreement beyond σ is said.

The rows are the per-log analysis's own (the task a Dask worker runs), written by the store
and linked by the history, as ``fleet ingest`` does after its cluster has run."""

from __future__ import annotations

from pathlib import Path

import pytest

from gcs_magcal.fleet.analysis import LogResult, analyse_log
from gcs_magcal.fleet.history import DISAGREE_Z, link_flights
from gcs_magcal.fleet.report import build, table_lines
from gcs_magcal.fleet.store import Store

RECORDINGS = Path(__file__).resolve().parent.parent / "recordings"
PAIR = ("flight_box_A_trim.tlog", "flight_box_A_dataflash_trim.bin")


@pytest.fixture(scope="module")
def results() -> dict[str, LogResult]:
    return {name: analyse_log(RECORDINGS / name, f"hash-{name}") for name in PAIR}


def _store(tmp_path: Path, results: dict[str, LogResult]) -> Store:
    store = Store(tmp_path / "fleet.duckdb")
    run_id = store.start_run([str(RECORDINGS)], 1)
    store.write_results(results.values(), run_id)
    store.set_flights(link_flights(store))
    return store


def test_the_pair_overlaps_in_time_and_vehicle(results: dict[str, LogResult]) -> None:
    tlog, bin_ = (results[n].log for n in PAIR)
    assert tlog["error"] is None and bin_["error"] is None
    assert tlog["time_source"] == bin_["time_source"] == "gps"
    overlap = min(tlog["end_time"], bin_["end_time"]) - max(tlog["start_time"], bin_["start_time"])
    assert overlap.total_seconds() > 120  # a 3½-minute flight, both sources nearly all of it
    assert tlog["sysid"] == bin_["sysid"] == 1
    devices = [sorted(r["device_id"] for r in results[n].rows) for n in PAIR]
    assert devices[0] == devices[1] and len(devices[0]) == 3


def test_one_flight_two_linked_rows_and_the_verdicts_source(results: dict[str, LogResult],
                                                            tmp_path: Path) -> None:
    with _store(tmp_path, results) as store:
        logs = store.query("SELECT path, kind, flight_id, flight_role FROM logs ORDER BY kind")
        assert len(store.query("SELECT * FROM compass_rows")) == 6  # both logs' rows are kept
        report = build(store)
        lines = table_lines(report)
    assert [log["kind"] for log in logs] == ["dataflash", "tlog"]
    assert logs[0]["flight_id"] == logs[1]["flight_id"] is not None
    assert sorted(log["flight_role"] for log in logs) == ["primary", "secondary"]
    assert report["logs"]["flights"] == 1 and report["logs"]["ingested"] == 2
    assert lines[0].startswith("2 logs (1 flights)")
    (vehicle,) = report["vehicles"]
    assert vehicle["vehicle"] == results[PAIR[0]].log["vehicle"]  # the DataFlash log took the tlog's
    paths = {log["kind"]: log["path"] for log in logs}
    for compass in vehicle["compasses"]:
        (point,) = compass["history"]  # counted once
        other = "tlog" if point["source"] == "dataflash" else "dataflash"
        assert point["source"] in ("tlog", "dataflash")
        assert point["other_sources"] == [paths[other]]
        # the verdict's source fitted this compass (the tlog trim streams compass 0 only), and of
        # those the one with the smaller σ
        fitted = {n: r for n in PAIR for r in results[n].rows
                  if r["instance"] == compass["instance"] and r.get("offset_std_ut")}
        best = min(fitted.values(), key=lambda r: sum(r["offset_std_ut"]))
        assert point["offset_ut"] == pytest.approx(best["offset_ut"], abs=1e-4), compass["instance"]
        assert point["source"] == ("tlog" if best is fitted.get(PAIR[0]) else "dataflash")
        assert not any("disagree" in r for r in compass["reasons"])  # the two agree within σ


def test_two_sources_beyond_their_sigma_are_flagged(results: dict[str, LogResult], tmp_path: Path) -> None:
    shifted = {n: LogResult(dict(r.log), [dict(row) for row in r.rows]) for n, r in results.items()}
    row = shifted[PAIR[1]].rows[0]
    sigma = max(row["offset_std_ut"])
    row["offset_ut"] = [row["offset_ut"][0] + 3 * DISAGREE_Z * sigma, *row["offset_ut"][1:]]
    with _store(tmp_path, shifted) as store:
        report = build(store)
    (vehicle,) = report["vehicles"]
    reasons = {c["instance"]: c["reasons"] for c in vehicle["compasses"]}
    assert any("tlog and dataflash" in r or "dataflash and tlog" in r for r in reasons[0]), reasons[0]
    assert not any("disagree" in r for r in reasons[1] + reasons[2])


def test_one_replay_gives_the_fits_of_replay_flight(results: dict[str, LogResult]) -> None:
    """The analysis reads a flight log once (the state from the first pass, the flight fit as the
    replay's judgement): its fits are those of ``replay --flight``'s own route, to the bit."""
    from gcs_magcal.replay import replay
    from gcs_magcal.session.flight import calibrate_flight

    for name in PAIR:
        session, _ = replay(RECORDINGS / name, final_judge=calibrate_flight)
        fits = {o.instance: o.fit for o in session.outcomes}
        rows = results[name].rows
        assert results[name].log["motion"] == "flight"
        assert {r["instance"] for r in rows} == set(fits)
        for row in rows:
            fit = fits[row["instance"]]
            if fit is None:
                assert row.get("offset_ut") is None
                continue
            assert row["offset_ut"] == [float(v) for v in fit.calibration.offset]
            assert row["offset_std_ut"] == [float(v) for v in fit.offset_std]
