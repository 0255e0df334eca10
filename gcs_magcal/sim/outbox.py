"""What a firmware module may do in answer to one incoming message (implemented by the vehicle)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, Protocol


class Outbox(Protocol):
    def reply(self, msg: Any) -> None:
        """Send to the link the request came from."""

    def broadcast(self, msg: Any) -> None:
        """Send to every active link (ArduPilot's PARAM_VALUE after a save)."""

    def broadcast_later(self, msg: Any, delay_s: float) -> None:
        """Send to every link after delay_s of sim time (ArduPilot's save thread, after the ACK)."""

    def reply_later(self, msg: Any, delay_s: float) -> None:
        """Send to the requesting link after delay_s of sim time (PX4's duplicate echo)."""

    def reply_stream(self, msgs: Iterable[Any]) -> None:
        """Queue a long answer (the parameter list) to be sent paced, not in one burst."""

    def statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT to every link."""
