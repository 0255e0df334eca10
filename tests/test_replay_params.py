"""``replay --params FILE``: a log without the vehicle's parameters (QGroundControl keeps them in a
cache and often records no download) replays with the calibration from a saved parameter file.

The log is a real ArduPilot SITL tlog from recordings/ with every PARAM_VALUE taken out, written
with the real tlog framing (8-byte timestamp, then the frame) into the test's tmp dir.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from gcs_magcal.errors import InputError
from gcs_magcal.logs.recording import scan
from gcs_magcal.logs.records import message_ids, read_buffer, walk_records
from gcs_magcal.replay import replay

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"
SOURCE = RECORDINGS / "no_onboard_tumble_precal.tlog"
PARAM_VALUE = 22


def _without_param_values(src: Path, dst: Path) -> None:
    buf = read_buffer(src)
    starts, lengths, _ = walk_records(buf)
    _, msgid = message_ids(buf, starts)
    dst.write_bytes(b"".join(buf[s - 8:s + n].tobytes()
                             for s, n, m in zip(starts.tolist(), lengths.tolist(), msgid.tolist(), strict=True)
                             if m != PARAM_VALUE))


def _calibration_params() -> dict[str, float]:
    """The COMPASS_* values in force at the end of the source log (as its own PARAM_VALUEs say)."""
    return {k: v for k, v in scan(SOURCE).params.items() if k.startswith("COMPASS_")}


def _offsets(session):
    return {o.instance: np.asarray(o.fit.calibration.offset) for o in session.outcomes if o.fit is not None}


@pytest.fixture(scope="module")
def stripped(tmp_path_factory):
    path = tmp_path_factory.mktemp("qgc") / "no_params.tlog"
    _without_param_values(SOURCE, path)
    return path


def test_without_params_the_refusal_names_the_missing_download_and_the_fix(stripped, capsys):
    from gcs_magcal.cli import main

    with pytest.raises(InputError, match="no parameter download") as err:
        replay(stripped)
    assert "--params FILE" in err.value.hint
    assert main(["replay", str(stripped)]) == 4
    said = " ".join(capsys.readouterr().err.split())
    assert "no parameter download" in said and "--params FILE" in said


@pytest.mark.parametrize("layout", ["mission_planner", "mavproxy", "qgc"])
def test_a_saved_parameter_file_supplies_the_calibration(stripped, tmp_path, layout):
    params = _calibration_params()
    if layout == "qgc":
        path = tmp_path / "vehicle.params"
        lines = ["# Onboard parameters for Vehicle 1", "#", "# Vehicle-Id Component-Id Name Value Type"]
        lines += [f"1\t1\t{k}\t{v!r}\t9" for k, v in params.items()]
    else:
        path = tmp_path / "vehicle.param"
        sep = "," if layout == "mission_planner" else " "
        lines = ["#NOTE: 17/12/2026 saved from the vehicle"] + [f"{k}{sep}{v!r}" for k, v in params.items()]
    path.write_text("\n".join(lines) + "\n")
    session, recording = replay(stripped, params_file=path)
    assert recording.params_in_log == 0 and not recording.params_complete
    assert session.state.value == "review"
    original, _ = replay(SOURCE)
    truth = {c["instance"]: c for c in json.loads(SOURCE.with_suffix(".json").read_text())["compasses"]}
    got, ref = _offsets(session), _offsets(original)
    assert set(got) == set(ref) == set(truth)
    for index, offset in got.items():
        np.testing.assert_allclose(offset, ref[index], atol=0.3)
        np.testing.assert_allclose(offset, truth[index]["calibration"]["offset_ut"], atol=0.6)


def test_the_logs_own_values_replace_the_files_as_they_arrive(tmp_path):
    """The file is what was in force from the start; the log's PARAM_VALUEs still update it."""
    wrong = {k: (v + 500.0 if "OFS" in k else v) for k, v in _calibration_params().items()}
    path = tmp_path / "old.param"
    path.write_text("".join(f"{k},{v}\n" for k, v in wrong.items()))
    with_file, recording = replay(SOURCE, params_file=path)
    assert recording.params["COMPASS_OFS_X"] == scan(SOURCE).params["COMPASS_OFS_X"]
    original, _ = replay(SOURCE)
    for index, offset in _offsets(with_file).items():
        np.testing.assert_allclose(offset, _offsets(original)[index], atol=0.3)


def test_a_missing_or_unreadable_params_file_is_an_input_error(stripped, tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        replay(stripped, params_file=tmp_path / "nothing.param")
    bad = tmp_path / "bad.param"
    bad.write_text("COMPASS_OFS_X\n")
    with pytest.raises(InputError, match="line 1"):
        replay(stripped, params_file=bad)


def test_simulator_parameters_never_reach_the_session():
    """SITL logs carry the simulator's truth as SIM_*; the readers leave them out."""
    session, recording = replay(SOURCE)
    assert not [k for k in recording.params if k.startswith("SIM_")]
    assert not [k for k in session.params if k.startswith("SIM_")]
