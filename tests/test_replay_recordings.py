"""``replay`` on every recording in recordings/, checked against its JSON sidecar's truth.

Each recording (tlog or DataFlash .bin) has a sidecar ``<name>.json``; its ``compasses`` list the
true calibration per stream index (``calibration``: ``offset_ut``, ``matrix``; ``ideal_params``)
and ``expect`` says what must come out: "ok" (accepted, close to the truth, the right parameter
slots), "truncated" (still replays; as good as its own uncertainty says), "coverage-limited"
(the gate refuses a full ellipsoid) or "error…" (an InputError). Replay un-applies the
calibration in force at each sample, so the recordings whose parameters change mid-way only
pass if that is done per sample.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from gcs_magcal.errors import ExitCode

RECORDINGS = Path(__file__).resolve().parents[1] / "recordings"
FILES = sorted(p for p in RECORDINGS.iterdir() if p.suffix in (".tlog", ".bin") and p.with_suffix(".json").exists())


def sidecar(path: Path) -> dict:
    return json.loads(path.with_suffix(".json").read_text())


def expectation(meta: dict) -> str:
    expect = meta.get("expect", "ok")
    return expect if isinstance(expect, str) else expect.get("result", "ok")


def test_recordings_are_present():
    assert any(p.suffix == ".bin" for p in FILES)
    assert FILES


@pytest.mark.parametrize("path", FILES, ids=[p.name for p in FILES])
def test_replay_json_matches_the_sidecar_truth(path, capsys):
    """``gcs-magcal replay FILE --json`` on every recording, judged against its sidecar."""
    from gcs_magcal.cli import main

    meta = sidecar(path)
    expect = expectation(meta)
    code = main(["replay", str(path), "--json"])
    captured = capsys.readouterr()
    if expect.startswith("error"):
        assert code == ExitCode.INPUT and captured.out == "" and captured.err.startswith("error: ")
        return
    assert code in (ExitCode.OK, ExitCode.REFUSED), captured.err
    report = json.loads(captured.out)
    assert report["autopilot"] == meta["autopilot"]
    truth = {int(c["instance"]): c for c in meta["compasses"]}
    # a slot the parameters list but that never streams is reported silent (PX4 SITL's CAL_MAG1)
    silent = {c["instance"] for c in report["compasses"] if c.get("silent")}
    got = {c["instance"]: c for c in report["compasses"] if c["instance"] not in silent}
    assert set(got) == set(truth) and not silent & set(truth)
    for index, entry in got.items():
        true = truth[index]
        assert entry["device_id"] == true["device_id"]
        if expect == "coverage-limited":
            # too few directions for an ellipsoid: the gate refuses it (an offset-only fit may pass)
            assert not entry["accepted"] or entry["model"] == "offset"
            assert entry["accepted"] or any("cover" in r for r in entry["reasons"])
            continue
        assert entry["offset_ut"] is not None, entry["reasons"]
        offset_ut, matrix = entry["offset_ut"], entry["matrix"]
        if true.get("orientation_in_force", true.get("orientation")) != true.get("orientation"):
            # mounted otherwise than the firmware is told: the rotation check must find the mount,
            # and the calibration written is the fit moved into that body frame
            rotation = entry["rotation"]
            assert rotation["found"]["value"] == true["orientation"] and rotation["changed"], rotation
            offset_ut, matrix = rotation["offset_ut"], rotation["matrix"]
        elif "orientation_in_force" in true:
            assert entry["rotation"]["status"] == "confirmed", entry["rotation"]
        err = np.abs(np.subtract(offset_ut, true["calibration"]["offset_ut"]))
        if expect == "truncated":
            # cut short: it still replays, and the fit's own uncertainty says how good it is
            assert np.all(err < 0.5 + 6 * np.asarray(entry["offset_std_ut"])), (index, err)
            continue
        assert entry["accepted"], entry["reasons"]
        assert np.all(err < 0.5), (path.name, index, err)
        if any("holds offsets only" in w for w in entry["warnings"]):
            # no DIA/ODI on this firmware (ArduPilot 3.2): offsets only, the soft iron stays
            assert entry["model"] == "offset" and not [n for n in entry["params"] if "DIA" in n or "ODI" in n]
            continue
        np.testing.assert_allclose(matrix, true["calibration"]["matrix"], atol=0.02)
        assert entry["residual_rms_ut"] < 1.0
        ideal = true.get("ideal_params")
        if ideal:
            # the right parameter slot (PX4 finds it by device id, not stream index) and the right signs
            assert set(entry["params"]) == set(ideal)
            for name, value in entry["params"].items():
                if "OFS" in name:  # ArduPilot, mG, added
                    assert value == pytest.approx(ideal[name], abs=5.0), name
                elif name.endswith("OFF"):  # PX4, gauss, subtracted
                    assert value == pytest.approx(ideal[name], abs=0.005), name


def test_replay_cli_json_on_the_dataflash_log(capsys):
    from gcs_magcal.cli import main

    path = RECORDINGS / "ardupilot_dataflash.bin"
    assert main(["replay", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    truth = sidecar(path)
    assert report["autopilot"] == "ardupilot" and report["format"] == "dataflash"
    for entry, true in zip(report["compasses"], truth["compasses"], strict=True):
        assert entry["instance"] == true["instance"] and entry["device_id"] == true["device_id"]
        assert entry["accepted"] and entry["reasons"] == []
        np.testing.assert_allclose(entry["offset_ut"], true["calibration"]["offset_ut"], atol=0.1)
        # ArduPilot adds COMPASS_OFS (mG) where the model subtracts b (µT): OFS = −10 b
        suffix = "" if entry["instance"] == 0 else str(entry["instance"] + 1)
        ofs = [entry["params"][f"COMPASS_OFS{suffix}_{a}"] for a in "XYZ"]
        np.testing.assert_allclose(ofs, -10 * np.asarray(true["calibration"]["offset_ut"]), atol=1.0)
        assert set(entry) >= {"samples", "coverage", "model", "matrix", "field_strength_ut", "residual_rms_ut",
                              "offset_std_ut", "heading_error_deg", "params"}
