"""``/ws/live`` against the real service driving the real sim_robot (processes on free loopback
ports), read with the ``websockets`` client: the promised rate (~20 Hz) with the pose in every
frame, the connection state from the liveliness tokens, a mission's state, path and telemetry,
several clients at once, and a clean service stop with a client connected."""

from __future__ import annotations

import json
import math
import threading
import time

import pytest
from websockets.sync.client import connect

from tests.support.procs import stop_process, wait_for
from tests.support.stack import START, scenario, sim_and_service, wait_terminal

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def ws_url(stack) -> str:
    return stack.url.replace("http://", "ws://") + "/ws/live"


def recv(ws, timeout: float = 5.0) -> dict:
    return json.loads(ws.recv(timeout=timeout))


def frames_for(ws, seconds: float) -> list[tuple[float, dict]]:
    out = []
    end = time.monotonic() + seconds
    while True:
        left = end - time.monotonic()
        if left <= 0:
            return out
        try:
            m = json.loads(ws.recv(timeout=left))
        except TimeoutError:
            return out
        if m["type"] == "frame":
            out.append((time.monotonic(), m))


@pytest.mark.serial
def test_frames_arrive_at_20_hz_and_carry_the_pose(stack):
    stack.set_sim_pose(START)
    with connect(ws_url(stack), open_timeout=5) as ws:
        hello = recv(ws)
        assert hello["type"] == "hello" and hello["config"]["frame_hz"] == 20
        recv(ws)  # the first frame: start counting from here
        got = frames_for(ws, 2.0)
    rate = len(got) / 2.0
    print(f"\n/ws/live: {len(got)} frames in 2 s ({rate:.1f}/s)")
    assert 12 <= rate <= 25, rate
    seqs = [m["seq"] for _, m in got]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # nothing lost, nothing doubled
    gaps = [b - a for (a, _), (b, _) in zip(got, got[1:])]
    assert max(gaps) < 0.25, max(gaps)
    for _, m in got:
        p = m["pose"]
        assert all(math.isfinite(p[k]) for k in ("x", "y", "theta"))
        assert p["x"] == pytest.approx(START[0], abs=1) and p["y"] == pytest.approx(START[1], abs=1)
        assert p["theta"] == pytest.approx(START[2], abs=0.01)
        assert p["age_ms"] < 300
        assert m["robot"]["connected"] is True and m["robot"]["hal"] == "sim"
    # the liveliness tokens, seen over Zenoh by the service's subscriber
    last = got[-1][1]
    assert last["robot"]["alive"] is True and last["controller"]["alive"] is True
    assert last["controller"]["control_loop"] is True
    # the same pose as the REST view of the robot
    odom = stack.client.get("/robot").json()["odometry"]
    assert last["pose"]["x"] == pytest.approx(odom["x"], abs=1) and last["pose"]["y"] == pytest.approx(odom["y"], abs=1)


@pytest.mark.serial
def test_a_mission_over_the_live_feed(stack):
    stack.set_sim_pose(START)
    sc = scenario("table-1")
    with connect(ws_url(stack), open_timeout=5) as ws:
        assert recv(ws)["type"] == "hello"
        r = stack.client.post("/missions", json={"map": sc["map"], "goal": {"x": 3000, "y": 3000},
                                                 "speed_mm_s": 500})
        assert r.status_code == 201, r.text
        mid = r.json()["id"]
        states, telemetry, paths, poses, stamps = [], [], [], [], []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            m = recv(ws)
            if m["type"] != "frame":
                continue
            stamps.append(time.monotonic())
            poses.append(m["pose"])
            if "mission" in m and m["mission"]["id"] == mid:
                states.append(m["mission"])
            if "telemetry" in m:
                telemetry.append(m["telemetry"])
            if "path" in m:
                paths.append(m["path"])
            if states and states[-1]["state"] == "succeeded":
                break
    seen = [d["state"] for d in states]
    assert "running" in seen and seen[-1] == "succeeded", seen
    assert states[-1] == wait_terminal(stack.client, mid)  # the final document, as REST has it
    running = [d for d in states if d["state"] == "running"]
    assert len(running) >= 10  # mission/state at >= 2 Hz while running reaches the page
    remaining = [d["progress"]["distance_remaining_mm"] for d in running if d["progress"].get("distance_remaining_mm")]
    assert remaining[0] > remaining[-1]
    assert paths and paths[-1] == stack.client.get(f"/missions/{mid}/path").json()
    mine = [t for t in telemetry if t.get("mission_id") == mid]
    assert len(mine) >= 0.8 * 20 * states[-1]["result"]["time_s"]  # ~one a frame while running
    for t in mine:
        assert {"t", "xe", "ye", "thetae", "xr", "yr", "phase"} <= set(t)
    ts = [t["t"] for t in mine]
    assert ts == sorted(ts)  # only ever newer samples
    # the pose moved from the start to the goal
    assert math.hypot(poses[-1]["x"] - 3000, poses[-1]["y"] - 3000) < 25
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert 12 <= rate <= 25, rate


@pytest.mark.serial
def test_several_clients_each_get_the_full_rate(stack):
    counts: dict[int, int] = {}

    def client(i: int) -> None:
        with connect(ws_url(stack), open_timeout=5) as ws:
            recv(ws)
            recv(ws)
            counts[i] = len(frames_for(ws, 2.0))

    threads = [threading.Thread(target=client, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(15)
    assert len(counts) == 6, counts
    assert all(12 * 2 <= n <= 25 * 2 for n in counts.values()), counts


def test_the_service_stops_cleanly_with_a_live_client(tmp_path):
    with sim_and_service(tmp_path) as s, connect(ws_url(s), open_timeout=5) as ws:
        recv(ws)
        recv(ws)
        t0 = time.monotonic()
        rc = stop_process(s.service, term_timeout=10.0)
        took = time.monotonic() - t0
        closed = wait_for(lambda: _closed(ws), 5.0, 0.05)
    # graceful: well before the SIGKILL of stop_process (uvicorn re-raises the SIGTERM it handled,
    # so the exit status is 0 or -15, never -9)
    assert rc in (0, -15) and took < 8.0, (rc, took, s.service.stderr_lines[-20:])
    assert closed


def _closed(ws) -> bool:
    try:
        ws.recv(timeout=0.05)
    except TimeoutError:
        return False
    except Exception:  # noqa: BLE001 - ConnectionClosed*
        return True
    return False
