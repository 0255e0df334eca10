"""Robustness: thousands of damaged recordings through ``gcs-magcal replay`` / ``fit``.

Run: python benchmarks/fuzz_replay.py [--cases 10000] [--workers 2] [--seed 0] [--only recordings]
                                      [--checkpoint FILE]
     python benchmarks/fuzz_replay.py --case SOURCE:MUTATION:SEED      (reproduce one case)

With ``--checkpoint FILE`` every outcome is appended to FILE (one JSON line) as it comes, and a
run given the same FILE again skips the cases already in it and goes on: a stopped run (Ctrl-C,
``kill``, the end of the day) is resumed by repeating its command. The results then count every
case in the checkpoint.

Every recording in ``recordings/`` (tlogs, DataFlash .bins, the CSV) and in ``../shared/datasets/``
(tlogs and .bins; the CSVs through ``fit``, a tenth of the cases) is damaged by a seeded
mutation (see ``tests/fuzz_support.py``: truncation, bit flips, random bursts, inserted garbage,
zeroed blocks, spliced and duplicated stretches, extreme values re-packed into intact records,
damaged CSV cells) and run through the real entry point, ``gcs_magcal.cli.main([...,"--json"])``,
in a pool of worker processes. Each worker
runs its cases in-process (no interpreter start per case), with stdout and stderr captured both
at the Python level and on the file descriptors.

A case is a **hang** when it has used more than ``--timeout`` (20) s of CPU, or ``--wall-timeout``
(300) s of wall-clock time (a blocked read uses no CPU; a shared machine stretches wall time). The
watchdog is the parent process: it kills the worker and starts a new one, so a hang inside C
code is caught too. A worker that dies (a segfault, the memory limit) is a **crash**.

Targets (issue 10): 0 crashes, 0 hangs, every case a report or one clear error. Results go to
``benchmarks/results/fuzz_replay.md`` (``--out`` to write elsewhere).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import selectors
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from _machine import header  # noqa: E402
from fuzz_support import (  # noqa: E402
    ROOT,
    SHARED_DATASETS,
    VERDICTS,
    Outcome,
    cases,
    damaged,
    parse_case,
    recording_sources,
    reproducer,
    run_case,
)

RESULTS = HERE / "results" / "fuzz_replay.md"
MEMORY_LIMIT_BYTES = 4 << 30  # per worker: a case that wants more is a crash (unbounded memory)
#: the readers (a crash there is a reader's fix); a crash elsewhere is fixed where it is
READER_MODULES = ("gcs_magcal/replay.py", "gcs_magcal/logs/", "gcs_magcal/link/tlog.py")


# ---------------------------------------------------------------------------------------------
# Worker process: cases in, outcomes out


def worker_main() -> None:
    """Read one case per line on stdin, answer one JSON outcome per line (on a private copy of
    stdout: the case's own output is captured on file descriptors 1 and 2)."""
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT_BYTES, MEMORY_LIMIT_BYTES))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the parent, which ends the workers
    reply = os.fdopen(os.dup(1), "w", buffering=1)
    workdir = Path(tempfile.mkdtemp(prefix="fuzz_worker_"))
    reply.write("ready\n")
    for line in sys.stdin:
        case = line.strip()
        if not case:
            continue
        try:
            outcome = run_case(case, workdir, timeout_s=None)
        except MemoryError:
            outcome = Outcome(case, "crash", None, "MemoryError (over the worker's memory limit)", "?")
        outcome.traceback = outcome.traceback[-4000:]
        outcome.output, outcome.report = outcome.output[:500], None
        reply.write(json.dumps(outcome.to_dict()) + "\n")


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, from /proc (Linux)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


class Worker:
    def __init__(self, env: dict[str, str]) -> None:
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker"], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, env=env, text=True, bufsize=1)
        assert self.proc.stdout.readline().strip() == "ready"
        self.case: str | None = None
        self.wall0 = self.cpu0 = 0.0

    def start(self, case: str) -> None:
        self.case, self.wall0, self.cpu0 = case, time.perf_counter(), _cpu_seconds(self.proc.pid)
        self.proc.stdin.write(case + "\n")
        self.proc.stdin.flush()

    def used(self) -> tuple[float, float]:
        return time.perf_counter() - self.wall0, _cpu_seconds(self.proc.pid) - self.cpu0

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()


