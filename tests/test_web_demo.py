"""``gcs-magcal demo --web`` followed by a real WebSocket client (aiohttp) from its start to its
end, with no browser: the page's documents follow every state, a page can stop the collection
(as Enter does), and the flight and heavy coaches reach the page in their own words."""

import asyncio
import dataclasses
import json

import aiohttp
from test_web_server import snapshot
from web_support import DemoWeb

from gcs_magcal.coach.coverage import CoverageMap
from gcs_magcal.coach.flight import FlightCoach
from gcs_magcal.coach.tumble import Coach
from gcs_magcal.web.document import status_document


async def follow(url: str, stop_at_sections: int | None = None) -> list[dict]:
    """Every document the page is sent until the server closes; a stop sent once every compass
    has ``stop_at_sections`` sections lit."""
    docs: list[dict] = []
    ws_url = url.replace("http://", "ws://").replace("/?", "/ws?").rstrip("/") + ("" if "?" in url else "/ws")
    async with aiohttp.ClientSession() as s:
        for _ in range(50):  # the server is up before the link prints; allow for a slow start
            try:
                ws = await s.ws_connect(ws_url, timeout=aiohttp.ClientWSTimeout(ws_close=5))
                break
            except aiohttp.ClientError:
                await asyncio.sleep(0.1)
        stopped = False
        async for msg in ws:
            if msg.type is not aiohttp.WSMsgType.TEXT:
                break
            doc = json.loads(msg.data)
            docs.append(doc)
            lit = [c["sections_lit"] for c in doc["compasses"]]
            if (stop_at_sections is not None and not stopped and doc["state"] == "collecting" and lit
                    and min(lit) >= stop_at_sections):
                await ws.send_str(json.dumps({"type": "stop"}))
                stopped = True
    return docs


def test_a_page_follows_the_demo_to_verified_and_can_stop_the_collection(tmp_path):
    demo = DemoWeb("127.0.0.1:0", tmp_path, "--speed", "4", "--speak")
    try:
        docs = asyncio.run(follow(demo.url, stop_at_sections=60))
    finally:
        code = demo.finish()
    text = demo.text()
    assert code == 0, text
    assert "[collect → fit] stopped from the web page" in text  # the page's stop, as Enter's
    states = [d["state"] for d in docs]
    order = [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]
    assert order[0] in ("connecting", "collecting") and order[-1] == "verified", order
    assert [s for s in order if s in ("collecting", "fitting", "review", "writing", "verifying", "verified")] == \
        ["collecting", "fitting", "review", "writing", "verifying", "verified"], order
    last = docs[-1]
    assert last["verified"] is True and [r["accepted"] for r in last["results"]] == [True, True, True]
    ids = [d["speech"]["id"] for d in docs if d["speech"]]
    assert ids == sorted(ids) and docs[-1]["speech"]["text"] == "Verified. The calibration is good"
    assert "--speak: " in text  # said which engine speaks, or plainly that none is installed


def test_the_flight_coach_reaches_the_page_in_its_own_words():
    coach = FlightCoach("current")
    for k in range(50):  # a level climb-out heading north: no circle, no banks, no throttle change yet
        coach.observe_attitude(k * 0.1, [1.0, 0.0, 0.0, 0.0], airborne=True)
        coach.observe_motor(k * 0.1, 10.0, airborne=True)
    status = dataclasses.replace(snapshot(), advice=coach.advice(), attitude_q=None)
    doc = status_document(status)
    assert doc["instruction"] == coach.advice().instruction
    assert doc["instruction"].startswith("fly a full circle") and doc["state"] == "collecting"
    assert doc["advice"]["target_q"] is None  # the pilot flies: the page shows a turn, not an attitude


def test_the_heavy_coach_reaches_the_page_in_its_own_words():
    coach = Coach("tilt", max_tilt_deg=30.0)
    advice = coach.advise(CoverageMap(), None, [1.0, 0.0, 0.0, 0.0])
    doc = status_document(dataclasses.replace(snapshot(), advice=advice))
    assert doc["instruction"] == advice.instruction and doc["advice"]["target_q"] is not None
    assert "upside down" not in doc["instruction"].lower()  # never past the tilt the vehicle allows
