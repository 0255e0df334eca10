"""calibrate --flight and demo --flight, live over TCP against the simulated vehicle's flight.

The simulated vehicle flies its scripted flight (``motion="flight"``: take-off, box, banked figure
eight, climb, descent, landing, disarm at ~176 s) with compass interference proportional to the
battery current (truth ``motor_mg_per_a``). It runs 10× faster than real time, so a flight is
~20 s of wall time; faster, the loaded machine drops samples and the test would measure that.
"""

from __future__ import annotations

import _thread
import threading
import time

import numpy as np
import pytest

from gcs_magcal.cli import main
from gcs_magcal.commands.demo import truth_by_instance
from gcs_magcal.errors import ExitCode
from gcs_magcal.link import open_link
from gcs_magcal.session.machine import SessionConfig
from gcs_magcal.session.runner import LiveOptions, SessionRunner
from gcs_magcal.sim import SimVehicle

SPEED = 10.0
_CALIBRATION = ("COMPASS_OFS", "COMPASS_DIA", "COMPASS_ODI", "COMPASS_MOT", "COMPASS_SCALE")


class _Lines:
    def __init__(self) -> None:
        self.lines: list[str] = []

    def write(self, text: str) -> None:
        self.lines.append(text)

    def flush(self) -> None:
        pass

    def text(self) -> str:
        return "".join(self.lines)


def _calibration_params(vehicle: SimVehicle) -> dict[str, float]:
    return {k: v for k, v in vehicle.params.items() if k.startswith(_CALIBRATION)}


def test_calibrate_flight_waits_for_disarm_then_writes_the_motor_compensation(tmp_path):
    vehicle = SimVehicle("ardupilot", seed=0, motion="flight", speed=SPEED, mag_noise_mg=3.0)
    port = vehicle.listen_tcp("127.0.0.1", 0)
    before = _calibration_params(vehicle)
    written_while_armed: list[str] = []
    stop = threading.Event()

    def watch_writes() -> None:  # the assertion that matters: nothing changes while armed
        while not stop.wait(0.02):
            armed = vehicle.armed
            changed = [k for k, v in _calibration_params(vehicle).items() if before.get(k) != v]
            if armed and changed:
                written_while_armed.extend(changed)

    def pilot_says_yes(question: str) -> bool:
        # the pilot answers while the vehicle is still armed (held so here: the flight may have
        # landed during the fit on a slow machine), and disarms 1.5 s later
        vehicle.armed = True
        threading.Timer(1.5, setattr, (vehicle, "armed", False)).start()
        return True

    out = _Lines()
    with vehicle:
        watcher = threading.Thread(target=watch_writes, daemon=True)
        watcher.start()
        options = LiveOptions(url=f"tcp:127.0.0.1:{port}", config=SessionConfig(live_fit=False), flight=True,
                              sessions_dir=tmp_path, rate_hz=10.0)
        runner = SessionRunner(options, out=out, prompt=pilot_says_yes,
                               truth=lambda _s: truth_by_instance(vehicle.truth))
        start = time.monotonic()
        result = runner.run()
        wall_s = time.monotonic() - start
        stop.set()
        watcher.join(1.0)
        after = _calibration_params(vehicle)
    text = out.text()
    assert result.exit_code == 0, text[-3000:]
    assert wall_s < 55.0
    assert "the flight has every heading, both banks and the motor change" in text
    waiting, writing = text.find("waiting for disarm to write"), text.find("writing parameters")
    assert 0 <= waiting < writing, text[-3000:]
    assert written_while_armed == []
    report = result.report
    assert report["uploaded"] and report["verified"]
    assert report["flight"]["motor_input"] == "current" and report["flight"]["is_flight"]
    assert after["COMPASS_MOTCT"] == 2.0
    truths = {c["instance"]: c for c in vehicle.truth["compasses"]}
    strongest = max(truths, key=lambda i: np.linalg.norm(truths[i]["motor_mg_per_a"]))
    for c in report["compasses"]:
        i = c["instance"]
        names = [f"COMPASS_MOT{'' if i == 0 else i + 1}_{a}" for a in "XYZ"]
        found = np.array([after[n] for n in names])  # what the vehicle now holds
        true = np.array([truths[i]["ideal_params"][n] for n in names])
        # per axis: within 5σ of the fit's own uncertainty (µT/A → mG/A) plus the 5 %
        sigma = 10.0 * np.asarray(c["motor"]["std"])
        assert np.all(np.abs(found - true) <= 5 * sigma + 0.05 * np.abs(true)), (i, found, true, sigma)
        # offsets within 4σ (3-D) of the fit's own uncertainty: ~2 µT for a 150 s flight at 10 Hz
        assert c["offset_error_ut"] <= 4 * np.linalg.norm(c["offset_std_ut"]), c
        if i == strongest:  # ~9 mG/A: well determined, a flipped or scaled axis shows at once
            assert np.linalg.norm(found - true) <= 0.10 * np.linalg.norm(true), (found, true)


