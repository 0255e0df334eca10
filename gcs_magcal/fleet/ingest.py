"""``fleet ingest``: every new log under the paths, analysed on Dask workers, written by one writer.

* **Incremental**: a log whose content hash is in the database is skipped (an unchanged file is
  not even hashed again: ``files`` remembers path, size and mtime).
* **Dask** (``dask.distributed``): a :class:`~distributed.LocalCluster` of one single-threaded
  worker process per core by default, or the cluster at ``scheduler`` (``tcp://HOST:8786``),
  whose workers open the logs by the paths given, so they must see the same files (a shared
  mount). One task per log: :func:`gcs_magcal.fleet.analysis.analyse_log` (path → rows).
* **Bounded**: at most two tasks per worker thread are out at a time (one running, one ready
  so no worker waits for the driver), so results never pile up; the scheduler hands a task to
  a worker only when it has a free thread (worker saturation 1), so a task's clock starts when
  the driver first sees it processing.
* **A log costs only itself**: a task past ``time_limit_s`` is cancelled, its worker restarted,
  and the log recorded ``timeout``; a worker that dies takes its task with it (the scheduler is
  told to allow no retries) and that log is recorded ``worker died``: the next run retries
  those (``retry_statuses``), never ``error`` or ``timeout`` ones, which would fail again.
* **One writer**: the results go to :class:`~gcs_magcal.fleet.store.Store` in batches, each one
  transaction, so an interrupted run leaves whole logs only and the next resumes.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs_magcal.errors import InputError
from gcs_magcal.fleet.analysis import LogResult, analyse_log
from gcs_magcal.fleet.discover import content_hash, discover
from gcs_magcal.fleet.history import link_flights
from gcs_magcal.fleet.store import Store

DEFAULT_TIME_LIMIT_S = 300.0
#: statuses a later run analyses again (a dead worker is not the log's fault)
RETRY_STATUSES = ("worker died",)
WRITE_EVERY_S = 1.0
WRITE_EVERY_LOGS = 200


@dataclass
class IngestSummary:
    """What a run did (``--json`` prints it)."""

    db: str
    found: int = 0
    ingested: int = 0
    skipped: int = 0
    failed: int = 0
    workers: int = 0
    seconds: float = 0.0
    analysis_seconds: float = 0.0  # first task handed out → last result in (no cluster start)
    failures: list[dict[str, str]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {"db": self.db, "logs": {"found": self.found, "ingested": self.ingested, "skipped": self.skipped,
                                        "failed": self.failed},
                "workers": self.workers, "seconds": round(self.seconds, 3),
                "analysis_seconds": round(self.analysis_seconds, 3),
                "logs_per_s": round(self.ingested / self.seconds, 3) if self.seconds > 0 else None,
                "failures": self.failures}


@dataclass
class Progress:
    """Progress callbacks: ``start(total)``, ``advance(done, total)``, ``stop()``."""

    start: Callable[[int], None] = lambda total: None
    advance: Callable[[int, int], None] = lambda done, total: None
    stop: Callable[[], None] = lambda: None


def _pending(paths: Sequence[str | Path], store: Store) -> tuple[list[tuple[Path, str]], int, int]:
    """(path, hash) of each log to analyse, how many logs were found, how many skipped."""
    cached = store.cached_hashes()
    done = {h for h, s in ((r["hash"], r["status"]) for r in store.query("SELECT hash, status FROM logs"))
            if s not in RETRY_STATUSES}
    todo: dict[str, Path] = {}
    fresh: list[tuple[str, int, int, str]] = []
    found = 0
    for path in discover(paths):
        found += 1
        st = path.stat()
        key = str(path.resolve())
        hit = cached.get(key)
        if hit is not None and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
            digest = hit[2]
        else:
            digest = content_hash(path)
            fresh.append((key, st.st_size, st.st_mtime_ns, digest))
        if digest not in done:
            todo.setdefault(digest, path)  # two copies of one log: analysed once
    store.remember_files(fresh)
    return [(p, h) for h, p in todo.items()], found, found - len(todo)


def _failed(path: Path, digest: str, status: str, why: str) -> LogResult:
    return LogResult({"hash": digest, "path": str(path), "status": status, "error": why,
                      "size_bytes": path.stat().st_size if path.exists() else None}, [])


@contextlib.contextmanager
def _client(workers: int | None, scheduler: str | None) -> Iterator[Any]:
    import dask
    from distributed import Client, LocalCluster

    # a task whose worker dies is not handed to another one: that log alone is lost (recorded)
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.worker.daemon": False,
                          "distributed.admin.tick.limit": "60s",
                          "distributed.scheduler.worker-saturation": 1.0,
                          "logging.distributed": "error"}):
        if scheduler is not None:
            try:
                client = Client(scheduler, timeout="10s")
            except OSError as err:
                raise InputError(f"no Dask scheduler answered at {scheduler} ({err})",
                                 hint="start one with `dask scheduler` and `dask worker`, "
                                      "or leave out --scheduler") from None
            with client:
                yield client
            return
        n = workers or os.cpu_count() or 1
        with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                          silence_logs=40) as cluster, Client(cluster) as client:
            yield client


def ingest(paths: Sequence[str | Path], db: str | Path, *, workers: int | None = None,
           scheduler: str | None = None, time_limit_s: float = DEFAULT_TIME_LIMIT_S,
           progress: Progress | None = None, on_client: Callable[[Any], None] | None = None,
           analyse: Callable[[str, str], LogResult] = analyse_log) -> IngestSummary:
    """Analyse every new log under ``paths`` into the database ``db``; see the module docstring.

    ``on_client(client)`` is called once the cluster is up (tests use it to kill a worker);
    ``analyse(path, hash)`` is the task (tests wrap it to make one log hang)."""
    progress = progress or Progress()
    started = time.perf_counter()
    with Store(db) as store:
        todo, found, skipped = _pending(paths, store)
        summary = IngestSummary(db=str(db), found=found, skipped=skipped)
        run_id = store.start_run([str(p) for p in paths], workers or 0)
        try:
            if todo:
                with _client(workers, scheduler) as client:
                    summary.workers = sum(w.get("nthreads", 1) for w in
                                          client.scheduler_info()["workers"].values())
                    client.run(_warm_up)  # the imports, before any log's clock starts
                    if on_client is not None:
                        on_client(client)
                    _run(client, todo, store, run_id, summary, time_limit_s, progress, analyse)
            store.set_flights(link_flights(store))
        finally:
            summary.seconds = time.perf_counter() - started
            store.finish_run(run_id, found=found, ingested=summary.ingested, skipped=skipped,
                             failed=summary.failed)
    return summary


def _warm_up() -> None:
    import gcs_magcal.fit
    import gcs_magcal.replay
    import gcs_magcal.report
    import gcs_magcal.session.flight  # noqa: F401


def _run(client: Any, todo: list[tuple[Path, str]], store: Store, run_id: int, summary: IngestSummary,
         time_limit_s: float, progress: Progress, analyse: Callable[[str, str], LogResult]) -> None:
    from distributed import wait

    queue = list(reversed(todo))
    out: dict[Any, tuple[Path, str]] = {}  # future → (path, hash)
    running_since: dict[str, float] = {}  # task key → when the driver first saw it processing
    attempts: dict[str, int] = {}  # log hash → tasks submitted for it
    collateral: set[str] = set()  # task keys lost with a worker restarted for another log
    last_look = 0.0
    batch: list[LogResult] = []
    last_write = time.monotonic()
    done = 0
    progress.start(len(todo))

    def slots() -> int:
        return max(1, sum(w.get("nthreads", 1) for w in client.scheduler_info()["workers"].values()))

    def record(result: LogResult) -> None:
        nonlocal done
        batch.append(result)
        done += 1
        if result.log.get("status") != "ok":
            summary.failed += 1
            summary.failures.append({"path": result.log["path"], "status": result.log["status"],
                                     "error": str(result.log.get("error"))})
        else:
            summary.ingested += 1
        progress.advance(done, len(todo))

    width = 2 * slots()
    first = time.perf_counter()
    try:
        while queue or out:
            now = time.monotonic()
            if now - last_look > 0.5:  # two scheduler calls, twice a second
                width = 2 * slots()
                busy = {k for keys in client.processing().values() for k in keys}
                for key in busy:
                    running_since.setdefault(key, now)
                last_look = now
            while queue and len(out) < width:
                path, digest = queue.pop()
                attempt = attempts[digest] = attempts.get(digest, 0) + 1
                future = client.submit(analyse, str(path), digest, key=f"log-{digest}-{attempt}", pure=False)
                out[future] = (path, digest)
            try:
                finished, _ = wait(list(out), timeout=0.5, return_when="FIRST_COMPLETED")
            except TimeoutError:  # none finished in that time: look at the time limits
                finished = set()
            for future in finished:
                path, digest = out.pop(future)
                running_since.pop(future.key, None)
                result = _outcome(future, path, digest)
                if result.log["status"] == "worker died" and future.key in collateral:
                    queue.append((path, digest))  # lost with a hung log's worker: run again
                    continue
                record(result)
            now = time.monotonic()
            for future, (path, digest) in list(out.items()):
                if now - running_since.get(future.key, now) > time_limit_s:
                    out.pop(future)
                    running_since.pop(future.key, None)
                    collateral |= _stop_hung(client, future, [f for f in out if f is not future])
                    # the restart held this loop: the others' clocks restart rather than count that
                    now = time.monotonic()
                    running_since.update(dict.fromkeys(running_since, now))
                    record(_failed(path, digest, "timeout", f"the analysis took longer than {time_limit_s:g} s "
                                                            "and was stopped (its worker restarted)"))
            if batch and (now - last_write > WRITE_EVERY_S or len(batch) >= WRITE_EVERY_LOGS):
                store.write_results(batch, run_id)
                batch.clear()
                last_write = now
    finally:
        for future in out:
            future.cancel()
        store.write_results(batch, run_id)  # what finished is kept, even on Ctrl-C
        summary.analysis_seconds = time.perf_counter() - first
        progress.stop()


def _outcome(future: Any, path: Path, digest: str) -> LogResult:
    from distributed import KilledWorker

    try:
        result = future.result()
    except KilledWorker:
        return _failed(path, digest, "worker died", "the worker analysing this log died (out of memory, "
                                                    "killed, or a crash in a native library)")
    except Exception as err:  # the analysis never raises; this is the cluster failing the task
        return _failed(path, digest, "error", f"{type(err).__name__}: {err}")
    if not isinstance(result, LogResult):
        return _failed(path, digest, "error", f"the worker returned {type(result).__name__}")
    return result


def _stop_hung(client: Any, future: Any, others: Sequence[Any]) -> set[str]:
    """Restart the worker running a hung task (a thread cannot be stopped), then cancel the task
    (cancelled first, its thread would look free and be handed another log to lose); returns
    the keys of the other tasks out at that moment: one that dies now was most likely lost
    with that worker (a result not yet fetched, a task just handed to it), so it runs again."""
    key = future.key
    workers = [w for w, keys in client.processing().items() if key in keys]
    if workers:
        with contextlib.suppress(Exception):
            client.restart_workers(workers, timeout=30)
    future.cancel()
    return {f.key for f in others}


def terminal_progress(every: int | None = None) -> Progress:
    """A rich bar with ETA on a terminal (stderr), else a plain line per ``every`` logs (default:
    a tenth of them, between 1 and 100)."""
    if sys.stderr.isatty():
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeRemainingColumn
        from rich.progress import Progress as Bar

        bar = Bar(TextColumn("analysing logs"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=Console(file=sys.stderr), transient=True)
        task: list[Any] = []

        def start(total: int) -> None:
            bar.start()
            task.append(bar.add_task("logs", total=total))

        return Progress(start, lambda done, total: bar.update(task[0], completed=done), bar.stop)
    t0: list[float] = []

    step: list[int] = []

    def plain_start(total: int) -> None:
        t0.append(time.monotonic())
        step.append(every or max(1, min(100, total // 10)))
        print(f"{total} logs to analyse", file=sys.stderr, flush=True)

    def plain_advance(done: int, total: int) -> None:
        if done % step[0] == 0 or done == total:
            rate = done / max(1e-9, time.monotonic() - t0[0])
            left = (total - done) / rate if rate > 0 else 0.0
            print(f"{done}/{total} logs, {rate:.1f} logs/s, about {left:.0f} s left", file=sys.stderr, flush=True)

    return Progress(plain_start, plain_advance)
