"""Telemetry logs: write (:class:`TlogWriter`), replay as a link (:class:`TlogLink`), scan fast.

Format (MAVProxy/Mission Planner "tlog"): records of an 8-byte **big-endian** timestamp in µs
since the Unix epoch followed by one raw MAVLink frame (v1 0xFE or v2 0xFD, signed or not).
"""

from __future__ import annotations

import struct
import threading
import time
from pathlib import Path
from typing import BinaryIO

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
