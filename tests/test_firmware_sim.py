"""The firmware mapping against the simulated vehicle (an independent implementation of both
firmwares' formulas) over real TCP loopback: un-apply, encode + PARAM_SET, slot matching."""

from __future__ import annotations

import time

import numpy as np
import pytest
from sim_support import collect, connected, param_set, recv, set_interval

from gcs_magcal import Calibration
from gcs_magcal.firmware import MagDecoder, get_firmware

pytestmark = pytest.mark.timeout(60)


def fetch_params(conn, fw, timeout_s=15.0):
    conn.mav.param_request_list_send(1, 1)
    params, count = {}, None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and (count is None or len(params) < count):
        msg = recv(conn, "PARAM_VALUE", timeout_s=1.0)
        if msg is not None:
            count = msg.param_count
            params[msg.param_id] = fw.param_from_wire(msg.param_value, msg.param_type)
    assert count is not None and len(params) == count
    return params


def samples(conn, decoder, wall_s):
    out: dict[int, list] = {}
    for msg in collect(conn, [*decoder.firmware.mag_messages, "PARAM_VALUE"], wall_s):
        s = decoder.decode(msg)
        if s is not None:
            assert s.calibration_known, s.reason
            out.setdefault(s.instance, []).append(s)
    return out


def write(conn, fw, values):
    for name, value in values.items():
        param_set(conn, name, fw.param_to_wire(value, fw.param_type(name)), fw.param_type(name))
        echo = recv(conn, "PARAM_VALUE", cond=lambda m, n=name, v=value: m.param_id == n
                    and abs(fw.param_from_wire(m.param_value, m.param_type) - v) <= 1e-6 * max(1.0, abs(v)))
        assert echo is not None, name


def test_ardupilot_unapply_and_encode_against_the_sim():
    fw = get_firmware("ardupilot")
    with connected("ardupilot", seed=3, motion="tumble", speed=4.0) as (vehicle, conn):
        params = fetch_params(conn, fw)
        for msg_id in fw.mag_message_ids.values():
            assert set_interval(conn, msg_id, 25.0) == 0
        decoder = MagDecoder(fw, params)
        truth = vehicle.truth
        strength = float(np.linalg.norm(truth["field_ned_ut"]))
        got = samples(conn, decoder, 2.0)
        assert set(got) == {0, 1, 2}
        cals = {c["instance"]: Calibration.from_dict(c["calibration"]) for c in truth["compasses"]}
        for i, ss in got.items():
            raw = np.array([s.raw_ut for s in ss])
            streamed = np.array([s.streamed_ut for s in ss])
            # The truth calibration maps the un-applied (raw body) field onto the true sphere.
            norms = np.linalg.norm(cals[i].correct(raw), axis=1)
            assert abs(np.median(norms) - strength) < 1.0 and norms.std() < 1.5, i
            # Taking the stream as raw (not un-applying) would be visibly wrong.
            assert np.abs(np.linalg.norm(cals[i].correct(streamed), axis=1) - strength).mean() > 3.0, i
        # Encode the true calibrations and write them: the stream becomes the true field.
        for i, cal in cals.items():
            write(conn, fw, fw.encode(cal, params, i))
        after = samples(conn, decoder, 1.5)
        for i, ss in after.items():
            tail = np.array([s.streamed_ut for s in ss[len(ss) // 2:]])
            norms = np.linalg.norm(tail, axis=1)
            assert abs(np.median(norms) - strength) < 1.0 and norms.std() < 1.5, i


def test_px4_raw_stream_and_slot_matching_against_the_sim():
    fw = get_firmware("px4")
    with connected("px4", seed=4, motion="tumble", speed=4.0) as (vehicle, conn):
        params = fetch_params(conn, fw)
        for msg_id in fw.mag_message_ids.values():
            set_interval(conn, msg_id, 25.0)
        decoder = MagDecoder(fw, params)
        truth = vehicle.truth
        strength = float(np.linalg.norm(truth["field_ned_ut"]))
        got = samples(conn, decoder, 2.0)
        specs = {c["instance"]: c for c in truth["compasses"]}
        assert set(got) == set(specs)
        raw = {i: np.array([s.raw_ut for s in ss]) for i, ss in got.items()}
        for i, r in raw.items():
            norms = np.linalg.norm(Calibration.from_dict(specs[i]["calibration"]).correct(r), axis=1)
            assert abs(np.median(norms) - strength) < 1.0, i
        # Which CAL_MAGk belongs to which stream is not on the wire: infer it from the data.
        ids = fw.match_slots(raw, params)
        assert ids == {i: spec["device_id"] for i, spec in specs.items()}
        bound = fw.with_device_ids(ids)
        assert [s.param_slot for s in bound.compass_slots(params)][: len(specs)] == [
            specs[i]["slot"] for i in sorted(specs)]
        for i, spec in specs.items():
            write(conn, bound, bound.encode(Calibration.from_dict(spec["calibration"]), params, i))
        stored = vehicle.params
        for spec in specs.values():
            for name, value in spec["ideal_params"].items():
                assert stored[name] == pytest.approx(value, rel=1e-5, abs=1e-6), name
