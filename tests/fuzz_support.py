"""Damaged recordings for the fuzz test and benchmark: seeded mutations and outcome classes.

A case is ``SOURCE:MUTATION:SEED``. SOURCE names a recording, ``recordings/<file>`` (this
repository) or ``datasets/<path>`` (``../shared/datasets``), optionally cut to a window of bytes
first with ``@START+LENGTH``. The mutation (truncation, bit flips, random bursts, inserted
garbage, zeroed blocks, spliced and duplicated stretches, extreme values in intact records; for
CSVs also damaged cells) is drawn from ``random.Random("MUTATION:SEED")``, so a case names the
same damaged bytes on every machine.

Each case runs through the real entry point, ``gcs_magcal.cli.main``: ``replay FILE --json`` for
tlogs and DataFlash logs, ``fit FILE --json`` for CSVs. Its outcome is one of

* ``report``: one JSON document on stdout (exit 0, or 1 when the gate refused), and on stderr
  nothing but the tool's own notices (``warning: …``, ``note: …``, "FILE: N damaged stretches
  skipped");
* ``error``: nothing on stdout, on stderr one ``error: …`` message (and at most one ``  try: …``;
  both may be wrapped onto indented lines), and a non-zero exit code of
  :class:`gcs_magcal.errors.ExitCode`;
* ``crash``: an exception escaped ``main`` (a traceback for the user);
* ``hang``: the case did not finish in time;
* ``unclear``: it finished, but neither as a report nor as one clear error (stray output, an
  undocumented exit code, a report that is not JSON …).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import random
import re
import signal
import struct
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATASETS = ROOT.parent / "shared" / "datasets"

#: extra ``fit`` options per CSV (gauss files need ``--scale 100`` to be µT)
FIT_OPTIONS: dict[str, tuple[str, ...]] = {
    "ck-explorer-acc-mag.csv": ("--scale", "100"),
    "sunsided-hmc5883l-full-sphere.csv": ("--scale", "100"),
    "sunsided-hmc5883l-unmoved.csv": ("--scale", "100"),
    "hmc5883l-full-sphere-slice.csv": ("--scale", "100"),
    "bazhin-mag-out.txt": (),
}
TEXT_SUFFIXES = (".csv", ".txt")
VERDICTS = ("report", "error", "crash", "hang", "unclear")
#: the tool's own notices, which may stand beside a report or before an error on stderr
TOOL_NOTICES = (re.compile(r"^(warning|note): "), re.compile(r"^\S.*: \d+ damaged stretch(es)? skipped$"))


# ---------------------------------------------------------------------------------------------
# Sources


@dataclass(frozen=True)
class Source:
    """A recording to damage: its name in a case, the file, an optional byte window."""

    name: str
    path: Path
    window: tuple[int, int] | None = None  # (start, length) cut before the mutation

    @property
    def is_text(self) -> bool:
        return self.path.suffix.lower() in TEXT_SUFFIXES

    def argv(self, damaged: Path) -> list[str]:
        """The command line a user would type for this kind of file."""
        if self.is_text:
            return ["fit", str(damaged), "--json", *FIT_OPTIONS.get(self.path.name, ())]
        return ["replay", str(damaged), "--json"]

    def data(self) -> bytes:
        data = self.path.read_bytes()
        if self.window is not None:
            start, length = self.window
            data = data[start:start + length]
        return data


def source(name: str) -> Source:
    """The source a case names: ``recordings/F``, ``datasets/P``, either with ``@START+LENGTH``."""
    base, _, window = name.partition("@")
    top, _, rest = base.partition("/")
    roots = {"recordings": ROOT / "recordings", "datasets": SHARED_DATASETS}
    if top not in roots or not rest:
        raise ValueError(f"a source is recordings/FILE or datasets/PATH, not {name!r}")
    cut = None
    if window:
        start, _, length = window.partition("+")
        cut = (int(start), int(length))
    return Source(name, roots[top] / rest, cut)


def recording_sources(folder: Path, prefix: str) -> list[Source]:
    """Every recording (tlog, DataFlash, CSV) under ``folder``, named ``prefix/relative path``."""
    wanted = (".tlog", ".bin", *TEXT_SUFFIXES)
    out = []
    for path in sorted(folder.rglob("*")):
        if path.suffix.lower() not in wanted or "LICENSE" in path.name:
            continue
        if path.suffix.lower() == ".txt" and path.name not in FIT_OPTIONS:
            continue
        out.append(Source(f"{prefix}/{path.relative_to(folder)}", path))
    return out


# ---------------------------------------------------------------------------------------------
# Mutations: each takes the bytes and a seeded RNG and returns the damaged bytes


def _log_length(rng: random.Random, most: int) -> int:
    """A length from 1 to ``most``, log-uniform: short and long damage alike."""
    return max(1, int(2 ** rng.uniform(0, max(0.0, math.log2(most)))))


def _spot(rng: random.Random, data: bytes | bytearray) -> int:
    return rng.randrange(len(data)) if data else 0


def truncate(data: bytes, rng: random.Random) -> bytes:
    """Cut the file: anywhere, or (one case in four) within its first 256 bytes (headers)."""
    if rng.random() < 0.25:
        return data[:rng.randrange(min(len(data), 256) + 1)]
    return data[:rng.randrange(len(data) + 1)]


def bitflip(data: bytes, rng: random.Random) -> bytes:
    out = bytearray(data)
    for _ in range(_log_length(rng, 128)):
        if out:
            out[_spot(rng, out)] ^= 1 << rng.randrange(8)
    return bytes(out)


def burst(data: bytes, rng: random.Random) -> bytes:
    """Overwrite 1–3 stretches with random bytes (a noisy radio link)."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        at, n = _spot(rng, out), _log_length(rng, 4096)
        out[at:at + n] = rng.randbytes(len(out[at:at + n]))
    return bytes(out)


