"""ParamClient against the simulated vehicle: lists with loss, echo matching, retries, encodings."""

from __future__ import annotations

import struct

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal.link import open_link
from gcs_magcal.link.params import decode_param_value, encode_param_bits, values_match
from gcs_magcal.sim import FaultConfig, SimVehicle


def _link(sim: SimVehicle):
    port = sim.listen_tcp()
    sim.start()
    return open_link(f"tcp:127.0.0.1:{port}", heartbeat_timeout_s=5)


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_fetch_all_rerequests_gaps_under_packet_loss(autopilot: str) -> None:
    with SimVehicle(autopilot, seed=5, speed=4.0, faults=FaultConfig(loss=0.1)) as sim, _link(sim) as link:
        params = link.params.fetch_all(timeout_s=20.0)
        truth = sim.params
        listed = {name for name in truth if name in link.params.cache}
        assert link.params.count is not None and len(listed) >= link.params.count
        for name in listed:
            assert params[name] == pytest.approx(truth[name], rel=1e-6, abs=1e-9), name


def test_ardupilot_vector_echo_matched_on_name_and_value() -> None:
    """Setting OFS_X echoes X, Y, Z; the stale Y echo must not decide the following Y set."""
    with SimVehicle("ardupilot", seed=5, speed=4.0) as sim, _link(sim) as link:
        old_y = link.params.read(["COMPASS_OFS_Y"])["COMPASS_OFS_Y"]
        new = {"COMPASS_OFS_X": 123.25, "COMPASS_OFS_Y": old_y + 77.5, "COMPASS_OFS_Z": -45.0}
        results = link.params.set_many(new)
        assert [r.state for r in results] == ["confirmed"] * 3
        for r in results:
            assert r.value == pytest.approx(new[r.name])
            assert sim.params[r.name] == pytest.approx(new[r.name])


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_lost_echoes_are_retried_and_confirmed_only_when_seen(autopilot: str) -> None:
    with SimVehicle(autopilot, seed=6, speed=4.0, faults=FaultConfig(lose_param_echo=0.5)) as sim, _link(sim) as link:
        name = "COMPASS_OFS2_X" if autopilot == "ardupilot" else "CAL_MAG1_XOFF"
        results = [link.params.set(name, 0.01 * (i + 1) + (100 if autopilot == "ardupilot" else 0), timeout_s=4.0)
                   for i in range(4)]
        assert all(r.state == "confirmed" for r in results)
        assert max(r.attempts for r in results) > 1  # some echoes were lost, so PARAM_SET was repeated
        assert sim.params[name] == pytest.approx(results[-1].requested, rel=1e-6)


def test_unknown_name_is_never_confirmed() -> None:
    with SimVehicle("ardupilot", seed=7, speed=4.0) as sim, _link(sim) as link:
        result = link.params.set("COMPASS_NOPE", 1.0, timeout_s=2.0)
        assert result.state == "refused" and "no such parameter" in result.detail
    with SimVehicle("px4", seed=7, speed=4.0) as sim, _link(sim) as link:
        link.params.fetch_all()
        result = link.params.set("CAL_MAG9_XOFF", 0.1, timeout_s=2.0)  # PX4 answers nothing at all
        assert result.state == "unknown" and result.value is None
        assert link.params.read(["CAL_MAG9_XOFF"], timeout_s=1.0) == {"CAL_MAG9_XOFF": None}


def test_refused_write_reports_the_value_the_vehicle_kept() -> None:
    faults = FaultConfig(refuse_params=frozenset({"COMPASS_OFS_Z"}))
    with SimVehicle("ardupilot", seed=8, speed=4.0, faults=faults) as sim, _link(sim) as link:
        before = link.params.read(["COMPASS_OFS_Z"])["COMPASS_OFS_Z"]
        result = link.params.set("COMPASS_OFS_Z", before + 50.0, timeout_s=3.0, retries=1)
        assert result.state == "mismatch" and result.value == pytest.approx(before)
        assert sim.params["COMPASS_OFS_Z"] == pytest.approx(before)


