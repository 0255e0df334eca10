"""The live page's latency and the server's CPU: 3 compasses × 100 Hz, two pages open.

Run: python benchmarks/web_latency.py [--seconds 30] (writes benchmarks/results/web_latency.md)

One process holds the simulated ArduPilot (three compasses, real time, following the coach)
and a live session against it over loopback TCP, asking for 100 Hz per compass, with the web
page's view (:class:`gcs_magcal.web.view.WebView`) on 127.0.0.1. Two pages of one headless
Chromium (two windows) follow it, each recording, when it has drawn a status, the time and
the sample count of every compass it shows (the ``gcs-status`` event the page fires after
drawing).

**Latency** of a sample: from the session's reading of the batch that brought it off the link
(wall clock, the runner's subscription) to the first drawing, on a page, of a status that
counts it. It includes the runner's publishing pace (a status every 0.1 s), building the
document, the WebSocket and the page's drawing (maps, pictogram). Same clock for both ends
(one machine).

**CPU**: the server thread's user + system time (``/proc/self/task/TID/stat``) plus the
view's own ``update`` on the session's thread (``time.thread_time``), over the wall time of
the measurement, as a share of one core. Chromium's own CPU is the phone's, not counted.

Targets (issue 21): p95 latency < 250 ms; the server's extra CPU with two pages < 5 % of a core.
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import sys
import threading
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from _machine import header  # noqa: E402

RESULTS = HERE / "results" / "web_latency.md"


def _thread_cpu_s(tid: int) -> float:
    tick = os.sysconf("SC_CLK_TCK")
    with open(f"/proc/self/task/{tid}/stat", encoding="ascii") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / tick


class _Recording:
    """Wraps the runner's subscription: the wall time each batch was read, and the sample count
    of each compass once it was handled (read back at the next batch)."""

    def __init__(self, sub: Any, runner: Any) -> None:
        self.sub, self.runner = sub, runner
        self.batches: list[tuple[float, tuple[int, ...]]] = []
        self._pending: float | None = None

    def _counts(self) -> tuple[int, ...]:
        session = self.runner.session
        return tuple(t.coverage.n_seen for _, t in sorted(session.tracks.items()))

    def get_all(self, *args: Any, **kwargs: Any) -> Any:
        if self._pending is not None:
            self.batches.append((self._pending, self._counts()))
        batch = self.sub.get_all(*args, **kwargs)
        self._pending = time.time() if batch else None
        return batch

    def __getattr__(self, name: str) -> Any:
        return getattr(self.sub, name)


def measure(seconds: float) -> dict[str, Any]:
    from web_support import as_phone, drawn, phone_browser, wait_until  # the browser of tests/test_web_browser.py

    from gcs_magcal.session.machine import SessionConfig
    from gcs_magcal.session.runner import LiveOptions, SessionRunner
    from gcs_magcal.sim import SimVehicle
    from gcs_magcal.web.bind import WebBind
    from gcs_magcal.web.view import WebView

    sim = SimVehicle("ardupilot", seed=0, motion="follow", speed=1.0)
    port = sim.listen_tcp("127.0.0.1", 0)
    stop = threading.Event()
    view = WebView(WebBind("127.0.0.1", 0), out=io.StringIO(), stop_request=stop)
    update_cpu = [0.0]
    plain_update = view.update

    def timed_update(status: Any) -> None:
        t0 = time.thread_time()
        plain_update(status)
        update_cpu[0] += time.thread_time() - t0

    view.update = timed_update  # type: ignore[method-assign]
    recording: dict[str, _Recording] = {}

    class Runner(SessionRunner):
        def _collect_loop(self, sub: Any, source: Any) -> None:
            recording["r"] = _Recording(sub, self)
            super()._collect_loop(recording["r"], source)

    def pilot(advice: Any) -> None:
        if advice.target_q is not None:
            sim.set_target_attitude(advice.target_q)

    import tempfile

    with sim, view, tempfile.TemporaryDirectory() as tmp:
        options = LiveOptions(url=f"tcp:127.0.0.1:{port}", config=SessionConfig(), yes=False, rate_hz=100.0,
                              sessions_dir=Path(tmp))
        runner = Runner(options, out=io.StringIO(), views=[], advice_observers=[pilot], session_views=[view],
                        stop_request=stop, prompt=lambda _q: False)
        driver = phone_browser()
        try:
            driver.get(view.url)
            first = driver.current_window_handle
            driver.switch_to.new_window("window")
            as_phone(driver)
            driver.get(view.url)
            second = driver.current_window_handle
            result: dict[str, Any] = {}
            thread = threading.Thread(target=lambda: result.setdefault("r", runner.run()), daemon=True)
            thread.start()
            assert wait_until(lambda: view.server.pages >= 2 and "r" in recording
                              and len(recording["r"].batches) > 10, 60), "the pages or the session did not start"
            tid = view.server.native_thread_id
            cpu0, upd0, wall0, n0 = _thread_cpu_s(tid), update_cpu[0], time.monotonic(), len(recording["r"].batches)
            t_start = time.time()
            time.sleep(seconds)
            cpu1, upd1, wall1 = _thread_cpu_s(tid), update_cpu[0], time.monotonic()
            t_end = time.time()
            batches = [b for b in recording["r"].batches[n0:] if t_start <= b[0] <= t_end - 1.0]
            pages = {}
            for name, handle in (("first", first), ("second", second)):
                driver.switch_to.window(handle)
                pages[name] = drawn(driver)
            stop.set()
            thread.join(120)
        finally:
            driver.quit()
    rates = [c.rate_hz for c in runner.status().compasses]
    latencies: dict[str, list[float]] = {}
    for name, log in pages.items():
        shown = [(d["t"] / 1000.0, d["samples"]) for d in log if d["state"] == "collecting"]
        out = []
        for t, counts in batches:
            drawn_at = next((when for when, samples in shown if when >= t and len(samples) == len(counts)
                             and all(s >= c for s, c in zip(samples, counts, strict=True))), None)
            if drawn_at is not None:
                out.append((drawn_at - t) * 1000.0)
        latencies[name] = out
    wall = wall1 - wall0
    return {"latencies": latencies, "batches": len(batches), "rates_hz": rates, "wall_s": wall,
            "server_cpu_s": cpu1 - cpu0, "update_cpu_s": upd1 - upd0,
            "cpu_share": (cpu1 - cpu0 + upd1 - upd0) / wall}


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=30.0, help="measurement time (default 30)")
    args = parser.parse_args()
    m = measure(args.seconds)
    everything = [v for values in m["latencies"].values() for v in values]
    rows = [f"| {name} page | {len(v)} | {statistics.median(v):.0f} ms | {_pct(v, 0.95):.0f} ms | {max(v):.0f} ms |"
            for name, v in m["latencies"].items()]
    rows.append(f"| both | {len(everything)} | {statistics.median(everything):.0f} ms | "
                f"{_pct(everything, 0.95):.0f} ms | {max(everything):.0f} ms |")
    p95 = _pct(everything, 0.95)
    text = header("Live page: latency and server CPU", f"python benchmarks/web_latency.py --seconds {args.seconds:g}")
    text += (f"Simulated ArduPilot, three compasses streaming at "
             f"{', '.join(f'{r:.0f}' for r in m['rates_hz'])} Hz (asked: 100 Hz each), real time, one "
             f"session in this process; two pages in one headless Chromium; {m['wall_s']:.0f} s measured, "
             f"{m['batches']} batches of samples read.\n\n"
             "Latency: from the session reading a batch of samples off the link to a page's drawing of "
             "a status that counts them.\n\n"
             "| page | batches | median | p95 | max |\n|---|---|---|---|---|\n" + "\n".join(rows) + "\n\n"
             f"Server CPU: {m['server_cpu_s']:.2f} s on the server's thread + {m['update_cpu_s']:.2f} s in the "
             f"view's `update` on the session's thread, in {m['wall_s']:.1f} s: "
             f"**{m['cpu_share'] * 100:.1f} % of one core** with two pages open.\n\n"
             f"Targets (issue 21): p95 < 250 ms — {'met' if p95 < 250 else 'NOT met'} ({p95:.0f} ms); "
             f"CPU < 5 % of a core — {'met' if m['cpu_share'] < 0.05 else 'NOT met'} "
             f"({m['cpu_share'] * 100:.1f} %).\n")
    RESULTS.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
