"""DataFlash logs of every ArduPilot generation, and damaged ones, replay without a word from
pymavlink's reader on the screen (its complaints are counted instead)."""

import json

import numpy as np
import pytest
from dataflash_support import RECORDINGS, dataflash_maker

from gcs_magcal.logs.recording import scan
from gcs_magcal.replay import replay


@pytest.mark.parametrize("generation", ["3.2", "3.6", "4.x"])
def test_each_generation_calibrates_to_the_truth(tmp_path, generation):
    """3.2: TimeMS rows, PARM Name,Value, offsets only; 3.6: MAG2/MAG3, MOfs*, no COMPASS_SCALE."""
    path = tmp_path / f"gen_{generation}.bin"
    truth = dataflash_maker().write_log(path, generation=generation)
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
    dataflash_maker().write_log(path, generation="3.2")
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
    maker = dataflash_maker()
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
    from gcs_magcal.logs.dataflash import events

    samples = [e.sample for e in events(recording) if hasattr(e, "sample")]
    assert {s.instance for s in samples} == {1} and len(samples) == 50


#: one compass's calibration in force, far from identity so the motor term's place shows:
#: (M − I)·MO is tens of mG, against 1 mG of int16 truncation
_OFS_MG = np.array([-120.0, 85.0, 40.0])
_DIA = np.array([1.2, 0.85, 1.1])
_ODI = np.array([0.05, -0.04, 0.03])


def _motor_log(path, generation: str, raw_mg: np.ndarray, motor_mg: np.ndarray) -> None:
    """A one-compass log whose MAG rows carry a logged motor term, corrected the way that
    generation's ``correct_field`` does it (written out here, independently of the tool):
    before 4.0 ``mag += OFS; mag += motor_offset; mag = M·mag``, since ``M·(s·(raw + OFS)) + MO``."""
    maker = dataflash_maker()
    log = maker.DataFlashWriter(path)
    M = maker._symmetric(list(_DIA), list(_ODI))
    params = {"COMPASS_MOTCT": 2.0, "AHRS_ORIENTATION": 0.0, "COMPASS_DEV_ID": 97539.0, "COMPASS_ORIENT": 0.0,
              "COMPASS_USE": 1.0}
    for axis, o, d, od in zip("XYZ", _OFS_MG, _DIA, _ODI, strict=True):
        params |= {f"COMPASS_OFS_{axis}": o, f"COMPASS_DIA_{axis}": d, f"COMPASS_ODI_{axis}": od,
                   f"COMPASS_MOT_{axis}": 1.0}
    if generation == "4.x":
        params["COMPASS_SCALE"] = 1.0
        log.define("PARM", "QNff", "TimeUS,Name,Value,Default")
        log.define("MAG", "QBhhhhhhhhhBI", "TimeUS,I,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOX,MOY,MOZ,Health,S")
    else:
        log.define("PARM", "QNf", "TimeUS,Name,Value")
        log.define("MAG", "QhhhhhhhhhB", "TimeUS,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOfsX,MOfsY,MOfsZ,Health")
    for name, value in sorted(params.items()):
        log.write("PARM", 1000, name, value, *([0.0] if generation == "4.x" else []))
    for k, (raw, mo) in enumerate(zip(raw_mg, motor_mg, strict=True)):
        corrected = M @ (raw + _OFS_MG) + mo if generation == "4.x" else M @ (raw + _OFS_MG + mo)
        mag = np.trunc(corrected).astype(int).tolist()
        ofs, mot = np.rint(_OFS_MG).astype(int).tolist(), np.rint(mo).astype(int).tolist()
        if generation == "4.x":
            log.write("MAG", 2_000_000 + k * 100_000, 0, *mag, *ofs, *mot, 1, 0)
        else:
            log.write("MAG", 2_000_000 + k * 100_000, *mag, *ofs, *mot, 1)
    log.close()


@pytest.mark.parametrize("generation", ["3.6", "4.x"])
def test_the_logged_motor_term_comes_out_where_the_firmware_put_it_in(tmp_path, generation):
    """Before 4.0 ArduPilot adds the motor term before the soft-iron matrix, since 4.0 after it
    (ardupilot.md §2.1). Each row's raw field must come back within the int16 truncation; taking
    the term out on the wrong side of M is off by (M − I)·MO, about 3 µT here."""
    from gcs_magcal.logs.dataflash import events

    rng = np.random.default_rng(4)
    raw_mg = rng.normal(0.0, 300.0, (40, 3))
    motor_mg = np.rint(np.outer(np.linspace(20.0, 200.0, 40), [1.0, -0.8, 0.6]))  # a current ramp × MOT
    path = tmp_path / f"motor_{generation}.bin"
    _motor_log(path, generation, raw_mg, motor_mg)
    recording = scan(path)
    assert recording.params_complete and ("COMPASS_SCALE" in recording.params) == (generation == "4.x")
    samples = [e.sample for e in events(recording) if hasattr(e, "sample")]
    assert len(samples) == 40 and all(s.calibration_known for s in samples), samples[0].reason
    got_ut = np.array([s.raw_ut for s in samples])
    np.testing.assert_allclose(got_ut, raw_mg / 10.0, atol=0.2)