def test_px4_int32_travels_bytewise() -> None:
    """A C-cast PRIO=75 would be stored as 1117126656 (px4-gcs-peers.md §8)."""
    with SimVehicle("px4", seed=9, speed=4.0) as sim, _link(sim) as link:
        params = link.params.fetch_all()
        assert params["CAL_MAG0_ID"] == sim.params["CAL_MAG0_ID"] > 2**16
        assert link.params.types["CAL_MAG0_PRIO"] == mavlink2.MAV_PARAM_TYPE_INT32
        result = link.params.set("CAL_MAG0_PRIO", 75)
        assert result.state == "confirmed" and result.value == 75
        assert sim.params["CAL_MAG0_PRIO"] == 75
        assert link.params.set("CAL_MAG1_ROT", -1).value == -1 and sim.params["CAL_MAG1_ROT"] == -1
        assert link.params.read(["CAL_MAG0_PRIO"])["CAL_MAG0_PRIO"] == 75


def test_ardupilot_integers_are_c_cast() -> None:
    with SimVehicle("ardupilot", seed=9, speed=4.0) as sim, _link(sim) as link:
        link.params.fetch_all()
        assert link.params.types["COMPASS_ORIENT"] == mavlink2.MAV_PARAM_TYPE_INT8
        result = link.params.set("COMPASS_ORIENT", 2)
        assert result.state == "confirmed" and sim.params["COMPASS_ORIENT"] == 2
        assert link.params.set("COMPASS_ORIENT", 2.5).state == "refused"  # not an integer: nothing sent
        assert link.params.set("COMPASS_OFS_X", float("nan")).state == "refused"


def test_value_encodings() -> None:
    m = mavlink2.MAVLink(None, 1, 1)
    # bytewise −4194305 is a signalling-NaN bit pattern: it must survive without a float round trip
    for value in (-4194305, -1, 75, 197388, 2**31 - 1):
        bits = encode_param_bits(value, mavlink2.MAV_PARAM_TYPE_INT32, bytewise=True)
        assert struct.unpack("<i", bits)[0] == value
        msg = m.decode(bytearray(m.param_value_encode(b"X", 0.0, mavlink2.MAV_PARAM_TYPE_INT32, 1, 0).pack(m)))
        frame = bytearray(msg.get_msgbuf())
        frame[10:14] = bits  # the raw payload bytes as PX4 would put them
        msg._msgbuf = frame
        assert decode_param_value(msg, bytewise=True) == value
    assert encode_param_bits(75, mavlink2.MAV_PARAM_TYPE_INT32, bytewise=False) == struct.pack("<f", 75.0)
    assert values_match(0.1 + 1e-9, 0.1, mavlink2.MAV_PARAM_TYPE_REAL32)
    assert not values_match(0.1001, 0.1, mavlink2.MAV_PARAM_TYPE_REAL32)
    assert not values_match(4.0, 3.7, mavlink2.MAV_PARAM_TYPE_INT8)


def test_ardupilot_answers_reads_by_name_with_index_65535_and_the_link_keys_on_names() -> None:
    """Real ArduPilot replies to PARAM_REQUEST_READ by name with param_index −1 (65535 on the
    wire), as the simulated vehicle now does: reads, the verified write's read-back and a later
    list all go by name, and such replies never count as an index of the list."""
    with SimVehicle("ardupilot", seed=5, speed=4.0, faults=FaultConfig(loss=0.1)) as sim, _link(sim) as link:
        replies: list[int] = []
        link.add_listener(lambda m: replies.append(m.param_index) if m.get_type() == "PARAM_VALUE" else None)
        names = ["COMPASS_OFS_X", "COMPASS_DIA2_Y", "COMPASS_SCALE3", "COMPASS_MOTCT"]
        got = link.params.read(names, timeout_s=10.0)
        assert got == pytest.approx({n: sim.params[n] for n in names})
        assert replies and set(replies) == {65535}
        result = link.params.set("COMPASS_OFS_X", 321.5, timeout_s=6.0)
        assert result.state == "confirmed" and sim.params["COMPASS_OFS_X"] == 321.5
        assert link.params.read(["COMPASS_OFS_X"], timeout_s=5.0)["COMPASS_OFS_X"] == 321.5
        params = link.params.fetch_all(timeout_s=20.0)
        assert link.params.complete and link.params.count == len(sim.params) <= len(params)
