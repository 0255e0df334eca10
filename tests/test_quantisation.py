"""int16 milligauss truncated toward zero on the wire (RAW_IMU / SCALED_IMU*, ArduPilot and PX4):
the decode takes each count's expected value, n + ½·sign(n) mG, so no axis is biased toward zero.

The firmware side is modelled here from the reference (a C cast of the float field to int16:
ardupilot.md "Resolution/rate", px4-gcs-peers.md §3.1 ``msg.xmag = sensor_mag.x * 1000.0f``),
not from gcs_magcal.firmware; the messages go through real pymavlink framing.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_firmware_wire import raw_imu, scaled_imu

from gcs_magcal.firmware import get_firmware
from gcs_magcal.firmware.decoder import mag_columns
from gcs_magcal.fit import fit
from gcs_magcal.fit import synthetic as syn

MESSAGES = {"ardupilot": lambda k, mg: raw_imu(k, mg), "px4": lambda k, mg: scaled_imu(1, k, mg)}


def _wire(field_mg: np.ndarray) -> np.ndarray:
    """What the firmware sends: the float field cast to int16 (truncation toward zero)."""
    return np.trunc(field_mg).astype(np.int64)


def _decode(autopilot: str, counts: np.ndarray) -> np.ndarray:
    fw = get_firmware(autopilot)
    return np.array([fw.decode(MESSAGES[autopilot](k + 1, row))[1] for k, row in enumerate(counts)])


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_truncated_counts_decode_to_their_expected_value(autopilot):
    rng = np.random.default_rng(7)
    true_mg = rng.uniform(-600.0, 600.0, size=(2000, 3))
    true_mg = true_mg[np.all(np.abs(true_mg) >= 1.0, axis=1)]  # n = 0 spans (−1, 1): centred anyway
    err_ut = _decode(autopilot, _wire(true_mg)) - true_mg / 10.0
    # every reading within half a count of the truth, and no bias on either side of zero: taking
    # n itself is 0.05 µT toward zero, the wrong sign of the ½ is 0.1 µT toward zero
    assert np.abs(err_ut).max() <= 0.05 + 1e-9
    for side in (true_mg > 0, true_mg < 0):
        assert abs(float(err_ut[side].mean())) < 0.005


def test_zero_count_stays_zero_and_bulk_decode_agrees():
    fw = get_firmware("ardupilot")
    counts = np.array([[0, 5, -5], [1, -1, 300], [-2500, 0, 7]])
    one_by_one = _decode("ardupilot", counts)
    assert np.allclose(one_by_one[0], [0.0, 0.55, -0.55])
    columns = {"xmag": counts[:, 0], "ymag": counts[:, 1], "zmag": counts[:, 2],
               "time_usec": np.arange(1, 4), "id": np.zeros(3, dtype=int)}
    _, _, bulk, present = mag_columns(fw, "RAW_IMU", columns)
    assert present.all() and np.array_equal(bulk, one_by_one)


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_fitted_offset_is_not_pulled_toward_zero(autopilot):
    """A large hard iron keeps each axis on one side of zero, so a half-count bias per reading
    becomes a 0.05 µT-per-axis offset error; decoded at the expected value it vanishes."""
    rng = np.random.default_rng(11)
    offset_ut = np.array([120.0, -90.0, 70.0])  # |offset| > field: every axis keeps its sign
    distortion = 50.0 * np.eye(3)
    raw_ut = syn.samples(rng, syn.body_directions(rng, 3000), distortion, offset_ut, 0.03)
    decoded = _decode(autopilot, _wire(raw_ut * 10.0))  # identity calibration in force: streamed = raw
    result = fit(decoded, field_strength=50.0)
    assert np.abs(result.calibration.offset - offset_ut).max() < 0.015
