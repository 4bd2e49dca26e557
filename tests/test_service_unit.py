"""The service without processes: the store, the settings, the API's validation (422 naming the
field or obstacle, never 500) and the mission lifecycle on an in-process kinematic robot
(service.testing.KinematicRobot, no Zenoh)."""

from __future__ import annotations

import json
import math
import time

import pytest

from service.settings import DEFAULT_CONNECT, DEFAULT_LISTEN, parse_settings
from service.store import Store, StoreWriter
from tests.support.procs import wait_for
from tests.support.stack import TERMINAL, make_app_client, wait_terminal

pytestmark = pytest.mark.timeout(60)

START = (200.0, 0.0, math.pi / 4)
MAP = {"name": "two", "obstacles": [
    {"id": "a", "kind": "circle", "center": [1000, 1000], "radius": 200},
    {"id": "wall", "kind": "polygon", "points": [[1500, 0], [1600, 0], [1600, 600], [1500, 600]]},
]}


# -- store ------------------------------------------------------------------------------------------
def test_store_wal_versioned_upsert_and_trace(tmp_path):
    s = Store(tmp_path / "k.db")
    assert s.journal_mode == "wal"
    s.save_mission({"id": "m1", "state": "running", "created_at": 1.0}, 2)
    s.save_mission({"id": "m1", "state": "queued", "created_at": 1.0}, 1)  # older: ignored
    assert s.get_mission("m1")["state"] == "running"
    w = StoreWriter(s)
    saved = []
    w.on_saved = lambda mid, v: saved.append((mid, v))
    for i in range(5):
        w.trace("m1", (i * 0.1, *[float(i)] * 13))
    w.mission({"id": "m1", "state": "succeeded", "created_at": 1.0}, 3)
    w.path("m1", {"status": "ok"})
    assert w.flush()
    w.close()
    assert saved == [("m1", 3)]
    tr = s.get_trace("m1")
    assert tr["t"] == [0.0, 0.1, 0.2, 0.3, 0.4] and tr["x"] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert set(tr) >= {"t", "x", "y", "theta", "xr", "yr", "thetar", "xe", "ye", "thetae", "vl", "vr"}
    assert s.get_path("m1") == {"status": "ok"}
    s.close()
    # reopening loses nothing
    s2 = Store(tmp_path / "k.db")
    assert s2.get_mission("m1")["state"] == "succeeded" and len(s2.get_trace("m1")["t"]) == 5


def test_store_marks_active_missions_interrupted(tmp_path):
    s = Store(tmp_path / "k.db")
    for i, state in enumerate(["queued", "planning", "running", "paused", "succeeded", "failed", "canceled"]):
        s.save_mission({"id": f"m{i}", "state": state, "created_at": float(i), "error": None}, 1)
    changed = s.mark_interrupted()
    assert sorted(changed) == ["m0", "m1", "m2", "m3"]
    for mid in changed:
        doc = s.get_mission(mid)
        assert doc["state"] == "failed" and doc["error"]["code"] == "interrupted"
        assert doc["ended_at"] is not None
    assert s.get_mission("m4") == {"id": "m4", "state": "succeeded", "created_at": 4.0, "error": None}
    assert [d["id"] for d in s.list_missions()] == [f"m{i}" for i in range(6, -1, -1)]
    assert s.mark_interrupted() == []


def test_store_rolls_back_a_failed_transaction(tmp_path):
    s = Store(tmp_path / "k.db")
    with pytest.raises(RuntimeError):
        with s.transaction() as c:
            c.execute("INSERT INTO maps (id, name, created_at, doc) VALUES ('x', 'x', 0, '{}')")
            raise RuntimeError("boom")
    assert s.get_map("x") is None


# -- settings ----------------------------------------------------------------------------------------
def test_settings_flags_win_over_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("KHEPERA_PORT", "9001")
    monkeypatch.setenv("KHEPERA_CONTROL_HZ", "100")
    monkeypatch.setenv("KHEPERA_CONNECT", "tcp/127.0.0.1:1111,tcp/127.0.0.1:2222")
    s = parse_settings(["--port", "9002", "--db", str(tmp_path / "x.db")])
    assert s.port == 9002 and s.control_hz == 100
    assert s.connect_endpoints == ["tcp/127.0.0.1:1111", "tcp/127.0.0.1:2222"]
    assert s.listen_endpoints == [DEFAULT_LISTEN]
    s = parse_settings(["--connect", "tcp/127.0.0.1:3333", "--prefix", "bot7"])
    assert s.connect_endpoints == ["tcp/127.0.0.1:3333"] and s.prefix == "bot7"
    monkeypatch.delenv("KHEPERA_CONNECT")
    assert parse_settings([]).connect_endpoints == [DEFAULT_CONNECT]


