"""Issue 9 against the real processes (sim_robot + the service over loopback Zenoh and HTTP):
unknown fields refused naming the nearest name, useless speeds and goals touching a bound
refused, a start touching an obstacle backed out of, a mission that touched something never
``succeeded``, a goal at the robot's own position without a turn, ``/health`` without a robot,
and the CLI's exit code for a goal in an obstacle from ``plan`` and ``mission submit`` alike."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time

import httpx
import pytest

from nav.world import Map
from tests.support.procs import ROOT, free_port, python_env
from tests.support.stack import START, odom_clearance, scenario, start_service, wait_terminal

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]


def touching_map(deg: float, radius: float = 200.0, gap: float = 0.05) -> dict:
    """One circle whose edge is ``gap`` mm from the robot disk at START, in direction ``deg``."""
    a = math.radians(deg)
    d = 70.4 + radius + gap
    return {"name": f"touching-{deg}", "obstacles": [{"id": "o", "kind": "circle",
                                                      "center": [START[0] + d * math.cos(a), START[1] + d * math.sin(a)],
                                                      "radius": radius}]}


def detail(r: httpx.Response, status: int = 422) -> dict:
    assert r.status_code == status, r.text
    d = r.json()["detail"]
    assert isinstance(d, dict), d
    return d


def test_unknown_fields_are_refused_naming_the_nearest_valid_name(stack):
    c = stack.client
    sc = scenario("table-1")
    typo_map = {"name": "typo", "obstacle": sc["map"]["obstacles"]}
    before = len(c.get("/maps", params={"limit": 1000}).json()), len(c.get("/missions", params={"limit": 1000}).json())
    for path, body in (("/plan", {"map": typo_map, "start": [200, 0], "goal": [3000, 3000]}),
                       ("/missions", {"map": typo_map, "goal": [3000, 3000]}),
                       ("/maps", typo_map)):
        d = detail(c.post(path, json=body))
        assert d["code"] == "unknown_field" and d["message"] == \
            "unknown field 'obstacle' in map (did you mean 'obstacles'?)", (path, d)
    pasted = {"obstacles": [{"kind": "circle", "centre": [1500, 2000], "radius": 450}]}
    d = detail(c.post("/maps", json=pasted))
    assert d == {"code": "unknown_field", "message": "unknown field 'centre' in obstacle 0 (did you mean 'center'?)"}
    d = detail(c.post("/missions", json={"map": sc["map"], "goal": [3000, 3000], "planer": "optimal"}))
    assert d["code"] == "unknown_field" and "'planer'" in d["message"] and "did you mean 'planner'" in d["message"]
    d = detail(c.post("/plan", json={"map": sc["map"], "start": [200, 0], "goal": {"x": 3000, "y": 3000, "thetta": 1}}))
    assert d["code"] == "unknown_field" and "'thetta'" in d["message"] and "goal" in d["message"] \
        and "did you mean 'theta'" in d["message"]
    d = detail(c.post("/robot/pose", json={"x": 200, "y": 0, "heading": 1}))
    assert d["code"] == "unknown_field" and "'heading'" in d["message"]
    d = detail(c.post("/maps", json={"obstacles": [], "bounds": {"xmin": 0, "ymin": 0, "xmax": 1, "ymax": 1, "zmax": 2}}))
    assert d["code"] == "unknown_field" and "'zmax'" in d["message"] and "bounds" in d["message"]
    after = len(c.get("/maps", params={"limit": 1000}).json()), len(c.get("/missions", params={"limit": 1000}).json())
    assert after == before
    # a stored map, read back, is accepted as is
    r = c.post("/maps", json=sc["map"])
    assert r.status_code == 201
    again = c.post("/maps", json=c.get(f"/maps/{r.json()['id']}").json())
    assert again.status_code == 201 and again.json()["id"] == r.json()["id"]


def test_useless_speeds_and_goals_touching_a_bound_are_refused(stack):
    c = stack.client
    m = {"obstacles": [], "bounds": {"xmin": -500, "ymin": -500, "xmax": 2000, "ymax": 2000}}
    for speed in (1e-300, 5, 9.99):
        d = detail(c.post("/missions", json={"map": m, "goal": [1000, 1000], "speed_mm_s": speed}))
        assert d["code"] == "invalid_speed" and "10" in d["message"], d
    near = 2000 - 70.4 - 3  # the robot disk 3 mm from the bound, within the 10 mm margin
    for path, extra in (("/missions", {}), ("/plan", {"start": [200, 0]})):
        d = detail(c.post(path, json={"map": m, "goal": [near, 1000], **extra}))
        assert d["code"] == "goal_out_of_bounds" and "margin" in d["message"], d
    d = detail(c.post("/missions", json={"map": m, "goal": [2000 - 70.4, 1000], "margin_mm": 0}))
    assert d["code"] == "goal_out_of_bounds"  # touching, even with no margin
    assert c.get("/robot").json()["active_mission"] is None


def _run_mission(stack, body: dict, timeout: float = 90.0) -> tuple[dict, list[dict]]:
    stack.set_sim_pose(START)
    odom = stack.collector("odom")
    t0 = time.monotonic()
    r = stack.client.post("/missions", json=body)
    assert r.status_code == 201, r.text
    doc = wait_terminal(stack.client, r.json()["id"], timeout)
    return doc, odom.docs(since=t0)


@pytest.mark.serial  # a real-time mission along an obstacle: failed (starved) alongside other workers
def test_a_start_touching_an_obstacle_backs_out_and_never_touches(stack):
    world_doc = touching_map(60)
    # the preview (POST /plan) plans as the mission will: from the end of the back-out move
    preview = stack.client.post("/plan", json={"map": world_doc, "start": [START[0], START[1]], "goal": [1500, 300]})
    assert preview.status_code == 200 and preview.json()["status"] == "ok", preview.text
    assert 9.0 < preview.json()["back_out"]["length_mm"] < 15.0
    doc, odoms = _run_mission(stack, {"map": world_doc, "goal": [1500, 300], "speed_mm_s": 300})
    assert doc["state"] == "succeeded", doc
    assert doc["result"]["min_clearance_mm"] >= 0.0, doc["result"]
    assert odom_clearance(Map.from_dict(world_doc), odoms) >= 0.0
    assert 9.0 < doc["path"]["back_out_mm"] < 15.0
    path = stack.client.get(f"/missions/{doc['id']}/path").json()
    assert path["back_out"]["from"] == pytest.approx([START[0], START[1]], abs=1.0)


@pytest.mark.serial  # a real-time mission: starved under xdist it ends robot_lost, not contact
def test_a_mission_that_touched_an_obstacle_is_not_a_success(stack):
    # margin 0: the start (0.05 mm from the obstacle) keeps the margin, so no back-out; the
    # path hugs the obstacle and the driven disk overlaps it
    doc, _ = _run_mission(stack, {"map": touching_map(60), "goal": [1500, 300], "speed_mm_s": 300, "margin_mm": 0})
    assert doc["result"]["min_clearance_mm"] < 0.0, doc["result"]
    assert doc["state"] == "failed" and doc["error"]["code"] == "contact", doc
    assert "'o'" in doc["error"]["message"]


def test_a_goal_at_the_robots_own_position_does_not_turn_it_round(stack):
    stack.set_sim_pose(START)
    odom = stack.collector("odom")
    for behind in (0.0, 2.0):
        pose = stack.client.get("/robot").json()["odometry"]
        goal = {"x": pose["x"] - behind * math.cos(pose["theta"]), "y": pose["y"] - behind * math.sin(pose["theta"])}
        t0 = time.monotonic()
        r = stack.client.post("/missions", json={"map": {"obstacles": []}, "goal": goal})
        assert r.status_code == 201, r.text
        doc = wait_terminal(stack.client, r.json()["id"], 30)
        time.sleep(0.2)
        assert doc["state"] == "succeeded", doc
        turned = max(abs(math.remainder(o["theta"] - pose["theta"], math.tau)) for o in odom.docs(since=t0))
        assert turned < 0.05, turned


def test_plan_and_mission_submit_exit_3_for_a_goal_in_an_obstacle(stack, tmp_path):
    m = tmp_path / "t1.json"
    m.write_text(json.dumps(scenario("table-1")["map"]))
    stack.set_sim_pose(START)
    env = python_env()
    common = dict(capture_output=True, text=True, timeout=60, cwd=ROOT, env=env)
    r1 = subprocess.run([sys.executable, "-m", "nav", "plan", "--map", str(m), "--start", "200,0",
                         "--goal", "1500,2000"], **common)
    r2 = subprocess.run([sys.executable, "-m", "nav", "mission", "submit", "--map", str(m), "--goal", "1500,2000",
                         "--url", stack.url], **common)
    assert r1.returncode == r2.returncode == 3, (r1.returncode, r1.stderr, r2.returncode, r2.stderr)
    assert "goal_in_obstacle" in r1.stderr and "goal_in_obstacle" in r2.stderr
    # mission submit takes a scenario like plan (the packaged paper.json without --map)
    r3 = subprocess.run([sys.executable, "-m", "nav", "mission", "submit", "--scenario", "table-1", "--goal",
                         "1500,2000", "--url", stack.url], **common)
    assert r3.returncode == 3 and "goal_in_obstacle" in r3.stderr, r3.stderr


def test_health_says_when_there_is_no_robot(stack, tmp_path):
    h = stack.client.get("/health").json()
    assert h["status"] == "ok" and h["robot_connected"] is True
    with start_service(str(tmp_path / "alone.db"), [f"tcp/127.0.0.1:{free_port()}"]) as (_, url, _zp):
        r = httpx.get(url + "/health", timeout=5)
        assert r.status_code == 200
        h = r.json()
        assert h["status"] == "no_robot" and h["robot_connected"] is False
        assert "not connected" in h["message"], h
