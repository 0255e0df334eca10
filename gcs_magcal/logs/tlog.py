"""Telemetry logs (this tool's sessions, Mission Planner, QGroundControl, MAVProxy) → session events.

The fast reader never decodes a frame it does not need. The file is memory-mapped and walked in
stretches of 4 MB (:func:`gcs_magcal.link.tlog.walk_windows`, so memory stays bounded); the
message id and system id of every record come from its header bytes. Then:

* the magnetometer messages and the frequent state messages (attitude, position, HEARTBEAT,
  SYS_STATUS, VFR_HUD) are decoded in bulk as numpy records (CRC-checked as pymavlink does),
  each kind's rows kept in file order; the motor messages (HEARTBEAT, SYS_STATUS, VFR_HUD) only
  from the end of a stretch when no compass's un-apply depends on the motor state there;
* every other message the session reads (``firmware.messages.message_types``: parameters, the
  onboard calibrator's traffic, status texts …) is decoded by pymavlink and goes through
  :class:`~gcs_magcal.firmware.messages.MessageEvents` exactly as on a live link; COMMAND_LONG and
  COMMAND_ACK only for the calibration commands (the onboard monitor ignores the others);
* between two such messages the calibration in force is constant, and so is the motor state
  where the un-apply depends on it, so the magnetometer rows are un-applied per stretch with
  the decoder's affine (:meth:`~gcs_magcal.firmware.decoder.MagDecoder.unapply_rows`) and come
  out as one :class:`~gcs_magcal.events.SampleBatch`, in arrival order with the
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

from gcs_magcal import events as ev
from gcs_magcal.errors import GcsMagcalError, InputError
from gcs_magcal.firmware import is_autopilot_heartbeat
from gcs_magcal.logs.records import (
    Frames,
    RecordWindow,
    WalkStats,
    bulk_columns,
    msg_id,
    read_buffer,
    walk_windows,
)
from gcs_magcal.logs.summary import Recording, is_simulator_message, is_simulator_param

#: decoded in bulk besides the magnetometers (what MessageEvents / MagDecoder do with them is
#: mirrored in _StateColumns); every other type the session reads is decoded one by one
BULK_STATE_TYPES = ("HEARTBEAT", "SYS_STATUS", "VFR_HUD", "ATTITUDE", "ATTITUDE_QUATERNION",
                    "GLOBAL_POSITION_INT", "GPS_RAW_INT")
_MAV_AUTOPILOT_INVALID = 8
_MAV_TYPE_GCS = 6
_MAV_MODE_FLAG_SAFETY_ARMED = 128
_HASH_CHECK_INDEX = 65535  # PX4's _HASH_CHECK pseudo-parameter, outside the list
_MOTOR_TYPES = frozenset({"HEARTBEAT", "SYS_STATUS", "VFR_HUD"})
_ATTITUDE_TYPES = frozenset({"ATTITUDE", "ATTITUDE_QUATERNION"})
_MOTOR_TAIL = 16  # frames of a motor message decoded from the end when only its last state matters
#: the stretch of the file read at once (memory stays bounded whatever the file's size)
WINDOW_BYTES = 1 << 22


def _first_autopilot_heartbeat(path: Path, buf: np.ndarray) -> Any:

    records = 0
    for window in walk_windows(buf, WalkStats()):
        records += len(window.starts)
        frames = Frames(window)
        for index in np.flatnonzero(window.msgid == msg_id("HEARTBEAT")).tolist():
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

    buf = read_buffer(path)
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
    walked = RecordIndex(len(buf))
    for window in walk_windows(buf, stats, WINDOW_BYTES):
        walked.add(window)
        frames = Frames(window)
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
                     damaged=stats.resyncs + bad + (1 if stats.truncated_bytes else 0), record_index=walked)


class RecordIndex:
    """The first pass's walk of the records (their offsets, lengths, message and system ids per
    stretch), kept for the second pass so that the file is walked once: 9 bytes a record
    (~20 MB for a 100 MB tlog, next to the session's 32 bytes an accepted sample)."""

    def __init__(self, size_bytes: int) -> None:
        self.size_bytes = size_bytes
        self._windows: list[tuple[int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def add(self, window: Any) -> None:
        msgid = window.msgid.astype(np.uint16 if not len(window.msgid) or window.msgid.max() < 1 << 16 else np.uint32)
        self._windows.append((window.base, len(window.buf), window.starts.astype(np.uint32),
                              window.lengths.astype(np.uint16), msgid, window.sysid))

    def windows(self, buf: np.ndarray) -> Iterator[Any]:
        """The stretches as :func:`~gcs_magcal.link.tlog.walk_windows` gave them, over ``buf``."""
        for base, size, starts, lengths, msgid, sysid in self._windows:
            yield RecordWindow(buf[base:base + size], base, starts.astype(np.int64), lengths.astype(np.int64),
                               msgid.astype(np.int64), sysid, buf)


class _Rows:
    """The bulk-decoded rows of one stretch of the file, per kind, each kind sorted by file
    offset: samples, attitudes, positions, motor rows, and the vehicle clock (samples and every
    attitude message: what sets MessageEvents.time_us)."""

    def __init__(self) -> None:
        empty_i = np.zeros(0, np.int64)
        self.sample_offset, self.sample_time_us, self.instance = empty_i, empty_i, empty_i
        self.streamed = np.zeros((0, 3))
        self.att_offset, self.att_time_us = empty_i, empty_i
        self.att_q, self.att_valid, self.att_quat = np.zeros((0, 4)), np.zeros(0, bool), np.zeros(0, bool)
        self.pos_offset, self.pos = empty_i, np.zeros((0, 3))
        self.motor_offset, self.motor_said = empty_i, np.zeros((0, 3))  # armed, current A, throttle; NaN: not said
        self.clock_offset, self.clock_time_us = empty_i, empty_i

    def sort_clock(self) -> None:
        offset = np.concatenate([self.sample_offset, self.att_offset])
        order = np.argsort(offset, kind="stable")
        self.clock_offset = offset[order]
        self.clock_time_us = np.concatenate([self.sample_time_us, self.att_time_us])[order]


def _by_offset(parts: list[tuple[np.ndarray, ...]]) -> tuple[np.ndarray, ...]:
    """Columns of several message types' rows, concatenated and sorted by file offset (column 0)."""
    if len(parts) == 1:
        return parts[0]
    columns = [np.concatenate(c) for c in zip(*parts, strict=True)]
    order = np.argsort(columns[0], kind="stable")
    return tuple(c[order] for c in columns)


#: commands whose COMMAND_LONG / COMMAND_ACK the onboard monitor follows (the others it ignores)
def _calibration_commands() -> np.ndarray:
    from gcs_magcal.firmware.onboard import (
        MAV_CMD_DO_ACCEPT_MAG_CAL,
        MAV_CMD_DO_CANCEL_MAG_CAL,
        MAV_CMD_DO_START_MAG_CAL,
        MAV_CMD_PREFLIGHT_CALIBRATION,
    )

    return np.array([MAV_CMD_PREFLIGHT_CALIBRATION, MAV_CMD_DO_START_MAG_CAL, MAV_CMD_DO_ACCEPT_MAG_CAL,
                     MAV_CMD_DO_CANCEL_MAG_CAL])


class _Reader:
    """The fast path's state across stretches (see the module docstring)."""

    def __init__(self, recording: Recording) -> None:
        from gcs_magcal.firmware import MagDecoder
        from gcs_magcal.firmware.messages import DECODER_TYPES, MessageEvents, message_types

        self.recording = recording
        firmware = recording.decoder_firmware()
        self.firmware = firmware
        self.decoder = MagDecoder(firmware, recording.initial_params)
        self.source = MessageEvents(firmware, self.decoder, target_system=recording.target_system,
                                    params=recording.initial_params)
        wanted = message_types(firmware)
        self.mag_types = [m for m in firmware.mag_messages if m in wanted]
        self.state_types = [m for m in BULK_STATE_TYPES if m in wanted]
        self.command_types = [m for m in ("COMMAND_LONG", "COMMAND_ACK") if m in wanted]
        singles = wanted - set(self.mag_types) - set(self.state_types) - set(self.command_types)
        self.single_types = frozenset(singles)
        self.one_ids = np.array(sorted(msg_id(m) for m in singles if hasattr(mavlink2, f"MAVLINK_MSG_ID_{m}")),
                                np.int64)
        self.decoder_ids = np.array(sorted(msg_id(m) for m in DECODER_TYPES
                                           if hasattr(mavlink2, f"MAVLINK_MSG_ID_{m}")), np.int64)
        self.calibration_commands = _calibration_commands()
        self.have_quaternion = False

    # -- one stretch of the file -------------------------------------------------------------
    def window_events(self, window: Any) -> Iterator[Any]:
        """The events of one stretch of the file. A message decoded one by one ends the batch of
        bulk rows before it only if it changes what the decoder knows (a parameter, a write
        awaiting its echo, PX4's slot report) or gives events of its own; the others (status texts
        that say nothing here …) leave the batch whole. A ground station's commands and the
        vehicle's acknowledgements are decoded one by one only for the calibration commands: the
        onboard monitor ignores the others."""
        frames = Frames(window)
        target = self.recording.target_system
        singles = self._singles(frames, target)
        decoder_single = np.isin(window.msgid[singles], self.decoder_ids) & (window.sysid[singles] == target)
        rows = self._bulk_rows(frames, target, follow_motor=bool(decoder_single.any()))
        cuts = (window.starts[singles] + window.base).tolist()
        # the vehicle's latest time when each single message came
        clock_at = (np.searchsorted(rows.clock_offset, cuts) - 1).tolist()
        start = window.base
        inert = self._inert_texts(frames, target)
        for index, cut, clock, to_decoder in zip(singles.tolist(), cuts, clock_at, decoder_single.tolist(),
                                                 strict=True):
            text = inert.get(cut)
            if text is not None:  # a status text that says nothing here: no pymavlink decode
                if clock >= 0 and rows.clock_offset[clock] >= start:
                    self.source.time_us = int(rows.clock_time_us[clock])
                self.source.note_text(text)
                continue
            msg = frames.one(index)
            if msg is None or is_simulator_message(msg):
                continue
            if to_decoder:
                yield from self._flush(rows, start, cut)
                start = cut
                yield from self.source.events(msg)
                continue
            if clock >= 0 and rows.clock_offset[clock] >= start:
                self.source.time_us = int(rows.clock_time_us[clock])
            said = list(self.source.events(msg))
            if said:
                yield from self._flush(rows, start, cut)
                start = cut
                yield from said
        yield from self._flush(rows, start, window.base + len(window.buf))

    def _inert_texts(self, frames: Frames, target: int) -> dict[int, str]:
        """File offset → text of the vehicle's STATUSTEXTs that say nothing to the session
        (``OnboardMonitor.text_says_nothing``; most of a flight's: "EKF3 IMU0 switching to compass
        1" …), decoded in bulk. Only plain ASCII texts, whose string pymavlink's decode gives
        alike (cut at the first NUL)."""
        if "STATUSTEXT" not in self.single_types:
            return {}
        cols, _ = frames.bulk("STATUSTEXT", target)
        out = {}
        monitor = self.source.onboard
        for offset, raw in zip(cols["offset"].tolist(), cols["text"].tolist(), strict=True):
            cut = raw.split(b"\0", 1)[0]
            if cut.isascii():
                text = cut.decode("ascii").strip()
                if monitor.text_says_nothing(text):
                    out[offset] = text
        return out

    def _singles(self, frames: Frames, target: int) -> np.ndarray:
        """Record indices of the messages decoded one by one, in file order. MessageEvents ignores
        another system's messages but a command to the vehicle: those are not decoded."""
        w = frames.window
        sel = np.isin(w.msgid, self.one_ids) & (w.sysid == target)
        for name in self.command_types:
            cols, _ = frames.bulk(name, None if name == "COMMAND_LONG" else target)
            wanted = cols["offset"][np.isin(cols["command"], self.calibration_commands)] - w.base
            sel[np.searchsorted(w.starts, wanted)] = True
        return np.flatnonzero(sel)

    def _flush(self, rows: _Rows, a: int, b: int) -> Iterator[ev.SampleBatch]:
        """The batch of the bulk rows at file offsets a … b−1, if any."""
        if b > a:
            batch = self._stretch(rows, a, b)
            if batch is not None:
                yield batch

    def _bulk_rows(self, frames: Frames, target: int, follow_motor: bool) -> _Rows:
        """Every bulk-decoded row of the stretch, per kind.

        The motor rows (HEARTBEAT, SYS_STATUS, VFR_HUD) are many and only matter where the
        un-apply depends on the motor state: when it depends on it for no compass streaming here
        and no parameter can change that within the stretch (``follow_motor`` False), only the
        state they leave at its end is needed, and only the last frames of each are decoded."""
        from gcs_magcal.firmware import mag_columns

        rows = _Rows()
        parts = []
        for message in self.mag_types:
            cols, _ = frames.bulk(message, target)
            index, time_us, streamed, present = mag_columns(self.firmware, message, cols)
            parts.append((cols["offset"][present], time_us[present],
                          np.full(int(present.sum()), index, np.int64), streamed[present]))
        if parts:
            rows.sample_offset, rows.sample_time_us, rows.instance, rows.streamed = _by_offset(parts)
        present = np.flatnonzero(np.bincount(rows.instance)).tolist() if len(rows.instance) else []
        follow_motor = follow_motor or any(self.decoder.motor_matters(i) for i in present)
        att, pos, motor = [], [], []
        for message in self.state_types:
            if message in _MOTOR_TYPES:
                motor.append(self._motor_rows(frames, message, target, follow_motor))
                continue
            cols, _ = frames.bulk(message, target)
            (att if message in _ATTITUDE_TYPES else pos).append(self._state_rows(message, cols))
        if att:
            rows.att_offset, rows.att_time_us, rows.att_q, rows.att_valid, rows.att_quat = _by_offset(att)
        if pos:
            rows.pos_offset, rows.pos = _by_offset(pos)
        if motor:
            rows.motor_offset, rows.motor_said = _by_offset(motor)
        rows.sort_clock()
        return rows

    @staticmethod
    def _motor_rows(frames: Frames, message: str, target: int, follow: bool) -> tuple[np.ndarray, np.ndarray]:
        """(offset, said (N, 3): armed, current A, throttle, NaN where not said) of a motor
        message, as MagDecoder.update_motor takes them; without ``follow``, only the last one that
        says something (found among the last frames, or among all of them if none of those does)."""
        cols, _ = frames.bulk(message, target, tail=None if follow else _MOTOR_TAIL)
        said, own = _motor_said(message, cols)
        if follow:
            keep = np.flatnonzero(own)
        else:
            keep = np.flatnonzero(own)[-1:]
            if not len(keep):
                cols, _ = frames.bulk(message, target)
                said, own = _motor_said(message, cols)
                keep = np.flatnonzero(own)[-1:]
        return cols["offset"][keep], said[keep]

    @staticmethod
    def _state_rows(message: str, cols: dict[str, np.ndarray]) -> tuple[np.ndarray, ...]:
        """The rows an attitude or position message gives, as MessageEvents takes them:
        attitudes (offset, time µs, q, valid, is a quaternion), positions (offset, lat/lon/alt)."""
        off = cols["offset"]
        if message == "ATTITUDE_QUATERNION":
            q = np.stack([cols[f].astype(float) for f in ("q1", "q2", "q3", "q4")], axis=1)
            norm = np.linalg.norm(q, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                q = q / norm[:, None]
            valid = np.isfinite(norm) & (norm > 0.5)
            return off, cols["time_boot_ms"].astype(np.int64) * 1000, q, valid, np.ones(len(off), bool)
        if message == "ATTITUDE":
            from gcs_magcal.attitude import q_from_euler

            angles = [cols[f].astype(float) for f in ("roll", "pitch", "yaw")]
            valid = np.isfinite(np.stack(angles, axis=1)).all(axis=1)
            q = np.zeros((len(off), 4))
            q[valid] = q_from_euler(*(a[valid] for a in angles)).reshape(-1, 4)  # no cos(inf) warnings
            return off, cols["time_boot_ms"].astype(np.int64) * 1000, q, valid, np.zeros(len(off), bool)
        own = (cols["lat"] != 0) | (cols["lon"] != 0) if message == "GLOBAL_POSITION_INT" else cols["fix_type"] >= 2
        pos = np.stack([cols["lat"][own] * 1e-7, cols["lon"][own] * 1e-7, cols["alt"][own] * 1e-3], axis=1)
        return off[own], pos

    def _stretch(self, rows: _Rows, a: int, b: int) -> ev.SampleBatch | None:
        """The rows at file offsets a … b−1 (no one-by-one message among them) → a batch; the
        decoder's motor state and the vehicle clock follow them."""
        s0, s1 = np.searchsorted(rows.sample_offset, [a, b]).tolist()
        t0, t1 = np.searchsorted(rows.att_offset, [a, b]).tolist()
        p0, p1 = np.searchsorted(rows.pos_offset, [a, b]).tolist()
        m0, m1 = np.searchsorted(rows.motor_offset, [a, b]).tolist()
        c0, c1 = np.searchsorted(rows.clock_offset, [a, b]).tolist()
        if s0 == s1 and t0 == t1 and p0 == p1 and m0 == m1:
            return None  # nothing in bulk between two messages decoded one by one
        # attitudes: a quaternion always (when valid); Euler angles until the first quaternion
        valid, quat = rows.att_valid[t0:t1], rows.att_quat[t0:t1]
        if quat.any():
            before = np.cumsum(quat) - quat > 0  # a quaternion came earlier in the stretch
            euler_ok = ~before & ~quat & (not self.have_quaternion)
            self.have_quaternion = True
        else:
            euler_ok = np.full(len(quat), not self.have_quaternion)
        keep_att = t0 + np.flatnonzero(valid & (quat | euler_ok))
        raw, streamed, known, reasons = self._samples(rows, s0, s1, m0, m1)
        if c1 > c0:
            self.source.time_us = int(rows.clock_time_us[c1 - 1])
        n = (s1 - s0) + len(keep_att) + (p1 - p0)
        if not n:
            return None
        offsets = np.concatenate([rows.sample_offset[s0:s1], rows.att_offset[keep_att], rows.pos_offset[p0:p1]])
        kinds = np.concatenate([np.full(s1 - s0, ev.SampleBatch.SAMPLE, np.int8),
                                np.full(len(keep_att), ev.SampleBatch.ATTITUDE, np.int8),
                                np.full(p1 - p0, ev.SampleBatch.POSITION, np.int8)])
        return ev.SampleBatch(order=kinds[np.argsort(offsets, kind="stable")], time_us=rows.sample_time_us[s0:s1],
                              instance=rows.instance[s0:s1], raw_ut=raw, streamed_ut=streamed, known=known,
                              reasons=reasons, attitude_time_us=rows.att_time_us[keep_att],
                              attitude_q=rows.att_q[keep_att], position=rows.pos[p0:p1])

    def _samples(self, rows: _Rows, s0: int, s1: int, m0: int,
                 m1: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple | None]:
        """Un-apply the stretch's magnetometer rows with the calibration and motor state in force
        at each (the motor state changes at HEARTBEAT / SYS_STATUS / VFR_HUD rows; where it
        matters, a stream's rows are grouped by the state they were streamed in, one un-apply map
        per state; where it does not, any state gives the same map)."""
        from gcs_magcal.firmware.base import MotorState
        from gcs_magcal.firmware.decoder import apply_affine

        instance = rows.instance[s0:s1]
        streamed = rows.streamed[s0:s1]
        states, final = self._motor_states(rows.motor_said[m0:m1])
        raw = np.empty_like(streamed)
        known = np.ones(len(instance), bool)
        reasons: list[str | None] | None = None
        present = np.flatnonzero(np.bincount(instance)).tolist() if len(instance) else []
        for index in present:
            mine = np.flatnonzero(instance == index) if len(present) > 1 else np.arange(len(instance))
            if m1 > m0 and self.decoder.motor_matters(index):
                # the state each sample was streamed in: the one after the motor rows before it
                before = np.searchsorted(rows.motor_offset[m0:m1], rows.sample_offset[s0:s1][mine])
                codes, state_of = np.unique(states[before], axis=0, return_inverse=True)
                groups = [(mine[state_of.reshape(-1) == g], _motor_state(*code)) for g, code in
                          enumerate(codes.tolist())]
            else:
                groups = [(mine, self.decoder.motor if self.decoder.motor_matters(index) else MotorState())]
            for rows_of, motor in groups:
                affine = self.decoder.affine_at(index, motor)
                if isinstance(affine, str):
                    raw[rows_of] = streamed[rows_of]
                    known[rows_of] = False
                    reasons = reasons or [None] * len(instance)
                    for j in rows_of.tolist():
                        reasons[j] = affine
                else:
                    raw[rows_of] = apply_affine(affine, streamed[rows_of])
        self.decoder.motor = final
        return raw, streamed, known, None if reasons is None else tuple(reasons)

    def _motor_states(self, said: np.ndarray) -> tuple[np.ndarray, Any]:
        """The motor state (armed, current A, throttle; NaN unknown) in force from the start of
        the stretch and after each motor row, (M + 1, 3), as MagDecoder.update_motor keeps it
        (a row that does not say one of them keeps it), and the final MotorState."""
        m = self.decoder.motor
        start = [np.nan if m.armed is None else float(m.armed), np.nan if m.current_a is None else m.current_a,
                 np.nan if m.throttle is None else m.throttle]
        if not len(said):
            return np.array([start]), m
        table = np.vstack([start, said])
        for col in range(3):  # forward fill: the last value said before each row
            known = ~np.isnan(table[:, col])
            known[0] = True
            table[:, col] = table[np.maximum.accumulate(np.where(known, np.arange(len(table)), 0)), col]
        return table, _motor_state(*table[-1].tolist())


def _motor_said(message: str, cols: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """What each HEARTBEAT / SYS_STATUS / VFR_HUD row says of the motor state (armed, current A,
    throttle; NaN: not said), and whether it says it (MagDecoder's rules)."""
    n = len(cols["offset"])
    said = np.full((n, 3), np.nan)
    if message == "HEARTBEAT":
        own = (cols["autopilot"] != _MAV_AUTOPILOT_INVALID) & (cols["type"] != _MAV_TYPE_GCS)
        said[:, 0] = (cols["base_mode"] & _MAV_MODE_FLAG_SAFETY_ARMED) != 0
    elif message == "SYS_STATUS":
        own = cols["current_battery"] >= 0  # cA; −1 = not measured
        said[:, 1] = cols["current_battery"] / 100.0
    else:  # VFR_HUD
        own = np.ones(n, bool)
        said[:, 2] = cols["throttle"] / 100.0
    return said, own


def _motor_state(armed: float, current_a: float, throttle: float) -> Any:
    from gcs_magcal.firmware.base import MotorState

    return MotorState(throttle=None if np.isnan(throttle) else throttle,
                      current_a=None if np.isnan(current_a) else current_a,
                      armed=None if np.isnan(armed) else bool(armed))


def events(recording: Recording, *, progress: Callable[[float], None] | None = None) -> Iterator[Any]:
    """The tlog's events in order, fast (see the module docstring); ``progress(fraction)``."""
    buf = read_buffer(recording.path)
    reader = _Reader(recording)
    for window in _windows(recording, buf):
        yield from reader.window_events(window)
        if progress is not None:
            progress(window.end / max(1, len(buf)))


def _windows(recording: Recording, buf: np.ndarray) -> Iterator[Any]:
    """The file's stretches: from the first pass's walk when it is of this very file, else walked."""

    index = recording.record_index
    if isinstance(index, RecordIndex) and index.size_bytes == len(buf):
        return index.windows(buf)
    return walk_windows(buf, WalkStats(), WINDOW_BYTES)


def bulk_messages(recording: Recording, types: tuple[str, ...]) -> dict[str, dict[str, np.ndarray]]:
    """Every CRC-good frame of each of ``types`` (any system), as columns (``t_us``, ``sysid``,
    ``compid``, ``offset`` and the message's fields) in file order: the state a flight fit reads,
    in bulk, over the first pass's walk."""
    return bulk_columns(_windows(recording, read_buffer(recording.path)), types)[0]

