"""Telemetry logs as links: write every frame of a session (:class:`TlogWriter`), and replay a
recorded file as a link (:class:`TlogLink`, for ``--resume``), over the record walker of
:mod:`gcs_magcal.logs.records`.

Format (MAVProxy/Mission Planner "tlog"): records of an 8-byte **big-endian** timestamp in µs
since the Unix epoch followed by one raw MAVLink frame (v1 0xFE or v2 0xFD, signed or not).
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal.errors import InputError, LinkError
from gcs_magcal.firmware import MagDecoder, is_autopilot_heartbeat
from gcs_magcal.firmware.messages import MessageEvents, message_types
from gcs_magcal.link.base import Link
from gcs_magcal.link.params import ParamClient, ParamResult
from gcs_magcal.logs.records import message_ids, read_buffer, walk_records
from gcs_magcal.logs.summary import Recording, is_simulator_message

_TS = struct.Struct(">Q")


class TlogWriter:
    """Appends frames with their wall-clock receive time; flushed at least every ``flush_s``.

    A background timer flushes, so a crash loses at most the last ``flush_s`` of data even
    when no further frame arrives to trigger a write.
    """

    def __init__(self, path: str | Path, *, flush_s: float = 0.5) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO | None = open(self.path, "wb")  # noqa: SIM115 — closed in close()
        self._lock = threading.Lock()
        self._dirty = False
        self.frames = 0
        self._stop = threading.Event()
        self._flush_s = flush_s
        self._thread = threading.Thread(target=self._flusher, name="tlog-flush", daemon=True)
        self._thread.start()

    def write(self, frame: bytes, t_us: int | None = None) -> None:
        """One record: ``t_us`` (default: now) then the frame bytes as received or sent."""
        stamp = time.time_ns() // 1000 if t_us is None else t_us
        with self._lock:
            if self._file is None:
                return
            self._file.write(_TS.pack(stamp) + bytes(frame))
            self._dirty = True
            self.frames += 1

    def flush(self) -> None:
        with self._lock:
            if self._file is not None and self._dirty:
                self._file.flush()
                self._dirty = False

    def _flusher(self) -> None:
        while not self._stop.wait(self._flush_s):
            self.flush()

    def close(self) -> None:
        self._stop.set()
        with self._lock:
            if self._file is not None:
                self._file.close()
                self._file = None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()



class _ReplayParams(ParamClient):
    """Parameters as the recording knew them **at the current replay position**.

    ``cache`` follows every PARAM_VALUE as the replay passes it, so a calibration written
    mid-session takes effect for later samples only. A recording cannot be written to.
    """

    def fetch_all(self, timeout_s: float = 30.0, **_: Any) -> dict[str, float]:
        with self._lock:
            return dict(self.cache)

    def read(self, names: Iterable[str], timeout_s: float = 5.0) -> dict[str, float | None]:
        with self._lock:
            return {name: self.cache.get(name) for name in names}

    def set(self, name: str, value: float, *, timeout_s: float = 5.0, retries: int = 3) -> ParamResult:
        raise LinkError(f"Cannot set {name} on a recording ({self._link.url}).",
                        hint="upload to a live vehicle instead (replay --upload URL)")


class TlogLink(Link):
    """Replays a tlog as a link: the same subscriptions, in log order, from the caller's thread.

    Messages are decoded lazily when a subscriber waits (``pump``), as fast as possible or,
    with ``realtime``, paced by the recorded timestamps. The target is the first autopilot
    heartbeat in the log (or ``sysid``). Frames that fail to decode (bad CRC) are counted in
    ``stats["bad"]``, bytes skipped to resynchronise in ``stats["skipped_bytes"]``. Each
    message gets the tlog time in ``msg._timestamp`` (seconds, pymavlink's convention).
    """

    def __init__(self, path: str | Path, *, sysid: int | None = None, realtime: bool = False) -> None:
        super().__init__(str(path))
        self.path = Path(path)
        self.realtime = realtime
        self._buf = read_buffer(path)
        self._starts, self._lengths, walk = walk_records(self._buf)
        self.stats = {"frames": 0, "bad": 0, "skipped_bytes": walk.skipped_bytes,
                      "truncated_bytes": walk.truncated_bytes, "resyncs": walk.resyncs}
        self._parser = mavlink2.MAVLink(None)
        self._next = 0
        self._lock = threading.RLock()
        self._t0: tuple[int, float] | None = None  # (first log µs, wall monotonic) when pacing
        heartbeat = self._first_autopilot_heartbeat(sysid)
        from gcs_magcal.firmware import firmware_from_heartbeat

        self.firmware = firmware_from_heartbeat(heartbeat)
        self.autopilot = self.firmware.name
        self.target_system = heartbeat.get_srcSystem()
        self.target_component = heartbeat.get_srcComponent()
        self.params = _ReplayParams(self, bytewise=self.autopilot == "px4", default_types=self.firmware.param_type)

    def _decode(self, index: int) -> Any | None:
        start, length = int(self._starts[index]), int(self._lengths[index])
        try:
            msg = self._parser.decode(bytearray(self._buf[start:start + length].tobytes()))
        except (mavlink2.MAVError, struct.error, IndexError):
            return None
        msg._timestamp = int(self._buf[start - 8:start].view(">u8")[0]) / 1e6
        return msg

    def _first_autopilot_heartbeat(self, sysid: int | None) -> Any:
        _, msgid = message_ids(self._buf, self._starts)
        for index in np.flatnonzero(msgid == mavlink2.MAVLINK_MSG_ID_HEARTBEAT).tolist():
            msg = self._decode(index)
            if msg is None or not is_autopilot_heartbeat(msg):
                continue
            if sysid is None or msg.get_srcSystem() == sysid:
                return msg
        which = "an autopilot" if sysid is None else f"autopilot system {sysid}"
        raise InputError(f"The recording {self.path} holds no heartbeat from {which} "
                         f"({len(self._starts)} readable records).",
                         hint="is it a MAVLink telemetry log (.tlog), not a DataFlash log (.bin)?")

    def pump(self, sub: Any, deadline: float | None) -> bool:
        """Decode and dispatch records until ``sub`` has a message, the deadline, or the end."""
        with self._lock:
            while not sub.pending():
                if self._next >= len(self._starts):
                    self.ended = True
                    return False
                if self.realtime and not self._wait_for_record(deadline):
                    return False
                msg = self._decode(self._next)
                self._next += 1
                if msg is None:
                    self.stats["bad"] += 1
                    continue
                self.stats["frames"] += 1
                self.dispatch(msg)
            return True

    def _wait_for_record(self, deadline: float | None) -> bool:
        start = int(self._starts[self._next])
        t_us = int(self._buf[start - 8:start].view(">u8")[0])
        if self._t0 is None:
            self._t0 = (t_us, time.monotonic())
        due = self._t0[1] + max(0, t_us - self._t0[0]) / 1e6
        if deadline is not None and due > deadline:
            time.sleep(max(0.0, deadline - time.monotonic()))
            return False
        time.sleep(max(0.0, due - time.monotonic()))
        return True

    @property
    def progress(self) -> float:
        """Fraction of the records replayed so far."""
        return self._next / len(self._starts) if len(self._starts) else 1.0

    def send(self, msg: Any) -> None:
        """Nothing to send to: a recording only plays back."""

    def command_long(self, command: int, params: tuple[float, ...] = (0.0,) * 7, timeout_s: float = 3.0,
                     *, retries: int = 2) -> int | None:
        return None

    def set_message_rate(self, msg_id: int, rate_hz: float) -> bool:
        return False  # the recording has the rates it has

    def restore_rates(self) -> None:
        """Nothing was changed."""


def reference_events(recording: Recording) -> Iterator[Any]:
    """The tlog's events as on a live link: replayed by :class:`TlogLink`,
    every frame decoded by pymavlink, each message through MessageEvents (slow; the reference
    the fast path is tested against)."""
    link = TlogLink(recording.path)
    firmware = recording.decoder_firmware()
    try:
        source = MessageEvents(firmware, MagDecoder(firmware, recording.initial_params),
                               target_system=link.target_system, params=recording.initial_params)
        with link.subscribe(message_types(firmware), maxsize=100_000, any_system=True) as sub:
            while (msg := sub.get(timeout_s=5.0)) is not None:
                if not is_simulator_message(msg):
                    yield from source.events(msg)
    finally:
        link.close()
