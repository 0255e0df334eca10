"""The mavsdk backend (real libmavsdk) against the simulated vehicle over UDP on loopback."""

from __future__ import annotations

import time

import numpy as np
import pytest
from link_peers import free_udp_port

from gcs_magcal.calibration import Calibration
from gcs_magcal.errors import LinkError
from gcs_magcal.firmware import MagDecoder
from gcs_magcal.link import open_link
from gcs_magcal.link.samples import stream_samples
from gcs_magcal.sim import SimVehicle


def _samples(link, n: int, timeout_s: float = 10.0) -> dict[int, list]:
    params = link.params.fetch_all()
    stream = stream_samples(link, MagDecoder(link.firmware, params), rate_hz=25.0)
    out: dict[int, list] = {}
    deadline = time.monotonic() + timeout_s
    with stream:
        while time.monotonic() < deadline and (len(out) < 2 or min(len(v) for v in out.values()) < n):
            for s in stream.poll(0.2):
                out.setdefault(s.instance, []).append(s)
    return out


def _on_sphere(sim: SimVehicle, samples: dict[int, list]) -> None:
    """A gauss/mG slip in MAVSDK's fields would put samples 1000× off the true sphere."""
    for spec in sim.truth["compasses"]:
        if spec["instance"] not in samples:
            continue
        cal = Calibration(np.array(spec["calibration"]["offset_ut"]), np.array(spec["calibration"]["matrix"]),
                          spec["calibration"]["field_strength_ut"])
        raw = np.array([s.raw_ut for s in samples[spec["instance"]]])
        assert np.abs(np.linalg.norm(cal.correct(raw), axis=1) - cal.field_strength).max() < 3.0


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_mavsdk_backend_streams_and_sets_parameters(autopilot: str, tmp_path) -> None:
    with SimVehicle(autopilot, seed=12, motion="tumble") as sim:
        port = free_udp_port()
        sim.add_udp_out("127.0.0.1", port)
        sim.start()
        with open_link(f"udpin://127.0.0.1:{port}", backend="mavsdk", heartbeat_timeout_s=5,
                       tlog_path=tmp_path / "mavsdk.tlog") as link:
            assert link.autopilot == autopilot and link.target_system == 1
            assert any("SCALED_IMU2" in text for text in link.limitations)
            samples = _samples(link, 15)
            assert {0, 1} <= set(samples)  # compass 0 via the telemetry plugin, compass 1 via MavlinkDirect
            _on_sphere(sim, samples)
            assert link.units == ({"scaled_imu": "gauss"} if autopilot == "px4" else {"raw_imu": "mG"})
            if autopilot == "px4":
                assert link.params.cache["CAL_MAG0_ID"] == sim.params["CAL_MAG0_ID"]
                result = link.params.set("CAL_MAG0_PRIO", 75)  # INT32, bytewise on the wire (MAVSDK's job)
                assert result.state == "confirmed" and sim.params["CAL_MAG0_PRIO"] == 75
                unknown = link.params.set("CAL_MAG9_XOFF", 0.1)
                assert unknown.state in ("unknown", "refused")
            else:
                result = link.params.set("COMPASS_OFS2_Y", 33.5)
                assert result.state == "confirmed" and sim.params["COMPASS_OFS2_Y"] == pytest.approx(33.5)
        # The session tlog of this backend replays like any other, calibration included.
        replay = open_link(str(tmp_path / "mavsdk.tlog"))
        assert replay.autopilot == autopilot
        decoder = MagDecoder(replay.firmware, replay.params.fetch_all())
        replayed: dict[int, list] = {}
        for s in stream_samples(replay, decoder):
            if s.calibration_known:
                replayed.setdefault(s.instance, []).append(s)
        assert {0, 1} <= set(replayed)
        _on_sphere(sim, replayed)


def test_mavsdk_timeout_names_the_url() -> None:
    url = f"udpin://127.0.0.1:{free_udp_port()}"
    with pytest.raises(LinkError, match="heard nothing") as err:
        open_link(url, backend="mavsdk", heartbeat_timeout_s=0.5)
    assert url in str(err.value)
