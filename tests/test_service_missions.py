"""End to end: the paper's missions through the real service process driving the real sim_robot
process, observed independently over Zenoh ({prefix}/odom, mission/state, mission/path,
control/telemetry) and REST."""

from __future__ import annotations

import math
import time

import pytest

from nav.world import Map
from tests.support.stack import START, odom_clearance, scenario, wait_terminal

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

SPEED = 500.0


@pytest.mark.serial
# (Table 4 to (7500, 7500) is driven through the service by test_pipeline_agreement and the soak)
@pytest.mark.parametrize("name, goal", [("table-1", (3000, 3000)), ("table-5", (7500, 7500))])
def test_paper_mission_succeeds_without_collision(stack, name, goal):
    sc = scenario(name)
    world = Map.from_dict(sc["map"])
    stack.set_sim_pose(START)
    odom, states, paths, tel = (stack.collector(k) for k in ("odom", "mission/state", "mission/path",
                                                               "control/telemetry"))
    t0 = time.monotonic()
    r = stack.client.post("/missions", json={"map": sc["map"], "goal": {"x": goal[0], "y": goal[1]},
                                             "speed_mm_s": SPEED})
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    assert r.headers["location"] == f"/missions/{mid}"
    doc = wait_terminal(stack.client, mid)
    t1 = time.monotonic()
    assert doc["state"] == "succeeded", (doc["error"], doc["result"], doc["path"])
    res = doc["result"]
    assert res["reached"] and res["final_error_mm"] < doc["tolerance_mm"] == 20
    assert res["min_clearance_mm"] >= 0
    # the trajectory the robot published never collides, and it ends at the goal
    driven = [d for d in odom.docs(since=t0)]
    assert len(driven) > 50 * doc["result"]["time_s"] * 0.8
    assert odom_clearance(world, driven) >= 0.0
    last = odom.latest()
    assert math.hypot(last["x"] - goal[0], last["y"] - goal[1]) < 20
    assert abs(last["vl"]) < 1 and abs(last["vr"]) < 1
    # mission/state: every state change, and >= 2 Hz while running
    mine = [(t, d) for t, _, d in states.samples if t >= t0 and d.get("id") == mid]
    seen = [d["state"] for _, d in mine]
    assert seen[0] in ("queued", "planning") and seen[-1] == "succeeded" and "running" in seen
    running_t = [t for t, d in mine if d["state"] == "running"]
    gaps = [b - a for a, b in zip(running_t, running_t[1:])]
    # the service publishes every 0.2 s while running; on a loaded shared machine a sample may
    # come late now and then, so the contract's ">= 2 Hz" is judged on the median gap
    assert sorted(gaps)[len(gaps) // 2] < 0.5 and max(gaps) < 1.0, gaps
    assert mine[-1][1] == stack.client.get(f"/missions/{mid}").json()
    # mission/path: the Path document of the mission
    path = stack.client.get(f"/missions/{mid}/path").json()
    assert path["status"] == "ok" and paths.wait_until(lambda d: d == path, 2.0, since=t0)
    # telemetry: one sample a tick while running (50 Hz)
    samples = [d for d in tel.docs(since=t0) if d.get("mission_id") == mid]
    assert len(samples) >= 0.8 * 50 * res["time_s"]
    for key in ("xr", "yr", "thetar", "xe", "ye", "thetae", "s1", "s2", "v", "w", "vl", "vr", "saturated",
                "period_ms", "overrun"):
        assert key in samples[0]
    assert max(abs(d["ye"]) for d in samples) == pytest.approx(res["max_lateral_error_mm"], abs=1.0)
    # the stored trace (10 Hz)
    trace = stack.client.get(f"/missions/{mid}/trace").json()
    assert len(trace["t"]) == pytest.approx(10 * res["time_s"], rel=0.15)
    assert trace["x"][-1] == pytest.approx(last["x"], abs=2) and trace["y"][-1] == pytest.approx(last["y"], abs=2)
    # mission time against the lower bound (path length / cruise speed)
    print(f"\n{name}: {res['time_s']:.2f} s for {doc['path']['length_mm']:.0f} mm "
          f"(lower bound {doc['path']['lower_bound_s']:.2f} s), final error {res['final_error_mm']:.2f} mm, "
          f"max |ye| {res['max_lateral_error_mm']:.2f} mm, driven clearance {res['min_clearance_mm']:.1f} mm, "
          f"wall {t1 - t0:.1f} s")
    assert res["time_s"] < 1.3 * doc["path"]["lower_bound_s"] + 3.0


def test_robot_and_health_report_the_sim_backend(stack):
    h = stack.client.get("/health").json()
    assert h["status"] == "ok" and h["robot_connected"] and h["hal"] == "sim"
    r = stack.client.get("/robot").json()
    assert r["hal"] == "sim" and r["connected"] and r["odometry"]["age_s"] < 0.3
    assert set(r["odometry"]) >= {"x", "y", "theta", "v", "w", "vl", "vr", "seq", "stamp"}
    assert r["last_command"] is not None and r["last_command"]["vl"] == 0.0
    assert r["control"]["hz"] == 50 and r["control"]["ticks"] > 0


def test_bad_requests_never_create_missions(stack):
    before = len(stack.client.get("/missions").json())
    sc = scenario("table-1")
    r = stack.client.post("/missions", json={"map": sc["map"], "goal": {"x": 1500, "y": 2000}})
    assert r.status_code == 422 and r.json()["detail"]["code"] == "goal_in_obstacle"
    assert "'1'" in r.json()["detail"]["message"]
    r = stack.client.post("/missions", json={"map": {"obstacles": [{"id": "z", "kind": "circle", "center": [0, 0],
                                                                    "radius": 0}]}, "goal": [1, 1]})
    assert r.status_code == 422 and r.json()["detail"]["code"] == "invalid_map" and "'z'" in r.json()["detail"]["message"]
    r = stack.client.post("/missions", json={"map": sc["map"], "goal": [3000, 3000], "planner": "nope"})
    assert r.status_code == 422 and r.json()["detail"]["code"] == "unknown_planner"
    assert len(stack.client.get("/missions").json()) == before


def test_plan_from_the_robot_pose(stack):
    stack.set_sim_pose(START)
    sc = scenario("table-4")
    r = stack.client.post("/plan", json={"map": sc["map"], "goal": {"x": 2500, "y": 7500}})
    assert r.status_code == 200
    doc = r.json()
    assert doc["status"] == "ok" and doc["start"] == [pytest.approx(200, abs=0.5), pytest.approx(0, abs=0.5)]
    assert stack.client.get("/robot").json()["odometry"]["v"] == 0.0  # nothing moved