def load_checkpoint(path: Path, wanted: list[str]) -> list[Outcome]:
    """The outcomes already in a checkpoint, of the cases in ``wanted`` (a line cut by a kill is
    dropped: its case runs again)."""
    if not path.is_file():
        return []
    todo, out = set(wanted), {}
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            outcome = Outcome(**json.loads(line))
        except (ValueError, TypeError):
            continue
        if outcome.case in todo:
            out[outcome.case] = outcome
    return list(out.values())


def run_pool(all_cases: list[str], workers: int, timeout_s: float, wall_timeout_s: float,
             progress: bool = True, jsonl: Path | None = None) -> list[Outcome]:
    """Run the cases in ``workers`` processes; each outcome is also appended to ``jsonl`` at once."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", CI="1")
    home = tempfile.mkdtemp(prefix="fuzz_home_")
    env.update(GCS_MAGCAL_SESSIONS_DIR=f"{home}/sessions", GCS_MAGCAL_BACKUP_DIR=f"{home}/backups")
    pending = list(reversed(all_cases))
    pool = [Worker(env) for _ in range(min(workers, len(all_cases)))]
    sel = selectors.DefaultSelector()
    for w in pool:
        sel.register(w.proc.stdout, selectors.EVENT_READ, w)
    done: list[Outcome] = []
    t0 = time.perf_counter()
    shown = 0
    stop: list[int] = []

    def stop_soon(signum, frame) -> None:  # Ctrl-C / kill: keep what is done, write the results
        stop.append(signum)

    previous = {sig: signal.signal(sig, stop_soon) for sig in (signal.SIGINT, signal.SIGTERM)}
    sink = jsonl.open("a", encoding="utf-8") if jsonl else None

    def finish(outcome: Outcome) -> None:
        done.append(outcome)
        if sink:
            sink.write(json.dumps(outcome.to_dict()) + "\n")
            sink.flush()

    def replace(w: Worker) -> None:
        sel.unregister(w.proc.stdout)
        w.stop()
        fresh = Worker(env)
        pool[pool.index(w)] = fresh
        sel.register(fresh.proc.stdout, selectors.EVENT_READ, fresh)

    try:
        while (pending or any(w.case for w in pool)) and not stop:
            for w in pool:
                if w.case is None and pending:
                    w.start(pending.pop())
            for key, _ in sel.select(timeout=0.5):
                w = key.data
                line = w.proc.stdout.readline()
                if not line:  # the worker died under its case
                    wall, _ = w.used()
                    code = w.proc.wait()
                    finish(Outcome(w.case, "crash", None, f"worker died (exit status {code})", "?", wall))
                    w.case = None
                    replace(w)
                    continue
                w.case = None
                finish(Outcome(**json.loads(line)))
            for w in list(pool):
                if w.case is None:
                    continue
                wall, cpu = w.used()
                if cpu > timeout_s or wall > wall_timeout_s:
                    finish(Outcome(w.case, "hang", None, f"killed after {cpu:.1f} s CPU, {wall:.1f} s wall", "", wall,
                                   cpu_seconds=cpu))
                    w.case = None
                    replace(w)
            if progress and len(done) != shown and (len(done) % 50 == 0 or len(done) == len(all_cases)):
                shown = len(done)
                elapsed = time.perf_counter() - t0
                eta = elapsed / len(done) * (len(all_cases) - len(done))
                counts = Counter(o.verdict for o in done)
                print(f"\r{len(done)}/{len(all_cases)} cases, {dict(counts)}, {elapsed:.0f} s, ETA {eta:.0f} s   ",
                      end="" if sys.stderr.isatty() else "\n", file=sys.stderr, flush=True)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for w in pool:
            w.stop()
        if sink:
            sink.close()
        if progress:
            print(file=sys.stderr)
    return done


# ---------------------------------------------------------------------------------------------
# One case, for a reproducer


def reproduce(case: str, out_dir: Path, timeout_s: float) -> int:
    src, mutation, seed = parse_case(case)
    out_dir.mkdir(parents=True, exist_ok=True)
    outcome = run_case(case, out_dir, timeout_s=timeout_s)
    kept = out_dir / f"{src.path.stem}-{mutation}-{seed}{src.path.suffix}"
    kept.write_bytes(damaged(src, mutation, seed))
    print(f"case {case}: {outcome.verdict} (exit {outcome.exit_code}) after {outcome.seconds:.2f} s")
    print(f"  {outcome.detail}" + (f"  [{outcome.where}]" if outcome.where else ""))
    print(f"  damaged file: {kept}")
    print(f"  by hand: gcs-magcal --debug {' '.join(src.argv(kept))}")
    if outcome.traceback or outcome.output:
        print(outcome.traceback or outcome.output, end="")
    return 0


# ---------------------------------------------------------------------------------------------
# Results


def _normalise(text: str) -> str:
    """Group messages that differ only in numbers or the damaged file's name."""
    text = re.sub(r"/\S*fuzz\S*", "FILE", text)
    text = re.sub(r"0x[0-9a-fA-F]+", "0xN", text)
    return re.sub(r"-?\d+(\.\d+)?", "N", text)[:150]