def test_waiting_for_disarm_keeps_waiting_and_ctrl_c_leaves_it(tmp_path):
    """The wait itself against an armed vehicle: it says so, waits past several heartbeats, returns
    at the first disarmed one; Ctrl-C during it is a KeyboardInterrupt (the runner's
    'nothing was written')."""
    from gcs_magcal.session.flight_live import wait_for_disarm

    vehicle = SimVehicle("ardupilot", motion="still", speed=1.0)
    port = vehicle.listen_tcp("127.0.0.1", 0)
    vehicle.armed = True
    said: list[str] = []
    with vehicle, open_link(f"tcp:127.0.0.1:{port}", heartbeat_timeout_s=5.0) as link:
        threading.Timer(2.5, setattr, (vehicle, "armed", False)).start()
        start = time.monotonic()
        wait_for_disarm(link, said.append, poll_s=1.5)
        assert time.monotonic() - start >= 2.0
        assert said[0].startswith("waiting for disarm to write") and said[-1] == "the vehicle is disarmed"
        vehicle.armed = True
        said.clear()
        threading.Timer(1.5, _thread.interrupt_main).start()
        with pytest.raises(KeyboardInterrupt):
            wait_for_disarm(link, said.append, poll_s=1.5)
        assert said == ["waiting for disarm to write … (land and disarm; Ctrl-C leaves the vehicle untouched)"]


@pytest.mark.parametrize("autopilot, names", [
    ("ardupilot", ["COMPASS_MOT", "COMPASS_MOT2", "COMPASS_MOT3"]),
    # PX4's compensation is added to the raw reading: the check after the write needs the current
    ("px4", ["CAL_MAG1_xCOMP", "CAL_MAG0_xCOMP"]),
])
def test_demo_flight_end_to_end(tmp_path, capsys, autopilot, names):
    code = main(["demo", "--flight", "--autopilot", autopilot, "--speed", str(SPEED), "--sessions-dir",
                 str(tmp_path)])
    out = capsys.readouterr().out
    assert code == 0, out[-3000:]
    assert "it flies its scripted flight" in out
    assert "uploaded: yes, verified: yes" in out
    table = out[out.index("motor compensation found vs the simulator's:"):]
    rows = table.splitlines()[1:1 + len(names)]
    assert [r.split()[1] for r in rows] == names
    off_pct = [float(r.rsplit("(", 1)[1].split(" %")[0]) for r in rows]
    assert min(off_pct) < 10.0  # the strongest interference (~7-9 mG/A) is found to a few %


def test_flight_refuses_the_options_it_cannot_combine(capsys):
    assert main(["calibrate", "tcp:127.0.0.1:9", "--flight", "--onboard"]) == int(ExitCode.INPUT)
    assert "--flight cannot be combined" in capsys.readouterr().err


def test_flight_watch_keeps_the_body_rates_for_the_gyro_heading():
    """The live state carries the gyros (ATTITUDE rollspeed…, vehicle time) as replay reads them
    from a log; once ATTITUDE_QUATERNION arrives its rates are the ones kept."""
    from pymavlink.dialects.v20 import ardupilotmega as mav

    from gcs_magcal.session.flight_live import FlightWatch

    watch = FlightWatch("ardupilot", {})
    for i in range(3):
        watch.observe(mav.MAVLink_attitude_message(1000 + 100 * i, 0.1, 0.0, 0.5, 0.01, 0.02, 0.3), None)
    rates = watch.state().body_rate
    assert rates is not None
    np.testing.assert_allclose(rates.time_s, [1.0, 1.1, 1.2])
    np.testing.assert_allclose(rates.values[0], [0.01, 0.02, 0.3], rtol=1e-6)
    watch.observe(mav.MAVLink_attitude_quaternion_message(1300, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -0.2), None)
    watch.observe(mav.MAVLink_attitude_message(1400, 0.1, 0.0, 0.5, 0.01, 0.02, 0.3), None)
    rates = watch.state().body_rate
    np.testing.assert_allclose(rates.time_s, [1.3])
    np.testing.assert_allclose(rates.values[0], [0.0, 0.0, -0.2], rtol=1e-6)
