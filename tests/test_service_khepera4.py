"""End to end through the real robot's backend: the service with ``--hal khepera4`` drives
sim_robot through its agent line protocol (``--protocol-port``), not through Zenoh, as it would
drive a real Khepera IV behind its agent.

The setup is the one a user gets with the defaults: sim_robot and the service share the prefix
``khepera``. sim_robot serving the line protocol stands for a real robot (which does not speak
Zenoh), so it publishes no ``khepera/odom`` of its own: everything an observer sees on
``khepera/odom`` comes from the service's khepera4 backend (CONTRACT: published whichever backend
drives), one publisher per key. The simulator's ground truth stays on ``khepera/sim/truth`` and
the ``khepera/sim/pose`` queryable; the tests judge the missions by it, not by the backend's own
dead reckoning.

A khepera4 backend has no absolute pose: until it is given one (``--initial-pose``,
``KHEPERA_INITIAL_POSE``, ``POST /robot/pose``) missions and ``POST /plan`` without a start are
refused with ``409 pose_unknown``.

sim_robot serves revision 2 (``--protocol agent``, the default) in the first test and revision 1
(``--protocol rev1``) in the second: the same ``tcp://`` robot URL, the backend detects which.
"""

from __future__ import annotations

import contextlib
import math
import time

import httpx
import pytest

from nav.world import Map
from tests.support.procs import JsonCollector, free_port, query_json, start_sim_robot, zenoh_session
from tests.support.stack import START, odom_clearance, scenario, start_service, wait_connected, wait_terminal

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

GOAL = {"x": 3000, "y": 3000}  # Table 1's goal


@contextlib.contextmanager
def _khepera4_setup(tmp_path, service_args=(), env=None, protocol="agent"):
    """sim_robot at the paper's start pose serving the agent protocol (``protocol``: revision 2
    or ``rev1``; default prefix), the service driving it with ``--hal khepera4``, a REST client
    and an observer connected to both; yields (client, session, the sim_robot process)."""
    sim_zenoh, agent_port = free_port(), free_port()
    with contextlib.ExitStack() as es:
        sim = es.enter_context(start_sim_robot(sim_zenoh, ["--pose", ",".join(map(str, START)),
                                                     "--protocol-port", str(agent_port), "--protocol", protocol]))
        _, url, zport = es.enter_context(start_service(
            str(tmp_path / "k4.db"), [f"tcp/127.0.0.1:{sim_zenoh}"],
            ["--hal", "khepera4", "--robot-url", f"tcp://127.0.0.1:{agent_port}", *service_args], env=env))
        client = es.enter_context(httpx.Client(base_url=url, timeout=10.0))
        session = es.enter_context(zenoh_session([sim_zenoh, zport]))
        robot = wait_connected(client)
        assert robot["hal"] == "khepera4" and robot["backend"]["transport"].endswith(str(agent_port))
        yield client, session, sim


def _one_source(docs: list[dict]) -> None:
    """Every sample of one robot's odometry: seq strictly increasing, each pose reachable from
    the one before (no interleaving of two robots' poses)."""
    assert len(docs) >= 30, len(docs)
    for a, b in zip(docs, docs[1:]):
        assert b["seq"] > a["seq"], (a, b)
        # reachable at the robot's top speed (1000 mm/s) in the time between the two stamps, plus
        # slack for the polled link's reply latency on a loaded machine (the encoders are read
        # up to tens of ms away from their stamp); two robots interleaved jump by metres
        reach = 1000.0 * max(b["stamp"] - a["stamp"], 0.0) + 100.0
        assert math.hypot(b["x"] - a["x"], b["y"] - a["y"]) < reach, (a, b)


def _drive_table1(client, session, odom: JsonCollector, goal=GOAL) -> dict:
    sc = scenario("table-1")
    t0 = time.monotonic()
    r = client.post("/missions", json={"map": sc["map"], "goal": goal, "speed_mm_s": 500})
    assert r.status_code == 201, r.text
    doc = wait_terminal(client, r.json()["id"], 60)
    assert doc["state"] == "succeeded", (doc["error"], doc["result"])
    assert doc["result"]["final_error_mm"] < 20 and doc["result"]["min_clearance_mm"] >= 0
    driven = odom.docs(since=t0)
    assert len(driven) > 40 * doc["result"]["time_s"]
    _one_source(driven)
    assert odom_clearance(Map.from_dict(sc["map"]), driven) >= 0
    # the truth: where the simulated robot really is (the sim has no slip: dead reckoning is exact
    # up to the encoder resolution, so the truth ends within the mission's tolerance of the goal)
    truth = query_json(session, "khepera/sim/pose")
    miss = math.hypot(truth["x"] - goal["x"], truth["y"] - goal["y"])
    assert miss < doc["tolerance_mm"] + 5.0, (truth, doc["result"])
    print(f"\nkhepera4 table-1 map to {goal}: {doc['result']['time_s']:.2f} s, final error {doc['result']['final_error_mm']:.2f} mm "
          f"(odometry), {miss:.2f} mm (sim truth), max |ye| {doc['result']['max_lateral_error_mm']:.2f} mm")
    return doc


