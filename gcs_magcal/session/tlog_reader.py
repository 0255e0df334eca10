"""Telemetry logs (this tool's sessions, Mission Planner, QGroundControl, MAVProxy) → session events.

The fast reader never decodes a frame it does not need. The file is memory-mapped and walked in
stretches of 4 MB (:func:`gcs_magcal.link.tlog.walk_windows`, so memory stays bounded); the
message id and system id of every record come from its header bytes. Then:

* the magnetometer messages and the frequent state messages (attitude, position, HEARTBEAT,
  SYS_STATUS, VFR_HUD) are decoded in bulk as numpy records (CRC-checked as pymavlink does);
* every other message the session reads (``session.sources.message_types``: parameters, the
  onboard calibrator's traffic, status texts, commands …) is decoded by pymavlink and goes
  through :class:`~gcs_magcal.session.sources.MessageEvents` exactly as on a live link;
* between two such messages the calibration in force is constant, and so is the motor state
  where the un-apply depends on it, so the magnetometer rows are un-applied per stretch with
  the decoder's affine (:meth:`~gcs_magcal.firmware.decoder.MagDecoder.unapply_rows`) and come
  out as one :class:`~gcs_magcal.session.events.SampleBatch`, in arrival order with the
  attitudes and positions between them.

What comes out is what the live path (:func:`reference_events`: the tlog replayed as a link,
every frame decoded by pymavlink) gives, sample for sample; ``tests/test_replay_fast.py``
checks that on every recording. The state messages decoded in bulk mirror what
``MessageEvents`` and ``MagDecoder`` do with them (only the vehicle's own messages count).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal.errors import GcsMagcalError, InputError
from gcs_magcal.session import events as ev
from gcs_magcal.session.recording import Recording, is_simulator_message, is_simulator_param

#: decoded in bulk besides the magnetometers (what MessageEvents / MagDecoder do with them is
#: mirrored in _StateColumns); every other type the session reads is decoded one by one
BULK_STATE_TYPES = ("HEARTBEAT", "SYS_STATUS", "VFR_HUD", "ATTITUDE", "ATTITUDE_QUATERNION",
                    "GLOBAL_POSITION_INT", "GPS_RAW_INT")
_MAV_AUTOPILOT_INVALID = 8
_MAV_TYPE_GCS = 6
_MAV_MODE_FLAG_SAFETY_ARMED = 128
_HASH_CHECK_INDEX = 65535  # PX4's _HASH_CHECK pseudo-parameter, outside the list
# what a bulk-decoded row is (the rows of a stretch, in file order)
_SAMPLE, _ATTITUDE, _POSITION, _MOTOR = 0, 1, 2, 3


def _msg_id(name: str) -> int:
    return int(getattr(mavlink2, f"MAVLINK_MSG_ID_{name}"))


def _class(name: str) -> Any:
    return mavlink2.mavlink_map[_msg_id(name)]


class _Frames:
    """The records of one stretch of the file, and decoding of the ones asked for."""

    def __init__(self, window: Any) -> None:
        from gcs_magcal.link.tlog import padded_windows

        self.window = window
        self._rows: np.ndarray | None = None
        self._padded = padded_windows(window.buf) if len(window.starts) else None
        self._parser = mavlink2.MAVLink(None)

    def bulk(self, name: str, sysid: int | None) -> tuple[dict[str, np.ndarray], int]:
        """Columns of the CRC-good ``name`` frames (of system ``sysid``), and how many were bad."""
        from gcs_magcal.link.tlog import decode_frames

        w = self.window
        sel = w.msgid == _msg_id(name)
        if sysid is not None:
            sel &= w.sysid == sysid
        good, cols = decode_frames(w.buf, self._padded, w.starts[sel], _class(name), base=w.base)
        return cols, int((~good).sum())

    def one(self, index: int) -> Any | None:
        """Frame ``index`` of the stretch decoded by pymavlink (None if it does not decode)."""
        w = self.window
        start, length = int(w.starts[index]), int(w.lengths[index])
        try:
            msg = self._parser.decode(bytearray(w.buf[start:start + length].tobytes()))
        except (mavlink2.MAVError, ValueError, IndexError, TypeError):
            return None
        msg._timestamp = int(w.buf[start - 8:start].view(">u8")[0]) / 1e6
        return msg


def _buffer(path: Path) -> np.ndarray:
    from gcs_magcal.link.tlog import _read_buffer

    return _read_buffer(path)


def _first_autopilot_heartbeat(path: Path, buf: np.ndarray) -> Any:
    from gcs_magcal.link.base import is_autopilot_heartbeat
    from gcs_magcal.link.tlog import WalkStats, walk_windows

    records = 0
    for window in walk_windows(buf, WalkStats()):
        records += len(window.starts)
        frames = _Frames(window)
        for index in np.flatnonzero(window.msgid == _msg_id("HEARTBEAT")).tolist():
            msg = frames.one(index)
            if msg is not None and is_autopilot_heartbeat(msg):
                return msg
    raise InputError(f"The recording {path} holds no heartbeat from an autopilot ({records} readable records).",
                     hint="is it a MAVLink telemetry log (.tlog), not a DataFlash log (.bin)?")


def _param_names(raw: np.ndarray) -> list[str]:
    return [r.split(b"\0", 1)[0].decode("ascii", "replace") for r in raw.tolist()]


def list_complete(count: np.ndarray, index: np.ndarray) -> bool:
    """Whether PARAM_VALUE rows (``param_count``, ``param_index``) hold a whole parameter list:
    for some count C every index 0 … C−1 was seen (PX4's _HASH_CHECK, index 65535, is not one)."""
    real = index != _HASH_CHECK_INDEX
    for c in np.unique(count[real]).tolist():
        seen = np.unique(index[real & (count == c)])
        if c > 0 and len(seen) == c and seen[-1] == c - 1:
            return True
    return False


def scan(path: Path, initial_params: Mapping[str, float]) -> Recording:
    """First pass: firmware, vehicle, final parameters, completeness of the list, compasses."""
    from gcs_magcal.firmware import firmware_from_heartbeat, mag_columns
    from gcs_magcal.link.tlog import WalkStats, walk_windows

    buf = _buffer(path)
    heartbeat = _first_autopilot_heartbeat(path, buf)
    try:
        firmware = firmware_from_heartbeat(heartbeat)
    except GcsMagcalError as err:  # a recording that is not a vehicle's: bad input, not a bad link
        raise InputError(str(err), hint=err.hint or "check that it is a telemetry log (.tlog) of a vehicle") from None
    target, component = heartbeat.get_srcSystem(), heartbeat.get_srcComponent()
    params = dict(initial_params)
    in_log: set[str] = set()
    counts, indices = [], []
    instances: set[int] = set()
    bad = 0
    stats = WalkStats()
    for window in walk_windows(buf, stats):
        frames = _Frames(window)
        cols, n_bad = frames.bulk("PARAM_VALUE", target)
        bad += n_bad
        names = _param_names(cols["param_id"])
        for name, value, kind in zip(names, cols["param_value"].tolist(), cols["param_type"].tolist(), strict=True):
            if is_simulator_param(name):
                continue
            params[name] = firmware.param_from_wire(float(value), int(kind))
            in_log.add(name)
        own = cols["compid"] == component
        counts.append(cols["param_count"][own])
        indices.append(cols["param_index"][own])
        for message, index in firmware.mag_messages.items():
            if index in instances:
                continue  # seen streaming already: the rest of the file need not be decoded for it
            cols, n_bad = frames.bulk(message, target)
            bad += n_bad
            _, _, _, present = mag_columns(firmware, message, cols)
            if present.any():
                instances.add(index)
    complete = bool(counts) and list_complete(np.concatenate(counts), np.concatenate(indices))
    return Recording(path, "tlog", firmware, params, instances, params_complete=complete, params_in_log=len(in_log),
                     initial_params=dict(initial_params), target_system=target, target_component=component,
                     damaged=stats.resyncs + bad + (1 if stats.truncated_bytes else 0))


class _Reader:
    """The fast path's state across stretches (see the module docstring)."""

    def __init__(self, recording: Recording) -> None:
        from gcs_magcal.firmware import MagDecoder
        from gcs_magcal.session.sources import MessageEvents, message_types

        self.recording = recording
        firmware = recording.decoder_firmware()
        self.firmware = firmware
        self.decoder = MagDecoder(firmware, recording.initial_params)
        self.source = MessageEvents(firmware, self.decoder, target_system=recording.target_system,
                                    params=recording.initial_params)
        wanted = message_types(firmware)
        self.mag_types = [m for m in firmware.mag_messages if m in wanted]
        self.state_types = [m for m in BULK_STATE_TYPES if m in wanted]
        self.one_ids = np.array(sorted(_msg_id(m) for m in wanted - set(self.mag_types) - set(self.state_types)
                                       if hasattr(mavlink2, f"MAVLINK_MSG_ID_{m}")), np.int64)
        self.have_quaternion = False

    # -- one stretch of the file -------------------------------------------------------------
    def window_events(self, window: Any) -> Iterator[Any]:
        """The events of one stretch of the file. A message decoded one by one ends the batch of
        bulk rows before it only if it changes what the decoder knows (a parameter, a write
        awaiting its echo, PX4's slot report) or gives events of its own; the others (a ground
        station's commands, status texts that say nothing here …) leave the batch whole."""
        from gcs_magcal.session.sources import DECODER_TYPES

        frames = _Frames(window)
        target = self.recording.target_system
        rows = self._bulk_rows(frames, target)
        code = rows["code"]
        clocked = np.flatnonzero((code == _SAMPLE) | (code == _ATTITUDE))  # what sets the vehicle's clock
        # MessageEvents ignores another system's messages but a command to the vehicle: not decoded
        singles = np.flatnonzero(np.isin(window.msgid, self.one_ids)
                                 & ((window.sysid == target) | (window.msgid == _msg_id("COMMAND_LONG"))))
        # bulk rows before each single message (rows are sorted by file offset)
        cuts = np.searchsorted(rows["offset"], window.starts[singles] + window.base).tolist()
        decoder_ids = {_msg_id(m) for m in DECODER_TYPES if hasattr(mavlink2, f"MAVLINK_MSG_ID_{m}")}
        start = 0
        for cut, index in zip(cuts, singles.tolist(), strict=True):
            msg = frames.one(index)
            if msg is None or is_simulator_message(msg):
                continue
            if int(window.msgid[index]) in decoder_ids and int(window.sysid[index]) == target:
                yield from self._flush(rows, start, cut)
                start = cut
                yield from self.source.events(msg)
                continue
            before = int(np.searchsorted(clocked, cut)) - 1  # the vehicle's time when it came
            if before >= 0 and clocked[before] >= start:
                self.source.time_us = int(rows["time_us"][clocked[before]])
            said = list(self.source.events(msg))
            if said:
                yield from self._flush(rows, start, cut)
                start = cut
                yield from said
        yield from self._flush(rows, start, len(code))

    def _flush(self, rows: dict[str, np.ndarray], a: int, b: int) -> Iterator[ev.SampleBatch]:
        if b > a:
            batch = self._stretch(rows, a, b)
            if batch is not None:
                yield batch

    def _bulk_rows(self, frames: _Frames, target: int) -> dict[str, np.ndarray]:
        """Every bulk-decoded row of the stretch, sorted by file offset, as flat columns."""
        from gcs_magcal.firmware import mag_columns

        parts: dict[str, list[np.ndarray]] = {k: [] for k in ("offset", "code", "time_us", "instance", "vec",
                                                              "q", "pos", "armed", "current", "throttle",
                                                              "quat", "valid")}

        def add(offset: np.ndarray, code: int, **cols: np.ndarray) -> None:
            n = len(offset)
            parts["offset"].append(offset)
            parts["code"].append(np.full(n, code, np.int8))
            defaults = {"time_us": np.zeros(n, np.int64), "instance": np.full(n, -1, np.int64),
                        "vec": np.zeros((n, 3)), "q": np.zeros((n, 4)), "pos": np.zeros((n, 3)),
                        "armed": np.full(n, -1, np.int8), "current": np.full(n, np.nan),
                        "throttle": np.full(n, np.nan), "quat": np.zeros(n, bool), "valid": np.ones(n, bool)}
            for key, default in defaults.items():
                parts[key].append(cols.get(key, default))

        for message in self.mag_types:
            cols, _ = frames.bulk(message, target)
            index, time_us, streamed, present = mag_columns(self.firmware, message, cols)
            add(cols["offset"][present], _SAMPLE, time_us=time_us[present],
                instance=np.full(int(present.sum()), index, np.int64), vec=streamed[present])
        for message in self.state_types:
            cols, _ = frames.bulk(message, target)
            self._state_rows(message, cols, add)
        rows = {key: np.concatenate(value) if value else np.zeros(0) for key, value in parts.items()}
        order = np.argsort(rows["offset"], kind="stable")
        return {key: value[order] for key, value in rows.items()}

    @staticmethod
    def _state_rows(message: str, cols: dict[str, np.ndarray], add: Callable[..., None]) -> None:
        """The rows a state message gives (MessageEvents for attitude and position, MagDecoder
        for arming, battery current and throttle)."""
        off = cols["offset"]
        if message == "HEARTBEAT":
            own = (cols["autopilot"] != _MAV_AUTOPILOT_INVALID) & (cols["type"] != _MAV_TYPE_GCS)
            armed = ((cols["base_mode"] & _MAV_MODE_FLAG_SAFETY_ARMED) != 0).astype(np.int8)
            add(off[own], _MOTOR, armed=armed[own])
        elif message == "SYS_STATUS":
            own = cols["current_battery"] >= 0  # cA; −1 = not measured
            add(off[own], _MOTOR, current=cols["current_battery"][own] / 100.0)
        elif message == "VFR_HUD":
            add(off, _MOTOR, throttle=cols["throttle"] / 100.0)
        elif message == "ATTITUDE_QUATERNION":
            q = np.stack([cols[f].astype(float) for f in ("q1", "q2", "q3", "q4")], axis=1)
            norm = np.linalg.norm(q, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                q = q / norm[:, None]
            valid = np.isfinite(norm) & (norm > 0.5)
            add(off, _ATTITUDE, time_us=cols["time_boot_ms"].astype(np.int64) * 1000, q=q,
                quat=np.ones(len(off), bool), valid=valid)
        elif message == "ATTITUDE":
            from gcs_magcal.attitude import q_from_euler

            angles = [cols[f].astype(float) for f in ("roll", "pitch", "yaw")]
            valid = np.isfinite(np.stack(angles, axis=1)).all(axis=1)
            q = np.zeros((len(off), 4))
            q[valid] = q_from_euler(*(a[valid] for a in angles)).reshape(-1, 4)  # no cos(inf) warnings
            add(off, _ATTITUDE, time_us=cols["time_boot_ms"].astype(np.int64) * 1000, q=q, valid=valid)
        elif message in ("GLOBAL_POSITION_INT", "GPS_RAW_INT"):
            own = (cols["lat"] != 0) | (cols["lon"] != 0) if message == "GLOBAL_POSITION_INT" \
                else cols["fix_type"] >= 2
            pos = np.stack([cols["lat"][own] * 1e-7, cols["lon"][own] * 1e-7, cols["alt"][own] * 1e-3], axis=1)
            add(off[own], _POSITION, pos=pos)

    def _stretch(self, rows: dict[str, np.ndarray], a: int, b: int) -> ev.SampleBatch | None:
        """Rows a … b−1 (no one-by-one message among them) → a batch; the decoder's motor state
        and the vehicle clock follow them."""
        code = rows["code"][a:b]
        time_us = rows["time_us"][a:b]
        # the vehicle's latest time (MessageEvents.time_us): samples and every attitude message
        clocked = np.flatnonzero((code == _SAMPLE) | (code == _ATTITUDE))
        # attitudes: a quaternion always (when valid); Euler angles until the first quaternion
        att = np.flatnonzero(code == _ATTITUDE)
        valid = rows["valid"][a:b][att]
        quat = rows["quat"][a:b][att]
        if quat.any():
            before = np.cumsum(quat) - quat > 0  # a quaternion came earlier in the stretch
            euler_ok = ~before & ~quat & (not self.have_quaternion)
            self.have_quaternion = True
        else:
            euler_ok = np.full(len(att), not self.have_quaternion)
        keep_att = att[valid & (quat | euler_ok)]
        pos = np.flatnonzero(code == _POSITION)
        raw, streamed, known, reasons, samples = self._samples(rows, a, b, code)
        events = np.concatenate([samples, keep_att, pos])
        if len(clocked):
            self.source.time_us = int(time_us[clocked[-1]])
        if not len(events):
            return None
        kinds = np.concatenate([np.full(len(samples), ev.SampleBatch.SAMPLE, np.int8),
                                np.full(len(keep_att), ev.SampleBatch.ATTITUDE, np.int8),
                                np.full(len(pos), ev.SampleBatch.POSITION, np.int8)])
        order = kinds[np.argsort(events, kind="stable")]
        return ev.SampleBatch(order=order, time_us=time_us[samples], instance=rows["instance"][a:b][samples],
                              raw_ut=raw, streamed_ut=streamed, known=known, reasons=reasons,
                              attitude_time_us=time_us[keep_att], attitude_q=rows["q"][a:b][keep_att],
                              position=rows["pos"][a:b][pos])

    def _samples(self, rows: dict[str, np.ndarray], a: int, b: int,
                 code: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple | None, np.ndarray]:
        """Un-apply the stretch's magnetometer rows with the calibration and motor state in force
        at each (the motor state changes at HEARTBEAT / SYS_STATUS / VFR_HUD rows; the rows are
        grouped by the state they were streamed in, one un-apply map per stream and state)."""
        from gcs_magcal.firmware.decoder import apply_affine

        samples = np.flatnonzero(code == _SAMPLE)
        motor = np.flatnonzero(code == _MOTOR)
        instance = rows["instance"][a:b][samples]
        streamed = rows["vec"][a:b][samples]
        present = np.unique(instance).tolist()
        states, final = self._motor_states(rows, a + motor)
        if len(motor) and any(self.decoder.motor_matters(i) for i in present):
            # the state each sample was streamed in: the one after the motor rows before it
            codes, state_of = np.unique(states[np.searchsorted(motor, samples)], axis=0, return_inverse=True)
            state_of = state_of.reshape(-1)
        else:
            codes, state_of = states[:1], np.zeros(len(samples), np.int64)
        motors = [_motor_state(*row) for row in codes.tolist()]
        raw = np.empty_like(streamed)
        known = np.ones(len(samples), bool)
        reasons: list[str | None] | None = None
        group = state_of * 8 + instance  # ≤ 3 streams: one key per (state, stream)
        keys, first, which = np.unique(group, return_index=True, return_inverse=True)
        for g, k in enumerate(first.tolist()):
            mine = np.flatnonzero(which == g) if len(keys) > 1 else np.arange(len(samples))
            affine = self.decoder.affine_at(int(instance[k]), motors[int(state_of[k])])
            if isinstance(affine, str):
                raw[mine] = streamed[mine]
                known[mine] = False
                reasons = reasons or [None] * len(samples)
                for j in mine.tolist():
                    reasons[j] = affine
            else:
                raw[mine] = apply_affine(affine, streamed[mine])
        self.decoder.motor = final
        return raw, streamed, known, None if reasons is None else tuple(reasons), samples

    def _motor_states(self, rows: dict[str, np.ndarray], motor_rows: np.ndarray) -> tuple[np.ndarray, Any]:
        """The motor state (armed, current A, throttle; −1 / NaN unknown) in force from the start
        of the stretch and after each motor row, (M + 1, 3), as MagDecoder.update_motor keeps it
        (a row that does not say one of them keeps it), and the final MotorState."""
        m = self.decoder.motor
        start = [-1.0 if m.armed is None else float(m.armed), np.nan if m.current_a is None else m.current_a,
                 np.nan if m.throttle is None else m.throttle]
        said = np.stack([rows["armed"][motor_rows].astype(float), rows["current"][motor_rows],
                         rows["throttle"][motor_rows]], axis=1)
        said[:, 0][said[:, 0] < 0] = np.nan
        table = np.vstack([start, said])
        for col in range(3):  # forward fill: the last value said before each row
            known = ~np.isnan(table[:, col])
            known[0] = True
            table[:, col] = table[np.maximum.accumulate(np.where(known, np.arange(len(table)), 0)), col]
        return table, _motor_state(*table[-1].tolist())


def _motor_state(armed: float, current_a: float, throttle: float) -> Any:
    from gcs_magcal.firmware.base import MotorState

    return MotorState(throttle=None if np.isnan(throttle) else throttle,
                      current_a=None if np.isnan(current_a) else current_a,
                      armed=None if np.isnan(armed) or armed < 0 else bool(armed))


def events(recording: Recording, *, progress: Callable[[float], None] | None = None) -> Iterator[Any]:
    """The tlog's events in order, fast (see the module docstring); ``progress(fraction)``."""
    from gcs_magcal.link.tlog import WalkStats, walk_windows

    buf = _buffer(recording.path)
    reader = _Reader(recording)
    for window in walk_windows(buf, WalkStats()):
        yield from reader.window_events(window)
        if progress is not None:
            progress(window.end / max(1, len(buf)))


def reference_events(recording: Recording) -> Iterator[Any]:
    """The tlog's events as on a live link: replayed by :class:`~gcs_magcal.link.tlog.TlogLink`,
    every frame decoded by pymavlink, each message through MessageEvents (slow; the reference
    the fast path is tested against)."""
    from gcs_magcal.firmware import MagDecoder
    from gcs_magcal.link.tlog import TlogLink
    from gcs_magcal.session.sources import MessageEvents, message_types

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
