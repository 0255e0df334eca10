"""The simulated vehicle's wires: TCP listen, UDP out/in, a pseudo-terminal, and a faulty wire.

Every transport is a non-blocking file descriptor the vehicle's single loop selects on
(``fileno``, ``read`` → bytes or None when closed, ``write``). :class:`FaultyWire` sits between
the MAVLink encoder and a transport and damages whole frames as a bad radio does: loss,
duplication, reordering (a frame held back behind the next one), delay, and a link drop.
All fault times are sim seconds.
"""

from __future__ import annotations

import collections
import errno
import os
import random
import socket
import termios
import tty
from dataclasses import dataclass, field

MAX_BACKLOG_BYTES = 1 << 20  # a stalled reader loses new frames beyond this, as a full radio buffer does
_REORDER_HOLD_S = 0.05


@dataclass(frozen=True)
class FaultConfig:
    """Probabilities per frame (loss, duplicate, reorder, lose_param_echo), delay in sim seconds."""

    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay_s: float = 0.0
    lose_param_echo: float = 0.0
    refuse_params: frozenset[str] = field(default_factory=frozenset)

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder", "lose_param_echo"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"fault {name} must be a probability in [0, 1], not {value}")
        if self.delay_s < 0.0:
            raise ValueError(f"fault delay_s must be ≥ 0, not {self.delay_s}")
        object.__setattr__(self, "refuse_params", frozenset(self.refuse_params))


class FaultyWire:
    """Frames in (``send``), frames out when due (``due``), damaged per :class:`FaultConfig`."""

    def __init__(self, faults: FaultConfig, rng: random.Random) -> None:
        self.faults = faults
        self.rng = rng
        self.down_until_s = -1.0
        self._delayed: collections.deque[tuple[float, bytes]] = collections.deque()
        self._held: tuple[float, bytes] | None = None

    def is_down(self, now_s: float) -> bool:
        return now_s < self.down_until_s

    def send(self, frame: bytes, now_s: float) -> None:
        f = self.faults
        if self.is_down(now_s) or (f.loss and self.rng.random() < f.loss):
            return
        copies = 2 if f.duplicate and self.rng.random() < f.duplicate else 1
        if f.reorder and self._held is None and self.rng.random() < f.reorder:
            self._held = (now_s, frame)
            return
        for _ in range(copies):
            self._delayed.append((now_s + f.delay_s, frame))
        if self._held is not None:
            self._delayed.append((now_s + f.delay_s, self._held[1]))
            self._held = None

    def due(self, now_s: float) -> list[bytes]:
        if self._held is not None and now_s - self._held[0] > _REORDER_HOLD_S:
            self._delayed.append((now_s + self.faults.delay_s, self._held[1]))
            self._held = None
        out = []
        while self._delayed and self._delayed[0][0] <= now_s:
            frame = self._delayed.popleft()[1]
            if not self.is_down(now_s):
                out.append(frame)
        return out

    def next_due_s(self) -> float | None:
        times = [self._delayed[0][0]] if self._delayed else []
        if self._held is not None:
            times.append(self._held[0] + _REORDER_HOLD_S)
        return min(times) if times else None


class _Stream:
    """A connected byte stream (TCP client, pty master) with an output backlog."""

    max_backlog_bytes = MAX_BACKLOG_BYTES

    def __init__(self, fd_owner: socket.socket | int, label: str) -> None:
        self._owner = fd_owner
        self.label = label
        self._backlog = bytearray()

    def fileno(self) -> int:
        return self._owner if isinstance(self._owner, int) else self._owner.fileno()

    def write(self, data: bytes) -> None:
        if len(self._backlog) + len(data) > self.max_backlog_bytes:
            return
        self._backlog += data
        self.flush()

    def flush(self) -> None:
        while self._backlog:
            try:
                n = self._raw_write(bytes(self._backlog))
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._backlog.clear()
                return
            del self._backlog[:n]

    def _raw_write(self, data: bytes) -> int:
        raise NotImplementedError


class TcpConnection(_Stream):
    def __init__(self, sock: socket.socket, peer: tuple[str, int]) -> None:
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        super().__init__(sock, f"tcp:{peer[0]}:{peer[1]}")
        self.sock = sock

    def read(self) -> bytes | None:
        try:
            data = self.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            return None
        return data or None

    def _raw_write(self, data: bytes) -> int:
        return self.sock.send(data)

    def close(self) -> None:
        self.sock.close()


class TcpListener:
    """A listening TCP socket (like SITL's tcp:5760); each accepted client is a new link."""

    def __init__(self, host: str, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(4)
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.label = f"tcp:{host}:{self.port}"

    def fileno(self) -> int:
        return self.sock.fileno()

    def accept(self) -> TcpConnection | None:
        try:
            conn, peer = self.sock.accept()
        except (BlockingIOError, InterruptedError):
            return None
        return TcpConnection(conn, peer)

    def close(self) -> None:
        self.sock.close()


class UdpEndpoint:
    """UDP: either sending to a fixed address (``--out``) or replying to the last sender (listen)."""

    def __init__(self, bind: tuple[str, int], target: tuple[str, int] | None) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.target = target
        self.label = f"udpout:{target[0]}:{target[1]}" if target else f"udpin:{bind[0]}:{self.port}"

    def fileno(self) -> int:
        return self.sock.fileno()

    @property
    def active(self) -> bool:
        return self.target is not None

    def read(self) -> bytes | None:
        try:
            data, addr = self.sock.recvfrom(65536)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return b""
        except OSError:
            return b""
        if self.label.startswith("udpin"):
            self.target = addr
        return data

    def write(self, data: bytes) -> None:
        if self.target is None:
            return
        try:
            self.sock.sendto(data, self.target)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            pass  # nobody listening (yet), or the socket buffer is full: a lost datagram
        except OSError as err:
            if err.errno not in (errno.ENOBUFS, errno.EAGAIN):
                raise

    def flush(self) -> None:
        """Datagrams are never backlogged."""

    def close(self) -> None:
        self.sock.close()


class PtyEndpoint(_Stream):
    """A pseudo-terminal: the vehicle holds the master, the client opens ``device`` as a serial port."""

    max_backlog_bytes = 8192  # with no client attached, keep only a few frames (a real UART drops the rest)

    def __init__(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave, termios.TCSANOW)
        os.set_blocking(master, False)
        self.device = os.ttyname(slave)
        self._slave = slave  # kept open so the master never sees EIO before a client opens it
        super().__init__(master, f"serial:{self.device}")

    def read(self) -> bytes | None:
        try:
            return os.read(self.fileno(), 65536)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            return b""

    def _raw_write(self, data: bytes) -> int:
        return os.write(self.fileno(), data)

    def close(self) -> None:
        os.close(self.fileno())
        os.close(self._slave)