def test_khepera4_without_a_pose_refuses_missions_until_it_is_set(tmp_path):
    """The issue's setup: sim_robot at (200, 0, pi/4), the service with --hal khepera4 and no
    pose. Refused with 409 pose_unknown; after POST /robot/pose a mission on the Table 1 map (to
    a near goal: the whole Table 1 mission is the next test's) succeeds and the true robot ends
    at the goal. khepera/odom has one publisher."""
    with _khepera4_setup(tmp_path) as (client, session, sim):
        robot = client.get("/robot").json()
        assert robot["pose_known"] is False
        sc = scenario("table-1")
        r = client.post("/missions", json={"map": sc["map"], "goal": GOAL, "speed_mm_s": 500})
        assert r.status_code == 409, r.text
        detail = r.json()["detail"]
        assert detail["code"] == "pose_unknown" and "/robot/pose" in detail["message"], detail
        assert client.get("/missions").json() == [] or all(
            m["state"] != "queued" for m in client.get("/missions").json())
        r = client.post("/plan", json={"map": sc["map"], "goal": GOAL})
        assert r.status_code == 409 and r.json()["detail"]["code"] == "pose_unknown", r.text
        r = client.post("/plan", json={"map": sc["map"], "goal": GOAL, "start": {"x": 200, "y": 0}})
        assert r.status_code == 200 and r.json()["status"] == "ok", r.text

        # one robot on khepera/odom: the service's backend (sim_robot, at START, publishes none of
        # its own behind the line protocol: its ready line says so)
        assert "no zenoh odom" in sim.ready_match.string
        with JsonCollector(session, "khepera/odom") as odom:
            assert odom.wait_count(30, 5.0)
            docs = odom.docs()
        _one_source(docs)
        assert all(abs(d["x"]) < 1 and abs(d["y"]) < 1 for d in docs), docs[-1]  # the backend's (0, 0, 0)

        # the pose is set: from now on the backend's odometry is the robot's pose
        r = client.post("/robot/pose", json={"x": START[0], "y": START[1], "theta": START[2]})
        assert r.status_code == 200, r.text
        robot = client.get("/robot").json()
        assert robot["pose_known"] is True
        assert math.hypot(robot["odometry"]["x"] - START[0], robot["odometry"]["y"] - START[1]) < 1.0, robot
        assert robot["backend"]["agent"]["protocol"] == 2 and robot["backend"]["streaming"] is True
        with JsonCollector(session, "khepera/odom") as odom:
            _drive_table1(client, session, odom, goal={"x": 900, "y": 700})


def test_khepera4_revision1_with_initial_pose_drives_table1_to_the_true_goal(tmp_path):
    """``sim_robot --protocol rev1``: a robot behind a revision-1 agent. The backend detects it
    (the hello is answered ``z,...``), polls it every tick, has no ultrasonic (perception on
    the IR ring) and drives the Table 1 mission to the true goal; the emergency stop too."""
    pose = ",".join(map(str, START))
    with _khepera4_setup(tmp_path, ["--initial-pose", pose], protocol="rev1") as (client, session, _sim):
        robot = client.get("/robot").json()
        assert robot["pose_known"] is True
        b = robot["backend"]
        assert b["agent"]["protocol"] == 1 and b["streaming"] is False and b["deadman"] is True, b
        assert b["ultrasonic_mm"] is None and b["ground"] is None
        with JsonCollector(session, "khepera/odom") as odom:
            assert odom.wait_count(5, 5.0)
            first = odom.latest()
            assert math.hypot(first["x"] - START[0], first["y"] - START[1]) < 1.0
            _drive_table1(client, session, odom)
            last = odom.latest()
            assert math.hypot(last["x"] - GOAL["x"], last["y"] - GOAL["y"]) < 20
            assert abs(last["vl"]) < 1 and abs(last["vr"]) < 1
            # the emergency stop goes through the agent too
            sc = scenario("table-1")
            r = client.post("/missions", json={"map": sc["map"], "goal": {"x": 2000, "y": 3000}, "speed_mm_s": 300})
            assert r.status_code == 201, r.text
            mid = r.json()["id"]
            wait_terminal(client, mid, 10, states=("running",))
            time.sleep(0.5)
            stop = client.post("/robot/stop").json()
            assert stop["mission"]["error"]["code"] == "emergency_stop"
            assert odom.wait_until(lambda d: abs(d["vl"]) < 1 and abs(d["vr"]) < 1, 1.0, since=time.monotonic())


def test_sim_robot_behind_the_line_protocol_zenoh_odom_on_request():
    """sim_robot --protocol-port stands for a real robot behind its agent: no khepera/odom of
    its own (the first test checks it: every odometry sample there is the service's), the ground
    truth and the pose queryable stay; --zenoh-odom brings its odometry back (a sim HAL may then
    drive it over Zenoh)."""
    for extra, expect_odom in ((["--zenoh-odom"], True),):
        port = free_port()
        with start_sim_robot(port, ["--protocol-port", str(free_port()), *extra]) as proc, \
                zenoh_session(port) as session, JsonCollector(session, "khepera/odom") as odom, \
                JsonCollector(session, "khepera/sim/truth") as truth:
            assert truth.wait_count(20, 5.0)
            time.sleep(0.3)
            assert (len(odom.docs()) > 10) is expect_odom, (extra, len(odom.docs()))
            assert query_json(session, "khepera/sim/pose")["x"] == 0.0
            assert ("no zenoh odom" in proc.ready_match.string) is not expect_odom
