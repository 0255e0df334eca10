"""A live link reads in bursts: what arrived since the last wake-up reaches each reader at once,
in order, filtered exactly as one message at a time (issue 10: the live session's CPU)."""

from __future__ import annotations

import socket
import threading
import time

from link_peers import free_udp_port
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from test_firmware_wire import over_the_wire, param_value, raw_imu, scaled_imu

from gcs_magcal.link import open_link
from gcs_magcal.link.base import Link
from gcs_magcal.link.transport import open_transport
from gcs_magcal.link.url import parse_url
from gcs_magcal.sim import SimVehicle


def _traffic() -> list:
    """Real frames of a vehicle (system 1) and a ground station (system 255), interleaved."""
    gcs_heartbeat = over_the_wire(mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3), 255, 190)
    out = []
    for k in range(40):
        out += [raw_imu(k * 10_000, (100 + k, -200, 300)), scaled_imu(2, k * 10, (5, 6 + k, 7))]
        if k % 7 == 0:
            out += [param_value("COMPASS_OFS_X", float(k)), gcs_heartbeat]
    return out


def _readers(link: Link) -> list:
    return [link.subscribe({"RAW_IMU", "PARAM_VALUE"}), link.subscribe(None, any_system=True),
            link.subscribe({"SCALED_IMU2", "HEARTBEAT"}, any_system=True, maxsize=25)]


def _key(msg) -> tuple:
    return msg.get_type(), msg.get_srcSystem(), msg.get_msgbuf()


def test_a_burst_reaches_every_reader_as_one_message_at_a_time_would():
    traffic = _traffic()
    one, burst = Link("one"), Link("burst")
    heard: dict[str, list] = {"one": [], "burst": []}
    for name, link in (("one", one), ("burst", burst)):
        link.target_system = 1
        link.add_listener(lambda m, name=name: heard[name].append(_key(m)))
    singles, bursts = _readers(one), _readers(burst)
    for msg in traffic:
        one.dispatch(msg)
    burst.dispatch_many(traffic)
    assert heard["one"] == heard["burst"] and len(heard["one"]) == sum(m.get_srcSystem() == 1 for m in traffic)
    for a, b in zip(singles, bursts, strict=True):
        got_a, got_b = a.get_all(0.0), b.get_all(0.0)
        assert [_key(m) for m in got_a] == [_key(m) for m in got_b] and got_a
        assert a.dropped == b.dropped  # a full queue drops the oldest either way
    assert bursts[0].get_all(0.0) == [] and bursts[2].dropped > 0
    assert {m.get_srcSystem() for m in bursts[1].get_all(0.0)} == set()  # drained


def test_a_waiting_reader_is_woken_once_for_the_whole_burst():
    link = Link("burst")
    link.target_system = 1
    sub = link.subscribe(None)
    traffic = [m for m in _traffic() if m.get_srcSystem() == 1]
    got: list = []
    reader = threading.Thread(target=lambda: got.append(sub.get_all(5.0)))
    reader.start()
    time.sleep(0.1)  # the reader waits on the empty queue
    link.dispatch_many(traffic)
    reader.join(5.0)
    assert [_key(m) for m in got[0]] == [_key(m) for m in traffic]


def test_udp_datagrams_waiting_are_read_together():
    port = free_udp_port()
    transport = open_transport(parse_url(f"udpin:127.0.0.1:{port}"))
    frames = [over_the_wire(mavlink2.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)).get_msgbuf() for _ in range(5)]
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
            for frame in frames:
                peer.sendto(frame, ("127.0.0.1", port))
            time.sleep(0.2)
            assert transport.recv(1.0) == b"".join(frames)  # one read, every datagram, in order
            assert transport.recv(0.05) == b""
    finally:
        transport.close()


def test_the_live_link_hands_over_bursts_of_magnetometer_messages():
    # 3 compasses at 100 Hz of vehicle time, twice as fast: ~600 messages a second; one wake-up a
    # message (as before the receiver read in bursts) would hand them over one at a time
    with SimVehicle("ardupilot", seed=3, motion="tumble", speed=2.0) as sim:
        port = sim.listen_tcp()
        sim.start()
        with open_link(f"tcp:127.0.0.1:{port}", heartbeat_timeout_s=5) as link:
            for msg_id in link.firmware.mag_message_ids.values():
                assert link.set_message_rate(msg_id, 100.0)
            with link.subscribe(set(link.firmware.mag_messages)) as sub:
                sub.get_all(2.0)
                sizes = []
                deadline = time.monotonic() + 2.0
                while time.monotonic() < deadline:
                    batch = sub.get_all(0.5)
                    sizes.append(len(batch))
    assert sum(sizes) > 500
    assert sum(sizes) / len(sizes) >= 4
