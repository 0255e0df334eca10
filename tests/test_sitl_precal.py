"""A real ArduPilot's tumble with a wrong calibration in force: our result within 1 mG of truth.

``recordings/no_onboard_tumble_precal.tlog`` (copied from ``../shared/datasets/ardupilot-sitl``)
is ArduCopter 4.7-dev SITL, tumbling for 152 simulated seconds with compass 0 already corrected
by a wrong calibration (COMPASS_OFS (-20, 45, -30), DIA (1.02, 0.98, 1), ODI (0.01, 0, 0)). The
streamed field is ``M·(raw + OFS)``, so replay must un-apply that calibration before fitting, and
the result must be the ideal parameters of the injected error (sidecar ``ideal_params``:
COMPASS_OFS (30, 170, -90), COMPASS_SCALE·M = E = [[1.1, 0, .02], [0, .92, -.02], [.02, -.02, 1]]).
A fit of the samples as streamed lands some 50 mG away (the source README: implied (52, 123, -60)).

The fit has no field-strength reference here, so the matrix is compared by its shape: both
COMPASS_SCALE·M and E scaled to determinant 1 (ardupilot-sitl/README.md, "Mapping truth").
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from fuzz_support import ROOT, run_argv

PATH = ROOT / "recordings" / "no_onboard_tumble_precal.tlog"
SIDECAR = json.loads(PATH.with_suffix(".json").read_text())


def ardupilot_matrix(params: dict[str, float], suffix: str) -> np.ndarray:
    """COMPASS_SCALE·M(DIA, ODI), M = [[DIA_X, ODI_X, ODI_Y], [ODI_X, DIA_Y, ODI_Z], [ODI_Y, ODI_Z, DIA_Z]]."""
    d = [params[f"COMPASS_DIA{suffix}_{a}"] for a in "XYZ"]
    o = [params[f"COMPASS_ODI{suffix}_{a}"] for a in "XYZ"]
    scale = params.get(f"COMPASS_SCALE{suffix}", 1.0) or 1.0
    return scale * np.array([[d[0], o[0], o[1]], [o[0], d[1], o[2]], [o[1], o[2], d[2]]])


def shape(matrix: np.ndarray) -> np.ndarray:
    return matrix / np.cbrt(np.linalg.det(matrix))


@pytest.fixture(scope="module")
def report():
    outcome = run_argv(["replay", str(PATH), "--json"], PATH.name, timeout_s=120.0)
    assert outcome.verdict == "report", f"{outcome.detail}\n{outcome.traceback or outcome.output}"
    return outcome.report


@pytest.mark.parametrize("instance", [0, 1, 2])
def test_offsets_within_1_mg_of_the_ideal_after_undoing_the_calibration_in_force(report, instance):
    entry = next(c for c in report["compasses"] if c["instance"] == instance)
    true = SIDECAR["compasses"][instance]
    suffix = "" if instance == 0 else str(instance + 1)
    assert entry["accepted"], entry["reasons"]
    # the calibration in force was read from the log's PARAM_VALUEs, not assumed
    assert entry["old_params"][f"COMPASS_OFS{suffix}_X"] == pytest.approx(true["in_force"][f"COMPASS_OFS{suffix}_X"])
    ofs = np.array([entry["params"][f"COMPASS_OFS{suffix}_{a}"] for a in "XYZ"])
    ideal = np.array([true["ideal_params"][f"COMPASS_OFS{suffix}_{a}"] for a in "XYZ"])
    assert np.all(np.abs(ofs - ideal) <= 1.0), (ofs, ideal)


def test_soft_iron_shape_within_0_005_of_the_truth(report):
    entry = next(c for c in report["compasses"] if c["instance"] == 0)
    ours = shape(ardupilot_matrix(entry["params"], ""))
    truth = shape(ardupilot_matrix(SIDECAR["compasses"][0]["ideal_params"], ""))
    assert np.abs(ours - truth).max() <= 0.005, ours - truth
