"""Real headless Chromium (Debian's chromium + chromium-driver, driven by selenium) against a real
``gcs-magcal demo --web`` subprocess; shared by tests/test_web_browser.py, the screenshots of
docs/coach.md and benchmarks/web_latency.py.

    python tests/web_support.py --screenshots docs/images   # the three phone screenshots
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
PHONE = (390, 844)  # CSS pixels: a common phone's viewport

#: installed before the page's own script: every drawn status, as the page shows it
RECORDER = """
window.__drawn = [];
document.addEventListener("gcs-status", function (e) {
  var d = e.detail;
  window.__drawn.push({t: Date.now(), seq: d.seq, published: d.published, state: d.state,
    instruction: document.getElementById("instruction").textContent,
    lit: d.compasses.reduce(function (a, c) { return a + c.sections_lit; }, 0),
    samples: d.compasses.map(function (c) { return c.samples; }),
    scroll: document.documentElement.scrollWidth - window.innerWidth});
});
"""


def chromium_missing() -> str | None:
    """Why no browser test can run here (None: Chromium, its driver and selenium are installed)."""
    for program in ("chromium", "chromedriver"):
        if shutil.which(program) is None:
            return f"no {program} on the PATH (apt-get install chromium chromium-driver)"
    try:
        import selenium  # noqa: F401
    except ImportError:
        return "selenium is not installed (pip install -e '.[test]')"
    return None


def phone_browser(scale: float = 1.0, allow_host: str = "127.0.0.1") -> Any:
    """Headless Chromium with a 390×844 phone viewport; every host name resolves to nothing, so
    the page can load only what its own (IP-addressed) server serves."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = shutil.which("chromium") or "chromium"
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--no-first-run", "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--disable-default-apps", "--mute-audio",
                f"--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE {allow_host}",
                f"--window-size={PHONE[0]},{PHONE[1]}"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(options=opts, service=Service(shutil.which("chromedriver") or "chromedriver"))
    as_phone(driver, scale)
    return driver


def as_phone(driver: Any, scale: float = 1.0) -> None:
    """The current window as a 390×844 phone, recording what its page draws (per window)."""
    driver.execute_cdp_cmd("Emulation.setDeviceMetricsOverride",
                           {"width": PHONE[0], "height": PHONE[1], "deviceScaleFactor": scale, "mobile": True})
    driver.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument", {"source": RECORDER})


class DemoWeb:
    """``gcs-magcal demo --web BIND`` in a subprocess; every line it prints kept with its time."""

    def __init__(self, bind: str, sessions_dir: Path, *extra: str) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "80"}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "gcs_magcal.cli", "demo", "--web", bind, "--sessions-dir", str(sessions_dir),
             *extra], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=ROOT)
        self.lines: list[tuple[float, str]] = []  # (time.time(), line)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append((time.time(), line.rstrip("\n")))

    def wait_for(self, pattern: str, timeout_s: float = 60.0) -> re.Match[str]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for _, line in list(self.lines):
                if (m := re.search(pattern, line)) is not None:
                    return m
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"no line matching {pattern!r}:\n" + self.text())

    @property
    def url(self) -> str:
        return self.wait_for(r"coach page: (http://\S+)").group(1)

    def text(self) -> str:
        return "\n".join(line for _, line in self.lines)

    def instructions(self) -> list[tuple[float, str]]:
        """The instructions the terminal printed (plain mode: ``  → …``, wrapped lines rejoined)."""
        out: list[tuple[float, str]] = []
        following = False  # the line before was (part of) an instruction
        for t, line in list(self.lines):
            if line.startswith("  → "):
                out.append((t, line[4:]))
                following = True
            elif following and line.startswith("    ") and not line.startswith("     "):
                out[-1] = (out[-1][0], out[-1][1] + " " + line.strip())
            else:
                following = False
        return out

    def finish(self, timeout_s: float = 240.0) -> int:
        try:
            return self.proc.wait(timeout=timeout_s)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self._reader.join(5.0)


def drawn(driver: Any) -> list[dict[str, Any]]:
    return driver.execute_script("return window.__drawn || [];")


def wait_until(check: Callable[[], Any], timeout_s: float, every_s: float = 0.1) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if value := check():
            return value
        time.sleep(every_s)
    return None


def screenshots(folder: Path) -> None:
    """The page at three moments of a demo (start, half covered, verified), phone-sized (2× pixels)."""
    import tempfile

    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        demo = DemoWeb("127.0.0.1:0", Path(tmp), "--speed", "2")
        driver = phone_browser(scale=2.0)
        try:
            driver.get(demo.url)
            wait_until(lambda: any(d["state"] == "collecting" and d["lit"] > 0 for d in drawn(driver)), 60)
            time.sleep(1.0)
            driver.save_screenshot(str(folder / "web-start.png"))
            wait_until(lambda: (d := drawn(driver)) and d[-1]["lit"] >= 0.5 * 3 * 62, 120)
            driver.save_screenshot(str(folder / "web-half.png"))
            wait_until(lambda: (d := drawn(driver)) and d[-1]["state"] == "verified", 180)
            driver.save_screenshot(str(folder / "web-verified.png"))
        finally:
            driver.quit()
            demo.finish()


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--screenshots":
        screenshots(Path(sys.argv[2]))
    else:
        print(__doc__)
