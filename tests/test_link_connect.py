"""open_link against the simulated vehicle over real loopback sockets and its pty serial port."""

from __future__ import annotations

import contextlib
import itertools
import socket
import threading
import time

import numpy as np
import pytest
from link_peers import HeartbeatSender, SignedAutopilot, free_udp_port
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal.calibration import Calibration
from gcs_magcal.errors import InputError, LinkError
from gcs_magcal.firmware import MagDecoder
from gcs_magcal.link import open_link
from gcs_magcal.link.samples import stream_samples
from gcs_magcal.sim import FaultConfig, SimVehicle

KEY = bytes(range(32))


def _collect(link, n_per_compass: int, n_compasses: int, timeout_s: float = 15.0):
    params = link.params.fetch_all(timeout_s=10.0)
    stream = stream_samples(link, MagDecoder(link.firmware, params), rate_hz=50.0)
    by_instance: dict[int, list] = {}
    deadline = time.monotonic() + timeout_s
    with stream:
        while time.monotonic() < deadline:
            for sample in stream.poll(0.2):
                by_instance.setdefault(sample.instance, []).append(sample)
            if len(by_instance) >= n_compasses and all(len(v) >= n_per_compass for v in by_instance.values()):
                break
    return stream, by_instance


def _assert_on_true_sphere(sim: SimVehicle, by_instance: dict[int, list]) -> None:
    """Raw samples corrected with the truth's calibration lie on the true field sphere.

    Hard iron is 0.3–1.5× the field, so a flipped offset sign, a mG/µT slip or an
    un-apply done the wrong way round misses the sphere by tens of µT.
    """
    for spec in sim.truth["compasses"]:
        cal = Calibration(np.array(spec["calibration"]["offset_ut"]), np.array(spec["calibration"]["matrix"]),
                          spec["calibration"]["field_strength_ut"])
        samples = by_instance[spec["instance"]]
        assert all(s.calibration_known for s in samples)
        raw = np.array([s.raw_ut for s in samples])
        radius = np.linalg.norm(cal.correct(raw), axis=1)
        assert np.abs(radius - cal.field_strength).max() < 3.0, spec["name"]


@pytest.mark.parametrize("autopilot", ["ardupilot", "px4"])
def test_tcp_connects_and_decodes_every_compass(autopilot: str, tmp_path) -> None:
    with SimVehicle(autopilot, seed=11, motion="tumble", speed=4.0) as sim:
        port = sim.listen_tcp()
        sim.start()
        with open_link(f"tcp:127.0.0.1:{port}", tlog_path=tmp_path / "s.tlog", heartbeat_timeout_s=5) as link:
            assert link.autopilot == autopilot and link.firmware.name == autopilot
            assert (link.target_system, link.target_component) == (1, 1)
            stream, by_instance = _collect(link, 40, len(sim.truth["compasses"]))
            assert sorted(by_instance) == sorted(c["instance"] for c in sim.truth["compasses"])
            _assert_on_true_sphere(sim, by_instance)
            # SCALED_IMU3 is ACKed on PX4 even without a third compass; ArduPilot streams all three.
            assert all(stream.requested[name] for name in link.firmware.mag_messages)
            assert stream.telemetry.attitude_q is not None
            assert stream.telemetry.lat_deg == pytest.approx(47.397742, abs=1e-6)
            times = [s.time_us for s in by_instance[0]]
            assert times == sorted(set(times))  # duplicates and stale frames never reach the caller
    assert (tmp_path / "s.tlog").stat().st_size > 0


def test_udp_in_and_out() -> None:
    with SimVehicle("ardupilot", seed=2, speed=4.0) as sim:
        reply_port = sim.listen_udp()
        gcs_port = free_udp_port()
        sim.add_udp_out("127.0.0.1", gcs_port)
        sim.start()
        with open_link(f"udpout:127.0.0.1:{reply_port}", heartbeat_timeout_s=5) as out_link:
            assert out_link.params.read(["COMPASS_OFS_X"])["COMPASS_OFS_X"] == pytest.approx(
                sim.params["COMPASS_OFS_X"], abs=1e-3)
        with open_link(f"udpin://127.0.0.1:{gcs_port}", heartbeat_timeout_s=5) as in_link:
            assert in_link.autopilot == "ardupilot"
            # udpin answers whoever spoke: the read must reach the vehicle and come back.
            assert in_link.params.read(["COMPASS_DEV_ID"])["COMPASS_DEV_ID"] == sim.params["COMPASS_DEV_ID"]
            assert in_link.set_message_rate(mavlink2.MAVLINK_MSG_ID_RAW_IMU, 20.0)
            with in_link.subscribe({"RAW_IMU"}) as sub:
                assert sub.get(3.0) is not None


