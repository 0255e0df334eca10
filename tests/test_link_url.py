"""Connection strings: pymavlink and MAVSDK spellings, serial devices, tlogs, clear errors."""

from __future__ import annotations

import pytest

from gcs_magcal.errors import InputError
from gcs_magcal.link.url import DEFAULT_BAUD, parse_url


@pytest.mark.parametrize(("url", "kind", "host", "port"), [
    ("udpin:0.0.0.0:14550", "udpin", "0.0.0.0", 14550),
    ("udpin::14550", "udpin", "0.0.0.0", 14550),
    ("udp:127.0.0.1:14550", "udpin", "127.0.0.1", 14550),  # pymavlink's old spelling of udpin
    ("udpout:192.168.4.1:14555", "udpout", "192.168.4.1", 14555),
    ("tcp:127.0.0.1:5760", "tcp", "127.0.0.1", 5760),
    ("tcpin:0.0.0.0:5762", "tcpin", "0.0.0.0", 5762),
    ("udpin://0.0.0.0:14540", "udpin", "0.0.0.0", 14540),
    ("udpout://10.0.0.2:14540", "udpout", "10.0.0.2", 14540),
    ("tcp://127.0.0.1:5760", "tcp", "127.0.0.1", 5760),
    ("tcpout://127.0.0.1:5760", "tcp", "127.0.0.1", 5760),
    ("tcpin://:5760", "tcpin", "0.0.0.0", 5760),
])
def test_network_urls(url: str, kind: str, host: str, port: int) -> None:
    ep = parse_url(url)
    assert (ep.kind, ep.host, ep.port) == (kind, host, port) and ep.is_network


@pytest.mark.parametrize(("url", "baud", "device", "expect_baud"), [
    ("/dev/ttyACM0", None, "/dev/ttyACM0", DEFAULT_BAUD),
    ("/dev/ttyUSB0", 57600, "/dev/ttyUSB0", 57600),
    ("/dev/ttyUSB0,921600", None, "/dev/ttyUSB0", 921600),
    ("serial:///dev/ttyACM0:57600", None, "/dev/ttyACM0", 57600),
    ("serial:///dev/ttyACM0", 115200, "/dev/ttyACM0", 115200),
    ("COM3", 57600, "COM3", 57600),
])
def test_serial_devices(url: str, baud: int | None, device: str, expect_baud: int) -> None:
    ep = parse_url(url, baud)
    assert (ep.kind, ep.device, ep.baud) == ("serial", device, expect_baud)


def test_tlog_and_mavsdk_spelling() -> None:
    assert parse_url("flights/session.tlog").kind == "tlog"
    assert parse_url("tcp:127.0.0.1:5760").mavsdk_url() == "tcpout://127.0.0.1:5760"
    assert parse_url("udpin::14540").mavsdk_url() == "udpin://0.0.0.0:14540"
    assert parse_url("/dev/ttyUSB0", 57600).mavsdk_url() == "serial:///dev/ttyUSB0:57600"


@pytest.mark.parametrize(("url", "why"), [
    ("", "empty"),
    ("http://example.com:80", "unknown scheme 'http'"),
    ("udpin:0.0.0.0:99999", "port '99999'"),
    ("udpin:0.0.0.0:", "port ''"),
    ("tcp::5760", "needs the vehicle's host"),
    ("serial://", "no serial device"),
    ("/dev/ttyUSB0,fast", "baud rate 'fast'"),
    ("vehicle", "neither"),
])
def test_bad_urls_name_the_problem(url: str, why: str) -> None:
    with pytest.raises(InputError, match="Cannot use connection string") as err:
        parse_url(url)
    assert why in str(err.value)
    assert "tcp:127.0.0.1:5760" in err.value.hint