#: plausible starts of records, so inserted garbage looks like frames to the readers
_RECORD_STARTS = (b"", b"\xfd", b"\xfe", b"\xa3\x95", b"\xa3\x95\x80", b"\xfd\xff\x00\x00")


def insert(data: bytes, rng: random.Random) -> bytes:
    """Insert 1–3 runs of garbage, often starting like a MAVLink frame or a DataFlash record."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        junk = rng.choice(_RECORD_STARTS) + rng.randbytes(_log_length(rng, 4096))
        at = _spot(rng, out)
        out[at:at] = junk
    return bytes(out)


def zero(data: bytes, rng: random.Random) -> bytes:
    """Zero 1–3 blocks (a lost flash page, a sparse file)."""
    out = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        at, n = _spot(rng, out), _log_length(rng, 65536)
        out[at:at + n] = bytes(len(out[at:at + n]))
    return bytes(out)


def splice(data: bytes, rng: random.Random) -> bytes:
    """Replace a stretch with another stretch of the same file (or nothing): a bad join."""
    at, cut = _spot(rng, data), _log_length(rng, 65536)
    frm = _spot(rng, data)
    piece = b"" if rng.random() < 0.25 else data[frm:frm + _log_length(rng, 65536)]
    return data[:at] + piece + data[at + cut:]


def duplicate(data: bytes, rng: random.Random) -> bytes:
    """Repeat a stretch 1–4 more times in place (a logger that wrote a buffer twice)."""
    at, n = _spot(rng, data), _log_length(rng, 65536)
    piece = data[at:at + n]
    return data[:at] + piece * (1 + rng.randint(1, 4)) + data[at + len(piece):]


_BAD_CELLS = ("nan", "NaN", "inf", "-inf", "1e309", "-1e309", "", "x", "0x1f", "1,2", "1;2", "\t", '"', "1e-400")
_NUMBER = re.compile(rb"-?\d+(\.\d+)?([eE][-+]?\d+)?")


def cells(data: bytes, rng: random.Random) -> bytes:
    """CSV only: replace 1–64 numbers with NaN, infinities, overflow, junk or delimiters."""
    spots = [m.span() for m in _NUMBER.finditer(data)]
    if not spots:
        return data
    out, last = [], 0
    for start, end in sorted(rng.sample(spots, min(len(spots), _log_length(rng, 64)))):
        out += [data[last:start], rng.choice(_BAD_CELLS).encode()]
        last = end
    return b"".join([*out, data[last:]])


#: extreme values a damaged (or odd) autopilot could put in a field that still passes the CRC
_FLOATS = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 0.0, 1e-30, -1.0, 1e6)
_NAMES = (b"", b"COMPASS_OFS_X", b"COMPASS_DIA2_Y", b"COMPASS_DEV_ID", b"COMPASS_SCALE3", b"CAL_MAG0_XOFF",
          b"CAL_MAG1_ID", b"COMPASS_ORIENT", b"\xff\xfe\x00junk", b"x" * 16)


def _int_extremes(ftype: str) -> tuple[int, ...]:
    bits = int(re.sub(r"\D", "", ftype) or 8)
    if ftype.startswith("u"):
        return 0, 1, (1 << bits) - 1, (1 << (bits - 1))
    return 0, -1, -(1 << (bits - 1)), (1 << (bits - 1)) - 1


def _tlog_records(data: bytes) -> list[tuple[int, int]]:
    """(start, length) of the leading undamaged records: 8 timestamp bytes, then one frame."""
    out, p, n = [], 0, len(data)
    while p + 16 <= n:
        magic = data[p + 8]
        if magic == 0xFD:
            length = 8 + 10 + data[p + 9] + 2 + (13 if data[p + 10] & 1 else 0)
        elif magic == 0xFE:
            length = 8 + 6 + data[p + 9] + 2
        else:
            break
        if p + length > n:
            break
        out.append((p, length))
        p += length
    return out


def _tlog_values(data: bytes, rng: random.Random) -> bytes:
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    mav = mavlink2.MAVLink(None)
    frames = [(p, n) for p, n in _tlog_records(data) if data[p + 8] == 0xFD and not data[p + 10] & 1]
    changed: dict[int, tuple[int, bytes]] = {}
    for _ in range(_log_length(rng, 32) if frames else 0):
        start, length = rng.choice(frames)
        stamp = data[start:start + 8]
        if rng.random() < 0.2:  # the recorder's clock: zero, far future, or back in time
            back = int.from_bytes(stamp, "big") - rng.randrange(1, 10**10)
            stamp = rng.choice((0, 2**63, max(0, back))).to_bytes(8, "big")
            changed[start] = (length, stamp + data[start + 8:start + length])
            continue
        try:
            msg = mav.decode(bytearray(data[start + 8:start + length]))
        except Exception:  # a frame pymavlink cannot decode is left as it is
            continue
        arrays = dict(zip(msg.ordered_fieldnames, msg.array_lengths, strict=True))
        fields = [(f, t) for f, t in zip(msg.fieldnames, msg.fieldtypes, strict=True)
                  if not arrays.get(f) or t == "char"]
        if not fields:
            continue
        name, ftype = rng.choice(fields)
        if ftype == "char":
            value = rng.choice(_NAMES)
            setattr(msg, f"_{name}_raw", value)
        elif ftype in ("float", "double"):
            value = rng.choice(_FLOATS)
        else:
            value = rng.choice(_int_extremes(ftype))
        setattr(msg, name, value)
        mav.seq, mav.srcSystem, mav.srcComponent = msg.get_seq(), msg.get_srcSystem(), msg.get_srcComponent()
        try:
            changed[start] = (length, stamp + msg.pack(mav))
        except Exception:  # a value the packer refuses: try another
            continue
    out = bytearray(data)
    for start in sorted(changed, reverse=True):
        length, record = changed[start]
        out[start:start + length] = record
    return bytes(out)


#: DataFlash format characters → bytes (ArduPilot's AP_Logger / pymavlink DFReader)
_DF_SIZES = {"a": 64, "b": 1, "B": 1, "h": 2, "H": 2, "i": 4, "I": 4, "f": 4, "d": 8, "n": 4, "N": 16, "Z": 64,
             "c": 2, "C": 2, "e": 4, "E": 4, "L": 4, "M": 1, "q": 8, "Q": 8}
_DF_INTS = {"b": "<b", "B": "<B", "h": "<h", "H": "<H", "i": "<i", "I": "<I", "c": "<h", "C": "<H", "e": "<i",
            "E": "<I", "L": "<i", "M": "<B", "q": "<q", "Q": "<Q"}


def _dataflash_values(data: bytes, rng: random.Random) -> bytes:
    formats: dict[int, str] = {}
    for m in re.finditer(rb"\xa3\x95\x80", data):  # FMT rows: type, length, name, format, columns
        p = m.start()
        if p + 89 <= len(data):
            formats[data[p + 3]] = data[p + 9:p + 25].rstrip(b"\0").decode("ascii", "replace")
    rows = [m.start() for m in re.finditer(rb"\xa3\x95", data)
            if m.start() + 2 < len(data) and data[m.start() + 2] in formats and data[m.start() + 2] != 0x80]
    out = bytearray(data)
    for _ in range(_log_length(rng, 32) if rows else 0):
        row = rng.choice(rows)
        fmt = formats[data[row + 2]]
        if not fmt or any(c not in _DF_SIZES for c in fmt):
            continue
        k = rng.randrange(len(fmt))
        at = row + 3 + sum(_DF_SIZES[c] for c in fmt[:k])
        c = fmt[k]
        if c in "fd":
            value = struct.pack("<f" if c == "f" else "<d", rng.choice(_FLOATS))
        elif c in _DF_INTS:
            code = _DF_INTS[c]
            bits = 8 * struct.calcsize(code)
            value = struct.pack(code, rng.choice(_int_extremes(("u" if code[1].isupper() else "") + f"int{bits}")))
        else:
            value = rng.choice(_NAMES).ljust(_DF_SIZES[c], b"\0")[:_DF_SIZES[c]]
        out[at:at + len(value)] = value[:max(0, len(out) - at)]
    return bytes(out[:len(data)])


def values(data: bytes, rng: random.Random) -> bytes:
    """Extreme values in 1–32 fields of intact records (NaN, ±inf, huge, integer limits, odd
    parameter names; for tlogs also the recorder's clock), re-packed with a valid CRC so the
    readers pass them on: the session, firmware mapping, fit and report meet them."""
    return _dataflash_values(data, rng) if data.startswith(b"\xa3\x95") else _tlog_values(data, rng)


MUTATIONS: dict[str, Callable[[bytes, random.Random], bytes]] = {
    "truncate": truncate, "bitflip": bitflip, "burst": burst, "insert": insert,
    "zero": zero, "splice": splice, "duplicate": duplicate, "values": values,
}
_BYTE_MUTATIONS = {k: v for k, v in MUTATIONS.items() if k != "values"}
TEXT_MUTATIONS: dict[str, Callable[[bytes, random.Random], bytes]] = {**_BYTE_MUTATIONS, "cells": cells}


def damaged(src: Source, mutation: str, seed: int) -> bytes:
    table = TEXT_MUTATIONS if src.is_text else MUTATIONS
    if mutation not in table:
        raise ValueError(f"unknown mutation {mutation!r} for {src.name} (one of {', '.join(table)})")
    return table[mutation](src.data(), random.Random(f"{mutation}:{seed}"))


def parse_case(case: str) -> tuple[Source, str, int]:
    name, mutation, seed = case.rsplit(":", 2)
    return source(name), mutation, int(seed)


def cases(sources: list[Source], n: int, seed: int = 0, text_share: float = 0.1) -> list[str]:
    """``n`` cases, round-robin over sources and mutations; ``text_share`` of them on CSVs."""
    binary = [s for s in sources if not s.is_text]
    text = [s for s in sources if s.is_text]
    rng = random.Random(f"cases:{seed}")
    out = []
    for i in range(n):
        use_text = bool(text) and (not binary or rng.random() < text_share)
        pool, table = (text, TEXT_MUTATIONS) if use_text else (binary, MUTATIONS)
        src = pool[rng.randrange(len(pool))]
        out.append(f"{src.name}:{rng.choice(list(table))}:{seed * 1_000_000 + i}")
    return out


# ---------------------------------------------------------------------------------------------
# Running a case and judging the outcome


@dataclass
class Outcome:
    case: str
    verdict: str  # one of VERDICTS
    exit_code: int | None
    detail: str  # the error's first line, the exception's last line, or what was unclear
    where: str = ""  # crash: innermost gcs_magcal frame "path:line in function"
    seconds: float = 0.0  # wall clock
    traceback: str = ""
    output: str = ""  # unclear: the start of what reached stderr
    report: dict | None = None  # report: the JSON document
    cpu_seconds: float = 0.0  # this process's CPU time during the case

    def to_dict(self) -> dict:
        return dict(self.__dict__)


class CaseTimeout(BaseException):
    """Raised in the case by the watchdog alarm (a BaseException, so no ``except Exception`` eats it)."""


def judge(exit_code: int, stdout: str, stderr: str) -> tuple[str, str]:
    """(verdict, detail) of a finished case from its exit code and output."""
    from gcs_magcal.errors import ExitCode

    documented = {int(c) for c in ExitCode}
    lines, notice = [], False
    for ln in stderr.splitlines():  # drop the tool's notices, with their indented continuation lines
        if any(p.match(ln) for p in TOOL_NOTICES):
            notice = True
        elif not (notice and ln[:1].isspace()) and ln.strip():
            notice = False
            lines.append(ln)
    if exit_code not in documented:
        return "unclear", f"exit code {exit_code} is not one of gcs_magcal.errors.ExitCode"
    if stdout.strip():
        try:
            doc = json.loads(stdout)
        except ValueError:
            return "unclear", f"stdout is not one JSON document: {_first_line(stdout)!r}"
        if not isinstance(doc, dict):
            return "unclear", "stdout holds JSON but not a report object"
        if lines:
            return "unclear", f"a report, but also on stderr: {lines[0][:160]!r}"
        if exit_code not in (ExitCode.OK, ExitCode.REFUSED):
            return "unclear", f"a report with exit code {exit_code}"
        return "report", f"exit {exit_code}"
    if exit_code == ExitCode.OK:
        return "unclear", "exit 0 without a report"
    # the message may be wrapped to the terminal's width: continuation lines are indented
    if (lines and lines[0].startswith("error: ") and all(ln[:1].isspace() for ln in lines[1:])
            and sum(ln.lstrip().startswith("try: ") for ln in lines) <= 1):
        message = []
        for ln in lines:
            if ln.lstrip().startswith("try: "):
                break
            message.append(ln.strip())
        return "error", " ".join(message)[len("error: "):]
    if not lines:
        return "unclear", f"exit {exit_code} with no message"
    return "unclear", f"{len(lines)} lines on stderr, first {lines[0][:160]!r}"


def _first_line(text: str) -> str:
    return next((ln for ln in text.splitlines() if ln.strip()), "")[:160]


def _crash_site(err: BaseException) -> str:
    """The innermost frame in gcs_magcal (else the innermost at all): where the fix belongs."""
    frames = traceback.extract_tb(err.__traceback__)
    ours = [f for f in frames if "/gcs_magcal/" in f.filename] or frames
    if not ours:
        return "?"
    f = ours[-1]
    path = f.filename.split("/gcs_magcal/", 1)[-1]
    path = f"gcs_magcal/{path}" if "/gcs_magcal/" in f.filename else f.filename
    return f"{path}:{f.lineno} in {f.name}"


@contextlib.contextmanager
def _captured_fds():
    """Catch what C code writes straight to file descriptors 1 and 2 (pymavlink's DataFlash
    indexer prints "bad header" lines that way): the user would see it on the terminal."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = (os.dup(1), os.dup(2))
    got: list[str] = []
    with tempfile.TemporaryFile() as sink:
        os.dup2(sink.fileno(), 1)
        os.dup2(sink.fileno(), 2)
        try:
            yield got
        finally:
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])
            sink.seek(0)
            got.append(sink.read().decode("utf-8", "replace"))


