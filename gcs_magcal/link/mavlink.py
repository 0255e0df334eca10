"""The live link on pymavlink framing: one receiver thread, a 1 Hz GCS heartbeat, signing.

Receiver thread: bytes from the transport → MAVLink 2 parser (ardupilotmega dialect, robust
mode so a corrupt frame is counted and skipped, not fatal) → every frame to the tlog → the
subscriptions. It reads at most every ``RX_BURST_S`` and hands each subscription what arrived
meanwhile at once (one wake-up of its reader, not one a frame: at 3 compasses × 100 Hz the
wake-ups, not the parsing, were most of the receiver's CPU), for at most that much latency.
Sends go through one lock (pymavlink's packer keeps sequence and signing state) and are logged
too, so a tlog holds the whole conversation.

Connection: waits for an autopilot HEARTBEAT (a GCS, companion computer or peripheral
heartbeat is not one), takes the first autopilot or the requested ``sysid`` as target, and
names the firmware from it. ``lost`` is True after 3 s of wall time without the target's
heartbeat; TCP clients and serial ports are reopened in the background, and the requested
stream rates are sent again when the heartbeat returns after a reconnect or a gap of two
missed heartbeats (a rebooted vehicle forgets them).

Signing (MAVLink 2): with a 32-byte key every outgoing frame is signed and every incoming
frame without a valid signature is dropped (counted in ``stats["rejected"]``).
"""

from __future__ import annotations

import contextlib
import threading
import time
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal.errors import InputError, LinkError
from gcs_magcal.firmware import is_autopilot_heartbeat
from gcs_magcal.link.base import Link, describe_heartbeat_source
from gcs_magcal.link.params import ParamClient
from gcs_magcal.link.rates import RateController
from gcs_magcal.link.tlog import TlogWriter
from gcs_magcal.link.transport import TransportClosedError, open_transport
from gcs_magcal.link.url import Endpoint

LOST_AFTER_S = 3.0
REAPPLY_AFTER_GAP_S = 1.8  # two missed 1 Hz heartbeats: the vehicle may have rebooted
HEARTBEAT_PERIOD_S = 1.0
RX_BURST_S = 0.02  # the receiver reads at most this often: a burst per wake-up, not a frame
_SIGNING_EPOCH_S = 1420070400  # 2015-01-01, MAVLink 2 signing timestamps count 10 µs from here


def load_signing_key(key: str | Path | bytes) -> bytes:
    """A 32-byte signing key: given as bytes, or a file holding 32 raw bytes or 64 hex digits."""
    if isinstance(key, bytes | bytearray):
        data, source = bytes(key), "the signing key"
    else:
        try:
            data, source = Path(key).read_bytes(), f"signing key file {key}"
        except OSError as exc:
            raise InputError(f"Cannot read signing key file {key} ({exc.strerror}).") from None
        text = data.strip()
        if len(text) == 64:
            with contextlib.suppress(UnicodeDecodeError, ValueError):
                data = bytes.fromhex(text.decode("ascii"))
    if len(data) != 32:
        raise InputError(f"{source[0].upper()}{source[1:]} holds {len(data)} bytes, not a 32-byte MAVLink 2 key.",
                         hint="use 32 raw bytes or 64 hex digits, the key the vehicle was set up with")
    return data


class _Writer:
    """pymavlink's ``file`` for ``mav.*_send``: frames to the transport and the tlog."""

    def __init__(self, link: MavlinkLink) -> None:
        self._link = link

    def write(self, frame: bytes) -> None:
        self._link._write_frame(frame)


