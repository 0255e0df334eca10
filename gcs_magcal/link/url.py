"""Connection strings: pymavlink's and MAVSDK's spellings, parsed into one :class:`Endpoint`.

Accepted (``HOST`` may be empty for the ``*in`` forms, meaning all interfaces):

=============================  ===========================================================
``udpin:HOST:PORT``            listen for UDP (``udpin://HOST:PORT`` likewise); replies go
                               to the last sender — how SITL and companions talk to a GCS
``udpout:HOST:PORT``           send UDP to the vehicle and read its replies
                               (``udpout://``; ``udp:`` is pymavlink's old ``udpin``)
``tcp:HOST:PORT``              connect to a TCP server (``tcp://``, ``tcpout://``)
``tcpin:HOST:PORT``            accept one TCP client (``tcpin://``)
``/dev/ttyACM0`` + ``baud``    a serial device (``/dev/ttyUSB0,57600``, ``COM3``,
                               ``serial:///dev/ttyACM0:57600``)
``FILE.tlog``                  replay a recording
=============================  ===========================================================
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from gcs_magcal.errors import InputError

Kind = Literal["udpin", "udpout", "tcp", "tcpin", "serial", "tlog"]

DEFAULT_BAUD = 115200

_EXAMPLES = "udpin:0.0.0.0:14550, udpout:127.0.0.1:14550, tcp:127.0.0.1:5760, /dev/ttyACM0 with --baud, " \
    "serial:///dev/ttyACM0:57600 or a .tlog file"

_PREFIX_KIND: dict[str, Kind] = {
    "udpin": "udpin", "udp": "udpin", "udpout": "udpout",
    "tcp": "tcp", "tcpout": "tcp", "tcpin": "tcpin",
}


@dataclass(frozen=True)
class Endpoint:
    """Where the vehicle is: ``kind`` plus host/port (network) or device/baud (serial) or path (tlog)."""

    url: str
    kind: Kind
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @property
    def is_network(self) -> bool:
        return self.kind in ("udpin", "udpout", "tcp", "tcpin")

    def mavsdk_url(self) -> str:
        """The same endpoint in MAVSDK's spelling (``udpin://``, ``tcpout://``, ``serial://``)."""
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        if self.kind == "tlog":
            raise InputError(f"MAVSDK cannot replay a recording ({self.url}).",
                             hint="use the default pymavlink backend for .tlog files")
        scheme = {"udpin": "udpin", "udpout": "udpout", "tcp": "tcpout", "tcpin": "tcpin"}[self.kind]
        host = self.host or "0.0.0.0"
        return f"{scheme}://{host}:{self.port}"


def _bad(url: str, why: str) -> InputError:
    return InputError(f"Cannot use connection string {url!r}: {why}.", hint=f"examples: {_EXAMPLES}")


def _port(url: str, text: str) -> int:
    if not text.isdigit() or not 0 < int(text) < 65536:
        raise _bad(url, f"port {text!r} is not a number from 1 to 65535")
    return int(text)


def _baud(url: str, text: str) -> int:
    if not text.isdigit() or int(text) <= 0:
        raise _bad(url, f"baud rate {text!r} is not a positive number")
    return int(text)


def parse_url(url: str, baud: int | None = None) -> Endpoint:
    """Parse a pymavlink or MAVSDK connection string; ``baud`` applies to serial devices only.

    Raises :class:`InputError` naming what is wrong for anything else.
    """
    text = url.strip()
    if not text:
        raise _bad(url, "it is empty")
    if text.lower().endswith(".tlog"):
        return Endpoint(url, "tlog", device=text)
    if text.startswith("serial://"):
        dev_baud = text[len("serial://"):]
        device, sep, rate = dev_baud.rpartition(":")
        if not sep or not rate.isdigit():  # serial:///dev/ttyACM0 without a baud rate
            device, rate = dev_baud, ""
        if not device:
            raise _bad(url, "no serial device after serial://")
        return Endpoint(url, "serial", device=device, baud=_baud(url, rate) if rate else (baud or DEFAULT_BAUD))
    m = re.fullmatch(r"([a-z]+):(?://)?(\[[^\]]*\]|[^:]*):(\d*)", text)
    if m:
        scheme, host, port = m.groups()
        kind = _PREFIX_KIND.get(scheme)
        if kind is None:
            raise _bad(url, f"unknown scheme {scheme!r}")
        host = host.strip("[]")
        if not host and kind in ("udpout", "tcp"):
            raise _bad(url, f"{scheme} needs the vehicle's host address")
        return Endpoint(url, kind, host=host or "0.0.0.0", port=_port(url, port))
    if text.startswith(("/", "COM", "com")) or (re.fullmatch(r"[\w./\\-]+(,\d+)?", text) and "/" in text):
        device, _, rate = text.partition(",")
        return Endpoint(url, "serial", device=device, baud=_baud(url, rate) if rate else (baud or DEFAULT_BAUD))
    scheme = text.split(":", 1)[0]
    if ":" in text and scheme.isalpha() and scheme not in _PREFIX_KIND:
        raise _bad(url, f"unknown scheme {scheme!r}")
    raise _bad(url, "it is neither HOST:PORT with a udpin/udpout/tcp/tcpin prefix, a serial device nor a .tlog file")
