"""The dashboard's server side without processes: the page and its static files (offline: no
external URL), ``GET /scenarios``, ``GET /ui/config``, the ``/ws/live`` feed on an in-process
kinematic robot (no Zenoh: mission from the mission manager), and the feed's machinery
(newest-only hub, per-connection sender that skips frames for a slow client)."""

from __future__ import annotations

import asyncio
import json
import math
import re
import time

import pytest

from nav.scenarios import scenarios, start_pose
from service.routers.live import FRAME_HZ, STATIC_DIR, LiveHub, send_frames
from tests.support.virtual_time import run_virtual
from tests.support.stack import make_app_client

pytestmark = pytest.mark.timeout(60)

START = (200.0, 0.0, math.pi / 4)


def test_the_page_and_every_asset_it_references_are_served(client):
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    html = r.text
    assert '<canvas id="map"' in html and 'id="estop"' in html
    assets = re.findall(r'(?:src|href)="(/static/[^"]+)"', html)
    assert {"/static/style.css", "/static/dashboard.js", "/static/mapview.js", "/static/chart.js"} <= set(assets)
    for a in assets:
        got = client.get(a)
        assert got.status_code == 200, a
        kind = "text/css" if a.endswith(".css") else "javascript"
        assert kind in got.headers["content-type"], (a, got.headers["content-type"])
    assert client.get("/static/nope.js").status_code == 404
    # the API's own 404s keep their JSON shape (the static mount is not at /)
    assert client.get("/missions/nope").json()["detail"]["code"] == "mission_not_found"


def test_the_page_needs_no_network():
    """No CDN, no external fonts or scripts: nothing in the static files points off the host."""
    files = sorted(p for p in STATIC_DIR.rglob("*") if p.is_file())
    assert {p.name for p in files} >= {"index.html", "style.css", "dashboard.js", "mapview.js", "chart.js"}
    for p in files:
        text = p.read_text(encoding="utf-8")
        assert not re.search(r"(https?:)?//[a-z0-9.-]+\.[a-z]{2,}", text, re.IGNORECASE), p.name
        assert "@import" not in text and "import(" not in text, p.name


def test_scenarios_are_the_packaged_paper_scenarios(client):
    doc = client.get("/scenarios").json()
    shipped = scenarios()
    assert [s["name"] for s in doc["scenarios"]] == list(shipped) == [f"table-{i}" for i in range(1, 6)]
    assert doc["start"] == pytest.approx(list(start_pose()))
    for s in doc["scenarios"]:
        assert s["map"] == shipped[s["name"]].map_doc
        assert [tuple(g) for g in s["goals"]] == list(shipped[s["name"]].goals)
    one = client.get("/scenarios/table-4").json()
    assert one["name"] == "table-4" and len(one["map"]["obstacles"]) == 7
    r = client.get("/scenarios/table-9")
    assert r.status_code == 404 and r.json()["detail"]["code"] == "scenario_not_found"
    assert "table-1" in r.json()["detail"]["message"]
    # a scenario's map plans as it is
    plan = client.post("/plan", json={"map": one["map"], "start": [200, 0], "goal": one["goals"][0]}).json()
    assert plan["status"] == "ok"


def test_ui_config(client, tmp_path, robot):
    cfg = client.get("/ui/config").json()
    assert cfg["auth_required"] is False and cfg["frame_hz"] == FRAME_HZ and cfg["live_path"] == "/ws/live"
    assert {"auto", "turning_point", "free_segments"} <= set(cfg["planners"]) and cfg["default_planner"] == "auto"
    assert cfg["robot_radius_mm"] == 70.4 and cfg["max_speed_mm_s"] == 800


def test_ui_config_says_when_a_token_is_needed(tmp_path, robot):
    with make_app_client(tmp_path, robot, api_token="s3cret") as c:
        assert c.get("/ui/config").json()["auth_required"] is True
        assert c.get("/").status_code == 200  # the page itself is public, like every GET
        assert c.post("/robot/stop").status_code == 401


def _frames(ws, n: int) -> list[dict]:
    out = []
    while len(out) < n:
        m = json.loads(ws.receive_text())
        if m["type"] == "frame":
            out.append(m)
    return out


