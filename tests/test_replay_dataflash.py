"""DataFlash replay: both MAG layouts, the calibration in force per sample, damaged files."""

import json

import numpy as np
import pytest
from dataflash_support import RECORDINGS, dataflash_maker

from gcs_magcal.errors import InputError
from gcs_magcal.replay import replay, scan


def _offsets(session):
    return {o.instance: o.fit.calibration.offset for o in session.outcomes}


def test_legacy_mag2_mag3_layout_gives_the_same_result(tmp_path):
    path = tmp_path / "legacy.bin"
    truth = dataflash_maker().write_log(path, legacy=True)
    recording = scan(path)
    assert recording.instances == {0, 1, 2}
    session, _ = replay(path)
    for c in truth["compasses"]:
        np.testing.assert_allclose(_offsets(session)[c["instance"]], c["calibration"]["offset_ut"], atol=0.1)


def test_each_sample_is_unapplied_with_the_calibration_then_in_force():
    """Un-applying every sample with the final PARM values only would mix two ellipsoids."""
    from gcs_magcal import events as ev
    from gcs_magcal.fit import fit
    from gcs_magcal.logs.dataflash import events as dataflash_events

    session, recording = replay(RECORDINGS / "ardupilot_dataflash.bin")
    truth = json.loads((RECORDINGS / "ardupilot_dataflash.json").read_text())
    events = [e.sample for e in dataflash_events(recording) if isinstance(e, ev.SampleEvent)]
    for c in truth["compasses"][:2]:  # the two compasses whose calibration changes mid-log
        index, true_offset = c["instance"], np.asarray(c["calibration"]["offset_ut"])
        assert np.linalg.norm(_offsets(session)[index] - true_offset) < 0.1
        streamed = np.array([s.streamed_ut for s in events if s.instance == index])
        wrong = fit(recording.firmware.unapply(streamed, recording.params, index))
        assert np.linalg.norm(wrong.calibration.offset - true_offset) > 2.0


def test_selecting_one_compass(tmp_path):
    from gcs_magcal.session.machine import SessionConfig

    session, _ = replay(RECORDINGS / "ardupilot_dataflash.bin", config=SessionConfig(compasses=frozenset({1})))
    assert [o.instance for o in session.outcomes] == [1]
    with pytest.raises(InputError, match="no readings of compass 3"):
        replay(RECORDINGS / "ardupilot_dataflash.bin", config=SessionConfig(compasses=frozenset({3})))


def test_truncated_log_still_replays(tmp_path):
    data = (RECORDINGS / "ardupilot_dataflash.bin").read_bytes()
    path = tmp_path / "cut.bin"
    path.write_bytes(data[: len(data) * 2 // 3 + 7])  # cut in the middle of a message
    session, _ = replay(path)
    truth = json.loads((RECORDINGS / "ardupilot_dataflash.json").read_text())
    assert session.state.value == "review"
    for c in truth["compasses"]:
        np.testing.assert_allclose(_offsets(session)[c["instance"]], c["calibration"]["offset_ut"], atol=0.3)


def test_garbage_in_the_middle_is_skipped(tmp_path):
    data = bytearray((RECORDINGS / "ardupilot_dataflash.bin").read_bytes())
    mid = len(data) // 2
    data[mid:mid + 300] = bytes(range(256)) + bytes(44)
    path = tmp_path / "damaged.bin"
    path.write_bytes(bytes(data))
    session, _ = replay(path)
    assert session.state.value == "review" and all(o.accepted for o in session.outcomes)


@pytest.mark.parametrize("content, match", [
    (b"", "is empty"),
    (b"\x00" * 4000, "not an ArduPilot DataFlash log"),
    (b"\xa3\x95\x80" + b"\x00" * 200, "no magnetometer readings"),
])
def test_unusable_files_are_input_errors_naming_the_problem(tmp_path, content, match):
    path = tmp_path / "bad.bin"
    path.write_bytes(content)
    with pytest.raises(InputError, match=match):
        replay(path)


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        replay(tmp_path / "nothing.bin")
    with pytest.raises(InputError, match="is a folder"):
        replay(tmp_path)


def test_corrupt_tlog_is_an_input_error(tmp_path):
    path = tmp_path / "noise.tlog"
    path.write_bytes(np.random.default_rng(3).integers(0, 256, 20_000, dtype=np.uint8).tobytes())
    with pytest.raises(InputError):
        replay(path)
