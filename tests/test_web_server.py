"""The live page's server without a browser: a real aiohttp client over 127.0.0.1 against a real
:class:`~gcs_magcal.web.view.WebView` fed real status snapshots (coverage, coach, fit)."""

import asyncio
import dataclasses
import json
import re
import socket
import threading
from importlib import resources

import aiohttp
import pytest
from test_ui_terminal import snapshot as terminal_snapshot

from gcs_magcal.session.status import CompassResult
from gcs_magcal.web.bind import WebBind, page_url, parse_bind
from gcs_magcal.web.document import STATE_WORDS, page_state
from gcs_magcal.web.server import WebPortError
from gcs_magcal.web.view import WebView


def snapshot(n_compasses: int = 1) -> object:
    """A real collecting snapshot (coverage, coach, fit of a simulated tumble), in the session's
    own state name."""
    return dataclasses.replace(terminal_snapshot(n_compasses=n_compasses), state="collect")


def serve(token: str = "", stop_request: threading.Event | None = None) -> WebView:
    import io

    return WebView(WebBind("127.0.0.1", 0), out=io.StringIO(), token=token, stop_request=stop_request).start()


def base(view: WebView) -> str:
    return f"http://127.0.0.1:{view.server.port}"


async def get(url: str) -> tuple[int, str]:
    async with aiohttp.ClientSession() as s, s.get(url, timeout=aiohttp.ClientTimeout(total=5)) as r:
        return r.status, await r.text()


def test_status_is_the_snapshot_as_json_with_instruction_state_and_coverage():
    status = snapshot(n_compasses=2)
    view = serve()
    try:
        code, text = asyncio.run(get(base(view) + "/status"))
        assert code == 200 and json.loads(text)["state"] == "connecting"  # nothing heard yet
        view.update(status)
        code, text = asyncio.run(get(base(view) + "/status"))
    finally:
        view.stop()
    doc = json.loads(text)
    assert doc["state"] == "collecting" and doc["seq"] == 1
    assert doc["instruction"] == status.advice.instruction == status.instruction
    assert [c["instance"] for c in doc["compasses"]] == [0, 1]
    for c, s in zip(doc["compasses"], status.compasses, strict=True):
        assert c["coverage"] == pytest.approx(s.fraction, abs=1e-3)
        assert c["mask"] == "".join("1" if m else "0" for m in s.mask) and len(c["display_mask"]) == 320
        assert c["sections_lit"] == s.sections_lit > 0 and c["kept"] == s.kept
        assert c["heading_error_deg"] == pytest.approx(s.heading_error_deg, abs=1e-3)
    assert doc["advice"]["target_q"] is not None and doc["attitude"] == "level"


def test_page_and_assets_are_served_from_the_package_and_name_no_other_host():
    view = serve()
    try:
        for path in ("/", "/static/app.js", "/static/style.css", "/cells"):
            code, text = asyncio.run(get(base(view) + path))
            assert code == 200, path
            assert not re.search(r"https?://", text), (path, "the page must load nothing from elsewhere")
        code, _ = asyncio.run(get(base(view) + "/static/secret.py"))
        assert code == 404
    finally:
        view.stop()
    page = resources.files("gcs_magcal.web").joinpath("assets", "index.html").read_text()
    assert 'id="instruction"' in page and 'id="state"' in page


def test_a_token_guards_every_route_with_403():
    view = serve(token="s3cret-token")
    try:
        for path in ("/", "/status", "/static/app.js", "/cells", "/ws"):
            for query in ("", "?token=wrong", "?token=s3cret-toke"):
                code, text = asyncio.run(get(base(view) + path + query))
                assert code == 403 and "instruction" not in text, (path, query)
        code, text = asyncio.run(get(base(view) + "/?token=s3cret-token"))
        assert code == 200 and 'id="instruction"' in text
    finally:
        view.stop()


def test_a_lan_address_needs_a_token_and_the_url_carries_it():
    assert WebBind("0.0.0.0", 8765).needs_token and WebBind("192.168.1.20", 8765).needs_token
    assert not WebBind().needs_token and not WebBind("::1", 1).needs_token
    import io

    view = WebView(WebBind("192.168.1.20", 8765), out=io.StringIO())
    assert view.token and len(view.token) >= 16
    assert page_url(WebBind("192.168.1.20", 8765), 8765, view.token) == \
        f"http://192.168.1.20:8765/?token={view.token}"
    assert WebView(WebBind(), out=io.StringIO()).token is None


@pytest.mark.parametrize(("text", "host", "port"), [("0.0.0.0:8765", "0.0.0.0", 8765), ("9000", "127.0.0.1", 9000),
                                                     (":0", "127.0.0.1", 0), ("[::]:8080", "::", 8080),
                                                     ("10.0.0.5", "10.0.0.5", 8765)])
def test_bind_addresses_parse(text, host, port):
    assert parse_bind(text) == WebBind(host, port)


