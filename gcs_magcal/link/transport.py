"""Byte transports under the MAVLink link: UDP in/out, TCP client/server, serial (POSIX termios).

Each transport moves raw bytes only: ``recv(timeout_s) -> bytes`` (b"" when nothing arrived),
``send(data)``, ``reconnect() -> bool`` and ``close()``. Framing, signing and dispatch live in
:mod:`gcs_magcal.link.mavlink`. A transport that loses its peer (TCP EOF, a serial device
unplugged) reports it by raising :class:`TransportClosedError` from ``recv``/``send``; the link then
calls ``reconnect()`` while it keeps reporting ``lost``.
"""

from __future__ import annotations

import contextlib
import os
import select
import socket
import threading

from gcs_magcal.errors import LinkError
from gcs_magcal.link.url import Endpoint

_RECV_SIZE = 65536
_UDP_BURST = 256  # datagrams taken per recv


class TransportClosedError(Exception):
    """The peer went away (TCP EOF/reset, serial device gone)."""


class Transport:
    """Base: a thread-safe ``send``; ``recv`` is called from one receiver thread only."""

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint
        self._send_lock = threading.Lock()

    def recv(self, timeout_s: float) -> bytes:
        raise NotImplementedError

    def send(self, data: bytes) -> None:
        raise NotImplementedError

    def reconnect(self) -> bool:
        """Try once to re-establish the transport; True if it is usable again."""
        return True

    def close(self) -> None:
        raise NotImplementedError


def _wait_readable(fd: int | socket.socket, timeout_s: float) -> bool:
    try:
        ready, _, _ = select.select([fd], [], [], max(timeout_s, 0.0))
    except (OSError, ValueError):
        raise TransportClosedError from None
    return bool(ready)


class UdpTransport(Transport):
    """``udpin`` binds HOST:PORT and answers the last sender; ``udpout`` sends to HOST:PORT."""

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._peer: tuple[str, int] | None = None
        try:
            if endpoint.kind == "udpin":
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self._sock.bind((endpoint.host, endpoint.port))
            else:
                self._peer = (endpoint.host, endpoint.port)
        except OSError as exc:
            self._sock.close()
            raise LinkError(f"Cannot listen on UDP {endpoint.host}:{endpoint.port} ({exc.strerror}).",
                            hint="is another ground station already using this port?") from None

    def recv(self, timeout_s: float) -> bytes:
        """The datagrams waiting, joined (at most ``_UDP_BURST``): a frame never spans two, so
        the parser sees the same frames, and the receiver reads a burst per wake-up."""
        if not _wait_readable(self._sock, timeout_s):
            return b""
        chunks: list[bytes] = []
        while len(chunks) < _UDP_BURST and (not chunks or _wait_readable(self._sock, 0.0)):
            try:
                data, addr = self._sock.recvfrom(_RECV_SIZE)
            except ConnectionRefusedError:  # ICMP port unreachable from an earlier udpout send
                break
            except OSError:
                raise TransportClosedError from None
            chunks.append(data)
            if self.endpoint.kind == "udpin":
                self._peer = addr  # reply to whoever talks to us, like SITL's GCS port
        return b"".join(chunks)

    def send(self, data: bytes) -> None:
        if self._peer is None:
            return  # udpin before anyone spoke: nobody to answer yet
        with self._send_lock, contextlib.suppress(OSError):
            self._sock.sendto(data, self._peer)

    def close(self) -> None:
        self._sock.close()


