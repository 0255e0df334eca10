"""The simulated vehicle's endpoints (TCP, UDP out, UDP listen, pty serial) and wire/sensor faults."""

from __future__ import annotations

import itertools
import socket
import subprocess
import sys

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav
from sim_support import STILL_BODY_FIELD_NED_UT, collect, connected, gcs, recv, set_interval, wait_param

from gcs_magcal.sim import FaultConfig, SimVehicle

IDEAL = {"autopilot": "ardupilot", "field_ned_ut": STILL_BODY_FIELD_NED_UT,
         "compasses": [{"device_id": 658953, "external": True, "range_ut": 1600.0}]}


def _free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _round_trip(conn) -> None:
    assert conn.wait_heartbeat(timeout=5) is not None
    conn.mav.param_request_read_send(1, 1, b"COMPASS_OFS_X", -1)
    assert wait_param(conn, "COMPASS_OFS_X") is not None


def test_udp_out_reaches_a_ground_station_port_and_hears_its_replies():
    port = _free_port()
    conn = gcs(f"udpin:127.0.0.1:{port}")
    with SimVehicle("ardupilot") as vehicle:
        vehicle.add_udp_out("127.0.0.1", port)
        _round_trip(conn)
    conn.close()


def test_udp_listen_replies_to_the_sender():
    with SimVehicle("px4") as vehicle:
        port = vehicle.listen_udp()
        conn = gcs(f"udpout:127.0.0.1:{port}")
        conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert conn.wait_heartbeat(timeout=5).autopilot == mav.MAV_AUTOPILOT_PX4
        conn.mav.param_request_read_send(1, 1, b"CAL_MAG0_ID", -1)
        assert wait_param(conn, "CAL_MAG0_ID") is not None
        conn.close()


def test_pty_serial_link_with_a_baud_rate():
    with SimVehicle("ardupilot") as vehicle:
        device = vehicle.open_pty()
        assert device.startswith("/dev/")
        conn = mavutil.mavlink_connection(device, baud=57600, source_system=255, dialect="ardupilotmega")
        _round_trip(conn)
        conn.close()


def test_two_links_each_have_their_own_stream_rates():
    with connected("ardupilot", speed=4.0) as (vehicle, conn):
        port = _free_port()
        other = gcs(f"udpin:127.0.0.1:{port}")
        vehicle.add_udp_out("127.0.0.1", port)
        assert other.wait_heartbeat(timeout=5) is not None
        set_interval(conn, mav.MAVLINK_MSG_ID_RAW_IMU, 20.0)
        assert collect(conn, "RAW_IMU", 0.5)
        assert collect(other, "RAW_IMU", 0.5) == []
        other.close()


def test_loss_drops_about_the_asked_fraction():
    with connected("ardupilot", speed=4.0, faults=FaultConfig(loss=0.5), seed=7) as (_, conn):
        ack = None
        for _ in range(10):  # commands and their ACKs are lost too: retry
            ack = set_interval(conn, mav.MAVLINK_MSG_ID_RAW_IMU, 50.0)
            if ack is not None:
                break
        assert ack == mav.MAV_RESULT_ACCEPTED
        msgs = collect(conn, "RAW_IMU", 1.5)
        span_s = (msgs[-1].time_usec - msgs[0].time_usec) / 1e6
        fraction = len(msgs) / (span_s * 50.0)
        assert 0.3 < fraction < 0.7


def test_duplicate_sends_frames_twice():
    with connected("ardupilot", speed=4.0, faults=FaultConfig(duplicate=1.0)) as (_, conn):
        set_interval(conn, mav.MAVLINK_MSG_ID_RAW_IMU, 20.0)
        stamps = [m.time_usec for m in collect(conn, "RAW_IMU", 0.5)]
        assert len(stamps) > 4 and len(set(stamps)) <= len(stamps) // 2 + 1


def test_reorder_delivers_some_frames_out_of_order():
    with connected("ardupilot", speed=4.0, faults=FaultConfig(reorder=0.3), seed=3) as (_, conn):
        set_interval(conn, mav.MAVLINK_MSG_ID_RAW_IMU, 50.0)
        stamps = [m.time_usec for m in collect(conn, "RAW_IMU", 1.0)]
        assert any(b < a for a, b in itertools.pairwise(stamps))
        assert len(set(stamps)) == len(stamps)  # reordered, not duplicated


