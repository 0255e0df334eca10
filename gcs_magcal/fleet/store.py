"""The fleet database: one DuckDB file, its schema, and transactional writes.

Tables (documented for SQL users in docs/fleet.md):

* ``logs``: one row per log (content hash), ok or not: where it was, what it is, the vehicle,
  its time, the firmware, ``status`` (``ok`` | ``error`` | ``timeout`` | ``worker died``) and
  ``error`` in words; ``flight_id`` / ``flight_role`` link a tlog and a DataFlash log of one flight.
* ``compass_rows``: one row per log and compass: the calibration in force and its health, the
  fresh fit with its σ, the motor interference, the rotation check, what was left out.
* ``files``: path, size and mtime → hash, so an unchanged file is not hashed again.
* ``runs``: one row per ingest run.

Every batch of results is written in one transaction (a log and its compass rows together), so
a run killed at any point leaves a database that opens, holding whole logs only; the next run
skips what is there and does the rest.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from gcs_magcal.errors import InputError

DEFAULT_DB = Path("fleet.duckdb")
SCHEMA_VERSION = 1

LOG_COLUMNS: dict[str, str] = {
    "hash": "VARCHAR PRIMARY KEY", "path": "VARCHAR", "size_bytes": "BIGINT", "status": "VARCHAR",
    "error": "VARCHAR", "kind": "VARCHAR", "firmware": "VARCHAR", "sysid": "INTEGER", "uid": "VARCHAR",
    "identity": "VARCHAR", "vehicle": "VARCHAR", "motion": "VARCHAR", "start_time": "TIMESTAMPTZ",
    "end_time": "TIMESTAMPTZ", "time_source": "VARCHAR", "damaged_stretches": "INTEGER",
    "params_complete": "BOOLEAN", "note": "VARCHAR", "seconds": "DOUBLE", "cpu_seconds": "DOUBLE",
    "ingested_at": "TIMESTAMPTZ",
    "run_id": "INTEGER", "flight_id": "VARCHAR", "flight_role": "VARCHAR",
}
ROW_COLUMNS: dict[str, str] = {
    "hash": "VARCHAR", "instance": "INTEGER", "device_id": "BIGINT", "accepted": "BOOLEAN",
    "gate_reasons": "VARCHAR[]", "samples": "INTEGER", "readings": "INTEGER", "saturated_fraction": "DOUBLE",
    "field_igrf_ut": "DOUBLE", "in_force_offset_ut": "DOUBLE[]", "heading_error_now_deg": "DOUBLE",
    "residual_now_ut": "DOUBLE", "noise_ut": "DOUBLE", "fit_kind": "VARCHAR", "offset_ut": "DOUBLE[]",
    "offset_std_ut": "DOUBLE[]", "matrix": "DOUBLE[][]", "field_strength_ut": "DOUBLE",
    "residual_rms_ut": "DOUBLE", "fit_heading_error_deg": "DOUBLE", "motor_type": "VARCHAR",
    "motor_ut_per_a": "DOUBLE[]", "motor_std_ut_per_a": "DOUBLE[]", "rotation_status": "VARCHAR",
    "rotation_in_force": "INTEGER", "rotation_found": "INTEGER", "left_out": "VARCHAR[]",
}


class Store:
    """The fleet database at ``path`` (created with its schema when new)."""

    def __init__(self, path: str | Path = DEFAULT_DB, *, read_only: bool = False) -> None:
        import duckdb

        self.path = Path(path)
        if read_only and not self.path.exists():
            raise InputError(f"{self.path} does not exist", hint="run gcs-magcal fleet ingest first, or give --db")
        try:
            self.db = duckdb.connect(str(self.path), read_only=read_only)
        except duckdb.IOException as err:
            raise InputError(f"{self.path} cannot be opened ({err})",
                             hint="another ingest may be writing it; wait for it, or give another --db") from None
        except duckdb.Error as err:
            raise InputError(f"{self.path} is not a fleet database ({err})", hint="give another --db") from None
        if not read_only:
            self._create()

    def _create(self) -> None:
        cols = lambda spec: ", ".join(f"{k} {v}" for k, v in spec.items())  # noqa: E731
        self.db.execute(f"CREATE TABLE IF NOT EXISTS logs ({cols(LOG_COLUMNS)})")
        self.db.execute(f"CREATE TABLE IF NOT EXISTS compass_rows ({cols(ROW_COLUMNS)}, PRIMARY KEY (hash, instance))")
        self.db.execute("CREATE TABLE IF NOT EXISTS files (path VARCHAR PRIMARY KEY, size_bytes BIGINT, "
                        "mtime_ns BIGINT, hash VARCHAR)")
        self.db.execute("CREATE TABLE IF NOT EXISTS runs (run_id INTEGER PRIMARY KEY, started_at TIMESTAMPTZ, "
                        "finished_at TIMESTAMPTZ, paths VARCHAR[], workers INTEGER, found INTEGER, "
                        "ingested INTEGER, skipped INTEGER, failed INTEGER)")
        self.db.execute("CREATE TABLE IF NOT EXISTS meta (key VARCHAR PRIMARY KEY, value VARCHAR)")
        self.db.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", [str(SCHEMA_VERSION)])

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- reading ---------------------------------------------------------------------------
    def known_hashes(self) -> set[str]:
        return {h for (h,) in self.db.execute("SELECT hash FROM logs").fetchall()}

    def cached_hashes(self) -> dict[str, tuple[int, int, str]]:
        """path → (size, mtime_ns, hash) of the files seen before."""
        return {p: (s, m, h) for p, s, m, h in self.db.execute("SELECT path, size_bytes, mtime_ns, hash FROM files")
                .fetchall()}

    def query(self, sql: str, params: Sequence[Any] = ()) -> list[dict[str, Any]]:
        cursor = self.db.execute(sql, list(params))
        names = [d[0] for d in cursor.description]
        return [dict(zip(names, row, strict=True)) for row in cursor.fetchall()]

    # -- writing (each call one transaction) ------------------------------------------------
    def remember_files(self, entries: Iterable[tuple[str, int, int, str]]) -> None:
        entries = list(entries)
        if entries:
            with self._transaction():
                self._insert("INSERT OR REPLACE INTO files", entries)

    def start_run(self, paths: Sequence[str], workers: int) -> int:
        with self._transaction():
            (last,) = self.db.execute("SELECT coalesce(max(run_id), 0) FROM runs").fetchone()
            run_id = int(last) + 1
            self.db.execute("INSERT INTO runs (run_id, started_at, paths, workers) VALUES (?, ?, ?, ?)",
                            [run_id, dt.datetime.now(dt.UTC), list(paths), workers])
        return run_id

    def finish_run(self, run_id: int, *, found: int, ingested: int, skipped: int, failed: int) -> None:
        with self._transaction():
            self.db.execute("UPDATE runs SET finished_at = ?, found = ?, ingested = ?, skipped = ?, failed = ? "
                            "WHERE run_id = ?", [dt.datetime.now(dt.UTC), found, ingested, skipped, failed, run_id])

    def write_results(self, results: Iterable[Any], run_id: int) -> int:
        """Write logs with their compass rows (``LogResult``s) in one transaction; returns how many."""
        now = dt.datetime.now(dt.UTC)
        logs, rows = [], []
        for result in results:
            log = {**result.log, "ingested_at": now, "run_id": run_id}
            logs.append([log.get(k) for k in LOG_COLUMNS])
            rows.extend([row.get(k) for k in ROW_COLUMNS] for row in result.rows)
        if not logs:
            return 0
        with self._transaction():
            # a log re-analysed (a retry after a dead worker) replaces its old row
            hashes = [log[0] for log in logs]
            self.db.execute(f"DELETE FROM compass_rows WHERE hash IN ({', '.join('?' * len(hashes))})", hashes)
            self._insert("INSERT OR REPLACE INTO logs", logs)
            self._insert("INSERT INTO compass_rows", rows)
        return len(logs)

    def _insert(self, statement: str, rows: Sequence[Sequence[Any]], per_statement: int = 256) -> None:
        """``statement VALUES (…), (…), …``: many rows per statement. DuckDB's executemany runs one
        statement a row (about 20 ms a log here, a sixth of a log's analysis), which held up the one
        writer and with it the workers on a small machine."""
        for start in range(0, len(rows), per_statement):
            chunk = rows[start:start + per_statement]
            one = f"({', '.join('?' * len(chunk[0]))})"
            self.db.execute(f"{statement} VALUES {', '.join([one] * len(chunk))}",
                            [value for row in chunk for value in row])

    def set_flights(self, links: Iterable[tuple[str, str, str]]) -> None:
        """(hash, flight_id, role) for every log; one transaction."""
        links = list(links)
        with self._transaction():
            self.db.execute("CREATE TEMP TABLE IF NOT EXISTS _links (hash VARCHAR, flight_id VARCHAR, role VARCHAR)")
            self.db.execute("DELETE FROM _links")
            if links:
                self.db.executemany("INSERT INTO _links VALUES (?, ?, ?)", [list(x) for x in links])
            self.db.execute("UPDATE logs SET flight_id = _links.flight_id, flight_role = _links.role "
                            "FROM _links WHERE logs.hash = _links.hash")

    def _transaction(self) -> Any:
        store = self

        class _Tx:
            def __enter__(self) -> None:
                store.db.execute("BEGIN TRANSACTION")

            def __exit__(self, kind: Any, *exc: object) -> None:
                store.db.execute("COMMIT" if kind is None else "ROLLBACK")

        return _Tx()