def test_serial_pty_with_baud() -> None:
    with SimVehicle("px4", seed=4, speed=4.0) as sim:
        device = sim.open_pty()
        sim.start()
        with open_link(device, 57600, heartbeat_timeout_s=5) as link:
            assert link.autopilot == "px4"
            assert link.endpoint.baud == 57600
            assert link.params.read(["CAL_MAG0_ID"])["CAL_MAG0_ID"] == sim.params["CAL_MAG0_ID"]
            _, by_instance = _collect(link, 10, len(sim.truth["compasses"]))
            assert sorted(by_instance) == [0, 1]


def test_timeout_names_url_and_that_nothing_was_heard() -> None:
    url = f"udpin:127.0.0.1:{free_udp_port()}"
    with pytest.raises(LinkError) as err:
        open_link(url, heartbeat_timeout_s=0.8)
    assert url in str(err.value) and "heard nothing" in str(err.value)
    assert err.value.hint


def test_timeout_says_only_a_ground_station_was_heard() -> None:
    port = free_udp_port()
    companion = HeartbeatSender(port, sysid=1, compid=191, mav_type=mavlink2.MAV_TYPE_ONBOARD_CONTROLLER)
    with HeartbeatSender(port), companion, pytest.raises(LinkError) as err:
        open_link(f"udpin:127.0.0.1:{port}", heartbeat_timeout_s=1.0)
    assert str(err.value).endswith("heard only a companion computer (system 1, component 191) "
                                   "and a ground station (system 255, component 190).")


def test_sysid_picks_the_vehicle_and_a_wrong_one_times_out() -> None:
    with SimVehicle("ardupilot", seed=2, speed=4.0) as sim:
        port = sim.listen_tcp()
        sim.start()
        with pytest.raises(LinkError, match="heard autopilot system 1 but not system 7"):
            open_link(f"tcp:127.0.0.1:{port}", sysid=7, heartbeat_timeout_s=1.0)
        with open_link(f"tcp://127.0.0.1:{port}", sysid=1, heartbeat_timeout_s=5) as link:
            assert link.target_system == 1


def test_lost_link_is_detected_and_recovers() -> None:
    with SimVehicle("ardupilot", seed=2) as sim:
        port = sim.listen_tcp()
        sim.start()
        with open_link(f"tcp:127.0.0.1:{port}", heartbeat_timeout_s=5) as link:
            assert not link.lost
            sim.inject("drop_link", duration_s=4.0)
            deadline = time.monotonic() + 6.0
            while not link.lost and time.monotonic() < deadline:
                time.sleep(0.1)
            assert link.lost
            deadline = time.monotonic() + 6.0
            while link.lost and time.monotonic() < deadline:
                time.sleep(0.1)
            assert not link.lost


def test_signed_peer_accepted_with_the_key(tmp_path) -> None:
    key_file = tmp_path / "key.bin"
    key_file.write_bytes(KEY)
    with SignedAutopilot(KEY) as peer, open_link(f"tcp:127.0.0.1:{peer.port}", signing_key=key_file,
                                                   heartbeat_timeout_s=3) as link:
        assert link.params.read(["COMPASS_OFS_X"])["COMPASS_OFS_X"] == 12.5
        assert peer.param_reads >= 1  # our request was signed, or the signed peer would drop it
        assert link.stats["rejected"] == 0


def test_unsigned_or_wrongly_signed_peer_rejected(tmp_path) -> None:
    hex_key = tmp_path / "key.hex"
    hex_key.write_text(KEY.hex() + "\n")
    with SignedAutopilot(None) as peer, pytest.raises(LinkError) as err:
        open_link(f"tcp:127.0.0.1:{peer.port}", signing_key=hex_key, heartbeat_timeout_s=1.0)
    assert "without a valid signature" in str(err.value)
    with SignedAutopilot(bytes(32)) as peer, pytest.raises(LinkError, match="without a valid signature"):
        open_link(f"tcp:127.0.0.1:{peer.port}", signing_key=KEY, heartbeat_timeout_s=1.0)


def test_bad_signing_key_file_is_an_input_error(tmp_path) -> None:
    short = tmp_path / "short.key"
    short.write_bytes(b"too short")
    with pytest.raises(InputError, match="not a 32-byte MAVLink 2 key"):
        open_link("tcp:127.0.0.1:1", signing_key=short)