class MavlinkLink(Link):
    """A live MAVLink connection over UDP, TCP or serial (see module docstring)."""

    def __init__(self, endpoint: Endpoint, *, sysid: int | None = None, signing_key: str | Path | bytes | None = None,
                 heartbeat_timeout_s: float = 10.0, tlog_path: str | Path | None = None) -> None:
        super().__init__(endpoint.url)
        self.endpoint = endpoint
        key = load_signing_key(signing_key) if signing_key is not None else None
        self._transport = open_transport(endpoint)
        self.mav.file = _Writer(self)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = int((time.time() - _SIGNING_EPOCH_S) * 100_000)
            self.mav.signing.allow_unsigned_callback = None  # unsigned and badly signed frames are dropped
        self.signing = key is not None
        self.tlog = TlogWriter(tlog_path) if tlog_path is not None else None
        self.stats = {"bytes": 0, "frames": 0, "bad": 0, "rejected": 0, "reconnects": 0}
        self._send_lock = threading.Lock()
        self._heard: dict[tuple[int, int], Any] = {}
        self._last_heartbeat: float | None = None
        self._closing = threading.Event()
        self._connected = True
        self._interrupted = False  # set when the transport dropped; cleared by the next heartbeat
        self.autopilot = ""
        self.firmware = None
        self.rates = RateController(self)
        hb_sub = self.subscribe({"HEARTBEAT"}, any_system=True)
        self._rx_thread = threading.Thread(target=self._receive_loop, name="mavlink-rx", daemon=True)
        self._rx_thread.start()
        self._hb_thread = threading.Thread(target=self._heartbeat_loop, name="mavlink-hb", daemon=True)
        self._hb_thread.start()
        try:
            heartbeat = self._wait_for_autopilot(hb_sub, sysid, heartbeat_timeout_s)
            from gcs_magcal.firmware import firmware_from_heartbeat

            self.firmware = firmware_from_heartbeat(heartbeat)
        except BaseException:
            self.close()
            raise
        finally:
            hb_sub.close()
        self.autopilot = self.firmware.name
        self.params = ParamClient(self, bytewise=self.autopilot == "px4", default_types=self.firmware.param_type)

    # --- connecting -------------------------------------------------------------------------
    def _wait_for_autopilot(self, sub: Any, sysid: int | None, timeout_s: float) -> Any:
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            msg = sub.get(left)
            if msg is None or not is_autopilot_heartbeat(msg):
                continue
            if sysid is not None and msg.get_srcSystem() != sysid:
                continue
            self.target_system = msg.get_srcSystem()
            self.target_component = msg.get_srcComponent()
            self._last_heartbeat = time.monotonic()
            return msg
        raise LinkError(f"No autopilot heartbeat on {self.url} within {timeout_s:g} s: {self._heard_summary(sysid)}.",
                        hint=self._timeout_hint())

    def _heard_summary(self, sysid: int | None) -> str:
        heard = [self._heard[src] for src in sorted(self._heard)]  # by system, component: a stable message
        autopilots = [m for m in heard if is_autopilot_heartbeat(m)]
        others = [describe_heartbeat_source(m) for m in heard if not is_autopilot_heartbeat(m)]
        parts = []
        if autopilots:  # only possible when they are not the requested sysid
            ids = ", ".join(str(m.get_srcSystem()) for m in autopilots)
            parts.append(f"heard autopilot system {ids} but not system {sysid}")
        if others:
            parts.append(("heard only " if not autopilots else "and ") + " and ".join(others))
        if not heard:
            if self.stats["rejected"]:
                parts.append(f"heard only {self.stats['rejected']} frames without a valid signature "
                             "(rejected: signing is on)")
            elif self.stats["frames"]:
                parts.append(f"heard {self.stats['frames']} MAVLink frames but no heartbeat")
            elif self.stats["bytes"]:
                parts.append(f"heard {self.stats['bytes']} bytes but no valid MAVLink frame")
            else:
                parts.append("heard nothing")
        return ", ".join(parts)

    def _timeout_hint(self) -> str:
        kind = self.endpoint.kind
        if self.stats["rejected"]:
            return "check that the vehicle uses the same signing key"
        if kind == "serial":
            if self.stats["bytes"] and not self.stats["frames"]:
                return f"bytes arrive but do not parse: is {self.endpoint.baud} the right baud rate?"
            return "check the cable, the device and the baud rate (USB: any; radios: usually 57600)"
        if kind == "udpin":
            return f"is the vehicle (or SITL/companion) sending MAVLink to UDP port {self.endpoint.port}?"
        if kind == "udpout":
            return f"is the vehicle listening on UDP {self.endpoint.host}:{self.endpoint.port}?"
        return "is this the vehicle's MAVLink port (SITL: tcp:127.0.0.1:5760)?"

    # --- receiving --------------------------------------------------------------------------
    def _receive_loop(self) -> None:
        mav = self.mav
        while not self._closing.is_set():
            try:
                data = self._transport.recv(0.2)
            except TransportClosedError:
                self._reconnect()
                continue
            if not data:
                continue
            self.stats["bytes"] += len(data)
            burst = []
            msg = mav.parse_char(data)
            while msg is not None:
                if self._handle(msg):
                    burst.append(msg)
                msg = mav.parse_char(b"")
            if burst:
                self.dispatch_many(burst)
            # what arrives meanwhile waits in the socket: read in bursts, the readers woken once each
            self._closing.wait(RX_BURST_S)

    def _reconnect(self) -> None:
        self._connected = False
        self._interrupted = True
        while not self._closing.wait(0.5):
            if self._transport.reconnect():
                self.mav.buf = bytearray()
                self.mav.buf_index = 0
                self.stats["reconnects"] += 1
                self._connected = True
                return

    def _handle(self, msg: Any) -> bool:
        """Count, log and follow the heartbeat of one received frame; False for a bad one."""
        if msg.get_type() == "BAD_DATA":
            if "signature" in str(getattr(msg, "reason", "")).lower():
                self.stats["rejected"] += 1
            else:
                self.stats["bad"] += 1
            return False
        self.stats["frames"] += 1
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf())
        if msg.get_type() == "HEARTBEAT":
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            self._heard[src] = msg
            if src == (self.target_system, self.target_component):
                now = time.monotonic()
                gap = now - self._last_heartbeat if self._last_heartbeat is not None else 0.0
                self._last_heartbeat = now
                if self._interrupted or gap > REAPPLY_AFTER_GAP_S:
                    # Back after a drop, a reconnect or a reboot's silence: the vehicle may have
                    # forgotten our stream rates. Re-sending the same intervals is harmless.
                    self._interrupted = False
                    self.rates.reapply()
        return True

    # --- sending ----------------------------------------------------------------------------
    def _write_frame(self, frame: bytes) -> None:
        self._transport.send(frame)
        if self.tlog is not None:
            self.tlog.write(frame)

    def send(self, msg: Any) -> None:
        """Pack (and sign) ``msg`` and send it; logged to the tlog like received frames."""
        if self._closing.is_set():
            return
        with self._send_lock:
            self.mav.send(msg)
        if msg.get_type() == "PARAM_SET":
            self.dispatch(msg)  # any_system subscribers see the tool's own writes, as a replay of the tlog does

    def _heartbeat_loop(self) -> None:
        while not self._closing.is_set():
            self.send(self.mav.heartbeat_encode(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                                mavlink2.MAV_STATE_ACTIVE))
            self._closing.wait(HEARTBEAT_PERIOD_S)

    # --- capabilities -----------------------------------------------------------------------
    def set_message_rate(self, msg_id: int, rate_hz: float) -> bool:
        return self.rates.set(msg_id, rate_hz)

    def restore_rates(self) -> None:
        self.rates.restore()

    @property
    def lost(self) -> bool:
        """No heartbeat from the target for 3 s of wall time (or the transport is down)."""
        last = self._last_heartbeat
        return not self._connected or last is None or time.monotonic() - last > LOST_AFTER_S

    def close(self) -> None:
        """Restore changed stream rates (if the vehicle is still there), stop threads, close the tlog."""
        if self._closing.is_set():
            return
        if self.target_system and not self.lost:
            self.rates.restore()
        self._closing.set()
        super().close()
        for thread in (self._rx_thread, self._hb_thread):
            if thread is not threading.current_thread():
                thread.join(timeout=2.0)
        self._transport.close()
        if self.tlog is not None:
            self.tlog.close()
