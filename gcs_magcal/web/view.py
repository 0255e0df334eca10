"""The live page as a view: an observer of the session's :class:`~gcs_magcal.session.status.LiveStatus`,
with the terminal view's interface (``start``, ``update``, ``stop``; a context manager).

``update`` (the session's thread, ~10 times a second while collecting and at every state
change) stores the snapshot, lets the :class:`~gcs_magcal.web.speech.Announcer` decide what to
say, and wakes the server; the document itself is built on the server's thread, only when a
page or ``GET /status`` asks for it. A page's "stop" sets ``stop_request`` (the runner stops
collecting, as for Enter) only while collecting; nothing a page does writes to the vehicle.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Callable
from typing import IO, Any

from gcs_magcal.report import wrap
from gcs_magcal.session.status import LiveStatus
from gcs_magcal.web.bind import WebBind, new_token, page_url, qr_text
from gcs_magcal.web.document import page_state, status_document
from gcs_magcal.web.speech import Announcer, Utterance


class WebView:
    """Serves the page at ``bind`` for as long as it runs (see the module docstring).

    ``token``: None makes one when the address needs it (a LAN bind); ``""`` never uses one.
    """

    def __init__(self, bind: WebBind, *, out: IO[str] | None = None, stop_request: threading.Event | None = None,
                 token: str | None = None, qr: bool = True, clock: Callable[[], float] = time.monotonic) -> None:
        self.bind = bind
        self.out = out or sys.stdout
        self.stop_request = stop_request
        self.token = (new_token() if bind.needs_token else None) if token is None else (token or None)
        self.qr = qr
        self.clock = clock
        self.url = ""
        self._lock = threading.Lock()
        self._status: LiveStatus | None = None
        self._seq = 0
        self._published: float | None = None  # wall time of the newest update (the latency benchmark)
        self._doc: tuple[int, dict[str, Any]] | None = None
        self._announcer = Announcer()
        self._speech: Utterance | None = None
        self.server: Any = None

    # -- the view interface --------------------------------------------------------------------
    def start(self) -> WebView:
        if self.server is not None:
            return self
        from gcs_magcal.web.server import WebServer

        self.server = WebServer(self.bind.host, self.bind.port, self.document, token=self.token,
                                on_stop=self._page_asked_stop).start()
        self.url = page_url(self.bind, self.server.port, self.token)
        lines = [f"coach page: {self.url}"]
        if self.token:
            lines += wrap("open it on a phone on the same network (scan the code); without its token the "
                          "page gets nothing", "  ", "  ")
            if self.qr:
                lines.append(qr_text(self.url))
        print("\n".join(lines), file=self.out, flush=True)
        return self

    def update(self, status: LiveStatus) -> None:
        state = page_state(status)
        with self._lock:
            self._status = status
            self._seq += 1
            self._published = time.time()
            said = self._announcer.observe(status, state, self.clock())
            if said is not None:
                self._speech = said
        if self.server is not None:
            self.server.publish()

    def stop(self) -> None:
        server, self.server = self.server, None
        if server is not None:
            server.wait_sent(self._seq)
            server.close()

    def __enter__(self) -> WebView:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- for the server ------------------------------------------------------------------------
    def document(self) -> tuple[int, str]:
        """(sequence number, JSON text) of the newest status; the speech's age is of now."""
        with self._lock:
            seq, status, speech, published = self._seq, self._status, self._speech, self._published
            cached = self._doc
        if cached is None or cached[0] != seq:
            cached = (seq, status_document(status, seq, published=published))
            with self._lock:
                self._doc = cached
        doc = dict(cached[1])
        if speech is not None:
            doc["speech"] = {"id": speech.id, "text": speech.text, "kind": speech.kind,
                             "age_s": round(self.clock() - speech.at_s, 2)}
        return seq, json.dumps(doc, separators=(",", ":"), ensure_ascii=False)

    def _page_asked_stop(self) -> None:
        with self._lock:
            collecting = page_state(self._status) == "collecting"
        if collecting and self.stop_request is not None:
            self.stop_request.set()

    @property
    def pages(self) -> int:
        return 0 if self.server is None else self.server.pages
