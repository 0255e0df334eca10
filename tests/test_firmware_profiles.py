"""The profile data itself: messages and fields exist in pymavlink, names fit MAVLink, packaging."""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_magcal.firmware import get_firmware, profile
from gcs_magcal.firmware.profile import ProfileError, load_profile

REPO = Path(__file__).resolve().parent.parent


@pytest.mark.parametrize("name", ["ardupilot", "px4"])
def test_messages_fields_and_names_are_real(name):
    fw = get_firmware(name)
    for inst in fw.profile.instances:
        cls = mavlink.mavlink_map[inst["message_id"]]
        assert cls.msgname == inst["message"]
        assert set(inst["fields"]) | {inst["time_field"]} <= set(cls.fieldnames)
    valid_types = {mavlink.MAV_PARAM_TYPE_INT8, mavlink.MAV_PARAM_TYPE_INT16, mavlink.MAV_PARAM_TYPE_INT32,
                   mavlink.MAV_PARAM_TYPE_REAL32}
    for param in fw.known_params():
        assert len(param) <= 16, param  # PARAM_VALUE.param_id is char[16]
        assert fw.param_type(param) in valid_types
    assert fw.mag_message_ids == {i["message"]: i["message_id"] for i in fw.profile.instances}


def test_stream_indices_are_the_documented_messages():
    assert get_firmware("ardupilot").mag_messages == {"RAW_IMU": 0, "SCALED_IMU2": 1, "SCALED_IMU3": 2}
    assert get_firmware("px4").mag_messages == {"SCALED_IMU": 0, "SCALED_IMU2": 1, "SCALED_IMU3": 2}


def test_limits_match_the_firmware_sources():
    ap = get_firmware("ardupilot").limits
    assert ap["offsets_max_default_mg"] == 1800 and (ap["diagonal_min"], ap["diagonal_max"]) == (0.2, 5.0)
    assert ap["scale_min"] == pytest.approx(1 / 1.5) and ap["scale_max"] == 1.5
    assert (ap["radius_min_mg"], ap["radius_max_mg"]) == (150, 950)
    px = get_firmware("px4").limits
    assert (px["scale_min"], px["scale_max"], px["radius_min_g"], px["radius_max_g"]) == (0.1, 3.0, 0.2, 0.7)
    assert (px["apply_threshold_offset_g"], px["apply_threshold_scale"], px["offset_warn_g"]) == (0.005, 0.01, 1.3)


def test_wheel_packs_the_profiles_where_the_loader_looks():
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    force = pyproject["tool"]["hatch"]["build"]["targets"]["wheel"]["force-include"]
    assert force["mavlink_defs"] == "gcs_magcal/_mavlink_defs"
    assert profile._PACKAGED == REPO / "gcs_magcal" / "_mavlink_defs"


def test_packaged_copy_wins_and_bad_profiles_are_clear_errors(tmp_path, monkeypatch):
    packaged = tmp_path / "_mavlink_defs"
    shutil.copytree(REPO / "mavlink_defs", packaged)
    text = (packaged / "px4.toml").read_text().replace("apply_threshold_scale = 0.01", "apply_threshold_scale = 0.02")
    (packaged / "px4.toml").write_text(text)
    (packaged / "ardupilot.toml").write_text("name = [")
    monkeypatch.setattr(profile, "_PACKAGED", packaged)
    load_profile.cache_clear()
    try:
        assert load_profile("px4").limits["apply_threshold_scale"] == 0.02
        with pytest.raises(ProfileError, match="not valid TOML"):
            load_profile("ardupilot")
        with pytest.raises(ProfileError, match="not found"):
            load_profile("inav")
    finally:
        load_profile.cache_clear()