@pytest.mark.parametrize("argv", [["--control-hz", "500"], ["--control-hz", "0"], ["--hal", "nope"],
                                  ["--prefix", "a/*"], ["--port", "x"], ["--initial-pose", "1,2,3,4"],
                                  ["--replan-budget-ms", "0"], ["--replan-budget-ms", "5000"]])
def test_settings_bad_flags_exit_2_with_one_line(argv, capsys):
    with pytest.raises(SystemExit) as e:
        parse_settings(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "error" in err


def test_the_replanning_budget_is_longer_off_the_tick_unless_set():
    from service.mission_worker import replan_budget_s
    assert parse_settings([]).replan_budget_ms is None
    assert replan_budget_s(None, off_tick=True) == pytest.approx(0.040)
    assert replan_budget_s(None, off_tick=False) == pytest.approx(0.012)
    s = parse_settings(["--replan-budget-ms", "25"])
    assert replan_budget_s(s.replan_budget_ms, off_tick=True) == pytest.approx(0.025)


# -- the API on a kinematic robot ----------------------------------------------------------------------
def wait_state(client, mid, states=TERMINAL, timeout=30.0) -> dict:
    return wait_terminal(client, mid, timeout, states, interval=0.02)


def assert_error(resp, status, code=None, *words):
    assert resp.status_code == status, resp.text
    detail = resp.json()["detail"]
    if code is not None:
        assert detail["code"] == code, detail
        for w in words:
            assert w in detail["message"], detail
    return detail


@pytest.mark.parametrize("bad_map, words", [
    ({"obstacles": [{"id": "c7", "kind": "circle", "center": [0, 0], "radius": -1}]}, ["c7", "radius"]),
    ({"obstacles": [{"id": "p", "kind": "polygon", "points": [[0, 0], [1, 1]]}]}, ["'p'", "3"]),
    ({"obstacles": [{"id": "bow", "kind": "polygon", "points": [[0, 0], [10, 10], [10, 0], [0, 10]]}]}, ["bow"]),
    ({"obstacles": [{"kind": "star"}]}, ["kind"]),
    ({"obstacles": "many"}, ["obstacles"]),
    ({"bounds": {"xmin": 0, "ymin": 0, "xmax": -1, "ymax": 5}}, ["bounds"]),
])
def test_invalid_maps_are_422_naming_the_obstacle(client, bad_map, words):
    assert_error(client.post("/maps", json=bad_map), 422, "invalid_map", *words)
    r = client.post("/missions", json={"map": bad_map, "goal": {"x": 1, "y": 1}})
    assert_error(r, 422, "invalid_map", *words)
    assert client.get("/missions").json() == []


def test_nan_and_structure_errors_are_422_naming_the_field(client):
    body = '{"map": {"obstacles": []}, "goal": {"x": NaN, "y": 1}}'
    r = client.post("/missions", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert any(e["loc"][-1] == "x" for e in r.json()["detail"])
    # the error body is strict JSON (nav/jsonio.py): the refused NaN is echoed as null
    assert "NaN" not in r.text and "nan" not in r.text
    assert [e["input"] for e in r.json()["detail"] if e["loc"][-1] == "x"] == [None]
    r = client.post("/maps", content='{"obstacles": [{"kind": "circle", "center": [NaN, 0], "radius": 5}]}',
                    headers={"content-type": "application/json"})
    assert_error(r, 422, "invalid_map", "center")
    r = client.post("/missions", json={"goal": {"x": 1, "y": 1}})
    assert r.status_code == 422 and "map" in json.dumps(r.json())
    r = client.post("/missions", json={"map": MAP, "map_id": "x", "goal": [1, 1]})
    assert r.status_code == 422
    r = client.post("/missions", json={"map": MAP, "goal": {"x": 1}})
    assert r.status_code == 422 and any(e["loc"][-1] == "y" for e in r.json()["detail"])
    r = client.post("/missions", content="{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    r = client.post("/missions", json={"map": MAP, "goal": [3000, 3000], "speed_mm_s": -5})
    assert r.status_code == 422 and any(e["loc"][-1] == "speed_mm_s" for e in r.json()["detail"])
    assert_error(client.post("/missions", json={"map": MAP, "goal": [3000, 3000], "speed_mm_s": 5000}),
                 422, "invalid_speed", "speed_mm_s")
    assert client.get("/missions").json() == []


def test_goal_start_planner_and_unknown_ids(client, robot):
    assert_error(client.post("/missions", json={"map": MAP, "goal": {"x": 1000, "y": 1050}}),
                 422, "goal_in_obstacle", "'a'")
    assert_error(client.post("/plan", json={"map": MAP, "start": [1550, 300], "goal": [3000, 3000]}),
                 422, "start_in_collision", "'wall'")
    assert_error(client.post("/missions", json={"map": MAP, "goal": [3000, 3000], "planner": "dijkstra"}),
                 422, "unknown_planner", "dijkstra")
    bounded = {**MAP, "bounds": {"xmin": 0, "ymin": -100, "xmax": 5000, "ymax": 5000}}
    assert_error(client.post("/missions", json={"map": bounded, "goal": [6000, 100]}), 422, "goal_out_of_bounds")
    assert_error(client.post("/missions", json={"map_id": "map-nope", "goal": [1, 1]}), 404, "map_not_found")
    for path in ("/missions/nope", "/missions/nope/path", "/missions/nope/trace", "/maps/nope"):
        assert_error(client.get(path), 404)
    for verb in ("cancel", "pause", "resume"):
        assert_error(client.post(f"/missions/nope/{verb}"), 404, "mission_not_found")
    assert client.get("/missions").json() == []


def test_robot_offline_is_503(client, robot):
    robot.online = False
    assert wait_for(lambda: not client.get("/health").json()["robot_connected"], 5.0)
    assert_error(client.post("/missions", json={"map": MAP, "goal": [3000, 3000]}), 503, "robot_offline")
    assert_error(client.post("/plan", json={"map": MAP, "goal": [3000, 3000]}), 503, "robot_offline")
    assert client.get("/health").json()["robot_connected"] is False
    # with an explicit start /plan needs no robot
    r = client.post("/plan", json={"map": MAP, "start": [200, 0], "goal": [3000, 3000]})
    assert r.status_code == 200 and r.json()["status"] == "ok"


def test_maps_roundtrip_and_plan_from_robot_pose(client):
    r = client.post("/maps", json=MAP)
    assert r.status_code == 201
    stored = r.json()
    assert stored["id"].startswith("map-") and r.headers["location"] == f"/maps/{stored['id']}"
    assert client.post("/maps", json=MAP).json()["id"] == stored["id"]  # content-addressed
    got = client.get(f"/maps/{stored['id']}").json()
    assert [o["id"] for o in got["obstacles"]] == ["a", "wall"]
    assert [m["id"] for m in client.get("/maps").json()] == [stored["id"]]
    path = client.post("/plan", json={"map_id": stored["id"], "goal": {"x": 3000, "y": 3000}}).json()
    assert path["status"] == "ok" and path["start"] == [pytest.approx(200.0, abs=1), pytest.approx(0.0, abs=1)]
    assert path["polyline"][-1] == [3000, 3000]


def test_mission_succeeds_with_trace_and_result(client, robot):
    r = client.post("/missions", json={"map": MAP, "goal": {"x": 2500, "y": 2000, "theta": 1.0}, "speed_mm_s": 800})
    assert r.status_code == 201, r.text
    doc = r.json()
    assert r.headers["location"] == f"/missions/{doc['id']}"
    assert doc["state"] in ("queued", "planning", "running")
    assert_error(client.post("/missions", json={"map": MAP, "goal": [3000, 3000]}), 409, "mission_active", doc["id"])
    final = wait_state(client, doc["id"])
    assert final["state"] == "succeeded", final
    res = final["result"]
    assert res["reached"] and res["final_error_mm"] < 20
    assert res["min_clearance_mm"] > 0 and res["final_heading_error_rad"] < 0.05
    assert final["started_at"] >= final["created_at"] and final["ended_at"] >= final["started_at"]
    assert final["path"]["status"] == "ok" and final["progress"]["distance_remaining_mm"] < 20
    assert robot.wheels == (0.0, 0.0)
    trace = client.get(f"/missions/{doc['id']}/trace").json()
    n = len(trace["t"])
    assert all(len(trace[k]) == n for k in ("x", "y", "theta", "xr", "yr", "thetar", "xe", "ye", "thetae", "vl", "vr"))
    # rows in mission-time order on the 10 Hz schedule: the k-th row no earlier than k x 0.1 s
    # (less 5 ms of slack for tick jitter), the last one pushed at the end (the schedule itself is
    # unit-tested on a ManualClock in test_mission_pipeline.py)
    t = trace["t"]
    assert n > 20 and t == sorted(t) and all(tk >= 0.1 * k - 0.0051 for k, tk in enumerate(t[:-1])), t
    path = client.get(f"/missions/{doc['id']}/path").json()
    assert path["status"] == "ok" and path["polyline"][-1] == [2500, 2000]
    assert [m["id"] for m in client.get("/missions").json()] == [doc["id"]]
    stats = client.get("/control/stats").json()
    # the loop ran at its configured rate; how close to 10 ms its period stays is a benchmark
    # (bench/bench_service.py, docs/benchmarks.md "Control loop period"), not a unit test
    assert stats["hz"] == pytest.approx(100.0) and stats["ticks"] > 100
    assert 0 < stats["period_ms"]["p50"] <= stats["period_ms"]["p99"] <= stats["period_ms"]["max"]


def test_pause_freezes_mission_time_and_resume_finishes(client, robot):
    mid = client.post("/missions", json={"map": MAP, "goal": [2500, 2000], "speed_mm_s": 700}).json()["id"]
    wait_state(client, mid, ("running",))
    assert wait_for(lambda: client.get(f"/missions/{mid}").json()["progress"]["elapsed_s"] > 0.2, 5.0)
    r = client.post(f"/missions/{mid}/pause")
    assert r.status_code == 200 and r.json()["state"] == "paused"
    assert robot.wheels == (0.0, 0.0)
    assert client.post(f"/missions/{mid}/pause").json()["state"] == "paused"  # idempotent
    t1 = client.get(f"/missions/{mid}").json()["progress"]["elapsed_s"]
    time.sleep(0.3)  # the clock runs on, the mission time does not
    doc = client.get(f"/missions/{mid}").json()
    assert doc["state"] == "paused" and doc["progress"]["elapsed_s"] == pytest.approx(t1, abs=0.05)
    assert robot.wheels == (0.0, 0.0)
    assert client.post(f"/missions/{mid}/resume").json()["state"] == "running"
    final = wait_state(client, mid)
    assert final["state"] == "succeeded" and final["result"]["final_error_mm"] < 20
    assert_error(client.post(f"/missions/{mid}/resume"), 409, "mission_ended")


def test_cancel_and_emergency_stop_zero_the_wheels_before_replying(client, robot):
    mid = client.post("/missions", json={"map": MAP, "goal": [2500, 2000], "speed_mm_s": 400}).json()["id"]
    wait_state(client, mid, ("running",))
    assert wait_for(lambda: robot.wheels != (0.0, 0.0), 5.0)
    r = client.post(f"/missions/{mid}/cancel")
    assert robot.wheels == (0.0, 0.0)
    assert r.status_code == 200 and r.json()["state"] == "canceled" and r.json()["result"] is not None
    n = len(robot.commands)
    time.sleep(0.2)
    assert all(c[1:] == (0.0, 0.0) for c in robot.commands[n:])
    assert_error(client.post(f"/missions/{mid}/cancel"), 409, "mission_ended")

    mid = client.post("/missions", json={"map": MAP, "goal": [2500, 2000], "speed_mm_s": 400}).json()["id"]
    wait_state(client, mid, ("running",))
    assert wait_for(lambda: robot.wheels != (0.0, 0.0), 5.0)
    r = client.post("/robot/stop")
    assert robot.wheels == (0.0, 0.0)
    assert r.status_code == 200 and r.json()["mission"]["state"] == "failed"
    assert r.json()["mission"]["error"]["code"] == "emergency_stop"
    assert client.post("/robot/stop").json() == {"stopped": True, "mission": None}


def test_preempt_replaces_the_active_mission(client, robot):
    first = client.post("/missions", json={"map": MAP, "goal": [2500, 2000], "speed_mm_s": 300}).json()["id"]
    wait_state(client, first, ("running",))
    r = client.post("/missions", json={"map": MAP, "goal": [400, 200], "speed_mm_s": 300, "preempt": True})
    assert r.status_code == 201
    old = client.get(f"/missions/{first}").json()
    assert old["state"] == "canceled" and old["error"]["code"] == "preempted"
    assert wait_state(client, r.json()["id"])["state"] == "succeeded"


def test_robot_lost_and_tracking_diverged(client, robot):
    mid = client.post("/missions", json={"map": MAP, "goal": [2500, 2000], "speed_mm_s": 400}).json()["id"]
    wait_state(client, mid, ("running",))
    robot.online = False
    t0 = time.monotonic()
    doc = wait_state(client, mid, timeout=5)
    assert doc["state"] == "failed" and doc["error"]["code"] == "robot_lost"
    assert time.monotonic() - t0 < 1.0 and robot.wheels == (0.0, 0.0)
    robot.online = True
    time.sleep(0.1)
    robot.drift_mm_s = 400.0  # pushed sideways faster than the controller corrects
    mid = client.post("/missions", json={"map": MAP, "goal": [2500, 2000], "speed_mm_s": 200}).json()["id"]
    doc = wait_state(client, mid, timeout=10)
    assert doc["state"] == "failed" and doc["error"]["code"] == "tracking_diverged", doc
    assert "150" in doc["error"]["message"] and robot.wheels == (0.0, 0.0)


def test_no_path_fails_the_mission(client, robot):
    # the robot enclosed by a ring of touching obstacles: no way out
    ring = {"obstacles": [{"id": f"r{i}", "kind": "circle",
                           "center": [200 + 400 * math.cos(i * math.pi / 6), 400 * math.sin(i * math.pi / 6)],
                           "radius": 120} for i in range(12)]}
    r = client.post("/missions", json={"map": ring, "goal": [3000, 3000]})
    assert r.status_code == 201
    doc = wait_state(client, r.json()["id"])
    assert doc["state"] == "failed" and doc["error"]["code"] == "no_path"
    assert client.get(f"/missions/{doc['id']}/path").json()["status"] != "ok"


def test_restart_keeps_every_mission_and_interrupts_active_ones(tmp_path, robot):
    with make_app_client(tmp_path, robot) as c:
        time.sleep(0.1)
        done = c.post("/missions", json={"map": MAP, "goal": [700, 500], "speed_mm_s": 400}).json()["id"]
        wait_state(c, done)
        canceled = c.post("/missions", json={"map": MAP, "goal": [2500, 2000], "speed_mm_s": 300}).json()["id"]
        wait_state(c, canceled, ("running",))
        c.post(f"/missions/{canceled}/cancel")
        running = c.post("/missions", json={"map": MAP, "goal": [2500, 2000], "speed_mm_s": 300}).json()["id"]
        wait_state(c, running, ("running",))
        before = {d["id"]: d for d in c.get("/missions").json()}
        trace_before = c.get(f"/missions/{done}/trace").json()
    # a graceful stop fails the running mission (interrupted)
    with make_app_client(tmp_path, robot) as c:
        after = {d["id"]: d for d in c.get("/missions").json()}
        assert after[done] == before[done] and after[canceled] == before[canceled]
        assert after[running]["state"] == "failed" and after[running]["error"]["code"] == "interrupted"
        assert c.get(f"/missions/{done}/trace").json() == trace_before
    # a crash (the database says running) is marked interrupted at the next start
    s = Store(tmp_path / "k.db")
    s.save_mission({**before[running], "id": "m-crashed", "state": "running"}, 5)
    s.close()
    with make_app_client(tmp_path, robot) as c:
        doc = c.get("/missions/m-crashed").json()
        assert doc["state"] == "failed" and doc["error"]["code"] == "interrupted"
        assert len(c.get("/missions").json()) == 4


def test_api_token_hook(tmp_path, robot):
    with make_app_client(tmp_path, robot, api_token="s3cret") as c:
        assert c.get("/health").status_code == 200
        assert_error(c.post("/robot/stop"), 401, "unauthorized")
        assert c.post("/robot/stop", headers={"Authorization": "Bearer s3cret"}).status_code == 200
