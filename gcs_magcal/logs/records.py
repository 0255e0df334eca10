"""Recorded MAVLink telemetry (tlogs): the one record walker and bulk frame decoder.

Format (MAVProxy/Mission Planner "tlog"): records of an 8-byte **big-endian** timestamp in µs
since the Unix epoch followed by one raw MAVLink frame (v1 0xFE or v2 0xFD, signed or not).
:func:`walk_records` finds the records (resynchronising over damage), :func:`walk_windows` does so
stretch by stretch so that memory stays bounded, and :func:`decode_frames` bulk-decodes one message
type's frames (CRC checked) into numpy columns. :func:`bulk_columns` is the one way columns are
pulled out of a file (:func:`scan_tlog`, the flight reader's state, the readers' stretches).
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from gcs_magcal.errors import InputError

_V1, _V2 = 0xFE, 0xFD
_MIN_FRAME = 8  # a MAVLink 1 frame with an empty payload
_MAX_FRAME = 10 + 255 + 2 + 13  # MAVLink 2, full payload, signed


@dataclass
class WalkStats:
    """What a walk over a tlog found besides good records."""

    records: int = 0
    skipped_bytes: int = 0  # garbage between records, resynchronised over
    resyncs: int = 0
    truncated_bytes: int = 0  # an incomplete last record


def _frame_geometry(buf: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Total frame length at each candidate magic byte (0 where the header is impossible)."""
    n = len(buf)
    plen = buf[np.minimum(cand + 1, n - 1)].astype(np.int64)
    flags = buf[np.minimum(cand + 2, n - 1)]
    v2 = buf[cand] == _V2
    length = np.where(v2, plen + 12 + np.where(flags & 1, 13, 0), plen + 8)
    return np.where(v2 & (flags > 1), 0, length)  # MAVLink 2 defines incompat flag 0x01 only


def _magic_positions(buf: np.ndarray, chunk: int = 1 << 21) -> np.ndarray:
    """Offsets ≥ 8 of every 0xFD/0xFE byte, in cache-sized chunks ((b − 0xFD) mod 256 ≤ 1)."""
    parts = []
    for start in range(8, len(buf), chunk):
        block = buf[start:start + chunk]
        parts.append(np.flatnonzero((block - np.uint8(_V2)) <= 1).astype(np.int64) + start)
    return np.concatenate(parts) if parts else np.zeros(0, np.int64)