@pytest.mark.parametrize("text", ["0.0.0.0:99999", "myhost:80", "1.2.3.4:x"])
def test_a_bad_bind_address_is_refused_with_an_example(text):
    import argparse

    with pytest.raises(argparse.ArgumentTypeError, match=r"e\.g\."):
        parse_bind(text)


def test_a_port_in_use_is_a_clear_error_with_the_fix():
    import io

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        view = WebView(WebBind("127.0.0.1", port), out=io.StringIO())
        with pytest.raises(WebPortError, match="in use") as err:
            view.start()
    assert f"--web 127.0.0.1:{port + 1}" in err.value.hint


async def _first(ws: aiohttp.ClientWebSocketResponse) -> dict:
    msg = await ws.receive(timeout=5)
    assert msg.type is aiohttp.WSMsgType.TEXT, msg
    return json.loads(msg.data)


def test_many_pages_follow_and_a_page_that_reconnects_catches_up():
    status = snapshot()
    view = serve()
    url = base(view) + "/ws"

    async def scenario() -> None:
        async with aiohttp.ClientSession() as s:
            one, two = await s.ws_connect(url), await s.ws_connect(url)
            view.update(status)
            first = [await _first(one), await _first(two)]
            while first[0]["seq"] < 1:
                first[0] = await _first(one)
            while first[1]["seq"] < 1:
                first[1] = await _first(two)
            assert [d["state"] for d in first] == ["collecting", "collecting"]
            await one.close()  # the phone loses the connection …
            for state in ("fit", "review", "upload", "verify"):
                view.update(dataclasses.replace(status, state=state))
            later = await _first(two)  # the page that stayed sees each in turn (or the newest)
            assert later["seq"] >= 2
            again = await s.ws_connect(url)  # … and comes back: its first message is the newest state
            caught_up = await _first(again)
            assert caught_up["seq"] == 5 and caught_up["state"] == "verifying"
            view.update(dataclasses.replace(status, state="done", verified=True,
                                            results=(CompassResult(0, True),)))
            assert (await _first(again))["state"] == "verified"
            await again.close()
            await two.close()

    try:
        asyncio.run(scenario())
    finally:
        view.stop()


def test_a_page_can_stop_collection_only_while_collecting():
    stop = threading.Event()
    status = snapshot()
    view = serve(stop_request=stop)

    async def send_stop() -> None:
        async with aiohttp.ClientSession() as s, s.ws_connect(base(view) + "/ws") as ws:
            await _first(ws)
            await ws.send_str(json.dumps({"type": "stop"}))
            await ws.send_str("not json")  # ignored, the page stays connected
            await asyncio.sleep(0.3)

    try:
        view.update(dataclasses.replace(status, state="review"))
        asyncio.run(send_stop())
        assert not stop.is_set()  # the yes/no stays at the terminal
        view.update(status)
        asyncio.run(send_stop())
        assert stop.is_set()
    finally:
        view.stop()


def test_state_words_are_the_page_contract():
    s = snapshot()
    ok, refused = (CompassResult(0, True),), (CompassResult(0, False, ("coverage too low",)),)
    cases = {"connect": "connecting", "read_parameters": "connecting", "collect": "collecting", "fit": "fitting",
             "review": "review", "upload": "writing", "verify": "verifying", "failed": "refused"}
    for state, word in cases.items():
        assert page_state(dataclasses.replace(s, state=state)) == word
    assert page_state(dataclasses.replace(s, state="done", results=ok, verified=True)) == "verified"
    assert page_state(dataclasses.replace(s, state="done", results=refused)) == "refused"
    assert page_state(dataclasses.replace(s, state="done", results=ok)) == "done"  # the pilot said no
    assert page_state(None) == "connecting"
    assert set(cases.values()) | {"verified", "done"} == set(STATE_WORDS)


def test_a_page_that_needs_a_token_prints_its_link_and_a_qr_code_within_80_columns():
    import io

    out = io.StringIO()
    view = WebView(WebBind("127.0.0.2", 0), out=out).start()  # not the default address: a token
    try:
        code, text = asyncio.run(get(view.url))
        assert code == 200 and 'id="instruction"' in text
        assert asyncio.run(get(view.url.split("?")[0]))[0] == 403
    finally:
        view.stop()
    lines = out.getvalue().splitlines()
    assert lines[0] == f"coach page: {view.url}" and f"?token={view.token}" in lines[0]
    assert sum("█" in line for line in lines) > 15 and all(len(line) <= 80 for line in lines)
    assert "0.0.0.0" not in page_url(WebBind("0.0.0.0", 8765), 8765, "t")  # a reachable address


def test_the_command_line_says_when_the_port_is_taken(tmp_path):
    import subprocess
    import sys

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = subprocess.run([sys.executable, "-m", "gcs_magcal.cli", "demo", "--web", f"127.0.0.1:{port}",
                               "--sessions-dir", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert f"127.0.0.1:{port}: the port is in use" in proc.stderr and f"--web 127.0.0.1:{port + 1}" in proc.stderr
