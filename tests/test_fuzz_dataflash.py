"""DataFlash framing under damage the fuzz benchmark makes: a junk FMT row, an FMT row whose type
byte is damaged. The log still replays, and each damaged stretch is counted once."""

from __future__ import annotations

import json
import struct

import pytest
from fuzz_support import ROOT, run_argv

from gcs_magcal.logs.dataflash import DataFlashMessages
from gcs_magcal.logs.recording import scan

SOURCE = ROOT / "recordings" / "ardupilot_dataflash.bin"
FMT_ROW = b"\xa3\x95\x80"


def _fmt_rows(data: bytes) -> dict[str, int]:
    """Name → offset of each FMT row (89 bytes: type, length, name[4], format[16], columns[64])."""
    out, p = {}, data.find(FMT_ROW)
    while p >= 0 and data[p:p + 3] == FMT_ROW:
        out[data[p + 5:p + 9].rstrip(b"\0").decode()] = p
        p += 89
    return out


def test_a_junk_fmt_row_is_skipped_not_the_whole_log(tmp_path):
    """An FMT row with a format character no DataFlash layout has (junk that starts like a row):
    pymavlink's reader refused the whole log ("Unsupported format char"); the rows after it are
    still the vehicle's, so the log calibrates as before and the bad row counts as damage."""
    data = SOURCE.read_bytes()
    rows = _fmt_rows(data)
    end_of_fmts = max(rows.values()) + 89
    junk = FMT_ROW + struct.pack("<BB4s16s64s", 0xF0, 12, b"JUNK", b"Q?", b"TimeUS,What")
    path = tmp_path / "junk_fmt.bin"
    path.write_bytes(data[:end_of_fmts] + junk + data[end_of_fmts:])
    outcome = run_argv(["replay", str(path), "--json"], "junk FMT row", timeout_s=60)
    assert outcome.verdict == "report", outcome.detail
    assert outcome.report["recording"]["damaged_stretches_skipped"] >= 1
    clean = json.loads((ROOT / "recordings" / "ardupilot_dataflash.json").read_text())
    for entry, true in zip(outcome.report["compasses"], clean["compasses"], strict=True):
        assert entry["accepted"], entry["reasons"]
        assert entry["offset_ut"] == pytest.approx(true["calibration"]["offset_ut"], abs=0.3)


def test_rows_of_a_type_whose_fmt_is_damaged_are_each_one_stretch(tmp_path):
    """The ATT FMT row's type byte damaged: every ATT row is then of an undefined type and skipped
    up to the next row (as pymavlink frames them), one damaged stretch per row, and no
    magnetometer row is lost."""
    data = bytearray(SOURCE.read_bytes())
    fmt_at = _fmt_rows(bytes(data))["ATT"]
    att_type, att_length = data[fmt_at + 3], data[fmt_at + 4]
    header = bytes((0xA3, 0x95, att_type))
    # the rows whose stretch ends before the last 528 bytes (garbage there is no stretch: pymavlink)
    att_rows = sum(1 for p in range(len(data) - 528 - att_length) if data[p:p + 3] == header)
    data[fmt_at + 3] = 0xF1  # a type no row has
    path = tmp_path / "att_fmt.bin"
    path.write_bytes(bytes(data))
    before, after = scan(SOURCE), scan(path)
    assert after.damaged == att_rows
    assert after.instances == before.instances
    mags = [m for m in DataFlashMessages(path, ("MAG",)) if m.get_type() == "MAG"]
    assert len(mags) == sum(1 for m in DataFlashMessages(SOURCE, ("MAG",)) if m.get_type() == "MAG")


def test_an_fmt_naming_more_columns_than_it_has_is_damage_not_a_crash(tmp_path):
    """A damaged FMT row whose Columns name more columns than its Format has (a bit flipped into
    a ","): pymavlink's DFMessage then raised IndexError for a column it named but could not hold.
    AP_Logger never writes such a row, so its type is taken as undefined: its rows are skipped as
    damage, and a log with no other compass is refused clearly."""
    from dataflash_support import dataflash_maker

    maker = dataflash_maker()
    path = tmp_path / "columns.bin"
    log = maker.DataFlashWriter(path)
    log.define("PARM", "QNf", "TimeUS,Name,Value")
    log.define("MAG", "QBhh", "TimeUS,I,MagX,MagY,MagZ")  # MagZ named, not held
    log.write("PARM", 1000, "COMPASS_OFS_X", 10.0)
    for k in range(50):
        log.write("MAG", 2000 + k, 0, 100 + k, 200)
    log.close()
    messages = DataFlashMessages(path)
    assert [m.get_type() for m in messages] == ["FMT", "FMT", "PARM"] and messages.damaged >= 1
    outcome = run_argv(["replay", str(path), "--json"], "columns", timeout_s=60)
    assert outcome.verdict == "error", f"{outcome.detail} {outcome.where}"
    assert "contains no magnetometer readings" in outcome.detail