class TcpTransport(Transport):
    """``tcp`` connects to a server (reconnects after a drop); ``tcpin`` serves one client at a time."""

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._sock: socket.socket | None = None
        self._server: socket.socket | None = None
        if endpoint.kind == "tcpin":
            self._server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                self._server.bind((endpoint.host, endpoint.port))
            except OSError as exc:
                self._server.close()
                raise LinkError(f"Cannot listen on TCP {endpoint.host}:{endpoint.port} ({exc.strerror}).",
                                hint="is the port already in use?") from None
            self._server.listen(1)
        elif not self._connect():
            raise LinkError(f"Cannot connect to TCP {endpoint.host}:{endpoint.port} ({self._last_error}).",
                            hint="is the vehicle or simulator listening there?")

    _last_error = ""

    def _connect(self) -> bool:
        try:
            sock = socket.create_connection((self.endpoint.host, self.endpoint.port), timeout=2.0)
        except OSError as exc:
            self._last_error = exc.strerror or str(exc)
            return False
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(None)
        self._sock = sock
        return True

    def _drop(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def recv(self, timeout_s: float) -> bytes:
        if self._sock is None:
            if self._server is None:
                raise TransportClosedError
            if not _wait_readable(self._server, timeout_s):
                return b""
            self._sock, _ = self._server.accept()
            return b""
        if not _wait_readable(self._sock, timeout_s):
            return b""
        try:
            data = self._sock.recv(_RECV_SIZE)
        except OSError:
            data = b""
        if not data:
            self._drop()
            if self._server is None:
                raise TransportClosedError
        return data

    def send(self, data: bytes) -> None:
        sock = self._sock
        if sock is None:
            return
        # On failure the receiver thread sees the EOF and handles the drop.
        with self._send_lock, contextlib.suppress(OSError):
            sock.sendall(data)

    def reconnect(self) -> bool:
        return self._server is not None or self._connect()

    def close(self) -> None:
        self._drop()
        if self._server is not None:
            self._server.close()


class SerialTransport(Transport):
    """A serial port (USB CDC, telemetry radio, a pty) in raw 8N1 mode via POSIX termios."""

    def __init__(self, endpoint: Endpoint) -> None:
        super().__init__(endpoint)
        self._fd: int | None = None
        if not self._open():
            raise LinkError(f"Cannot open serial device {endpoint.device} ({self._last_error}).",
                            hint="check the cable and the device name, and that you may use it (dialout group)")

    _last_error = ""

    def _open(self) -> bool:
        try:
            import termios
            import tty
        except ImportError:  # Windows: no termios
            self._last_error = "serial ports need a POSIX system here"
            return False
        try:
            fd = os.open(self.endpoint.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            self._last_error = exc.strerror or str(exc)
            return False
        try:
            tty.setraw(fd)
            attrs = termios.tcgetattr(fd)
            speed = getattr(termios, f"B{self.endpoint.baud}", None)
            if speed is not None:
                attrs[4] = attrs[5] = speed
            attrs[2] |= termios.CLOCAL | termios.CREAD
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except termios.error as exc:
            os.close(fd)
            self._last_error = str(exc)
            return False
        self._fd = fd
        return True

    def recv(self, timeout_s: float) -> bytes:
        if self._fd is None:
            raise TransportClosedError
        if not _wait_readable(self._fd, timeout_s):
            return b""
        try:
            data = os.read(self._fd, _RECV_SIZE)
        except BlockingIOError:
            return b""
        except OSError:  # EIO: device unplugged, or the pty's other side closed
            data = b""
        if not data:
            self.close()
            raise TransportClosedError
        return data

    def send(self, data: bytes) -> None:
        fd = self._fd
        if fd is None:
            return
        with self._send_lock:
            view = memoryview(data)
            while view:
                try:
                    view = view[os.write(fd, view):]
                except BlockingIOError:
                    select.select([], [fd], [], 0.1)
                except OSError:
                    return

    def reconnect(self) -> bool:
        return self._fd is not None or self._open()

    def close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)


def open_transport(endpoint: Endpoint) -> Transport:
    """The transport for a network or serial ``endpoint`` (LinkError if it cannot be opened)."""
    if endpoint.kind in ("udpin", "udpout"):
        return UdpTransport(endpoint)
    if endpoint.kind in ("tcp", "tcpin"):
        return TcpTransport(endpoint)
    if endpoint.kind == "serial":
        return SerialTransport(endpoint)
    raise ValueError(f"no byte transport for {endpoint.kind}")
