"""Ctrl-C during collection leaves the vehicle untouched and keeps the samples; --resume goes on.

``calibrate`` runs in a subprocess against a simulated vehicle in this process; once its session
tlog holds a few seconds of samples it gets SIGINT (what Ctrl-C sends). The vehicle's parameters
must be exactly as before and the tlog must replay into samples. A second session then resumes
from that tlog: the old samples are counted in, and the calibration completes.
"""

import io
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np

from gcs_magcal.errors import ExitCode
from gcs_magcal.replay import scan
from gcs_magcal.sim import SimVehicle


def wait_for_tlog(sessions, min_bytes: int, proc, timeout_s: float = 30.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        tlogs = list(sessions.glob("*/session.tlog")) if sessions.exists() else []
        if tlogs and tlogs[0].stat().st_size >= min_bytes:
            return tlogs[0]
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        time.sleep(0.1)
    raise AssertionError("the session tlog never grew")


def test_ctrl_c_during_collect_then_resume(tmp_path, monkeypatch):
    sessions = tmp_path / "sessions"
    env = dict(os.environ, GCS_MAGCAL_SESSIONS_DIR=str(sessions), GCS_MAGCAL_BACKUP_DIR=str(tmp_path / "backups"),
               RERUN_ANALYTICS="false")
    with SimVehicle("ardupilot", seed=6, motion="tumble", speed=3.0) as sim:
        before = sim.params
        url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
        proc = subprocess.Popen([sys.executable, "-m", "gcs_magcal.cli", "calibrate", url, "--yes", "--json"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        try:
            tlog = wait_for_tlog(sessions, 150_000, proc)
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == ExitCode.INTERRUPTED, err[-2000:]
        assert sim.params == before  # not one parameter written
        report = json.loads(out)
        assert report["state"] == "failed" and report["uploaded"] is False
        assert "--resume" in err and str(tlog) in err
        kept = scan(tlog)
        assert kept.instances == {0, 1, 2}

    # the same vehicle (same seed) later: the second session starts with the first one's samples
    from gcs_magcal.session.machine import SessionConfig
    from gcs_magcal.session.runner import LiveOptions, SessionRunner

    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))
    said = io.StringIO()
    with SimVehicle("ardupilot", seed=6, motion="tumble", speed=10.0) as sim:
        url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
        options = LiveOptions(url=url, config=SessionConfig(), yes=True, resume=tlog, sessions_dir=sessions)
        result = SessionRunner(options, out=said).run()
    assert result.exit_code == ExitCode.OK, said.getvalue()[-2000:]
    resumed = int(said.getvalue().split("resumed ")[1].split(" samples")[0])
    assert resumed > 100
    assert result.report["resumed_from"] == str(tlog)
    truth = {c["instance"]: c["calibration"]["offset_ut"] for c in sim.truth["compasses"]}
    for entry in result.report["compasses"]:
        assert np.linalg.norm(np.subtract(entry["offset_ut"], truth[entry["instance"]])) < 0.5
