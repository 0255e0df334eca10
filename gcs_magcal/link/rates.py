"""Message rates: ask the vehicle for a stream, remember what was there before, put it back.

Primary: MAV_CMD_SET_MESSAGE_INTERVAL (511; p1 = message id, p2 = interval µs, −1 disable,
0 = the firmware's default) acknowledged by COMMAND_ACK. The prior interval is read first with
MAV_CMD_GET_MESSAGE_INTERVAL (510 → MESSAGE_INTERVAL); if the vehicle does not say, restoring
sets interval 0 (default). Fallback for old ArduPilot without 511: REQUEST_DATA_STREAM of the
stream group holding the message (RAW_SENSORS carries RAW_IMU/SCALED_IMU2/3, ardupilot.md §3),
confirmed only by seeing the message arrive — a request nobody answers is not reported as done.
Note PX4 ACKs SCALED_IMU2/3 requests even without that magnetometer (px4-gcs-peers.md §8),
so a True here means "the vehicle accepted", not "data flows".
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

if TYPE_CHECKING:
    from gcs_magcal.link.base import Link

# ArduPilot stream groups (GCS_Common.cpp) for the messages this tool needs.
_DATA_STREAM_OF: dict[int, int] = {
    mavlink2.MAVLINK_MSG_ID_RAW_IMU: mavlink2.MAV_DATA_STREAM_RAW_SENSORS,
    mavlink2.MAVLINK_MSG_ID_SCALED_IMU: mavlink2.MAV_DATA_STREAM_RAW_SENSORS,
    mavlink2.MAVLINK_MSG_ID_SCALED_IMU2: mavlink2.MAV_DATA_STREAM_RAW_SENSORS,
    mavlink2.MAVLINK_MSG_ID_SCALED_IMU3: mavlink2.MAV_DATA_STREAM_RAW_SENSORS,
    mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT: mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: mavlink2.MAV_DATA_STREAM_EXTRA1,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: mavlink2.MAV_DATA_STREAM_POSITION,
}

_UNKNOWN = None  # prior interval the vehicle did not report


def interval_us(rate_hz: float) -> int:
    """MAVLink interval for a rate: µs between messages; rate ≤ 0 disables (−1)."""
    return -1 if rate_hz <= 0 else max(1, round(1e6 / rate_hz))


class RateController:
    """Changes stream rates on a live link and restores them (see module docstring)."""

    def __init__(self, link: Link, *, ack_timeout_s: float = 1.5) -> None:
        self._link = link
        self._ack_timeout_s = ack_timeout_s
        self._prior_us: dict[int, int | None] = {}  # msg id → interval before our first change
        self._requested_us: dict[int, int] = {}  # msg id → what we asked for last
        self._streams: dict[int, int] = {}  # data stream id → rate Hz (fallback path)

    def prior_interval_us(self, msg_id: int) -> int | None:
        """MESSAGE_INTERVAL.interval_us before we touched it (None = unknown or not reported)."""
        link = self._link
        with link.subscribe({"MESSAGE_INTERVAL"}) as sub:
            result = link.command_long(mavlink2.MAV_CMD_GET_MESSAGE_INTERVAL, (msg_id,), timeout_s=0.6, retries=0)
            if result != mavlink2.MAV_RESULT_ACCEPTED:
                return _UNKNOWN
            deadline = time.monotonic() + 0.5
            while (left := deadline - time.monotonic()) > 0:
                msg = sub.get(left)
                if msg is not None and msg.message_id == msg_id:
                    # 0 means "unknown" per the MAVLink spec; only a rate or −1 (off) is restorable.
                    return int(msg.interval_us) if msg.interval_us != 0 else _UNKNOWN
        return _UNKNOWN

    def set(self, msg_id: int, rate_hz: float) -> bool:
        """Request ``msg_id`` at ``rate_hz``; True if the vehicle accepted (ACK or the message flows)."""
        if msg_id not in self._prior_us:
            self._prior_us[msg_id] = self.prior_interval_us(msg_id)
        interval = interval_us(rate_hz)
        result = self._link.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, interval),
                                         timeout_s=self._ack_timeout_s)
        if result == mavlink2.MAV_RESULT_ACCEPTED:
            self._requested_us[msg_id] = interval
            return True
        if result in (None, mavlink2.MAV_RESULT_UNSUPPORTED) and self._link.autopilot == "ardupilot":
            return self._request_data_stream(msg_id, rate_hz)
        return False

    def _request_data_stream(self, msg_id: int, rate_hz: float) -> bool:
        stream = _DATA_STREAM_OF.get(msg_id)
        if stream is None:
            return False
        name = mavlink2.mavlink_map[msg_id].msgname
        link = self._link
        with link.subscribe({name}) as sub:
            rate = max(1, round(rate_hz))
            link.send(link.mav.request_data_stream_encode(link.target_system, link.target_component,
                                                          stream, rate, 1 if rate_hz > 0 else 0))
            self._streams[stream] = rate
            return rate_hz <= 0 or sub.get(2.0) is not None

    def reapply(self) -> None:
        """Send every requested rate again, without waiting (after a reconnect or a reboot)."""
        link = self._link
        for msg_id, interval in self._requested_us.items():
            link.send(link.mav.command_long_encode(link.target_system, link.target_component,
                                                   mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                   msg_id, interval, 0, 0, 0, 0, 0))
        for stream, rate in self._streams.items():
            link.send(link.mav.request_data_stream_encode(link.target_system, link.target_component,
                                                          stream, rate, 1))

    def restore(self) -> None:
        """Put back every interval we changed: the prior one if known, else the default (0).

        Fallback data streams have no readable prior; they are stopped (ArduPilot's own
        default on a fresh link is 0 Hz, ardupilot.md §9).
        """
        link = self._link
        for msg_id in list(self._requested_us):
            prior = self._prior_us.get(msg_id)
            link.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, (msg_id, 0 if prior is None else prior),
                              timeout_s=self._ack_timeout_s)
            del self._requested_us[msg_id]
        for stream in list(self._streams):
            link.send(link.mav.request_data_stream_encode(link.target_system, link.target_component,
                                                          stream, 0, 0))
            del self._streams[stream]
