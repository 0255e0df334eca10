"""Where the page listens (``--web [HOST:PORT]``), whether it needs a token, and the URL to print.

The page binds to 127.0.0.1 (port 8765) unless an address is given. Any other address — a LAN
address, or 0.0.0.0 for every network — makes the page need a random token: the printed URL
(and its QR code) carries it, and a request without it gets 403. Loopback (127.0.0.1, ::1,
localhost) is this machine only, so it needs none.
"""

from __future__ import annotations

import argparse
import ipaddress
import secrets
import socket
from dataclasses import dataclass

DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8765
LOCAL_HOSTS = frozenset({"127.0.0.1", "localhost", "::1"})
_ANY = frozenset({"0.0.0.0", "::", ""})


@dataclass(frozen=True)
class WebBind:
    """An address to listen on; ``port`` 0 asks the system for a free one."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT

    @property
    def needs_token(self) -> bool:
        return self.host not in LOCAL_HOSTS

    def __str__(self) -> str:
        return f"[{self.host}]:{self.port}" if ":" in self.host else f"{self.host}:{self.port}"


def parse_bind(text: str) -> WebBind:
    """``HOST:PORT``, ``HOST``, ``:PORT`` or ``PORT`` (``[::]:8765`` for IPv6) → :class:`WebBind`."""
    text = text.strip()
    host, port = DEFAULT_HOST, str(DEFAULT_PORT)
    if text.startswith("["):
        host, _, rest = text[1:].partition("]")
        port = rest.lstrip(":") or port
    elif text.isdigit():
        port = text
    elif text.count(":") == 1:
        host, port = text.split(":")
        host = host or DEFAULT_HOST
    elif text:
        host = text
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: the port must be a number from 0 to 65535 (e.g. 0.0.0.0:8765)")
    if host != "localhost":
        try:
            ipaddress.ip_address(host)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r}: give an IP address of this machine and a port, "
                                             "e.g. 0.0.0.0:8765 (every network) or 127.0.0.1:8765") from None
    return WebBind(host, int(port))


def new_token() -> str:
    """A random token for a LAN page (96 bits, URL-safe)."""
    return secrets.token_urlsafe(12)


def lan_address() -> str:
    """This machine's address on its main network, for the printed URL of a 0.0.0.0 bind.

    A UDP socket "connected" to a documentation address asks the kernel for the route only: no
    packet is sent. Without a route, the host name's address (or 127.0.0.1)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))
            return str(s.getsockname()[0])
        except OSError:
            pass
    try:
        return socket.gethostbyname(socket.gethostname())
    except OSError:
        return DEFAULT_HOST


def page_url(bind: WebBind, port: int, token: str | None) -> str:
    """The URL a phone opens: the bound address (this machine's LAN one for 0.0.0.0), the port
    actually listened on, and the token when one is needed."""
    host = lan_address() if bind.host in _ANY else bind.host
    host = f"[{host}]" if ":" in host else host
    return f"http://{host}:{port}/" + (f"?token={token}" if token else "")


def qr_text(url: str) -> str:
    """The URL as a QR code in text (two modules per character cell, to fit 80 columns)."""
    import io

    import segno

    buf = io.StringIO()
    segno.make(url, error="m", boost_error=False).terminal(out=buf, compact=True, border=2)
    return buf.getvalue().rstrip("\n")
