"""The upload plan: names, signs, units, order and ArduPilot's dev-id save (pure)."""

from __future__ import annotations

import numpy as np
import pytest
from test_gate_checks import AP_PARAMS, PX4_PARAMS

from gcs_magcal.calibration import Calibration
from gcs_magcal.firmware import get_firmware
from gcs_magcal.upload.plan import make_plan, param_role
from gcs_magcal.upload.verify import notices

SOFT = np.array([[1.05, 0.02, 0.0], [0.02, 0.97, -0.01], [0.0, -0.01, 1.0]]) * 48.0 / 50.0


def test_ardupilot_plan_has_the_right_signs_units_order_and_dev_id_saves():
    fw = get_firmware("ardupilot")
    cals = {0: Calibration([10.0, -20.0, 3.0], SOFT, 48.0), 2: Calibration([-1.0, 2.0, 30.0], np.eye(3), 48.0)}
    plan = make_plan(fw, AP_PARAMS, cals)
    new = plan.new_values
    # OFS is *added* by ArduPilot and in mG: OFS = −10 · b. A flipped sign or µT would fail here.
    assert new["COMPASS_OFS_X"] == pytest.approx(-100.0) and new["COMPASS_OFS_Y"] == pytest.approx(200.0)
    assert new["COMPASS_OFS3_Z"] == pytest.approx(-300.0)
    roles = [param_role(n) for n in plan.names]
    assert roles.index("offset") > max(i for i, r in enumerate(roles) if r in ("diag", "offdiag", "scale"))
    assert all(r != "other" for r in roles)
    assert plan.old_values["COMPASS_OFS_X"] == 0.0 and all(c.changed for c in plan.changes if c.role == "offset")
    # One SET_SENSOR_OFFSETS per compass: p1 = 2 for compass 1, 6 for compass 3, p2..p4 the new OFS.
    assert [step.command for step in plan.commands] == [242, 242]
    first, third = plan.commands
    assert first.params[:4] == (2.0, new["COMPASS_OFS_X"], new["COMPASS_OFS_Y"], new["COMPASS_OFS_Z"])
    assert third.params[0] == 6.0 and third.params[3] == new["COMPASS_OFS3_Z"]
    assert first.fallback.command == 241 and first.fallback.params[1] == 76.0
    # Forward model with the plan's values reproduces the calibration (corrected = A (raw − b)).
    raw = np.array([[30.0, 5.0, -40.0], [-10.0, 45.0, 2.0]])
    after = {**AP_PARAMS, **new}
    np.testing.assert_allclose(fw.correct(raw, after, 0), cals[0].correct(raw), atol=1e-4)
    table = plan.format_table()
    assert "COMPASS_OFS_X" in table and "-100" in table and "SET_SENSOR_OFFSETS" in table


def test_ardupilot_plan_never_writes_an_all_zero_offset():
    plan = make_plan(get_firmware("ardupilot"), AP_PARAMS, {0: Calibration(np.zeros(3), np.eye(3), 48.0)})
    offsets = [c.new for c in plan.changes if c.role == "offset"]
    assert len(offsets) == 3 and any(v != 0.0 for v in offsets)
    assert max(abs(v) for v in offsets) < 0.11  # a negligible nudge, not a real offset


def test_px4_plan_uses_gauss_subtracted_offsets_and_no_commands():
    fw = get_firmware("px4")
    cal = Calibration([10.0, -20.0, 3.0], SOFT, 48.0)
    plan = make_plan(fw, PX4_PARAMS, {0: cal})
    new = plan.new_values
    assert new["CAL_MAG0_XOFF"] == pytest.approx(0.10) and new["CAL_MAG0_YOFF"] == pytest.approx(-0.20)
    assert new["CAL_MAG0_XSCALE"] == pytest.approx(SOFT[0, 0], rel=1e-6)
    assert new["CAL_MAG0_XODIAG"] == pytest.approx(SOFT[0, 1], rel=1e-6)
    assert plan.commands == ()
    assert [c.role for c in plan.changes][-3:] == ["offset"] * 3
    raw = np.array([[30.0, 5.0, -40.0]])
    np.testing.assert_allclose(fw.correct(raw, {**PX4_PARAMS, **new}, 0), cal.correct(raw), atol=1e-4)


def test_px4_small_changes_are_flagged_as_needing_a_reboot():
    fw = get_firmware("px4")
    params = {**PX4_PARAMS, "CAL_MAG0_XOFF": 0.1}
    plan = make_plan(fw, params, {0: Calibration([10.2, 0.0, 0.0], np.eye(3), 48.0)})  # XOFF +0.002 G
    told = " ".join(notices(plan, fw))
    assert "CAL_MAG0_XOFF" in told and "reboot" in told
    ap_told = " ".join(notices(make_plan(get_firmware("ardupilot"), AP_PARAMS,
                                         {0: Calibration([1.0, 0, 0], np.eye(3), 48.0)}), get_firmware("ardupilot")))
    assert "Compass calibrated requires reboot" in ap_told
