"""The firmwares' rotation enums against their own definitions, entry by entry.

ArduPilot: each expected vector is transcribed from the text of ``Vector3::rotate`` in
``libraries/AP_Math/vector3.cpp`` (a swap-and-negate per case), so a sign flip in the
Euler-angle table of :mod:`gcs_magcal.firmware.rotations` fails here. PX4: the entries
``rotate_3f`` special-cases (``src/lib/conversion/rotation.cpp``), and ``rot_lookup``
through ``get_rot_matrix`` for the rest.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from gcs_magcal.firmware import rotations as rot

H = math.sqrt(0.5)
S7, C7 = 0.1218693434051474899781908334262, 0.99254615164132198312785249072476


def _r90(x, y, z):  # roll 90: tmp = z; z = y; y = -tmp
    return x, -z, y


def _r270(x, y, z):  # roll 270: tmp = z; z = -y; y = tmp
    return x, z, -y


def _r180(x, y, z):
    return x, -y, -z


def _p90(x, y, z):  # pitch 90: tmp = z; z = -x; x = tmp
    return z, y, -x


def _p270(x, y, z):  # pitch 270: tmp = z; z = x; x = -tmp
    return -z, y, x


def _p180(x, y, z):
    return -x, y, -z


def _y45(x, y, z):
    return H * (x - y), H * (x + y), z


def _y90(x, y, z):
    return -y, x, z


def _y135(x, y, z):
    return -H * (x + y), H * (x - y), z


def _y270(x, y, z):
    return y, -x, z


def _then(*steps):
    def f(x, y, z):
        for step in steps:
            x, y, z = step(x, y, z)
        return x, y, z
    return f


#: ArduPilot rotate(), case by case
AP_ROTATE = {
    0: lambda x, y, z: (x, y, z),
    1: _y45, 2: _y90, 3: _y135,
    4: lambda x, y, z: (-x, -y, z),
    5: lambda x, y, z: (H * (y - x), -H * (x + y), z),
    6: _y270,
    7: lambda x, y, z: (H * (x + y), H * (y - x), z),
    8: _r180,
    9: lambda x, y, z: (H * (x + y), H * (x - y), -z),
    10: lambda x, y, z: (y, x, -z),
    11: lambda x, y, z: (H * (y - x), H * (y + x), -z),
    12: _p180,
    13: lambda x, y, z: (-H * (x + y), H * (y - x), -z),
    14: lambda x, y, z: (-y, -x, -z),
    15: lambda x, y, z: (H * (x - y), -H * (x + y), -z),
    16: _r90, 17: _then(_r90, _y45), 18: _then(_r90, _y90), 19: _then(_r90, _y135),
    20: _r270, 21: _then(_r270, _y45), 22: _then(_r270, _y90), 23: _then(_r270, _y135),
    24: _p90, 25: _p270,
    26: lambda x, y, z: (-y, -x, -z),  # shares the case of 14
    27: lambda x, y, z: (y, x, -z),  # shares the case of 10
    28: _then(_r90, _p90), 29: _then(_r180, _p90), 30: _then(_r270, _p90),
    31: _then(_r90, _p180), 32: _then(_r270, _p180), 33: _then(_r90, _p270),
    34: _then(_r180, _p270), 35: _then(_r270, _p270), 36: _then(_r90, _p180, _y90),
    37: _then(_r90, _y270),
    38: lambda x, y, z: (0.14303897231223747232853327204793 * x + 0.36877648650320382639478111741482 * y
                         - 0.91844638134308709265241077446262 * z,
                         -0.33213277779664740485543461545603 * x - 0.85628942146641884303193137384369 * y
                         - 0.39554550256296522325882847326284 * z,
                         -0.93232380121551217122544130688766 * x + 0.36162457008209242248497616856184 * y),
    39: lambda x, y, z: (H * (x - z), y, H * (x + z)),
    40: _then(_r90, lambda x, y, z: (H * (x - z), y, H * (x + z))),
    41: lambda x, y, z: (C7 * x + S7 * z, y, -S7 * x + C7 * z),
    42: lambda x, y, z: (x, H * (y - z), H * (y + z)),
    43: lambda x, y, z: (x, H * (y + z), H * (z - y)),
}

#: PX4 rotate_3f (the version whose get_rot_matrix is Dcmf(Eulerf(rot_lookup))), case by case;
#: the cases it does not list go through rot_lookup (tested as proper rotations below)
PX4_ROTATE = {k: AP_ROTATE[k] for k in (*range(26), 39)}
PX4_ROTATE.update({
    18: lambda x, y, z: (z, x, y),  # ROLL_90_YAW_90: tmp = x; x = z; z = y; y = tmp
    22: lambda x, y, z: (-z, x, -y),  # ROLL_270_YAW_90
    26: lambda x, y, z: (-y, -x, -z), 27: lambda x, y, z: (y, x, -z),
    28: lambda x, y, z: (y, -z, -x), 29: lambda x, y, z: (-z, -y, -x),
    30: lambda x, y, z: (-y, z, -x), 31: lambda x, y, z: (-x, -z, -y),
    32: lambda x, y, z: (-x, z, y), 33: lambda x, y, z: (-y, -z, x),
    34: lambda x, y, z: (z, -y, x), 35: lambda x, y, z: (y, z, x),
    36: lambda x, y, z: (z, -x, -y), 37: lambda x, y, z: (-z, -x, y),
    38: lambda x, y, z: (0.146371 * x + 0.362280 * y - 0.920505 * z,
                         -0.344827 * x - 0.853477 * y - 0.390731 * z, -0.927184 * x + 0.374607 * y),
    40: lambda x, y, z: (H * (x - y), -z, H * (x + y)),
    41: lambda x, y, z: (-x, -z, -y), 42: lambda x, y, z: (z, -x, -y),
    43: lambda x, y, z: (-z, -y, -x),
    44: lambda x, y, z: (-0.987688 * x - 0.156434 * z, -y, -0.156434 * x + 0.987688 * z),
    45: lambda x, y, z: (H * (x + z), y, H * (z - x)),
})

PROBES = [np.array(v, dtype=float) for v in ((1, 0, 0), (0, 1, 0), (0, 0, 1), (0.3, -1.7, 2.9))]


@pytest.mark.parametrize("value", sorted(rot.ARDUPILOT_NAMES))
def test_ardupilot_matrix_is_rotate(value: int) -> None:
    entry = rot.lookup("ardupilot", value)
    assert set(AP_ROTATE) == set(rot.ARDUPILOT_NAMES)
    for v in PROBES:
        np.testing.assert_allclose(entry.matrix @ v, AP_ROTATE[value](*v), atol=1e-12)


@pytest.mark.parametrize("value", sorted(PX4_ROTATE))
def test_px4_matrix_is_rotate_3f(value: int) -> None:
    entry = rot.lookup("px4", value)
    for v in PROBES:
        np.testing.assert_allclose(entry.matrix @ v, PX4_ROTATE[value](*v), atol=5e-6)


@pytest.mark.parametrize("value", sorted(rot.PX4_ANGLES_DEG))
def test_px4_matrix_is_proper_rotation(value: int) -> None:
    m = rot.lookup("px4", value).matrix
    np.testing.assert_allclose(m @ m.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(m) == pytest.approx(1.0)


def test_px4_38_integer_angles_differ_from_ardupilot_literal() -> None:
    # PX4 uses roll 90, pitch 68, yaw 293; ArduPilot a literal (68.8°, 293.3°) matrix
    ap, px = rot.lookup("ardupilot", 38).matrix, rot.lookup("px4", 38).matrix
    assert 0.005 < np.abs(ap - px).max() < 0.05


def test_words() -> None:
    assert rot.lookup("ardupilot", 6).words == "yaw 270°"
    assert rot.lookup("ardupilot", 14).words == "roll 180°, yaw 270°"
    assert rot.lookup("ardupilot", 0).words == "none"
    assert rot.lookup("ardupilot", 41).words == "pitch 7°"
    assert rot.lookup("px4", 41).words == "roll 270°, yaw 180°"
    assert rot.lookup("px4", 38).words == "roll 90°, pitch 68°, yaw 293°"
    assert rot.lookup("ardupilot", 6).describe() == "6 (yaw 270°)"


@pytest.mark.parametrize(("firmware", "value"), [("ardupilot", 100), ("ardupilot", 101), ("ardupilot", 102),
                                                 ("px4", 100), ("px4", -1), ("ardupilot", 77)])
def test_values_without_a_fixed_rotation(firmware: str, value: int) -> None:
    entry = rot.lookup(firmware, value)
    assert entry.matrix is None and entry.reason


def test_duplicates_left_out_of_candidates() -> None:
    values = [c.value for c in rot.candidates("ardupilot")]
    assert 26 not in values and 27 not in values and 14 in values and 10 in values
    assert rot.canonical(rot.lookup("ardupilot", 26)).value == 14
    assert len(values) == len(rot.ARDUPILOT_NAMES) - 2


@pytest.mark.parametrize("firmware", ["ardupilot", "px4"])
def test_the_simulators_own_table_agrees(firmware: str) -> None:
    """The simulated vehicle transcribes the enums itself (it must not import the tool's): two
    independent readings of the firmware source, entry by entry."""
    from gcs_magcal.sim.frames import sensor_rotation

    for value, entry in rot.TABLES[firmware].items():
        np.testing.assert_allclose(sensor_rotation(value, firmware), entry.matrix, atol=1e-9, err_msg=str(value))
