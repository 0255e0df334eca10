"""A link that drops during collection: a short gap is ridden out, a long one ends the session
cleanly (exit code LINK), with the vehicle untouched and the samples kept in the tlog."""

import io
import threading

from gcs_magcal.errors import ExitCode
from gcs_magcal.replay import scan
from gcs_magcal.session.machine import SessionConfig
from gcs_magcal.session.runner import LiveOptions, SessionRunner
from gcs_magcal.sim import SimVehicle


def run_with_drop(tmp_path, monkeypatch, *, drop_s: float, lost_after_s: float):
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))
    with SimVehicle("ardupilot", seed=9, motion="tumble", speed=8.0) as sim:
        before = sim.params
        url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
        said = io.StringIO()
        dropped = threading.Event()

        def drop_once(advice):  # an advice observer: called from the collect loop, once a fit exists
            if not dropped.is_set():
                dropped.set()
                sim.inject("drop_link", duration_s=drop_s)

        options = LiveOptions(url=url, config=SessionConfig(), yes=True, sessions_dir=tmp_path / "sessions",
                              link_lost_timeout_s=lost_after_s)
        result = SessionRunner(options, out=said, advice_observers=[drop_once]).run()
        return result, before, sim.params, said.getvalue(), dropped.is_set()


def test_a_short_drop_is_ridden_out(tmp_path, monkeypatch):
    result, _, _, said, dropped = run_with_drop(tmp_path, monkeypatch, drop_s=4.0, lost_after_s=5.0)
    assert dropped
    assert result.exit_code == ExitCode.OK, said[-2000:]
    assert result.report["uploaded"] and result.report["verified"]


def test_a_long_drop_fails_cleanly_and_keeps_the_samples(tmp_path, monkeypatch):
    result, before, after, said, dropped = run_with_drop(tmp_path, monkeypatch, drop_s=120.0, lost_after_s=3.5)
    assert "may stay raised" in said
    assert dropped
    assert result.exit_code == ExitCode.LINK
    assert result.session.state.value == "failed" and "lost" in result.session.failure.reason
    assert after == before
    assert result.report["uploaded"] is False
    assert scan(result.tlog).instances == {0, 1, 2}
