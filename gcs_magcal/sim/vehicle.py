"""SimVehicle: the simulated autopilot's clock, links and main loop.

One thread runs everything (a ``selectors`` loop over every transport), so the firmware
emulation needs no locks; calls from other threads (new endpoints, ``inject``,
``set_target_attitude``) are queued and the loop is woken. Sim time runs ``speed``× wall
time; message rates, motion, fault durations and every timestamp use sim time.

Behaviour (reference ardupilot.md §3, §9; px4-gcs-peers.md §3, §8): HEARTBEAT at 1 Hz on
every link, sysid 1 compid 1, MAVLink 2; every other stream is off on a fresh link until
asked for with MAV_CMD_SET_MESSAGE_INTERVAL (both) or REQUEST_DATA_STREAM (ArduPilot).
Rates are per link, as each firmware keeps them per MAVLink channel; a reboot keeps the
parameters and resets every rate.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import math
import random
import selectors
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_magcal.sim import firmware_ardupilot, firmware_px4, params_ardupilot, params_px4, telemetry
from gcs_magcal.sim.frames import body_rate, quat_slerp, quat_to_dcm, quat_to_euler
from gcs_magcal.sim.magnetometer import Magnetometer
from gcs_magcal.sim.motion import Follow, make_motion
from gcs_magcal.sim.onboard_ardupilot import OnboardCalibration
from gcs_magcal.sim.onboard_px4 import PX4MagCalibration
from gcs_magcal.sim.personality import capabilities, personality
from gcs_magcal.sim.transport import FaultConfig, FaultyWire, PtyEndpoint, TcpListener, UdpEndpoint
from gcs_magcal.sim.truth import AP_SUFFIX, complete_truth, generate_truth, load_truth

BOOT_TIME_S = 2.0  # silence after a reboot before the first heartbeat
PARAM_STREAM_RATE_HZ = 1000.0
_MAX_CATCH_UP_S = 0.5  # wall seconds: a stream further behind skips ahead instead of bursting
EARTH_RADIUS_M = 6_378_137.0
SILENT_DEVICE_ID = 197644  # the id PX4 SIH's first-boot autoconfig gave CAL_MAG1 (no such device)
CAL_SAMPLE_RATE_HZ = 25.0  # raw compass samples offered to the onboard calibrator (sim time)
_MAX_CAL_CATCH_UP_S = 2.0  # sim seconds of calibrator samples made up after a stalled tick
PREARM_REPORT_PERIOD_S = 30.0  # ArduPilot repeats a failing pre-arm check this often while disarmed
AUTOREBOOT_DELAY_S = 1.0  # cal_update waits 1 s before an onboard calibration's autoreboot

M = mavlink
_COMMON_STREAMS = {M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_SYSTEM_TIME, M.MAVLINK_MSG_ID_GPS_RAW_INT,
                   M.MAVLINK_MSG_ID_BATTERY_STATUS, M.MAVLINK_MSG_ID_VFR_HUD,
                   M.MAVLINK_MSG_ID_ATTITUDE, M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                   M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_SCALED_IMU2, M.MAVLINK_MSG_ID_SCALED_IMU3}
STREAMS = {"ardupilot": _COMMON_STREAMS | {M.MAVLINK_MSG_ID_RAW_IMU, M.MAVLINK_MSG_ID_SCALED_IMU,
                                           M.MAVLINK_MSG_ID_MAG_CAL_PROGRESS, M.MAVLINK_MSG_ID_MAG_CAL_REPORT},
           "px4": _COMMON_STREAMS | {M.MAVLINK_MSG_ID_SCALED_IMU, M.MAVLINK_MSG_ID_HIGHRES_IMU,
                                     M.MAVLINK_MSG_ID_MAG_CAL_REPORT}}
#: ArduPilot REQUEST_DATA_STREAM groups (GCS_Mavlink.cpp STREAM_*_msgs, the parts simulated)
DATA_STREAM_GROUPS = {
    M.MAV_DATA_STREAM_RAW_SENSORS: (M.MAVLINK_MSG_ID_RAW_IMU, M.MAVLINK_MSG_ID_SCALED_IMU2,
                                    M.MAVLINK_MSG_ID_SCALED_IMU3),
    M.MAV_DATA_STREAM_EXTENDED_STATUS: (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT),
    M.MAV_DATA_STREAM_POSITION: (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,),
    M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
    M.MAV_DATA_STREAM_EXTRA2: (M.MAVLINK_MSG_ID_VFR_HUD,),
    M.MAV_DATA_STREAM_EXTRA3: (M.MAVLINK_MSG_ID_SYSTEM_TIME, M.MAVLINK_MSG_ID_MAG_CAL_PROGRESS,
                               M.MAVLINK_MSG_ID_MAG_CAL_REPORT, M.MAVLINK_MSG_ID_BATTERY_STATUS),
}


class _Channel:
    """One peer link: its own MAVLink parser/encoder (sequence numbers), rates and faulty wire."""

    def __init__(self, transport: Any, faults: FaultConfig, rng: random.Random, mavlink1: bool = False) -> None:
        self.transport = transport
        self.mavlink1 = mavlink1  # an old ArduPilot (3.2) frames everything as MAVLink 1
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True
        self.wire = FaultyWire(faults, rng)
        self.intervals_s: dict[int, float] = {}
        self.next_due_s: dict[int, float] = {}
        self.param_queue: deque[Any] = deque()
        self.param_credit = 0.0

    def encode(self, msg: Any) -> bytes:
        frame = msg.pack(self.mav, force_mavlink1=self.mavlink1)
        self.mav.seq = (self.mav.seq + 1) % 256
        return frame

    def set_interval(self, msg_id: int, interval_s: float | None, now_s: float) -> None:
        if interval_s is None or interval_s <= 0.0:
            self.intervals_s.pop(msg_id, None)
            self.next_due_s.pop(msg_id, None)
        else:
            self.intervals_s[msg_id] = interval_s
            self.next_due_s[msg_id] = now_s

    def reset_rates(self) -> None:
        self.intervals_s.clear()
        self.next_due_s.clear()
        self.param_queue.clear()


class _Reply:
    """Outbox for one incoming message (gcs_magcal.sim.outbox.Outbox)."""

    def __init__(self, vehicle: SimVehicle, channel: _Channel) -> None:
        self.vehicle = vehicle
        self.channel = channel

    def reply(self, msg: Any) -> None:
        self.vehicle._send(self.channel, msg)

    def broadcast(self, msg: Any) -> None:
        for channel in self.vehicle._channels:
            self.vehicle._send(channel, msg)

    def reply_later(self, msg: Any, delay_s: float) -> None:
        self.vehicle._later(self.vehicle._now_s() + delay_s, self.channel, msg)

    def broadcast_later(self, msg: Any, delay_s: float) -> None:
        self.vehicle._later(self.vehicle._now_s() + delay_s, None, msg)

    def reply_stream(self, msgs: Iterable[Any]) -> None:
        self.channel.param_queue.clear()
        self.channel.param_queue.extend(msgs)

    def statustext(self, severity: int, text: str) -> None:
        self.broadcast(telemetry.statustext(severity, text))


class SimVehicle:
    """A simulated ArduPilot or PX4 vehicle on real MAVLink links (team brief §3)."""

    def __init__(self, autopilot: str = "ardupilot", *, seed: int = 0,
                 truth: Mapping[str, Any] | str | Path | None = None, motion: str = "still", speed: float = 1.0,
                 param_file: str | Path | None = None,
                 faults: FaultConfig | None = None, lat_deg: float = 47.397742, lon_deg: float = 8.545594,
                 alt_m: float = 488.0, mag_noise_mg: float | None = None,
                 firmware_version: str | None = None, silent_slot: bool = False) -> None:
        if autopilot not in ("ardupilot", "px4"):
            raise ValueError(f"autopilot must be 'ardupilot' or 'px4', not {autopilot!r}")
        if not speed > 0.0:
            raise ValueError(f"speed must be > 0, not {speed}")
        if truth is None:  # a flight's current magnetises the frame: its truth has motor interference
            truth = generate_truth(autopilot, seed, lat_deg=lat_deg, lon_deg=lon_deg, alt_m=alt_m,
                                   motor_interference=motion == "flight")
        elif isinstance(truth, (str, Path)):
            truth = load_truth(truth)
        else:
            truth = complete_truth(truth)
        if truth["autopilot"] != autopilot:
            raise ValueError(f"truth is for {truth['autopilot']}, the vehicle is {autopilot}")
        if mag_noise_mg is not None:  # one sensor-noise σ for every compass (issue 13: ±3 / ±10 mG parts)
            if not mag_noise_mg >= 0.0:
                raise ValueError(f"mag_noise_mg must be ≥ 0, not {mag_noise_mg}")
            for spec in truth["compasses"]:
                spec["noise_std_ut"] = float(mag_noise_mg) / 10.0
        self.autopilot = autopilot
        #: the firmware generation (parameter set, version announcement, services): personality.py
        self.personality = personality(autopilot, firmware_version)
        self.speed = float(speed)
        self.faults = faults or FaultConfig()
        self._truth = truth
        pos = truth.get("position", {})
        self.lat_deg = float(pos.get("lat_deg", lat_deg))
        self.lon_deg = float(pos.get("lon_deg", lon_deg))
        self.alt_m = float(pos.get("alt_m", alt_m))
        self.field_ned_ut = np.asarray(truth["field_ned_ut"], dtype=float)
        noise_rng = np.random.default_rng(seed)
        self._rng = random.Random(seed)
        specs = sorted(truth["compasses"], key=lambda c: c["instance"])
        self._mags = [Magnetometer(spec, noise_rng) for spec in specs]
        self._motion = make_motion(motion, seed)
        self.onboard: OnboardCalibration | None = None  # ArduPilot's onboard calibrator
        self.px4_calibration: PX4MagCalibration | None = None  # PX4's commander mag calibration
        self._px4_report_pending = False  # PX4 sends MAG_CAL_REPORT only after a parameter update
        #: a calibration slot listed with a device id that never streams (PX4 SIH's CAL_MAG1)
        self.silent_slot = silent_slot
        self._setup_firmware(specs, param_file)

        self._selector = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._selector.register(self._wake_r, selectors.EVENT_READ, None)
        self._channels: list[_Channel] = []
        self._listeners: list[TcpListener] = []
        self._ops: deque[Callable[[], None]] = deque()
        self._later_heap: list[tuple[float, int, _Channel, Any]] = []
        self._later_seq = itertools.count()
        self._disturbances: list[tuple[float, np.ndarray]] = []
        self._releases: list[tuple[float, Magnetometer]] = []
        self._thread: threading.Thread | None = None
        self._running = False
        self._wall0 = time.monotonic()
        self._started = False
        self._boot_s = 0.0
        self._booting_until_s = -1.0
        self._next_heartbeat_s = 0.0
        self._q = self._motion.attitude(0.0)
        self._q_time_s = 0.0
        self._q_prev, self._q_prev_time_s = self._q, 0.0
        self._rate = np.zeros(3)
        self._armed_by_command = False
        self._kin = self._motion.kinematics(0.0)
        self._consumed_mah = 0.0
        self._next_cal_sample_s = 0.0
        self._next_prearm_s = PREARM_REPORT_PERIOD_S
        self._reboot_at_s: float | None = None
        self.stats = {"sent": 0, "received": 0, "skipped": 0, "max_lag_s": 0.0}

    # ------------------------------------------------------------------ setup
    def _setup_firmware(self, specs: list[dict[str, Any]], param_file: str | Path | None) -> None:
        f = self.faults
        if self.autopilot == "ardupilot":
            self.store = params_ardupilot.new_store(param_file, self.personality)
            boot = {}
            if self.silent_slot:  # a compass that was configured once and is not detected now
                if len(specs) >= 3:
                    raise ValueError("silent_slot needs a free compass slot: this truth has 3 compasses")
                sfx = AP_SUFFIX[len(specs)]
                boot.update({f"COMPASS_DEV_ID{sfx}": SILENT_DEVICE_ID,
                             f"COMPASS_PRIO{len(specs) + 1}_ID": SILENT_DEVICE_ID})
            for spec in specs:
                sfx = AP_SUFFIX[spec["slot"]]
                boot[f"COMPASS_PRIO{spec['slot'] + 1}_ID"] = spec["device_id"]
                boot[f"COMPASS_DEV_ID{sfx}"] = spec["device_id"]
                boot[firmware_ardupilot.EXTERN_NAMES[spec["slot"]]] = 1 if spec["external"] else 0
                boot[f"COMPASS_ORIENT{sfx}"] = spec.get("orientation_param", max(0, spec["orientation"]))
                boot.update(spec.get("current_params", {}))
            self.store.set_initial(self._present(boot, specs))
            self.compasses = firmware_ardupilot.ArduPilotCompasses(self.store, self._mags)
            self.param_protocol = params_ardupilot.ArduPilotParamProtocol(
                self.store, lose_echo=f.lose_param_echo, refuse=f.refuse_params, rng=self._rng)
        else:
            self.store = params_px4.new_store(param_file, len(specs) + int(self.silent_slot), self.personality)
            boot = {}
            if self.silent_slot:  # first-boot autoconfig gave a device that is not there a slot
                free = next(n for n in range(4) if n not in {spec["slot"] for spec in specs})
                boot.update({f"CAL_MAG{free}_ID": SILENT_DEVICE_ID, f"CAL_MAG{free}_PRIO": 50})
            for spec in specs:
                p = f"CAL_MAG{spec['slot']}_"
                boot[p + "ID"] = spec["device_id"]
                boot[p + "PRIO"] = 75 if spec["external"] else 50
                boot[p + "ROT"] = spec.get("orientation_param", spec["orientation"] if spec["external"] else -1)
                boot.update(spec.get("current_params", {}))
            self.store.set_initial(self._present(boot, specs))
            self.compasses = firmware_px4.PX4Magnetometers(self.store, self._mags)
            self.param_protocol = params_px4.PX4ParamProtocol(
                self.store, lose_echo=f.lose_param_echo, refuse=f.refuse_params, rng=self._rng,
                on_change=lambda _name: self._px4_parameters_update())
            self.px4_calibration = PX4MagCalibration(
                self.store, [m.device_id for m in self._mags], [bool(spec["external"]) for spec in specs],
                float(np.linalg.norm(self.field_ned_ut)) / 100.0)
        self.store.save_all()
        self.compasses.boot()
        self._new_onboard()

    def _present(self, boot: dict[str, float], specs: list[dict[str, Any]]) -> dict[str, float]:
        """The boot values this generation has parameters for; the truth's record of the calibration
        in force (``current_params``) is trimmed to match, so it stays the truth."""
        for spec in specs:
            spec["current_params"] = {k: v for k, v in spec.get("current_params", {}).items() if k in self.store}
        for spec in self._truth["compasses"]:
            spec["current_params"] = {k: v for k, v in spec.get("current_params", {}).items() if k in self.store}
        return {k: v for k, v in boot.items() if k in self.store}

    def _px4_parameters_update(self) -> None:
        self.compasses.parameters_update()
        self._px4_report_pending = True

    def _new_onboard(self) -> None:
        """ArduPilot's calibrator state lives in RAM: a boot starts without it (no reboot required)."""
        if self.autopilot == "ardupilot" and self.personality.onboard_calibrator:
            self.onboard = OnboardCalibration(
                self.store, len(self.compasses.by_priority), suffixes=firmware_ardupilot.SUFFIX,
                extern_names=firmware_ardupilot.EXTERN_NAMES,
                field_strength_mg=float(np.linalg.norm(self.field_ned_ut)) * 10.0,
                has_scale="COMPASS_SCALE" in self.store, has_orientation_check=self.personality.orientation_check)

    # ------------------------------------------------------------------ public API
    def listen_tcp(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Listen for TCP clients (each one a link, like SITL's 5760); returns the port."""
        listener = TcpListener(host, port)
        self._call(lambda: self._add_listener(listener))
        return listener.port

    def add_udp_out(self, host: str, port: int) -> None:
        """Send to a ground station's UDP port (``--out udp:127.0.0.1:14550``); its replies are read."""
        endpoint = UdpEndpoint(("0.0.0.0", 0), (host, port))
        self._call(lambda: self._add_channel(endpoint))

    def listen_udp(self, host: str = "127.0.0.1", port: int = 0) -> int:
        """Listen on a UDP port and talk to whoever last sent to it; returns the port."""
        endpoint = UdpEndpoint((host, port), None)
        self._call(lambda: self._add_channel(endpoint))
        return endpoint.port

    def open_pty(self) -> str:
        """A pseudo-terminal serial link; returns the device path for the client to open."""
        endpoint = PtyEndpoint()
        self._call(lambda: self._add_channel(endpoint))
        return endpoint.device

    def start(self) -> SimVehicle:
        if self._thread is not None:
            return self
        self._running = True
        self._wall0 = time.monotonic()
        self._started = True
        self._boot_s = 0.0
        self._next_heartbeat_s = 0.0
        for text in self.personality.banner:
            self._later(0.0, None, telemetry.statustext(M.MAV_SEVERITY_INFO, text))
        self._thread = threading.Thread(target=self._run, name="sim-vehicle", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._running = False
        if self._thread is not None:
            self._wake()
            self._thread.join(timeout=5.0)
            self._thread = None
        for channel in self._channels:
            channel.transport.close()
        for listener in self._listeners:
            listener.close()
        self._channels.clear()
        self._listeners.clear()
        self._selector.close()
        self._wake_r.close()
        self._wake_w.close()

    def __enter__(self) -> SimVehicle:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def sim_time_s(self) -> float:
        return self._now_s()

    @property
    def truth(self) -> dict[str, Any]:
        """The truth dict; ArduPilot instances follow the current priority order."""
        out = dict(self._truth)
        compasses = [dict(c) for c in self._truth["compasses"]]
        if self.autopilot == "ardupilot":
            order = {m.device_id: k for k, m in enumerate(self.compasses.by_priority)}
            for c in compasses:
                c["instance"] = order.get(c["device_id"], c["instance"])
        out["compasses"] = compasses
        return out

    @property
    def armed(self) -> bool:
        """Armed by MAV_CMD_COMPONENT_ARM_DISARM, or by the pilot of the "flight" motion."""
        return self._armed_by_command or self._kin.armed

    @armed.setter
    def armed(self, value: bool) -> None:
        self._armed_by_command = bool(value)

    @property
    def params(self) -> dict[str, float]:
        """A snapshot of every parameter value (for test assertions; the tool never uses it)."""
        return dict(self.store.values)

    def set_target_attitude(self, q_wxyz: ArrayLike) -> None:
        """The simulated pilot's hands (motion "follow"): turn toward this attitude."""
        if not isinstance(self._motion, Follow):
            raise ValueError("set_target_attitude needs motion='follow'")
        q = np.asarray(q_wxyz, dtype=float).reshape(4)
        self._call(lambda: self._motion.set_target(q))

    def inject(self, kind: str, **kw: Any) -> None:
        """Fault on demand: "drop_link"(duration_s), "reboot", "disturbance"(field_ut, duration_s),
        "saturate"(instance, axis, duration_s=None)."""
        if kind == "drop_link":
            duration = float(kw["duration_s"])
            self._call(lambda: self._drop_link(duration))
        elif kind == "reboot":
            self._call(self._reboot)
        elif kind == "disturbance":
            field = np.asarray(kw["field_ut"], dtype=float).reshape(3)
            duration = float(kw["duration_s"])
            self._call(lambda: self._disturbances.append((self._now_s() + duration, field)))
        elif kind == "saturate":
            mag = self._mag_by_instance(int(kw["instance"]))
            axis = int(kw["axis"])
            if axis not in (0, 1, 2):
                raise ValueError(f"axis must be 0, 1 or 2, not {axis}")
            duration = kw.get("duration_s")
            self._call(lambda: self._saturate(mag, axis, duration))
        else:
            raise ValueError(f"unknown fault {kind!r} (drop_link, reboot, disturbance, saturate)")

    # ------------------------------------------------------------------ loop plumbing
    def _now_s(self) -> float:
        return (time.monotonic() - self._wall0) * self.speed if self._started else 0.0

    def _call(self, op: Callable[[], None]) -> None:
        if self._thread is None:
            op()
        else:
            self._ops.append(op)
            self._wake()

    def _wake(self) -> None:
        with contextlib.suppress(OSError):  # the loop is stopping: nothing to wake
            self._wake_w.send(b"\0")

    def _add_listener(self, listener: TcpListener) -> None:
        self._listeners.append(listener)
        self._selector.register(listener, selectors.EVENT_READ, listener)

    def _add_channel(self, transport: Any) -> _Channel:
        channel = _Channel(transport, self.faults, self._rng, mavlink1=self.personality.mavlink1)
        self._channels.append(channel)
        self._selector.register(transport, selectors.EVENT_READ, channel)
        return channel

    def _remove_channel(self, channel: _Channel) -> None:
        self._selector.unregister(channel.transport)
        channel.transport.close()
        self._channels.remove(channel)

    def _later(self, at_s: float, channel: _Channel | None, msg: Any) -> None:
        heapq.heappush(self._later_heap, (at_s, next(self._later_seq), channel, msg))

    def _send(self, channel: _Channel, msg: Any) -> None:
        channel.wire.send(channel.encode(msg), self._now_s())

    def _run(self) -> None:
        while self._running:
            now = self._now_s()
            timeout_wall = max(0.0, (self._next_event_s(now) - now) / self.speed)
            for key, _ in self._selector.select(min(timeout_wall, 0.05)):
                self._on_readable(key.data)
            while self._ops:
                self._ops.popleft()()
            self._tick(self._now_s())

    def _next_event_s(self, now: float) -> float:
        times = [self._next_heartbeat_s, now + 0.05]
        for channel in self._channels:
            times.extend(channel.next_due_s.values())
            due = channel.wire.next_due_s()
            if due is not None:
                times.append(due)
            if channel.param_queue:
                times.append(now + 0.002)
        if self._later_heap:
            times.append(self._later_heap[0][0])
        if self.onboard is not None and self.onboard.running():
            times.append(self._next_cal_sample_s)
        if self._reboot_at_s is not None:
            times.append(self._reboot_at_s)
        return min(times)

    def _on_readable(self, data: Any) -> None:
        if data is None:
            self._wake_r.recv(4096)
        elif isinstance(data, TcpListener):
            conn = data.accept()
            if conn is not None:
                self._add_channel(conn)
        else:
            chunk = data.transport.read()
            if chunk is None:
                self._remove_channel(data)
                return
            if not chunk:
                return
            now = self._now_s()
            msgs = data.mav.parse_buffer(chunk) or []
            for msg in msgs:
                if msg.get_type() == "BAD_DATA" or data.wire.is_down(now) or now < self._booting_until_s:
                    continue
                if self.faults.loss and self._rng.random() < self.faults.loss:
                    continue
                self.stats["received"] += 1
                self._handle(msg, data)

    # ------------------------------------------------------------------ per tick
    def _tick(self, now: float) -> None:
        if now < self._booting_until_s:
            self._flush(now)
            return
        if self._booting_until_s >= 0.0:
            self._finish_reboot(now)
        self._advance_motion(now)
        self._disturbances = [d for d in self._disturbances if d[0] > now]
        for until, mag in [r for r in self._releases if r[0] <= now]:
            mag.saturate(None)
            self._releases.remove((until, mag))
        if now >= self._next_heartbeat_s:
            for channel in self._channels:
                self._send(channel, self._heartbeat())
            self._next_heartbeat_s = max(self._next_heartbeat_s + 1.0, now + 0.5)
        self._onboard_tick(now)
        state = self._state(now)
        for channel in self._channels:
            for msg_id in list(channel.next_due_s):
                due = channel.next_due_s[msg_id]
                if due > now:
                    continue
                self.stats["max_lag_s"] = max(self.stats["max_lag_s"], now - due)
                msg = self._build(msg_id, state)
                for one in msg if isinstance(msg, list) else [] if msg is None else [msg]:
                    self._send(channel, one)
                interval = channel.intervals_s[msg_id]
                nxt = due + interval
                if now - nxt < _MAX_CATCH_UP_S * self.speed:
                    channel.next_due_s[msg_id] = nxt
                else:  # far behind (the host stalled): skip ahead rather than burst
                    channel.next_due_s[msg_id] = now + interval
                    self.stats["skipped"] += 1
            self._pace_params(channel, now)
        while self._later_heap and self._later_heap[0][0] <= now:
            _, _, channel, msg = heapq.heappop(self._later_heap)
            for target in self._channels if channel is None else [channel]:
                if target in self._channels:
                    self._send(target, msg)
        if self._reboot_at_s is not None and now >= self._reboot_at_s:  # after what was queued before it
            self._reboot_at_s = None
            self._reboot()
        self._flush(now)

    def _onboard_tick(self, now: float) -> None:
        """Feed the onboard calibrator raw samples, autosave, plan an autoreboot, repeat a failing pre-arm check."""
        out = _Reply(self, None)
        if self.onboard is not None:
            for t, q in self._cal_sample_instants(now, self.onboard.running()):
                field = self._field_body_ut(q)
                euler = quat_to_euler(q)
                for k, mag in enumerate(self.compasses.by_priority):
                    raw_body = self.compasses.raw_body_mg(k, mag.read(field, self._kin.current_a))
                    self.onboard.feed(k, raw_body, euler, t)
            if self.onboard.update(out, [m.device_id for m in self.compasses.by_priority]):
                self._reboot_at_s = self._now_s() + AUTOREBOOT_DELAY_S  # the fit may have taken a while
        cal = self.px4_calibration
        if cal is not None:
            for t, q in self._cal_sample_instants(now, cal.running):
                field = self._field_body_ut(q)
                accel = quat_to_dcm(q).T @ np.array([0.0, 0.0, -telemetry.GRAVITY_M_S2])
                raw_gauss = [mag.read(field, self._kin.current_a) / 100.0 for mag in self._mags]
                saved = cal.tick(t, accel, self._rate, 1.0 / CAL_SAMPLE_RATE_HZ, raw_gauss, out)
                for name in saved:
                    out.broadcast(params_px4.param_value(self.store, name))
                if saved:
                    self._px4_parameters_update()
                if not cal.running:
                    break
            cal.flush_texts(now, out)
        if now - self._boot_s >= self._next_prearm_s:
            self._next_prearm_s += PREARM_REPORT_PERIOD_S
            failure = None if self.armed else self.prearm_failure()
            if failure is not None:
                out.statustext(M.MAV_SEVERITY_CRITICAL, f"PreArm: {failure}")

    def _cal_sample_instants(self, now: float, running: bool) -> Iterable[tuple[float, np.ndarray]]:
        """Sample times of an onboard calibration at CAL_SAMPLE_RATE_HZ of sim time, whatever the
        loop's tick rate, each with the attitude interpolated between the last two ticks."""
        self._next_cal_sample_s = max(self._next_cal_sample_s, now - _MAX_CAL_CATCH_UP_S)
        if not running:
            self._next_cal_sample_s = now
            return
        span = self._q_time_s - self._q_prev_time_s
        while self._next_cal_sample_s <= now:
            t = self._next_cal_sample_s
            self._next_cal_sample_s += 1.0 / CAL_SAMPLE_RATE_HZ
            yield t, self._q if span <= 0.0 else quat_slerp(
                self._q_prev, self._q, min(1.0, max(0.0, (t - self._q_prev_time_s) / span)))

    def prearm_failure(self) -> str | None:
        """The first failing compass pre-arm check (AP_Arming compass_checks order), None if all pass."""
        if self.autopilot != "ardupilot":
            return None
        if self.onboard is not None and self.onboard.running():
            return "Compass calibration running"
        if self.onboard is not None and self.onboard.requires_reboot:
            return "Compass calibrated requires reboot"
        if not self._mag_healthy():
            return "Compass not calibrated"
        return None

    def _flush(self, now: float) -> None:
        for channel in self._channels:
            for frame in channel.wire.due(now):
                channel.transport.write(frame)
                self.stats["sent"] += 1
            channel.transport.flush()

    def _pace_params(self, channel: _Channel, now: float) -> None:
        if not channel.param_queue:
            channel.param_credit = now
            return
        budget = int((now - channel.param_credit) * PARAM_STREAM_RATE_HZ)
        for _ in range(min(budget, 100)):
            if not channel.param_queue:
                break
            self._send(channel, channel.param_queue.popleft())
        if budget > 0:
            channel.param_credit = now

    def _advance_motion(self, now: float) -> None:
        q = self._motion.attitude(now)
        kin = self._motion.kinematics(now)
        self._consumed_mah += kin.current_a * max(0.0, now - self._q_time_s) / 3.6
        self._kin = kin
        dt = now - self._q_time_s
        if dt > 1e-4:
            self._rate = body_rate(self._q, q, dt)
            self._q_prev, self._q_prev_time_s = self._q, self._q_time_s
            self._q, self._q_time_s = q, now

    def _state(self, now: float) -> telemetry.State:
        k = self._kin
        north, east, down = k.position_ned_m
        lat = self.lat_deg + math.degrees(north / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))))
        return telemetry.State(int((now - self._boot_s) * 1e6), self._q, self._rate, lat, lon, self.alt_m - down,
                               velocity_ned_m_s=k.velocity_ned_m_s, accel_ned_m_s2=k.accel_ned_m_s2,
                               relative_alt_m=-down, throttle=k.throttle, current_a=k.current_a,
                               consumed_mah=self._consumed_mah)

    def _field_body_ut(self, q: np.ndarray | None = None) -> np.ndarray:
        field = quat_to_dcm(self._q if q is None else q).T @ self.field_ned_ut
        for _, extra in self._disturbances:
            field = field + extra
        return field

    # ------------------------------------------------------------------ messages
    def _heartbeat(self) -> Any:
        armed_flag = M.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
        state = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        if self.autopilot == "ardupilot":
            return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 81 | armed_flag, 0,
                                               state, 3)
        if self.px4_calibration is not None and self.px4_calibration.calibrating_status(self._now_s()):
            state = M.MAV_STATE_CALIBRATING
        return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 81 | armed_flag, 1 << 16,
                                           state, 3)

    def _build(self, msg_id: int, s: telemetry.State) -> Any:
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
            return telemetry.attitude(s)
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return telemetry.attitude_quaternion(s)
        if msg_id == M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            return telemetry.global_position_int(s)
        if msg_id == M.MAVLINK_MSG_ID_GPS_RAW_INT:
            return telemetry.gps_raw_int(s)
        if msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
            return telemetry.sys_status(self._mag_healthy(), s)
        if msg_id == M.MAVLINK_MSG_ID_BATTERY_STATUS:
            return telemetry.battery_status(s)
        if msg_id == M.MAVLINK_MSG_ID_VFR_HUD:
            return telemetry.vfr_hud(s)
        if msg_id == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            return M.MAVLink_system_time_message(int(time.time() * 1e6), s.time_boot_ms)
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version()
        if msg_id == M.MAVLINK_MSG_ID_MAG_CAL_PROGRESS:
            return self.onboard.progress_messages() if self.onboard is not None else None
        if msg_id == M.MAVLINK_MSG_ID_MAG_CAL_REPORT:
            if self.onboard is not None:
                return self.onboard.report_messages()
            return self._px4_mag_cal_reports()
        kind = M.mavlink_map[msg_id].msgname if msg_id in M.mavlink_map else ""
        if self.autopilot == "ardupilot":
            k = firmware_ardupilot.MAG_MESSAGES.get(kind)
            if k is None or k >= len(self.compasses.by_priority):
                return None
            raw = self.compasses.by_priority[k].read(self._field_body_ut(), self._kin.current_a)
            throttle = self._kin.throttle if self.armed else 0.0
            mag = self.compasses.streamed(k, raw, self._kin.current_a, throttle)
            return telemetry.raw_imu(s, mag) if kind == "RAW_IMU" else telemetry.scaled_imu(kind, s, mag)
        if msg_id == M.MAVLINK_MSG_ID_HIGHRES_IMU:
            primary = self.compasses.primary()
            if primary is None:
                return None
            raw = self._mags[primary].read(self._field_body_ut(), self._kin.current_a)
            throttle = self._kin.throttle if self.armed else 0.0
            return telemetry.highres_imu(s, self.compasses.corrected_g(primary, raw, throttle=throttle,
                                                                       current_a=self._kin.current_a))
        i = firmware_px4.MAG_MESSAGES.index(kind) if kind in firmware_px4.MAG_MESSAGES else None
        if i is None or i >= len(self._mags):
            return None
        raw = self._mags[i].read(self._field_body_ut(), self._kin.current_a)
        return telemetry.scaled_imu(kind, s, self.compasses.streamed(raw))

    def _px4_mag_cal_reports(self) -> list[Any] | None:
        """PX4's MAG_CAL_REPORT stream: only after a parameter update, one per calibrated magnetometer,
        with the calibration in use and placeholders (SUCCESS, fitness 0, confidence 1)."""
        if not self._px4_report_pending:
            return None
        self._px4_report_pending = False
        out = []
        for i in range(len(self._mags)):
            if self.compasses.slot(i) is None:
                continue
            applied = self.compasses.applied(i)
            out.append(M.MAVLink_mag_cal_report_message(i, 0, M.MAG_CAL_SUCCESS, 0, 0.0, *map(float, applied.offset_g),
                                                        *map(float, applied.diag), *map(float, applied.offdiag),
                                                        1.0, 0, 0, 1.0))
        return out

    def _autopilot_version(self) -> Any:
        uid = 0x5349_4D00_0000_0001 if self.autopilot == "ardupilot" else 0x5349_4D00_0000_0002
        return M.MAVLink_autopilot_version_message(capabilities(self.personality), self.personality.flight_sw_version,
                                                   0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0x1209, 0x5741, uid)

    def _mag_healthy(self) -> bool:
        if self.autopilot == "ardupilot":
            return all(self.compasses.configured(k) for k in range(len(self.compasses.by_priority)))
        return all(self.compasses.slot(i) is not None for i in range(len(self._mags)))

    def _mag_by_instance(self, instance: int) -> Magnetometer:
        mags = self.compasses.by_priority if self.autopilot == "ardupilot" else self._mags
        if not 0 <= instance < len(mags):
            raise ValueError(f"no compass with stream index {instance} (this vehicle has {len(mags)})")
        return mags[instance]

    # ------------------------------------------------------------------ incoming
    def _handle(self, msg: Any, channel: _Channel) -> None:
        target = getattr(msg, "target_system", 0)
        if target not in (0, 1):
            return
        out = _Reply(self, channel)
        if self.param_protocol.handle(msg, out):
            if msg.get_type() == "PARAM_REQUEST_LIST" and self.autopilot == "ardupilot":
                # send_banner: "requesting parameters is a convenient way to get extra information"
                for text in self.personality.banner:
                    out.reply(telemetry.statustext(M.MAV_SEVERITY_INFO, text))
            return
        kind = msg.get_type()
        if kind == "COMMAND_LONG":
            self._command(msg, channel, out)
        elif kind == "REQUEST_DATA_STREAM" and self.autopilot == "ardupilot":
            self._request_data_stream(msg, channel)

    def _request_data_stream(self, msg: Any, channel: _Channel) -> None:
        groups = DATA_STREAM_GROUPS.keys() if msg.req_stream_id == M.MAV_DATA_STREAM_ALL else [msg.req_stream_id]
        rate = msg.req_message_rate if msg.start_stop else 0
        for group in groups:
            for msg_id in DATA_STREAM_GROUPS.get(group, ()):
                channel.set_interval(msg_id, 1.0 / rate if rate > 0 else None, self._now_s())

    def _command(self, msg: Any, channel: _Channel, out: _Reply) -> None:
        cmd = msg.command
        then: Callable[[], None] | None = None
        p = self.personality
        if ((cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL and not p.set_message_interval)
                or (cmd == M.MAV_CMD_REQUEST_MESSAGE and not p.request_message)
                or (cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES and not p.autopilot_version)):
            result = M.MAV_RESULT_UNSUPPORTED  # an older generation does not have the service
        elif cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(msg.param1), msg.param2
            if msg_id not in STREAMS[self.autopilot]:
                result = M.MAV_RESULT_FAILED
            else:
                channel.set_interval(msg_id, interval_us / 1e6 if interval_us > 0 else None, self._now_s())
                result = M.MAV_RESULT_ACCEPTED
                if msg_id == M.MAVLINK_MSG_ID_MAG_CAL_REPORT and self.autopilot == "px4":
                    self._px4_report_pending = True  # PX4 sends one when the stream starts
        elif cmd in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION if cmd != M.MAV_CMD_REQUEST_MESSAGE else int(msg.param1)
            reply = self._build(msg_id, self._state(self._now_s())) if msg_id in (
                STREAMS[self.autopilot] | {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION}) else None
            result = M.MAV_RESULT_ACCEPTED if reply is not None else M.MAV_RESULT_FAILED
            if reply is not None:
                then = lambda: [out.reply(r) for r in (reply if isinstance(reply, list) else [reply])]  # noqa: E731
        elif cmd == M.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN and int(msg.param1) == 1:
            if self.armed:  # both firmwares refuse to reboot an armed vehicle
                result = M.MAV_RESULT_FAILED
            else:
                result, then = M.MAV_RESULT_ACCEPTED, self._reboot
        elif cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            result = self._arm_disarm(msg, out)
        elif self.autopilot == "ardupilot":
            fw = None
            if self.onboard is not None:
                healthy = [True] * len(self.compasses.by_priority)
                fw = self.onboard.handle_command(msg, out, now_s=self._now_s(), armed=self.armed, healthy=healthy,
                                                 device_ids=[m.device_id for m in self.compasses.by_priority])
            if fw is None:
                fw = self.compasses.handle_command(msg, out)
            result = M.MAV_RESULT_UNSUPPORTED if fw is None else fw
        else:
            if cmd == M.MAV_CMD_PREFLIGHT_CALIBRATION and self.px4_calibration is not None:
                result = self.px4_calibration.handle_command(msg, out, now_s=self._now_s(), armed=self.armed)
            else:
                result = M.MAV_RESULT_UNSUPPORTED
        out.reply(M.MAVLink_command_ack_message(cmd, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()))
        if then is not None:
            then()

    def _arm_disarm(self, msg: Any, out: _Reply) -> int:
        """MAV_CMD_COMPONENT_ARM_DISARM: arming runs the pre-arm checks (ArduPilot's "PreArm: …")."""
        if msg.param1 == 0:
            self.armed = False
            return M.MAV_RESULT_ACCEPTED
        failure = self.prearm_failure()
        if failure is not None:
            out.statustext(M.MAV_SEVERITY_CRITICAL, f"PreArm: {failure}")
            return M.MAV_RESULT_FAILED
        self.armed = True
        return M.MAV_RESULT_ACCEPTED

    # ------------------------------------------------------------------ faults
    def _saturate(self, mag: Magnetometer, axis: int, duration_s: float | None) -> None:
        mag.saturate(axis)
        if duration_s is not None:
            self._releases.append((self._now_s() + float(duration_s), mag))

    def _drop_link(self, duration_s: float) -> None:
        until = self._now_s() + duration_s
        for channel in self._channels:
            channel.wire.down_until_s = until

    def _reboot(self) -> None:
        self.armed = False
        self._booting_until_s = self._now_s() + BOOT_TIME_S
        for channel in self._channels:
            channel.reset_rates()
        self._later_heap.clear()

    def _finish_reboot(self, now: float) -> None:
        self._booting_until_s = -1.0
        self._boot_s = now
        self._next_heartbeat_s = now
        for channel in self._channels:
            channel.reset_rates()
        self.compasses.boot()
        self._new_onboard()
        self._next_prearm_s = PREARM_REPORT_PERIOD_S
        for text in self.personality.banner:
            self._later(now, None, telemetry.statustext(M.MAV_SEVERITY_INFO, text))
