"""fleet ingest / report on a real Dask LocalCluster (2 worker processes) and a real DuckDB file.

The archive is the simulated fleet writer's (real pymavlink framing, 42 s logs), tiny: a few
vehicles × a few flights. A worker is killed mid-run (SIGKILL of its process), a run is killed
half-way and resumed, a log hangs past the time limit, damaged files become error rows.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import duckdb
import pytest

from gcs_magcal.fleet.analysis import analyse_log
from gcs_magcal.fleet.ingest import ingest
from gcs_magcal.fleet.report import build, html_page
from gcs_magcal.fleet.store import Store
from gcs_magcal.sim.fleet import write_archive

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def archive(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("fleet") / "archive"
    write_archive(root, n_vehicles=3, n_flights=5, seed=1)
    return root


def _with_damage(archive: Path, into: Path) -> Path:
    """A copy of the archive plus a tlog of junk, a DataFlash header of junk and a note."""
    import shutil

    shutil.copytree(archive, into)
    good = next(into.rglob("*.tlog")).read_bytes()
    (into / "junk.tlog").write_bytes(good[:16] + os.urandom(20_000))
    (into / "00000001.BIN").write_bytes(b"\xa3\x95\x80" + os.urandom(5_000))
    (into / "notes.txt").write_text("flown by Ana\n")
    return into


def _logs(db: Path) -> list[tuple]:
    with duckdb.connect(str(db), read_only=True) as con:
        return con.execute("SELECT path, status, error FROM logs ORDER BY path").fetchall()


def test_ingest_report_reingest_and_damaged_logs(archive: Path, tmp_path: Path) -> None:
    root = _with_damage(archive, tmp_path / "logs")
    db = tmp_path / "fleet.duckdb"
    summary = ingest([root], db, workers=2)
    assert summary.found == 17 and summary.workers == 2  # 15 logs + 2 damaged; the note is not a log
    assert summary.ingested == 15 and summary.failed == 2
    logs = _logs(db)
    errors = {Path(p).name: e for p, s, e in logs if s == "error"}
    assert set(errors) == {"junk.tlog", "00000001.BIN"}
    assert all(e for e in errors.values())  # said in words
    with duckdb.connect(str(db), read_only=True) as con:
        rows = con.execute("SELECT count(*), count(offset_ut), min(heading_error_now_deg) FROM compass_rows").fetchone()
        assert rows[0] == 15 and rows[1] == 15 and rows[2] is not None
        identity = con.execute("SELECT DISTINCT identity FROM logs WHERE status = 'ok'").fetchall()
        assert identity == [("sysid|uid",)]
    again = ingest([root], db, workers=2)
    assert again.ingested == 0 and again.skipped == 17 and again.workers == 0  # no cluster even started
    assert len(_logs(db)) == 17
    with Store(db, read_only=True) as store:
        report = build(store)
    assert report["logs"] == {"ingested": 15, "skipped": 17, "failed": 2, "flights": 15}
    assert len(report["vehicles"]) == 3
    compass = report["vehicles"][0]["compasses"][0]
    assert compass["verdict"] in ("ok", "recalibrate", "inspect") and len(compass["history"]) == 5
    assert set(compass["history"][0]) >= {"log", "time", "offset_ut", "offset_std_ut", "in_force_offset_ut",
                                          "heading_error_now_deg", "motor"}
    page = html_page(report)
    assert page.count("<svg") == 3 and "http" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "")


def test_a_killed_worker_costs_only_its_log_and_is_retried(archive: Path, tmp_path: Path) -> None:
    db = tmp_path / "fleet.duckdb"
    killed: list[str] = []

    def kill_one_busy_worker(client: object) -> None:
        def kill() -> None:
            pids = client.run(os.getpid)
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                busy = [w for w, keys in client.processing().items() if keys]
                if busy:
                    killed.extend(client.processing()[busy[0]])
                    os.kill(pids[busy[0]], signal.SIGKILL)
                    return
                time.sleep(0.01)

        threading.Thread(target=kill, daemon=True).start()

    summary = ingest([archive], db, workers=2, on_client=kill_one_busy_worker)
    assert killed
    died = [(p, e) for p, s, e in _logs(db) if s == "worker died"]
    assert 1 <= len(died) <= 2, _logs(db)  # the log(s) on that worker only
    assert summary.ingested == 15 - len(died)
    assert "died" in died[0][1]
    retry = ingest([archive], db, workers=2)  # a dead worker is not the log's fault: tried again
    assert retry.ingested == len(died) and all(s == "ok" for _, s, _ in _logs(db))


def hang_on_flight_02(path: str, digest: str):
    """The real analysis, except that one log hangs (as a log that never ends would)."""
    if path.endswith("vehicle_001000/flight_02.tlog"):
        time.sleep(3600)
    return analyse_log(path, digest)


def test_a_hung_log_is_stopped_at_the_time_limit(archive: Path, tmp_path: Path) -> None:
    db = tmp_path / "fleet.duckdb"
    started = time.monotonic()
    # 8 s: well past a log's ~0.1 s even on a loaded CI machine, where a restarted worker warms up first
    summary = ingest([archive], db, workers=2, time_limit_s=8.0, analyse=hang_on_flight_02)
    assert time.monotonic() - started < 60
    timeouts = [p for p, s, _ in _logs(db) if s == "timeout"]
    assert len(timeouts) == 1 and timeouts[0].endswith("vehicle_001000/flight_02.tlog")
    assert summary.ingested == 14 and summary.failed == 1


def test_a_run_killed_half_way_resumes(tmp_path: Path) -> None:
    # an archive of its own, big enough that the run outlasts a written batch (~1 s) on an idle
    # machine: 15 simulated logs take ~0.6 s on 2 free cores and were all in before the kill
    archive = tmp_path / "archive"
    write_archive(archive, n_vehicles=4, n_flights=20, seed=2)
    total = 80
    db = tmp_path / "fleet.duckdb"
    cmd = [sys.executable, "-m", "gcs_magcal.cli", "fleet", "ingest", str(archive), "--db", str(db), "--workers",
           "2"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    first_done = None
    for line in proc.stderr:
        if f"/{total} logs" in line:
            first_done = first_done or time.monotonic()
            done = int(line.split("/")[0])
            if done >= 9 and time.monotonic() - first_done > 1.2:  # a batch has been written
                break
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    kept = _logs(db)  # the database opens, holding whole logs
    assert 1 <= len(kept) < total
    with duckdb.connect(str(db), read_only=True) as con:
        orphans = con.execute("SELECT count(*) FROM compass_rows WHERE hash NOT IN (SELECT hash FROM logs)").fetchone()
        assert orphans == (0,)
    out = subprocess.run([*cmd, "--json"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert summary["logs"]["ingested"] == total - len(kept) and summary["logs"]["skipped"] == len(kept)
    assert len(_logs(db)) == total and all(s == "ok" for _, s, _ in _logs(db))
    report = subprocess.run([sys.executable, "-m", "gcs_magcal.cli", "fleet", "report", "--db", str(db)],
                            capture_output=True, text=True, timeout=60)
    assert report.returncode == 0 and "verdicts:" in report.stdout, report.stderr
    assert all(len(line) <= 80 for line in report.stdout.splitlines())