def test_delay_holds_every_frame_back_in_sim_time():
    with connected("ardupilot", speed=4.0, faults=FaultConfig(delay_s=2.0)) as (vehicle, conn):
        set_interval(conn, mav.MAVLINK_MSG_ID_RAW_IMU, 20.0)
        msg = recv(conn, "RAW_IMU", 5.0)
        assert msg is not None and vehicle.sim_time_s - msg.time_usec / 1e6 >= 1.95


def test_drop_link_goes_silent_then_comes_back():
    with connected("ardupilot", speed=4.0) as (vehicle, conn):
        set_interval(conn, mav.MAVLINK_MSG_ID_RAW_IMU, 20.0)
        assert recv(conn, "RAW_IMU") is not None
        vehicle.inject("drop_link", duration_s=6.0)
        collect(conn, "RAW_IMU", 0.1)  # frames already in flight
        assert collect(conn, ["RAW_IMU", "HEARTBEAT"], 0.4) == []
        assert recv(conn, "HEARTBEAT", 5.0) is not None
        assert recv(conn, "RAW_IMU", 2.0) is not None  # rates survive a radio dropout


def test_disturbance_adds_a_transient_field_and_saturation_pins_an_axis():
    with connected("ardupilot", truth=IDEAL, speed=4.0) as (vehicle, conn):
        set_interval(conn, mav.MAVLINK_MSG_ID_RAW_IMU, 20.0)
        last = collect(conn, "RAW_IMU", 0.3)[-1]
        assert (last.xmag, last.ymag, last.zmag) == (200, 0, 450)
        vehicle.inject("disturbance", field_ut=(10.0, 0.0, -5.0), duration_s=4.0)
        seen = {(m.xmag, m.ymag, m.zmag) for m in collect(conn, "RAW_IMU", 0.6)}
        assert (300, 0, 400) in seen
        assert recv(conn, "RAW_IMU", 3.0, cond=lambda m: (m.xmag, m.ymag, m.zmag) == (200, 0, 450)) is not None
        vehicle.inject("saturate", instance=0, axis=2, duration_s=2.0)
        assert recv(conn, "RAW_IMU", 2.0, cond=lambda m: m.zmag == 16000) is not None
        assert recv(conn, "RAW_IMU", 3.0, cond=lambda m: m.zmag == 450) is not None


def test_reboot_keeps_parameters_resets_rates_and_restarts_the_boot_clock():
    with connected("px4", speed=4.0) as (vehicle, conn):
        set_interval(conn, mav.MAVLINK_MSG_ID_SCALED_IMU, 20.0)
        before = recv(conn, "SCALED_IMU")
        conn.mav.param_set_send(1, 1, b"CAL_MAG0_XOFF", 0.25, mav.MAV_PARAM_TYPE_REAL32)
        assert wait_param(conn, "CAL_MAG0_XOFF") is not None
        vehicle.inject("reboot")
        assert recv(conn, "STATUSTEXT", 5.0, cond=lambda m: "Ready for takeoff" in m.text) is not None
        assert collect(conn, "SCALED_IMU", 0.4) == []
        set_interval(conn, mav.MAVLINK_MSG_ID_SCALED_IMU, 20.0)
        after = recv(conn, "SCALED_IMU")
        assert after.time_boot_ms < before.time_boot_ms + 2000
        assert vehicle.params["CAL_MAG0_XOFF"] == 0.25


def test_sim_command_dumps_truth_serves_tcp_and_rejects_bad_endpoints(tmp_path):
    port = _free_port(socket.SOCK_STREAM)
    truth = tmp_path / "truth.json"
    cmd = [sys.executable, "-m", "gcs_magcal.cli", "sim", "--autopilot", "px4", "--listen", f"tcp:127.0.0.1:{port}",
           "--truth", str(truth), "--speed", "4", "--duration", "40"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    try:
        assert "truth written" in proc.stdout.readline()
        assert f"tcp:127.0.0.1:{port}" in proc.stdout.readline()
        conn = gcs(f"tcp:127.0.0.1:{port}")
        assert conn.wait_heartbeat(timeout=10).autopilot == mav.MAV_AUTOPILOT_PX4
        conn.close()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    assert truth.exists() and '"autopilot": "px4"' in truth.read_text()
    bad = subprocess.run([sys.executable, "-m", "gcs_magcal.cli", "sim", "--listen", "serial:/dev/x"],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 4 and "cannot use endpoint" in bad.stderr and "Traceback" not in bad.stderr
