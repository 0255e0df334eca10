"""Magnetometer samples off a link, plus the attitude and position the coach needs.

:func:`stream_samples` asks the vehicle for every magnetometer message of its firmware at
``rate_hz`` (and ATTITUDE, GLOBAL_POSITION_INT, GPS_RAW_INT slower), feeds one ordered
subscription through the firmware's :class:`~gcs_magcal.firmware.MagDecoder` — so a
PARAM_VALUE changing the calibration applies from the next sample on, as on the vehicle — and
drops frames that are not new: per compass a sample whose ``time_us`` equals the last one is
a duplicate, an older one is stale (reordered). A jump back of more than
``REBOOT_JUMP_S`` is a vehicle reboot (time since boot restarted), not staleness.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal.attitude import q_from_euler
from gcs_magcal.errors import LinkError

if TYPE_CHECKING:
    from gcs_magcal.firmware import MagDecoder, Sample
    from gcs_magcal.link.base import Link

REBOOT_JUMP_S = 2.0
# Messages the decoder follows besides the magnetometers: calibration changes, motor state.
_STATE_TYPES = ("PARAM_VALUE", "PARAM_SET", "HEARTBEAT", "SYS_STATUS", "VFR_HUD")
_TELEMETRY_TYPES = ("ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT", "GPS_RAW_INT")


@dataclass(frozen=True)
class Telemetry:
    """Latest attitude and position from the vehicle (None until first heard).

    ``attitude_q`` [w, x, y, z] body→NED from ATTITUDE (rad, ZYX) or ATTITUDE_QUATERNION
    (whichever the vehicle sends; only ATTITUDE is requested); position from
    GLOBAL_POSITION_INT, else GPS_RAW_INT with at least a 2-D fix. Times are the vehicle's.
    """

    attitude_time_us: int | None = None
    roll_rad: float | None = None
    pitch_rad: float | None = None
    yaw_rad: float | None = None
    attitude_q: np.ndarray | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    position_source: str | None = None

    def with_message(self, msg: Any) -> Telemetry:
        kind = msg.get_type()
        if kind == "ATTITUDE":
            return Telemetry(msg.time_boot_ms * 1000, msg.roll, msg.pitch, msg.yaw,
                             q_from_euler(msg.roll, msg.pitch, msg.yaw),
                             self.lat_deg, self.lon_deg, self.alt_m, self.position_source)
        if kind == "ATTITUDE_QUATERNION":  # q1..q4 = w, x, y, z body→NED; Euler from it (ZYX)
            w, x, y, z = msg.q1, msg.q2, msg.q3, msg.q4
            roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
            pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            return Telemetry(msg.time_boot_ms * 1000, roll, pitch, yaw, np.array([w, x, y, z]),
                             self.lat_deg, self.lon_deg, self.alt_m, self.position_source)
        if kind == "GLOBAL_POSITION_INT" and (msg.lat or msg.lon):
            return self._at(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, kind)
        if kind == "GPS_RAW_INT" and msg.fix_type >= 2 and self.position_source != "GLOBAL_POSITION_INT":
            return self._at(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, kind)
        return self

    def _at(self, lat: float, lon: float, alt: float, source: str) -> Telemetry:
        return Telemetry(self.attitude_time_us, self.roll_rad, self.pitch_rad, self.yaw_rad, self.attitude_q,
                         lat, lon, alt, source)


@dataclass
class StreamCounts:
    """Per compass stream index: samples accepted, duplicates and stale frames dropped."""

    accepted: dict[int, int] = field(default_factory=dict)
    duplicates: dict[int, int] = field(default_factory=dict)
    stale: dict[int, int] = field(default_factory=dict)
    reboots: int = 0


class SampleStream:
    """Iterator of :class:`~gcs_magcal.firmware.Sample` (see module docstring).

    ``poll(timeout_s)`` returns what arrived so far (non-blocking use from a UI loop);
    iterating blocks per sample, ends when a replay ends, and raises LinkError after
    ``idle_timeout_s`` without any magnetometer message. ``telemetry`` is the latest
    :class:`Telemetry`; ``requested`` maps each message asked for to whether the vehicle
    accepted the rate (PX4 accepts SCALED_IMU2/3 even without that compass).
    """

    def __init__(self, link: Link, decoder: MagDecoder, rate_hz: float = 50.0, *,
                 telemetry_rate_hz: float = 10.0, idle_timeout_s: float = 5.0) -> None:
        self.link = link
        self.decoder = decoder
        self.idle_timeout_s = idle_timeout_s
        self.telemetry = Telemetry()
        self.counts = StreamCounts()
        self._last_time: dict[int, int] = {}
        mag_types = tuple(decoder.firmware.mag_messages)
        self._mag_types = frozenset(mag_types)
        self._sub = link.subscribe(set(mag_types + _STATE_TYPES + _TELEMETRY_TYPES), maxsize=20000, any_system=True)
        self.requested: dict[str, bool] = {}
        for name in mag_types:
            self.requested[name] = link.set_message_rate(decoder.firmware.mag_message_ids[name], rate_hz)
        for name, hz in (("ATTITUDE", telemetry_rate_hz), ("GLOBAL_POSITION_INT", 1.0), ("GPS_RAW_INT", 1.0)):
            self.requested[name] = link.set_message_rate(getattr(mavlink2, f"MAVLINK_MSG_ID_{name}"), hz)
        self._last_mag = time.monotonic()

    def _mine(self, msg: Any) -> bool:
        """From the target, or a PARAM_SET to it (the tool's own writes, live or in a replay)."""
        if msg.get_type() == "PARAM_SET":
            return msg.target_system == self.link.target_system
        return msg.get_srcSystem() == self.link.target_system

    def _accept(self, sample: Sample) -> bool:
        index, t = sample.instance, sample.time_us
        last = self._last_time.get(index)
        if last is not None and t <= last:
            if last - t > REBOOT_JUMP_S * 1e6:
                self.counts.reboots += 1
            else:
                bucket = self.counts.duplicates if t == last else self.counts.stale
                bucket[index] = bucket.get(index, 0) + 1
                return False
        self._last_time[index] = t
        self.counts.accepted[index] = self.counts.accepted.get(index, 0) + 1
        return True

    def _handle(self, msg: Any) -> Sample | None:
        if not self._mine(msg):
            return None
        kind = msg.get_type()
        if kind in _TELEMETRY_TYPES:
            self.telemetry = self.telemetry.with_message(msg)
            return None
        sample = self.decoder.decode(msg)
        if kind in self._mag_types:
            self._last_mag = time.monotonic()
        if sample is None or not self._accept(sample):
            return None
        return sample

    def poll(self, timeout_s: float = 0.0) -> list[Sample]:
        """Samples received since the last call (waits up to ``timeout_s`` for the first message)."""
        out: list[Sample] = []
        for msg in self._sub.get_all(timeout_s):
            sample = self._handle(msg)
            if sample is not None:
                out.append(sample)
        return out

    def __iter__(self) -> Iterator[Sample]:
        return self

    def __next__(self) -> Sample:
        while True:
            msg = self._sub.get(0.5)
            if msg is None:
                if self.link.ended:
                    raise StopIteration
                if time.monotonic() - self._last_mag > self.idle_timeout_s:
                    state = "the link is lost" if self.link.lost else "the vehicle still sends heartbeats"
                    raise LinkError(f"No magnetometer data from {self.link.url} for {self.idle_timeout_s:g} s "
                                    f"({state}).", hint="check the link; requested: " +
                                    ", ".join(f"{k} {'ok' if v else 'refused'}" for k, v in self.requested.items()))
                continue
            sample = self._handle(msg)
            if sample is not None:
                return sample

    @property
    def dropped(self) -> int:
        """Messages lost because this reader fell behind (queue overflow)."""
        return self._sub.dropped

    def close(self) -> None:
        self._sub.close()

    def __enter__(self) -> SampleStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def stream_samples(link: Link, decoder: MagDecoder, rate_hz: float = 50.0, **options: Any) -> SampleStream:
    """Request the magnetometer streams at ``rate_hz`` and return the :class:`SampleStream`."""
    return SampleStream(link, decoder, rate_hz, **options)