def test_tcp_reconnects_and_requests_the_streams_again() -> None:
    """The vehicle's TCP server goes away and comes back (a reboot): the link reopens the socket."""
    first = SimVehicle("ardupilot", seed=2)
    port = first.listen_tcp()
    first.start()
    link = open_link(f"tcp:127.0.0.1:{port}", heartbeat_timeout_s=5)
    try:
        assert link.set_message_rate(mavlink2.MAVLINK_MSG_ID_SCALED_IMU2, 20.0)
        first.stop()
        deadline = time.monotonic() + 5.0
        while not link.lost and time.monotonic() < deadline:
            time.sleep(0.05)
        assert link.lost
        with SimVehicle("ardupilot", seed=2) as second:
            second.listen_tcp(port=port)
            second.start()
            with link.subscribe({"SCALED_IMU2"}) as sub:
                assert sub.get(8.0) is not None  # a fresh vehicle streams nothing unless asked again
            assert not link.lost and link.stats["reconnects"] >= 1
    finally:
        link.close()


def test_streams_are_requested_again_after_a_reboot() -> None:
    with SimVehicle("px4", seed=2) as sim:
        port = sim.listen_tcp()
        sim.start()
        with open_link(f"tcp:127.0.0.1:{port}", heartbeat_timeout_s=5) as link:
            assert link.set_message_rate(mavlink2.MAVLINK_MSG_ID_SCALED_IMU, 20.0)
            with link.subscribe({"SCALED_IMU"}) as sub:
                before = sub.get(3.0)
                assert before is not None
                sim.inject("reboot")
                deadline = time.monotonic() + 8.0
                after = None
                while time.monotonic() < deadline:
                    msg = sub.get(0.5)
                    if msg is not None and msg.time_boot_ms < before.time_boot_ms:
                        after = msg  # time since boot restarted: streaming again after the reboot
                        break
                assert after is not None


def test_duplicate_and_reordered_frames_are_dropped_and_counted() -> None:
    faults = FaultConfig(duplicate=0.2, reorder=0.2)
    with SimVehicle("ardupilot", seed=13, motion="tumble", speed=4.0, faults=faults) as sim:
        port = sim.listen_tcp()
        sim.start()
        with open_link(f"tcp:127.0.0.1:{port}", heartbeat_timeout_s=5) as link:
            stream, by_instance = _collect(link, 60, 3)
    counts = stream.counts
    assert sum(counts.duplicates.values()) > 0  # (stale frames: see test_link_tlog, adjacent swaps mix types)
    for instance, samples in by_instance.items():
        times = [s.time_us for s in samples]
        assert all(b > a for a, b in itertools.pairwise(times)), instance
        assert counts.accepted[instance] == len(samples)


def test_tcpin_accepts_a_vehicle_that_connects() -> None:
    port = free_udp_port()  # a free TCP port in practice on loopback
    stop = threading.Event()

    def vehicle() -> None:
        deadline = time.monotonic() + 5.0
        while not stop.is_set() and time.monotonic() < deadline:
            try:
                sock = socket.create_connection(("127.0.0.1", port), timeout=0.5)
            except OSError:
                time.sleep(0.05)
                continue
            mav = mavlink2.MAVLink(None, 1, 1)
            with sock:
                while not stop.is_set():
                    with contextlib.suppress(OSError):
                        sock.sendall(mav.heartbeat_encode(2, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 3).pack(mav))
                    time.sleep(0.1)
            return

    thread = threading.Thread(target=vehicle, daemon=True)
    thread.start()
    try:
        with open_link(f"tcpin://127.0.0.1:{port}", heartbeat_timeout_s=5) as link:
            assert link.autopilot == "px4" and link.target_system == 1
    finally:
        stop.set()
        thread.join(2.0)


def test_rates_restored_after_use() -> None:
    with SimVehicle("ardupilot", seed=2, speed=4.0) as sim:
        port = sim.listen_tcp()
        sim.start()
        link = open_link(f"tcp:127.0.0.1:{port}", heartbeat_timeout_s=5)
        with link, link.subscribe({"SCALED_IMU3"}) as sub:
            assert link.set_message_rate(mavlink2.MAVLINK_MSG_ID_SCALED_IMU3, 20.0)
            assert sub.get(2.0) is not None
            link.restore_rates()
            while sub.get(0.3) is not None:  # drain what was already in flight
                pass
            assert sub.get(1.0) is None  # the vehicle's default for this fresh link: off


def test_old_ardupilot_falls_back_to_request_data_stream() -> None:
    """No COMMAND_ACK for SET_MESSAGE_INTERVAL: REQUEST_DATA_STREAM, trusted only once data flows."""
    with SignedAutopilot(None) as peer:
        link = open_link(f"tcp:127.0.0.1:{peer.port}", heartbeat_timeout_s=3)
        with link, link.subscribe({"RAW_IMU"}) as sub:
            assert link.set_message_rate(mavlink2.MAVLINK_MSG_ID_RAW_IMU, 20.0)
            assert sub.get(2.0) is not None
            link.restore_rates()
            while sub.get(0.3) is not None:
                pass
            assert sub.get(0.5) is None
