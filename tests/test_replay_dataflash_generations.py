"""DataFlash logs of every ArduPilot generation, and damaged ones, replay without a word from
pymavlink's reader on the screen (its complaints are counted instead)."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from gcs_magcal.replay import replay
from gcs_magcal.session.recording import scan

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"


def _maker():
    spec = importlib.util.spec_from_file_location("make_dataflash", RECORDINGS / "make_dataflash.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("generation", ["3.2", "3.6", "4.x"])
def test_each_generation_calibrates_to_the_truth(tmp_path, generation):
    """3.2: TimeMS rows, PARM Name,Value, offsets only; 3.6: MAG2/MAG3, MOfs*, no COMPASS_SCALE."""
    path = tmp_path / f"gen_{generation}.bin"
    truth = _maker().write_log(path, generation=generation)
    recording = scan(path)
    assert recording.instances == {0, 1, 2}
    assert recording.params_complete  # the PARM block at the start of the log is the whole list
    session, _ = replay(path)
    got = {o.instance: o for o in session.outcomes}
    for c in truth["compasses"]:
        outcome = got[c["instance"]]
        assert outcome.accepted, outcome.reasons
        np.testing.assert_allclose(outcome.fit.calibration.offset, c["calibration"]["offset_ut"], atol=0.5)


def test_a_generation_without_soft_iron_has_no_dia_parameters(tmp_path):
    path = tmp_path / "old.bin"
    _maker().write_log(path, generation="3.2")
    params = scan(path).params
    assert "COMPASS_OFS_X" in params and not [k for k in params if "DIA" in k or "ODI" in k or "SCALE" in k]


def test_damaged_log_prints_nothing_of_pymavlink_and_counts_the_damage(capfd):
    from gcs_magcal.cli import main

    path = RECORDINGS / "ardupilot_dataflash_damaged.bin"
    meta = json.loads(path.with_suffix(".json").read_text())
    code = main(["replay", str(path), "--json"])
    out, err = capfd.readouterr()  # file-descriptor level: a C extension's writes are caught too
    assert code == 0, err
    for noise in ("bad header", "Skipped", "unknown msg type", "Failed to parse"):
        assert noise not in out and noise not in err
    report = json.loads(out)
    assert report["recording"]["damaged_stretches_skipped"] == meta["damaged_stretches"]
    assert f"{meta['damaged_stretches']} damaged stretches skipped" in err
    for entry, true in zip(report["compasses"], meta["compasses"], strict=True):
        assert entry["accepted"], entry["reasons"]
        np.testing.assert_allclose(entry["offset_ut"], true["calibration"]["offset_ut"], atol=0.3)


def test_a_row_cut_by_junk_is_dropped_not_fitted(tmp_path):
    """Junk written into the middle of a MAG row: the row reads with a plausible time and a wild
    field; without the check the fit of that compass was off by hundreds of µT."""
    data = bytearray((RECORDINGS / "ardupilot_dataflash.bin").read_bytes())
    mid = data.index(b"\xa3\x95", len(data) // 2)
    data[mid + 12:mid + 12] = bytes(range(7, 250))
    path = tmp_path / "cut.bin"
    path.write_bytes(bytes(data))
    session, recording = replay(path)
    assert recording.damaged >= 1
    truth = json.loads((RECORDINGS / "ardupilot_dataflash.json").read_text())
    for o, c in zip(session.outcomes, truth["compasses"], strict=True):
        np.testing.assert_allclose(o.fit.calibration.offset, c["calibration"]["offset_ut"], atol=0.3)


def test_rows_whose_format_lacks_their_columns_are_skipped(tmp_path):
    """A damaged FMT row gives ATT / GPS / PARM / MAG other columns (fuzz case R1: AttributeError:
    Roll); such rows are left out, the rest of the log still reads."""
    maker = _maker()
    path = tmp_path / "odd.bin"
    log = maker.DataFlashWriter(path)
    log.define("PARM", "QNff", "TimeUS,Name,Value,Default")
    log.define("ATT", "Qhh", "TimeUS,DesRoll,Foo")
    log.define("GPS", "QB", "TimeUS,Status")
    log.define("MAG", "QBhhN", "TimeUS,I,MagX,MagY,MagZ")  # MagZ as text
    log.define("MAG2", "Qhhhhhhhhh", "TimeUS,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOX,MOY,MOZ")
    log.write("PARM", 1000, "COMPASS_OFS2_X", 10.0, 0.0)
    for k in range(50):
        log.write("ATT", 2000 + k, 1, 2)
        log.write("GPS", 2000 + k, 3)
        log.write("MAG", 2000 + k, 0, 100, 200, "junk")
        log.write("MAG2", 2000 + k, 100 + k, 200, 300, 0, 0, 0, 0, 0, 0)
    log.close()
    recording = scan(path)
    from gcs_magcal.session.dataflash_reader import events

    samples = [e.sample for e in events(recording) if hasattr(e, "sample")]
    assert {s.instance for s in samples} == {1} and len(samples) == 50
