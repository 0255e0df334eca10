"""Round trip on both firmwares: stream → fit → gate → plan → verified write → verify, then the
simulated firmware's own correction of the simulated sensor's physics gives |B| at the true
strength and the right heading, and the uploaded parameters match the simulator's ideal ones.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_upload_sim import FAST, assert_vehicle_holds, vehicle

from gcs_magcal.checks.gate import evaluate
from gcs_magcal.coach.coverage import CoverageMap
from gcs_magcal.firmware import MagDecoder
from gcs_magcal.fit import fit
from gcs_magcal.geomag import earth_field
from gcs_magcal.link.samples import stream_samples
from gcs_magcal.logs.param_file import read_param_file
from gcs_magcal.upload.journal import find_interrupted
from gcs_magcal.upload.plan import make_plan, same_value
from gcs_magcal.upload.verify import notices, verify_field
from gcs_magcal.upload.writer import write_plan

pytestmark = pytest.mark.timeout(120)


def collect(sim, link, params, sim_seconds=62.0):
    """Raw samples per compass while the vehicle tumbles (vehicle time, not wall time)."""
    raws: dict[int, list[np.ndarray]] = {}
    first = None
    with stream_samples(link, MagDecoder(link.firmware, params), rate_hz=10.0) as stream:
        for sample in stream:
            if not sample.calibration_known:
                continue
            first = sample.time_us if first is None else first
            raws.setdefault(sample.instance, []).append(sample.raw_ut)
            if sample.time_us - first > sim_seconds * 1e6:
                break
    return {k: np.array(v) for k, v in raws.items()}


def sim_corrected_ut(sim, instance, raw_sensor_ut):
    """The simulated firmware's own correction (not gcs_magcal.firmware) of raw sensor readings."""
    if sim.autopilot == "ardupilot":
        k = instance
        return np.array([sim.compasses.correct_mg(k, sim.compasses.raw_body_mg(k, r)) for r in raw_sensor_ut]) / 10.0
    return np.array([sim.compasses.corrected_g(instance, r) for r in raw_sensor_ut]) * 100.0


def heading_errors_deg(sim, spec, field_ned_ut):
    """Level vehicle, yaw swept 0–350°: heading of the corrected field minus the true heading."""
    D = np.asarray(spec["distortion"]["matrix"])
    o = np.asarray(spec["distortion"]["offset_ut"])
    errors = []
    for yaw in np.radians(np.arange(0.0, 360.0, 10.0)):
        c, s = np.cos(yaw), np.sin(yaw)
        f_body = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) @ field_ned_ut  # Rz(ψ)ᵀ f
        corrected = sim_corrected_ut(sim, spec["instance"], [D @ f_body + o])[0]
        cross = f_body[0] * corrected[1] - f_body[1] * corrected[0]
        dot = f_body[0] * corrected[0] + f_body[1] * corrected[1]
        errors.append(np.degrees(np.arctan2(cross, dot)))
    return np.array(errors)


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_fit_upload_verify_round_trip(tmp_path, autopilot):
    with vehicle(autopilot, motion="tumble", speed=8.0, seed=7) as (sim, link, _):
        params = link.params.fetch_all()
        before = sim.params
        truth = sim.truth
        specs = {c["instance"]: c for c in truth["compasses"]}
        # Frames: every sensor axis-aligned with the body, so sensor frame = fitting frame = body.
        assert all(c["orientation"] in (0, -1) for c in specs.values())
        strength = earth_field(sim.lat_deg, sim.lon_deg, sim.alt_m).strength_ut
        raws = collect(sim, link, params)
        assert set(raws) == set(specs)

        if autopilot == "px4":  # bind the slots by device id, as the session does (Firmware.match_slots)
            link.firmware = link.firmware.with_device_ids(link.firmware.match_slots(raws, params))
            assert link.firmware.device_ids == {i: c["device_id"] for i, c in specs.items()}
        cals = {}
        for index, raw in raws.items():
            result = fit(raw, field_strength=strength)
            coverage = CoverageMap(result.calibration)
            coverage.extend(raw)
            decision = evaluate(result, raw, firmware=link.firmware, params=params, stream_index=index,
                                coverage_fraction=coverage.fraction, expected_strength_ut=strength,
                                sensor_noise_ut=specs[index]["noise_std_ut"])
            assert decision.accepted, decision.reasons
            cals[index] = result.calibration
        plan = make_plan(link.firmware, params, cals)
        report = write_plan(link, plan, backup_dir=tmp_path, timing=FAST)
        assert report.ok, report.summary() + "\n" + report.state_table()
        assert report.journal_path is None and find_interrupted(tmp_path) == []
        assert_vehicle_holds(sim, plan.new_values)
        backup = read_param_file(report.backup_path)
        assert list(backup) == plan.names and all(same_value(backup[n], before[n]) for n in plan.names)

        held = sim.params
        for index, spec in specs.items():
            ideal = spec["ideal_params"]
            if autopilot == "ardupilot":
                sfx = ("", "2", "3")[index]
                assert next(r for d, r in report.commands if f"compass {index}'s" in d) == 0
                assert held[f"COMPASS_DEV_ID{sfx}"] == spec["device_id"]  # saved by SET_SENSOR_OFFSETS
                for ax in "XYZ":  # OFS in mG, added: a sign or unit slip is hundreds of mG off
                    assert held[f"COMPASS_OFS{sfx}_{ax}"] == pytest.approx(ideal[f"COMPASS_OFS{sfx}_{ax}"], abs=5.0)
                # The split into SCALE and DIA/ODI may differ from the simulator's: compare s·M.
                assert np.allclose(_ap_matrix(held, sfx), _ap_matrix(ideal, sfx), atol=0.01)
            else:
                for name, value in ideal.items():
                    tol = 0.003 if name.endswith("OFF") else 0.01
                    assert held[name] == pytest.approx(value, abs=tol), name
            # The simulated firmware, correcting the simulated sensor: right strength, right heading.
            errors = heading_errors_deg(sim, spec, np.asarray(truth["field_ned_ut"]))
            assert np.max(np.abs(errors)) < 1.5, errors
            rng = np.random.default_rng(index)
            u = rng.normal(size=(200, 3))
            u /= np.linalg.norm(u, axis=1)[:, None]
            D, o = np.asarray(spec["distortion"]["matrix"]), np.asarray(spec["distortion"]["offset_ut"])
            magnitude = np.linalg.norm(sim_corrected_ut(sim, index, (strength * u) @ D.T + o), axis=1)
            assert np.all(np.abs(magnitude / truth["field_strength_ut"] - 1.0) < 0.01)

        checks = verify_field(link, {**params, **plan.new_values}, {i: strength for i in specs},
                              duration_s=4.0)
        assert all(c.ok for c in checks), [c.message for c in checks]
        told = " ".join(notices(plan, link.firmware))
        assert ("requires reboot" in told) if autopilot == "ardupilot" else ("no reboot is needed" in told)


def _ap_matrix(values, sfx):
    dia = [values[f"COMPASS_DIA{sfx}_{a}"] for a in "XYZ"]
    odi = [values[f"COMPASS_ODI{sfx}_{a}"] for a in "XYZ"]
    scale = values.get(f"COMPASS_SCALE{sfx}", 0.0)
    s = scale if 1 / 1.5 <= scale <= 1.5 else 1.0
    return s * np.array([[dia[0], odi[0], odi[1]], [odi[0], dia[1], odi[2]], [odi[1], odi[2], dia[2]]])
