"""Find the logs under the paths given and name each by its content hash.

A log is a file whose first bytes say tlog (a MAVLink frame 8 bytes in) or DataFlash (its row
header), whatever its name (``.tlog``, ``.BIN``, ``.log``, ``.tlog.1``…): the same rule replay
uses (:func:`gcs_magcal.logs.recording.detect_kind`), applied to the first 16 bytes only.
The hash is BLAKE2b-128 of the whole content, so a copy or a renamed file is the same log.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable, Iterator
from pathlib import Path

from gcs_magcal.errors import InputError

_DATAFLASH_MAGIC = b"\xa3\x95\x80"
_CHUNK = 1 << 20


def looks_like_log(path: Path) -> bool:
    """The file's first bytes: a DataFlash header, or a tlog record (8-byte stamp, then a
    MAVLink 1 / 2 magic byte)."""
    try:
        with open(path, "rb") as f:
            head = f.read(16)
    except OSError:
        return False
    return head.startswith(_DATAFLASH_MAGIC) or (len(head) >= 9 and head[8:9] in (b"\xfd", b"\xfe"))


def discover(paths: Iterable[str | Path]) -> Iterator[Path]:
    """Every log under ``paths`` (files as given, folders walked recursively, sorted), each once.

    A path given by name that does not exist is an error; a file that is not a log inside a
    folder is passed over (archives hold parameter files, notes, images)."""
    seen: set[Path] = set()
    for given in paths:
        path = Path(given)
        if not path.exists():
            raise InputError(f"{path} does not exist", hint="give folders or files of tlogs / DataFlash logs")
        if path.is_file():
            candidates: Iterable[Path] = [path]
        else:
            candidates = sorted(Path(root) / name for root, _, names in os.walk(path) for name in names)
        for candidate in candidates:
            real = candidate.resolve()
            if real in seen or not candidate.is_file():
                continue
            if candidate.stat().st_size == 0 or not (path.is_file() or looks_like_log(candidate)):
                continue
            seen.add(real)
            yield candidate


def content_hash(path: Path) -> str:
    """BLAKE2b-128 of the file's bytes, hex."""
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        while chunk := f.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()
