"""Small plain-pymavlink peers for the link tests, where the simulated vehicle cannot play the part.

* :class:`HeartbeatSender` — a ground station (or any component) that only sends heartbeats
  over UDP to a port, to check what ``open_link`` says when no autopilot is there.
* :class:`SignedAutopilot` — a TCP server speaking MAVLink 2 with signing (key or none), a
  heartbeat at 5 Hz and PARAM_REQUEST_READ answers, to test signing acceptance/rejection.
  It behaves like an old ArduPilot: no COMMAND_LONG at all (no ACK), streams only through
  REQUEST_DATA_STREAM (RAW_SENSORS → RAW_IMU), to test the rate fallback.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time

from pymavlink.dialects.v20 import ardupilotmega as mavlink2


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _SocketFile:
    def __init__(self, send) -> None:
        self.write = send


class HeartbeatSender:
    """Sends HEARTBEAT(type, autopilot) from (sysid, compid) to 127.0.0.1:port at 10 Hz."""

    def __init__(self, port: int, *, sysid: int = 255, compid: int = 190, mav_type: int = mavlink2.MAV_TYPE_GCS,
                 autopilot: int = mavlink2.MAV_AUTOPILOT_INVALID) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._mav = mavlink2.MAVLink(_SocketFile(lambda b: self._sock.sendto(b, ("127.0.0.1", port))), sysid, compid)
        self._args = (mav_type, autopilot, 0, 0, mavlink2.MAV_STATE_ACTIVE)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            with contextlib.suppress(OSError):
                self._mav.heartbeat_send(*self._args)

    def __enter__(self) -> HeartbeatSender:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._sock.close()


class SignedAutopilot:
    """An ArduPilot-like autopilot on TCP that signs with ``key`` (None: sends unsigned frames).

    With ``key`` set it also requires signed frames from the GCS, like ArduPilot with
    signing on; ``param_reads`` counts the PARAM_REQUEST_READs it accepted.
    """

    def __init__(self, key: bytes | None, params: dict[str, float] | None = None) -> None:
        self.key = key
        self.params = dict(params or {"COMPASS_OFS_X": 12.5})
        self.param_reads = 0
        self._server = socket.socket()
        self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._server.bind(("127.0.0.1", 0))
        self._server.listen(1)
        self._server.settimeout(0.2)
        self.port = self._server.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _mav(self, conn: socket.socket) -> mavlink2.MAVLink:
        mav = mavlink2.MAVLink(_SocketFile(conn.sendall), 1, 1)
        mav.robust_parsing = True
        if self.key is not None:
            mav.signing.secret_key = self.key
            mav.signing.sign_outgoing = True
            mav.signing.timestamp = int((time.time() - 1420070400) * 100_000)
        return mav

    def _run(self) -> None:
        conn = None
        while conn is None and not self._stop.is_set():
            try:
                conn, _ = self._server.accept()
            except TimeoutError:
                continue
        if conn is None:
            return
        conn.settimeout(0.02)
        mav = self._mav(conn)
        next_hb = 0.0
        raw_period_s = None
        next_raw = 0.0
        with conn:
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_hb:
                    with contextlib.suppress(OSError):
                        mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                           mavlink2.MAV_STATE_STANDBY)
                    next_hb = now + 0.2
                if raw_period_s is not None and now >= next_raw:
                    with contextlib.suppress(OSError):
                        mav.raw_imu_send(int(now * 1e6), 0, 0, 0, 0, 0, 0, 100, 200, 300)
                    next_raw = now + raw_period_s
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                except OSError:
                    return
                if not data:
                    return
                for msg in mav.parse_buffer(data) or []:
                    if msg.get_type() == "REQUEST_DATA_STREAM" and msg.req_stream_id in (
                            mavlink2.MAV_DATA_STREAM_RAW_SENSORS, mavlink2.MAV_DATA_STREAM_ALL):
                        on = msg.start_stop and msg.req_message_rate > 0
                        raw_period_s = 1.0 / msg.req_message_rate if on else None
                    if msg.get_type() == "PARAM_REQUEST_READ" and msg.param_id in self.params:
                        self.param_reads += 1
                        mav.param_value_send(msg.param_id.encode(), self.params[msg.param_id],
                                             mavlink2.MAV_PARAM_TYPE_REAL32, len(self.params), 0)

    def __enter__(self) -> SignedAutopilot:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self._server.close()
