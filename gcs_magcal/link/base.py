"""What every link offers, whatever carries it (live pymavlink, a tlog replay, MAVSDK).

A :class:`Link` owns the dispatch of received messages to :class:`Subscription` queues, so
callers never share a receive loop: each asks for the message types it needs and reads its
own bounded queue. The session code sees only this interface (MAVSDK's split of transport
from capabilities): ``send``, ``subscribe``, ``params``, ``set_message_rate``/``restore_rates``,
``command_long``, ``lost``, ``close``.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

MAV_RESULT_IN_PROGRESS = mavlink2.MAV_RESULT_IN_PROGRESS

def describe_heartbeat_source(msg: Any) -> str:
    """'a ground station (system 255)' / 'a companion computer (system 1, component 191)' …"""
    if msg.type == mavlink2.MAV_TYPE_GCS:
        what = "a ground station"
    elif msg.type == mavlink2.MAV_TYPE_ONBOARD_CONTROLLER:
        what = "a companion computer"
    elif msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
        what = f"a non-autopilot component (MAV_TYPE {msg.type})"
    else:
        what = f"a peripheral (MAV_TYPE {msg.type})"
    src = msg.get_srcSystem(), msg.get_srcComponent()
    return f"{what} (system {src[0]}, component {src[1]})"


class Subscription:
    """A bounded FIFO of received messages of some types; when full the oldest is dropped.

    ``get(timeout_s)`` returns the next message or None when nothing arrived in time (or the
    link ended). ``dropped`` counts messages lost to overflow — a reader that falls behind
    loses old telemetry, never blocks the receiver.
    """

    def __init__(self, link: Link, types: set[str] | None, maxsize: int, any_system: bool) -> None:
        self._link = link
        self.types = frozenset(types) if types is not None else None
        self.any_system = any_system
        self._queue: collections.deque[Any] = collections.deque()
        self._maxsize = maxsize
        self._cond = threading.Condition()
        self.dropped = 0
        self.closed = False

    def offer_many(self, msgs: Iterable[Any]) -> None:
        """Queue ``msgs`` in order and wake the reader once (a live link's read burst)."""
        with self._cond:
            queue = self._queue
            for msg in msgs:
                if len(queue) >= self._maxsize:
                    queue.popleft()
                    self.dropped += 1
                queue.append(msg)
            self._cond.notify()

    def pending(self) -> int:
        return len(self._queue)

    def get(self, timeout_s: float | None = None) -> Any | None:
        """Next message, or None after ``timeout_s`` (None = wait until one arrives or the link ends)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            with self._cond:
                if self._queue:
                    return self._queue.popleft()
                if self.closed or self._link.ended:
                    return None
            if not self._link.pump(self, deadline):
                with self._cond:
                    return self._queue.popleft() if self._queue else None

    def get_all(self, timeout_s: float | None = None) -> list[Any]:
        """Every message queued now, in order, after waiting up to ``timeout_s`` for the first
        (as :meth:`get`); [] when none came. One wake-up takes a whole read burst."""
        first = self.get(timeout_s)
        if first is None:
            return []
        with self._cond:
            batch = [first, *self._queue]
            self._queue.clear()
        return batch

    def wait(self, timeout_s: float) -> bool:
        """Block on this queue until a message is offered or ``timeout_s`` passes (live links)."""
        with self._cond:
            if not self._queue and not self.closed:
                self._cond.wait(timeout_s)
            return bool(self._queue)

    def close(self) -> None:
        self.closed = True
        self._link.unsubscribe(self)
        with self._cond:
            self._cond.notify_all()

    def __enter__(self) -> Subscription:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ParamAccess(Protocol):
    """What a link offers of the parameter protocol (:class:`gcs_magcal.link.params.ParamClient`
    implements it over MAVLink; the capability sits on the transport, not inside it)."""

    cache: dict[str, float]

    def fetch_all(self, timeout_s: float = 30.0) -> dict[str, float]: ...

    def read(self, names: Iterable[str], timeout_s: float = 5.0) -> dict[str, float | None]: ...

    def set(self, name: str, value: float, *, timeout_s: float = 5.0, retries: int = 3) -> Any: ...


class Link:
    """Base class of the pymavlink, tlog-replay and MAVSDK links (the pinned Link interface)."""

    url: str
    autopilot: str
    firmware: Any
    target_system: int
    target_component: int
    params: ParamAccess

    def __init__(self, url: str) -> None:
        self.url = url
        self.mav = mavlink2.MAVLink(None, srcSystem=255, srcComponent=mavlink2.MAV_COMP_ID_MISSIONPLANNER)
        self.target_system = 0
        self.target_component = 0
        self._subs: list[Subscription] = []
        self._listeners: list[Callable[[Any], None]] = []
        self._subs_lock = threading.Lock()
        self.ended = False  # a replay reached its end, or the link was closed

    # --- receiving -------------------------------------------------------------------------
    def subscribe(self, types: Iterable[str] | None = None, *, maxsize: int = 2000,
                  any_system: bool = False) -> Subscription:
        """A queue of the received messages whose type is in ``types`` (None = all).

        Only messages from the target system are delivered unless ``any_system``.
        """
        sub = Subscription(self, set(types) if types is not None else None, maxsize, any_system)
        with self._subs_lock:
            self._subs.append(sub)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        with self._subs_lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def add_listener(self, callback: Callable[[Any], None]) -> None:
        """Call ``callback(msg)`` for every message from the target system, in the receiver's thread."""
        self._listeners.append(callback)

    def dispatch(self, msg: Any) -> None:
        self.dispatch_many((msg,))

    def dispatch_many(self, msgs: Iterable[Any]) -> None:
        """Deliver received messages in order: each from the target to the listeners, then to
        every subscription that wants it, each woken once for the lot (not once a message)."""
        target, listeners = self.target_system, self._listeners
        batch = []
        for msg in msgs:
            from_target = msg.get_srcSystem() == target
            if from_target:
                for listener in listeners:
                    listener(msg)
            batch.append((msg, msg.get_type(), from_target))
        with self._subs_lock:
            subs = list(self._subs)
        for sub in subs:
            wanted = [msg for msg, kind, from_target in batch
                      if (from_target or sub.any_system) and (sub.types is None or kind in sub.types)]
            if wanted:
                sub.offer_many(wanted)

    def pump(self, sub: Subscription, deadline: float | None) -> bool:
        """Make progress for a reader of ``sub`` until its queue fills or ``deadline``.

        Live links receive in their own thread, so this just waits; a replay reads the file
        here. Returns False when no more messages can come in time.
        """
        remaining = None if deadline is None else deadline - time.monotonic()
        if remaining is not None and remaining <= 0:
            return False
        sub.wait(0.2 if remaining is None else min(remaining, 0.2))
        return True

    # --- sending ---------------------------------------------------------------------------
    def send(self, msg: Any) -> None:
        raise NotImplementedError

    def command_long(self, command: int, params: tuple[float, ...] = (0.0,) * 7, timeout_s: float = 3.0,
                     *, retries: int = 2) -> int | None:
        """Send COMMAND_LONG and return the COMMAND_ACK's MAV_RESULT, or None if none came.

        Resends (confirmation 1, 2 …) when no ACK arrives; an IN_PROGRESS ACK stops resending
        and waits for the final result.
        """
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        deadline = time.monotonic() + timeout_s
        attempt_s = timeout_s / (retries + 1)
        with self.subscribe({"COMMAND_ACK"}) as acks:
            confirmation = 0
            in_progress = False
            while time.monotonic() < deadline:
                if not in_progress:
                    self.send(self.mav.command_long_encode(self.target_system, self.target_component,
                                                           command, confirmation, *p))
                    confirmation = min(confirmation + 1, 255)
                attempt_end = min(deadline, time.monotonic() + attempt_s)
                while (left := attempt_end - time.monotonic()) > 0:
                    ack = acks.get(left)
                    if ack is None or ack.command != command:
                        continue
                    if ack.result == MAV_RESULT_IN_PROGRESS:
                        in_progress = True
                        attempt_end = deadline
                        continue
                    return int(ack.result)
                if self.ended:
                    break
        return None

    def set_message_rate(self, msg_id: int, rate_hz: float) -> bool:
        raise NotImplementedError

    def restore_rates(self) -> None:
        raise NotImplementedError

    @property
    def lost(self) -> bool:
        return False

    def close(self) -> None:
        self.ended = True
        with self._subs_lock:
            subs = list(self._subs)
        for sub in subs:
            with sub._cond:
                sub._cond.notify_all()

    def __enter__(self) -> Link:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
