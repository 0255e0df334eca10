"""The 80-section grid against ArduPilot's definition (AP_Math/AP_GeodesicGrid), worked by hand.

Face i of the icosahedron is (a, b, c) in ArduPilot's table; a ray p = α a + β b + γ c with
α, β, γ > 0 crosses face i. Its sub-triangle follows from the coefficients on the midpoints
ma = (a+b)/2, mb = (b+c)/2, mc = (c+a)/2: with p's weights (α, β, γ) on (a, b, c) those are
x = α + β − γ, y = β + γ − α, z = α + γ − β (each up to the same positive factor); x < 0 →
sub 3 (corner c), else y < 0 → sub 1 (corner a), else z < 0 → sub 2 (corner b), else 0.
"""

import numpy as np
import pytest

from gcs_magcal.coach.coverage import (
    DISPLAY_CENTRES,
    SECTION_CENTRES,
    TRIANGLES,
    CoverageMap,
    display_cells_of,
    mask_from_bytes,
    mask_to_bytes,
    section_of,
    sections_of,
)

G = (1 + 5**0.5) / 2


def test_face_table_is_ardupilots():
    # First rows of AP_GeodesicGrid's _triangles, and the opposite half is the negation.
    assert np.allclose(TRIANGLES[0], [(-G, 1, 0), (-1, 0, -G), (-G, -1, 0)])
    assert np.allclose(TRIANGLES[7], [(1, 0, -G), (G, 1, 0), (0, G, -1)])
    assert np.allclose(TRIANGLES[9], [(0, G, -1), (-G, 1, 0), (-1, 0, -G)])
    assert np.allclose(TRIANGLES[10:], -TRIANGLES[:10])


@pytest.mark.parametrize(
    "face, weights, section",
    [
        # Centroid of face 0: x = y = z > 0 → sub 0.
        (0, (1, 1, 1), 0),
        # Near vertex a of face 0: (0.8, 0.1, 0.1) → y = 0.1 + 0.1 − 0.8 < 0 → sub 1.
        (0, (0.8, 0.1, 0.1), 1),
        # Near vertex b: z = 0.1 + 0.1 − 0.8 < 0 (x, y > 0) → sub 2 → 4·0 + 2.
        (0, (0.1, 0.8, 0.1), 2),
        # Near vertex c of face 7: x = 0.1 + 0.1 − 0.8 < 0 → sub 3 → 4·7 + 3 = 31.
        (7, (0.1, 0.1, 0.8), 31),
        # Face 13 = −face 3, centroid → 4·13 = 52.
        (13, (1, 1, 1), 52),
        # Face 19, near its vertex a → 4·19 + 1 = 77.
        (19, (0.7, 0.2, 0.1), 77),
    ],
)
def test_sections_worked_by_hand(face, weights, section):
    p = np.asarray(weights, dtype=float) @ TRIANGLES[face]
    assert section_of(p) == section
    assert section_of(5.0 * p) == section  # only the direction counts


def test_opposite_direction_is_forty_sections_on():
    v = np.random.default_rng(0).normal(size=(2000, 3))
    assert np.array_equal(sections_of(-v), (sections_of(v) + 40) % 80)


def test_zero_and_nonfinite_have_no_section():
    assert section_of([0.0, 0.0, 0.0]) == -1
    assert sections_of([[np.nan, 1.0, 0.0], [1.0, 2.0, 3.0]])[0] == -1


def test_every_section_and_cell_centre_maps_to_itself_and_cells_nest():
    assert np.array_equal(sections_of(SECTION_CENTRES), np.arange(80))
    assert np.array_equal(display_cells_of(DISPLAY_CENTRES), np.arange(320))
    v = np.random.default_rng(1).normal(size=(5000, 3))
    assert np.array_equal(display_cells_of(v) // 4, sections_of(v))


def test_completion_mask_layout_is_mag_cal_progress():
    mask = np.zeros(80, dtype=bool)
    mask[[0, 9, 31, 79]] = True
    data = mask_to_bytes(mask)
    assert len(data) == 10
    # bit section % 8 of byte section // 8
    assert data[0] == 0x01 and data[1] == 0x02 and data[3] == 0x80 and data[9] == 0x80
    assert sum(data) == 0x01 + 0x02 + 0x80 + 0x80
    assert np.array_equal(mask_from_bytes(list(data)), mask)
    with pytest.raises(ValueError, match="10 bytes"):
        mask_from_bytes(b"\x00" * 9)


def test_coverage_map_bytes_name_the_sections_hit():
    cov = CoverageMap()
    for face, w, _sec in [(0, (1, 1, 1), 0), (7, (0.1, 0.1, 0.8), 31)]:
        cov.add(50.0 * (np.asarray(w, float) @ TRIANGLES[face]))
    assert cov.completion_mask_bytes() == bytes([0x01, 0, 0, 0x80, 0, 0, 0, 0, 0, 0])
    assert cov.n_lit == 2 and cov.fraction == pytest.approx(2 / 80)