@pytest.mark.serial  # a mission on the wall clock (in-process robot): beside other workers it once ended failed
def test_ws_live_in_process_hello_frames_and_mission(client):
    with client.websocket_connect("/ws/live") as ws:
        hello = json.loads(ws.receive_text())
        assert hello["type"] == "hello" and hello["config"]["frame_hz"] == FRAME_HZ
        assert hello["mission"] is None and hello["path"] is None
        frames = _frames(ws, 5)
        assert [f["seq"] for f in frames] == [1, 2, 3, 4, 5]
        for f in frames:
            assert f["pose"]["x"] == pytest.approx(200, abs=1) and f["pose"]["y"] == pytest.approx(0, abs=1)
            assert f["robot"]["connected"] is True and f["robot"]["hal"] == "kinematic"
            assert f["controller"]["control_loop"] is True
            assert f["robot"]["alive"] is None  # no Zenoh: no liveliness to watch
        r = client.post("/missions", json={"map": {"obstacles": []}, "goal": {"x": 700, "y": 500},
                                           "speed_mm_s": 400})
        assert r.status_code == 201
        mid = r.json()["id"]
        seen, path, xs = [], None, []
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            f = _frames(ws, 1)[0]
            xs.append(f["pose"]["x"])
            if "mission" in f:
                assert f["mission"]["id"] == mid
                seen.append(f["mission"]["state"])
            path = f.get("path", path)
            if seen and seen[-1] == "succeeded":
                break
        assert "running" in seen and seen[-1] == "succeeded", seen
        assert path is not None and path["status"] == "ok"
        assert max(xs) > 650  # the pose moved with the robot
    # a new client gets the newest mission and its path in its hello
    with client.websocket_connect("/ws/live") as ws:
        hello = json.loads(ws.receive_text())
        assert hello["mission"]["id"] == mid and hello["mission"]["state"] == "succeeded"
        assert hello["path"]["status"] == "ok"


# -- machinery -------------------------------------------------------------------------------------------
class _Sample:
    def __init__(self, payload: bytes) -> None:
        self.payload = self
        self._b = payload

    def to_bytes(self) -> bytes:
        return self._b


def test_hub_keeps_only_the_newest_good_sample_and_parses_it_once():
    from hal.keys import Keys

    hub = LiveHub(None, Keys("khepera"))
    assert hub.newest("telemetry") == (0, None)
    cb = hub._callback("telemetry")
    for i in range(1000):
        cb(_Sample(json.dumps({"i": i}).encode()))
    n, doc = hub.newest("telemetry")
    assert n == 1000 and doc == {"i": 999}
    assert hub.newest("telemetry")[1] is doc  # cached: parsed once per sample
    cb(_Sample(b"not json"))  # issue 9: a bad sample is dropped and counted, the good one stays
    assert hub.newest("telemetry") == (1000, {"i": 999})
    assert hub.drops.total() == 1
    assert hub.try_acquire(2) and hub.try_acquire(2) and not hub.try_acquire(2)
    hub.release(), hub.release()
    assert hub.users == 0


def test_a_slow_client_gets_fresh_frames_at_its_pace_and_does_not_slow_the_others():
    """Two connections' sender tasks in one event loop: one client takes 0.25 s per send. It gets
    4 frames a second, each built when it was sent (never a backlog of stale ones); the other
    still gets 20 a second. On virtual time (tests/support/virtual_time.py): the loop's clock
    jumps to the next timer, so the cadences are exact and the test takes no 2 s."""
    period = 1.0 / FRAME_HZ

    async def run() -> tuple[list, list, dict, dict]:
        loop = asyncio.get_running_loop()
        fast, slow = [], []
        fast_stats, slow_stats = {}, {}

        def maker():
            return lambda: {"built": loop.time()}

        async def fast_send(text: str) -> None:
            fast.append((loop.time(), json.loads(text)["built"]))

        async def slow_send(text: str) -> None:
            t = loop.time()
            await asyncio.sleep(0.25)
            slow.append((t, json.loads(text)["built"]))

        t0 = loop.time()
        tasks = [asyncio.create_task(send_frames(fast_send, maker(), stats=fast_stats)),
                 asyncio.create_task(send_frames(slow_send, maker(), stats=slow_stats))]
        await asyncio.sleep(2.0 - 1e-6)
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        return [(a - t0, b - t0) for a, b in fast], [(a - t0, b - t0) for a, b in slow], fast_stats, slow_stats

    fast, slow, _, slow_stats = run_virtual(run())
    assert len(fast) == 2.0 * FRAME_HZ, len(fast)  # every frame of the 2 s, on time
    gaps = [b[0] - a[0] for a, b in zip(fast, fast[1:])]
    assert gaps == pytest.approx([period] * len(gaps)), gaps
    # one frame per 0.25 s send (4 a second): sent at 0, 0.25 ... 1.75 s, the last one cut by the
    # cancel at 2 s; the 4 frames each send outlasts are skipped, not sent late
    assert [s[0] for s in slow] == pytest.approx([0.25 * k for k in range(7)]), slow
    for sent_at, built in slow:  # each frame was built when it went out (never a stale backlog)
        assert sent_at == pytest.approx(built)
    assert abs(slow_stats["skipped"] - 4 * 7) <= 1, slow_stats  # 4 per send (float rounding: one less)