def _same_epoch(buf: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Candidates whose timestamp's top three bytes are the log's usual ones (a bool mask).

    Records' timestamps share their top three bytes for 2⁴⁰ µs ≈ 12.7 days, so this drops
    nearly every false 0xFD/0xFE (a payload byte) while keeping the true frame starts. The
    usual value is the most common one among a sample of candidates.
    """
    key = (buf[cand - 8].astype(np.int32) << 16) | (buf[cand - 7].astype(np.int32) << 8) | buf[cand - 6]
    values, counts = np.unique(key[:: max(1, len(key) // 4096)], return_counts=True)
    return key == values[np.argmax(counts)]


def _contiguous_chain(buf: np.ndarray, cand: np.ndarray, epoch: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Fastest path for an undamaged tlog: (starts, lengths), or None to take the general one.

    If the same-epoch candidates tile the buffer exactly — each frame ends 8 bytes before the
    next one starts, the first at offset 8 — they are the parse (tiling is a proof, not a
    guess); otherwise the careful path decides. The last candidate may be a record the end of
    the buffer cuts (a stretch of :func:`walk_windows`, or a recording stopped mid-record): it is
    left out, and what follows the last whole record is judged as on the careful path.
    """
    n = len(buf)
    starts = cand[epoch]
    if len(starts) == 0 or starts[0] != 8:
        return None
    length = _frame_geometry(buf, starts)
    end = starts + length
    whole = len(starts) - (1 if starts[-1] + 2 >= n or end[-1] > n else 0)
    if whole == 0 or not (length[:whole] > 0).all() or not np.array_equal(end[:whole - 1] + 8, starts[1:whole]):
        return None
    if whole < len(starts) and end[whole - 1] + 8 != starts[whole]:
        return None
    return starts[:whole], length[:whole]


def _clean_chain(cand: np.ndarray, nxt: np.ndarray) -> np.ndarray | None:
    """The record chain of an undamaged tlog, found without walking it; None if damaged.

    True frame starts are linked (their successor is where their length says, or they end
    the file) and, but for the first, are the successor of another true start. A 0xFD/0xFE
    inside a payload can be linked to some other false start by chance, but the little
    chains of false starts have no root: pruning the nodes whose predecessor was pruned
    empties them in a few passes. If what remains is one consistent chain from offset 8 to
    the end of the file, that is the answer; anything else takes the careful walk.
    """
    if not len(cand) or cand[0] != 8:
        return None
    keep = nxt != -1
    keep[0] = True
    for _ in range(8):  # false chains are short; a damaged file would need many passes: walk it instead
        has_pred = np.zeros(len(cand), bool)
        has_pred[nxt[keep & (nxt >= 0)]] = True
        has_pred[0] = True
        pruned = keep & has_pred
        if np.array_equal(pruned, keep):
            break
        keep = pruned
    chain = np.flatnonzero(keep)
    if nxt[chain[-1]] != -2 or not np.array_equal(nxt[chain[:-1]], chain[1:]):
        return None
    return chain


def walk_records(buf: np.ndarray) -> tuple[np.ndarray, np.ndarray, WalkStats]:
    """Frame start offsets and lengths of the records of a tlog held in ``buf`` (uint8).

    A record is 8 timestamp bytes then a frame whose length its header gives, so records
    chain: the next frame's magic sits 8 bytes after this frame's end. All candidate magic
    bytes are found at once (numpy); an undamaged file is proven by tiling
    (:func:`_contiguous_chain`, :func:`_clean_chain`), a damaged one walked through its
    precomputed next-index array (:func:`_careful_walk`). Frames are not CRC-checked here
    (the consumers do).
    """
    stats = WalkStats()
    n = len(buf)
    empty = np.zeros(0, np.int64)
    if n < 8 + _MIN_FRAME:
        stats.truncated_bytes = n
        return empty, empty, stats
    cand = _magic_positions(buf)
    if len(cand) == 0:
        stats.skipped_bytes = n
        return empty, empty, stats
    epoch = _same_epoch(buf, cand)
    quick = _contiguous_chain(buf, cand, epoch)
    if quick is not None:
        stats.records = len(quick[0])
        _judge_tail(buf, int(quick[0][-1] + quick[1][-1]), stats)
        return quick[0], quick[1], stats
    length = _frame_geometry(buf, cand)
    end = cand + length
    valid = (length > 0) & (end <= n)
    j = np.searchsorted(cand, end + 8)
    jc = np.minimum(j, len(cand) - 1)
    linked = valid & (j < len(cand)) & (cand[jc] == end + 8) & valid[jc]
    # −1: the chain breaks after this frame; −2: the frame ends exactly at the end of the file.
    nxt = np.where(linked, j, np.where(valid & (end == n), -2, -1))
    clean = _clean_chain(cand, nxt)
    if clean is not None:  # undamaged, but the timestamps are not all of one epoch
        stats.records = len(clean)
        return cand[clean], length[clean], stats
    pieces = _careful_walk(cand, nxt, end, valid, epoch, stats)
    _judge_tail(buf, int(end[pieces[-1][-1]]) if pieces else 0, stats)
    if not pieces:
        return empty, empty, stats
    chain = np.concatenate(pieces)
    stats.records = len(chain)
    return cand[chain], length[chain], stats


def _judge_tail(buf: np.ndarray, covered_to: int, stats: WalkStats) -> None:
    """What follows the last whole record (ending at ``covered_to``): a record the end cuts
    (truncated: a crash, a copy in progress, a stretch's end) or bytes skipped."""
    n = len(buf)
    tail = n - covered_to
    if tail > 0:
        magic_at = covered_to + 8
        if magic_at < n and buf[magic_at] in (_V1, _V2) and (
                magic_at + 2 >= n or magic_at + int(_frame_geometry(buf, np.array([magic_at]))[0]) > n):
            stats.truncated_bytes = tail  # the recording stopped mid-record (a crash, a copy in progress)
        else:
            stats.skipped_bytes += tail


def _careful_walk(cand: np.ndarray, nxt: np.ndarray, end: np.ndarray, valid: np.ndarray, epoch: np.ndarray,
                  stats: WalkStats) -> list[np.ndarray]:
    """Follow the record chain through damage; pieces of candidate indices, in file order.

    Where the chain breaks (a corrupt byte) the walk resynchronises at the next candidate
    whose chain continues for two more records — a random 0xFD/0xFE in a payload passes that
    with probability ≈ (3/256)². Stretches where consecutive same-epoch candidates tile are
    taken whole (they are the chain there), so only the damaged spots are walked one by one.
    """
    same = np.flatnonzero(epoch)  # candidate indices
    tiles = nxt[same[:-1]] == same[1:]
    # run_last[p]: the last same-epoch candidate reached from same[p] by tiling steps
    breaks = np.append(np.flatnonzero(~tiles), len(same) - 1)
    run_last = breaks[np.searchsorted(breaks, np.arange(len(same)))]
    position = np.full(len(cand), -1, np.int64)
    position[same] = np.arange(len(same))

    def plausible(i: int) -> bool:
        k = int(nxt[i])
        return bool(valid[i]) and (k == -2 or (k >= 0 and nxt[k] != -1))

    pieces: list[np.ndarray] = []
    singles: list[int] = []
    i = 0
    search_from = 8
    covered_to = 0  # end of the last accepted record
    while i < len(cand):
        if cand[i] < search_from or not plausible(i):
            i += 1  # resynchronising: try the next candidate
            continue
        if cand[i] - 8 != covered_to:
            stats.skipped_bytes += max(0, int(cand[i]) - 8 - covered_to)
            stats.resyncs += 1
        while True:
            p = position[i]
            if p >= 0 and run_last[p] > p:  # a tiling stretch: take it whole
                if singles:
                    pieces.append(np.array(singles, np.int64))
                    singles.clear()
                pieces.append(same[p:run_last[p]])
                i = int(same[run_last[p]])
            singles.append(i)
            k = int(nxt[i])
            if k < 0:
                break
            i = k
        covered_to = int(end[i])
        if k == -2:
            break
        # The record after frame i is not where frame i's length says: either that record is
        # damaged or frame i's own length byte is. Search again from just after frame i's magic.
        search_from = int(cand[i]) + 1
        i += 1
    if singles:
        pieces.append(np.array(singles, np.int64))
    return pieces


def message_ids(buf: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(is MAVLink 2, message id) of the frames at ``starts`` (complete frames from walk_records)."""
    v2 = buf[starts] == _V2
    at = lambda off: buf[np.where(v2, starts + off, starts)].astype(np.int64)  # noqa: E731 — v1 frames read byte 0
    msgid = np.where(v2, at(7) | (at(8) << 8) | (at(9) << 16), buf[starts + 5].astype(np.int64))
    return v2, msgid


def read_buffer(path: str | Path) -> np.ndarray:
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise InputError(f"Cannot read tlog {path} ({exc.strerror}).") from None
    if size == 0:
        return np.zeros(0, np.uint8)
    # A plain ndarray view: fancy indexing on the memmap subclass is several times slower.
    return np.memmap(path, dtype=np.uint8, mode="r").view(np.ndarray)


# --- fast scanner ------------------------------------------------------------------------------
SCAN_TYPES = ("HEARTBEAT", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "ATTITUDE",
              "GLOBAL_POSITION_INT", "GPS_RAW_INT", "PARAM_VALUE")

_STRUCT_TO_NUMPY = {"Q": "<u8", "q": "<i8", "I": "<u4", "i": "<i4", "H": "<u2", "h": "<i2", "B": "u1",
                    "b": "i1", "f": "<f4", "d": "<f8", "c": "S1"}


@cache
def payload_dtype(msg_class: Any) -> np.dtype:
    """numpy dtype of a message's wire payload (fields in wire order, packed, little-endian)."""
    tokens = re.findall(r"(\d*)([a-zA-Z])", msg_class.unpacker.format.lstrip("<"))
    fields = []
    for name, (count, code) in zip(msg_class.ordered_fieldnames, tokens, strict=True):
        if code == "s":
            fields.append((name, f"S{count}"))
        elif count and int(count) > 1:
            fields.append((name, _STRUCT_TO_NUMPY[code], (int(count),)))
        else:
            fields.append((name, _STRUCT_TO_NUMPY[code]))
    dtype = np.dtype(fields)
    assert dtype.itemsize == msg_class.unpacker.size
    return dtype


def _crc_step(crc: np.ndarray, byte: np.ndarray) -> np.ndarray:
    """One byte of MAVLink's CRC-16/MCRF4XX (pymavlink's x25crc.accumulate), elementwise."""
    tmp = (byte ^ crc) & 0xFF
    tmp ^= (tmp << 4) & 0xFF
    return (crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)


@cache
def _crc_word_table() -> np.ndarray:
    """The CRC after two bytes, as a 65 536-entry table of crc ⊕ (b0 | b1 << 8).

    Two byte steps shift the whole 16-bit register out, so the register after them depends
    only on crc ⊕ the little-endian word: one lookup replaces two steps."""
    zero = np.uint16(0)
    return _crc_step(_crc_step(np.arange(1 << 16, dtype=np.uint16), zero), zero)


def x25_crc(rows: np.ndarray, lengths: np.ndarray, crc_extra: int) -> np.ndarray:
    """MAVLink's CRC-16/MCRF4XX of the first ``lengths[i]`` bytes of each row of ``rows``
    (N, W) uint8, then crc_extra.

    Vectorised across the frames of each length (usually one or two per message type),
    sequential over 16-bit words (≤ 133 lookups, :func:`_crc_word_table`).
    """
    table = _crc_word_table()
    out = np.empty(len(rows), np.uint16)
    seen = np.flatnonzero(np.bincount(lengths)).tolist() if len(lengths) else []
    for length in seen:
        group = slice(None) if len(seen) == 1 else np.flatnonzero(lengths == length)
        block = rows[group, :length]
        half = length // 2
        # word k of every frame in one contiguous row
        words = np.ascontiguousarray(block[:, :2 * half]).view("<u2").T.copy()
        crc = np.full(len(block), 0xFFFF, np.uint16)
        for k in range(half):
            crc = table.take(crc ^ words[k])
        if length % 2:
            crc = _crc_step(crc, block[:, -1].astype(np.uint16))
        out[group] = _crc_step(crc, np.uint16(crc_extra))
    return out


@dataclass
class TlogScan:
    """Result of :func:`scan_tlog`: per message type a dict of columns (numpy arrays).

    Every type has ``t_us`` (tlog timestamp, µs since the epoch), ``sysid``, ``compid`` and one
    column per MAVLink field (wire names; char arrays as bytes). ``counts`` are frames per
    message id over the whole log; ``bad_crc`` frames of wanted types failing their CRC
    (excluded); ``walk`` the skipped/truncated byte counts.
    """

    messages: dict[str, dict[str, np.ndarray]]
    counts: dict[int, int]
    bad_crc: dict[str, int]
    walk: WalkStats
    size_bytes: int

    @property
    def frames(self) -> int:
        return self.walk.records

    def param_values(self) -> list[tuple[int, int, str, float, int]]:
        """PARAM_VALUE rows as (t_us, sysid, name, raw float field, param_type), in log order."""
        cols = self.messages.get("PARAM_VALUE")
        if cols is None:
            return []
        names = [raw.split(b"\0", 1)[0].decode("ascii", "replace") for raw in cols["param_id"].tolist()]
        return list(zip(cols["t_us"].tolist(), cols["sysid"].tolist(), names, cols["param_value"].tolist(),
                        cols["param_type"].tolist(), strict=True))


def decode_frames(buf: np.ndarray, windows: np.ndarray, starts: np.ndarray, msg_class: Any,
                  base: int = 0) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Bulk-decode frames of one message type: (CRC-good mask, columns of the good frames).

    ``starts`` are frame offsets in ``buf`` (complete frames of ``msg_class``'s id, from
    :func:`walk_records`); ``windows`` a sliding-window view of ``buf`` padded by ``_MAX_FRAME``
    bytes, and ``base`` the file offset of ``buf[0]``. Checks each frame's CRC (with the id's
    crc_extra), pads short payloads with zeros and cuts long ones as pymavlink's parser does
    (MAVLink 2 trims trailing zeros), then views the payloads as a packed numpy record.
    Columns: ``t_us`` (tlog µs), ``sysid``, ``compid``, ``offset`` (file offset of the frame)
    and the message's fields.
    """
    dtype = payload_dtype(msg_class)
    size = dtype.itemsize
    v2 = buf[starts] == _V2
    h = np.where(v2, 10, 6)
    p = buf[starts + 1].astype(np.int64)
    end = h + p  # the CRC's offset in the frame
    # every record whole in one gather: 8 timestamp bytes, header, payload, CRC
    width = 8 + max(int(end.max()) + 2 if len(end) else 0, 10 + size)
    rec = windows[starts - 8, :width]
    uniform = len(end) > 0 and bool(v2.all()) and end.min() == end.max()  # the usual case: one frame layout
    if uniform:
        stored = rec[:, 8 + end[0]].astype(np.uint16) | (rec[:, 9 + end[0]].astype(np.uint16) << 8)
    else:
        row = np.arange(len(rec))
        stored = rec[row, 8 + end].astype(np.uint16) | (rec[row, 9 + end].astype(np.uint16) << 8)
    # CRC over bytes 1 … header+payload−1 of the frame, then crc_extra
    good = x25_crc(rec[:, 9:], end - 1, msg_class.crc_extra) == stored
    if not good.all():
        rec, starts, v2, p = rec[good], starts[good], v2[good], p[good]
    all_v2 = uniform or bool(v2.all())
    if all_v2:
        payload = rec[:, 18:18 + size].copy()
    else:  # MAVLink 1 and 2 headers differ in length
        payload = np.where(v2[:, None], rec[:, 18:18 + size], rec[:, 14:14 + size])
    if not uniform or p[:1].sum() < size:
        for short in np.flatnonzero(np.bincount(p[p < size]) if (p < size).any() else []).tolist():
            payload[p == short, short:] = 0  # MAVLink 2 trimmed trailing zeros: put them back
    records = payload.view(dtype).reshape(-1)
    cols = {"t_us": rec[:, :8].copy().view(">u8").reshape(-1).astype(np.uint64),
            "sysid": rec[:, 13] if all_v2 else np.where(v2, rec[:, 13], rec[:, 11]),
            "compid": rec[:, 14] if all_v2 else np.where(v2, rec[:, 14], rec[:, 12]),
            "offset": starts + base}
    for field in dtype.names:
        cols[field] = records[field]  # views of the payload copy: no second copy
    return good, cols


def padded_windows(buf: np.ndarray) -> np.ndarray:
    """A sliding-window view (one row per byte offset) over a padded copy of ``buf``, so the
    windows of the last frames stay inside the array (see :func:`decode_frames`)."""
    padded = np.zeros(len(buf) + _MAX_FRAME + 8, np.uint8)
    padded[:len(buf)] = buf
    return np.lib.stride_tricks.sliding_window_view(padded, _MAX_FRAME)



@dataclass
class RecordWindow:
    """One stretch of a tlog from :func:`walk_windows`: its bytes and the records in it."""

    buf: np.ndarray  # the bytes of the stretch (a view of the file)
    base: int  # file offset of buf[0]
    starts: np.ndarray  # frame offsets within buf
    lengths: np.ndarray
    msgid: np.ndarray
    sysid: np.ndarray
    file: np.ndarray | None = None  # the whole buffer buf is a view of

    def frame_view(self) -> np.ndarray:
        """A sliding-window view for :func:`decode_frames` over the stretch: over the file's own
        bytes where a whole frame fits after the stretch, else over a padded copy (the end)."""
        stop = self.base + len(self.buf) + _MAX_FRAME + 8
        if self.file is not None and stop <= len(self.file):
            return np.lib.stride_tricks.sliding_window_view(self.file[self.base:stop], _MAX_FRAME)
        return padded_windows(self.buf)

    @property
    def end(self) -> int:
        """File offset just after the stretch's last complete record."""
        return self.base + (int(self.starts[-1] + self.lengths[-1]) if len(self.starts) else 0)


def walk_windows(buf: np.ndarray, stats: WalkStats, window_bytes: int = 1 << 22) -> Iterable[RecordWindow]:
    """:func:`walk_records` over consecutive stretches of ``buf``, so memory stays bounded.

    Each stretch starts where the previous one's last complete record ended (a record cut by
    the stretch's end is read again, whole, in the next one). ``stats`` accumulates what the
    walks skipped, as for the whole file.
    """
    n = len(buf)
    pos = 0
    while pos < n:
        end = min(n, pos + window_bytes)
        part = buf[pos:end]
        starts, lengths, walk = walk_records(part)
        last = end == n
        if not last and not len(starts):  # a stretch of garbage: move on, keeping a frame's overlap
            step = max(1, len(part) - _MAX_FRAME - 8)
            stats.skipped_bytes += step
            stats.resyncs += 1
            pos += step
            continue
        covered = int(starts[-1] + lengths[-1]) if len(starts) else len(part)
        stats.records += len(starts)
        stats.resyncs += walk.resyncs
        if last:
            stats.skipped_bytes += walk.skipped_bytes
            stats.truncated_bytes += walk.truncated_bytes
        else:  # the tail after the last whole record is read again next time
            stats.skipped_bytes += walk.skipped_bytes - (0 if walk.truncated_bytes else len(part) - covered)
        v2, msgid = message_ids(part, starts)
        sysid = part[starts + np.where(v2, 5, 3)] if len(starts) else np.zeros(0, np.uint8)
        yield RecordWindow(part, pos, starts, lengths, msgid, sysid, buf)
        if last:
            return
        pos += covered



def msg_id(name: str) -> int:
    """The MAVLink message id of ``name`` (``"RAW_IMU"`` → 27)."""
    return int(getattr(mavlink2, f"MAVLINK_MSG_ID_{name}"))


def msg_class(name: str) -> Any:
    """pymavlink's message class of ``name``."""
    return mavlink2.mavlink_map[msg_id(name)]


class Frames:
    """The records of one stretch of the file, and decoding of the ones asked for."""

    def __init__(self, window: RecordWindow) -> None:
        self.window = window
        self._padded = window.frame_view() if len(window.starts) else padded_windows(window.buf[:0])
        self._parser = mavlink2.MAVLink(None)

    def bulk(self, name: str, sysid: int | None, tail: int | None = None) -> tuple[dict[str, np.ndarray], int]:
        """Columns of the CRC-good ``name`` frames (of system ``sysid``; the last ``tail`` of
        them only, if given), and how many were bad."""
        w = self.window
        sel = w.msgid == msg_id(name)
        if sysid is not None:
            sel &= w.sysid == sysid
        starts = w.starts[sel] if tail is None else w.starts[np.flatnonzero(sel)[-tail:]]
        good, cols = decode_frames(w.buf, self._padded, starts, msg_class(name), base=w.base)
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


def bulk_columns(windows: Iterable[RecordWindow], types: tuple[str, ...]
                 ) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, int]]:
    """Every CRC-good frame of each of ``types`` (any system) over the stretches, as columns
    (``t_us``, ``sysid``, ``compid``, ``offset`` and the message's fields) in file order, and the
    frames per type that failed their CRC. Decoded stretch by stretch: the walk's memory stays
    bounded, only the columns asked for grow."""
    parts: dict[str, list[dict[str, np.ndarray]]] = {name: [] for name in types}
    bad_crc = dict.fromkeys(types, 0)
    for window in windows:
        frames = Frames(window)
        for name in types:
            cols, bad = frames.bulk(name, None)
            bad_crc[name] += bad
            if len(cols["offset"]):
                parts[name].append(cols)
    return {name: {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]} if chunks else {}
            for name, chunks in parts.items()}, bad_crc


def scan_tlog(path: str | Path, types: tuple[str, ...] = SCAN_TYPES) -> TlogScan:
    """Pull the ``types`` messages out of a tlog without decoding anything else
    (:func:`bulk_columns` over :func:`walk_windows`). Corrupt and truncated bytes are skipped and
    counted, never raised. A type absent from the log has empty columns."""
    buf = read_buffer(path)
    walk = WalkStats()
    counts: dict[int, int] = {}

    def counted(windows: Iterable[RecordWindow]) -> Iterable[RecordWindow]:
        for window in windows:
            ids, n = np.unique(window.msgid, return_counts=True)
            for i, k in zip(ids.tolist(), n.tolist(), strict=True):
                counts[i] = counts.get(i, 0) + k
            yield window

    messages, bad_crc = bulk_columns(counted(walk_windows(buf, walk)), types)
    for name in types:
        cols = messages[name]
        if not cols:  # no frame of this type: empty columns of the message's fields
            _, cols = decode_frames(buf, padded_windows(buf[:0]), np.zeros(0, np.int64), msg_class(name))
        cols.pop("offset", None)
        messages[name] = cols
    return TlogScan(messages, dict(sorted(counts.items())), bad_crc, walk, len(buf))
