"""The live page in a real headless Chromium (Debian's chromium + chromium-driver, via selenium)
following a real ``gcs-magcal demo --web`` from start to "verified", on a phone-sized viewport.

The demo listens on 127.0.0.2 — an address other than the default, so the page needs its
token, as on a LAN — and the browser resolves no host name at all: the page can load only
what the ground station serves. One demo run; each test judges one thing it showed. Skipped,
with the reason, where Chromium or its driver is not installed (.ci/run installs them).
"""

import contextlib
import dataclasses
import io
import subprocess
import urllib.error
import urllib.request

import pytest
from test_web_server import snapshot
from web_support import DemoWeb, chromium_missing, drawn, phone_browser, wait_until

from gcs_magcal.session.status import CompassResult
from gcs_magcal.web.bind import WebBind
from gcs_magcal.web.view import WebView

pytestmark = pytest.mark.timeout(400)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    reason = chromium_missing()
    if reason is not None:
        pytest.skip(f"no browser test: {reason}")
    demo = DemoWeb("127.0.0.2:0", tmp_path_factory.mktemp("sessions"), "--speed", "4")
    driver = None
    seen: dict = {"scroll": []}
    try:
        url = demo.url
        driver = phone_browser(allow_host="127.0.0.2")
        driver.get(url)
        assert wait_until(lambda: any(d["state"] == "collecting" for d in drawn(driver)), 60), demo.text()
        origin = url.split("/?")[0]
        # a wrong token, in a second tab, while the session runs
        main = driver.current_window_handle
        driver.switch_to.new_window("tab")
        driver.get(origin + "/?token=not-the-token")
        seen["wrong_token_page"] = driver.page_source
        driver.close()
        driver.switch_to.window(main)
        for path in ("/", "/status", "/static/app.js"):
            try:
                urllib.request.urlopen(origin + path + "?token=wrong", timeout=5)
                seen.setdefault("wrong_token_codes", []).append(200)
            except urllib.error.HTTPError as err:
                seen.setdefault("wrong_token_codes", []).append(err.code)
        seen["no_token_status"] = None
        try:
            urllib.request.urlopen(origin + "/status", timeout=5)
        except urllib.error.HTTPError as err:
            seen["no_token_status"] = err.code

        def verified() -> bool:
            seen["scroll"].append(driver.execute_script(
                "return document.documentElement.scrollWidth - window.innerWidth;"))
            return driver.find_element("id", "state").text == "verified"

        wait_until(verified, 240, every_s=0.5)
        seen["state"] = driver.find_element("id", "state").text
        seen["result"] = driver.find_element("id", "result").text
        seen["drawn"] = drawn(driver)
        seen["resources"] = driver.execute_script(
            "return performance.getEntriesByType('resource').map(function (e) { return e.name; });")
        seen["origin"] = origin
        with contextlib.suppress(subprocess.TimeoutExpired):
            demo.proc.wait(timeout=60)  # the demo ends by itself once verified
        # the wrong-token tab's 403s (its page and the icon a browser asks for) aside, and the page
        # trying to reconnect once the session has ended and the ground station closed the server
        seen["console"] = [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"
                           and not any(w in e.get("message", "") for w in ("not-the-token", "/favicon.ico"))
                           and not ("WebSocket" in e.get("message", "") and "ERR_CONNECTION_REFUSED" in
                                    e.get("message", "") and demo.proc.poll() is not None)]
    finally:
        if driver is not None:
            driver.quit()
        seen["exit"] = demo.finish()
        seen["terminal"] = demo.instructions()
        seen["text"] = demo.text()
    return seen


def test_the_demo_itself_succeeds(run):
    assert run["exit"] == 0, run["text"]


def test_the_page_loads_from_the_ground_station_alone(run):
    assert run["resources"], "the page fetched nothing (its assets, /cells, /status, /ws)"
    assert all(name.startswith(run["origin"]) for name in run["resources"]), run["resources"]
    assert not run["console"], run["console"]


def test_the_instruction_on_the_page_is_the_terminals_at_the_same_moment(run):
    page = [(d["t"] / 1000.0, d["instruction"]) for d in run["drawn"] if d["state"] == "collecting"]
    start = page[0][0] + 1.0
    terminal = [(t, text) for t, text in run["terminal"] if t > start and t < page[-1][0]]
    assert len(terminal) >= 3, run["text"]
    matched = [any(text == shown and abs(t - when) <= 1.5 for when, shown in page) for t, text in terminal]
    assert sum(matched) >= 0.9 * len(terminal), [tt for tt, m in zip(terminal, matched, strict=True) if not m]


def test_coverage_grows_on_the_page(run):
    lit = [d["lit"] for d in run["drawn"] if d["state"] == "collecting"]
    assert lit[-1] > lit[0] + 100  # three compasses, from a few sections to the coach's need each
    # in steps (a refit re-centres the map, so a section may go dark for a moment): each quarter
    # of the collection shows more of the sphere than the one before
    quarters = [lit[k * len(lit) // 4:(k + 1) * len(lit) // 4] for k in range(4)]
    means = [sum(q) / len(q) for q in quarters]
    assert means == sorted(means) and len(set(lit)) > 10, means


def test_the_page_shows_verified_at_the_end(run):
    assert run["state"] == "verified"
    assert "verified" in run["result"] and "3 of 3 compasses accepted" in run["result"]
    states = [d["state"] for d in run["drawn"]]
    assert states.index("collecting") < states.index("verified")
    assert {"fitting", "writing", "verifying"} & set(states)


def test_a_phone_viewport_has_no_horizontal_scroll(run):
    assert len(run["scroll"]) > 10 and max(run["scroll"]) <= 0, run["scroll"]
    assert all(d["scroll"] <= 0 for d in run["drawn"])


def test_a_wrong_token_gets_nothing(run):
    assert run["wrong_token_codes"] == [403, 403, 403] and run["no_token_status"] == 403
    assert 'id="instruction"' not in run["wrong_token_page"] and "403" in run["wrong_token_page"]


def test_a_page_that_lost_the_ground_station_reconnects_by_itself_and_catches_up():
    reason = chromium_missing()
    if reason is not None:
        pytest.skip(f"no browser test: {reason}")
    status = snapshot()
    first = WebView(WebBind("127.0.0.1", 0), out=io.StringIO()).start()
    port = first.server.port
    first.update(status)
    driver = phone_browser()
    try:
        driver.get(first.url)
        assert wait_until(lambda: driver.find_element("id", "state").text == "collecting", 20)
        first.stop()  # the ground station goes away (the laptop's WiFi, a restart) …
        assert wait_until(lambda: "lost" in driver.find_element("id", "link").get_attribute("class"), 20)
        again = WebView(WebBind("127.0.0.1", port), out=io.StringIO()).start()  # … and comes back
        try:
            again.update(dataclasses.replace(status, state="done", verified=True, results=(CompassResult(0, True),)))
            assert wait_until(lambda: driver.find_element("id", "state").text == "verified", 30)
            assert "lost" not in driver.find_element("id", "link").get_attribute("class")
        finally:
            again.stop()
    finally:
        driver.quit()