def run_case(case: str, workdir: Path, timeout_s: float | None = 20.0) -> Outcome:
    """Damage, write and run one case in this process (stdout/stderr captured, at the Python
    level and at the file-descriptor level; what reaches the descriptors counts as stderr).

    ``timeout_s`` arms SIGALRM (main thread only): a case still running then is a hang. A hang
    inside C code that never returns to the interpreter needs an outside watchdog (the
    benchmark's worker pool has one).
    """
    src, mutation, seed = parse_case(case)
    path = workdir / f"fuzz{src.path.suffix}"
    path.write_bytes(damaged(src, mutation, seed))
    return run_argv(src.argv(path), case, timeout_s, shown_as={str(path): "FILE"})


def run_argv(argv: list[str], label: str, timeout_s: float | None = 20.0,
             shown_as: dict[str, str] | None = None) -> Outcome:
    """Run ``gcs_magcal.cli.main(argv)`` in this process and judge the outcome (see the module)."""
    from gcs_magcal.cli import main

    out, err = io.StringIO(), io.StringIO()
    start, cpu_start = time.perf_counter(), time.process_time()
    code: int | None = None
    crash: BaseException | None = None
    hang = False
    raw: list[str] = []

    def alarm(signum, frame):
        raise CaseTimeout

    previous = signal.signal(signal.SIGALRM, alarm) if timeout_s else None
    try:
        if timeout_s:
            signal.setitimer(signal.ITIMER_REAL, timeout_s)
        with _captured_fds() as raw, contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(argv)
    except CaseTimeout:
        hang = True
    except SystemExit as exc:  # argparse, or a sys.exit deep inside: the exit code counts
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException as exc:  # anything else is a traceback for the user
        crash = exc
    finally:
        if timeout_s:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, previous)
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    if hang:
        return Outcome(label, "hang", None, f"still running after {timeout_s:.0f} s", seconds=seconds)
    if crash is not None:
        last = traceback.format_exception_only(type(crash), crash)[-1].strip()
        return Outcome(label, "crash", None, last[:300], _crash_site(crash), seconds,
                       "".join(traceback.format_exception(crash)))
    stderr = err.getvalue() + "".join(raw)
    verdict, detail = judge(int(code), out.getvalue(), stderr)
    shown = stderr[:2000] if verdict == "unclear" else ""
    for name, shown_name in (shown_as or {}).items():
        detail = detail.replace(name, shown_name)
    report = json.loads(out.getvalue()) if verdict == "report" else None
    return Outcome(label, verdict, int(code), detail, seconds=seconds, output=shown, report=report, cpu_seconds=cpu)


def reproducer(case: str) -> str:
    return f"python benchmarks/fuzz_replay.py --case {case}"
