"""``calibrate --onboard`` against the simulated vehicle's onboard calibrator, over real TCP.

The simulated ArduPilot runs its own CompassCalibrator (gcs_magcal/sim/onboard_ardupilot.py,
written from the reference, not from our fit) on the same tumble our session collects. Each
test drives a choice through :class:`SessionRunner` (``choose`` / ``prompt`` stand in for the
pilot's keys) and checks what the vehicle holds afterwards.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from gcs_magcal.errors import ExitCode
from gcs_magcal.session.machine import SessionConfig, State
from gcs_magcal.session.runner import LiveOptions, SessionRunner
from gcs_magcal.sim import SimVehicle

SPEED = 10.0
CAL_NAMES = ("COMPASS_OFS", "COMPASS_DIA", "COMPASS_ODI", "COMPASS_SCALE")


@pytest.fixture(autouse=True)
def _private_dirs(tmp_path, monkeypatch):
    monkeypatch.setenv("GCS_MAGCAL_SESSIONS_DIR", str(tmp_path / "sessions"))
    monkeypatch.setenv("GCS_MAGCAL_BACKUP_DIR", str(tmp_path / "backups"))


def calibration(params: dict) -> dict:
    return {k: v for k, v in params.items() if k.startswith(CAL_NAMES)}


def run(sim: SimVehicle, choice: str, *, reboot: bool | None = False, yes: bool = False, tmp_path=None,
        force: bool = False):
    said: list[str] = []
    asked: list[tuple[str, tuple, str]] = []

    class Out:
        def write(self, text: str) -> None:
            said.append(text)

        def flush(self) -> None:
            pass

    def choose(question, choices, default):
        asked.append((question, tuple(choices), default))
        return choice if choice in choices else None

    url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
    options = LiveOptions(url=url, config=SessionConfig(onboard=True, force=force, max_collect_s=300.0),
                          onboard=True, yes=yes,
                          sessions_dir=None if tmp_path is None else tmp_path / "sessions")
    runner = SessionRunner(options, out=Out(), choose=choose, prompt=lambda question: reboot)
    result = runner.run()
    return result, "".join(said), asked


def test_onboard_success_accepted_and_saved_by_the_autopilot():
    with SimVehicle("ardupilot", seed=3, motion="tumble", speed=SPEED) as sim:
        result, said, asked = run(sim, "onboard")
        report = result.report
        assert result.session.state is State.DONE, said[-2000:]
        assert asked and asked[0][1] == ("onboard", "ours", "cancel")
        assert report["onboard_run"]["state"] == "accepted" and report["uploaded"] is False
        assert report["firmware"]["name"] and report["firmware"]["version"]  # AUTOPILOT_VERSION, asked for
        on_vehicle = sim.params
        for entry in report["compasses"]:
            onboard = entry["onboard"]
            assert onboard["status"] == "success" and onboard["accepted"]
            assert onboard["fitness"] > 0 and onboard["difference_ut"] < 0.5
            for name, value in onboard["params"].items():  # what DO_ACCEPT_MAG_CAL saved
                assert on_vehicle[name] == pytest.approx(value, rel=1e-5, abs=1e-6), name
            true = next(c for c in sim.truth["compasses"] if c["instance"] == entry["instance"])
            assert np.linalg.norm(np.subtract(onboard["offset_ut"], true["calibration"]["offset_ut"])) < 0.5
        assert "will not arm until it is rebooted" in said
        assert sim.onboard.requires_reboot  # the pilot said no to the reboot


def test_onboard_cancelled_when_ours_is_uploaded_then_reboot_after_yes():
    with SimVehicle("ardupilot", seed=4, motion="tumble", speed=SPEED) as sim:
        result, said, _ = run(sim, "ours", reboot=True)
        report = result.report
        assert result.session.state is State.DONE, said[-2000:]
        assert report["uploaded"] is True and report["verified"] is True
        assert report["onboard_run"]["history"][-1] == "cancelled" and report["onboard_run"]["rebooted"]
        on_vehicle = sim.params
        for entry in report["compasses"]:
            for name, value in entry["params"].items():
                assert on_vehicle[name] == pytest.approx(value, rel=1e-5, abs=1e-6), name
        assert not sim.onboard.running()
        deadline = time.monotonic() + 5
        while sim.onboard.requires_reboot and time.monotonic() < deadline:  # the reboot clears it
            time.sleep(0.1)
        assert not sim.onboard.requires_reboot


def test_onboard_cancel_writes_nothing():
    with SimVehicle("ardupilot", seed=5, motion="tumble", speed=SPEED) as sim:
        before = calibration(sim.params)
        result, said, _ = run(sim, "cancel")
        assert result.session.state is State.DONE, said[-2000:]
        assert calibration(sim.params) == before
        assert result.report["onboard_run"]["state"] == "cancelled" and not sim.onboard.running()
        assert "kept neither" in said


def set_param(sim: SimVehicle, name: str, value: float) -> None:
    """Set a parameter as another ground station would (PARAM_SET, wait for the echo)."""
    from sim_support import gcs, recv

    conn = gcs(f"tcp:127.0.0.1:{sim.listen_tcp()}")
    try:
        assert conn.wait_heartbeat(timeout=5) is not None
        conn.mav.param_set_send(conn.target_system, conn.target_component, name.encode(), value, 9)
        assert recv(conn, "PARAM_VALUE", 3.0, lambda m: m.param_id == name) is not None
    finally:
        conn.close()


def test_onboard_bad_fitness_fails_and_ours_is_the_default():
    """COMPASS_CAL_FIT (0.5 mG) below the noise (3 mG): the autopilot refuses its own fit. Our gate
    takes the same limit, so only --force passes ours; the onboard result is never offered."""
    with SimVehicle("ardupilot", seed=6, motion="tumble", speed=SPEED, mag_noise_mg=3.0) as sim:
        set_param(sim, "COMPASS_CAL_FIT", 0.5)
        result, said, asked = run(sim, "onboard", yes=True, force=True)
        report = result.report
        assert not asked  # --yes takes the default
        assert result.session.state is State.DONE, said[-2000:]
        assert "keeping: ours (default ours)" in said and report["uploaded"] is True
        for entry in report["compasses"]:
            assert entry["onboard"]["status"] == "failed" and "failed" in entry["onboard"]["reason"]
            assert entry["onboard"]["fitness"] > 0.5 and not entry["onboard"]["accepted"]
        assert "the onboard run did not succeed: use ours" in said


def test_ctrl_c_mid_run_cancels_the_onboard_calibrator(tmp_path):
    sessions = tmp_path / "sessions"
    env = dict(os.environ, GCS_MAGCAL_SESSIONS_DIR=str(sessions), GCS_MAGCAL_BACKUP_DIR=str(tmp_path / "b"),
               RERUN_ANALYTICS="false")
    with SimVehicle("ardupilot", seed=7, motion="tumble", speed=3.0) as sim:
        before = calibration(sim.params)
        url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
        proc = subprocess.Popen([sys.executable, "-m", "gcs_magcal.cli", "calibrate", url, "--onboard", "--yes",
                                 "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
        try:
            deadline = time.monotonic() + 30
            while not sim.onboard.running() and time.monotonic() < deadline:
                assert proc.poll() is None, proc.communicate()[1][-2000:]
                time.sleep(0.1)
            assert sim.onboard.running()
            time.sleep(1.0)
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        assert proc.returncode == ExitCode.INTERRUPTED, err[-2000:]
        assert not sim.onboard.running()  # DO_CANCEL_MAG_CAL went out before the link closed
        assert calibration(sim.params) == before
        report = json.loads(out)
        assert report["onboard_run"]["state"] == "cancelled"
        assert "will not arm until it is rebooted" in err


# -- PX4: the [cal] protocol, six sides held in turn (motion "sides") ---------------------------------

PX4_CAL = ("_XOFF", "_YOFF", "_ZOFF", "SCALE", "ODIAG")


def px4_calibration(params: dict) -> dict:
    return {k: v for k, v in params.items() if k.startswith("CAL_MAG") and k.endswith(PX4_CAL)}


def test_px4_onboard_done_is_kept_and_needs_no_reboot():
    with SimVehicle("px4", seed=6, motion="sides", speed=SPEED) as sim:
        before = px4_calibration(sim.params)
        result, said, _ = run(sim, "onboard")
        report = result.report
        assert result.session.state is State.DONE, said[-2000:]
        assert report["onboard_run"]["state"] == "accepted" and report["uploaded"] is False
        assert px4_calibration(sim.params) != before  # PX4 saved its own result when it said done
        for entry in report["compasses"]:
            onboard = entry["onboard"]
            assert onboard["status"] == "success" and onboard["fitness"] is None  # PX4 reports no fitness
            assert [a["outcome"] for a in onboard["attempts"]] == ["done"]
            # its result is what the slot now holds (PX4 subtracts OFF, gauss: b = 100·OFF µT)
            for name, value in onboard["params"].items():
                assert sim.params[name] == pytest.approx(value, rel=1e-5, abs=1e-6), name
            true = next(c for c in sim.truth["compasses"] if c["instance"] == entry["instance"])
            assert np.linalg.norm(np.subtract(onboard["offset_ut"], true["calibration"]["offset_ut"])) < 1.0
        assert "no reboot is needed" in said and "will not arm" not in said


def test_px4_onboard_cancel_puts_the_old_calibration_back():
    with SimVehicle("px4", seed=7, motion="sides", speed=SPEED) as sim:
        before = px4_calibration(sim.params)
        result, said, _ = run(sim, "cancel")
        assert result.session.state is State.DONE, said[-2000:]
        assert result.report["onboard_run"]["state"] == "cancelled"
        after = px4_calibration(sim.params)
        assert after == pytest.approx(before, abs=1e-6)


def test_px4_onboard_fails_without_rotation():
    """Held still, PX4 gives up: "Failed: This calibration requires rotation." then failed."""
    with SimVehicle("px4", seed=8, motion="still", speed=SPEED) as sim:
        before = px4_calibration(sim.params)
        url = f"tcp:127.0.0.1:{sim.listen_tcp()}"
        options = LiveOptions(url=url, config=SessionConfig(onboard=True, max_collect_s=60.0), onboard=True, yes=True)
        with open(os.devnull, "w") as quiet:
            result = SessionRunner(options, out=quiet, prompt=lambda q: None).run()
        (entry, *_) = result.report["compasses"]
        onboard = entry["onboard"]
        assert onboard["status"] == "failed" and onboard["attempts"][0]["reason"] == \
            "This calibration requires rotation."
        assert not onboard["accepted"] and onboard["offset_ut"] is None
        assert result.report["onboard_run"]["choice"] == "cancel"  # neither passed: nothing kept
        assert px4_calibration(sim.params) == before