def _owner(where: str) -> str:
    return "the readers" if where.startswith(READER_MODULES) else "where it is"


def _quantile(values: list[float], q: float) -> float:
    values = sorted(values)
    return values[min(len(values) - 1, int(q * len(values)))] if values else 0.0


def write_results(path: Path, command: str, outcomes: list[Outcome], sources: list, workers: int,
                  timeout_s: float, wall_timeout_s: float, wall_s: float | None, requested: int, resumed: int = 0,
                  resume: str | None = None) -> None:
    counts = Counter(o.verdict for o in outcomes)
    by_src: dict[str, Counter] = defaultdict(Counter)
    by_mut: dict[str, Counter] = defaultdict(Counter)
    for o in outcomes:
        name, mutation, _ = o.case.rsplit(":", 2)
        by_src[name][o.verdict] += 1
        by_mut[mutation][o.verdict] += 1
    secs = [o.seconds for o in outcomes if o.verdict != "hang"]
    cpus = [o.cpu_seconds for o in outcomes if o.verdict != "hang"]
    ok = counts["crash"] == 0 and counts["hang"] == 0 and counts["unclear"] == 0
    lines = [header("Fuzzed recordings through replay / fit", command)]
    stopped = f" (stopped after {len(outcomes)} of the {requested} asked for)" if len(outcomes) < requested else ""
    cpu_all = sum(o.cpu_seconds for o in outcomes)
    took = f"{cpu_all:.0f} s of CPU in all (the cases' own), " + (
        "written from the checkpoint" if wall_s is None else
        f"{wall_s:.0f} s wall in the last session" + (f", which resumed {resumed} cases" if resumed else ""))
    pool = "" if wall_s is None else f"{workers} worker processes, "
    lines += [
        f"{len(outcomes)} damaged recordings{stopped} from {len(sources)} sources, {pool}"
        f"{took}. Hang: more than {timeout_s:.0f} s CPU or {wall_timeout_s:.0f} s wall.",
        "",
        *([f"**Not finished**: the checkpoint keeps the {len(outcomes)} cases done; the other "
           f"{requested - len(outcomes)} run with `{resume}`.", ""] if stopped and resume else []),
        f"Per case (wall, in-process): mean {statistics.fmean(secs) if secs else 0:.2f} s, "
        f"median {_quantile(secs, 0.5):.2f} s, p95 {_quantile(secs, 0.95):.2f} s, max {max(secs, default=0):.2f} s; "
        f"CPU: mean {statistics.fmean(cpus) if cpus else 0:.2f} s, p95 {_quantile(cpus, 0.95):.2f} s, "
        f"max {max(cpus, default=0):.2f} s.",
        "",
        "| target | result | met |",
        "|---|---|---|",
        f"| 0 crashes | {counts['crash']} | {'yes' if counts['crash'] == 0 else 'NO'} |",
        f"| 0 hangs | {counts['hang']} | {'yes' if counts['hang'] == 0 else 'NO'} |",
        f"| every case a report or one clear error | {counts['report'] + counts['error']} of {len(outcomes)} "
        f"({counts['unclear']} unclear) | {'yes' if ok else 'NO'} |",
        "",
        "Classes: **report** = one JSON report on stdout (exit 0, or 1 when the gate refused), nothing on stderr "
        "but the tool's own notices (`warning: …`, `note: …`, `FILE: N damaged stretches skipped`); "
        "**error** = nothing on stdout, one `error: …` message (and at most one `  try: …`, either wrapped "
        "onto indented lines) on stderr, an exit code of `gcs_magcal.errors.ExitCode`; "
        "**crash** = an exception escaped `main` (or the worker died); "
        "**hang** = killed by the watchdog; **unclear** = anything else (stray output such as pymavlink's "
        "messages, a report plus text on stderr, an undocumented exit code).",
        "",
        "## By mutation",
        "",
        "| mutation | " + " | ".join(VERDICTS) + " |",
        "|---|" + "---:|" * len(VERDICTS),
    ]
    lines += [f"| {m} | " + " | ".join(str(c[v]) for v in VERDICTS) + " |" for m, c in sorted(by_mut.items())]
    lines += ["", "## By source", "", "| source | bytes | " + " | ".join(VERDICTS) + " |",
              "|---|---:|" + "---:|" * len(VERDICTS)]
    for s in sources:
        c = by_src.get(s.name, Counter())
        lines.append(f"| `{s.name}` | {s.path.stat().st_size} | " + " | ".join(str(c[v]) for v in VERDICTS) + " |")
    refusals = Counter(_normalise(o.detail) for o in outcomes if o.verdict == "error")
    lines += ["", "## Most frequent clear errors (numbers shown as N)", "", "| cases | message |", "|---:|---|"]
    lines += [f"| {n} | {msg.replace('|', '/')} |" for msg, n in refusals.most_common(15)]
    for verdict in ("crash", "hang", "unclear"):
        bad = [o for o in outcomes if o.verdict == verdict]
        if not bad:
            continue
        groups: dict[str, list[Outcome]] = defaultdict(list)
        for o in bad:
            key = f"{o.detail.split(':', 1)[0]} at {o.where}" if verdict == "crash" else _normalise(o.detail)
            groups[key].append(o)
        lines += ["", f"## {verdict.capitalize()} classes", "", "| cases | class | owner | reproducer | last line |",
                  "|---:|---|---|---|---|"]
        for key, group in sorted(groups.items(), key=lambda kv: -len(kv[1])):
            first = group[0]
            owner = _owner(first.where) if verdict == "crash" else "–"
            lines.append(f"| {len(group)} | {key.replace('|', '/')} | {owner} | "
                         f"`{reproducer(first.case)}` | {first.detail[:160].replace('|', '/')} |")
        if verdict in ("crash", "hang"):
            lines += ["", f"Every {verdict}:", ""]
            lines += [f"- `{reproducer(o.case)}`: {o.detail[:160]}" for o in bad]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--cases", type=int, default=10_000, help="number of damaged recordings (default 10000)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="picks the cases (default 0)")
    parser.add_argument("--timeout", type=float, default=20.0, help="CPU seconds before a case is a hang")
    parser.add_argument("--wall-timeout", type=float, default=300.0,
                        help="wall-clock seconds before a case is a hang (a shared machine is slow; default 300)")
    parser.add_argument("--only", choices=("recordings", "datasets"), help="one of the two source folders")
    parser.add_argument("--case", metavar="SRC:MUTATION:SEED", help="reproduce one case and print its traceback")
    parser.add_argument("--keep", type=Path, default=Path(tempfile.gettempdir()) / "fuzz_case",
                        help="with --case: folder for the damaged file (default /tmp/fuzz_case)")
    parser.add_argument("--out", type=Path, default=RESULTS, help="results file")
    parser.add_argument("--checkpoint", type=Path, metavar="FILE",
                        help="append every outcome to FILE as it comes; skip the cases already in it (resume)")
    parser.add_argument("--no-run", action="store_true",
                        help="with --checkpoint: only write the results from the cases in it")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker_main()
        return 0
    if args.case:
        return reproduce(args.case, args.keep, args.wall_timeout)
    sources = []
    if args.only in (None, "recordings"):
        sources += recording_sources(ROOT / "recordings", "recordings")
    if args.only in (None, "datasets") and SHARED_DATASETS.is_dir():
        sources += recording_sources(SHARED_DATASETS, "datasets")
    todo = cases(sources, args.cases, seed=args.seed)
    earlier = load_checkpoint(args.checkpoint, todo) if args.checkpoint else []
    done = {o.case for o in earlier}
    t0 = time.perf_counter()
    outcomes = list(earlier)
    if not args.no_run:
        outcomes += run_pool([c for c in todo if c not in done], args.workers, args.timeout, args.wall_timeout,
                             jsonl=args.checkpoint)
    wall = None if args.no_run else time.perf_counter() - t0
    command = "python benchmarks/fuzz_replay.py " + " ".join(sys.argv[1:])
    only = f" --only {args.only}" if args.only else ""
    resume = (f"nice -n 19 python benchmarks/fuzz_replay.py --cases {args.cases} --seed {args.seed}{only} "
              f"--workers {args.workers} --checkpoint {args.checkpoint}") if args.checkpoint else None
    write_results(args.out, command.strip(), outcomes, sources, args.workers, args.timeout, args.wall_timeout, wall,
                  len(todo), resumed=len(earlier), resume=resume)
    counts = Counter(o.verdict for o in outcomes)
    print(f"{dict(counts)} in {wall or 0:.0f} s; results in {args.out}")
    return 0 if counts["crash"] == counts["hang"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
